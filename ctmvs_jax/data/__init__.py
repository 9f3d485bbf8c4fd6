"""Data: the MVS file formats, the DTU / BlendedMVS / Tanks-and-Temples loaders, synthetic scenes
with exact ground truth, and the input pipeline.

Modules:
  io          PFM (from pfm), cam.txt, pair.txt, images, masks, scan lists; errors: the
              MVSFormatError they raise.
  file_bytes  io's byte-level helpers: byte-order marks, where a JPEG / PNG stream ends.
  cameras     camera rigs, projection, depth reprojection, MVSNet view-selection scores.
  samples     the sample layout and its building blocks (stage matrices, pyramids, resizes).
  datasets    DTUTrainDataset, MVSEvalDataset, TanksAndTemplesDataset, BlendedMVSDataset,
              build_dataset.
  pipeline    Pipeline: shuffled, sharded, prefetched batches for pmap.
  synthetic   generate_scene and the layout writers (imports JAX: loaded on first use).
  colmap      COLMAP sparse model (text / binary) -> the MVSNet scene layout (loaded on first use).
"""

from .datasets import (BlendedMVSDataset, DTUTrainDataset, MVSDataset, MVSEvalDataset,
                       TanksAndTemplesDataset, build_dataset)
from .io import (Camera, MVSFormatError, read_cam, read_image, read_list, read_mask, read_pair,
                 read_pfm, write_cam, write_image, write_list, write_mask, write_pair, write_pfm)
from .pipeline import Pipeline
from .samples import STAGES

_LAZY = {"synthetic", "render", "textures", "layouts", "colmap", "generate_scene", "Scene",
         "write_dtu_train_layout", "write_dtu_eval_layout", "write_blendedmvs_layout",
         "write_tanks_layout"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        if name in ("synthetic", "render", "textures", "layouts", "colmap"):
            return importlib.import_module(f".{name}", __name__)
        return getattr(importlib.import_module(".synthetic", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "BlendedMVSDataset", "DTUTrainDataset", "MVSDataset", "MVSEvalDataset",
    "TanksAndTemplesDataset", "build_dataset", "Camera", "MVSFormatError", "read_cam",
    "read_image", "read_list", "read_mask", "read_pair", "read_pfm", "write_cam", "write_image",
    "write_list", "write_mask", "write_pair", "write_pfm", "Pipeline", "STAGES", *sorted(_LAZY),
]

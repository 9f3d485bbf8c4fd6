"""Fusion outputs on disk, in the official layout: the cloud, the per-view masks, the summary.

Every file is written atomically (:mod:`ctmvs_jax.atomic`): the PLY through
:func:`ctmvs_jax.ply.write_ply`, the masks as 8-bit PNGs, ``fusion_summary.json`` through
:func:`ctmvs_jax.atomic.write_json`.
"""

from __future__ import annotations

import os

import numpy as np

from ctmvs_jax.atomic import atomic_path, write_json
from ctmvs_jax.ply import write_ply

from .results import FusionResult

__all__ = ["save_fusion", "MASK_KINDS"]

# mask/{view:08}_{kind}.png, as the official filter_depth writes them
MASK_KINDS = ("photo", "geo", "final")


def _write_mask(path: str, mask: np.ndarray) -> None:
    """``mask [H, W]`` bool -> an 8-bit grey PNG (0 / 255), atomically (no fsync: diagnostics,
    as the previews; the rename still never leaves a partial file)."""
    from PIL import Image

    with atomic_path(path, fsync=False) as tmp:
        Image.fromarray(mask.astype(np.uint8) * 255).save(tmp, format="PNG")


def save_fusion(out_dir: str | os.PathLike, result: FusionResult, ply_name: str = "fused.ply",
                save_masks: bool = True) -> str:
    """Write the cloud (``out_dir/ply_name``), per-view masks (``mask/{view:08}_{photo,geo,
    final}.png``, the official layout) and ``fusion_summary.json`` (``result.summary`` plus the
    PLY name). Returns the PLY path."""
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    ply_path = os.path.join(out_dir, ply_name)
    write_ply(ply_path, result.points, result.colors)
    if save_masks:
        mask_dir = os.path.join(out_dir, "mask")
        masks = dict(zip(MASK_KINDS, (result.photo_masks, result.geo_masks, result.view_masks)))
        for view in sorted(int(v) for v in result.summary.get("views", {})):
            for kind in MASK_KINDS:
                _write_mask(os.path.join(mask_dir, f"{view:08d}_{kind}.png"),
                            masks[kind][result.mask_row(view)])
    write_json(os.path.join(out_dir, "fusion_summary.json"), dict(result.summary, ply=ply_name))
    return ply_path

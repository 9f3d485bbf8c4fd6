"""Loaders of the standard preprocessed MVS data sets, all returning the sample described in
:mod:`ctmvs_jax.data.samples`.

- :class:`DTUTrainDataset`: DTU as preprocessed for MVSNet (training / validation), the
  ``Depths_raw`` high-resolution GT prepared as CasMVSNet / CT-MVSNet do.
- :class:`MVSEvalDataset`: the DTU evaluation / general ``scan/{images,cams,pair.txt}`` layout.
- :class:`TanksAndTemplesDataset`: T&T intermediate / advanced (``cams`` or ``cams_1``).
- :class:`BlendedMVSDataset`: BlendedMVS low-res (576x768) for fine-tuning.
- :func:`build_dataset`: pick one from a :class:`~ctmvs_jax.config.DataConfig`.

A reference view with fewer source views than ``num_views - 1`` is handled as the official loader
of that data set does (``few_views``): ``"pad"`` repeats its first source view (CasMVSNet's
``general_eval``), ``"skip"`` drops the reference view (``bld_train``), ``"shrink"`` uses the
views there are (TransMVSNet's ``tnt_eval``). A view with no source view at all is dropped. Each
dataset logs one warning summarising what it did.

:meth:`MVSDataset.validate` checks every input file the samples read, to stop before compiling.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..config import DataConfig
from . import io
from .io import Camera, MVSFormatError
from .scene import DTU_NUM_LIGHTS
from .loader_base import (FewViews, Meta, MVSDataset, check_image_size, intrinsic_quarter,
                          positive_field, view_image)
from .samples import (STAGES, depth_hypotheses, finite_ground_truth, nearest_pyramid,
                      prepare_dtu_hr, resize_to, scaled_size, stack_pyramids,
                      stage_proj_matrices)

__all__ = ["FewViews", "Meta", "MVSDataset", "DTUTrainDataset", "MVSEvalDataset",
           "TanksAndTemplesDataset", "BlendedMVSDataset", "build_dataset", "DATASETS"]


def _check_multiple_of_32(height: int, width: int, what: str) -> None:
    if height % 32 or width % 32:
        raise ValueError(f"{what}: expected height and width multiples of 32 (the 3D U-Net's "
                         f"three stride-2 levels at 1/4 scale), got {height}x{width}")


# ----------------------------------------------------------------------------------------------
# DTU training set (MVSNet preprocessing + Depths_raw)
# ----------------------------------------------------------------------------------------------

class DTUTrainDataset(MVSDataset):
    """DTU training / validation as preprocessed for MVSNet, with CasMVSNet's ``Depths_raw``::

        root/Cameras/pair.txt, root/Cameras/train/{vid:08}_cam.txt   (intrinsics at 1/4 size)
        root/Rectified/{scan}_train/rect_{vid+1:03}_{light}_r5000.png  (640x512)
        root/Depths_raw/{scan}/depth_map_{vid:04}.pfm                 (1600x1200)
        root/Depths_raw/{scan}/depth_visual_{vid:04}.png              (mask: value > 10)

    Samples enumerate scan x reference view x lighting (7 conditions, or only
    ``config.train_light_idx`` if >= 0), in that nesting order, for both splits (as CT-MVSNet's
    ``dtu_yao``; no augmentation). GT depth and masks are halved (nearest), centre-cropped to the
    ``config.height x config.width`` images, then given per stage (nearest); the sweep is
    ``arange(depth_min, depth_min + interval * D, interval)`` with the interval scaled by
    ``interval_scale`` (1.06).

    Args:
      config: ``root``, ``train_list`` / ``val_list`` (None: the packaged official lists),
        ``num_views``, ``num_depth``, ``interval_scale``, ``height`` / ``width``,
        ``train_light_idx``.
      split: ``"train"`` or ``"val"``.
      scans: overrides the list file.
      few_views: default ``"skip"`` -- the official loader has no rule (DTU's pair.txt always
        lists 10 sources); skipping keeps every sample at ``num_views`` views.
    """

    few_views_default: FewViews = "skip"

    def __init__(self, config: DataConfig, split: str = "train", *, scans: Sequence[str] | None = None,
                 num_views: int | None = None, num_depth: int | None = None,
                 interval_scale: float | None = None, few_views: FewViews | None = None):
        if split not in ("train", "val"):
            raise ValueError(f"DTUTrainDataset: split must be 'train' or 'val', got {split!r}")
        super().__init__(config, split, num_views, num_depth, few_views)
        self.interval_scale = positive_field(float(interval_scale if interval_scale is not None
                                              else config.interval_scale), "interval_scale",
                                        "DTUTrainDataset")
        self.height, self.width = config.height, config.width
        _check_multiple_of_32(self.height, self.width, "DTUTrainDataset")
        list_file = config.train_list if split == "train" else config.val_list
        self.scans = self._scan_names(scans if scans is not None
                                       else self._scan_list(list_file, ("dtu", split)))
        light = config.train_light_idx
        lights = range(DTU_NUM_LIGHTS) if light < 0 else (light,)
        pairs = io.read_pair(self.root / "Cameras" / "pair.txt")
        for scan in self.scans:
            for folder in (self.root / "Rectified" / f"{scan}_train", self.root / "Depths_raw" / scan):
                if not folder.is_dir():
                    raise FileNotFoundError(f"DTUTrainDataset: scan {scan!r} is listed but its folder "
                                            f"is missing: expected {folder.resolve()}")
            self._add_views(scan, pairs, lights)
        self._report()

    def _cropped(self, path: Path, array: np.ndarray) -> np.ndarray:
        """A Depths_raw map (depth or mask) halved and centre-cropped to the images' size."""
        try:
            return prepare_dtu_hr(array, self.height, self.width).astype(np.float32)
        except ValueError as err:
            raise MVSFormatError(path, None, f"{err} (expected DTU's 1600x1200 Depths_raw or a "
                                             f"map at least twice the image size)") from None

    def _check_gt_sizes(self, depth_path: Path, depth_shape, mask_path: Path, mask_shape) -> None:
        """The depth map must halve to at least the images' size, and the mask have its size
        (both are cropped alike)."""
        h, w = depth_shape[:2]
        if h // 2 < self.height or w // 2 < self.width:
            self._cropped(depth_path, np.zeros((h, w), np.float32))  # raises, naming the file
        check_image_size(mask_path, mask_shape, (h, w),
                         f"mask (the size of its depth map {depth_path.name})")

    def _ground_truth(self, depth_path: Path, mask_path: Path) -> tuple[dict, dict]:
        """Depth and mask pyramids of one view: Depths_raw prepared as the official loader,
        non-finite depths masked out (:func:`finite_ground_truth`)."""
        depth = io.read_pfm(depth_path, contiguous=False, channels=1)[0]
        mask = io.read_mask(mask_path)
        self._check_gt_sizes(depth_path, depth.shape, mask_path, mask.shape)
        depth, mask = finite_ground_truth(self._cropped(depth_path, depth),
                                          self._cropped(mask_path, mask.view(np.uint8)))
        return nearest_pyramid(depth), nearest_pyramid(mask)

    def _paths(self, scan: str, light: int | None, vid: int) -> tuple[Path, Path, Path, Path]:
        """(image, cam, depth map, mask) of one view."""
        raw = self.root / "Depths_raw" / scan
        return (self.root / "Rectified" / f"{scan}_train" / f"rect_{vid + 1:03d}_{light}_r5000.png",
                self.root / "Cameras" / "train" / f"{vid:08d}_cam.txt",
                raw / f"depth_map_{vid:04d}.pfm", raw / f"depth_visual_{vid:04d}.png")

    def _check_view(self, scan: str, light: int | None, vid: int, image_size) -> None:
        img_path, cam_path, depth_path, mask_path = self._paths(scan, light, vid)
        if not img_path.is_file() and self.config.train_light_idx < 0:
            raise FileNotFoundError(f"missing image: expected {img_path.resolve()} (samples use "
                                    f"all {DTU_NUM_LIGHTS} lighting conditions; for one, set "
                                    f"data.train_light_idx=K)")
        check_image_size(img_path, image_size(img_path), (self.height, self.width),
                         "image (DataConfig.height x width)")
        self._camera(cam_path)
        self._check_gt_sizes(depth_path, io.pfm_shape(depth_path, channels=1), mask_path,
                             image_size(mask_path, "mask image"))

    def _load(self, meta: Meta) -> dict:
        scan, light, view_ids = meta
        images, extr, intr, depths, masks = [], [], [], [], []
        depth_values = None
        for i, vid in enumerate(view_ids):
            img_path, cam_path, depth_path, mask_path = self._paths(scan, light, vid)
            img = io.read_image(img_path)
            check_image_size(img_path, img.shape, (self.height, self.width),
                        "image (DataConfig.height x width)")
            cam = self._camera(cam_path)
            images.append(img)
            extr.append(cam.extrinsic)
            intr.append(cam.intrinsic)  # already at 1/4 of the 640x512 images
            depth, mask = self._ground_truth(depth_path, mask_path)
            depths.append(depth)
            masks.append(mask)
            if i == 0:
                interval = cam.depth_interval * self.interval_scale
                depth_values = depth_hypotheses(cam.depth_min, interval, self.num_depth)
        return _training_sample(images, extr, intr, depth_values, depths, masks)


def _training_sample(images, extr, intr, depth_values, depths, masks) -> dict:
    h, w = images[0].shape[:2]
    src_depths = stack_pyramids(depths[1:], h, w)
    src_masks = stack_pyramids(masks[1:], h, w)
    return {
        "images": np.ascontiguousarray(np.stack(images).transpose(0, 3, 1, 2)),
        "proj_matrices": stage_proj_matrices(np.stack(extr), np.stack(intr)),
        "depth_values": depth_values,
        "depth": {s: depths[0][s].astype(np.float32) for s in STAGES},
        "mask": {s: masks[0][s].astype(np.float32) for s in STAGES},
        "src_depths": src_depths,
        "src_masks": src_masks,
    }


# ----------------------------------------------------------------------------------------------
# DTU evaluation / general layout, Tanks and Temples
# ----------------------------------------------------------------------------------------------

class MVSEvalDataset(MVSDataset):
    """The DTU evaluation (MVSNet test) / general layout::

        root/{scan}/images/{vid:08}.jpg   (or images_post/, preferred when present; .jpeg,
                                          .png, any case, where no .jpg exists)
        root/{scan}/cams/{vid:08}_cam.txt (full-resolution intrinsics)
        root/{scan}/pair.txt

    Per view, as CasMVSNet's ``general_eval``: intrinsics /4 (stage 1); the image resized to fit
    ``max_h x max_w`` with sides floored to multiples of 32 (bilinear) and the intrinsic rows
    scaled by the same ratios; every source view then resized to the reference view's size
    (``fix_res=True``: to the size of the scan's first sample's reference view, the same for the
    whole scan). The sweep: ``depth_min + i * interval`` for ``i < D`` where ``interval`` is the
    cam's (2-field line) or ``(num_depth * interval) / D`` (3-4 fields), times ``interval_scale``.

    The layout holds one image per view, so ``DataConfig.light_idx`` plays no part (MVSNet's DTU
    test set ships lighting condition 3).

    Args:
      config: ``root``, ``test_list`` (None: the packaged DTU test list), ``num_views``,
        ``num_depth``, ``interval_scale``, ``max_h``, ``max_w``.
      scans: overrides the list; root: overrides ``config.root``.
      interval_scale: overrides the config's; a ``{scan: scale}`` dict as general_eval accepts.
      fix_res: one image size per scan (see above).
      few_views: default ``"pad"`` (general_eval).
    """

    few_views_default: FewViews = "pad"
    cams_dir = "cams"

    def __init__(self, config: DataConfig, split: str = "test", *, scans: Sequence[str] | None = None,
                 num_views: int | None = None, num_depth: int | None = None,
                 interval_scale: float | Mapping[str, float] | None = None, max_h: int | None = None,
                 max_w: int | None = None, fix_res: bool = False, few_views: FewViews | None = None,
                 root: str | os.PathLike | None = None):
        super().__init__(config, split, num_views, num_depth, few_views)
        if root is not None:
            self.root = Path(root)
        scale = interval_scale if interval_scale is not None else config.interval_scale
        # One float for every scan, or general_eval's per-scan dict.
        name = type(self).__name__
        self.interval_scale = ({k: positive_field(float(v), f"interval_scale[{k!r}]", name)
                                for k, v in scale.items()} if isinstance(scale, Mapping)
                               else positive_field(float(scale), "interval_scale", name))
        self.max_h = int(max_h if max_h is not None else config.max_h)
        self.max_w = int(max_w if max_w is not None else config.max_w)
        self.fix_res = fix_res
        self.scans = self._scan_names(scans if scans is not None else self._default_scans())
        for scan in self.scans:
            if not (self.root / scan).is_dir():
                raise FileNotFoundError(f"{name}: scan {scan!r} is listed "
                                        f"({self._list_origin(scans)}) but its folder is "
                                        f"missing: expected {(self.root / scan).resolve()}")
            self._add_views(scan, io.read_pair(self.root / scan / "pair.txt"))
        self._report()
        self._scan_size: dict[str, tuple[int, int]] = {}

    shipped_list = ("dtu", "test")  #: the list shipped for this data set (without test_list)

    def _default_scans(self) -> list[str]:
        return self._scan_list(self.config.test_list, self.shipped_list)

    def _list_origin(self, scans) -> str:
        """Where the scan names came from, for errors."""
        if scans is not None:
            return "asked for"
        if self.config.test_list:
            return f"in {self.config.test_list}"
        return (f"in the packaged list {'/'.join(self.shipped_list)}.txt; pass --scans or "
                f"--scan-list for the scans you have")

    def _image_path(self, scan: str, vid: int) -> Path:
        return view_image((self.root / scan / "images_post", self.root / scan / "images"), vid)

    def _cam_path(self, scan: str, vid: int) -> Path:
        return self.root / scan / self.cams_dir / f"{vid:08d}_cam.txt"

    def _sweep(self, scan: str, cam: Camera) -> tuple[float, float]:
        """``(depth_min, interval)`` of the sweep from a reference camera (general_eval's rule)."""
        interval = cam.depth_interval
        if cam.num_depth is not None:
            depth_max = cam.depth_min + cam.num_depth * cam.depth_interval
            interval = (depth_max - cam.depth_min) / self.num_depth
        scale = self.interval_scale
        if isinstance(scale, dict):
            if scan not in scale:
                raise KeyError(f"MVSEvalDataset: interval_scale has no entry for scan {scan!r}")
            scale = scale[scan]
        return cam.depth_min, interval * scale

    def _reference_sweep(self, scan: str, vid: int) -> tuple[float, float]:
        """:meth:`_sweep` of view ``vid``'s cam, which must give a positive interval."""
        cam = self._camera(path := self._cam_path(scan, vid))
        depth_min, interval = self._sweep(scan, cam)
        if not (np.isfinite(interval) and interval > 0):
            raise MVSFormatError(path, None, f"expected a depth sweep with a positive interval, got "
                                             f"{interval:g} from the depth line {cam.depth_fields} "
                                             f"({type(self).__name__}, num_depth={self.num_depth})"
                                             + self._sweep_hint(cam))
        return depth_min, interval

    def _sweep_hint(self, cam: Camera) -> str:
        """What else a depth line that gives no sweep may mean (appended to the error)."""
        return ""

    def _check_view(self, scan: str, light: int | None, vid: int, image_size) -> None:
        path = self._image_path(scan, vid)
        self._scaled_size(path, image_size(path))
        self._reference_sweep(scan, vid)

    def _scaled_size(self, path: Path, size: tuple[int, ...]) -> tuple[int, int]:
        """:func:`~ctmvs_jax.data.samples.scaled_size` of the image at ``path`` of ``size``
        ``(H, W, ...)``; MVSFormatError naming it where no usable size results."""
        try:
            return scaled_size(size[0], size[1], self.max_h, self.max_w)
        except ValueError as err:
            raise MVSFormatError(path, None, str(err)) from None

    def _target_size(self, scan: str, ref_size: tuple[int, int]) -> tuple[int, int]:
        if not self.fix_res:
            return ref_size
        if scan not in self._scan_size:
            first = next(m for m in self.metas if m.scan == scan)
            path = self._image_path(scan, first.view_ids[0])
            self._scan_size[scan] = self._scaled_size(path, io.image_header_size(path))
        return self._scan_size[scan]

    def _load(self, meta: Meta) -> dict:
        scan, _, view_ids = meta
        images, extr, intr = [], [], []
        depth_values, image_size, target = None, None, None
        for i, vid in enumerate(view_ids):
            img = io.read_image(path := self._image_path(scan, vid))
            cam = self._camera(self._cam_path(scan, vid))
            if i == 0:
                image_size = img.shape[:2]
                depth_min, interval = self._reference_sweep(scan, vid)
                depth_values = depth_hypotheses(depth_min, interval, self.num_depth, half_open_end=True)
            img, k = resize_to(img, intrinsic_quarter(cam.intrinsic),
                               *self._scaled_size(path, img.shape))
            if i == 0:
                target = self._target_size(scan, img.shape[:2])
            img, k = resize_to(img, k, *target)
            images.append(img)
            extr.append(cam.extrinsic)
            intr.append(k)
        return {
            "images": np.ascontiguousarray(np.stack(images).transpose(0, 3, 1, 2)),
            "proj_matrices": stage_proj_matrices(np.stack(extr), np.stack(intr)),
            "depth_values": depth_values,
            "scan": scan,
            "view_ids": np.asarray(view_ids, np.int32),
            "image_size": np.asarray(image_size, np.int32),
        }


class TanksAndTemplesDataset(MVSEvalDataset):
    """Tanks and Temples (intermediate / advanced) in the MVSNet layout::

        root/{intermediate|advanced}/{Scene}/images/{vid:08}.jpg   (or .jpeg / .png)
        root/{intermediate|advanced}/{Scene}/{cams|cams_1}/{vid:08}_cam.txt
        root/{intermediate|advanced}/{Scene}/pair.txt

    ``config.root`` may also be the split folder itself. Defaults follow the official T&T script:
    10 views, interval scale 1.0 (the preset), the whole input resolution (bounded by
    ``max_h x max_w``: 1088 x 2048 in the ``tnt`` preset, so 1920x1080 frames become 1920x1056
    and the 2048x1080 scenes 2048x1056, as the official ``tnt_eval.py``'s per-scene sizes),
    one size per scene (``fix_res=True``), and short source lists shrink the sample
    (``"shrink"``). Each reference view's sweep comes from its own cam: with
    ``config.tnt_cams == "cams_1"`` the depth line is TransMVSNet's ``depth_min depth_max``
    (2 fields; 4 fields: the 4th is the max), ``interval = (max - min) / D``; with ``"cams"`` the
    general rule of :class:`MVSEvalDataset`. The ``tnt`` preset reads ``cams_1``, as the official
    script (which hard-codes it).

    Known differences from the official ``tnt_eval.py``, both bugs there and not copied: its
    sweep ``np.arange(min, max, interval)`` is not half-open-consistent (it can yield D + 1 or D - 1
    planes from float rounding; here always D, :func:`~ctmvs_jax.data.samples.depth_hypotheses`),
    and a reference view with fewer sources than ``nviews`` shrinks ``nviews`` permanently for
    every later sample (here each sample shrinks on its own).
    """

    few_views_default: FewViews = "shrink"

    def __init__(self, config: DataConfig, split: str = "test", *, scans: Sequence[str] | None = None,
                 num_views: int | None = None, fix_res: bool = True, **kwargs):
        if config.tnt_cams not in ("cams", "cams_1"):
            raise ValueError(f"TanksAndTemplesDataset: tnt_cams must be 'cams' or 'cams_1', got "
                             f"{config.tnt_cams!r}")
        if config.tnt_split not in ("intermediate", "advanced"):
            raise ValueError(f"TanksAndTemplesDataset: tnt_split must be 'intermediate' or "
                             f"'advanced', got {config.tnt_split!r}")
        self.cams_dir = config.tnt_cams
        base = Path(kwargs.pop("root", None) or config.root)
        root = base / config.tnt_split if (base / config.tnt_split).is_dir() else base
        super().__init__(config, split, scans=scans, num_views=num_views, fix_res=fix_res,
                         root=root, **kwargs)
        other = {"cams": "cams_1", "cams_1": "cams"}[self.cams_dir]
        for scan in self.scans:
            if not (self.root / scan / self.cams_dir).is_dir():
                hint = (f"; {other}/ exists: data.tnt_cams={other} reads it"
                        if (self.root / scan / other).is_dir() else "")
                raise FileNotFoundError(f"TanksAndTemplesDataset: missing camera folder: expected "
                                        f"{(self.root / scan / self.cams_dir).resolve()} "
                                        f"(data.tnt_cams={self.cams_dir}){hint}")

    @property
    def shipped_list(self) -> tuple[str, str]:
        return ("tnt", self.config.tnt_split)

    def _image_path(self, scan: str, vid: int) -> Path:
        return view_image((self.root / scan / "images",), vid)

    def _sweep(self, scan: str, cam: Camera) -> tuple[float, float]:
        if self.cams_dir == "cams":
            return super()._sweep(scan, cam)
        if cam.depth_max is not None:
            depth_max = cam.depth_max
        elif cam.num_depth is not None:
            depth_max = cam.depth_min + cam.num_depth * cam.depth_interval
        else:  # TransMVSNet's cams_1: "depth_min depth_max"
            depth_max = cam.depth_interval
        return cam.depth_min, (depth_max - cam.depth_min) / self.num_depth

    def _sweep_hint(self, cam: Camera) -> str:
        if self.cams_dir != "cams_1" or len(cam.depth_fields) != 2:
            return ""
        return (f"; in {self.cams_dir}/ a 2-field depth line is 'DEPTH_MIN DEPTH_MAX' "
                f"(TransMVSNet's tnt_eval), so DEPTH_MAX {cam.depth_interval:g} <= DEPTH_MIN "
                f"{cam.depth_min:g}; cams whose 2nd field is the interval go in cams/ "
                f"(data.tnt_cams=cams)")


# ----------------------------------------------------------------------------------------------
# BlendedMVS
# ----------------------------------------------------------------------------------------------

class BlendedMVSDataset(MVSDataset):
    """BlendedMVS low-res (768x576) as the official ``bld_train`` loader reads it::

        root/{PID}/blended_images/{vid:08}.jpg   (or .jpeg / .png, any case, where no .jpg exists)
        root/{PID}/cams/{vid:08}_cam.txt      (4-field depth line: min interval num max)
        root/{PID}/cams/pair.txt
        root/{PID}/rendered_depth_maps/{vid:08}.pfm
        root/training_list.txt, root/validation_list.txt

    Intrinsics /4 (stage 1); the sweep ``depth_min + i * (max - min) / D``; the mask is
    ``depth_min <= depth <= depth_min + interval * (D - 1)``. Source-view masks use each source
    camera's own range. Reference views with fewer than ``num_views - 1`` sources are skipped.

    Args:
      config: ``root``, ``train_list`` / ``val_list`` (None: ``root/training_list.txt`` /
        ``root/validation_list.txt``), ``num_views`` (4 in the preset), ``num_depth``,
        ``height`` / ``width`` (576 x 768).
    """

    few_views_default: FewViews = "skip"

    def __init__(self, config: DataConfig, split: str = "train", *, scans: Sequence[str] | None = None,
                 num_views: int | None = None, num_depth: int | None = None,
                 few_views: FewViews | None = None):
        if split not in ("train", "val"):
            raise ValueError(f"BlendedMVSDataset: split must be 'train' or 'val', got {split!r}")
        super().__init__(config, split, num_views, num_depth, few_views)
        self.height, self.width = config.height, config.width
        _check_multiple_of_32(self.height, self.width, "BlendedMVSDataset")
        list_file = config.train_list if split == "train" else config.val_list
        default = self.root / ("training_list.txt" if split == "train" else "validation_list.txt")
        self.scans = self._scan_names(scans if scans is not None
                                       else self._scan_list(list_file, None, default))
        for scan in self.scans:
            self._add_views(scan, io.read_pair(self.root / scan / "cams" / "pair.txt"))
        self._report()

    def _sweep(self, path: Path, cam: Camera) -> tuple[float, float]:
        if cam.depth_max is None:
            raise MVSFormatError(path, None, "expected the 4-field depth line 'DEPTH_MIN "
                                             "DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX' of BlendedMVS "
                                             f"(got {len(cam.depth_fields)} fields)")
        return cam.depth_min, (cam.depth_max - cam.depth_min) / self.num_depth

    def _paths(self, scan: str, vid: int) -> tuple[Path, Path, Path]:
        """(image, cam, depth map) of one view."""
        base = self.root / scan
        return (view_image([base / "blended_images"], vid), base / "cams" / f"{vid:08d}_cam.txt",
                base / "rendered_depth_maps" / f"{vid:08d}.pfm")

    def _check_view(self, scan: str, light: int | None, vid: int, image_size) -> None:
        img_path, cam_path, depth_path = self._paths(scan, vid)
        size = (self.height, self.width)
        check_image_size(img_path, image_size(img_path), size,
                         "image (DataConfig.height x width)")
        self._sweep(cam_path, self._camera(cam_path))
        check_image_size(depth_path, io.pfm_shape(depth_path, channels=1), size,
                         "depth map (the image's size)")

    def _load(self, meta: Meta) -> dict:
        scan, _, view_ids = meta
        images, extr, intr, depths, masks = [], [], [], [], []
        depth_values = None
        for i, vid in enumerate(view_ids):
            img_path, cam_path, depth_path = self._paths(scan, vid)
            img = io.read_image(img_path)
            check_image_size(img_path, img.shape, (self.height, self.width),
                        "image (DataConfig.height x width)")
            cam = self._camera(cam_path)
            depth_min, interval = self._sweep(cam_path, cam)
            depth = io.read_pfm(depth_path, channels=1)[0]
            check_image_size(depth_path, depth.shape, img.shape[:2], "depth map (the image's size)")
            depth_end = interval * (self.num_depth - 1) + depth_min
            mask = ((depth >= depth_min) & (depth <= depth_end)).astype(np.float32)
            depth, mask = finite_ground_truth(depth, mask)  # (NaN / inf are outside the mask)
            images.append(img)
            extr.append(cam.extrinsic)
            intr.append(intrinsic_quarter(cam.intrinsic))
            depths.append(nearest_pyramid(depth))
            masks.append(nearest_pyramid(mask))
            if i == 0:
                depth_values = depth_hypotheses(depth_min, interval, self.num_depth)
        return _training_sample(images, extr, intr, depth_values, depths, masks)


# ----------------------------------------------------------------------------------------------
# Factory
# ----------------------------------------------------------------------------------------------

DATASETS = {
    "dtu": "DTUTrainDataset for train/val, MVSEvalDataset for test",
    "dtu_eval": "MVSEvalDataset",
    "general": "MVSEvalDataset",
    "blendedmvs": "BlendedMVSDataset (train/val)",
    "tnt": "TanksAndTemplesDataset",
    "synthetic": "SyntheticStream (train/val: a fresh rendered scene per sample, no files)",
}


def build_dataset(config: DataConfig, split: str = "train", **kwargs) -> MVSDataset:
    """The loader ``config.dataset`` names, for ``split`` (``"train"``, ``"val"`` or ``"test"``).

    ``dtu`` gives :class:`DTUTrainDataset` for train/val and :class:`MVSEvalDataset` (the DTU
    evaluation layout at ``config.root``) for test; ``dtu_eval`` / ``general`` always the latter;
    ``blendedmvs`` :class:`BlendedMVSDataset`; ``tnt`` :class:`TanksAndTemplesDataset`. Extra
    keyword arguments go to the constructor.
    """
    if split not in ("train", "val", "test"):
        raise ValueError(f"build_dataset: split must be 'train', 'val' or 'test', got {split!r}")
    kind = config.dataset
    if kind == "synthetic" and split in ("train", "val"):
        from .stream import SyntheticStream
        return SyntheticStream(config.num_views, config.height, config.width, split,
                               config.stream_length if split == "train" else config.stream_val_length,
                               base_seed=config.stream_seed, num_depth=config.num_depth)
    if kind == "dtu":
        if split == "test":
            return MVSEvalDataset(config, "test", **kwargs)
        return DTUTrainDataset(config, split, **kwargs)
    if kind in ("dtu_eval", "general") or kind == "synthetic":  # synthetic test: DTU-eval files
        return MVSEvalDataset(config, split, **kwargs)
    if kind == "blendedmvs":
        return BlendedMVSDataset(config, "val" if split == "test" else split, **kwargs)
    if kind == "tnt":
        return TanksAndTemplesDataset(config, split, **kwargs)
    raise ValueError(f"build_dataset: unknown dataset {kind!r}; expected one of "
                     + "; ".join(f"{k} ({v})" for k, v in DATASETS.items()))

"""Writers of the real data sets' on-disk layouts, for synthetic scenes
(:class:`ctmvs_jax.data.scene.Scene`).

- :func:`write_dtu_train_layout`: the DTU training set as preprocessed for MVSNet/CasMVSNet::

      Cameras/pair.txt, Cameras/train/{vid:08}_cam.txt     (intrinsics at 1/4 of the images)
      Rectified/{scan}_train/rect_{vid+1:03}_{light}_r5000.png    (7 lights)
      Depths_raw/{scan}/depth_map_{vid:04}.pfm, depth_visual_{vid:04}.png   (the "1600x1200")
      Depths/{scan}_train/depth_map_{vid:04}.pfm, depth_visual_{vid:04}.png (1/4 of the images)
      train.txt, val.txt                                   (scan lists)

  The raw depth is rendered at DTU's proportions (``2 * round(1.171875 H) x 2 * round(1.25 W)``,
  i.e. 1200x1600 for 512x640 images) with intrinsics chosen so that the official preparation
  (nearest 2x downsampling, centre crop) lands exactly on the rectified images' pixels.
- :func:`write_dtu_eval_layout`: ``{scan}/images/{vid:08}.jpg``, ``{scan}/cams/{vid:08}_cam.txt``
  (full-resolution intrinsics, ``425 2.5`` depth line), ``{scan}/pair.txt``, the GT cloud as
  ``Points/stl/stl{NNN}_total.ply`` (DTU's naming) and ``test.txt``.
- :func:`write_blendedmvs_layout`: ``{PID}/blended_images/{vid:08}.jpg`` (+ ``_masked.jpg``),
  ``{PID}/cams/{vid:08}_cam.txt`` (4-field depth line), ``{PID}/cams/pair.txt``,
  ``{PID}/rendered_depth_maps/{vid:08}.pfm``, ``training_list.txt``, ``validation_list.txt``,
  ``all_list.txt``.
- :func:`write_tanks_layout`: ``{split}/{Scene}/images``, ``cams`` (4-field, per-view range),
  ``cams_1`` (2-field ``depth_min depth_max``), ``pair.txt``, ``{Scene}.ply``, ``{split}.txt``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..ply import write_ply
from . import cameras as cam
from .io import Camera, write_cam, write_image, write_list, write_pair, write_pfm
from .scene import DTU_EVAL_LIGHT, DTU_NUM_DEPTH, DTU_NUM_LIGHTS, Scene

TNT_INTERMEDIATE = ("Family", "Francis", "Horse", "Lighthouse", "M60", "Panther", "Playground", "Train")

__all__ = ["write_dtu_train_layout", "write_dtu_eval_layout", "write_blendedmvs_layout",
           "write_tanks_layout", "dtu_raw_geometry", "blendedmvs_name"]


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def _check_shared_rig(scenes: Sequence["Scene"], layout: str) -> None:
    if not scenes:
        raise ValueError(f"{layout}: expected at least one scene")
    first = scenes[0]
    for s in scenes[1:]:
        if (s.num_views, s.num_lights, s.shape) != (first.num_views, first.num_lights, first.shape) or not (
                np.allclose(s.intrinsics, first.intrinsics) and np.allclose(s.extrinsics, first.extrinsics)):
            raise ValueError(f"{layout}: every scan must share one camera rig and image size (DTU "
                             f"stores one Cameras/ folder); {s.name} differs from {first.name}")


def _depth_visual(depth: np.ndarray, valid: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """An 8-bit depth visualisation: 0 where invalid, 30..255 where valid (all > 10)."""
    vis = 30.0 + 225.0 * np.clip((depth - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    return np.where(valid, np.round(vis), 0).astype(np.uint8)


def _write_visual(path: Path, depth: np.ndarray, valid: np.ndarray, lo: float, hi: float) -> None:
    if not cv2.imwrite(str(path), _depth_visual(depth, valid, lo, hi)):
        raise OSError(f"could not write {path.resolve()}")


def _scan_number(name: str) -> int:
    match = re.search(r"(\d+)$", name)
    if not match:
        raise ValueError(f"expected a scan name ending in its number (e.g. 'scan3'), got {name!r}")
    return int(match.group(1))


def dtu_raw_geometry(height: int, width: int, intrinsic: np.ndarray):
    """Raw-depth geometry for DTU-training images of ``height x width``.

    DTU's preparation takes the 1600x1200 depth, halves it with nearest sampling (pixel ``2i``)
    and centre-crops ``(h - H) // 2`` rows / ``(w - W) // 2`` columns. For images of any size we
    keep the proportions: half size ``(round(H * 600 / 512), round(W * 800 / 640))``.

    Returns ``(raw_h, raw_w, raw_intrinsic [3, 3])``, with ``raw_intrinsic`` such that raw pixel
    ``2 (u + ox)`` sees exactly the ray of image pixel ``u`` (integer pixel centres).
    """
    half_h, half_w = int(round(height * 600 / 512)), int(round(width * 800 / 640))
    oy, ox = (half_h - height) // 2, (half_w - width) // 2
    k = np.asarray(intrinsic, np.float64)
    raw = np.array([[2 * k[0, 0], 2 * k[0, 1], 2 * (k[0, 2] + ox)],
                    [0.0, 2 * k[1, 1], 2 * (k[1, 2] + oy)],
                    [0.0, 0.0, 1.0]])
    return 2 * half_h, 2 * half_w, raw


def _nearest(array: np.ndarray, factor: int) -> np.ndarray:
    h, w = array.shape[:2]
    return cv2.resize(array, (w // factor, h // factor), interpolation=cv2.INTER_NEAREST)


def write_dtu_train_layout(root, scenes: Sequence["Scene"], val_scans: Sequence[str] | None = None) -> Path:
    """Write ``scenes`` as the MVSNet-preprocessed DTU training set under ``root``.

    All scenes must share one rig (one ``Cameras/``) and have 7 lighting conditions. The scan
    lists ``train.txt`` / ``val.txt`` hold the scans not in / in ``val_scans`` (default: the
    last scene is the validation scan when there are several, else the one scan is in both).
    """
    root = _mkdir(Path(root))
    _check_shared_rig(scenes, "write_dtu_train_layout")
    first = scenes[0]
    if first.num_lights != DTU_NUM_LIGHTS:
        raise ValueError(f"write_dtu_train_layout: the DTU training layout has {DTU_NUM_LIGHTS} "
                         f"lighting conditions, the scenes have {first.num_lights}")
    h, w = first.shape
    lo, hi = first.depth_min, first.depth_max
    # Cameras: intrinsics at 1/4 of the rectified images (rows 0-1 of K divided by 4).
    cam_dir = _mkdir(root / "Cameras" / "train")
    for v in range(first.num_views):
        k4 = first.intrinsics[v].copy()
        k4[:2] /= 4.0
        write_cam(cam_dir / f"{v:08d}_cam.txt",
                  Camera(first.extrinsics[v], k4, first.depth_min, first.depth_interval))
    scores = np.sum([s.pair_scores for s in scenes], axis=0)
    write_pair(root / "Cameras" / "pair.txt", cam.select_views(scores))
    for s in scenes:
        rect = _mkdir(root / "Rectified" / f"{s.name}_train")
        raw_dir = _mkdir(root / "Depths_raw" / s.name)
        low_dir = _mkdir(root / "Depths" / f"{s.name}_train")
        for v in range(s.num_views):
            for light in range(s.num_lights):
                write_image(rect / f"rect_{v + 1:03d}_{light}_r5000.png", s.images[v, light])
            raw_h, raw_w, raw_k = dtu_raw_geometry(h, w, s.intrinsics[v])
            raw_depth, _ = s.render(raw_k, s.extrinsics[v], raw_h, raw_w)
            raw_valid = (raw_depth >= lo) & (raw_depth <= hi)
            write_pfm(raw_dir / f"depth_map_{v:04d}.pfm", np.where(raw_valid, raw_depth, 0))
            _write_visual(raw_dir / f"depth_visual_{v:04d}.png", raw_depth, raw_valid, lo, hi)
            low = _nearest(np.where(s.masks[v], s.depths[v], 0).astype(np.float32), 4)
            write_pfm(low_dir / f"depth_map_{v:04d}.pfm", low)
            _write_visual(low_dir / f"depth_visual_{v:04d}.png", low, low > 0, lo, hi)
    names = [s.name for s in scenes]
    val = list(val_scans) if val_scans is not None else (names[-1:] if len(names) > 1 else names)
    train = [n for n in names if n not in val] or names
    write_list(root / "train.txt", train)
    write_list(root / "val.txt", val)
    return root


def write_dtu_eval_layout(root, scenes: Sequence["Scene"], light: int = DTU_EVAL_LIGHT,
                          depth_gt: bool = False) -> Path:
    """Write ``scenes`` in the DTU evaluation (MVSNet test) layout under ``root``.

    Images are lighting condition ``light`` (DTU's test set uses 3) as JPEG, cams carry the
    full-resolution intrinsics and the ``425 2.5`` depth line, and each scan's GT cloud goes to
    ``Points/stl/stl{NNN}_total.ply``. ``depth_gt`` adds ``{scan}/depth_gt/{vid:08}.pfm`` (the GT
    depth, 0 where none), which evaluation reads for its depth-map metrics.
    """
    root = _mkdir(Path(root))
    for s in scenes:
        light_s = min(light, s.num_lights - 1)
        img_dir, cam_dir = _mkdir(root / s.name / "images"), _mkdir(root / s.name / "cams")
        for v in range(s.num_views):
            write_image(img_dir / f"{v:08d}.jpg", s.images[v, light_s])
            write_cam(cam_dir / f"{v:08d}_cam.txt",
                      Camera(s.extrinsics[v], s.intrinsics[v], s.depth_min, s.depth_interval))
        write_pair(root / s.name / "pair.txt", s.pairs())
        if depth_gt:
            gt_dir = _mkdir(root / s.name / "depth_gt")
            for v in range(s.num_views):
                write_pfm(gt_dir / f"{v:08d}.pfm", np.where(s.masks[v], s.depths[v], 0.0))
        write_ply(root / "Points" / "stl" / f"stl{_scan_number(s.name):03d}_total.ply",
                  s.points, s.point_colors)
    write_list(root / "test.txt", [s.name for s in scenes])
    return root


def _view_range(scene: "Scene", v: int, margin: float = 0.05) -> tuple[float, float]:
    d = scene.depths[v][scene.masks[v]]
    if d.size == 0:
        return scene.depth_min, scene.depth_max
    return float(d.min()) * (1 - margin), float(d.max()) * (1 + margin)


def blendedmvs_name(scene: "Scene") -> str:
    """A BlendedMVS-style 24-hex-digit project id derived from the scene seed."""
    return f"{0x5A0000000000000000000000 + int(scene.seed):024x}"


def write_blendedmvs_layout(root, scenes: Sequence["Scene"], val_names: Sequence[str] | None = None,
                            light: int = DTU_EVAL_LIGHT, num_depth: int = DTU_NUM_DEPTH) -> Path:
    """Write ``scenes`` in the BlendedMVS (low-res) layout under ``root``.

    Each view's cam has the 4-field depth line ``min interval num max`` with a per-view range
    (its GT depth range widened by 5%); ``rendered_depth_maps`` hold the GT depth (0 = none).
    ``validation_list.txt`` holds ``val_names`` (default: the last project when there are
    several), ``training_list.txt`` the rest, ``all_list.txt`` all.
    """
    root = _mkdir(Path(root))
    names = []
    for s in scenes:
        pid = blendedmvs_name(s)
        names.append(pid)
        light_s = min(light, s.num_lights - 1)
        img_dir = _mkdir(root / pid / "blended_images")
        cam_dir = _mkdir(root / pid / "cams")
        dep_dir = _mkdir(root / pid / "rendered_depth_maps")
        for v in range(s.num_views):
            write_image(img_dir / f"{v:08d}.jpg", s.images[v, light_s])
            write_image(img_dir / f"{v:08d}_masked.jpg", s.images[v, light_s] * s.masks[v][..., None])
            lo, hi = _view_range(s, v)
            write_cam(cam_dir / f"{v:08d}_cam.txt",
                      Camera(s.extrinsics[v], s.intrinsics[v], lo, (hi - lo) / (num_depth - 1),
                             num_depth=num_depth, depth_max=hi))
            write_pfm(dep_dir / f"{v:08d}.pfm", np.where(s.masks[v], s.depths[v], 0))
        write_pair(cam_dir / "pair.txt", s.pairs())
    val = list(val_names) if val_names is not None else (names[-1:] if len(names) > 1 else names)
    write_list(root / "training_list.txt", [n for n in names if n not in val] or names)
    write_list(root / "validation_list.txt", val)
    write_list(root / "all_list.txt", names)
    return root


def write_tanks_layout(root, scenes: Sequence["Scene"], split: str = "intermediate",
                       names: Sequence[str] | None = None, light: int = DTU_EVAL_LIGHT,
                       num_depth: int = DTU_NUM_DEPTH) -> Path:
    """Write ``scenes`` in the Tanks-and-Temples test layout under ``root/split``.

    Scene folders are named ``names`` (default: T&T's intermediate scene names in order). Each
    has ``cams/`` (4-field depth line, per-view range) and ``cams_1/`` (the 2-field
    ``depth_min depth_max`` line TransMVSNet's ``tnt_eval`` reads), ``images/``, ``pair.txt``
    and the GT cloud ``{Scene}.ply``; ``root/{split}.txt`` lists the scenes.
    """
    root = _mkdir(Path(root))
    names = list(names) if names is not None else list(TNT_INTERMEDIATE[:len(scenes)])
    if len(names) < len(scenes):
        raise ValueError(f"write_tanks_layout: {len(scenes)} scenes but only {len(names)} names")
    for s, name in zip(scenes, names):
        base = root / split / name
        light_s = min(light, s.num_lights - 1)
        img_dir, cams, cams1 = (_mkdir(base / d) for d in ("images", "cams", "cams_1"))
        for v in range(s.num_views):
            write_image(img_dir / f"{v:08d}.jpg", s.images[v, light_s])
            lo, hi = _view_range(s, v)
            write_cam(cams / f"{v:08d}_cam.txt",
                      Camera(s.extrinsics[v], s.intrinsics[v], lo, (hi - lo) / (num_depth - 1),
                             num_depth=num_depth, depth_max=hi))
            write_cam(cams1 / f"{v:08d}_cam.txt", Camera(s.extrinsics[v], s.intrinsics[v], lo, hi))
        write_pair(base / "pair.txt", s.pairs())
        write_ply(base / f"{name}.ply", s.points, s.point_colors)
    write_list(root / f"{split}.txt", names[:len(scenes)])
    return root

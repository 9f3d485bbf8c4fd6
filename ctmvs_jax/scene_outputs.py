"""A scan's output folder: the official ``test.py`` layout, its writers and readers, and the
manifest that says what produced it.

Per reference view, under ``OUT/{scan}/``::

    depth_est/{vid:08}.pfm      depth at the (resized) input resolution
    confidence/{vid:08}.pfm     the product confidence (:func:`ctmvs_jax.predictor.fused_confidence`)
    cams/{vid:08}_cam.txt       extrinsic + intrinsic at that resolution (+ the sweep)
    images/{vid:08}.jpg         the resized reference image the network saw

plus PNG previews with colour bars (:mod:`ctmvs_jax.visualize`): ``depth_est/{vid:08}.png``,
``confidence/{vid:08}_final.png`` (optionally ``_1/_2/_3`` per stage) and, where a GT depth map
exists, ``depth_error/{vid:08}.png``. Every file is written atomically.

**The manifest** ``OUT/{scan}/manifest.json`` (:func:`write_manifest`) records what produced the
depth maps: the weights (checkpoint path with its SHA-256 or orbax step, or random weights and
their seed), a digest of the model and data settings, the views with the SHA-256 of each depth
and confidence map, and the resolution. A scan is written into a hidden staging folder and
swapped in whole at the end (:func:`staging_dir`, :func:`commit_scan`), so a crash leaves the old
outputs or the new ones, never a mix; :func:`verify_scan` is the check before reusing outputs
(``eval.py --skip-inference``): it refuses sets with missing, extra or changed views.

Deviation from ``test.py``: its ``cams/*_cam.txt`` depth line repeats row 3 of the projection
slot, which its loaders leave zero (``0 0 0 0``); we write the sweep actually used
(``depth_min interval num_depth depth_max``) so the files read back as valid MVSNet cams.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
import re
import shutil
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from ctmvs_jax.atomic import atomic_path, write_json
from ctmvs_jax.data import io as mvs_io

__all__ = [
    "GT_DEPTH_DIRS", "MANIFEST_NAME", "MANIFEST_VERSION", "OutputsError", "write_pfm_atomic",
    "write_cam_atomic", "write_image_atomic", "gt_depth_path", "read_gt_depth",
    "reference_camera", "write_view", "written_views", "SceneOutputs", "load_scene_outputs",
    "written_extrinsics", "camera_poses", "write_tnt_log",
    "config_digest", "scan_is_used", "refuse_input_folder", "staging_dir", "commit_scan",
    "write_manifest", "read_manifest", "verify_scan",
]

#: Folders under ``{root}/{scan}`` searched for GT depth maps ``{vid:08}.pfm``.
GT_DEPTH_DIRS = ("depth_gt", "rendered_depth_maps")
MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1
_VIEW_NAME = re.compile(r"[0-9]+")


class OutputsError(ValueError):
    """An output folder that cannot be written or reused as asked (used by another run, or an
    incomplete / mixed set of depth maps)."""


# ----------------------------------------------------------------------------------------------
# Atomic writers
# ----------------------------------------------------------------------------------------------

def write_pfm_atomic(path: str | os.PathLike, array: np.ndarray) -> None:
    """:func:`ctmvs_jax.data.io.write_pfm`, atomically."""
    with atomic_path(path) as tmp:
        mvs_io.write_pfm(tmp, array)


def write_cam_atomic(path: str | os.PathLike, camera: mvs_io.Camera) -> None:
    """:func:`ctmvs_jax.data.io.write_cam`, atomically."""
    with atomic_path(path) as tmp:
        mvs_io.write_cam(tmp, camera)


def write_image_atomic(path: str | os.PathLike, image: np.ndarray) -> None:
    """:func:`ctmvs_jax.data.io.write_image` (format from the suffix), atomically."""
    with atomic_path(path) as tmp:
        mvs_io.write_image(tmp, image)


# ----------------------------------------------------------------------------------------------
# One view
# ----------------------------------------------------------------------------------------------

def gt_depth_path(root: str | os.PathLike, scan: str, view: int) -> Path | None:
    """``{root}/{scan}/{depth_gt|rendered_depth_maps}/{view:08}.pfm`` if one exists."""
    for folder in GT_DEPTH_DIRS:
        path = Path(root) / scan / folder / f"{view:08d}.pfm"
        if path.is_file():
            return path
    return None


def read_gt_depth(path: str | os.PathLike, shape: tuple[int, int]) -> np.ndarray:
    """A GT depth map ``[H, W]`` at ``shape`` (nearest resize if stored at another size)."""
    import cv2

    gt = mvs_io.read_pfm(path)[0]
    if gt.ndim != 2:
        raise mvs_io.MVSFormatError(Path(path), None,
                                    f"expected a single-channel depth map, got {gt.shape}")
    if gt.shape != tuple(shape):
        gt = cv2.resize(gt, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
    return gt


def reference_camera(sample: Mapping) -> mvs_io.Camera:
    """The reference view's camera at the network's input resolution, with the sweep
    (``sample``: a loader sample, ``proj_matrices["stage3"] [N, 2, 4, 4]``, ``depth_values
    [D]``)."""
    proj = np.asarray(sample["proj_matrices"]["stage3"])[0]
    dv = np.asarray(sample["depth_values"], np.float64)
    interval = float(dv[1] - dv[0]) if len(dv) > 1 else 0.0
    return mvs_io.Camera(proj[0], proj[1, :3, :3], float(dv[0]), interval,
                         num_depth=len(dv), depth_max=float(dv[-1]))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_view(scan_dir: str | os.PathLike, view: int, sample: Mapping, prediction, *,
               previews: bool = True, stage_previews: bool = False,
               gt: np.ndarray | None = None, scan: str | None = None) -> dict:
    """Write one reference view's official files (and previews) under ``scan_dir``.

    Args:
      prediction: a :class:`ctmvs_jax.predictor.Prediction` (``depth [H, W]``, ``confidence
        [H, W]``, ``stage_confidences``).
      gt: the GT depth ``[H, W]`` for the error preview (None: no error preview).
      scan: the name in the preview titles (default ``scan_dir``'s name).
    Returns:
      the view's manifest record: ``{"depth_sha256", "confidence_sha256", "size": [H, W]}``.
    """
    scan_dir = Path(scan_dir)
    scan = scan or scan_dir.name
    name = f"{view:08d}"
    depth_path = scan_dir / "depth_est" / f"{name}.pfm"
    confidence_path = scan_dir / "confidence" / f"{name}.pfm"
    write_pfm_atomic(depth_path, prediction.depth)
    write_pfm_atomic(confidence_path, prediction.confidence)
    camera = reference_camera(sample)
    write_cam_atomic(scan_dir / "cams" / f"{name}_cam.txt", camera)
    image = np.transpose(np.asarray(sample["images"])[0], (1, 2, 0))
    # test.py: np.clip(img * 255, 0, 255).astype(np.uint8) -- truncation, not rounding
    write_image_atomic(scan_dir / "images" / f"{name}.jpg",
                       np.clip(image * 255.0, 0, 255).astype(np.uint8))
    record = {"depth_sha256": _sha256(depth_path), "confidence_sha256": _sha256(confidence_path),
              "size": list(np.shape(prediction.depth))}
    if not previews:
        return record
    from ctmvs_jax import visualize

    visualize.depth_png(scan_dir / "depth_est" / f"{name}.png", prediction.depth,
                        title=f"{scan} view {view}: depth")
    visualize.confidence_png(scan_dir / "confidence" / f"{name}_final.png",
                             prediction.confidence, title=f"{scan} view {view}: product confidence")
    if stage_previews:
        for s, conf in enumerate(prediction.stage_confidences, 1):
            visualize.confidence_png(scan_dir / "confidence" / f"{name}_{s}.png", conf,
                                     title=f"{scan} view {view}: stage {s} confidence")
    if gt is not None:
        visualize.error_png(scan_dir / "depth_error" / f"{name}.png", prediction.depth, gt,
                            max_error=4.0 * max(camera.depth_interval, 1e-6),
                            title=f"{scan} view {view}: |depth - GT| (0 to 4 intervals)")
    return record


# ----------------------------------------------------------------------------------------------
# Reading a scan back
# ----------------------------------------------------------------------------------------------

def written_views(scan_dir: str | os.PathLike) -> list[int]:
    """The view ids with a depth map ``depth_est/{vid:08}.pfm`` in ``scan_dir``, sorted: every
    all-digit stem, so ids of 9 or more digits (``{vid:08}`` widens for ids >= 1e8) are read too.

    Raises :class:`OutputsError` naming the file for an all-digit stem that is not the name
    ``{vid:08}`` gives its id (``1.pfm``, ``000000001.pfm``): every reader opens that name, so
    such a map would be missed or stand for another file."""
    folder = Path(scan_dir) / "depth_est"
    if not folder.is_dir():
        return []
    views = []
    for path in folder.glob("*.pfm"):
        if not _VIEW_NAME.fullmatch(path.stem):
            continue
        view = int(path.stem)
        if path.stem != f"{view:08d}":
            raise OutputsError(f"{path.resolve()}: not a view's depth map name (view {view} is "
                               f"written as {view:08d}.pfm); rename or remove it")
        views.append(view)
    return sorted(views)


class SceneOutputs(NamedTuple):
    """What was written for one scan, read back: row ``i`` holds view ``views[i]`` (one row per
    written view, in id order, so memory follows the number of views, not the highest id: ids
    such as frame numbers 120, 240, ... or 100000 are valid).

    Fields: ``views`` (ids with outputs), ``depths`` / ``confidences`` ``[V, H, W]``, ``images``
    ``[V, H, W, 3]`` float in [0, 1], ``intrinsics [V, 3, 3]``, ``extrinsics [V, 4, 4]``.
    """

    views: list[int]
    depths: np.ndarray
    confidences: np.ndarray
    images: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray


def load_scene_outputs(scan_dir: str | os.PathLike) -> SceneOutputs:
    """Read ``depth_est``, ``confidence``, ``cams`` and ``images`` of ``scan_dir``."""
    scan_dir = Path(scan_dir)
    views = written_views(scan_dir)
    if not views:
        raise FileNotFoundError(f"no depth maps to fuse: expected {scan_dir.resolve()}/depth_est/"
                                f"<view:08>.pfm (run inference first)")
    height, width = mvs_io.pfm_shape(scan_dir / "depth_est" / f"{views[0]:08d}.pfm")[:2]
    count = len(views)
    depths = np.zeros((count, height, width), np.float32)
    confidences = np.zeros_like(depths)
    images = np.full((count, height, width, 3), 0.5, np.float32)
    intrinsics = np.tile(np.eye(3, dtype=np.float32), (count, 1, 1))
    extrinsics = np.tile(np.eye(4, dtype=np.float32), (count, 1, 1))
    for row, v in enumerate(views):
        name = f"{v:08d}"
        depth = mvs_io.read_pfm(scan_dir / "depth_est" / f"{name}.pfm")[0]
        if depth.shape != (height, width):
            raise ValueError(f"{scan_dir.resolve()}: depth maps of different sizes ({views[0]}: "
                             f"{height}x{width}, {v}: {depth.shape[0]}x{depth.shape[1]}); fusion "
                             f"needs one resolution per scan (the loaders' fix_res)")
        depths[row] = depth
        confidences[row] = mvs_io.read_pfm(scan_dir / "confidence" / f"{name}.pfm")[0]
        images[row] = mvs_io.read_image(scan_dir / "images" / f"{name}.jpg")
        # official output folders carry a "0 0 0 0" depth line: the sweep is not needed here
        camera = mvs_io.read_cam(scan_dir / "cams" / f"{name}_cam.txt", require_sweep=False)
        intrinsics[row], extrinsics[row] = camera.intrinsic, camera.extrinsic
    return SceneOutputs(views, depths, confidences, images, intrinsics, extrinsics)


def written_extrinsics(scan_dir: str | os.PathLike) -> tuple[list[int], np.ndarray]:
    """The written views (:func:`written_views`) and their world-to-camera extrinsics
    ``[V, 4, 4]`` (float64, view-id order) from ``cams/{vid:08}_cam.txt``; ``V`` may be 0."""
    scan_dir = Path(scan_dir)
    views = written_views(scan_dir)
    extrinsics = [mvs_io.read_cam(scan_dir / "cams" / f"{v:08d}_cam.txt",
                                  require_sweep=False).extrinsic for v in views]
    return views, np.asarray(extrinsics, np.float64).reshape(len(views), 4, 4)


def camera_poses(scan_dir: str | os.PathLike) -> tuple[list[int], np.ndarray]:
    """The written views and their camera-to-world poses ``[V, 4, 4]`` (float64, view-id order):
    the inverse of each ``cams/{vid:08}_cam.txt`` world-to-camera extrinsic."""
    views, extrinsics = written_extrinsics(scan_dir)
    if not views:
        raise FileNotFoundError(f"no written views: expected {Path(scan_dir).resolve()}/"
                                f"depth_est/<view:08>.pfm (run inference first)")
    return views, np.linalg.inv(extrinsics)


def write_tnt_log(scan_dir: str | os.PathLike, path: str | os.PathLike) -> list[int]:
    """Write the camera poses of ``scan_dir``'s written views (:func:`camera_poses`) as a
    Tanks-and-Temples ``.log`` (:func:`ctmvs_jax.metrics.write_trajectory`, atomic; camera ``i``
    is the ``i``-th view in id order), the trajectory a submission carries beside the cloud.
    Returns the views in file order."""
    from ctmvs_jax.metrics import write_trajectory

    views, poses = camera_poses(scan_dir)
    write_trajectory(path, poses)
    return views


# ----------------------------------------------------------------------------------------------
# Provenance: the manifest, staging and the reuse check
# ----------------------------------------------------------------------------------------------

# Data settings that do not change what the network sees.
_DATA_FIELDS_IGNORED = ("root", "num_workers", "prefetch", "train_list", "val_list")


def config_digest(model_config, data_config) -> str:
    """A short SHA-256 of the model settings and of the data settings that shape the inputs
    (all but paths and loader threads): two runs with equal digests saw the same network and
    the same inputs."""
    data = {k: v for k, v in dataclasses.asdict(data_config).items()
            if k not in _DATA_FIELDS_IGNORED}
    text = json.dumps({"model": dataclasses.asdict(model_config), "data": data}, sort_keys=True,
                      default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def scan_is_used(scan_dir: str | os.PathLike) -> bool:
    """Whether ``scan_dir`` holds outputs of some run (a manifest or any depth map)."""
    scan_dir = Path(scan_dir)
    return (scan_dir / MANIFEST_NAME).is_file() or bool(written_views(scan_dir))


def refuse_input_folder(scan_dir: str | os.PathLike, input_dir: str | os.PathLike) -> None:
    """:class:`OutputsError` when writing ``scan_dir`` (swapped in whole,
    :func:`commit_scan`) would replace the scan's input folder ``input_dir`` or one holding it:
    ``--out`` equal to ``--data`` deleted the input images, cams and ``pair.txt``."""
    scan_dir, input_dir = Path(scan_dir).resolve(), Path(input_dir).resolve()
    if input_dir == scan_dir or scan_dir in input_dir.parents:
        raise OutputsError(f"{scan_dir}: the outputs of this scan would replace its input "
                           f"folder {input_dir} (images, cams, pair.txt); choose an --out "
                           f"outside the data's scan folders")


def staging_dir(out_dir: str | os.PathLike, scan: str) -> Path:
    """A fresh hidden ``OUT/.{scan}.partial`` to write a scan into (a leftover of a crashed run
    is removed first)."""
    stage = Path(out_dir) / f".{scan}.partial"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    return stage


def commit_scan(stage: str | os.PathLike, scan_dir: str | os.PathLike) -> None:
    """Put the complete ``stage`` in place of ``scan_dir`` (replacing an old one whole).

    Two renames: the old folder to ``.{scan}.old``, the stage to ``scan_dir``; then the old one
    is deleted. A crash in between leaves both complete sets under their hidden names, never a
    mix in ``scan_dir``.
    """
    stage, scan_dir = Path(stage), Path(scan_dir)
    old = scan_dir.parent / f".{scan_dir.name}.old"
    if old.exists():
        shutil.rmtree(old)
    if scan_dir.exists():
        os.replace(scan_dir, old)
    os.replace(stage, scan_dir)
    if old.exists():
        shutil.rmtree(old)


def write_manifest(scan_dir: str | os.PathLike, *, scan: str, weights: Mapping[str, Any],
                   digest: str, views: Mapping[int, Mapping], expected_views: Sequence[int],
                   settings: Mapping[str, Any] | None = None) -> dict:
    """Write ``scan_dir/manifest.json`` atomically and return it.

    Args:
      weights: the provenance of the weights (:func:`ctmvs_jax.weights.read_weights`; for random
        weights ``{"checkpoint": None, "random_weights": True, "seed": s}``).
      digest: :func:`config_digest` of the run.
      views: per view id the record :func:`write_view` returned.
      expected_views: the scan's reference views in the data (the set is complete when every
        one has a record).
      settings: the model / data settings, stored for reading (not compared).
    """
    sizes = {tuple(r["size"]) for r in views.values()}
    manifest = {
        "manifest_version": MANIFEST_VERSION, "scan": scan,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "weights": dict(weights), "config_digest": digest,
        "resolution": list(sizes.pop()) if len(sizes) == 1 else None,
        "expected_views": sorted(int(v) for v in expected_views),
        "views": {str(v): dict(views[v]) for v in sorted(views)},
        "complete": set(map(int, views)) >= set(map(int, expected_views)),
        "settings": dict(settings or {}),
    }
    write_json(Path(scan_dir) / MANIFEST_NAME, manifest, indent=1, default=str)
    return manifest


def read_manifest(scan_dir: str | os.PathLike) -> dict | None:
    """``scan_dir/manifest.json`` or None when absent; :class:`OutputsError` when unreadable."""
    path = Path(scan_dir) / MANIFEST_NAME
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise OutputsError(f"{path.resolve()}: unreadable manifest ({err})") from err
    if not isinstance(manifest, dict) or manifest.get("manifest_version") != MANIFEST_VERSION:
        raise OutputsError(f"{path.resolve()}: expected a manifest of version {MANIFEST_VERSION}")
    return manifest


def _views_text(views) -> str:
    return ", ".join(str(v) for v in sorted(views))


def verify_scan(scan_dir: str | os.PathLike, expected_views: Sequence[int]) -> dict:
    """The manifest of ``scan_dir`` after checking that its depth maps are one complete set.

    Refuses (:class:`OutputsError`, one line naming the views) a folder without a manifest, views
    of ``expected_views`` without outputs, depth maps the manifest does not list (another run's),
    and depth or confidence maps whose content differs from what the manifest recorded.
    """
    scan_dir = Path(scan_dir)
    hint = "run inference again into a new --out, or with --overwrite"
    manifest = read_manifest(scan_dir)
    if manifest is None and not written_views(scan_dir):
        raise OutputsError(f"{scan_dir.resolve()}: no depth maps to reuse (an earlier run's "
                           f"depth_est/ and {MANIFEST_NAME}); run inference first, without "
                           f"--skip-inference")
    if manifest is None:
        raise OutputsError(f"{scan_dir.resolve()}: no {MANIFEST_NAME}, so nothing says which run "
                           f"wrote these depth maps; {hint}")
    recorded = {int(v): r for v, r in manifest["views"].items()}
    on_disk = set(written_views(scan_dir))
    problems = []
    missing = sorted(set(expected_views) - (on_disk & set(recorded)))
    if missing:
        problems.append(f"missing views {_views_text(missing)}")
    extra = sorted(on_disk - set(recorded))
    if extra:
        problems.append(f"views {_views_text(extra)} not written by the run in {MANIFEST_NAME}")
    changed = []
    for view in sorted(on_disk & set(recorded)):
        name = f"{view:08d}.pfm"
        for folder, key in (("depth_est", "depth_sha256"), ("confidence", "confidence_sha256")):
            path = scan_dir / folder / name
            if not path.is_file() or _sha256(path) != recorded[view][key]:
                changed.append(view)
                break
    if changed:
        problems.append(f"views {_views_text(changed)} differ from what the run in "
                        f"{MANIFEST_NAME} wrote")
    if problems:
        raise OutputsError(f"{scan_dir.resolve()}: cannot reuse these depth maps: "
                           f"{'; '.join(problems)}; {hint}")
    return manifest

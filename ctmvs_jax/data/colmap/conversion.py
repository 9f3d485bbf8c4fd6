"""An undistorted COLMAP sparse model and its images -> the MVSNet scene layout that
:class:`~ctmvs_jax.data.datasets.MVSEvalDataset` loads (``dataset="general"``).

COLMAP puts the centre of the top-left pixel at ``(0.5, 0.5)``; the MVSNet files (and
:mod:`ctmvs_jax.data.cameras`) at ``(0, 0)``. The conversion subtracts 0.5 from the principal
point (``half_pixel=True``; ``--keep-principal-point`` copies it unchanged, as the official
``colmap2mvsnet.py`` does).

Conversion (:func:`convert`), one view per registered image, ordered by image name (or id)::

    OUT/images/{i:08}.jpg        JPEG sources copied byte for byte, others re-encoded
    OUT/cams/{i:08}_cam.txt      4-field depth line: depth_min interval num_depth depth_max
    OUT/pair.txt                 MVSNet view-selection score, best max_sources per view
    OUT/image_names.txt          line i: the COLMAP name of view i
    OUT/colmap_views.json        per view: name, image/camera id, points, depth range, fallback

Per view, the depth range spans the ``percentiles`` of the camera-z depths of the sparse points
the view observes (tracks and 2D-3D correspondences), after dropping isolated tails (at most
``outlier_tail`` of the points on each side, beyond a gap in log-depth wider than the spread of
the others: stray far or near points that wrong matches on repeated texture triangulate),
widened by ``margin`` (``lo * (1 - m)``,
``hi * (1 + m)``) and kept positive; a view observing fewer than ``min_points`` points gets the
range of all observations pooled, with a warning naming the image. ``interval =
(depth_max - depth_min) / (num_depth - 1)``, so the loader's sweep runs from depth_min to
depth_max. OUT is built in a temporary folder next to it and renamed at the end.

Units: those of the model. COLMAP's scale is arbitrary; ``scale_from_cameras=(A, B, D)``
rescales the model so that the centres of the cameras of images ``A`` and ``B`` are ``D`` apart
(e.g. millimetres), and the depth ranges, the cams and every cloud fused from them follow.

Only PINHOLE and SIMPLE_PINHOLE cameras are accepted (and perspective models whose distortion
parameters are all zero); run ``colmap image_undistorter`` on anything else first (the photos
path, :mod:`ctmvs_jax.data.colmap.sfm`, does).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import cameras as cam
from ..io import (Camera, MVSFormatError, PathLike, read_image, require_file, write_cam, write_image,
                  write_pair)
from .formats import read_model
from .model import (CAMERA_MODEL_IDS, CAMERA_MODELS, SIMPLE_FOCAL_MODELS, ColmapCamera,
                    ColmapModel, UnsupportedCameraError)

logger = logging.getLogger(__name__)

__all__ = ["pinhole_intrinsic", "observations", "observation_depths", "depth_ranges",
           "check_observations", "float32_pixel_error", "view_selection", "image_paths",
           "camera_distance_scale", "scaled_model", "ConversionResult", "convert",
           "check_output_folder", "temporary_sibling", "replace_folder"]


# ----------------------------------------------------------------------------------------------
# Conversion building blocks
# ----------------------------------------------------------------------------------------------

def pinhole_intrinsic(camera: ColmapCamera, source: PathLike | None = None,
                      half_pixel: bool = True) -> np.ndarray:
    """The MVSNet 3x3 intrinsic (float64) of a pinhole COLMAP camera.

    PINHOLE and SIMPLE_PINHOLE are accepted, and the perspective models with distortion
    (SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV, FOV) when every distortion parameter is zero.
    ``half_pixel`` moves the principal point from COLMAP's pixel convention to MVSNet's (-0.5).
    Anything else raises :class:`UnsupportedCameraError` naming the camera, its model and
    ``source`` (the cameras file).
    """
    model = CAMERA_MODELS[CAMERA_MODEL_IDS[camera.model]]
    where = f" in {Path(source).resolve()}" if source is not None else ""
    if model.distortion is None or np.any(camera.params[list(model.distortion)] != 0):
        what = ("a fisheye or spherical (non-perspective) projection" if model.distortion is None
                else f"distortion parameters {camera.params[list(model.distortion)].tolist()}")
        raise UnsupportedCameraError(
            f"camera {camera.id}{where} is {model.name} with {what}: only PINHOLE and "
            f"SIMPLE_PINHOLE cameras (undistorted images) can be converted. Undistort first: "
            f"'colmap image_undistorter --image_path IMAGES --input_path SPARSE --output_path "
            f"DENSE', then convert DENSE/sparse with DENSE/images")
    p = camera.params
    if model.name in SIMPLE_FOCAL_MODELS:
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    else:
        fx, fy, cx, cy = p[:4]
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise ValueError(f"camera {camera.id}{where} ({model.name}): expected finite positive "
                         f"focal lengths and a finite principal point, got fx {fx}, fy {fy}, "
                         f"cx {cx}, cy {cy}")
    shift = 0.5 if half_pixel else 0.0
    return np.array([[fx, 0.0, cx - shift], [0.0, fy, cy - shift], [0.0, 0.0, 1.0]])


def _lookup(sorted_keys: np.ndarray, values: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """``values[k]`` where ``sorted_keys[k] == query``, -1 where the query is not a key (int64)."""
    queries = np.asarray(queries, np.int64)
    if len(sorted_keys) == 0:
        return np.full(len(queries), -1, np.int64)
    at = np.minimum(np.searchsorted(sorted_keys, queries), len(sorted_keys) - 1)
    return np.where(sorted_keys[at] == queries, values[at], -1).astype(np.int64)


def observations(model: ColmapModel, image_ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Which views observe which points: ``(view [T], point [T])`` int64, unique pairs.

    ``view`` indexes ``image_ids``, ``point`` the rows of ``model.points``. The union of the
    points' tracks and the images' 2D-3D correspondences (they agree in a COLMAP model);
    references to unknown images or points are ignored.
    """
    pts = model.points
    ids = np.asarray(image_ids, np.int64)
    by_id = np.argsort(ids)
    views = [_lookup(ids[by_id], by_id, pts.track_image_ids)]
    rows = [pts.track_point_index]
    by_point = np.argsort(pts.ids)
    point_ids = pts.ids[by_point]
    for v, image_id in enumerate(image_ids):
        rows_v = _lookup(point_ids, by_point, model.images[image_id].point3d_ids)
        rows.append(rows_v)
        views.append(np.where(rows_v >= 0, v, -1))
    view, point = np.concatenate(views), np.concatenate(rows)
    keep = (view >= 0) & (point >= 0)
    span = max(len(pts), 1)
    keys = np.sort(view[keep] * span + point[keep])  # by view, then point
    keys = keys[np.concatenate([[True], keys[1:] != keys[:-1]])] if len(keys) else keys
    return keys // span, keys % span


def observation_depths(xyz: np.ndarray, extrinsics: np.ndarray, view: np.ndarray,
                       point: np.ndarray) -> np.ndarray:
    """Camera-z depth ``[T]`` of point ``xyz[point[t]]`` (``[P, 3]``) in view ``view[t]``
    (``extrinsics [V, 4, 4]`` world-to-camera)."""
    e = np.asarray(extrinsics, np.float64)[view]
    return np.einsum("tk,tk->t", e[:, 2, :3], np.asarray(xyz, np.float64)[point]) + e[:, 2, 3]


def _inliers(depths: np.ndarray, outlier_tail: float) -> np.ndarray:
    """``depths`` without isolated tails: on each side, at most ``outlier_tail`` of the points
    beyond a gap in log-depth wider than the log-depth spread of the rest (the core between the
    tails) are dropped. Wrong matches on repeated texture triangulate such stray far or near
    points; a continuous (even skewed) spread of depths is kept whole."""
    n = len(depths)
    k = int(outlier_tail * n)
    if k < 1 or n < 3 * k + 2:
        return depths
    logs = np.sort(np.log(depths))
    core = logs[n - 1 - k] - logs[k]
    lo, hi = 0, n
    upper = np.diff(logs[n - 1 - k:])  # gaps above the core, [k]
    if upper.size and upper.max() > core:
        hi = n - k + int(np.argmax(upper))
    lower = np.diff(logs[:k + 1])  # gaps below the core, [k]
    if lower.size and lower.max() > core:
        lo = int(np.argmax(lower)) + 1
    return np.exp(logs[lo:hi])


def _widened(depths: np.ndarray, percentiles: tuple[float, float], margin: float,
             outlier_tail: float) -> tuple[float, float]:
    lo, hi = np.percentile(_inliers(depths, outlier_tail), percentiles)
    lo, hi = lo * (1.0 - margin), hi * (1.0 + margin)
    lo = max(lo, 1e-3 * hi)  # strictly positive, whatever the margin
    if hi <= lo:  # a single depth with margin 0
        hi = lo * 1.001 + 1e-9
    return float(lo), float(hi)


def depth_ranges(depths: np.ndarray, view: np.ndarray, num_views: int,
                 percentiles: tuple[float, float] = (1.0, 99.0), margin: float = 0.1,
                 min_points: int = 20, names: Sequence[str] | None = None,
                 outlier_tail: float = 0.05):
    """Per-view depth ranges from the depths of the observed sparse points.

    Args:
      depths: ``[T]`` camera-z depth of each observation (non-positive and non-finite ones are
        ignored);
      view: int ``[T]`` the view of each; num_views: ``V``.
      percentiles: ``(low, high)`` in [0, 100]; margin: relative widening (``lo * (1 - m)``,
        ``hi * (1 + m)``); the result is clipped to stay positive.
      min_points: views with fewer observations get the range of all observations pooled, with
        a warning naming the image (``names[v]``).
      outlier_tail: before the percentiles, drop isolated tails of at most this fraction of the
        depths on each side (beyond a gap in log-depth wider than the spread of the rest; of the
        view, or of the pool); 0 keeps all.
    Returns:
      ``(depth_min [V], depth_max [V], fallback bool [V], counts int [V])``.
    """
    lo_p, hi_p = (float(p) for p in percentiles)
    if not 0.0 <= lo_p < hi_p <= 100.0:
        raise ValueError(f"depth_ranges: expected 0 <= low < high <= 100 percentiles, got {percentiles}")
    if margin < 0:
        raise ValueError(f"depth_ranges: expected a non-negative margin, got {margin}")
    depths, view = np.asarray(depths, np.float64), np.asarray(view, np.int64)
    front = np.isfinite(depths) & (depths > 0)
    depths, view = depths[front], view[front]
    if depths.size == 0:
        raise ValueError("depth_ranges: no sparse point lies in front of any camera; expected a "
                         "model with 3D points observed by the images")
    counts = np.bincount(view, minlength=num_views)
    global_range = _widened(depths, (lo_p, hi_p), margin, outlier_tail)
    order = np.argsort(view, kind="stable")
    groups = np.split(depths[order], np.cumsum(counts)[:-1])
    lo, hi = np.zeros(num_views), np.zeros(num_views)
    fallback = counts < max(min_points, 1)
    for v, group in enumerate(groups):
        if fallback[v]:
            name = names[v] if names is not None else f"view {v}"
            logger.warning("image %s observes %d sparse points (< %d): using the global depth "
                           "range %.6g-%.6g", name, counts[v], min_points, *global_range)
            lo[v], hi[v] = global_range
        else:
            lo[v], hi[v] = _widened(group, (lo_p, hi_p), margin, outlier_tail)
    return lo, hi, fallback, counts


def check_observations(depths: np.ndarray, view: np.ndarray, names: Sequence[str],
                       points_file: PathLike | str, num_points: int) -> None:
    """Refuse a model whose points no view sees in front of it (``depths [T]`` of the views
    ``view [T]`` of :func:`observations`), naming ``points_file``; warn naming the images that see
    most of their points behind them (COLMAP keeps none there: camera-to-world poses written
    where world-to-camera ones belong?)."""
    depths, view = np.asarray(depths, np.float64), np.asarray(view, np.int64)
    front = np.isfinite(depths) & (depths > 0)
    if not front.any():
        raise ValueError(f"{points_file}: {num_points} 3D points, {len(depths)} observations by "
                         f"the {len(names)} registered images, none in front of its camera; "
                         f"expected a model with triangulated points (for known poses: 'colmap "
                         f"point_triangulator')")
    behind = np.bincount(view[~front], minlength=len(names))
    total = np.bincount(view, minlength=len(names))
    bad = [names[v] for v in np.nonzero(behind * 2 > total)[0]]
    if bad:
        logger.warning("%d image(s) see most of their sparse points behind the camera (%s%s): "
                       "expected world-to-camera poses (COLMAP's QW..TZ); were camera-to-world "
                       "ones written?", len(bad), ", ".join(bad[:5]), " ..." if len(bad) > 5 else "")


def float32_pixel_error(intrinsics: np.ndarray, extrinsics: np.ndarray,
                        depth_min: np.ndarray) -> np.ndarray:
    """Per view, the order of the reprojection error (pixels, ``[V]``) that float32 cams cost
    at the view's nearest depth: ``focal * |t| * 2**-23 / depth_min``. The cams are written and
    loaded in float32; a world origin far from the scene (geo-referenced coordinates: UTM,
    ECEF) makes ``|t|`` large and its rounding visible."""
    focal = np.maximum(np.abs(intrinsics[:, 0, 0]), np.abs(intrinsics[:, 1, 1]))
    return focal * np.linalg.norm(extrinsics[:, :3, 3], axis=-1) * 2.0 ** -23 / depth_min


def view_selection(xyz: np.ndarray, view: np.ndarray, point: np.ndarray, centers: np.ndarray,
                   chunk_points: int = 4096) -> np.ndarray:
    """MVSNet view-selection scores ``[V, V]`` from sparse observations.

    :func:`ctmvs_jax.data.cameras.view_selection_scores` (exactly; the score is a sum over
    points) on the points seen by at least two views, in chunks of ``chunk_points`` points, each
    scored among only the views that observe its points: points are ordered by their first and
    last observing view, so a chunk involves few views of a large model.

    Args:
      xyz: ``[P, 3]`` points; view, point: int ``[T]`` observations (see :func:`observations`);
      centers: ``[V, 3]`` camera centres.
    """
    centers = np.asarray(centers, np.float64)
    view, point = np.asarray(view, np.int64), np.asarray(point, np.int64)
    num_views = len(centers)
    scores = np.zeros((num_views, num_views))
    counts = np.bincount(point, minlength=len(xyz))
    keep = counts[point] >= 2
    view, point = view[keep], point[keep]
    if not len(view):
        return scores
    first = np.full(len(xyz), num_views, np.int64)
    last = np.full(len(xyz), -1, np.int64)
    np.minimum.at(first, point, view)
    np.maximum.at(last, point, view)
    shared = np.nonzero(counts >= 2)[0]
    shared = shared[np.lexsort((shared, last[shared], first[shared]))]
    rank = np.empty(len(xyz), np.int64)
    rank[shared] = np.arange(len(shared))
    col = rank[point]
    order = np.argsort(col, kind="stable")
    col, view = col[order], view[order]
    bounds = np.searchsorted(col, np.arange(0, len(shared) + chunk_points, chunk_points))
    for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
        if a == b:
            continue
        start = k * chunk_points
        sub, local = np.unique(view[a:b], return_inverse=True)
        vis = np.zeros((len(sub), min(chunk_points, len(shared) - start)), bool)
        vis[local, col[a:b] - start] = True
        part = cam.view_selection_scores(xyz[shared[start:start + vis.shape[1]]], vis, centers[sub])
        scores[np.ix_(sub, sub)] += part
    return scores


# ----------------------------------------------------------------------------------------------
# Conversion
# ----------------------------------------------------------------------------------------------

def camera_distance_scale(model: ColmapModel, name_a: str, name_b: str, distance: float) -> float:
    """The factor that puts the centres of the cameras of images ``name_a`` and ``name_b``
    ``distance`` apart (a known baseline, e.g. in millimetres, for metric output)."""
    by_name = {image.name: image for image in model.images.values()}
    missing = [n for n in (name_a, name_b) if n not in by_name]
    if missing:
        raise ValueError(f"scale from cameras: image(s) {', '.join(map(repr, missing))} not "
                         f"registered in the model; expected two of: "
                         f"{', '.join(sorted(by_name)[:20])}{' ...' if len(by_name) > 20 else ''}")
    if not distance > 0:
        raise ValueError(f"scale from cameras: expected a positive distance, got {distance}")
    centers = cam.camera_centers(np.stack([by_name[n].extrinsic for n in (name_a, name_b)]))
    current = float(np.linalg.norm(centers[0] - centers[1]))
    if current <= 1e-12 * max(1.0, float(np.abs(centers).max())):
        raise ValueError(f"scale from cameras: images {name_a!r} and {name_b!r} have the same "
                         f"camera centre; choose two cameras apart")
    return float(distance) / current


def scaled_model(model: ColmapModel, scale: float) -> ColmapModel:
    """``model`` with the world scaled by ``scale`` (points and camera translations; rotations,
    intrinsics and keypoints unchanged)."""
    images = {i: dataclasses.replace(im, tvec=im.tvec * scale) for i, im in model.images.items()}
    points = dataclasses.replace(model.points, xyz=model.points.xyz * scale)
    return dataclasses.replace(model, images=images, points=points)


@dataclass
class ConversionResult:
    """What :func:`convert` wrote. Per view ``v`` (``V`` views, the output order):

    Attributes:
      out: the scene folder; names: COLMAP image names; image_ids: COLMAP image ids.
      depth_min, depth_max: float64 ``[V]``; fallback: bool ``[V]`` (global range used);
      num_points: int ``[V]`` observed points; pairs: the ``pair.txt`` entries;
      model_format: ``"text"`` or ``"binary"``; num_model_points: points in the model.
      scale: the factor applied to the model's world (1: COLMAP units).
    """

    out: Path
    names: list[str]
    image_ids: list[int]
    depth_min: np.ndarray
    depth_max: np.ndarray
    fallback: np.ndarray
    num_points: np.ndarray
    pairs: list
    model_format: str
    num_model_points: int
    scale: float = 1.0

    def summary(self) -> str:
        k = max((len(s) for _, s, _ in self.pairs), default=0)
        return (f"colmap -> mvsnet: {len(self.names)} views ({self.model_format} model, "
                f"{self.num_model_points} points, median {int(np.median(self.num_points))} per "
                f"view) -> {self.out}; depth {self.depth_min.min():.6g}-{self.depth_max.max():.6g}; "
                f"{int(self.fallback.sum())} view(s) on the global range; pair.txt with "
                f"{k} sources per view"
                + ("" if self.scale == 1.0 else f"; world scaled by {self.scale:.6g}"))


def _registered_order(model: ColmapModel, order: str) -> list[int]:
    if order not in ("name", "id"):
        raise ValueError(f"convert: order must be 'name' or 'id', got {order!r}")
    if not model.images:
        raise ValueError(f"{model.paths.get('images', 'model')}: no registered images to convert")
    key = (lambda i: (model.images[i].name, i)) if order == "name" else (lambda i: i)
    return sorted(model.images, key=key)


def _view_cameras(model: ColmapModel, image_ids: Sequence[int], half_pixel: bool):
    """``(intrinsics [V, 3, 3], extrinsics [V, 4, 4], sizes [(H, W)])`` float64, checking cameras."""
    source = model.paths.get("cameras")
    intr, extr, sizes = [], [], []
    for image_id in image_ids:
        image = model.images[image_id]
        if image.camera_id not in model.cameras:
            raise MVSFormatError(model.paths.get("images", "images"), None,
                                 f"image {image_id} ({image.name}) uses camera {image.camera_id}, "
                                 f"which is not in {source or 'the cameras'}")
        camera = model.cameras[image.camera_id]
        intr.append(pinhole_intrinsic(camera, source, half_pixel))
        extr.append(image.extrinsic)
        sizes.append((camera.height, camera.width))
    return np.stack(intr), np.stack(extr), sizes


def image_paths(images_dir: Path, names: Sequence[str]) -> list[Path]:
    """The file of each COLMAP image name under ``images_dir``, all checked before any is copied.

    A name with Windows separators (``cam0\\0001.png``, as models written on Windows may hold)
    that is not found as it is, is looked up with ``/``. Raises one ``FileNotFoundError``
    naming the folder, how many are missing and the first few.
    """
    paths, missing = [], []
    for name in names:
        path = images_dir / name
        if not path.is_file() and "\\" in name and (images_dir / name.replace("\\", "/")).is_file():
            path = images_dir / name.replace("\\", "/")
        paths.append(path)
        if not path.is_file():
            missing.append(name)
    if missing:
        raise FileNotFoundError(
            f"missing image(s): {len(missing)} of the {len(names)} the model names, expected "
            f"{', '.join(str((images_dir / n).resolve()) for n in missing[:3])}"
            f"{' ...' if len(missing) > 3 else ''} (the undistorted images of this model, at the "
            f"paths its image names give under {images_dir.resolve()})")
    return paths


def _copy_image(src: Path, dst: Path, size: tuple[int, int], jpeg_quality: int, camera_id: int) -> None:
    """JPEG: copy the bytes; anything else: decode and write JPEG. Checks the size (H, W)."""
    from PIL import Image

    src = require_file(src, "image")
    try:
        with Image.open(src) as im:
            width, height = im.size
    except OSError as err:
        raise MVSFormatError(src, None, f"expected an image PIL can read ({err})") from None
    if (height, width) != tuple(size):
        raise MVSFormatError(src, None, f"expected {size[1]}x{size[0]} (camera {camera_id}'s "
                                        f"WIDTHxHEIGHT), got {width}x{height}: are these the "
                                        f"undistorted images of this model?")
    if src.suffix.lower() in (".jpg", ".jpeg"):
        shutil.copyfile(src, dst)
    else:
        write_image(dst, read_image(src), jpeg_quality=jpeg_quality)


def check_output_folder(out: Path, overwrite: bool, inputs: Sequence[Path]) -> None:
    """Refuse a non-folder ``out``, a non-empty one unless ``overwrite``, and one holding an input."""
    for folder in inputs:
        if folder.resolve().is_relative_to(out.resolve()):
            raise ValueError(f"output folder {out.resolve()} contains the input {folder.resolve()}; "
                             f"choose another OUT")
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"output {out.resolve()} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"output folder {out.resolve()} is not empty; pass overwrite=True "
                              f"(--overwrite) to replace it")


def temporary_sibling(out: Path, tag: str = "tmp") -> Path:
    """A fresh temporary folder ``.{out.name}.{tag}-XXXX`` next to ``out`` (same file system:
    the final rename is atomic)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.{tag}-", dir=out.parent))


def replace_folder(tmp: Path, out: Path) -> None:
    """Move the finished ``tmp`` to ``out`` (an old ``out`` is removed only after the move)."""
    old = None
    if out.is_dir():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.replace(out, old / "old")
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def convert(sparse_dir: PathLike, images_dir: PathLike, out: PathLike, *, num_depth: int = 192,
            percentiles: tuple[float, float] = (1.0, 99.0), margin: float = 0.1,
            max_sources: int = 10, min_points: int = 20, order: str = "name",
            jpeg_quality: int = 95, half_pixel: bool = True, overwrite: bool = False,
            progress: bool = False, outlier_tail: float = 0.05,
            scale_from_cameras: tuple[str, str, float] | None = None) -> ConversionResult:
    """Convert an undistorted COLMAP sparse model and its images into an MVSNet scene folder.

    See the module docstring for the layout. ``out`` is built in a temporary folder next to it
    and renamed at the end, so a failure leaves ``out`` as it was; a non-empty ``out`` is only
    replaced with ``overwrite``. Load the result with
    ``MVSEvalDataset(DataConfig(dataset="general", root=out.parent, ...), scans=[out.name])``.

    Args:
      sparse_dir: the model folder (``.bin`` or ``.txt``); images_dir: the images its names
        are relative to.
      num_depth: the depth line's DEPTH_NUM; percentiles, margin, min_points: see
        :func:`depth_ranges`; max_sources: sources per view in ``pair.txt``.
      order: views by image ``"name"`` or ``"id"``; jpeg_quality: for re-encoded images.
      half_pixel: shift the principal point by -0.5 (COLMAP -> MVSNet pixel convention).
      progress: a tqdm bar over the images.
      outlier_tail: see :func:`depth_ranges`.
      scale_from_cameras: ``(image_a, image_b, distance)``: scale the world so that these two
        cameras' centres are ``distance`` apart (:func:`camera_distance_scale`); None keeps
        COLMAP's (arbitrary) units.
    """
    if num_depth < 2:
        raise ValueError(f"convert: expected num_depth >= 2, got {num_depth}")
    if max_sources < 1:
        raise ValueError(f"convert: expected max_sources >= 1, got {max_sources}")
    out, images_dir = Path(out), Path(images_dir)
    check_output_folder(out, overwrite, [Path(sparse_dir), images_dir])
    model = read_model(sparse_dir)
    scale = 1.0
    if scale_from_cameras is not None:
        scale = camera_distance_scale(model, *scale_from_cameras)
        model = scaled_model(model, scale)
    image_ids = _registered_order(model, order)
    names = [model.images[i].name for i in image_ids]
    intrinsics, extrinsics, sizes = _view_cameras(model, image_ids, half_pixel)
    sources = image_paths(images_dir, names)
    view, point = observations(model, image_ids)
    depths = observation_depths(model.points.xyz, extrinsics, view, point)
    check_observations(depths, view, names, model.paths.get("points3D", "points3D"),
                       len(model.points))
    lo, hi, fallback, counts = depth_ranges(depths, view, len(image_ids), percentiles, margin,
                                            min_points, names, outlier_tail)
    error = float32_pixel_error(intrinsics, extrinsics, lo)
    if error.max() > 0.1:
        logger.warning("the cams are float32 and the world origin is far from the cameras "
                       "(translations up to %.6g, depths from %.6g): up to ~%.2g px of rounding "
                       "(geo-referenced coordinates?); move the origin near the scene first, e.g. "
                       "'colmap model_transformer'", np.abs(extrinsics[:, :3, 3]).max(), lo.min(),
                       error.max())
    centers = cam.camera_centers(extrinsics)
    scores = view_selection(model.points.xyz, view, point, centers)
    pairs = cam.select_views(scores, max_sources, centers)

    tmp = temporary_sibling(out)
    try:
        (tmp / "images").mkdir()
        (tmp / "cams").mkdir()
        views = range(len(image_ids))
        if progress:
            from tqdm import tqdm

            views = tqdm(views, desc="colmap -> mvsnet", unit="image")
        for v in views:
            image = model.images[image_ids[v]]
            _copy_image(sources[v], tmp / "images" / f"{v:08d}.jpg", sizes[v],
                        jpeg_quality, image.camera_id)
            write_cam(tmp / "cams" / f"{v:08d}_cam.txt",
                      Camera(extrinsics[v], intrinsics[v], lo[v], (hi[v] - lo[v]) / (num_depth - 1),
                             num_depth=num_depth, depth_max=hi[v]))
        write_pair(tmp / "pair.txt", pairs)
        (tmp / "image_names.txt").write_text("".join(f"{n}\n" for n in names), encoding="utf-8")
        _write_views_json(tmp / "colmap_views.json", model, image_ids, lo, hi, fallback, counts,
                          dict(sparse_dir=str(Path(sparse_dir).resolve()),
                               images_dir=str(images_dir.resolve()), num_depth=num_depth,
                               percentiles=list(percentiles), margin=margin,
                               max_sources=max_sources, min_points=min_points, order=order,
                               half_pixel=half_pixel, outlier_tail=outlier_tail,
                               scale_from_cameras=(None if scale_from_cameras is None
                                                   else list(scale_from_cameras)),
                               scale=scale))
        replace_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ConversionResult(out, names, list(image_ids), lo, hi, fallback, counts, pairs,
                            model.format, len(model.points), scale)


def _write_views_json(path: Path, model: ColmapModel, image_ids, lo, hi, fallback, counts,
                      settings: dict) -> None:
    views = [{"view": v, "name": model.images[i].name, "image_id": int(i),
              "camera_id": model.images[i].camera_id, "num_points": int(counts[v]),
              "depth_min": float(lo[v]), "depth_max": float(hi[v]), "global_range": bool(fallback[v])}
             for v, i in enumerate(image_ids)]
    path.write_text(json.dumps({"model_format": model.format, "settings": settings,
                                "views": views}, indent=1), encoding="utf-8")

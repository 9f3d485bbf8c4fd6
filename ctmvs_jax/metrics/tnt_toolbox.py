"""The official Tanks-and-Temples evaluation protocol (numpy + scipy, no Open3D, no JAX).

What the T&T toolbox (``python_toolbox/evaluation``: ``run.py``, ``registration.py``,
``evaluation.py``, ``trajectory_io.py``) does for a training scene, in order, given the scene's
GT folder (``{scene}.ply``, ``{scene}.json``, ``{scene}_trans.txt``, ``{scene}_COLMAP_SfM.log``)
and the per-scene threshold ``tau`` (:data:`TNT_TRAINING_TAU`):

1. :func:`align_trajectory`: the reconstruction's camera centres against the COLMAP SfM camera
   centres mapped by ``trans`` (correspondence by index), a RANSAC similarity
   (:func:`ransac_similarity`: 0.2 inlier distance, 6 samples) -> ``T0``; without a usable log
   the evaluation starts from ``trans`` itself.
2. :func:`refine_registration`: three point-to-point ICPs with scale (:func:`icp_similarity`,
   convergence 1e-6 / 20 iterations) on the cropped clouds: voxel ``tau`` at ``80 tau``,
   voxel ``tau / 2`` at ``20 tau``, then all points (uniformly thinned above 4e6) at ``2 tau``.
3. :func:`evaluate_histo`: both clouds cropped and voxel-downsampled at ``tau / 2``,
   precision / recall / F at ``tau`` (strict ``<``) and the cumulative distance histograms.

:func:`evaluate_tnt_scene` reads the files and runs all three; :func:`tnt_toolbox_evaluate`
takes arrays. Differences from the toolbox (Open3D):

- RANSAC: deterministic (``seed``), batches of 6-point Umeyama fits scored on all
  correspondences, stopped early at 99.9% confidence as Open3D >= 0.12 does (at most 100000
  iterations), and the best model re-fitted on its inliers (Open3D keeps the sampled fit).
  Logs of more than 1600 frames (video trajectories with ``_mapping_reference.txt``) are not
  subsampled: the trajectories must correspond camera by camera.
- ICP: Open3D's loop (correspondences within the threshold, Umeyama with scale, stop when
  fitness and inlier RMSE change by less than 1e-6), with scipy's KD-tree; ties between equally
  near neighbours and float rounding can differ.
- The polygon test is matplotlib's ``Path.contains_points`` (Open3D: its own even-odd crossing
  test); they agree except for points exactly on the polygon's edges.
- No precision / recall coloured clouds and no PDF plots; the histograms are returned as arrays.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ctmvs_jax.atomic import atomic_write_bytes
from ctmvs_jax.ply import read_ply

from .neighbors import build_kdtree, finite_cloud, nearest_distances, spatial_order
from .tnt import apply_transform, fscore_from_distances, voxel_downsample

__all__ = [
    "TNT_TRAINING_TAU", "MAX_POINT_NUMBER", "TNTFormatError", "CropVolume", "read_crop_volume",
    "read_alignment", "read_trajectory", "write_trajectory", "camera_centres",
    "apply_transform", "estimate_similarity", "ransac_similarity", "ICPResult",
    "icp_similarity", "uniform_downsample", "align_trajectory", "refine_registration",
    "evaluate_histo", "tnt_toolbox_evaluate", "toolbox_files", "evaluate_tnt_scene",
]

#: ``run.py``'s ``scenes_tau_dict``: the threshold of each training scene (GT units, metres).
TNT_TRAINING_TAU = {"Barn": 0.01, "Caterpillar": 0.005, "Church": 0.025, "Courthouse": 0.025,
                    "Ignatius": 0.003, "Meetingroom": 0.01, "Truck": 0.005}
#: ``registration.py``: the last ICP thins clouds above this many points uniformly.
MAX_POINT_NUMBER = 4_000_000
_AXES = {"X": 0, "Y": 1, "Z": 2}


class TNTFormatError(ValueError):
    """A malformed T&T toolbox file; the message names the file and the field or line."""

    def __init__(self, path, message: str):
        self.path = os.fspath(path)
        super().__init__(f"{Path(path).resolve()}: {message}")


class CropVolume(NamedTuple):
    """Open3D's ``SelectionPolygonVolume``: points whose ``orthogonal_axis`` coordinate lies in
    ``[axis_min, axis_max]`` (inclusive) and whose two other coordinates lie inside the polygon
    (``bounding_polygon [K, 3]``, its orthogonal coordinate ignored)."""

    orthogonal_axis: str
    axis_min: float
    axis_max: float
    bounding_polygon: np.ndarray

    def contains(self, points) -> np.ndarray:
        """``[N]`` bool: which of ``points [N, 3]`` lie in the volume."""
        from matplotlib.path import Path as PolygonPath  # imported here: workers start fast

        points = np.asarray(points, np.float64).reshape(-1, 3)
        axis = _AXES[self.orthogonal_axis]
        plane = [k for k in range(3) if k != axis]
        t = points[:, axis]
        inside = (t >= self.axis_min) & (t <= self.axis_max)
        if inside.any():
            path = PolygonPath(np.asarray(self.bounding_polygon)[:, plane])
            inside[inside] = path.contains_points(points[inside][:, plane])
        return inside

    def crop(self, points) -> np.ndarray:
        """The points of ``points [N, 3]`` inside the volume, in their order."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        return points[self.contains(points)]


def read_crop_volume(path) -> CropVolume:
    """Read a crop file ``{scene}.json`` (Open3D's ``read_selection_polygon_volume``)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"crop file not found: {path.resolve()}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TNTFormatError(path, f"not a JSON file ({exc})") from None
    if not isinstance(data, dict):
        raise TNTFormatError(path, "expected a JSON object (a SelectionPolygonVolume)")
    if data.get("class_name", "SelectionPolygonVolume") != "SelectionPolygonVolume":
        raise TNTFormatError(path, f"class_name is {data['class_name']!r}, expected "
                                   f"'SelectionPolygonVolume'")
    for key in ("orthogonal_axis", "axis_min", "axis_max", "bounding_polygon"):
        if key not in data:
            raise TNTFormatError(path, f"no {key!r} field (a SelectionPolygonVolume has "
                                       f"orthogonal_axis, axis_min, axis_max, bounding_polygon)")
    axis = str(data["orthogonal_axis"]).upper()
    if axis not in _AXES:
        raise TNTFormatError(path, f"orthogonal_axis is {data['orthogonal_axis']!r}, expected "
                                   f"'X', 'Y' or 'Z'")
    try:
        lo, hi = float(data["axis_min"]), float(data["axis_max"])
    except (TypeError, ValueError):
        raise TNTFormatError(path, f"axis_min / axis_max must be numbers, got "
                                   f"{data['axis_min']!r} / {data['axis_max']!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise TNTFormatError(path, f"axis_min {lo} and axis_max {hi}: expected finite, min <= max")
    try:
        polygon = np.asarray(data["bounding_polygon"], np.float64)
    except (TypeError, ValueError):
        polygon = np.zeros((0, 0))
    if polygon.ndim != 2 or polygon.shape[1] != 3 or len(polygon) < 3 \
            or not np.isfinite(polygon).all():
        raise TNTFormatError(path, "bounding_polygon must be a list of at least 3 finite "
                                   "[x, y, z] points")
    return CropVolume(axis, lo, hi, polygon)


def read_alignment(path) -> np.ndarray:
    """Read ``{scene}_trans.txt``: the 4x4 similarity from the COLMAP SfM frame to the GT frame
    (``np.loadtxt`` as the toolbox)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"alignment file not found: {path.resolve()}")
    try:
        matrix = np.loadtxt(path, ndmin=2)
    except ValueError as exc:
        raise TNTFormatError(path, f"not a matrix of numbers ({exc})") from None
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
        raise TNTFormatError(path, f"expected a finite 4x4 matrix (4 lines of 4 numbers), got "
                                   f"shape {matrix.shape}")
    return matrix


def read_trajectory(path) -> np.ndarray:
    """Read a T&T ``.log`` trajectory (``trajectory_io.read_trajectory``): per camera a line of 3
    integers (``i i n``) and 4 lines of its 4x4 camera-to-world pose -> ``[N, 4, 4]``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file not found: {path.resolve()}")
    lines = [(i + 1, line) for i, line in enumerate(path.read_text().splitlines())
             if line.strip()]
    if len(lines) % 5:
        raise TNTFormatError(path, f"{len(lines)} non-empty lines, not a multiple of 5 (each "
                                   f"camera: a line 'i i n' and 4 lines of its 4x4 pose)")
    poses = np.empty((len(lines) // 5, 4, 4))
    for cam in range(len(poses)):
        lineno, text = lines[5 * cam]
        fields = text.split()
        if len(fields) != 3 or not all(f.lstrip("-").isdigit() for f in fields):
            raise TNTFormatError(path, f"line {lineno}: expected the 3 integers of camera {cam}'s "
                                       f"header, got {text.strip()!r}")
        for row in range(4):
            lineno, text = lines[5 * cam + 1 + row]
            try:
                values = [float(v) for v in text.split()]
            except ValueError:
                values = []
            if len(values) != 4 or not all(map(math.isfinite, values)):
                raise TNTFormatError(path, f"line {lineno}: expected row {row} of camera {cam}'s "
                                           f"pose (4 finite numbers), got {text.strip()!r}")
            poses[cam, row] = values
    return poses


def write_trajectory(path, poses) -> None:
    """Write camera-to-world ``poses [N, 4, 4]`` as a T&T ``.log`` (header ``i i 0``, as the
    toolbox's ``convert_to_logfile.py``), atomically."""
    poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    rows = []
    for i, pose in enumerate(poses):
        rows.append(f"{i} {i} 0")
        rows += [" ".join(f"{v:.12g}" for v in row) for row in pose]
    atomic_write_bytes(path, ("\n".join(rows) + "\n").encode())


def camera_centres(poses) -> np.ndarray:
    """The translations of camera-to-world ``poses [N, 4, 4]`` -> ``[N, 3]`` centres (the
    toolbox's ``convert_trajectory_to_pointcloud``)."""
    return np.asarray(poses, np.float64).reshape(-1, 4, 4)[:, :3, 3].copy()


def _umeyama(src: np.ndarray, dst: np.ndarray, with_scaling: bool = True) -> np.ndarray:
    """Batched least-squares similarity (Umeyama 1991): ``src, dst [B, K, 3]`` -> ``[B, 4, 4]``
    minimising ``sum |c R src + t - dst|^2``; degenerate sets (no spread) give NaN."""
    mu_s, mu_d = src.mean(1), dst.mean(1)
    xs, xd = src - mu_s[:, None], dst - mu_d[:, None]
    cov = np.einsum("bki,bkj->bij", xd, xs) / src.shape[1]
    u, d, vt = np.linalg.svd(cov)
    sign = np.ones_like(d)
    sign[:, 2] = np.where(np.linalg.det(u) * np.linalg.det(vt) < 0, -1.0, 1.0)
    rot = u @ (sign[:, :, None] * vt)
    var_s = (xs ** 2).sum((1, 2)) / src.shape[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = (d * sign).sum(1) / var_s if with_scaling else np.ones(len(src))
    scale = np.where(var_s > 0, scale, np.nan)
    out = np.zeros((len(src), 4, 4))
    out[:, :3, :3] = scale[:, None, None] * rot
    out[:, :3, 3] = mu_d - np.einsum("bij,bj->bi", out[:, :3, :3], mu_s)
    out[:, 3, 3] = 1.0
    return out


def estimate_similarity(source, target, with_scaling: bool = True) -> np.ndarray:
    """The 4x4 similarity ``T`` (scale, rotation, translation) minimising
    ``sum_i |T source_i - target_i|^2`` over corresponding rows of ``source, target [N, 3]``
    (Umeyama; Open3D's ``TransformationEstimationPointToPoint(with_scaling)``). Identity for
    fewer than 3 pairs or pairs with no spread (Open3D: identity for none)."""
    src = np.asarray(source, np.float64).reshape(-1, 3)
    dst = np.asarray(target, np.float64).reshape(-1, 3)
    if src.shape != dst.shape:
        raise ValueError(f"estimate_similarity: {len(src)} source and {len(dst)} target points")
    if len(src) < 3:
        return np.eye(4)
    out = _umeyama(src[None], dst[None], with_scaling)[0]
    return out if np.isfinite(out).all() else np.eye(4)


def ransac_similarity(source, target, threshold: float = 0.2, sample_size: int = 6,
                      max_iterations: int = 100_000, confidence: float = 0.999,
                      seed: int = 0, batch: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC similarity between corresponding ``source, target [N, 3]`` (Open3D's
    ``registration_ransac_based_on_correspondence`` with point-to-point-with-scale): models from
    ``sample_size`` random pairs, scored by the pairs within ``threshold`` after the transform
    (most inliers, then the lowest inlier RMSE), stopped when ``confidence`` is reached
    (``log(1 - confidence) / log(1 - fitness^sample_size)`` iterations, Open3D >= 0.12) or at
    ``max_iterations``; the best model is then re-fitted on its inliers. Deterministic for a
    ``seed``. Returns ``(transform [4, 4], inlier mask [N])``."""
    src = np.asarray(source, np.float64).reshape(-1, 3)
    dst = np.asarray(target, np.float64).reshape(-1, 3)
    n = len(src)
    if n != len(dst) or n < 3:
        raise ValueError(f"ransac_similarity: needs >= 3 corresponding pairs, got {n} source "
                         f"and {len(dst)} target points")
    k = min(sample_size, n)
    rng = np.random.default_rng(seed)
    batch = max(1, min(batch, 2_000_000 // n))
    best = (-1, math.inf, np.eye(4))
    done, needed = 0, max_iterations
    while done < min(needed, max_iterations):
        b = min(batch, max_iterations - done)
        picks = np.argpartition(rng.random((b, n)), k - 1, axis=1)[:, :k]
        models = _umeyama(src[picks], dst[picks])
        moved = np.einsum("bij,nj->bni", models[:, :3, :3], src) + models[:, None, :3, 3]
        err = np.linalg.norm(moved - dst, axis=2)
        inl = err < threshold                         # NaN models have no inliers
        count = inl.sum(1)
        rmse = np.sqrt(np.where(inl, err ** 2, 0).sum(1) / np.maximum(count, 1))
        top = np.lexsort((rmse, -count))[0]
        if (count[top], -rmse[top]) > (best[0], -best[1]):
            best = (int(count[top]), float(rmse[top]), models[top])
            fitness = best[0] / n
            needed = (0 if fitness >= 1 else math.inf if fitness == 0 else
                      math.ceil(math.log(1 - confidence) / math.log(1 - fitness ** k)))
        done += b
    transform = best[2]
    inliers = np.linalg.norm(apply_transform(transform, src) - dst, axis=1) < threshold
    if inliers.sum() >= 3:
        refit = estimate_similarity(src[inliers], dst[inliers])
        refit_inliers = np.linalg.norm(apply_transform(refit, src) - dst, axis=1) < threshold
        if refit_inliers.sum() >= inliers.sum():
            transform, inliers = refit, refit_inliers
    return transform, inliers


class ICPResult(NamedTuple):
    """One ICP run: the final ``transformation [4, 4]`` (composed with the initial one), the
    ``fitness`` (fraction of source points with a correspondence within the threshold) and
    ``inlier_rmse`` at it, the iterations run and the source / target sizes."""

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    iterations: int
    source_points: int
    target_points: int


def icp_similarity(source, target, threshold: float, init=None, max_iteration: int = 20,
                   relative_fitness: float = 1e-6, relative_rmse: float = 1e-6,
                   with_scaling: bool = True, workers: int = -1) -> ICPResult:
    """Point-to-point ICP (with scale by default), Open3D's ``registration_icp`` loop.

    The source is moved by ``init``; each iteration pairs every source point with its nearest
    target point closer than ``threshold``, fits the similarity of the pairs
    (:func:`estimate_similarity`), composes it (``T <- update @ T``) and stops when fitness and
    inlier RMSE both change by less than ``relative_fitness`` / ``relative_rmse`` (absolute
    changes, as Open3D) or after ``max_iteration``. Returns the :class:`ICPResult`, whose
    transformation includes ``init``.
    """
    src = finite_cloud(source, "source", "icp_similarity")
    tgt = finite_cloud(target, "target", "icp_similarity")
    transform = np.eye(4) if init is None else np.asarray(init, np.float64).reshape(4, 4)
    if len(src) == 0 or len(tgt) == 0:
        return ICPResult(transform, 0.0, 0.0, 0, len(src), len(tgt))
    src = apply_transform(transform, src[spatial_order(src)])   # coherent queries
    tree = build_kdtree(tgt)

    def correspond(points):
        dist, idx = tree.query(points, k=1, distance_upper_bound=threshold, workers=workers)
        ok = dist < threshold
        rmse = float(np.sqrt(np.mean(dist[ok] ** 2))) if ok.any() else 0.0
        return ok, idx, float(ok.mean()), rmse

    ok, idx, fitness, rmse = correspond(src)
    iterations = 0
    for iterations in range(1, max_iteration + 1):
        update = (estimate_similarity(src[ok], tgt[idx[ok]], with_scaling) if ok.any()
                  else np.eye(4))
        transform = update @ transform
        src = apply_transform(update, src)
        previous = (fitness, rmse)
        ok, idx, fitness, rmse = correspond(src)
        if (abs(previous[0] - fitness) < relative_fitness
                and abs(previous[1] - rmse) < relative_rmse):
            break
    return ICPResult(transform, fitness, rmse, iterations, len(src), len(tgt))


def uniform_downsample(points, max_points: int = MAX_POINT_NUMBER) -> np.ndarray:
    """Every ``round(N / max_points)``-th point when ``N > max_points`` (Open3D's
    ``uniform_down_sample`` as ``registration.py`` calls it), else all of them."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) <= max_points:
        return points
    return points[::int(round(len(points) / float(max_points)))]


def align_trajectory(centres, colmap_poses, trans, threshold: float = 0.2,
                     sample_size: int = 6, max_iterations: int = 100_000,
                     seed: int = 0) -> tuple[np.ndarray, dict]:
    """Step 1 of ``run.py`` (``registration.trajectory_alignment``): the reconstruction's camera
    ``centres [N, 3]`` against the centres of the COLMAP SfM ``colmap_poses [N, 4, 4]`` mapped
    by ``trans`` (COLMAP frame -> GT frame), camera ``i`` with camera ``i``, by
    :func:`ransac_similarity`. Returns ``(T0 [4, 4], info)``: the cameras and the inliers."""
    centres = np.asarray(centres, np.float64).reshape(-1, 3)
    reference = apply_transform(trans, camera_centres(colmap_poses))
    if len(centres) != len(reference):
        raise ValueError(f"align_trajectory: {len(centres)} cameras against {len(reference)} in "
                         f"the COLMAP log; they must correspond camera by camera")
    transform, inliers = ransac_similarity(centres, reference, threshold, sample_size,
                                           max_iterations, seed=seed)
    return transform, {"cameras": len(centres), "inliers": int(inliers.sum()), "seed": seed}


def refine_registration(source, gt_points, init, volume: CropVolume, tau: float,
                        max_iteration: int = 20, workers: int = -1) -> list[ICPResult]:
    """Step 2 of ``run.py``: three ICPs with scale, each from the previous transform: the cropped
    clouds voxel-downsampled at ``tau`` (threshold ``80 tau``), at ``tau / 2`` (``20 tau``),
    then uniformly thinned above 4e6 points (``2 tau``). The source is cropped after the
    current transform. Returns the three :class:`ICPResult` (the last holds the final
    transform)."""
    source = finite_cloud(source, "points", "refine_registration")
    gt = volume.crop(finite_cloud(gt_points, "gt_points", "refine_registration"))
    stages = ((lambda p: voxel_downsample(p, tau), 80 * tau),
              (lambda p: voxel_downsample(p, tau / 2), 20 * tau),
              (uniform_downsample, 2 * tau))
    results, transform = [], np.asarray(init, np.float64).reshape(4, 4)
    for thin, threshold in stages:
        src = thin(volume.crop(apply_transform(transform, source)))
        result = icp_similarity(src, thin(gt), threshold, max_iteration=max_iteration,
                                workers=workers)
        transform = result.transformation @ transform
        results.append(result._replace(transformation=transform))
    return results


def evaluate_histo(source, gt_points, transform, volume: CropVolume, tau: float,
                   voxel_size: float | None = None, plot_stretch: int = 5,
                   workers: int = -1) -> dict:
    """Step 3 of ``run.py`` (``evaluation.EvaluateHisto`` + ``get_f1_score_histo2``): the source
    moved by ``transform``, both clouds cropped and voxel-downsampled (``voxel_size``, default
    ``tau / 2``), nearest distances both ways, precision / recall / F at ``tau`` (strict
    ``<``) and the cumulative histograms of the distances over the bins
    ``np.arange(0, tau * plot_stretch, tau / 100)`` (``cum_source``: precision side,
    ``cum_target``: recall side; fractions of all points, so a curve may end below 1)."""
    voxel = tau / 2 if voxel_size is None else voxel_size
    src = finite_cloud(source, "points", "evaluate_histo")
    gt = finite_cloud(gt_points, "gt_points", "evaluate_histo")
    src = voxel_downsample(volume.crop(apply_transform(transform, src)), voxel)
    gt = voxel_downsample(volume.crop(gt), voxel)
    cap = tau * plot_stretch          # beyond the last bin: the counts do not change
    d_src = nearest_distances(src, gt, cap, workers) if len(gt) else np.full(len(src), cap)
    d_gt = nearest_distances(gt, src, cap, workers) if len(src) else np.full(len(gt), cap)
    score = fscore_from_distances(d_src, d_gt, tau)
    bins = np.arange(0, tau * plot_stretch, tau / 100)
    histos = {}
    for side, dist in (("source", d_src), ("target", d_gt)):
        hist, edges = np.histogram(dist, bins)
        histos[f"edges_{side}"] = edges
        histos[f"cum_{side}"] = np.cumsum(hist) / max(len(dist), 1)
    return {**score._asdict(), "tau": tau, "voxel_size": voxel, "source_points": len(src),
            "gt_points": len(gt), **histos}


def tnt_toolbox_evaluate(points, gt_points, volume: CropVolume, trans, tau: float,
                         centres=None, colmap_poses=None, seed: int = 0,
                         workers: int = -1) -> dict:
    """The whole protocol on arrays: :func:`align_trajectory` when both ``centres`` (the
    reconstruction's camera centres, ``[N, 3]``) and ``colmap_poses`` (``[N, 4, 4]``) are given
    with the same N (else the start is ``trans``), :func:`refine_registration`,
    :func:`evaluate_histo`. Returns precision, recall, fscore, tau, ``alignment`` (what gave
    the start), ``initial_transform``, ``transform`` (final), ``icp`` (fitness / RMSE /
    iterations per stage), the point counts and ``histograms``."""
    trans = np.asarray(trans, np.float64).reshape(4, 4)
    info: dict = {}
    if colmap_poses is None:
        start, alignment = trans, "trans.txt (step 1 skipped: no COLMAP SfM log)"
    elif centres is None:
        start, alignment = trans, "trans.txt (step 1 skipped: no camera trajectory of ours)"
    elif len(np.reshape(centres, (-1, 3))) != len(np.reshape(colmap_poses, (-1, 4, 4))):
        start = trans
        alignment = (f"trans.txt (step 1 skipped: {len(np.reshape(centres, (-1, 3)))} cameras "
                     f"against {len(np.reshape(colmap_poses, (-1, 4, 4)))} in the COLMAP log)")
    else:
        start, info = align_trajectory(centres, colmap_poses, trans, seed=seed)
        alignment = (f"trajectory RANSAC ({info['inliers']} of {info['cameras']} cameras within "
                     f"0.2)")
    stages = refine_registration(points, gt_points, start, volume, tau, workers=workers)
    final = stages[-1].transformation
    result = evaluate_histo(points, gt_points, final, volume, tau, workers=workers)
    histograms = {k: result.pop(k) for k in ("edges_source", "cum_source", "edges_target",
                                             "cum_target")}
    return {**result, "protocol": "T&T toolbox (crop, trajectory alignment, 3x ICP)",
            "alignment": alignment, "trajectory": info, "initial_transform": start,
            "transform": final, "scale": float(np.cbrt(np.linalg.det(final[:3, :3]))),
            "icp": [{"fitness": r.fitness, "inlier_rmse": r.inlier_rmse,
                     "iterations": r.iterations, "source_points": r.source_points,
                     "target_points": r.target_points} for r in stages],
            "histograms": histograms}


def toolbox_files(gt_dir, scene: str) -> dict[str, Path] | None:
    """The toolbox files of ``scene`` in ``gt_dir``: ``gt``, ``crop``, ``trans`` and ``log``
    (None when ``{scene}_COLMAP_SfM.log`` is missing); None unless the GT cloud, the crop file
    and the alignment all exist."""
    gt_dir = Path(gt_dir)
    files = {"gt": gt_dir / f"{scene}.ply", "crop": gt_dir / f"{scene}.json",
             "trans": gt_dir / f"{scene}_trans.txt", "log": gt_dir / f"{scene}_COLMAP_SfM.log"}
    if not all(files[k].is_file() for k in ("gt", "crop", "trans")):
        return None
    if not files["log"].is_file():
        files["log"] = None
    return files


def evaluate_tnt_scene(points, gt_dir, scene: str, tau: float | None = None, centres=None,
                       seed: int = 0, workers: int = -1) -> dict:
    """:func:`tnt_toolbox_evaluate` with the files of :func:`toolbox_files` (``points [N, 3]``:
    the reconstruction; ``centres``: its camera centres in view order, or None). ``tau``
    defaults to :data:`TNT_TRAINING_TAU`. The result also names the files used."""
    files = toolbox_files(gt_dir, scene)
    if files is None:
        raise FileNotFoundError(f"evaluate_tnt_scene: {Path(gt_dir).resolve()} lacks one of "
                                f"{scene}.ply, {scene}.json, {scene}_trans.txt")
    if tau is None:
        if scene not in TNT_TRAINING_TAU:
            raise ValueError(f"evaluate_tnt_scene: no tau given and {scene!r} is not a training "
                             f"scene ({', '.join(TNT_TRAINING_TAU)})")
        tau = TNT_TRAINING_TAU[scene]
    volume = read_crop_volume(files["crop"])
    trans = read_alignment(files["trans"])
    colmap = read_trajectory(files["log"]) if files["log"] is not None else None
    result = tnt_toolbox_evaluate(points, read_ply(files["gt"])[0], volume, trans, tau,
                                  centres=centres, colmap_poses=colmap, seed=seed,
                                  workers=workers)
    result["files"] = {k: None if v is None else os.fspath(v) for k, v in files.items()}
    return result

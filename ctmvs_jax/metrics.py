"""Point-cloud and depth-map metrics: the DTU protocol, Tanks-and-Temples F-score, depth errors.

DTU (:func:`dtu_evaluate`) reproduces the official MATLAB evaluation (``BaseEvalMain_web.m`` ->
``PointCompareMain.m`` -> ``MaxDistCP.m``, ``reducePts_haa.m``; statistics as
``ComputeStat_web.m``):

1. the reconstruction is thinned to a minimum point distance of 0.2 mm by the random-order
   greedy rule of ``reducePts_haa`` (:func:`reduce_points`; the GT ``stl*_total.ply`` clouds
   are already thinned and are not reduced again);
2. nearest-neighbour distances data -> GT and GT -> data with a KD-tree, searched up to 60 mm
   (``MaxDist=60`` in ``PointCompareMain``); points outside the bounding box ``BB`` get 60;
3. accuracy uses the data points inside ``ObsMask`` (voxel grid from ``BB`` with resolution
   ``Res``, MATLAB's 1-based ``round((Q - BB(1,:)) / Res + 1)``), completeness the GT points
   above ``Plane`` (``P' * [Q; 1] > 0``);
4. distances of 20 mm or more are discarded as outliers (``Dstl(Dstl < MaxDist)``,
   ``MaxDist=20``), then mean and median; overall = (accuracy + completeness) / 2.

When no ObsMask is given (synthetic scenes) the mask is the bounding box: ``bounding_box`` or
the GT cloud's axis-aligned box grown by ``bb_margin`` (10, as in ``ObsMask*_10``). The MATLAB
code's ``randperm`` stream cannot be reproduced; :func:`reduce_points` is seeded instead.

Units are those of the clouds (mm for DTU).
"""

from __future__ import annotations

import concurrent.futures
import json
import math
import multiprocessing
import os
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping, NamedTuple, Sequence

import numpy as np
from scipy.spatial import cKDTree

from ctmvs_jax.atomic import atomic_write_bytes

DTU_TEST_SCANS: tuple[int, ...] = (1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62,
                                   75, 77, 110, 114, 118)
"""The 22 DTU evaluation scans (``UsedSets`` of ``BaseEvalMain_web.m``)."""


# --------------------------------------------------------------------------------------------
# Files (no JAX here, so that evaluation workers start fast)
# --------------------------------------------------------------------------------------------


def dtu_ply_name(scan: int) -> str:
    """The official DTU naming the MATLAB evaluation expects: ``mvsnet{scan:03}_l3.ply``."""
    return f"mvsnet{int(scan):03d}_l3.ply"


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a PLY point cloud (or a mesh's vertices) with trimesh -> (``[P, 3]`` float64
    points, ``[P, 3]`` uint8 colours or None)."""
    import trimesh

    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"read_ply: {path} does not exist")
    geometry = trimesh.load(path, process=False)
    if isinstance(geometry, trimesh.Scene) and not geometry.geometry:
        return np.zeros((0, 3), np.float64), None  # a valid PLY with no vertices (e.g. fusion kept none)
    if not hasattr(geometry, "vertices"):
        raise ValueError(f"read_ply: {path} holds no vertices (got {type(geometry).__name__})")
    vertices = np.asarray(geometry.vertices, np.float64).reshape(-1, 3)
    colors = None
    for candidate in (getattr(getattr(geometry, "visual", None), "vertex_colors", None),
                      getattr(geometry, "colors", None)):
        candidate = None if candidate is None else np.asarray(candidate)
        if candidate is not None and candidate.ndim == 2 and len(candidate) == len(vertices) > 0:
            colors = candidate[:, :3].astype(np.uint8)
            break
    return vertices, colors


# --------------------------------------------------------------------------------------------
# Thinning and nearest neighbours
# --------------------------------------------------------------------------------------------


def _kdtree(points: np.ndarray) -> cKDTree:
    # sliding-midpoint trees build several times faster on big clouds; queries stay exact
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


# 5-bit value -> its bits spread to every third position (a 15-bit Morton code from 3 axes)
_MORTON_LUT = np.array([sum(((v >> b) & 1) << (3 * b) for b in range(5)) for v in range(32)],
                       np.uint16)


def spatial_order(points: np.ndarray) -> np.ndarray:
    """Permutation sorting ``[N, 3]`` points along a Morton (Z-order) curve of a 32^3 grid
    (a 16-bit key, so numpy's stable argsort is a linear-time radix sort); points keep their
    input order within a cell. KD-tree queries in this order touch memory coherently."""
    points = np.asarray(points)
    if len(points) < 2:
        return np.arange(len(points))
    lo = points.min(0)
    scale = 31.0 / max(float((points.max(0) - lo).max()), 1e-12)
    cells = np.clip((points - lo) * scale, 0, 31).astype(np.uint8)
    code = (_MORTON_LUT[cells[:, 0]] | (_MORTON_LUT[cells[:, 1]] << 1)
            | (_MORTON_LUT[cells[:, 2]] << 2))
    return np.argsort(code, kind="stable")


def _query_nearest(tree: cKDTree, query: np.ndarray, upper: float, workers: int = -1,
                   presorted: bool = False) -> np.ndarray:
    """Nearest-neighbour distances of ``query`` (any order), queried in Morton order."""
    if presorted:
        return tree.query(query, k=1, distance_upper_bound=upper, workers=workers)[0]
    order = spatial_order(query)
    dist = np.empty(len(query))
    dist[order] = tree.query(query[order], k=1, distance_upper_bound=upper, workers=workers)[0]
    return dist


def reduce_points(points, min_dist: float = 0.2, seed: int | None = 0, order=None,
                  chunk_size: int = 8_000_000, return_mask: bool = False):
    """Random-order greedy thinning (``reducePts_haa.m``).

    Visit the points in a random order; a point that is still kept removes every other point
    within ``min_dist`` (inclusive, as MATLAB's ``rangesearch``). The result has no two points
    within ``min_dist`` and every removed point lies within ``min_dist`` of a kept one.

    The sequential rule is evaluated without a per-point loop. Points are handled in
    visiting-order chunks: a chunk's points first lose to the kept points of earlier chunks
    (one nearest-neighbour query against them), then the chunk is resolved in rounds where
    every undecided point with no undecided earlier-visited neighbour is kept and removes its
    later-visited neighbours. This fixpoint is exactly the sequential greedy result; the
    number of rounds grows like log n for a random order. Neighbour searches run on the
    points sorted along a Morton curve (cache-friendly); the visiting order is independent.

    Args:
      points: ``[N, 3]``.
      min_dist: minimum distance between kept points (0 or less: no thinning).
      seed: seed of the random order (ignored when ``order`` is given).
      order: optional permutation ``[N]``: ``order[k]`` is the k-th visited point (MATLAB's
        ``RandOrd``).
      chunk_size: points per chunk (bounds the neighbour-pair memory, ~50 bytes per point).
      return_mask: also return the ``[N]`` bool keep mask.
    Returns:
      ``[M, 3]`` kept points in their input order (and the mask if ``return_mask``).
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    keep_sorted, sort = _reduce_sorted(points, min_dist, seed, order, chunk_size)
    keep = np.empty(len(points), bool)
    keep[sort] = keep_sorted
    return (points[keep], keep) if return_mask else points[keep]


def _reduce_sorted(points, min_dist, seed, order, chunk_size):
    """:func:`reduce_points` on the Morton-sorted points -> (keep mask in sorted order, sort)."""
    n = len(points)
    sort = spatial_order(points)
    if n == 0 or min_dist <= 0:
        return np.ones(n, bool), sort
    if order is None:
        order = np.random.default_rng(seed).permutation(n)
    order = np.asarray(order, np.int64).reshape(-1)
    if (order.shape != (n,) or order.min() < 0 or order.max() >= n
            or not np.all(np.bincount(order, minlength=n) == 1)):
        raise ValueError(f"reduce_points: order must be a permutation of 0..{n - 1}")
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    pts, rank = points[sort], rank[sort]
    keep = np.zeros(n, bool)
    for start in range(0, n, chunk_size):
        stop = min(start + chunk_size, n)
        idx = np.arange(n) if stop - start == n else np.flatnonzero((rank >= start) & (rank < stop))
        removed = np.zeros(len(idx), bool)
        if start > 0 and keep.any():           # kept points of earlier chunks win
            dist = _query_nearest(_kdtree(pts[keep]), pts[idx], np.nextafter(min_dist, np.inf),
                                  presorted=True)
            removed = dist <= min_dist
        keep[idx] = _greedy_rounds(pts[idx], rank[idx], removed, min_dist)
    return keep, sort


def _greedy_rounds(pts: np.ndarray, rank: np.ndarray, removed: np.ndarray,
                   min_dist: float) -> np.ndarray:
    """Greedy decisions for points visited in ``rank`` order, some already ``removed``."""
    pairs = _kdtree(pts).query_pairs(min_dist, output_type="ndarray")
    a, b = pairs[:, 0], pairs[:, 1]
    first = rank[a] < rank[b]
    lo, hi = np.where(first, a, b), np.where(first, b, a)   # lo is visited before hi
    del pairs, a, b, first
    undecided = ~removed
    keep = np.zeros(len(pts), bool)
    while undecided.any():
        live = undecided[lo] & undecided[hi]
        lo, hi = lo[live], hi[live]
        blocked = np.zeros(len(pts), bool)
        blocked[hi] = True                     # an undecided earlier neighbour exists
        selected = undecided & ~blocked
        keep |= selected
        undecided &= ~selected
        undecided[hi[selected[lo]]] = False    # later neighbours of kept points are removed
    return keep


def nearest_distances(query, reference, max_dist: float = math.inf, workers: int = -1,
                      tree: cKDTree | None = None) -> np.ndarray:
    """Distance from each ``query [N, 3]`` point to its nearest ``reference [M, 3]`` point,
    capped at ``max_dist`` (KD-tree, searched only up to ``max_dist``)."""
    query = np.asarray(query, np.float64).reshape(-1, 3)
    if len(query) == 0:
        return np.zeros(0)
    if tree is None:
        reference = np.asarray(reference, np.float64).reshape(-1, 3)
        if len(reference) == 0:
            return np.full(len(query), max_dist)
        tree = _kdtree(reference)
    return np.minimum(_query_nearest(tree, query, max_dist, workers), max_dist)


# --------------------------------------------------------------------------------------------
# DTU
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DTUSampleSet:
    """The official per-scan evaluation data (``SampleSet/MVS Data/ObsMask``).

    Attributes:
      obs_mask: ``[X, Y, Z]`` bool observability mask (MATLAB index order).
      bounding_box: ``[2, 3]`` min / max corner (``BB``).
      resolution: voxel size of ``obs_mask`` (``Res``).
      plane: ``[4]`` ground plane ``P``; GT points with ``P . [x, 1] > 0`` count.
    """

    obs_mask: np.ndarray
    bounding_box: np.ndarray
    resolution: float
    plane: np.ndarray


def _load_mat_fields(path: str, fields: Sequence[str]) -> dict[str, np.ndarray]:
    from scipy.io import loadmat

    if not os.path.exists(path):
        raise FileNotFoundError(f"DTU sample set: {path} not found")
    try:
        data = loadmat(path)
    except Exception as err:  # scipy raises several types for corrupt / v7.3 files
        raise ValueError(f"DTU sample set: cannot read {path} with scipy.io.loadmat ({err}); "
                         f"expected a MATLAB v5 .mat file with fields {list(fields)}") from err
    missing = [f for f in fields if f not in data]
    if missing:
        present = sorted(k for k in data if not k.startswith("__"))
        raise ValueError(f"DTU sample set: {path} has no field {missing[0]!r} (expected fields "
                         f"{list(fields)}, found {present})")
    return {f: data[f] for f in fields}


def load_dtu_sample_set(root: str | os.PathLike, scan: int, margin: int = 10) -> DTUSampleSet:
    """Read ``root/ObsMask/ObsMask{scan}_{margin}.mat`` (``ObsMask``, ``BB``, ``Res``) and
    ``root/ObsMask/Plane{scan}.mat`` (``P``); ``root`` is the SampleSet's ``MVS Data`` folder."""
    root = os.fspath(root)
    mask_path = os.path.join(root, "ObsMask", f"ObsMask{int(scan)}_{int(margin)}.mat")
    plane_path = os.path.join(root, "ObsMask", f"Plane{int(scan)}.mat")
    mask_data = _load_mat_fields(mask_path, ("ObsMask", "BB", "Res"))
    plane_data = _load_mat_fields(plane_path, ("P",))
    obs_mask = np.asarray(mask_data["ObsMask"]).astype(bool)
    if obs_mask.ndim != 3:
        raise ValueError(f"DTU sample set: {mask_path} field 'ObsMask' must be a 3-D array, got "
                         f"shape {obs_mask.shape}")
    bb = np.asarray(mask_data["BB"], np.float64)
    if bb.shape != (2, 3):
        raise ValueError(f"DTU sample set: {mask_path} field 'BB' must be 2x3 (min; max corner), "
                         f"got shape {bb.shape}")
    res = np.asarray(mask_data["Res"], np.float64).reshape(-1)
    if res.size != 1 or not res[0] > 0:
        raise ValueError(f"DTU sample set: {mask_path} field 'Res' must be one positive number, "
                         f"got {res}")
    plane = np.asarray(plane_data["P"], np.float64).reshape(-1)
    if plane.size != 4:
        raise ValueError(f"DTU sample set: {plane_path} field 'P' must have 4 entries, got "
                         f"shape {np.shape(plane_data['P'])}")
    return DTUSampleSet(obs_mask, bb, float(res[0]), plane)


def load_dtu_gt_points(root: str | os.PathLike, scan: int) -> np.ndarray:
    """The structured-light GT ``root/Points/stl/stl{scan:03}_total.ply`` -> ``[N, 3]``."""
    path = os.path.join(os.fspath(root), "Points", "stl", f"stl{int(scan):03d}_total.ply")
    if not os.path.exists(path):
        raise FileNotFoundError(f"DTU GT points: {path} not found (expected the SampleSet 'MVS "
                                f"Data/Points/stl' clouds)")
    return read_ply(path)[0]


def _capped_distances(query: np.ndarray, reference: np.ndarray, cap: float, workers: int):
    """Nearest distances for Morton-sorted clouds, capped at ``cap`` (MaxDistCP's 60 mm)."""
    if len(query) == 0:
        return np.zeros(0)
    if len(reference) == 0:
        return np.full(len(query), cap)
    dist = _query_nearest(_kdtree(reference), query, cap, workers, presorted=True)
    return np.minimum(dist, cap)


def _inside_box(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    return np.all((points >= box[0]) & (points < box[1]), axis=1)


def obs_mask_lookup(points: np.ndarray, obs_mask: np.ndarray, bounding_box: np.ndarray,
                    resolution: float) -> np.ndarray:
    """``[N]`` bool: points whose ObsMask voxel is set (MATLAB ``round((Q - BB(1,:)) / Res + 1)``,
    round half away from zero, 1-based, out-of-grid = False)."""
    t = (np.asarray(points, np.float64) - bounding_box[0]) / resolution + 1.0
    idx = np.where(t >= 0, np.floor(t + 0.5), np.ceil(t - 0.5)).astype(np.int64) - 1
    shape = np.array(obs_mask.shape)
    inside = np.all((idx >= 0) & (idx < shape), axis=1)
    result = np.zeros(len(idx), bool)
    ii = idx[inside]
    result[inside] = obs_mask[ii[:, 0], ii[:, 1], ii[:, 2]]
    return result


def _stats(values: np.ndarray) -> tuple[float, float]:
    if len(values) == 0:
        return math.nan, math.nan
    return float(np.mean(values)), float(np.median(values))


def dtu_evaluate(points, gt_points, obs_mask=None, plane=None, bounding_box=None,
                 resolution: float | None = None, *, min_dist: float = 0.2,
                 max_dist: float = 20.0, search_dist: float = 60.0, reduce: bool = True,
                 seed: int | None = 0, bb_margin: float = 10.0, workers: int = -1) -> dict:
    """The DTU point-cloud evaluation of one scan (see the module docstring).

    Args:
      points: ``[N, 3]`` reconstruction; gt_points: ``[M, 3]`` GT (not thinned here).
      obs_mask: ``[X, Y, Z]`` bool ObsMask (needs ``bounding_box`` and ``resolution``), or None
        for a bounding-box mask.
      plane: ``[4]`` ground plane, or None (every GT point counts for completeness).
      bounding_box: ``[2, 3]``; None = GT box grown by ``bb_margin``.
      min_dist: thinning distance (0.2 mm); ``reduce=False`` skips thinning.
      max_dist: outlier threshold; distances ``>= max_dist`` are discarded (20 mm).
      search_dist: KD-tree search radius and the value given to points outside the box (60).
      seed: thinning order seed.
      workers: KD-tree query threads (-1 = all cores).
    Returns:
      dict with ``accuracy`` / ``acc_median`` (data -> GT), ``completeness`` / ``comp_median``
      (GT -> data), ``overall`` / ``overall_median`` (means of the two), and counts:
      ``n_points`` (input), ``n_reduced``, ``n_data_in_mask``, ``n_acc`` (used for accuracy),
      ``n_gt``, ``n_gt_above_plane``, ``n_comp``.
    """
    data = np.asarray(points, np.float64).reshape(-1, 3)
    gt = np.asarray(gt_points, np.float64).reshape(-1, 3)
    if len(gt) == 0:
        raise ValueError("dtu_evaluate: gt_points is empty")
    n_input = len(data)
    # thin, and keep everything in Morton order (faster KD-trees; the metrics ignore order)
    if reduce and min_dist > 0:
        keep, sort = _reduce_sorted(data, min_dist, seed, None, 8_000_000)
        data = data[sort][keep]
    else:
        data = data[spatial_order(data)]
    gt = gt[spatial_order(gt)]
    if bounding_box is None:
        if obs_mask is not None:
            raise ValueError("dtu_evaluate: obs_mask needs its bounding_box (BB) and resolution (Res)")
        bounding_box = np.stack([gt.min(0) - bb_margin, gt.max(0) + bb_margin])
    bounding_box = np.asarray(bounding_box, np.float64).reshape(2, 3)

    d_data = _capped_distances(data, gt, search_dist, workers)
    d_data[~_inside_box(data, bounding_box)] = search_dist
    d_gt = _capped_distances(gt, data, search_dist, workers)
    d_gt[~_inside_box(gt, bounding_box)] = search_dist

    if obs_mask is not None:
        if resolution is None:
            raise ValueError("dtu_evaluate: obs_mask needs resolution (Res)")
        in_mask = obs_mask_lookup(data, np.asarray(obs_mask, bool), bounding_box, float(resolution))
    else:
        in_mask = _inside_box(data, bounding_box)
    if plane is not None:
        plane = np.asarray(plane, np.float64).reshape(4)
        above = gt @ plane[:3] + plane[3] > 0
    else:
        above = np.ones(len(gt), bool)

    acc = d_data[in_mask]
    acc = acc[acc < max_dist]
    comp = d_gt[above]
    comp = comp[comp < max_dist]
    accuracy, acc_median = _stats(acc)
    completeness, comp_median = _stats(comp)
    return {
        "accuracy": accuracy,
        "completeness": completeness,
        "overall": (accuracy + completeness) / 2.0,
        "acc_median": acc_median,
        "comp_median": comp_median,
        "overall_median": (acc_median + comp_median) / 2.0,
        "n_points": int(n_input),
        "n_reduced": int(len(data)),
        "n_data_in_mask": int(in_mask.sum()),
        "n_acc": int(len(acc)),
        "n_gt": int(len(gt)),
        "n_gt_above_plane": int(above.sum()),
        "n_comp": int(len(comp)),
    }


def _evaluate_one_scan(job: tuple) -> tuple[int, dict]:
    scan, ply_path, dataset_root, kwargs = job
    points = read_ply(ply_path)[0]
    sample = load_dtu_sample_set(dataset_root, scan)
    gt = load_dtu_gt_points(dataset_root, scan)
    result = dtu_evaluate(points, gt, sample.obs_mask, sample.plane, sample.bounding_box,
                          sample.resolution, **kwargs)
    result["ply"] = os.fspath(ply_path)
    return scan, result


def evaluate_dtu_scans(ply_dir: str | os.PathLike, dataset_root: str | os.PathLike,
                       scans: Iterable[int] = DTU_TEST_SCANS,
                       ply_name: Callable[[int], str] | None = None,
                       max_workers: int | None = None, executor: str = "process",
                       verbose: bool = True, **eval_kwargs) -> dict[int, dict]:
    """Evaluate several DTU scans in parallel.

    Args:
      ply_dir: folder with the fused clouds (``mvsnet{scan:03}_l3.ply`` by default).
      dataset_root: the SampleSet ``MVS Data`` folder (``ObsMask/``, ``Points/stl/``).
      scans: scan numbers (default: the 22 test scans).
      ply_name: scan -> file name (default :func:`dtu_ply_name`).
      max_workers: parallel workers (default: min(#scans, #cpus)).
      executor: "process" (default, spawned workers: KD-tree building and thinning hold the
        GIL) or "thread".
      verbose: print the table when done.
      eval_kwargs: passed to :func:`dtu_evaluate` (``min_dist``, ``max_dist``, ``seed``...).
    Returns:
      ``{scan: result dict}`` in ``scans`` order.
    """
    ply_name = ply_name or dtu_ply_name
    scans = [int(s) for s in scans]
    jobs = []
    for scan in scans:
        path = os.path.join(os.fspath(ply_dir), ply_name(scan))
        if not os.path.exists(path):
            raise FileNotFoundError(f"evaluate_dtu_scans: no fused cloud for scan {scan} at {path}")
        jobs.append((scan, path, os.fspath(dataset_root), dict(eval_kwargs)))
    max_workers = max_workers or max(1, min(len(jobs), os.cpu_count() or 1))
    if executor not in ("process", "thread"):
        raise ValueError(f"evaluate_dtu_scans: executor must be 'process' or 'thread', got {executor!r}")
    if max_workers == 1:
        done = dict(map(_evaluate_one_scan, jobs))
    else:
        if executor == "process":
            # spawn, not fork: the parent may run JAX / BLAS threads that a fork would copy mid-lock
            pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=max_workers, mp_context=multiprocessing.get_context("spawn"))
        else:
            pool = concurrent.futures.ThreadPoolExecutor(max_workers=max_workers)
        with pool:
            done = dict(pool.map(_evaluate_one_scan, jobs))
    results = {scan: done[scan] for scan in scans}
    if verbose:
        print(format_dtu_table(results))
    return results


def mean_dtu_results(results: Mapping[Any, Mapping[str, float]]) -> dict[str, float]:
    """Mean of accuracy / completeness / overall (and medians) over scans."""
    keys = ("accuracy", "completeness", "overall", "acc_median", "comp_median", "overall_median")
    return {k: float(np.mean([r[k] for r in results.values()])) if results else math.nan
            for k in keys}


def format_dtu_table(results: Mapping[Any, Mapping[str, float]], method: str = "CT-MVSNet (JAX)",
                     digits: int = 3) -> str:
    """Markdown tables in the paper's format: the method's mean Acc. / Comp. / Overall (mm),
    then one row per scan."""
    mean = mean_dtu_results(results)
    f = lambda x: "nan" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"  # noqa: E731
    lines = ["| Method | Acc. (mm) | Comp. (mm) | Overall (mm) |",
             "| --- | ---: | ---: | ---: |",
             f"| {method} | {f(mean['accuracy'])} | {f(mean['completeness'])} | {f(mean['overall'])} |",
             "",
             "| Scan | Acc. (mm) | Comp. (mm) | Overall (mm) | Acc. median | Comp. median |",
             "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for scan, r in results.items():
        lines.append(f"| {scan} | {f(r['accuracy'])} | {f(r['completeness'])} | {f(r['overall'])} "
                     f"| {f(r['acc_median'])} | {f(r['comp_median'])} |")
    lines.append(f"| **Mean** | {f(mean['accuracy'])} | {f(mean['completeness'])} | "
                 f"{f(mean['overall'])} | {f(mean['acc_median'])} | {f(mean['comp_median'])} |")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Tanks and Temples
# --------------------------------------------------------------------------------------------


class FScore(NamedTuple):
    precision: float
    recall: float
    fscore: float


def voxel_downsample(points, voxel_size: float) -> np.ndarray:
    """Mean of the points in each occupied voxel of side ``voxel_size`` (grid anchored at the
    cloud's minimum corner, like Open3D's ``voxel_down_sample``) -> ``[M, 3]``."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) == 0 or voxel_size <= 0:
        return points
    keys = np.floor((points - points.min(0)) / voxel_size).astype(np.int64)
    dims = keys.max(0) + 1
    flat = np.ravel_multi_index(keys.T, dims)
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse, weights=points[:, k]) for k in range(3)], axis=1)
    return sums / counts[:, None]


def tnt_fscore(points, gt_points, tau: float, transform=None, crop_bbox=None,
               voxel_size: float | None = None, workers: int = -1) -> FScore:
    """Tanks-and-Temples precision / recall / F-score at threshold ``tau``.

    As the T&T toolbox's ``EvaluateHisto``: the reconstruction is moved by ``transform``
    (``[4, 4]``, the given alignment), both clouds are cropped (here: an axis-aligned
    ``crop_bbox [2, 3]``; the official crop is a polygon volume) and voxel-downsampled
    (``voxel_size``, default ``tau / 2`` as the toolbox's ``run.py``; 0 disables), then
    precision = fraction of reconstructed points within ``tau`` of the GT, recall = fraction
    of GT points within ``tau`` of the reconstruction (strict ``<``), F = 2PR / (P + R).
    """
    src = np.asarray(points, np.float64).reshape(-1, 3)
    gt = np.asarray(gt_points, np.float64).reshape(-1, 3)
    if transform is not None:
        transform = np.asarray(transform, np.float64)
        if transform.shape != (4, 4):
            raise ValueError(f"tnt_fscore: transform must be 4x4, got {transform.shape}")
        src = src @ transform[:3, :3].T + transform[:3, 3]
    if crop_bbox is not None:
        box = np.asarray(crop_bbox, np.float64).reshape(2, 3)
        src = src[np.all((src >= box[0]) & (src <= box[1]), axis=1)]
        gt = gt[np.all((gt >= box[0]) & (gt <= box[1]), axis=1)]
    voxel = tau / 2.0 if voxel_size is None else voxel_size
    src = voxel_downsample(src, voxel)
    gt = voxel_downsample(gt, voxel)
    if len(src) == 0 or len(gt) == 0:
        return FScore(0.0, 0.0, 0.0)
    precision = float(np.mean(nearest_distances(src, gt, math.inf, workers) < tau))
    recall = float(np.mean(nearest_distances(gt, src, math.inf, workers) < tau))
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return FScore(precision, recall, fscore)


# --------------------------------------------------------------------------------------------
# Depth maps
# --------------------------------------------------------------------------------------------


def depth_metrics(pred, gt, mask=None, thresholds: Sequence[float] = (2, 4, 8)) -> dict:
    """Depth-map errors over the valid pixels (any matching shapes, e.g. ``[H, W]``, ``[V, H, W]``).

    Args:
      pred, gt: depth arrays; mask: bool array (default ``gt > 0``; always ANDed with finite
        values).
      thresholds: absolute error thresholds in depth units (mm for DTU: 2, 4, 8).
    Returns:
      ``abs_err`` (mean |pred - gt|), ``abs_err_median``, ``rmse``, ``rel_err`` (mean
      |pred - gt| / gt), ``within_{t}`` (percent of pixels with |error| < t) per threshold,
      ``n_valid``.
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"depth_metrics: pred shape {pred.shape} != gt shape {gt.shape}")
    valid = gt > 0 if mask is None else np.asarray(mask, bool)
    if valid.shape != gt.shape:
        raise ValueError(f"depth_metrics: mask shape {valid.shape} != gt shape {gt.shape}")
    valid = valid & np.isfinite(pred) & np.isfinite(gt)
    err = np.abs(pred[valid] - gt[valid])
    out: dict[str, float] = {"n_valid": int(valid.sum())}
    if err.size == 0:
        out.update(abs_err=math.nan, abs_err_median=math.nan, rmse=math.nan, rel_err=math.nan)
        out.update({f"within_{t:g}": math.nan for t in thresholds})
        return out
    out["abs_err"] = float(err.mean())
    out["abs_err_median"] = float(np.median(err))
    out["rmse"] = float(np.sqrt(np.mean(err ** 2)))
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = err / np.abs(gt[valid])
    out["rel_err"] = float(np.mean(rel[np.isfinite(rel)])) if np.isfinite(rel).any() else math.nan
    for t in thresholds:
        out[f"within_{t:g}"] = float(100.0 * np.mean(err < t))
    return out


# --------------------------------------------------------------------------------------------
# Saving
# --------------------------------------------------------------------------------------------


def _to_jsonable(value):
    if isinstance(value, Mapping):
        return {str(k): _to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        if isinstance(value, tuple) and hasattr(value, "_asdict"):
            return _to_jsonable(value._asdict())
        return [_to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def format_results_markdown(results: Mapping[Any, Any], title: str | None = None) -> str:
    """Markdown for a results mapping: the DTU tables when every entry has accuracy /
    completeness / overall, otherwise one row per entry and one column per scalar field."""
    rows = {k: (v._asdict() if hasattr(v, "_asdict") else v) for k, v in results.items()}
    lines = [f"# {title}", ""] if title else []
    if rows and all(isinstance(v, Mapping) and {"accuracy", "completeness", "overall"} <= set(v)
                    for v in rows.values()):
        return "\n".join(lines + [format_dtu_table(rows)]) + "\n"
    if rows and all(isinstance(v, Mapping) for v in rows.values()):
        cols = [c for c in dict.fromkeys(c for v in rows.values() for c in v)
                if all(isinstance(v.get(c), (int, float, np.number)) for v in rows.values() if c in v)]
        lines += ["| name | " + " | ".join(cols) + " |", "| --- |" + " ---: |" * len(cols)]
        for name, v in rows.items():
            cells = [f"{float(v[c]):.4g}" if c in v else "" for c in cols]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    else:
        lines += ["| name | value |", "| --- | ---: |"]
        lines += [f"| {k} | {v} |" for k, v in rows.items()]
    return "\n".join(lines) + "\n"


def save_results(out_dir: str | os.PathLike, results: Mapping[Any, Any], name: str = "results",
                 title: str | None = None) -> tuple[str, str]:
    """Write ``out_dir/{name}.json`` (results, plus ``mean`` for DTU results) and
    ``out_dir/{name}.md`` atomically. Returns the two paths."""
    out_dir = os.fspath(out_dir)
    payload: dict[str, Any] = {"results": _to_jsonable(results)}
    if results and all(isinstance(v, Mapping) and "accuracy" in v for v in results.values()):
        payload["mean"] = _to_jsonable(mean_dtu_results(results))
    json_path = os.path.join(out_dir, f"{name}.json")
    md_path = os.path.join(out_dir, f"{name}.md")
    atomic_write_bytes(json_path, json.dumps(payload, indent=2).encode())
    atomic_write_bytes(md_path, format_results_markdown(results, title).encode())
    return json_path, md_path

"""The DTU point-cloud evaluation (numpy + scipy, no JAX).

:func:`dtu_evaluate` reproduces the official MATLAB evaluation (``BaseEvalMain_web.m`` ->
``PointCompareMain.m`` -> ``MaxDistCP.m``, ``reducePts_haa.m``; statistics as
``ComputeStat_web.m``):

1. the reconstruction is thinned to a minimum point distance of 0.2 mm by the random-order
   greedy rule of ``reducePts_haa`` (:func:`~ctmvs_jax.metrics.neighbors.reduce_points`; the GT ``stl*_total.ply`` clouds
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
code's ``randperm`` stream cannot be reproduced; the thinning is seeded instead.

Units are those of the clouds (mm for DTU).
"""

from __future__ import annotations

import concurrent.futures
import math
import multiprocessing
import os
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np

from ctmvs_jax.ply import read_ply

from .neighbors import capped_distances, finite_cloud, reduce_points_sorted, spatial_order
from .report import format_dtu_table

__all__ = ["DTU_TEST_SCANS", "DTUSampleSet", "dtu_ply_name", "load_dtu_sample_set",
           "load_dtu_gt_points", "obs_mask_lookup", "dtu_evaluate", "evaluate_dtu_scans"]

DTU_TEST_SCANS: tuple[int, ...] = (1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62,
                                   75, 77, 110, 114, 118)
"""The 22 DTU evaluation scans (``UsedSets`` of ``BaseEvalMain_web.m``)."""


def dtu_ply_name(scan: int) -> str:
    """The official DTU naming the MATLAB evaluation expects: ``mvsnet{scan:03}_l3.ply``."""
    return f"mvsnet{int(scan):03d}_l3.ply"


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
    data = finite_cloud(points, "points", "dtu_evaluate")
    gt = finite_cloud(gt_points, "gt_points", "dtu_evaluate")
    if len(gt) == 0:
        raise ValueError("dtu_evaluate: gt_points is empty")
    n_input = len(data)
    # thin, and keep everything in Morton order (faster KD-trees; the metrics ignore order)
    if reduce and min_dist > 0:
        keep, sort = reduce_points_sorted(data, min_dist, seed, None, 8_000_000)
        data = data[sort][keep]
    else:
        data = data[spatial_order(data)]
    gt = gt[spatial_order(gt)]
    if bounding_box is None:
        if obs_mask is not None:
            raise ValueError("dtu_evaluate: obs_mask needs its bounding_box (BB) and resolution (Res)")
        bounding_box = np.stack([gt.min(0) - bb_margin, gt.max(0) + bb_margin])
    bounding_box = np.asarray(bounding_box, np.float64).reshape(2, 3)

    d_data = capped_distances(data, gt, search_dist, workers)
    d_data[~_inside_box(data, bounding_box)] = search_dist
    d_gt = capped_distances(gt, data, search_dist, workers)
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

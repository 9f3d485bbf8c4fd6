"""The Tanks-and-Temples F-score (numpy + scipy, no JAX): precision / recall of the
reconstruction against the GT cloud at a distance threshold ``tau``, as the T&T toolbox's
``EvaluateHisto`` (see :func:`tnt_fscore` for the differences: an axis-aligned crop box). The
whole official protocol (polygon crop, trajectory alignment, ICP, histograms) is
:mod:`ctmvs_jax.metrics.tnt_toolbox`, built on these functions."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .neighbors import finite_cloud, nearest_distances

__all__ = ["FScore", "apply_transform", "voxel_downsample", "fscore_from_distances", "tnt_fscore"]


class FScore(NamedTuple):
    """Precision, recall (fractions in [0, 1]) and their harmonic mean."""

    precision: float
    recall: float
    fscore: float


def apply_transform(transform, points) -> np.ndarray:
    """``points [N, 3]`` mapped by the 4x4 ``transform`` (``x -> A x + t``)."""
    transform = np.asarray(transform, np.float64)
    return np.asarray(points, np.float64).reshape(-1, 3) @ transform[:3, :3].T + transform[:3, 3]


def voxel_downsample(points, voxel_size: float) -> np.ndarray:
    """Mean of the points in each occupied voxel of side ``voxel_size`` -> ``[M, 3]``; the grid
    is anchored half a voxel below the cloud's minimum corner, as Open3D's
    ``VoxelDownSample`` (``voxel_min_bound = GetMinBound() - voxel_size / 2``)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) == 0 or voxel_size <= 0:
        return points
    keys = np.floor((points - (points.min(0) - 0.5 * voxel_size)) / voxel_size).astype(np.int64)
    dims = keys.max(0) + 1
    if float(np.prod(dims.astype(np.float64))) < 2.0 ** 62:  # one int64 key per voxel
        _, inverse, counts = np.unique(np.ravel_multi_index(keys.T, dims), return_inverse=True,
                                       return_counts=True)
    else:  # a vast extent (e.g. one stray far point): rows as keys, same (lexicographic) order
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.stack([np.bincount(inverse, weights=points[:, k]) for k in range(3)], axis=1)
    return sums / counts[:, None]


def fscore_from_distances(source_to_gt, gt_to_source, tau: float) -> FScore:
    """Precision = fraction of ``source_to_gt`` distances below ``tau`` (strict ``<``), recall =
    the same of ``gt_to_source``, F = 2PR / (P + R) (0 when either side is empty or P + R = 0)."""
    d_src, d_gt = np.asarray(source_to_gt).reshape(-1), np.asarray(gt_to_source).reshape(-1)
    if len(d_src) == 0 or len(d_gt) == 0:
        return FScore(0.0, 0.0, 0.0)
    precision, recall = float(np.mean(d_src < tau)), float(np.mean(d_gt < tau))
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return FScore(precision, recall, fscore)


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
    src = finite_cloud(points, "points", "tnt_fscore")
    gt = finite_cloud(gt_points, "gt_points", "tnt_fscore")
    if transform is not None:
        transform = np.asarray(transform, np.float64)
        if transform.shape != (4, 4):
            raise ValueError(f"tnt_fscore: transform must be 4x4, got {transform.shape}")
        src = apply_transform(transform, src)
    if crop_bbox is not None:
        box = np.asarray(crop_bbox, np.float64).reshape(2, 3)
        src = src[np.all((src >= box[0]) & (src <= box[1]), axis=1)]
        gt = gt[np.all((gt >= box[0]) & (gt <= box[1]), axis=1)]
    voxel = tau / 2.0 if voxel_size is None else voxel_size
    src = voxel_downsample(src, voxel)
    gt = voxel_downsample(gt, voxel)
    if len(src) == 0 or len(gt) == 0:
        return FScore(0.0, 0.0, 0.0)
    return fscore_from_distances(nearest_distances(src, gt, math.inf, workers),
                                 nearest_distances(gt, src, math.inf, workers), tau)

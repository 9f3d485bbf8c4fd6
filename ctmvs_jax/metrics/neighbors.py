"""Nearest neighbours and thinning of point clouds (numpy + scipy's KD-tree, no JAX).

- :func:`spatial_order`: a Morton (Z-order) permutation; KD-tree queries in this order touch
  memory coherently, so every search here runs on Morton-sorted points.
- :func:`reduce_points`: the random-order greedy thinning of the DTU evaluation's
  ``reducePts_haa.m``, without a per-point loop (see its docstring for why it is exact).
- :func:`nearest_distances` / :func:`capped_distances`: nearest-neighbour distances, searched
  only up to a cap (the DTU ``MaxDistCP`` 60 mm, the T&T threshold).

Clouds are ``[N, 3]`` float64 in the clouds' units (mm for DTU).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["finite_cloud", "build_kdtree", "spatial_order", "query_nearest", "reduce_points",
           "reduce_points_sorted", "nearest_distances", "capped_distances"]


def finite_cloud(points, name: str, caller: str) -> np.ndarray:
    """``points`` as ``[N, 3]`` float64, or ValueError naming ``caller`` and the cloud ``name``
    if any coordinate is NaN or infinite (the KD-tree would refuse it without saying which)."""
    cloud = np.asarray(points, np.float64).reshape(-1, 3)
    bad = ~np.isfinite(cloud).all(axis=1)
    if bad.any():
        raise ValueError(f"{caller}: {name} has {int(bad.sum())} of {len(cloud)} points with "
                         f"non-finite coordinates (first at row {int(np.argmax(bad))}: "
                         f"{cloud[np.argmax(bad)].tolist()}); expected finite x, y, z")
    return cloud


def build_kdtree(points: np.ndarray) -> cKDTree:
    """A KD-tree of ``points [N, 3]`` for exact nearest-neighbour queries."""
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


def query_nearest(tree: cKDTree, query: np.ndarray, upper: float, workers: int = -1,
                  presorted: bool = False) -> np.ndarray:
    """``[N]`` nearest-neighbour distances of ``query [N, 3]`` (any order) in ``tree``, searched
    up to ``upper`` (inf beyond), queried in Morton order (``presorted``: already sorted)."""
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
    keep_sorted, sort = reduce_points_sorted(points, min_dist, seed, order, chunk_size)
    keep = np.empty(len(points), bool)
    keep[sort] = keep_sorted
    return (points[keep], keep) if return_mask else points[keep]


def reduce_points_sorted(points: np.ndarray, min_dist: float, seed: int | None = 0, order=None,
                         chunk_size: int = 8_000_000) -> tuple[np.ndarray, np.ndarray]:
    """:func:`reduce_points` on the Morton-sorted points (same arguments, ``points [N, 3]``
    float64) -> ``(keep [N] bool in sorted order, sort [N])``: ``points[sort][keep]`` are the
    kept points in Morton order."""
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
            dist = query_nearest(build_kdtree(pts[keep]), pts[idx], np.nextafter(min_dist, np.inf),
                                 presorted=True)
            removed = dist <= min_dist
        keep[idx] = _greedy_rounds(pts[idx], rank[idx], removed, min_dist)
    return keep, sort


def _greedy_rounds(pts: np.ndarray, rank: np.ndarray, removed: np.ndarray,
                   min_dist: float) -> np.ndarray:
    """Greedy decisions for points visited in ``rank`` order, some already ``removed``."""
    pairs = build_kdtree(pts).query_pairs(min_dist, output_type="ndarray")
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
        tree = build_kdtree(reference)
    return np.minimum(query_nearest(tree, query, max_dist, workers), max_dist)


def capped_distances(query: np.ndarray, reference: np.ndarray, cap: float,
                     workers: int = -1) -> np.ndarray:
    """``[N]`` nearest distances from Morton-sorted ``query [N, 3]`` to Morton-sorted
    ``reference [M, 3]`` (:func:`spatial_order`), capped at ``cap`` (MaxDistCP's 60 mm); an
    empty reference gives ``cap`` everywhere."""
    if len(query) == 0:
        return np.zeros(0)
    if len(reference) == 0:
        return np.full(len(query), cap)
    dist = query_nearest(build_kdtree(reference), query, cap, workers, presorted=True)
    return np.minimum(dist, cap)

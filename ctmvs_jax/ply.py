"""PLY point clouds: the one reader and the one writer of the package (no JAX here).

- :func:`write_ply`: binary little-endian PLY (float32 ``x y z``, uchar ``red green blue
  alpha`` when colours are given), written atomically (:mod:`ctmvs_jax.atomic`). Used for the
  fused clouds (:mod:`ctmvs_jax.fusion`) and the GT clouds of the generated scenes
  (:mod:`ctmvs_jax.data.layouts`).
- :func:`read_ply`: any PLY point cloud or mesh (its vertices) through trimesh, e.g. the DTU
  ``stl{NNN}_total.ply`` GT, the T&T ``{Scene}.ply`` GT and our own clouds. A cloud with no
  vertex (``element vertex 0``, what fusion writes when it keeps nothing) reads as ``[0, 3]``.
"""

from __future__ import annotations

import os
import re

import numpy as np

from ctmvs_jax.atomic import atomic_write_bytes

__all__ = ["read_ply", "write_ply"]

_EMPTY_VERTEX = re.compile(rb"element vertex 0\s")


def write_ply(path: str | os.PathLike, points, colors=None) -> None:
    """Write a binary little-endian PLY point cloud (float32 xyz, uchar rgba) via trimesh.

    Atomic: the file appears complete or not at all (temp file in the same folder, then
    ``os.replace``); missing parent folders are created.

    Args:
      path: the ``.ply`` file.
      points: ``[P, 3]`` float.
      colors: ``[P, 3]`` or ``[P, 4]`` uint8 (None = no colour).
    """
    import trimesh

    points = np.asarray(points, np.float64).reshape(-1, 3)
    if colors is not None:
        colors = np.asarray(colors)
        if colors.ndim != 2 or colors.shape[0] != points.shape[0] or colors.shape[1] not in (3, 4):
            raise ValueError(f"write_ply({os.fspath(path)}): colors must be [P, 3|4] with "
                             f"P={len(points)}, got {colors.shape}")
        if colors.dtype != np.uint8:
            raise ValueError(f"write_ply({os.fspath(path)}): colors must be uint8, got {colors.dtype}")
    cloud = trimesh.PointCloud(points, colors=colors)
    data = trimesh.exchange.ply.export_ply(cloud, encoding="binary")
    atomic_write_bytes(path, data)


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a PLY point cloud (or a mesh's vertices) with trimesh.

    Returns:
      ``(points [P, 3] float64, colors [P, 3] uint8 or None)``; an empty cloud gives
      ``([0, 3], None)``.
    """
    import trimesh

    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"read_ply: {path} does not exist")
    with open(path, "rb") as handle:
        header = handle.read(4096).split(b"end_header", 1)[0]
    if _EMPTY_VERTEX.search(header):
        return np.zeros((0, 3), np.float64), None
    try:
        geometry = trimesh.load(path, process=False)
    except Exception as err:  # trimesh raises several types, none naming the file
        raise ValueError(f"read_ply: {path}: expected a PLY point cloud or mesh that trimesh can "
                         f"read, got {type(err).__name__}: {err}") from err
    if isinstance(geometry, trimesh.Scene) and not geometry.geometry:
        return np.zeros((0, 3), np.float64), None  # a valid PLY with no vertices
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

"""COLMAP model writers (text and binary) and an in-memory model builder, for the tests only.

The package reads COLMAP models (:mod:`ctmvs_jax.data.colmap.formats`) but never writes them;
the tests write synthetic models with these and read them back.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ctmvs_jax.data import cameras as cam
from ctmvs_jax.data.colmap import (CAMERA_MODEL_IDS, CAMERA_MODELS, POINT2D_DTYPE, ColmapCamera,
                                   ColmapImage, ColmapModel, Points3D, rotmat_to_qvec)

PathLike = str | os.PathLike

__all__ = ["write_cameras_text", "write_images_text", "write_points3d_text",
           "write_cameras_binary", "write_images_binary", "write_points3d_binary", "write_model",
           "model_from_views"]


def _r(x: float) -> str:
    """Exact, shortest text of a float64."""
    return repr(float(x))


def _write_text(path: PathLike, header: list[str], lines: Iterable[str]) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(f"# {h}" for h in header) + "\n")
        for line in lines:
            f.write(line + "\n")


def write_cameras_text(path: PathLike, cameras: dict[int, ColmapCamera]) -> None:
    """Write ``cameras.txt`` (floats exactly: ``repr``)."""
    _write_text(path, ["Camera list with one line of data per camera:",
                       "  CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
                       f"Number of cameras: {len(cameras)}"],
                (" ".join([str(c.id), c.model, str(c.width), str(c.height), *map(_r, c.params)])
                 for c in cameras.values()))


def write_images_text(path: PathLike, images: dict[int, ColmapImage]) -> None:
    """Write ``images.txt`` (two lines per image)."""
    mean = np.mean([len(im.xys) for im in images.values()]) if images else 0.0

    def lines():
        for im in images.values():
            yield " ".join([str(im.id), *map(_r, im.qvec), *map(_r, im.tvec), str(im.camera_id), im.name])
            yield " ".join(f"{_r(x)} {_r(y)} {int(p)}" for (x, y), p in zip(im.xys, im.point3d_ids))

    _write_text(path, ["Image list with two lines of data per image:",
                       "  IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                       "  POINTS2D[] as (X, Y, POINT3D_ID)",
                       f"Number of images: {len(images)}, mean observations per image: {mean}"],
                lines())


def write_points3d_text(path: PathLike, points: Points3D) -> None:
    """Write ``points3D.txt``."""
    mean = float(points.track_lengths.mean()) if len(points) else 0.0

    def lines():
        off = points.track_offsets
        for p in range(len(points)):
            track = np.stack([points.track_image_ids[off[p]:off[p + 1]],
                              points.track_point2d_idx[off[p]:off[p + 1]]], -1).reshape(-1)
            yield " ".join([str(points.ids[p]), *map(_r, points.xyz[p]), *map(str, points.rgb[p]),
                            _r(points.error[p]), *map(str, track)])

    _write_text(path, ["3D point list with one line of data per point:",
                       "  POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
                       f"Number of points: {len(points)}, mean track length: {mean}"],
                lines())


def write_cameras_binary(path: PathLike, cameras: dict[int, ColmapCamera]) -> None:
    """Write ``cameras.bin``."""
    chunks = [struct.pack("<Q", len(cameras))]
    for c in cameras.values():
        model = CAMERA_MODELS[CAMERA_MODEL_IDS[c.model]]
        if len(c.params) != model.num_params:
            raise ValueError(f"write_cameras_binary({os.fspath(path)}): camera {c.id} ({c.model}) "
                             f"has {len(c.params)} parameters, expected {model.num_params}")
        chunks += [struct.pack("<iiQQ", c.id, model.id, c.width, c.height),
                   c.params.astype("<f8").tobytes()]
    Path(path).write_bytes(b"".join(chunks))


def write_images_binary(path: PathLike, images: dict[int, ColmapImage]) -> None:
    """Write ``images.bin``."""
    chunks = [struct.pack("<Q", len(images))]
    for im in images.values():
        pts = np.zeros(len(im.xys), POINT2D_DTYPE)
        pts["x"], pts["y"], pts["id"] = im.xys[:, 0], im.xys[:, 1], im.point3d_ids
        chunks += [struct.pack("<i7di", im.id, *im.qvec, *im.tvec, im.camera_id),
                   im.name.encode("utf-8") + b"\x00", struct.pack("<Q", len(pts)), pts.tobytes()]
    Path(path).write_bytes(b"".join(chunks))


def write_points3d_binary(path: PathLike, points: Points3D) -> None:
    """Write ``points3D.bin``."""
    chunks = [struct.pack("<Q", len(points))]
    off = points.track_offsets
    track = np.stack([points.track_image_ids, points.track_point2d_idx], -1).astype("<i4")
    for p in range(len(points)):
        chunks += [struct.pack("<Q3d3BdQ", points.ids[p], *points.xyz[p], *points.rgb[p],
                               points.error[p], off[p + 1] - off[p]),
                   track[off[p]:off[p + 1]].tobytes()]
    Path(path).write_bytes(b"".join(chunks))


def write_model(sparse_dir: PathLike, model: ColmapModel, ext: str = ".bin") -> Path:
    """Write ``model`` as ``sparse_dir/{cameras,images,points3D}{ext}`` (``.bin`` or ``.txt``)."""
    writers = {".txt": (write_cameras_text, write_images_text, write_points3d_text),
               ".bin": (write_cameras_binary, write_images_binary, write_points3d_binary)}
    if ext not in writers:
        raise ValueError(f"write_model: ext must be '.txt' or '.bin', got {ext!r}")
    sparse_dir = Path(sparse_dir)
    sparse_dir.mkdir(parents=True, exist_ok=True)
    write_cams, write_ims, write_pts = writers[ext]
    write_cams(sparse_dir / f"cameras{ext}", model.cameras)
    write_ims(sparse_dir / f"images{ext}", model.images)
    write_pts(sparse_dir / f"points3D{ext}", model.points)
    return sparse_dir


def model_from_views(intrinsics: np.ndarray, extrinsics: np.ndarray, height: int, width: int,
                     names: Sequence[str], points: np.ndarray, visibility: np.ndarray,
                     colors: np.ndarray | None = None, image_ids: Sequence[int] | None = None,
                     simple: bool = False, half_pixel: bool = True) -> ColmapModel:
    """A COLMAP model of MVSNet-convention cameras observing known points (for tests and tools).

    Args:
      intrinsics: ``[V, 3, 3]`` (pixel centres on integers); extrinsics: ``[V, 4, 4]``
        world-to-camera; height, width: the image size of every view.
      names: ``V`` image names; image_ids: their ids (default ``1..V``); camera ``k`` gets id
        ``k + 1``.
      points: ``[P, 3]``; visibility: bool ``[V, P]``: each ``True`` becomes a keypoint (the
        projection) and a track entry. colors: uint8 ``[P, 3]`` (default grey).
      simple: SIMPLE_PINHOLE (needs ``fx == fy``) instead of PINHOLE.
      half_pixel: add 0.5 to the principal point and keypoints (COLMAP's pixel convention).
    """
    intrinsics = np.asarray(intrinsics, np.float64)
    extrinsics = np.asarray(extrinsics, np.float64)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    vis = np.asarray(visibility, bool)
    num_views = len(intrinsics)
    if vis.shape != (num_views, len(points)) or len(names) != num_views or len(extrinsics) != num_views:
        raise ValueError(f"model_from_views: expected {num_views} names/extrinsics and visibility "
                         f"[{num_views}, {len(points)}], got {len(names)} names, "
                         f"{len(extrinsics)} extrinsics, visibility {vis.shape}")
    ids = list(range(1, num_views + 1)) if image_ids is None else [int(i) for i in image_ids]
    shift = 0.5 if half_pixel else 0.0
    cameras, images = {}, {}
    obs_view, obs_point = np.nonzero(vis)  # sorted by view, then point
    for v in range(num_views):
        k = intrinsics[v]
        fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2] + shift, k[1, 2] + shift
        if simple and fx != fy:
            raise ValueError(f"model_from_views: SIMPLE_PINHOLE needs fx == fy, view {v} has "
                             f"{fx} and {fy}")
        params = [fx, cx, cy] if simple else [fx, fy, cx, cy]
        cameras[v + 1] = ColmapCamera(v + 1, "SIMPLE_PINHOLE" if simple else "PINHOLE", width,
                                      height, params)
        seen = obs_point[obs_view == v]
        u, w, _ = cam.project(points[seen], k, extrinsics[v])
        images[ids[v]] = ColmapImage(ids[v], rotmat_to_qvec(extrinsics[v, :3, :3]), extrinsics[v, :3, 3],
                                     v + 1, names[v], np.stack([u, w], -1) + shift, seen + 1)
    # Track entries sorted by point, then view; POINT2D_IDX = rank of the point within its view.
    rank = np.arange(len(obs_view)) - np.searchsorted(obs_view, obs_view)
    order = np.lexsort((obs_view, obs_point))
    counts = np.bincount(obs_point, minlength=len(points))
    rgb = np.full((len(points), 3), 128, np.uint8) if colors is None else colors
    pts = Points3D(np.arange(1, len(points) + 1), points, rgb, np.zeros(len(points)),
                   np.concatenate([[0], np.cumsum(counts)]),
                   np.asarray(ids, np.int64)[obs_view[order]], rank[order])
    return ColmapModel(cameras, images, pts)

"""COLMAP sparse models: read and write them (text and binary), and convert an undistorted one
into the MVSNet scene layout that :class:`~ctmvs_jax.data.datasets.MVSEvalDataset` loads.

The COLMAP formats (https://colmap.github.io/format.html), all little-endian when binary:

- ``cameras.txt`` / ``cameras.bin``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]``; binary
  ``uint64 count``, then per camera ``int32 id, int32 model_id, uint64 width, uint64 height,
  float64 params[n(model)]``.
- ``images.txt`` / ``images.bin``: two lines per image, ``IMAGE_ID QW QX QY QZ TX TY TZ
  CAMERA_ID NAME`` and ``X Y POINT3D_ID ...`` (may be empty); binary ``uint64 count``, then
  ``int32 id, float64 qvec[4], float64 tvec[3], int32 camera_id, NAME\\0, uint64 n,
  n x (float64 x, float64 y, int64 point3D_id)``. ``(qvec, tvec)`` map world to camera:
  ``x_cam = R(qvec) x_world + tvec``, ``qvec = (w, x, y, z)``; ``point3D_id = -1``: none.
- ``points3D.txt`` / ``points3D.bin``: ``POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...``;
  binary ``uint64 count``, then ``uint64 id, float64 xyz[3], uint8 rgb[3], float64 error,
  uint64 track_length, track_length x (int32 image_id, int32 point2D_idx)``.

COLMAP puts the centre of the top-left pixel at ``(0.5, 0.5)``; the MVSNet files (and
:mod:`ctmvs_jax.data.cameras`) at ``(0, 0)``. The conversion subtracts 0.5 from the principal
point (``half_pixel=True``; ``--keep-principal-point`` copies it unchanged, as the official
``colmap2mvsnet.py`` does), and :func:`model_from_views` adds it back.

Conversion (:func:`convert`), one view per registered image, ordered by image name (or id)::

    OUT/images/{i:08}.jpg        JPEG sources copied byte for byte, others re-encoded
    OUT/cams/{i:08}_cam.txt      4-field depth line: depth_min interval num_depth depth_max
    OUT/pair.txt                 MVSNet view-selection score, best max_sources per view
    OUT/image_names.txt          line i: the COLMAP name of view i
    OUT/colmap_views.json        per view: name, image/camera id, points, depth range, fallback

Per view, the depth range spans the ``percentiles`` of the camera-z depths of the sparse points
the view observes (tracks and 2D-3D correspondences), widened by ``margin`` (``lo * (1 - m)``,
``hi * (1 + m)``) and kept positive; a view observing fewer than ``min_points`` points gets the
range of all observations pooled, with a warning naming the image. ``interval =
(depth_max - depth_min) / (num_depth - 1)``, so the loader's sweep runs from depth_min to
depth_max. OUT is built in a temporary folder next to it and renamed at the end.

Command line::

    python -m ctmvs_jax.data.colmap SPARSE_DIR IMAGES_DIR OUT [--num-depth 192]
        [--percentiles 1 99] [--margin 0.1] [--max-sources 10] [--min-points 20]
        [--order name|id] [--jpeg-quality 95] [--keep-principal-point] [--overwrite]

Only PINHOLE and SIMPLE_PINHOLE cameras are accepted (and perspective models whose distortion
parameters are all zero); run ``colmap image_undistorter`` on anything else first.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import struct
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from . import cameras as cam
from .io import (Camera, MVSFormatError, PathLike, read_image, require_file, write_cam, write_image,
                 write_pair)

logger = logging.getLogger(__name__)

__all__ = [
    "CameraModel", "CAMERA_MODELS", "CAMERA_MODEL_IDS", "ColmapCamera", "ColmapImage", "Points3D",
    "ColmapModel", "UnsupportedCameraError", "read_model", "write_model", "read_cameras_text",
    "read_cameras_binary", "read_images_text", "read_images_binary", "read_points3d_text",
    "read_points3d_binary", "write_cameras_text", "write_cameras_binary", "write_images_text",
    "write_images_binary", "write_points3d_text", "write_points3d_binary", "qvec_to_rotmat",
    "rotmat_to_qvec", "pinhole_intrinsic", "model_from_views", "observations", "observation_depths",
    "depth_ranges", "view_selection", "ConversionResult", "convert", "main",
]


# ----------------------------------------------------------------------------------------------
# Camera models
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CameraModel:
    """A COLMAP camera model: id, name, number of parameters, and for perspective models with
    distortion the indices of the distortion parameters (``None``: never a pinhole)."""

    id: int
    name: str
    num_params: int
    distortion: tuple[int, ...] | None


# As in COLMAP's src/colmap/sensor/models.h. Fisheye models are not perspective even with zero
# distortion (equidistant projection), so they are never accepted.
CAMERA_MODELS = {m.id: m for m in (
    CameraModel(0, "SIMPLE_PINHOLE", 3, ()),
    CameraModel(1, "PINHOLE", 4, ()),
    CameraModel(2, "SIMPLE_RADIAL", 4, (3,)),
    CameraModel(3, "RADIAL", 5, (3, 4)),
    CameraModel(4, "OPENCV", 8, (4, 5, 6, 7)),
    CameraModel(5, "OPENCV_FISHEYE", 8, None),
    CameraModel(6, "FULL_OPENCV", 12, tuple(range(4, 12))),
    CameraModel(7, "FOV", 5, (4,)),
    CameraModel(8, "SIMPLE_RADIAL_FISHEYE", 4, None),
    CameraModel(9, "RADIAL_FISHEYE", 5, None),
    CameraModel(10, "THIN_PRISM_FISHEYE", 12, None),
    CameraModel(11, "RAD_TAN_THIN_PRISM_FISHEYE", 16, None),
)}
CAMERA_MODEL_IDS = {m.name: m.id for m in CAMERA_MODELS.values()}

# Perspective models with one focal length (params f cx cy ...); the others start fx fy cx cy.
_SIMPLE_FOCAL = {"SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"}


class UnsupportedCameraError(ValueError):
    """A camera that is not a pinhole: the images must be undistorted first."""


# ----------------------------------------------------------------------------------------------
# Data structures
# ----------------------------------------------------------------------------------------------

@dataclass
class ColmapCamera:
    """One COLMAP camera. ``params``: float64 ``[n]`` in the model's order (e.g. PINHOLE
    ``fx fy cx cy``, SIMPLE_PINHOLE ``f cx cy``), principal point in COLMAP pixels."""

    id: int
    model: str
    width: int
    height: int
    params: np.ndarray

    def __post_init__(self):
        self.params = np.asarray(self.params, np.float64).reshape(-1)
        self.id, self.width, self.height = int(self.id), int(self.width), int(self.height)

    def __eq__(self, other) -> bool:
        return (isinstance(other, ColmapCamera) and (self.id, self.model, self.width, self.height)
                == (other.id, other.model, other.width, other.height)
                and np.array_equal(self.params, other.params))


@dataclass
class ColmapImage:
    """One registered COLMAP image.

    Attributes:
      qvec: float64 ``[4]`` ``(w, x, y, z)`` world-to-camera rotation; tvec: float64 ``[3]``.
      xys: float64 ``[N, 2]`` keypoints (COLMAP pixels); point3d_ids: int64 ``[N]`` (-1: none).
    """

    id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3d_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self):
        self.qvec = np.asarray(self.qvec, np.float64).reshape(4)
        self.tvec = np.asarray(self.tvec, np.float64).reshape(3)
        self.xys = np.asarray(self.xys, np.float64).reshape(-1, 2)
        self.point3d_ids = np.asarray(self.point3d_ids, np.int64).reshape(-1)
        self.id, self.camera_id = int(self.id), int(self.camera_id)
        if len(self.xys) != len(self.point3d_ids):
            raise ValueError(f"ColmapImage {self.id}: {len(self.xys)} keypoints but "
                             f"{len(self.point3d_ids)} point3D ids")

    @property
    def extrinsic(self) -> np.ndarray:
        """float64 ``[4, 4]`` world-to-camera."""
        ext = np.eye(4)
        ext[:3, :3] = qvec_to_rotmat(self.qvec)
        ext[:3, 3] = self.tvec
        return ext

    def __eq__(self, other) -> bool:
        return (isinstance(other, ColmapImage) and (self.id, self.camera_id, self.name)
                == (other.id, other.camera_id, other.name)
                and all(np.array_equal(getattr(self, a), getattr(other, a))
                        for a in ("qvec", "tvec", "xys", "point3d_ids")))


@dataclass
class Points3D:
    """All 3D points of a model, as arrays; tracks in compressed-row form.

    Attributes:
      ids: int64 ``[P]``; xyz: float64 ``[P, 3]``; rgb: uint8 ``[P, 3]``; error: float64 ``[P]``.
      track_offsets: int64 ``[P + 1]``: point ``p``'s track is entries
        ``track_offsets[p]:track_offsets[p + 1]`` of
      track_image_ids: int32 ``[T]`` and track_point2d_idx: int32 ``[T]``.
    """

    ids: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray
    track_offsets: np.ndarray
    track_image_ids: np.ndarray
    track_point2d_idx: np.ndarray

    def __post_init__(self):
        self.ids = np.asarray(self.ids, np.int64).reshape(-1)
        self.xyz = np.asarray(self.xyz, np.float64).reshape(-1, 3)
        self.rgb = np.asarray(self.rgb, np.uint8).reshape(-1, 3)
        self.error = np.asarray(self.error, np.float64).reshape(-1)
        self.track_offsets = np.asarray(self.track_offsets, np.int64).reshape(-1)
        self.track_image_ids = np.asarray(self.track_image_ids, np.int32).reshape(-1)
        self.track_point2d_idx = np.asarray(self.track_point2d_idx, np.int32).reshape(-1)
        n = len(self.ids)
        if not (len(self.xyz) == len(self.rgb) == len(self.error) == n
                and len(self.track_offsets) == n + 1
                and len(self.track_image_ids) == len(self.track_point2d_idx) == self.track_offsets[-1]):
            raise ValueError(f"Points3D: inconsistent array lengths (ids {n}, xyz {len(self.xyz)}, "
                             f"rgb {len(self.rgb)}, error {len(self.error)}, offsets "
                             f"{len(self.track_offsets)}, track {len(self.track_image_ids)})")

    @classmethod
    def empty(cls) -> "Points3D":
        return cls(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(1),
                   np.zeros(0), np.zeros(0))

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def track_lengths(self) -> np.ndarray:
        """int64 ``[P]``."""
        return np.diff(self.track_offsets)

    @property
    def track_point_index(self) -> np.ndarray:
        """int64 ``[T]``: the point (row, not id) of each track entry."""
        return np.repeat(np.arange(len(self)), self.track_lengths)

    def __eq__(self, other) -> bool:
        names = ("ids", "xyz", "rgb", "error", "track_offsets", "track_image_ids", "track_point2d_idx")
        return isinstance(other, Points3D) and all(
            np.array_equal(getattr(self, a), getattr(other, a)) for a in names)


@dataclass
class ColmapModel:
    """A sparse model: cameras and images by id, the points, and where it was read from
    (``paths``: ``{"cameras"|"images"|"points3D": Path}``; empty if built in memory)."""

    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    points: Points3D
    format: str = "memory"
    paths: dict[str, Path] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
# Rotations
# ----------------------------------------------------------------------------------------------

def qvec_to_rotmat(qvec: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` of (normalised) quaternions ``[..., 4]`` = ``(w, x, y, z)``."""
    q = np.asarray(qvec, np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (z * x + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (z * x - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rotmat_to_qvec(rotmat: np.ndarray) -> np.ndarray:
    """Unit quaternions ``[..., 4]`` ``(w, x, y, z)``, ``w >= 0``, of rotations ``[..., 3, 3]``
    (COLMAP's symmetric-matrix eigenvector method, robust for any rotation)."""
    r = np.asarray(rotmat, np.float64)
    # Names as in COLMAP's rotmat2qvec (R.flat order).
    rxx, ryx, rzx = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    rxy, ryy, rzy = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    rxz, ryz, rzz = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    k = np.stack([
        np.stack([rxx - ryy - rzz, ryx + rxy, rzx + rxz, ryz - rzy], -1),
        np.stack([ryx + rxy, ryy - rxx - rzz, rzy + ryz, rzx - rxz], -1),
        np.stack([rzx + rxz, rzy + ryz, rzz - rxx - ryy, rxy - ryx], -1),
        np.stack([ryz - rzy, rzx - rxz, rxy - ryx, rxx + ryy + rzz], -1),
    ], -2) / 3.0
    _, vecs = np.linalg.eigh(k)
    q = vecs[..., [3, 0, 1, 2], -1]
    return np.where(q[..., :1] < 0, -q, q)


# ----------------------------------------------------------------------------------------------
# Text format
# ----------------------------------------------------------------------------------------------

def _data_lines(path: Path) -> list[tuple[int, str]]:
    """``(1-based line number, text)`` of every line that is not a ``#`` comment (blank kept)."""
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        return [(i + 1, line.rstrip("\r\n")) for i, line in enumerate(f) if not line.startswith("#")]


def _numbers(path: Path, lineno: int, tokens: Sequence[str], kind, what: str) -> list:
    try:
        return [kind(t) for t in tokens]
    except ValueError:
        raise MVSFormatError(path, lineno, f"expected {what}, got {' '.join(tokens)[:80]!r}") from None


def _model_by_name(path: Path, lineno: int | None, name: str) -> CameraModel:
    if name not in CAMERA_MODEL_IDS:
        raise MVSFormatError(path, lineno, f"unknown camera model {name!r}; expected one of "
                                           f"{', '.join(CAMERA_MODEL_IDS)}")
    return CAMERA_MODELS[CAMERA_MODEL_IDS[name]]


def read_cameras_text(path: PathLike) -> dict[int, ColmapCamera]:
    """Read ``cameras.txt``: ``{camera_id: ColmapCamera}``."""
    path = require_file(path, "COLMAP cameras file")
    cameras = {}
    for lineno, line in _data_lines(path):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) < 4:
            raise MVSFormatError(path, lineno, f"expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]', "
                                               f"got {line.strip()!r}")
        model = _model_by_name(path, lineno, tokens[1])
        cam_id, width, height = _numbers(path, lineno, [tokens[0], *tokens[2:4]], int,
                                         "integer CAMERA_ID, WIDTH, HEIGHT")
        if len(tokens) - 4 != model.num_params:
            raise MVSFormatError(path, lineno, f"expected {model.num_params} parameters for a "
                                               f"{model.name} camera, got {len(tokens) - 4}")
        params = _numbers(path, lineno, tokens[4:], float, f"{model.name} parameters (floats)")
        cameras[cam_id] = ColmapCamera(cam_id, model.name, width, height, params)
    return cameras


def read_images_text(path: PathLike) -> dict[int, ColmapImage]:
    """Read ``images.txt`` (two lines per image; the keypoint line may be empty)."""
    path = require_file(path, "COLMAP images file")
    lines = _data_lines(path)
    images, k = {}, 0
    while k < len(lines):
        lineno, line = lines[k]
        tokens = line.split()
        k += 1
        if not tokens:
            continue
        if len(tokens) < 10:
            raise MVSFormatError(path, lineno, f"expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID "
                                               f"NAME', got {line.strip()[:80]!r}")
        image_id, camera_id = _numbers(path, lineno, [tokens[0], tokens[8]], int,
                                       "integer IMAGE_ID and CAMERA_ID")
        pose = _numbers(path, lineno, tokens[1:8], float, "QW QX QY QZ TX TY TZ (floats)")
        name = " ".join(tokens[9:])
        points = lines[k][1].split() if k < len(lines) else []
        points_no = lines[k][0] if k < len(lines) else lineno + 1
        k += 1
        if len(points) % 3:
            raise MVSFormatError(path, points_no, f"expected 'X Y POINT3D_ID' triples for image "
                                                  f"{image_id} ({name}), got {len(points)} fields")
        values = np.array(_numbers(path, points_no, points, float,
                                   f"'X Y POINT3D_ID' numbers for image {image_id}"),
                          np.float64).reshape(-1, 3)
        images[image_id] = ColmapImage(image_id, pose[:4], pose[4:], camera_id, name,
                                       values[:, :2], values[:, 2].astype(np.int64))
    return images


def read_points3d_text(path: PathLike) -> Points3D:
    """Read ``points3D.txt``."""
    path = require_file(path, "COLMAP points3D file")
    ids, xyz, rgb, err, lengths, tracks = [], [], [], [], [], []
    for lineno, line in _data_lines(path):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) < 8 or (len(tokens) - 8) % 2:
            raise MVSFormatError(path, lineno, "expected 'POINT3D_ID X Y Z R G B ERROR' and "
                                               "(IMAGE_ID POINT2D_IDX) pairs, got "
                                               f"{len(tokens)} fields")
        ids.append(_numbers(path, lineno, tokens[:1], int, "an integer POINT3D_ID")[0])
        xyz.append(_numbers(path, lineno, tokens[1:4], float, "X Y Z (floats)"))
        rgb.append(_numbers(path, lineno, tokens[4:7], int, "R G B (integers 0-255)"))
        err.append(_numbers(path, lineno, tokens[7:8], float, "ERROR (a float)")[0])
        tracks.append(_numbers(path, lineno, tokens[8:], int, "integer (IMAGE_ID POINT2D_IDX) pairs"))
        lengths.append(len(tracks[-1]) // 2)
    if not ids:
        return Points3D.empty()
    track = np.array([t for tr in tracks for t in tr], np.int64).reshape(-1, 2)
    return Points3D(np.array(ids), np.array(xyz), np.array(rgb), np.array(err),
                    np.concatenate([[0], np.cumsum(lengths)]), track[:, 0], track[:, 1])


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


# ----------------------------------------------------------------------------------------------
# Binary format
# ----------------------------------------------------------------------------------------------

class _Reader:
    """Sequential little-endian reads from a file's bytes, with errors naming the file and offset."""

    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.pos = 0

    def unpack(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise MVSFormatError(self.path, None, f"truncated at byte {self.pos}: expected {what} "
                                                  f"({size} bytes), {len(self.data) - self.pos} left")
        values = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return values

    def array(self, dtype, count: int, what: str) -> np.ndarray:
        dtype = np.dtype(dtype)
        size = dtype.itemsize * count
        if self.pos + size > len(self.data):
            raise MVSFormatError(self.path, None, f"truncated at byte {self.pos}: expected {what} "
                                                  f"({count} x {dtype.itemsize} bytes), "
                                                  f"{len(self.data) - self.pos} left")
        out = np.frombuffer(self.data, dtype, count, self.pos)
        self.pos += size
        return out

    def string(self, what: str) -> str:
        end = self.data.find(b"\x00", self.pos)
        if end < 0:
            raise MVSFormatError(self.path, None, f"truncated at byte {self.pos}: expected {what} "
                                                  f"(a NUL-terminated string)")
        text = self.data[self.pos:end].decode("utf-8", errors="replace")
        self.pos = end + 1
        return text

    def finish(self) -> None:
        if self.pos != len(self.data):
            raise MVSFormatError(self.path, None, f"expected the end of the file at byte "
                                                  f"{self.pos}, found {len(self.data) - self.pos} "
                                                  f"more bytes")


_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])


def read_cameras_binary(path: PathLike) -> dict[int, ColmapCamera]:
    """Read ``cameras.bin``: ``{camera_id: ColmapCamera}``."""
    reader = _Reader(require_file(path, "COLMAP cameras file"))
    cameras = {}
    (count,) = reader.unpack("Q", "the number of cameras")
    for k in range(count):
        cam_id, model_id, width, height = reader.unpack("iiQQ", f"camera {k}'s id, model, size")
        if model_id not in CAMERA_MODELS:
            raise MVSFormatError(reader.path, None, f"camera {cam_id}: unknown camera model id "
                                                    f"{model_id}; expected one of "
                                                    f"{sorted(CAMERA_MODELS)}")
        model = CAMERA_MODELS[model_id]
        params = reader.array("<f8", model.num_params, f"camera {cam_id}'s {model.name} parameters")
        cameras[cam_id] = ColmapCamera(cam_id, model.name, width, height, params.copy())
    reader.finish()
    return cameras


def read_images_binary(path: PathLike) -> dict[int, ColmapImage]:
    """Read ``images.bin``."""
    reader = _Reader(require_file(path, "COLMAP images file"))
    images = {}
    (count,) = reader.unpack("Q", "the number of images")
    for k in range(count):
        image_id, *pose, camera_id = reader.unpack("i7di", f"image {k}'s id, qvec, tvec, camera id")
        name = reader.string(f"image {image_id}'s name")
        (num,) = reader.unpack("Q", f"image {image_id}'s number of 2D points")
        pts = reader.array(_POINT2D, num, f"image {image_id}'s 2D points")
        images[image_id] = ColmapImage(image_id, pose[:4], pose[4:], camera_id, name,
                                       np.stack([pts["x"], pts["y"]], -1), pts["id"])
    reader.finish()
    return images


def read_points3d_binary(path: PathLike) -> Points3D:
    """Read ``points3D.bin``."""
    reader = _Reader(require_file(path, "COLMAP points3D file"))
    (count,) = reader.unpack("Q", "the number of points")
    ids = np.zeros(count, np.int64)
    xyz = np.zeros((count, 3))
    rgb = np.zeros((count, 3), np.uint8)
    err = np.zeros(count)
    lengths = np.zeros(count, np.int64)
    tracks = []
    for k in range(count):
        pid, x, y, z, r, g, b, e, length = reader.unpack("Q3d3BdQ", f"point {k}'s record")
        ids[k], xyz[k], rgb[k], err[k], lengths[k] = pid, (x, y, z), (r, g, b), e, length
        tracks.append(reader.array("<i4", 2 * length, f"point {pid}'s track"))
    reader.finish()
    track = (np.concatenate(tracks) if tracks else np.zeros(0, np.int32)).reshape(-1, 2)
    return Points3D(ids, xyz, rgb, err, np.concatenate([[0], np.cumsum(lengths)]),
                    track[:, 0], track[:, 1])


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
        pts = np.zeros(len(im.xys), _POINT2D)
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


# ----------------------------------------------------------------------------------------------
# Whole models
# ----------------------------------------------------------------------------------------------

_FILES = ("cameras", "images", "points3D")
_READERS = {".txt": (read_cameras_text, read_images_text, read_points3d_text),
            ".bin": (read_cameras_binary, read_images_binary, read_points3d_binary)}
_WRITERS = {".txt": (write_cameras_text, write_images_text, write_points3d_text),
            ".bin": (write_cameras_binary, write_images_binary, write_points3d_binary)}


def _model_ext(sparse_dir: Path, ext: str | None) -> str:
    """``.bin`` or ``.txt``: the explicit choice, else binary if any ``.bin`` file is there."""
    if ext is not None:
        if ext not in _READERS:
            raise ValueError(f"read_model: ext must be '.txt' or '.bin', got {ext!r}")
        return ext
    for candidate in (".bin", ".txt"):
        if any((sparse_dir / f"{name}{candidate}").is_file() for name in _FILES):
            return candidate
    expected = ", ".join(str((sparse_dir / f"{n}{e}").resolve()) for e in (".bin", ".txt") for n in _FILES)
    raise FileNotFoundError(f"missing COLMAP model: expected {expected} (the three .bin or the "
                            f"three .txt files of a sparse model, e.g. dense/sparse after "
                            f"'colmap image_undistorter')")


def read_model(sparse_dir: PathLike, ext: str | None = None) -> ColmapModel:
    """Read a sparse model folder (``cameras/images/points3D`` ``.bin`` or ``.txt``).

    ``ext`` None: binary if any ``.bin`` file is present, else text; a missing file of the
    chosen format raises ``FileNotFoundError`` with its full path.
    """
    sparse_dir = Path(sparse_dir)
    ext = _model_ext(sparse_dir, ext)
    paths = {name: require_file(sparse_dir / f"{name}{ext}", f"COLMAP {name} file").resolve()
             for name in _FILES}
    read_cams, read_ims, read_pts = _READERS[ext]
    return ColmapModel(read_cams(paths["cameras"]), read_ims(paths["images"]),
                       read_pts(paths["points3D"]), "binary" if ext == ".bin" else "text", paths)


def write_model(sparse_dir: PathLike, model: ColmapModel, ext: str = ".bin") -> Path:
    """Write ``model`` as ``sparse_dir/{cameras,images,points3D}{ext}`` (``.bin`` or ``.txt``)."""
    if ext not in _WRITERS:
        raise ValueError(f"write_model: ext must be '.txt' or '.bin', got {ext!r}")
    sparse_dir = Path(sparse_dir)
    sparse_dir.mkdir(parents=True, exist_ok=True)
    write_cams, write_ims, write_pts = _WRITERS[ext]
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
        what = ("a fisheye model" if model.distortion is None else
                f"distortion parameters {camera.params[list(model.distortion)].tolist()}")
        raise UnsupportedCameraError(
            f"camera {camera.id}{where} is {model.name} with {what}: only PINHOLE and "
            f"SIMPLE_PINHOLE cameras (undistorted images) can be converted. Undistort first: "
            f"'colmap image_undistorter --image_path IMAGES --input_path SPARSE --output_path "
            f"DENSE', then convert DENSE/sparse with DENSE/images")
    p = camera.params
    if model.name in _SIMPLE_FOCAL:
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    else:
        fx, fy, cx, cy = p[:4]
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


def _widened(depths: np.ndarray, percentiles: tuple[float, float], margin: float) -> tuple[float, float]:
    lo, hi = np.percentile(depths, percentiles)
    lo, hi = lo * (1.0 - margin), hi * (1.0 + margin)
    lo = max(lo, 1e-3 * hi)  # strictly positive, whatever the margin
    if hi <= lo:  # a single depth with margin 0
        hi = lo * 1.001 + 1e-9
    return float(lo), float(hi)


def depth_ranges(depths: np.ndarray, view: np.ndarray, num_views: int,
                 percentiles: tuple[float, float] = (1.0, 99.0), margin: float = 0.1,
                 min_points: int = 20, names: Sequence[str] | None = None):
    """Per-view depth ranges from the depths of the observed sparse points.

    Args:
      depths: ``[T]`` camera-z depth of each observation (non-positive ones are ignored);
      view: int ``[T]`` the view of each; num_views: ``V``.
      percentiles: ``(low, high)`` in [0, 100]; margin: relative widening (``lo * (1 - m)``,
        ``hi * (1 + m)``); the result is clipped to stay positive.
      min_points: views with fewer observations get the range of all observations pooled, with
        a warning naming the image (``names[v]``).
    Returns:
      ``(depth_min [V], depth_max [V], fallback bool [V], counts int [V])``.
    """
    lo_p, hi_p = (float(p) for p in percentiles)
    if not 0.0 <= lo_p < hi_p <= 100.0:
        raise ValueError(f"depth_ranges: expected 0 <= low < high <= 100 percentiles, got {percentiles}")
    if margin < 0:
        raise ValueError(f"depth_ranges: expected a non-negative margin, got {margin}")
    depths, view = np.asarray(depths, np.float64), np.asarray(view, np.int64)
    front = depths > 0
    depths, view = depths[front], view[front]
    if depths.size == 0:
        raise ValueError("depth_ranges: no sparse point lies in front of any camera; expected a "
                         "model with 3D points observed by the images")
    counts = np.bincount(view, minlength=num_views)
    global_range = _widened(depths, (lo_p, hi_p), margin)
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
            lo[v], hi[v] = _widened(group, (lo_p, hi_p), margin)
    return lo, hi, fallback, counts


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

@dataclass
class ConversionResult:
    """What :func:`convert` wrote. Per view ``v`` (``V`` views, the output order):

    Attributes:
      out: the scene folder; names: COLMAP image names; image_ids: COLMAP image ids.
      depth_min, depth_max: float64 ``[V]``; fallback: bool ``[V]`` (global range used);
      num_points: int ``[V]`` observed points; pairs: the ``pair.txt`` entries;
      model_format: ``"text"`` or ``"binary"``; num_model_points: points in the model.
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

    def summary(self) -> str:
        k = max((len(s) for _, s, _ in self.pairs), default=0)
        return (f"colmap -> mvsnet: {len(self.names)} views ({self.model_format} model, "
                f"{self.num_model_points} points, median {int(np.median(self.num_points))} per "
                f"view) -> {self.out}; depth {self.depth_min.min():.6g}-{self.depth_max.max():.6g}; "
                f"{int(self.fallback.sum())} view(s) on the global range; pair.txt with "
                f"{k} sources per view")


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


def _check_out(out: Path, overwrite: bool, inputs: Sequence[Path]) -> None:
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


def _temp_out(out: Path) -> Path:
    """A fresh temporary folder next to ``out`` (same file system: the final rename is atomic)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))


def _commit(tmp: Path, out: Path) -> None:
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
            progress: bool = False) -> ConversionResult:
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
    """
    if num_depth < 2:
        raise ValueError(f"convert: expected num_depth >= 2, got {num_depth}")
    if max_sources < 1:
        raise ValueError(f"convert: expected max_sources >= 1, got {max_sources}")
    out, images_dir = Path(out), Path(images_dir)
    _check_out(out, overwrite, [Path(sparse_dir), images_dir])
    model = read_model(sparse_dir)
    image_ids = _registered_order(model, order)
    names = [model.images[i].name for i in image_ids]
    intrinsics, extrinsics, sizes = _view_cameras(model, image_ids, half_pixel)
    view, point = observations(model, image_ids)
    depths = observation_depths(model.points.xyz, extrinsics, view, point)
    lo, hi, fallback, counts = depth_ranges(depths, view, len(image_ids), percentiles, margin,
                                            min_points, names)
    scores = view_selection(model.points.xyz, view, point, cam.camera_centers(extrinsics))
    pairs = cam.select_views(scores, max_sources)

    tmp = _temp_out(out)
    try:
        (tmp / "images").mkdir()
        (tmp / "cams").mkdir()
        views = range(len(image_ids))
        if progress:
            from tqdm import tqdm

            views = tqdm(views, desc="colmap -> mvsnet", unit="image")
        for v in views:
            image = model.images[image_ids[v]]
            _copy_image(images_dir / names[v], tmp / "images" / f"{v:08d}.jpg", sizes[v],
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
                               half_pixel=half_pixel))
        _commit(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ConversionResult(out, names, list(image_ids), lo, hi, fallback, counts, pairs,
                            model.format, len(model.points))


def _write_views_json(path: Path, model: ColmapModel, image_ids, lo, hi, fallback, counts,
                      settings: dict) -> None:
    views = [{"view": v, "name": model.images[i].name, "image_id": int(i),
              "camera_id": model.images[i].camera_id, "num_points": int(counts[v]),
              "depth_min": float(lo[v]), "depth_max": float(hi[v]), "global_range": bool(fallback[v])}
             for v, i in enumerate(image_ids)]
    path.write_text(json.dumps({"model_format": model.format, "settings": settings,
                                "views": views}, indent=1), encoding="utf-8")


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m ctmvs_jax.data.colmap",
        description="Convert an undistorted COLMAP sparse model (PINHOLE / SIMPLE_PINHOLE; run "
                    "'colmap image_undistorter' first otherwise) and its images into an MVSNet "
                    "scene folder: OUT/images/{i:08}.jpg, OUT/cams/{i:08}_cam.txt (per-view depth "
                    "range from the sparse points), OUT/pair.txt, OUT/image_names.txt.")
    parser.add_argument("sparse_dir", type=Path, help="COLMAP model folder (cameras/images/"
                                                      "points3D .bin or .txt)")
    parser.add_argument("images_dir", type=Path, help="folder the model's image names are relative to")
    parser.add_argument("out", type=Path, help="output scene folder (created)")
    parser.add_argument("--num-depth", type=int, default=192, help="DEPTH_NUM of the cams (default 192)")
    parser.add_argument("--percentiles", type=float, nargs=2, default=(1.0, 99.0),
                        metavar=("LOW", "HIGH"), help="depth percentiles of each view's sparse "
                                                      "points (default 1 99)")
    parser.add_argument("--margin", type=float, default=0.1,
                        help="relative widening of the range: low*(1-m), high*(1+m) (default 0.1)")
    parser.add_argument("--max-sources", type=int, default=10,
                        help="source views per reference view in pair.txt (default 10)")
    parser.add_argument("--min-points", type=int, default=20,
                        help="views seeing fewer sparse points get the global range (default 20)")
    parser.add_argument("--order", choices=("name", "id"), default="name",
                        help="view order: by image name (default) or COLMAP image id")
    parser.add_argument("--jpeg-quality", type=int, default=95,
                        help="JPEG quality for non-JPEG images (JPEGs are copied; default 95)")
    parser.add_argument("--keep-principal-point", action="store_true",
                        help="copy cx, cy unchanged (colmap2mvsnet.py) instead of the -0.5 shift "
                             "from COLMAP's pixel-corner to MVSNet's pixel-centre convention")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty OUT")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    start = time.perf_counter()
    try:
        result = convert(args.sparse_dir, args.images_dir, args.out, num_depth=args.num_depth,
                         percentiles=tuple(args.percentiles), margin=args.margin,
                         max_sources=args.max_sources, min_points=args.min_points,
                         order=args.order, jpeg_quality=args.jpeg_quality,
                         half_pixel=not args.keep_principal_point, overwrite=args.overwrite,
                         progress=True)
    except (FileNotFoundError, FileExistsError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"{result.summary()} ({time.perf_counter() - start:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""COLMAP sparse models on disk: the text and binary readers (https://colmap.github.io/format.html).

All little-endian when binary:

- ``cameras.txt`` / ``cameras.bin``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]``; binary
  ``uint64 count``, then per camera ``int32 id, int32 model_id, uint64 width, uint64 height,
  float64 params[n(model)]``.
- ``images.txt`` / ``images.bin``: two lines per image, ``IMAGE_ID QW QX QY QZ TX TY TZ
  CAMERA_ID NAME`` and ``X Y POINT3D_ID ...`` (may be empty); binary ``uint64 count``, then
  ``int32 id, float64 qvec[4], float64 tvec[3], int32 camera_id, NAME\\0, uint64 n,
  n x (float64 x, float64 y, int64 point3D_id)``. ``point3D_id = -1``: none.
- ``points3D.txt`` / ``points3D.bin``: ``POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...``;
  binary ``uint64 count``, then ``uint64 id, float64 xyz[3], uint8 rgb[3], float64 error,
  uint64 track_length, track_length x (int32 image_id, int32 point2D_idx)``.

COLMAP 3.12+ also writes ``rigs`` and ``frames`` files; they are not read: each image's line
holds its camera's composed pose (``cam_from_world`` = sensor-from-rig x rig-from-world), also
in multi-camera rigs, and only registered images are written. Writers are not part of the
package (nothing here writes COLMAP models; the tests have their own,
``tests/colmap_writers.py``).
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Sequence

import numpy as np

from ..file_bytes import read_lines
from ..io import MVSFormatError, PathLike, require_file
from .model import (CAMERA_MODEL_IDS, CAMERA_MODELS, CameraModel, ColmapCamera, ColmapImage,
                    ColmapModel, Points3D)

__all__ = ["MODEL_FILES", "POINT2D_DTYPE", "read_model", "read_cameras_text", "read_images_text",
           "read_points3d_text", "read_cameras_binary", "read_images_binary",
           "read_points3d_binary"]

MODEL_FILES = ("cameras", "images", "points3D")
# One keypoint of images.bin.
POINT2D_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])


# ----------------------------------------------------------------------------------------------
# Text format
# ----------------------------------------------------------------------------------------------

def _data_lines(path: Path) -> list[tuple[int, str]]:
    """``(1-based line number, text)`` of every line that is not a ``#`` comment (blank kept).

    As COLMAP's readers, a comment may be indented. The text may carry a byte-order mark (UTF-8
    or UTF-16, as Windows tools write) and any line ends (:func:`~ctmvs_jax.data.file_bytes.read_lines`).
    """
    return [(i + 1, line) for i, line in enumerate(read_lines(path))
            if not line.lstrip().startswith("#")]


def _check_new_id(path: Path, lineno: int | None, what: str, new_id: int, seen) -> None:
    """Refuse an id already read: a model holds each camera / image / point id once."""
    if new_id in seen:
        raise MVSFormatError(path, lineno, f"{what} id {new_id} appears twice; expected unique "
                                           f"{what} ids")


def _check_pose(path: Path, lineno: int | None, image_id: int, pose: Sequence[float]) -> None:
    """Refuse a non-finite pose or a zero quaternion (no rotation; NaN cameras downstream)."""
    pose = np.asarray(pose, np.float64)
    if not np.isfinite(pose).all() or not np.linalg.norm(pose[:4]) > 1e-12:
        raise MVSFormatError(path, lineno, f"image {image_id}: expected a finite pose with a "
                                           f"non-zero quaternion QW QX QY QZ, got "
                                           f"{pose.tolist()}")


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
        _check_new_id(path, lineno, "camera", cam_id, cameras)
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
        _check_new_id(path, lineno, "image", image_id, images)
        _check_pose(path, lineno, image_id, pose)
        name = line.split(None, 9)[9].rstrip()  # the rest of the line: spaces in names kept
        points = lines[k][1].split() if k < len(lines) else []
        points_no = lines[k][0] if k < len(lines) else lineno + 1
        k += 1
        hint = " (each image line is followed by its POINTS2D line, empty when it has none)"
        if len(points) % 3:
            raise MVSFormatError(path, points_no, f"expected 'X Y POINT3D_ID' triples for image "
                                                  f"{image_id} ({name}), got {len(points)} "
                                                  f"fields{hint}")
        values = np.array(_numbers(path, points_no, points, float,
                                   f"'X Y POINT3D_ID' numbers for image {image_id}{hint}"),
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
    _check_unique_point_ids(path, np.array(ids))
    track = np.array([t for tr in tracks for t in tr], np.int64).reshape(-1, 2)
    return Points3D(np.array(ids), np.array(xyz), np.array(rgb), np.array(err),
                    np.concatenate([[0], np.cumsum(lengths)]), track[:, 0], track[:, 1])


def _check_unique_point_ids(path: Path, ids: np.ndarray) -> None:
    uniq, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        raise MVSFormatError(path, None, f"point3D id {int(uniq[counts > 1][0])} appears "
                                         f"{int(counts[counts > 1][0])} times; expected unique "
                                         f"point3D ids")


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

    def count(self, min_record: int, what: str) -> int:
        """The ``uint64`` number of records that opens a file, checked against its size (each
        record takes at least ``min_record`` bytes): a corrupt or non-COLMAP file gives an error,
        not an attempt to allocate its first 8 bytes' worth of records."""
        (count,) = self.unpack("Q", f"the number of {what}")
        left = len(self.data) - self.pos
        if count > left // min_record:
            raise MVSFormatError(self.path, None, f"the header says {count} {what}, but the "
                                                  f"{left} bytes after it hold at most "
                                                  f"{left // min_record} ({min_record} bytes or "
                                                  f"more each): expected a COLMAP binary file")
        return count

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


def read_cameras_binary(path: PathLike) -> dict[int, ColmapCamera]:
    """Read ``cameras.bin``: ``{camera_id: ColmapCamera}``."""
    reader = _Reader(require_file(path, "COLMAP cameras file"))
    cameras = {}
    count = reader.count(24, "cameras")
    for k in range(count):
        cam_id, model_id, width, height = reader.unpack("iiQQ", f"camera {k}'s id, model, size")
        if model_id not in CAMERA_MODELS:
            raise MVSFormatError(reader.path, None, f"camera {cam_id}: unknown camera model id "
                                                    f"{model_id}; expected one of "
                                                    f"{sorted(CAMERA_MODELS)}")
        model = CAMERA_MODELS[model_id]
        params = reader.array("<f8", model.num_params, f"camera {cam_id}'s {model.name} parameters")
        _check_new_id(reader.path, None, "camera", cam_id, cameras)
        cameras[cam_id] = ColmapCamera(cam_id, model.name, width, height, params.copy())
    reader.finish()
    return cameras


def read_images_binary(path: PathLike) -> dict[int, ColmapImage]:
    """Read ``images.bin``."""
    reader = _Reader(require_file(path, "COLMAP images file"))
    images = {}
    count = reader.count(73, "images")
    for k in range(count):
        image_id, *pose, camera_id = reader.unpack("i7di", f"image {k}'s id, qvec, tvec, camera id")
        _check_new_id(reader.path, None, "image", image_id, images)
        _check_pose(reader.path, None, image_id, pose)
        name = reader.string(f"image {image_id}'s name")
        (num,) = reader.unpack("Q", f"image {image_id}'s number of 2D points")
        pts = reader.array(POINT2D_DTYPE, num, f"image {image_id}'s 2D points")
        images[image_id] = ColmapImage(image_id, pose[:4], pose[4:], camera_id, name,
                                       np.stack([pts["x"], pts["y"]], -1), pts["id"])
    reader.finish()
    return images


def read_points3d_binary(path: PathLike) -> Points3D:
    """Read ``points3D.bin``."""
    reader = _Reader(require_file(path, "COLMAP points3D file"))
    count = reader.count(51, "points")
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
    _check_unique_point_ids(reader.path, ids)
    track = (np.concatenate(tracks) if tracks else np.zeros(0, np.int32)).reshape(-1, 2)
    return Points3D(ids, xyz, rgb, err, np.concatenate([[0], np.cumsum(lengths)]),
                    track[:, 0], track[:, 1])


# ----------------------------------------------------------------------------------------------
# Whole models
# ----------------------------------------------------------------------------------------------

_READERS = {".txt": (read_cameras_text, read_images_text, read_points3d_text),
            ".bin": (read_cameras_binary, read_images_binary, read_points3d_binary)}


def _model_ext(sparse_dir: Path, ext: str | None) -> str:
    """``.bin`` or ``.txt``: the explicit choice, else binary if any ``.bin`` file is there."""
    if ext is not None:
        if ext not in _READERS:
            raise ValueError(f"read_model: ext must be '.txt' or '.bin', got {ext!r}")
        return ext
    for candidate in (".bin", ".txt"):
        if any((sparse_dir / f"{name}{candidate}").is_file() for name in MODEL_FILES):
            return candidate
    expected = ", ".join(str((sparse_dir / f"{n}{e}").resolve()) for e in (".bin", ".txt") for n in MODEL_FILES)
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
             for name in MODEL_FILES}
    read_cams, read_ims, read_pts = _READERS[ext]
    return ColmapModel(read_cams(paths["cameras"]), read_ims(paths["images"]),
                       read_pts(paths["points3D"]), "binary" if ext == ".bin" else "text", paths)

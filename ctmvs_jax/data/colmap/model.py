"""COLMAP sparse-model data: camera models, cameras, images, 3D points, and quaternions.

The on-disk formats are read by :mod:`ctmvs_jax.data.colmap.formats`. ``(qvec, tvec)`` map world
to camera: ``x_cam = R(qvec) x_world + tvec``, ``qvec = (w, x, y, z)``. COLMAP puts the centre of
the top-left pixel at ``(0.5, 0.5)`` (the MVSNet files at ``(0, 0)``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["CameraModel", "CAMERA_MODELS", "CAMERA_MODEL_IDS", "SIMPLE_FOCAL_MODELS",
           "UnsupportedCameraError", "ColmapCamera", "ColmapImage", "Points3D", "ColmapModel",
           "qvec_to_rotmat", "rotmat_to_qvec"]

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


# As in COLMAP's src/colmap/sensor/models.h (ids 12-17: COLMAP 3.12+ / pycolmap 3.12+). Fisheye
# and equirectangular models are not perspective even with zero distortion (equidistant or
# spherical projection), so they are never accepted. The division models with k = 0 and EUCM
# with alpha = 0 (beta then plays no part) project exactly as a pinhole.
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
    CameraModel(12, "SIMPLE_DIVISION", 4, (3,)),
    CameraModel(13, "DIVISION", 5, (4,)),
    CameraModel(14, "SIMPLE_FISHEYE", 3, None),
    CameraModel(15, "FISHEYE", 4, None),
    CameraModel(16, "EUCM", 6, (4,)),
    CameraModel(17, "EQUIRECTANGULAR", 2, None),
)}
CAMERA_MODEL_IDS = {m.name: m.id for m in CAMERA_MODELS.values()}

# Perspective models with one focal length (params f cx cy ...); the others start fx fy cx cy.
SIMPLE_FOCAL_MODELS = frozenset({"SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_DIVISION"})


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

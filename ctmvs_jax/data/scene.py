"""A rendered synthetic scene (:class:`Scene`) and DTU's constants, shared by the generator
(:mod:`ctmvs_jax.data.synthetic`) and the layout writers (:mod:`ctmvs_jax.data.layouts`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import cameras as cam
from .render import SUPERSAMPLE, Lights, Primitives, render_view

# DTU's cam.txt depth line and lighting conditions.
DTU_DEPTH_MIN, DTU_DEPTH_INTERVAL, DTU_NUM_DEPTH = 425.0, 2.5, 192
DTU_NUM_LIGHTS = 7
DTU_EVAL_LIGHT = 3

__all__ = ["Scene", "DTU_DEPTH_MIN", "DTU_DEPTH_INTERVAL", "DTU_NUM_DEPTH", "DTU_NUM_LIGHTS",
           "DTU_EVAL_LIGHT"]


@dataclass
class Scene:
    """One rendered scene (``V`` views, ``L`` lighting conditions, ``H x W`` images).

    Attributes:
      name: e.g. ``"scan3"``; seed: the generator seed.
      images: uint8 ``[V, L, H, W, 3]`` RGB.
      depths: float32 ``[V, H, W]`` camera-z depth in mm, 0 where no surface.
      masks: bool ``[V, H, W]``: a surface inside ``[depth_min, depth_min + interval * D]``.
      intrinsics: float32 ``[V, 3, 3]`` at ``H x W``; extrinsics: float32 ``[V, 4, 4]``
        world-to-camera.
      points: float32 ``[P, 3]`` ground-truth surface points (every valid pixel of every view
        lifted to 3D, thinned on a ``point_spacing`` voxel grid); point_colors: uint8 ``[P, 3]``.
      pair_scores: float64 ``[V, V]`` MVSNet view-selection scores.
      depth_min / depth_interval / num_depth: the sweep written into the cam files.
      primitives / lights / atlas: the analytic scene description, to re-render at other
        resolutions (None for scenes of another renderer, e.g. :mod:`~ctmvs_jax.data.mesh_scenes`).
    """

    name: str
    seed: int
    images: np.ndarray
    depths: np.ndarray
    masks: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    points: np.ndarray
    point_colors: np.ndarray
    pair_scores: np.ndarray
    primitives: Primitives | None = None
    lights: Lights | None = None
    atlas: np.ndarray | None = field(default=None, repr=False)
    depth_min: float = DTU_DEPTH_MIN
    depth_interval: float = DTU_DEPTH_INTERVAL
    num_depth: int = DTU_NUM_DEPTH

    @property
    def num_views(self) -> int:
        return self.images.shape[0]

    @property
    def num_lights(self) -> int:
        return self.images.shape[1]

    @property
    def shape(self) -> tuple[int, int]:
        return self.images.shape[2], self.images.shape[3]

    @property
    def depth_max(self) -> float:
        return self.depth_min + self.depth_interval * self.num_depth

    def pairs(self, num_src: int = 10):
        """``pair.txt`` entries from the view-selection scores."""
        return cam.select_views(self.pair_scores, num_src)

    def render(self, intrinsic: np.ndarray, extrinsic: np.ndarray, height: int, width: int,
               shade: bool = False, supersample: int = SUPERSAMPLE):
        """Re-render this scene through any camera: ``(depth [H, W], images [L, H, W, 3] | None)``
        (``supersample``: :func:`~ctmvs_jax.data.render.render_view`)."""
        if self.primitives is None:
            raise ValueError(f"Scene.render: {self.name} has no analytic primitives to re-render "
                             "(it comes from another renderer)")
        atlas, lights = (self.atlas, self.lights) if shade else (None, None)
        depth, _, images = render_view(self.primitives, intrinsic, extrinsic, height, width,
                                       atlas, lights, supersample)
        return depth, images

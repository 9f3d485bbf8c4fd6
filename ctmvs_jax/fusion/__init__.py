"""Depth-map fusion into a coloured point cloud, vectorised and jit-compiled in JAX.

Three methods, all native (no fusibile binary, no ``cv2.remap`` round trips):

- ``normal`` (:mod:`.normal`): the geometric-consistency filter of MVSNet / CasMVSNet /
  TransMVSNet / CT-MVSNet ``test.py``. A reference pixel keeps its depth when its confidence
  exceeds ``conf_threshold`` and at least ``thres_view`` source views agree: projecting the
  pixel into the source view, reading the source depth there (bilinear) and projecting back
  lands within ``pix_threshold`` pixels of where it started, with a relative depth difference
  below ``rel_depth_threshold``. The fused depth is the mean of the reference depth and the
  consistent reprojected depths.
- ``dynamic`` (:mod:`.dynamic`): CT-MVSNet's (from D2HC-RMVSNet / TransMVSNet)
  ``dynamic_fusion.py`` for Tanks and Temples: the same per-pair test at levels ``i = 2..10``
  with thresholds ``i/4`` px and ``i/1300`` relative depth; a pixel passes when, for some level
  ``i``, at least ``i`` sources are consistent, or when ``thres_view`` sources pass the loosest
  level.
- ``gipuma`` (:mod:`.gipuma`): fusibile's disparity-consistency fusion (Galliani et al.), as
  MVSNet-family ``gipuma.py`` drives it: depths with probability below ``conf_threshold`` are
  zeroed, every remaining reference pixel is lifted to 3D and projected into every other view;
  a view is consistent when the disparities ``f * baseline / depth`` of the projected point and
  of the view's (bilinearly read) depth differ by less than ``disp_threshold``. Points with at
  least ``num_consistent`` consistent views are kept as the mean of the reference point and the
  consistent views' points (colours averaged too), and the pixels they hit in the other views
  are marked used so that those views do not emit the same surface again.

Modules: :mod:`.config` (:class:`FusionConfig`, re-exported from :mod:`ctmvs_jax.config`),
:mod:`.consistency` (the JAX geometry and the per-pair round-trip check), :mod:`.normal`,
:mod:`.dynamic`, :mod:`.gipuma` (one per method), :mod:`.results` (:class:`FusionResult`),
:mod:`.driver` (:func:`fuse`), :mod:`.save` (:func:`save_fusion`: cloud, masks, summary).

All geometry runs in float32 with elementwise multiply-adds (no matmul on pixel data, so no
TF32/bf16 on accelerators). Cameras: ``intrinsics [V, 3, 3]`` at the depth maps' resolution,
``extrinsics [V, 4, 4]`` world-to-camera; pixel centres sit on integer coordinates (as
``np.meshgrid(np.arange(W), np.arange(H))`` in the official code).
"""

from .config import METHODS, FusionConfig, Method
from .consistency import (GeometricCheck, check_geometric_consistency,
                          check_geometric_consistency_multi, depth_to_world, pixel_centers,
                          sample_image, world_to_pixel)
from .driver import fuse
from .results import FusionResult, colors_to_uint8, relabel_views
from .save import save_fusion

__all__ = [
    "METHODS", "Method", "FusionConfig", "FusionResult", "GeometricCheck", "fuse", "save_fusion",
    "check_geometric_consistency", "check_geometric_consistency_multi", "depth_to_world",
    "world_to_pixel", "pixel_centers", "sample_image", "colors_to_uint8", "relabel_views",
]

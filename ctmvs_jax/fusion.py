"""Depth-map fusion into a coloured point cloud, vectorised and jit-compiled in JAX.

Three methods, all native (no fusibile binary, no ``cv2.remap`` round trips):

- ``normal``: the geometric-consistency filter of MVSNet / CasMVSNet / TransMVSNet / CT-MVSNet
  ``test.py``. A reference pixel keeps its depth when its confidence exceeds ``conf_threshold``
  and at least ``thres_view`` source views agree: projecting the pixel into the source view,
  reading the source depth there (bilinear) and projecting back lands within ``pix_threshold``
  pixels of where it started, with a relative depth difference below ``rel_depth_threshold``.
  The fused depth is the mean of the reference depth and the consistent reprojected depths.
- ``dynamic``: CT-MVSNet's (from D2HC-RMVSNet / TransMVSNet) ``dynamic_fusion.py`` for Tanks and
  Temples: the same per-pair test at levels ``i = 2..10`` with thresholds ``i/4`` px and
  ``i/1300`` relative depth; a pixel passes when, for some level ``i``, at least ``i`` sources
  are consistent, or when ``thres_view`` sources pass the loosest level.
- ``gipuma``: fusibile's disparity-consistency fusion (Galliani et al.), as MVSNet-family
  ``gipuma.py`` drives it: depths with probability below ``conf_threshold`` are zeroed, every
  remaining reference pixel is lifted to 3D and projected into every other view; a view is
  consistent when the disparities ``f * baseline / depth`` of the projected point and of the
  view's (bilinearly read) depth differ by less than ``disp_threshold``. Points with at least
  ``num_consistent`` consistent views are kept as the mean of the reference point and the
  consistent views' points (colours averaged too), and the pixels they hit in the other views
  are marked used so that those views do not emit the same surface again.

All geometry runs in float32 with elementwise multiply-adds (no matmul on pixel data, so no
TF32/bf16 on accelerators). Cameras: ``intrinsics [V, 3, 3]`` at the depth maps' resolution,
``extrinsics [V, 4, 4]`` world-to-camera; pixel centres sit on integer coordinates (as
``np.meshgrid(np.arange(W), np.arange(H))`` in the official code).

Defaults (:class:`FusionConfig`) and where they come from:

- normal (``FusionConfig.dtu("normal")``): ``conf_threshold=0.03``, ``thres_view=5`` are the
  ``--conf`` / ``--thres_view`` defaults of CT-MVSNet ``test.py`` (TransMVSNet's are 0.3 / 5);
  1 px and 0.01 are hard-coded in ``check_geometric_consistency``; all sources of ``pair.txt``
  are used (the ``src_views[:num_view]`` cut is commented out there), i.e. the 10 DTU sources.
- dynamic (``FusionConfig.tnt()``): ``--photo_threshold=0.18 --thres_view=5`` from CT-MVSNet
  ``scripts/test_tnt.sh``; levels ``range(2, 11)``, ``i/4`` px, ``i/1300`` from
  ``dynamic_fusion.py``. Its DTU branch hard-codes a photo threshold of 0.3 and uses the
  argparse default ``thres_view=3`` (``FusionConfig.dtu("dynamic")``).
- gipuma (``FusionConfig.dtu("gipuma")``): ``--prob_threshold 0.01 --disp_threshold 0.25
  --num_consistent 3`` are the CT-MVSNet ``test.py`` defaults used by ``scripts/test_dtu.sh``
  (TransMVSNet: 0.05 / 0.25 / 5); ``normal_thresh=360`` degrees (never rejects; the normals
  fed to fusibile are fake constants anyway) and all views of the scene (fusibile's default,
  no view selection) from ``gipuma.py``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .metrics import atomic_write_bytes, dtu_ply_name, read_ply  # noqa: F401  (re-exported)

Method = Literal["normal", "dynamic", "gipuma"]
METHODS: tuple[str, ...] = ("normal", "dynamic", "gipuma")
_HIGHEST = jax.lax.Precision.HIGHEST


# --------------------------------------------------------------------------------------------
# Configuration and result types
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FusionConfig:
    """Thresholds of one fusion method. Use the presets :meth:`dtu`, :meth:`tnt`,
    :meth:`for_method`; the field defaults are CT-MVSNet's DTU ``normal`` fusion.

    Attributes:
      method: "normal", "dynamic" or "gipuma".
      conf_threshold: photometric threshold on the confidence map. normal / dynamic keep
        ``confidence > conf_threshold`` (official ``photo_mask``); gipuma zeroes depths with
        ``confidence < conf_threshold`` before fusing (official ``probability_filter``).
      thres_view: normal: minimum number of consistent source views; dynamic: the same count
        at the loosest level (the official code's leaked loop mask, see :func:`_dynamic_view`).
      max_src_views: sources per reference taken from the front of each ``pairs`` entry.
      pix_threshold: normal: reprojection error bound in pixels (``dist < 1``).
      rel_depth_threshold: normal: relative depth difference bound (``< 0.01``).
      dynamic_levels: dynamic: the levels ``i``; level ``i`` uses ``i * dynamic_pix_step`` px
        and ``i * dynamic_rel_step`` relative depth and needs ``i`` consistent sources.
      dynamic_pix_step / dynamic_rel_step: 1/4 and 1/1300 officially.
      disp_threshold: gipuma: bound on the disparity difference in pixels.
      num_consistent: gipuma: minimum number of consistent views.
      gipuma_all_views: gipuma: test against every other view of the scene (fusibile without
        view selection, as the official scripts run it); False uses the ``pairs`` sources.
      gipuma_subpixel: gipuma: lift a consistent view's point at the exact projected
        coordinates. False (default) is fusibile: the point is lifted from the *truncated*
        pixel ``(int)u, (int)v`` with the depth interpolated at ``(u, v)``, which biases the
        averaged points by up to a pixel footprint (small at DTU's 0.2-0.5 mm per pixel).
    """

    method: str = "normal"
    conf_threshold: float = 0.03
    thres_view: int = 5
    max_src_views: int = 10
    pix_threshold: float = 1.0
    rel_depth_threshold: float = 0.01
    dynamic_levels: tuple[int, ...] = tuple(range(2, 11))
    dynamic_pix_step: float = 1.0 / 4.0
    dynamic_rel_step: float = 1.0 / 1300.0
    disp_threshold: float = 0.25
    num_consistent: int = 3
    gipuma_all_views: bool = True
    gipuma_subpixel: bool = False

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"FusionConfig.method: expected one of {METHODS}, got {self.method!r}")
        if self.max_src_views < 1:
            raise ValueError(f"FusionConfig.max_src_views: expected >= 1, got {self.max_src_views}")
        if self.method == "dynamic" and not self.dynamic_levels:
            raise ValueError("FusionConfig.dynamic_levels: expected at least one level")
        if any(int(i) < 1 for i in self.dynamic_levels):
            raise ValueError(f"FusionConfig.dynamic_levels: expected positive levels, got "
                             f"{self.dynamic_levels}")

    @classmethod
    def dtu(cls, method: str = "normal") -> "FusionConfig":
        """CT-MVSNet's DTU settings for ``method`` (see the module docstring for sources)."""
        if method == "normal":
            return cls(method="normal", conf_threshold=0.03, thres_view=5)
        if method == "dynamic":
            return cls(method="dynamic", conf_threshold=0.3, thres_view=3)
        if method == "gipuma":
            return cls(method="gipuma", conf_threshold=0.01, disp_threshold=0.25, num_consistent=3)
        raise ValueError(f"unknown fusion method {method!r}: expected one of {METHODS}")

    @classmethod
    def tnt(cls, method: str = "dynamic") -> "FusionConfig":
        """CT-MVSNet's Tanks-and-Temples settings (``dynamic``, photo 0.18, thres_view 5);
        ``normal`` / ``gipuma`` have no official T&T setting and fall back to :meth:`dtu`."""
        if method == "dynamic":
            return cls(method="dynamic", conf_threshold=0.18, thres_view=5)
        return cls.dtu(method)

    @classmethod
    def for_method(cls, method: str) -> "FusionConfig":
        """The default of each method: DTU for normal / gipuma, T&T for dynamic (its use)."""
        return cls.tnt() if method == "dynamic" else cls.dtu(method)


@dataclass
class FusionResult:
    """A fused point cloud.

    Attributes:
      points: ``[P, 3]`` float32 world coordinates, grouped by reference view (in ``pairs``
        order; gipuma: ascending view index), row-major pixel order within a view.
      colors: ``[P, 3]`` uint8 RGB.
      view_masks: ``[V, H, W]`` bool, the pixels that produced a point (final masks).
      photo_masks: ``[V, H, W]`` bool, the photometric masks.
      geo_masks: ``[V, H, W]`` bool, the geometric masks (before the photometric mask; gipuma:
        enough consistent views, before the used-pixel exclusion).
      source_view: ``[P]`` int32, the reference view of each point.
      summary: points per view, method, thresholds, mask ratios (JSON-serialisable).
    """

    points: np.ndarray
    colors: np.ndarray
    view_masks: np.ndarray
    photo_masks: np.ndarray
    geo_masks: np.ndarray
    source_view: np.ndarray
    summary: dict = field(default_factory=dict)


class GeometricCheck(NamedTuple):
    """Per reference pixel result of the reference -> source -> reference round trip, ``[H, W]``
    each (``[S, H, W]`` from :func:`check_geometric_consistency_multi`).

    Fields: ``depth_reprojected`` (source depth carried back, in the reference camera),
    ``x_reprojected`` / ``y_reprojected`` (where it lands in the reference image), ``x_src`` /
    ``y_src`` (where the reference pixel projects in the source image), ``reproj_error``
    (pixel distance between the round trip's end and start), ``rel_depth_diff``
    (``|depth_reprojected - depth_ref| / depth_ref``), ``valid`` (reference depth > 0, in front
    of the source camera, sampled source depth > 0, back in front of the reference camera).
    Where ``valid`` is False, ``reproj_error`` and ``rel_depth_diff`` are ``inf`` so every
    threshold test fails (the official code gets inf/nan or large values there).
    """

    depth_reprojected: jax.Array
    x_reprojected: jax.Array
    y_reprojected: jax.Array
    x_src: jax.Array
    y_src: jax.Array
    reproj_error: jax.Array
    rel_depth_diff: jax.Array
    valid: jax.Array


# --------------------------------------------------------------------------------------------
# Geometry primitives (JAX, elementwise)
# --------------------------------------------------------------------------------------------


def pixel_grid(height: int, width: int) -> tuple[jax.Array, jax.Array]:
    """Integer pixel centres as float32 ``x [H, W]`` (column) and ``y [H, W]`` (row)."""
    y, x = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32),
                        jnp.arange(width, dtype=jnp.float32), indexing="ij")
    return x, y


def _apply_affine(matrix: jax.Array, vector: jax.Array, offset: jax.Array | None = None):
    """``matrix [3, 3] @ vector[..., 3] (+ offset [3])`` as explicit multiply-adds -> ``[..., 3]``."""
    out = (matrix[None, :, 0] * vector[..., 0:1] + matrix[None, :, 1] * vector[..., 1:2]
           + matrix[None, :, 2] * vector[..., 2:3]).reshape(vector.shape)
    return out if offset is None else out + offset


def _homogeneous_pixels(x: jax.Array, y: jax.Array) -> jax.Array:
    return jnp.stack([x, y, jnp.ones_like(x)], axis=-1)


def backproject(depth: jax.Array, intrinsic: jax.Array, extrinsic: jax.Array,
                x: jax.Array | None = None, y: jax.Array | None = None) -> jax.Array:
    """Lift pixels with depth to world coordinates.

    Args:
      depth: ``[...]`` depth along the camera z axis.
      intrinsic: ``[3, 3]``; extrinsic: ``[4, 4]`` world-to-camera.
      x, y: ``[...]`` pixel coordinates (default: the integer grid of a ``[H, W]`` depth).
    Returns:
      ``[..., 3]`` world points ``inv(E) @ [d * inv(K) @ (x, y, 1), 1]``.
    """
    if x is None or y is None:
        x, y = pixel_grid(*depth.shape)
    cam = _apply_affine(jnp.linalg.inv(intrinsic), _homogeneous_pixels(x, y)) * depth[..., None]
    cam_to_world = jnp.linalg.inv(extrinsic)
    return _apply_affine(cam_to_world[:3, :3], cam, cam_to_world[:3, 3])


def project(points: jax.Array, intrinsic: jax.Array, extrinsic: jax.Array):
    """World points ``[..., 3]`` -> pixel ``x [...]``, ``y [...]`` and camera depth ``z [...]``."""
    cam = _apply_affine(extrinsic[:3, :3], points, extrinsic[:3, 3])
    pix = _apply_affine(intrinsic, cam)
    return pix[..., 0] / pix[..., 2], pix[..., 1] / pix[..., 2], cam[..., 2]


def bilinear_sample(image: jax.Array, x: jax.Array, y: jax.Array,
                    padding: Literal["zeros", "border"] = "zeros") -> jax.Array:
    """Bilinear sampling with pixel centres at integer coordinates.

    Args:
      image: ``[H, W]`` or ``[H, W, C]``.
      x, y: ``[...]`` sample coordinates (column, row); non-finite values sample as outside.
      padding: "zeros": taps outside the image contribute 0 (``cv2.remap(INTER_LINEAR,
        BORDER_CONSTANT)``, which the official fusion uses, up to cv2's 1/32-pixel weight
        quantisation); "border": taps are clamped to the edge (a CUDA texture with linear
        filtering and clamp addressing, as fusibile reads its depth maps).
    Returns:
      ``[...]`` or ``[..., C]`` samples in the image's dtype.
    """
    height, width = image.shape[:2]
    channels = image.shape[2:]
    flat = image.reshape((height * width,) + channels)
    # Keep coordinates finite and in a small band around the image before the integer cast.
    x = jnp.clip(jnp.nan_to_num(x, nan=-2.0, posinf=width + 1.0, neginf=-2.0), -2.0, width + 1.0)
    y = jnp.clip(jnp.nan_to_num(y, nan=-2.0, posinf=height + 1.0, neginf=-2.0), -2.0, height + 1.0)
    x0 = jnp.floor(x)
    y0 = jnp.floor(y)
    fx = (x - x0).astype(image.dtype)
    fy = (y - y0).astype(image.dtype)
    x0 = x0.astype(jnp.int32)
    y0 = y0.astype(jnp.int32)
    out = 0.0
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            xi, yi = x0 + dx, y0 + dy
            xc = jnp.clip(xi, 0, width - 1)
            yc = jnp.clip(yi, 0, height - 1)
            value = flat[yc * width + xc]
            weight = wx * wy
            if padding == "zeros":
                inside = (xi >= 0) & (xi < width) & (yi >= 0) & (yi < height)
                weight = jnp.where(inside, weight, 0.0)
            elif padding != "border":
                raise ValueError(f"bilinear_sample: padding must be 'zeros' or 'border', got {padding!r}")
            if channels:
                weight = weight[..., None]
            out = out + weight * value
    return out


# --------------------------------------------------------------------------------------------
# The per-pair geometric check (normal and dynamic)
# --------------------------------------------------------------------------------------------


def _check_pair(depth_ref, k_ref, e_ref, depth_src, k_src, e_src) -> GeometricCheck:
    height, width = depth_ref.shape
    x_ref, y_ref = pixel_grid(height, width)
    ref_to_src = jnp.matmul(e_src, jnp.linalg.inv(e_ref), precision=_HIGHEST)
    src_to_ref = jnp.matmul(e_ref, jnp.linalg.inv(e_src), precision=_HIGHEST)
    # reference pixel -> reference camera -> source camera -> source pixel
    cam_ref = _apply_affine(jnp.linalg.inv(k_ref), _homogeneous_pixels(x_ref, y_ref)) * depth_ref[..., None]
    cam_src = _apply_affine(ref_to_src[:3, :3], cam_ref, ref_to_src[:3, 3])
    pix_src = _apply_affine(k_src, cam_src)
    x_src = pix_src[..., 0] / pix_src[..., 2]
    y_src = pix_src[..., 1] / pix_src[..., 2]
    # read the source depth there and carry it back to the reference camera
    sampled = bilinear_sample(depth_src, x_src, y_src, padding="zeros")
    cam_src_back = _apply_affine(jnp.linalg.inv(k_src), _homogeneous_pixels(x_src, y_src)) * sampled[..., None]
    cam_ref_back = _apply_affine(src_to_ref[:3, :3], cam_src_back, src_to_ref[:3, 3])
    depth_reprojected = cam_ref_back[..., 2]
    pix_ref = _apply_affine(k_ref, cam_ref_back)
    x_reprojected = pix_ref[..., 0] / pix_ref[..., 2]
    y_reprojected = pix_ref[..., 1] / pix_ref[..., 2]
    reproj_error = jnp.sqrt((x_reprojected - x_ref) ** 2 + (y_reprojected - y_ref) ** 2)
    rel_depth_diff = jnp.abs(depth_reprojected - depth_ref) / depth_ref
    valid = ((depth_ref > 0) & (cam_src[..., 2] > 0) & (sampled > 0) & (depth_reprojected > 0)
             & jnp.isfinite(reproj_error) & jnp.isfinite(rel_depth_diff))
    inf = jnp.float32(jnp.inf)
    return GeometricCheck(
        depth_reprojected=jnp.where(valid, depth_reprojected, 0.0),
        x_reprojected=x_reprojected, y_reprojected=y_reprojected, x_src=x_src, y_src=y_src,
        reproj_error=jnp.where(valid, reproj_error, inf),
        rel_depth_diff=jnp.where(valid, rel_depth_diff, inf),
        valid=valid)


check_geometric_consistency = jax.jit(_check_pair)
check_geometric_consistency.__doc__ = """Reference -> source -> reference round trip of every
reference pixel (jit-compiled).

Args:
  depth_ref: ``[H, W]`` reference depth; k_ref ``[3, 3]``; e_ref ``[4, 4]`` world-to-camera.
  depth_src: ``[H', W']`` source depth; k_src ``[3, 3]``; e_src ``[4, 4]``.
Returns:
  :class:`GeometricCheck` of ``[H, W]`` arrays. The official test is
  ``(reproj_error < 1) & (rel_depth_diff < 0.01)``.
"""

check_geometric_consistency_multi = jax.jit(
    jax.vmap(_check_pair, in_axes=(None, None, None, 0, 0, 0)))
check_geometric_consistency_multi.__doc__ = """:func:`check_geometric_consistency` vmapped over
source views: ``depth_src [S, H', W']``, ``k_src [S, 3, 3]``, ``e_src [S, 4, 4]`` ->
:class:`GeometricCheck` of ``[S, H, W]`` arrays."""


def _scan_sources(depths, intrinsics, extrinsics, ref, srcs, src_valid, step, init):
    """Run ``step(carry, check, ok)`` over the sources of ``ref`` with ``lax.scan``.

    One source at a time keeps memory at ``[H, W]`` per intermediate and lets XLA fuse each
    step into a few loops (reducing a vmapped ``[S, H, W]`` check makes XLA CPU recompute the
    check once per reduction).
    """
    d_ref, k_ref, e_ref = depths[ref], intrinsics[ref], extrinsics[ref]

    def body(carry, item):
        src, ok = item
        check = _check_pair(d_ref, k_ref, e_ref, depths[src], intrinsics[src], extrinsics[src])
        return step(carry, check, ok), None

    carry, _ = jax.lax.scan(body, init, (srcs, src_valid))
    return carry


@jax.jit
def _normal_view(depths, confidence_ref, intrinsics, extrinsics, ref, srcs, src_valid,
                 pix_threshold, rel_threshold, conf_threshold, thres_view):
    """Normal fusion of one reference view. ``srcs [S]`` int32 (padded), ``src_valid [S]`` bool.

    Returns (final mask, photo mask, geo mask, world points ``[H, W, 3]``, consistent count).
    """
    d_ref = depths[ref]

    def step(carry, check, ok):
        count, depth_sum = carry
        consistent = (check.reproj_error < pix_threshold) & (check.rel_depth_diff < rel_threshold) & ok
        return count + consistent, depth_sum + jnp.where(consistent, check.depth_reprojected, 0.0)

    init = (jnp.zeros(d_ref.shape, jnp.int32), jnp.zeros_like(d_ref))
    count, depth_sum = _scan_sources(depths, intrinsics, extrinsics, ref, srcs, src_valid, step, init)
    depth_avg = (depth_sum + d_ref) / (count + 1).astype(d_ref.dtype)
    photo = confidence_ref > conf_threshold
    geo = count >= thres_view
    final = photo & geo & (d_ref > 0)
    return final, photo, geo, backproject(depth_avg, intrinsics[ref], extrinsics[ref]), count


@jax.jit
def _dynamic_view(depths, confidence_ref, intrinsics, extrinsics, ref, srcs, src_valid,
                  levels, pix_step, rel_step, conf_threshold, thres_view):
    """Dynamic fusion of one reference view; ``levels [L]`` int32 (last = loosest).

    As in the official ``dynamic_fusion.py``: ``geo = (count_L >= thres_view) | any_i(count_i
    >= i)``, and the averaged depth uses the consistent sources of the *last* level (its
    ``check_geometric_consistency`` returns the loop's last mask, i = 10, for both the count
    ``geo_mask_sum`` and the zeroing of ``depth_reprojected``).
    """
    d_ref = depths[ref]
    lv = levels.astype(d_ref.dtype)[:, None, None]

    def step(carry, check, ok):
        counts, depth_sum = carry
        per_level = ((check.reproj_error[None] < lv * pix_step)
                     & (check.rel_depth_diff[None] < lv * rel_step) & ok)       # [L, H, W]
        depth_sum = depth_sum + jnp.where(per_level[-1], check.depth_reprojected, 0.0)
        return counts + per_level, depth_sum

    count_dtype = jnp.int8 if srcs.shape[0] < 127 else jnp.int32     # counts <= S; less traffic
    init = (jnp.zeros(levels.shape + d_ref.shape, count_dtype), jnp.zeros_like(d_ref))
    counts, depth_sum = _scan_sources(depths, intrinsics, extrinsics, ref, srcs, src_valid, step, init)
    dynamic_ok = jnp.any(counts >= levels[:, None, None], axis=0)
    count_last = counts[-1].astype(jnp.int32)
    depth_avg = (depth_sum + d_ref) / (count_last + 1).astype(d_ref.dtype)
    photo = confidence_ref > conf_threshold
    geo = (count_last >= thres_view) | dynamic_ok
    final = photo & geo & (d_ref > 0)
    return final, photo, geo, backproject(depth_avg, intrinsics[ref], extrinsics[ref]), count_last


# --------------------------------------------------------------------------------------------
# Gipuma (fusibile) disparity-consistency fusion
# --------------------------------------------------------------------------------------------


def _camera_center(extrinsic):
    return jnp.linalg.inv(extrinsic)[:3, 3]


@jax.jit
def _gipuma_view(depths, images, intrinsics, extrinsics, used, ref, srcs, src_valid,
                 disp_threshold, num_consistent, subpixel):
    """fusibile's kernel for one reference camera.

    Args:
      depths: ``[V, H, W]`` probability-filtered depths (0 = no depth).
      images: ``[V, H, W, 3]`` float colours.
      used: ``[V, H * W]`` bool, pixels already covered by an earlier reference's point.
      ref: reference index; srcs ``[S]`` the views to test, src_valid ``[S]`` bool.
      subpixel: bool scalar, see ``FusionConfig.gipuma_subpixel``.
    Returns:
      (accepted ``[H, W]``, geo ``[H, W]``, points ``[H, W, 3]``, colours ``[H, W, 3]``,
      consistent count ``[H, W]``, updated ``used``).
    """
    num_views, height, width = depths.shape
    d_ref = depths[ref]
    k_ref, e_ref = intrinsics[ref], extrinsics[ref]
    x_ref = backproject(d_ref, k_ref, e_ref)                                 # [H, W, 3]
    # per-source constants, computed once outside the loop
    k_src, e_src = intrinsics[srcs], extrinsics[srcs]
    k_src_inv = jnp.linalg.inv(k_src)
    cam_to_world = jnp.linalg.inv(e_src)
    baselines = jnp.linalg.norm(_camera_center(e_ref)[None] - cam_to_world[:, :3, 3], axis=-1)
    focal = k_ref[0, 0]

    def step(carry, item):
        x_sum, c_sum, count = carry
        src, ok, k_s, e_s, k_inv, c2w, baseline = item
        u, v, z = project(x_ref, k_s, e_s)
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height) & (z > 0) & ok
        d_s = bilinear_sample(depths[src], u, v, padding="border")
        disp_point = focal * baseline / z
        disp_map = focal * baseline / jnp.where(d_s > 0, d_s, 1.0)
        consistent = inside & (d_s > 0) & (jnp.abs(disp_point - disp_map) < disp_threshold)
        # fusibile lifts the view's point from the truncated pixel with the interpolated depth
        ui = jnp.clip(jnp.floor(jnp.where(inside, u, 0.0)), 0, width - 1)
        vi = jnp.clip(jnp.floor(jnp.where(inside, v, 0.0)), 0, height - 1)
        lift_x, lift_y = jnp.where(subpixel, u, ui), jnp.where(subpixel, v, vi)
        cam = _apply_affine(k_inv, _homogeneous_pixels(lift_x, lift_y)) * d_s[..., None]
        x_s = _apply_affine(c2w[:3, :3], cam, c2w[:3, 3])
        colour = bilinear_sample(images[src], u, v, padding="border")
        cm = consistent[..., None]
        carry = (x_sum + jnp.where(cm, x_s, 0.0), c_sum + jnp.where(cm, colour, 0.0),
                 count + consistent.astype(jnp.int32))
        flat = (vi * width + ui).astype(jnp.int32)
        return carry, (consistent, flat)

    init = (x_ref, images[ref], jnp.zeros((height, width), jnp.int32))
    xs = (srcs, src_valid, k_src, e_src, k_src_inv, cam_to_world, baselines)
    (x_sum, c_sum, count), (consistent, flat) = jax.lax.scan(step, init, xs)
    denom = (count + 1).astype(x_sum.dtype)[..., None]
    geo = (d_ref > 0) & (count >= num_consistent)
    accepted = geo & ~used[ref].reshape(height, width)
    # mark the pixels of the consistent views that this reference's points cover
    mark = consistent & accepted[None]
    index = jnp.where(mark, srcs[:, None, None] * (height * width) + flat, num_views * height * width)
    used = used.reshape(-1).at[index.reshape(-1)].set(True, mode="drop").reshape(used.shape)
    return accepted, geo, x_sum / denom, c_sum / denom, count, used


# --------------------------------------------------------------------------------------------
# Public driver
# --------------------------------------------------------------------------------------------


def _as_array(name: str, value, ndim: int, dtype=np.float32) -> np.ndarray:
    array = np.asarray(value)
    if array.ndim != ndim:
        raise ValueError(f"fuse: {name} must have {ndim} dimensions, got shape {array.shape}")
    return array.astype(dtype, copy=False)


def _validate_inputs(depths, confidences, images, intrinsics, extrinsics, pairs):
    depths = _as_array("depths [V, H, W]", depths, 3)
    num_views, height, width = depths.shape
    if confidences is None:
        confidences = np.ones_like(depths)
    confidences = _as_array("confidences [V, H, W]", confidences, 3)
    if confidences.shape != depths.shape:
        raise ValueError(f"fuse: confidences shape {confidences.shape} != depths shape {depths.shape}")
    if images is None:
        images = np.full((num_views, height, width, 3), 0.5, np.float32)
    images = _as_array("images [V, H, W, 3]", images, 4)
    if images.shape != (num_views, height, width, 3):
        raise ValueError(f"fuse: images must be [V, H, W, 3] = {(num_views, height, width, 3)} "
                         f"(RGB at the depth maps' resolution, float in [0, 1]), got {images.shape}")
    intrinsics = _as_array("intrinsics [V, 3, 3]", intrinsics, 3)
    extrinsics = _as_array("extrinsics [V, 4, 4]", extrinsics, 3)
    if intrinsics.shape != (num_views, 3, 3):
        raise ValueError(f"fuse: intrinsics must be [V, 3, 3] = {(num_views, 3, 3)}, got {intrinsics.shape}")
    if extrinsics.shape != (num_views, 4, 4):
        raise ValueError(f"fuse: extrinsics must be [V, 4, 4] = {(num_views, 4, 4)}, got {extrinsics.shape}")
    checked = []
    for entry in pairs:
        try:
            ref, srcs = entry
        except (TypeError, ValueError):
            raise ValueError(f"fuse: each pairs entry must be (ref_view, [src_views]), got {entry!r}") from None
        ref = int(ref)
        srcs = [int(s) for s in srcs]
        for view in [ref] + srcs:
            if not 0 <= view < num_views:
                raise ValueError(f"fuse: pairs entry ({ref}, {srcs}) names view {view}, outside "
                                 f"0..{num_views - 1}")
        if ref in srcs:
            raise ValueError(f"fuse: pairs entry for view {ref} lists itself as a source")
        if any(ref == r for r, _ in checked):
            raise ValueError(f"fuse: view {ref} appears twice as a reference in pairs")
        checked.append((ref, srcs))
    if not checked:
        raise ValueError("fuse: pairs is empty, nothing to fuse")
    return depths, confidences, images, intrinsics, extrinsics, checked


def _padded_sources(srcs: Sequence[int], width: int, ref: int):
    srcs = list(srcs)[:width]
    pad = width - len(srcs)
    ids = np.array(srcs + [ref] * pad, np.int32)
    valid = np.array([True] * len(srcs) + [False] * pad, bool)
    return ids, valid


def _colors_to_uint8(colors: np.ndarray) -> np.ndarray:
    """Float [0, 1] colours -> uint8 by truncation, as the official ``(color * 255).astype(np.uint8)``."""
    return np.clip(np.asarray(colors, np.float32) * 255.0, 0.0, 255.0).astype(np.uint8)


def fuse(depths, confidences, images, intrinsics, extrinsics, pairs,
         method: str | None = "normal", config: FusionConfig | None = None) -> FusionResult:
    """Fuse per-view depth maps into one coloured point cloud.

    Args:
      depths: ``[V, H, W]`` float depth maps (0 = no depth).
      confidences: ``[V, H, W]`` confidence / probability maps (None = all ones).
      images: ``[V, H, W, 3]`` RGB float in [0, 1] at the depth maps' resolution (None = grey).
      intrinsics: ``[V, 3, 3]`` at the depth maps' resolution; extrinsics ``[V, 4, 4]``
        world-to-camera.
      pairs: ``[(ref_view, [src_views...]), ...]`` as ``pair.txt`` gives; the first
        ``config.max_src_views`` sources are used (normal, dynamic; gipuma with
        ``gipuma_all_views=False``). Views that are no reference produce no points.
      method: "normal", "dynamic" or "gipuma"; None takes ``config.method``.
      config: thresholds; None = :meth:`FusionConfig.for_method`. Its ``method`` must match.
    Returns:
      :class:`FusionResult`.
    """
    if config is None:
        if method not in METHODS:
            raise ValueError(f"fuse: unknown method {method!r}: expected one of {METHODS}")
        config = FusionConfig.for_method(method)
    elif method is not None and method != config.method:
        raise ValueError(f"fuse: method={method!r} but config.method={config.method!r}; pass "
                         f"method=None to use the config's method or make them agree")
    depths, confidences, images, intrinsics, extrinsics, pairs = _validate_inputs(
        depths, confidences, images, intrinsics, extrinsics, pairs)
    if config.method == "gipuma":
        return _fuse_gipuma(depths, confidences, images, intrinsics, extrinsics, pairs, config)
    return _fuse_reprojection(depths, confidences, images, intrinsics, extrinsics, pairs, config)


def _fuse_reprojection(depths, confidences, images, intrinsics, extrinsics, pairs, config):
    num_views, height, width = depths.shape
    num_src = max(1, min(config.max_src_views, max(len(s) for _, s in pairs)))
    d_all, k_all, e_all = jnp.asarray(depths), jnp.asarray(intrinsics), jnp.asarray(extrinsics)
    outputs = []
    for ref, srcs in pairs:
        ids, valid = _padded_sources(srcs, num_src, ref)
        common = (d_all, jnp.asarray(confidences[ref]), k_all, e_all, jnp.int32(ref),
                  jnp.asarray(ids), jnp.asarray(valid))
        if config.method == "normal":
            out = _normal_view(*common, jnp.float32(config.pix_threshold),
                               jnp.float32(config.rel_depth_threshold),
                               jnp.float32(config.conf_threshold), jnp.int32(config.thres_view))
        else:
            out = _dynamic_view(*common, jnp.asarray(np.array(config.dynamic_levels, np.int32)),
                                jnp.float32(config.dynamic_pix_step),
                                jnp.float32(config.dynamic_rel_step),
                                jnp.float32(config.conf_threshold), jnp.int32(config.thres_view))
        outputs.append((ref, out))
    return _assemble(outputs, images, depths.shape, config, colour_from_reference=True)


def _fuse_gipuma(depths, confidences, images, intrinsics, extrinsics, pairs, config):
    num_views, height, width = depths.shape
    filtered = np.where(confidences < config.conf_threshold, 0.0, depths).astype(np.float32)
    d_all, img_all = jnp.asarray(filtered), jnp.asarray(images)
    k_all, e_all = jnp.asarray(intrinsics), jnp.asarray(extrinsics)
    sources = dict(pairs)
    refs = sorted(sources)  # fusibile processes the cameras in (sorted) order
    if config.gipuma_all_views:
        num_src = max(1, num_views - 1)
    else:
        num_src = max(1, min(config.max_src_views, max(len(s) for s in sources.values())))
    used = jnp.zeros((num_views, height * width), bool)
    outputs = []
    for ref in refs:
        srcs = [v for v in range(num_views) if v != ref] if config.gipuma_all_views else sources[ref]
        ids, valid = _padded_sources(srcs, num_src, ref)
        accepted, geo, points, colours, count, used = _gipuma_view(
            d_all, img_all, k_all, e_all, used, jnp.int32(ref), jnp.asarray(ids),
            jnp.asarray(valid), jnp.float32(config.disp_threshold), jnp.int32(config.num_consistent),
            jnp.bool_(config.gipuma_subpixel))
        photo = d_all[ref] > 0
        outputs.append((ref, (accepted, photo, geo, points, count, colours)))
    return _assemble(outputs, images, depths.shape, config, colour_from_reference=False)


def _thresholds(config: FusionConfig) -> dict:
    """The thresholds that ``config.method`` uses (for the summary)."""
    if config.method == "normal":
        names = ("conf_threshold", "pix_threshold", "rel_depth_threshold", "thres_view", "max_src_views")
    elif config.method == "dynamic":
        names = ("conf_threshold", "dynamic_levels", "dynamic_pix_step", "dynamic_rel_step",
                 "thres_view", "max_src_views")
    else:
        names = ("conf_threshold", "disp_threshold", "num_consistent", "gipuma_all_views",
                 "gipuma_subpixel")
    return {name: getattr(config, name) for name in names}


def _assemble(outputs, images, shape, config, colour_from_reference: bool) -> FusionResult:
    """Pull the per-view device results to the host and concatenate the masked points."""
    num_views, height, width = shape
    view_masks = np.zeros(shape, bool)
    photo_masks = np.zeros(shape, bool)
    geo_masks = np.zeros(shape, bool)
    points, colors, source = [], [], []
    per_view = {}
    for ref, out in outputs:
        final, photo, geo, xyz = (np.asarray(a) for a in out[:4])
        view_masks[ref], photo_masks[ref], geo_masks[ref] = final, photo, geo
        points.append(xyz[final].astype(np.float32))
        rgb = images[ref][final] if colour_from_reference else np.asarray(out[5])[final]
        colors.append(_colors_to_uint8(rgb))
        source.append(np.full(int(final.sum()), ref, np.int32))
        per_view[int(ref)] = {
            "points": int(final.sum()),
            "photo_ratio": float(photo.mean()),
            "geo_ratio": float(geo.mean()),
            "final_ratio": float(final.mean()),
        }
    points = np.concatenate(points) if points else np.zeros((0, 3), np.float32)
    colors = np.concatenate(colors) if colors else np.zeros((0, 3), np.uint8)
    source = np.concatenate(source) if source else np.zeros((0,), np.int32)
    summary = {
        "method": config.method,
        "thresholds": _thresholds(config),
        "config": dataclasses.asdict(config),
        "num_views": num_views,
        "resolution": [height, width],
        "total_points": int(len(points)),
        "points_per_view": {v: d["points"] for v, d in per_view.items()},
        "views": per_view,
    }
    return FusionResult(points, colors, view_masks, photo_masks, geo_masks, source, summary)


# --------------------------------------------------------------------------------------------
# Output files
# --------------------------------------------------------------------------------------------


def write_ply(path: str | os.PathLike, points, colors=None) -> None:
    """Write a binary little-endian PLY point cloud (float32 xyz, uchar rgba) via trimesh.

    Atomic: the file appears complete or not at all (temp file in the same folder, then
    ``os.replace``).

    Args:
      points: ``[P, 3]`` float; colors: ``[P, 3]`` or ``[P, 4]`` uint8 (None = no colour).
    """
    import trimesh

    points = np.asarray(points, np.float64).reshape(-1, 3)
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape[0] != points.shape[0] or colors.shape[1] not in (3, 4):
            raise ValueError(f"write_ply: colors must be [P, 3|4] with P={len(points)}, got {colors.shape}")
        if colors.dtype != np.uint8:
            raise ValueError(f"write_ply: colors must be uint8, got {colors.dtype}")
    cloud = trimesh.PointCloud(points, colors=colors)
    data = trimesh.exchange.ply.export_ply(cloud, encoding="binary")
    atomic_write_bytes(path, data)


def _json_default(value: Any):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def save_fusion(out_dir: str | os.PathLike, result: FusionResult, ply_name: str = "fused.ply",
                save_masks: bool = True) -> str:
    """Write the cloud (``out_dir/ply_name``), per-view masks (``mask/{view:08}_{photo,geo,
    final}.png``, the official layout) and ``fusion_summary.json``. Returns the PLY path."""
    from PIL import Image

    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    ply_path = os.path.join(out_dir, ply_name)
    write_ply(ply_path, result.points, result.colors)
    if save_masks:
        mask_dir = os.path.join(out_dir, "mask")
        os.makedirs(mask_dir, exist_ok=True)
        for view in sorted(int(v) for v in result.summary.get("views", {})):
            for kind, masks in (("photo", result.photo_masks), ("geo", result.geo_masks),
                                ("final", result.view_masks)):
                Image.fromarray(masks[view].astype(np.uint8) * 255).save(
                    os.path.join(mask_dir, f"{view:08d}_{kind}.png"))
    summary = dict(result.summary, ply=ply_name)
    atomic_write_bytes(os.path.join(out_dir, "fusion_summary.json"),
                        json.dumps(summary, indent=2, default=_json_default).encode())
    return ply_path


def read_pair_file(path: str | os.PathLike) -> list[tuple[int, list[int]]]:
    """Parse an MVSNet ``pair.txt`` -> ``[(ref_view, [src_views...]), ...]`` (scores dropped;
    views without sources skipped, as the official readers do)."""
    path = os.fspath(path)
    with open(path) as handle:
        tokens = handle.read().split()
    if not tokens:
        raise ValueError(f"{path}: empty pair file")
    count, pos, pairs = int(tokens[0]), 1, []
    for _ in range(count):
        try:
            ref = int(tokens[pos])
            num = int(tokens[pos + 1])
            srcs = [int(tokens[pos + 2 + 2 * k]) for k in range(num)]
        except (IndexError, ValueError) as err:
            raise ValueError(f"{path}: malformed entry after token {pos} (expected 'ref' then "
                             f"'n src score ...')") from err
        pos += 2 + 2 * num
        if srcs:
            pairs.append((ref, srcs))
    return pairs

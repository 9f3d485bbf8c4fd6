"""The geometry of fusion (JAX, elementwise) and the per-pair geometric consistency check.

All geometry runs in float32 with elementwise multiply-adds (no matmul on pixel data, so no
TF32/bf16 on accelerators). Cameras: ``intrinsic [3, 3]`` at the depth maps' resolution,
``extrinsic [4, 4]`` world-to-camera; pixel centres sit on integer coordinates (as
``np.meshgrid(np.arange(W), np.arange(H))`` in the official code).

- :func:`pixel_centers`, :func:`depth_to_world`, :func:`world_to_pixel`, :func:`sample_image`:
  the primitives (the numpy counterparts used by the data code are
  :func:`ctmvs_jax.data.cameras.backproject` / :func:`~ctmvs_jax.data.cameras.project`; the
  batched feature sampler of the network is :func:`ctmvs_jax.geometry.bilinear_sample`).
- :func:`check_geometric_consistency` (and ``_multi``): the reference -> source -> reference
  round trip of the official ``check_geometric_consistency``, as a :class:`GeometricCheck`.
- :func:`scan_sources`: run a per-source step over the sources of one reference with
  ``lax.scan`` (what the normal and dynamic methods use); :func:`padded_sources`: the fixed
  width source lists they scan over.
"""

from __future__ import annotations

from typing import Literal, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["GeometricCheck", "pixel_centers", "apply_affine", "homogeneous_pixels",
           "depth_to_world", "world_to_pixel", "sample_image", "check_geometric_consistency",
           "check_geometric_consistency_multi", "scan_sources", "padded_sources"]

_HIGHEST = jax.lax.Precision.HIGHEST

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


def pixel_centers(height: int, width: int) -> tuple[jax.Array, jax.Array]:
    """Integer pixel centres as float32 ``x [H, W]`` (column) and ``y [H, W]`` (row)."""
    y, x = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32),
                        jnp.arange(width, dtype=jnp.float32), indexing="ij")
    return x, y


def apply_affine(matrix: jax.Array, vector: jax.Array, offset: jax.Array | None = None):
    """``matrix [3, 3] @ vector[..., 3] (+ offset [3])`` as explicit multiply-adds -> ``[..., 3]``."""
    out = (matrix[None, :, 0] * vector[..., 0:1] + matrix[None, :, 1] * vector[..., 1:2]
           + matrix[None, :, 2] * vector[..., 2:3]).reshape(vector.shape)
    return out if offset is None else out + offset


def homogeneous_pixels(x: jax.Array, y: jax.Array) -> jax.Array:
    """Pixel coordinates ``x, y [...]`` -> homogeneous ``(x, y, 1)`` ``[..., 3]``."""
    return jnp.stack([x, y, jnp.ones_like(x)], axis=-1)


def depth_to_world(depth: jax.Array, intrinsic: jax.Array, extrinsic: jax.Array,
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
        x, y = pixel_centers(*depth.shape)
    cam = apply_affine(jnp.linalg.inv(intrinsic), homogeneous_pixels(x, y)) * depth[..., None]
    cam_to_world = jnp.linalg.inv(extrinsic)
    return apply_affine(cam_to_world[:3, :3], cam, cam_to_world[:3, 3])


def world_to_pixel(points: jax.Array, intrinsic: jax.Array, extrinsic: jax.Array):
    """World points ``[..., 3]`` -> pixel ``x [...]``, ``y [...]`` and camera depth ``z [...]``."""
    cam = apply_affine(extrinsic[:3, :3], points, extrinsic[:3, 3])
    pix = apply_affine(intrinsic, cam)
    return pix[..., 0] / pix[..., 2], pix[..., 1] / pix[..., 2], cam[..., 2]


def sample_image(image: jax.Array, x: jax.Array, y: jax.Array,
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
                raise ValueError(f"sample_image: padding must be 'zeros' or 'border', got {padding!r}")
            if channels:
                weight = weight[..., None]
            out = out + weight * value
    return out



# --------------------------------------------------------------------------------------------
# The per-pair geometric check (normal and dynamic)
# --------------------------------------------------------------------------------------------


def _check_pair(depth_ref, k_ref, e_ref, depth_src, k_src, e_src) -> GeometricCheck:
    height, width = depth_ref.shape
    x_ref, y_ref = pixel_centers(height, width)
    ref_to_src = jnp.matmul(e_src, jnp.linalg.inv(e_ref), precision=_HIGHEST)
    src_to_ref = jnp.matmul(e_ref, jnp.linalg.inv(e_src), precision=_HIGHEST)
    # reference pixel -> reference camera -> source camera -> source pixel
    cam_ref = apply_affine(jnp.linalg.inv(k_ref), homogeneous_pixels(x_ref, y_ref)) * depth_ref[..., None]
    cam_src = apply_affine(ref_to_src[:3, :3], cam_ref, ref_to_src[:3, 3])
    pix_src = apply_affine(k_src, cam_src)
    x_src = pix_src[..., 0] / pix_src[..., 2]
    y_src = pix_src[..., 1] / pix_src[..., 2]
    # read the source depth there and carry it back to the reference camera
    sampled = sample_image(depth_src, x_src, y_src, padding="zeros")
    cam_src_back = apply_affine(jnp.linalg.inv(k_src), homogeneous_pixels(x_src, y_src)) * sampled[..., None]
    cam_ref_back = apply_affine(src_to_ref[:3, :3], cam_src_back, src_to_ref[:3, 3])
    depth_reprojected = cam_ref_back[..., 2]
    pix_ref = apply_affine(k_ref, cam_ref_back)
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


def scan_sources(depths, intrinsics, extrinsics, ref, srcs, src_valid, step, init):
    """Run ``step(carry, check, ok)`` over the sources of ``ref`` with ``lax.scan``.

    Args:
      depths: ``[V, H, W]``; intrinsics ``[V, 3, 3]``; extrinsics ``[V, 4, 4]``.
      ref: int32 scalar, the reference view.
      srcs: ``[S]`` int32 source views (padded, see :func:`padded_sources`); src_valid ``[S]``
        bool, False for padding.
      step: ``(carry, GeometricCheck of [H, W] arrays, ok) -> carry``.
      init: the initial carry.
    Returns:
      the final carry.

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


def padded_sources(srcs: Sequence[int], width: int, ref: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``width`` of ``srcs`` padded with ``ref`` to ``width`` entries -> ``(ids [width]
    int32, valid [width] bool)`` (one compiled shape per width, padding masked out)."""
    srcs = list(srcs)[:width]
    pad = width - len(srcs)
    ids = np.array(srcs + [ref] * pad, np.int32)
    valid = np.array([True] * len(srcs) + [False] * pad, bool)
    return ids, valid


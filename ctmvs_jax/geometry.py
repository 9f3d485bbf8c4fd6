"""Geometry: projection matrices, resizing with PyTorch's conventions, bilinear sampling, the
differentiable homography warp and the cascade's depth hypotheses.

Layouts: features are NHWC (``[B, H, W, C]``), warped volumes NDHWC (``[B, D, H, W, C]``).
Projection matrices follow the official layout ``[..., 2, 4, 4]``: ``[..., 0, :, :]`` is the
world-to-camera extrinsic, ``[..., 1, :3, :3]`` the intrinsic at the stage's resolution.
Pixel coordinates put pixel centres on integers (``align_corners=True`` in PyTorch terms).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Projected points with z below this are behind (or on) the camera plane and sample zero.
MIN_PROJECTED_DEPTH = 1e-6


def compose_projection(proj_matrices: jax.Array) -> jax.Array:
    """``[..., 2, 4, 4]`` (extrinsic, intrinsic) -> ``[..., 4, 4]`` with ``P[:3, :4] = K @ E[:3, :4]``."""
    proj_matrices = jnp.asarray(proj_matrices)
    extrinsic = proj_matrices[..., 0, :, :]
    intrinsic = proj_matrices[..., 1, :3, :3]
    top = jnp.matmul(intrinsic, extrinsic[..., :3, :4], precision=jax.lax.Precision.HIGHEST)
    return extrinsic.at[..., :3, :4].set(top)


def _resize_axis(x: jax.Array, axis: int, out_size: int) -> jax.Array:
    """Linear resize along one axis with ``align_corners=False`` (half-pixel centres), no antialias.

    Matches ``torch.nn.functional.interpolate(mode="bilinear"/"trilinear", align_corners=False)``:
    ``src = (dst + 0.5) * in / out - 0.5`` clamped at 0, neighbours clamped to the edge.
    """
    in_size = x.shape[axis]
    if in_size == out_size:
        return x
    scale = in_size / out_size
    dst = jnp.arange(out_size, dtype=jnp.float32)
    src = jnp.maximum((dst + 0.5) * scale - 0.5, 0.0)
    lo = jnp.floor(src).astype(jnp.int32)
    lo = jnp.minimum(lo, in_size - 1)
    hi = jnp.minimum(lo + 1, in_size - 1)
    frac = (src - lo.astype(jnp.float32)).astype(x.dtype)
    shape = [1] * x.ndim
    shape[axis] = out_size
    frac = frac.reshape(shape)
    x_lo = jnp.take(x, lo, axis=axis)
    x_hi = jnp.take(x, hi, axis=axis)
    return x_lo * (1 - frac) + x_hi * frac


def resize_bilinear(x: jax.Array, height: int, width: int, spatial_axes: tuple[int, int]) -> jax.Array:
    """Bilinear resize of the two ``spatial_axes`` of ``x`` to ``(height, width)``, PyTorch's
    ``align_corners=False`` convention (no antialiasing, unlike ``jax.image.resize``)."""
    x = _resize_axis(x, spatial_axes[0], height)
    return _resize_axis(x, spatial_axes[1], width)


def upsample_nearest2x(x: jax.Array) -> jax.Array:
    """``[B, H, W, C] -> [B, 2H, 2W, C]`` nearest-neighbour (``F.interpolate(scale_factor=2)``)."""
    return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


def bilinear_sample(features: jax.Array, x: jax.Array, y: jax.Array) -> jax.Array:
    """Sample ``features [B, H, W, C]`` at pixel coordinates ``x, y [B, ...]`` with zero padding.

    Pixel centres are integers; each of the four bilinear corners outside the image contributes
    zero (``grid_sample(padding_mode="zeros", align_corners=True)``). Implemented as a row gather
    on the flattened ``[B, H*W, C]`` features (the fastest form on XLA's CPU backend).
    Returns ``[B, ..., C]``.
    """
    batch, height, width, channels = features.shape
    out_shape = x.shape
    x = x.reshape(batch, -1).astype(jnp.float32)
    y = y.reshape(batch, -1).astype(jnp.float32)
    x0 = jnp.floor(x)
    y0 = jnp.floor(y)
    wx1 = x - x0
    wy1 = y - y0
    x0 = x0.astype(jnp.int32)
    y0 = y0.astype(jnp.int32)
    flat = features.reshape(batch, height * width, channels)

    def corner(yi, xi, weight):
        valid = (xi >= 0) & (xi < width) & (yi >= 0) & (yi < height)
        index = jnp.clip(yi, 0, height - 1) * width + jnp.clip(xi, 0, width - 1)
        rows = jax.vmap(lambda f, i: jnp.take(f, i, axis=0))(flat, index)
        return rows * jnp.where(valid, weight, 0.0)[..., None].astype(features.dtype)

    sampled = (corner(y0, x0, (1 - wx1) * (1 - wy1))
               + corner(y0, x0 + 1, wx1 * (1 - wy1))
               + corner(y0 + 1, x0, (1 - wx1) * wy1)
               + corner(y0 + 1, x0 + 1, wx1 * wy1))
    return sampled.reshape(*out_shape, channels)


def project_reference_grid(src_proj: jax.Array, ref_proj: jax.Array, depth_hypotheses: jax.Array):
    """Source-view pixel coordinates of every reference pixel at every hypothesis depth.

    Args:
      src_proj, ref_proj: composed ``[B, 4, 4]`` projection matrices (:func:`compose_projection`).
      depth_hypotheses: ``[B, D, H, W]`` depths in the reference camera.
    Returns:
      ``(x, y, valid)``, each ``[B, D, H, W]``: source pixel coordinates and ``z > 1e-6``.
    """
    batch, num_depth, height, width = depth_hypotheses.shape
    proj = jnp.matmul(src_proj, jnp.linalg.inv(ref_proj))
    rotation = proj[:, :3, :3]
    translation = proj[:, :3, 3]
    ys, xs = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32),
                          jnp.arange(width, dtype=jnp.float32), indexing="ij")
    pixels = jnp.stack([xs.ravel(), ys.ravel(), jnp.ones(height * width, jnp.float32)])  # [3, HW]
    rotated = jnp.einsum("bij,jp->bip", rotation, pixels,
                         precision=jax.lax.Precision.HIGHEST)  # [B, 3, HW]
    depth = depth_hypotheses.reshape(batch, 1, num_depth, height * width).astype(jnp.float32)
    points = rotated[:, :, None, :] * depth + translation[:, :, None, None]  # [B, 3, D, HW]
    z = points[:, 2]
    valid = z > MIN_PROJECTED_DEPTH
    safe_z = jnp.where(valid, z, 1.0)
    x = points[:, 0] / safe_z
    y = points[:, 1] / safe_z
    shape = (batch, num_depth, height, width)
    return x.reshape(shape), y.reshape(shape), valid.reshape(shape)


@jax.jit
def warp_features(src_features: jax.Array, src_proj: jax.Array, ref_proj: jax.Array,
                  depth_hypotheses: jax.Array) -> jax.Array:
    """Differentiable homography warp of source features into the reference frustum.

    Matches the official ``homo_warping``: bilinear, zero padding, pixel centres on integers,
    points behind the camera sample zero.

    Args:
      src_features: ``[B, H, W, C]`` source-view features.
      src_proj, ref_proj: composed ``[B, 4, 4]`` projections at this resolution.
      depth_hypotheses: ``[B, D, H, W]``.
    Returns:
      ``[B, D, H, W, C]`` warped source volume.
    """
    x, y, valid = project_reference_grid(src_proj, ref_proj, depth_hypotheses)
    far = jnp.float32(-99.0)  # the official code moves invalid points far outside the image
    return bilinear_sample(src_features, jnp.where(valid, x, far), jnp.where(valid, y, far))


def base_depth_interval(depth_values: jax.Array) -> jax.Array:
    """``(dv[-1] - dv[0]) / len(dv)`` per sample, ``[B]`` (the official divides by D, not D-1)."""
    return (depth_values[:, -1] - depth_values[:, 0]) / depth_values.shape[1]


def uniform_depth_hypotheses(depth_values: jax.Array, num_depth: int, height: int,
                             width: int) -> jax.Array:
    """Stage 1: ``num_depth`` values evenly from ``dv[0]`` to ``dv[-1]``, ``[B, D, height, width]``."""
    depth_min = depth_values[:, 0]
    interval = (depth_values[:, -1] - depth_min) / (num_depth - 1)
    samples = depth_min[:, None] + jnp.arange(num_depth, dtype=depth_values.dtype)[None] * interval[:, None]
    return jnp.broadcast_to(samples[:, :, None, None], (depth_values.shape[0], num_depth, height, width))


def refined_depth_hypotheses(prev_depth: jax.Array, num_depth: int, interval: jax.Array,
                             image_size: tuple[int, int], stage_size: tuple[int, int]) -> jax.Array:
    """Stages 2/3: hypotheses centred on the previous stage's depth.

    The previous depth (gradient stopped) is bilinearly upsampled to the image size; samples run
    from ``d - D/2 * interval`` to ``d + D/2 * interval`` in ``D`` steps (not clamped to the depth
    range) and are then resized to the stage resolution with PyTorch's trilinear
    ``align_corners=False`` rule (a 2x2 mean for a 2x reduction).

    Args:
      prev_depth: ``[B, h, w]`` previous stage depth.
      num_depth: hypotheses at this stage.
      interval: ``[B]`` spacing unit, ``depth_interval_ratio * base interval``.
      image_size: ``(H, W)`` of the input images; stage_size: ``(H_s, W_s)``.
    Returns:
      ``[B, D, H_s, W_s]``.
    """
    prev_depth = jax.lax.stop_gradient(prev_depth)
    depth = resize_bilinear(prev_depth, image_size[0], image_size[1], spatial_axes=(1, 2))
    half_range = (num_depth / 2) * interval[:, None, None]
    depth_min = depth - half_range
    depth_max = depth + half_range
    step = (depth_max - depth_min) / (num_depth - 1)
    steps = jnp.arange(num_depth, dtype=depth.dtype)[None, :, None, None]
    samples = depth_min[:, None] + steps * step[:, None]
    return resize_bilinear(samples, stage_size[0], stage_size[1], spatial_axes=(2, 3))

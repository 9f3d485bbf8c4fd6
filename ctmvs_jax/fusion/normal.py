"""``normal`` fusion: the geometric-consistency filter of MVSNet / CasMVSNet / TransMVSNet /
CT-MVSNet ``test.py``.

A reference pixel keeps its depth when its confidence exceeds ``conf_threshold`` and at least
``thres_view`` source views agree: projecting the pixel into the source view, reading the source
depth there (bilinear) and projecting back lands within ``pix_threshold`` pixels of where it
started, with a relative depth difference below ``rel_depth_threshold``. The fused depth is the
mean of the reference depth and the consistent reprojected depths.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .consistency import depth_to_world, scan_sources

__all__ = ["normal_view"]


@jax.jit
def normal_view(depths, confidence_ref, intrinsics, extrinsics, ref, srcs, src_valid,
                pix_threshold, rel_threshold, conf_threshold, thres_view):
    """Normal fusion of one reference view (jit-compiled).

    Args:
      depths: ``[V, H, W]``; confidence_ref ``[H, W]``; intrinsics ``[V, 3, 3]``; extrinsics
        ``[V, 4, 4]`` world-to-camera.
      ref: int32 scalar; srcs ``[S]`` int32 (padded); src_valid ``[S]`` bool.
      pix_threshold, rel_threshold, conf_threshold: float32 scalars; thres_view: int32 scalar.
    Returns:
      (final mask, photo mask, geo mask, each ``[H, W]`` bool, world points ``[H, W, 3]`` of the
      averaged depth, consistent count ``[H, W]`` int32).
    """
    d_ref = depths[ref]

    def step(carry, check, ok):
        count, depth_sum = carry
        consistent = (check.reproj_error < pix_threshold) & (check.rel_depth_diff < rel_threshold) & ok
        return count + consistent, depth_sum + jnp.where(consistent, check.depth_reprojected, 0.0)

    init = (jnp.zeros(d_ref.shape, jnp.int32), jnp.zeros_like(d_ref))
    count, depth_sum = scan_sources(depths, intrinsics, extrinsics, ref, srcs, src_valid, step, init)
    depth_avg = (depth_sum + d_ref) / (count + 1).astype(d_ref.dtype)
    photo = confidence_ref > conf_threshold
    geo = count >= thres_view
    final = photo & geo & (d_ref > 0)
    return final, photo, geo, depth_to_world(depth_avg, intrinsics[ref], extrinsics[ref]), count


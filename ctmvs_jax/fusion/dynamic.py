"""``dynamic`` fusion: CT-MVSNet's (from D2HC-RMVSNet / TransMVSNet) ``dynamic_fusion.py`` for
Tanks and Temples.

The same per-pair test as ``normal`` at levels ``i = 2..10`` with thresholds ``i/4`` px and
``i/1300`` relative depth; a pixel passes when, for some level ``i``, at least ``i`` sources are
consistent, or when ``thres_view`` sources pass the loosest level.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .consistency import depth_to_world, scan_sources

__all__ = ["dynamic_view"]


@jax.jit
def dynamic_view(depths, confidence_ref, intrinsics, extrinsics, ref, srcs, src_valid,
                 levels, pix_step, rel_step, conf_threshold, thres_view):
    """Dynamic fusion of one reference view (jit-compiled); arguments as
    :func:`ctmvs_jax.fusion.normal.normal_view` with ``levels [L]`` int32 (last = loosest) and
    float32 ``pix_step`` / ``rel_step`` instead of the two thresholds. Returns (final, photo,
    geo, each ``[H, W]`` bool, world points ``[H, W, 3]``, last level's count ``[H, W]`` int32).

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
    counts, depth_sum = scan_sources(depths, intrinsics, extrinsics, ref, srcs, src_valid, step, init)
    dynamic_ok = jnp.any(counts >= levels[:, None, None], axis=0)
    count_last = counts[-1].astype(jnp.int32)
    depth_avg = (depth_sum + d_ref) / (count_last + 1).astype(d_ref.dtype)
    photo = confidence_ref > conf_threshold
    geo = (count_last >= thres_view) | dynamic_ok
    final = photo & geo & (d_ref > 0)
    return final, photo, geo, depth_to_world(depth_avg, intrinsics[ref], extrinsics[ref]), count_last

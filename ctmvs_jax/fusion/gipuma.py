"""``gipuma`` fusion: fusibile's disparity-consistency fusion (Galliani et al.), as the
MVSNet-family ``gipuma.py`` drives it.

Depths with probability below ``conf_threshold`` are zeroed, every remaining reference pixel is
lifted to 3D and projected into every other view; a view is consistent when the disparities
``f * baseline / depth`` of the projected point and of the view's (bilinearly read, border
clamped as a CUDA texture) depth differ by less than ``disp_threshold``. Points with at least
``num_consistent`` consistent views are kept as the mean of the reference point and the
consistent views' points (colours averaged too), and the pixels they hit in the other views are
marked used so that those views do not emit the same surface again. The references are visited
in ascending view order (fusibile's camera order).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .config import FusionConfig
from .consistency import (apply_affine, depth_to_world, homogeneous_pixels, padded_sources,
                          sample_image, world_to_pixel)
from .results import FusionResult, assemble

__all__ = ["gipuma_view", "fuse_gipuma"]


def _camera_center(extrinsic):
    return jnp.linalg.inv(extrinsic)[:3, 3]


@jax.jit
def gipuma_view(depths, images, intrinsics, extrinsics, used, ref, srcs, src_valid,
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
    x_ref = depth_to_world(d_ref, k_ref, e_ref)                              # [H, W, 3]
    # per-source constants, computed once outside the loop
    k_src, e_src = intrinsics[srcs], extrinsics[srcs]
    k_src_inv = jnp.linalg.inv(k_src)
    cam_to_world = jnp.linalg.inv(e_src)
    baselines = jnp.linalg.norm(_camera_center(e_ref)[None] - cam_to_world[:, :3, 3], axis=-1)
    focal = k_ref[0, 0]

    def step(carry, item):
        x_sum, c_sum, count = carry
        src, ok, k_s, e_s, k_inv, c2w, baseline = item
        u, v, z = world_to_pixel(x_ref, k_s, e_s)
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height) & (z > 0) & ok
        d_s = sample_image(depths[src], u, v, padding="border")
        disp_point = focal * baseline / z
        disp_map = focal * baseline / jnp.where(d_s > 0, d_s, 1.0)
        consistent = inside & (d_s > 0) & (jnp.abs(disp_point - disp_map) < disp_threshold)
        # fusibile lifts the view's point from the truncated pixel with the interpolated depth
        ui = jnp.clip(jnp.floor(jnp.where(inside, u, 0.0)), 0, width - 1)
        vi = jnp.clip(jnp.floor(jnp.where(inside, v, 0.0)), 0, height - 1)
        lift_x, lift_y = jnp.where(subpixel, u, ui), jnp.where(subpixel, v, vi)
        cam = apply_affine(k_inv, homogeneous_pixels(lift_x, lift_y)) * d_s[..., None]
        x_s = apply_affine(c2w[:3, :3], cam, c2w[:3, 3])
        colour = sample_image(images[src], u, v, padding="border")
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


def fuse_gipuma(depths: np.ndarray, confidences: np.ndarray, images: np.ndarray,
                intrinsics: np.ndarray, extrinsics: np.ndarray, pairs: list[tuple[int, list[int]]],
                config: FusionConfig) -> FusionResult:
    """Gipuma fusion of validated inputs (see :func:`ctmvs_jax.fusion.fuse`): ``depths`` /
    ``confidences [V, H, W]``, ``images [V, H, W, 3]``, ``intrinsics [V, 3, 3]``,
    ``extrinsics [V, 4, 4]``, ``pairs [(ref, [srcs])]``."""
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
        ids, valid = padded_sources(srcs, num_src, ref)
        accepted, geo, points, colours, count, used = gipuma_view(
            d_all, img_all, k_all, e_all, used, jnp.int32(ref), jnp.asarray(ids),
            jnp.asarray(valid), jnp.float32(config.disp_threshold), jnp.int32(config.num_consistent),
            jnp.bool_(config.gipuma_subpixel))
        photo = d_all[ref] > 0
        outputs.append((ref, (accepted, photo, geo, points, count, colours)))
    return assemble(outputs, images, depths.shape, config, colour_from_reference=False)

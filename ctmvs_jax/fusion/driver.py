"""The fusion entry point :func:`fuse`: input checks, then the method's per-reference loop."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .config import METHODS, FusionConfig, default_fusion
from .consistency import padded_sources
from .dynamic import dynamic_view
from .gipuma import fuse_gipuma
from .normal import normal_view
from .results import FusionResult, assemble

__all__ = ["fuse", "fuse_reprojection", "validate_inputs"]


def _as_array(name: str, value, ndim: int, dtype=np.float32) -> np.ndarray:
    array = np.asarray(value)
    if array.ndim != ndim:
        raise ValueError(f"fuse: {name} must have {ndim} dimensions, got shape {array.shape}")
    return array.astype(dtype, copy=False)


def validate_inputs(depths, confidences, images, intrinsics, extrinsics, pairs):
    """Check and convert :func:`fuse`'s inputs (shapes as there) -> float32 arrays and
    ``[(ref, [srcs])]`` with int views; errors name the argument and the expected shape."""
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
      config: thresholds; None = :func:`ctmvs_jax.config.default_fusion`. Its ``method`` must match.
    Returns:
      :class:`FusionResult`.
    """
    if config is None:
        if method not in METHODS:
            raise ValueError(f"fuse: unknown method {method!r}: expected one of {METHODS}")
        config = default_fusion(method)
    elif method is not None and method != config.method:
        raise ValueError(f"fuse: method={method!r} but config.method={config.method!r}; pass "
                         f"method=None to use the config's method or make them agree")
    depths, confidences, images, intrinsics, extrinsics, pairs = validate_inputs(
        depths, confidences, images, intrinsics, extrinsics, pairs)
    if config.method == "gipuma":
        return fuse_gipuma(depths, confidences, images, intrinsics, extrinsics, pairs, config)
    return fuse_reprojection(depths, confidences, images, intrinsics, extrinsics, pairs, config)


def fuse_reprojection(depths: np.ndarray, confidences: np.ndarray, images: np.ndarray,
                      intrinsics: np.ndarray, extrinsics: np.ndarray,
                      pairs: list[tuple[int, list[int]]], config: FusionConfig) -> FusionResult:
    """Normal or dynamic fusion (``config.method``) of validated inputs, one reference view
    at a time (shapes as :func:`fuse`)."""
    num_src = max(1, min(config.max_src_views, max(len(s) for _, s in pairs)))
    d_all, k_all, e_all = jnp.asarray(depths), jnp.asarray(intrinsics), jnp.asarray(extrinsics)
    outputs = []
    for ref, srcs in pairs:
        ids, valid = padded_sources(srcs, num_src, ref)
        common = (d_all, jnp.asarray(confidences[ref]), k_all, e_all, jnp.int32(ref),
                  jnp.asarray(ids), jnp.asarray(valid))
        if config.method == "normal":
            out = normal_view(*common, jnp.float32(config.pix_threshold),
                              jnp.float32(config.rel_depth_threshold),
                              jnp.float32(config.conf_threshold), jnp.int32(config.thres_view))
        else:
            out = dynamic_view(*common, jnp.asarray(np.array(config.dynamic_levels, np.int32)),
                               jnp.float32(config.dynamic_pix_step),
                               jnp.float32(config.dynamic_rel_step),
                               jnp.float32(config.conf_threshold), jnp.int32(config.thres_view))
        outputs.append((ref, out))
    return assemble(outputs, images, depths.shape, config, colour_from_reference=True)


"""Fusion settings: :class:`FusionConfig` lives in the config tree (:mod:`ctmvs_jax.config`,
section ``fusion``) with its official presets (:func:`ctmvs_jax.config.fusion_preset`, whose
docstring gives their sources); this module re-exports it and adds :func:`method_thresholds`.
"""

from __future__ import annotations

from ctmvs_jax.config import METHODS, FusionConfig, Method, default_fusion, fusion_preset

__all__ = ["FusionConfig", "METHODS", "Method", "method_thresholds", "fusion_preset",
           "default_fusion"]


def method_thresholds(config: FusionConfig) -> dict:
    """The thresholds that ``config.method`` uses, ``{field: value}`` (for the summary)."""
    if config.method == "normal":
        names = ("conf_threshold", "pix_threshold", "rel_depth_threshold", "thres_view", "max_src_views")
    elif config.method == "dynamic":
        names = ("conf_threshold", "dynamic_levels", "dynamic_pix_step", "dynamic_rel_step",
                 "thres_view", "max_src_views")
    else:
        names = ("conf_threshold", "disp_threshold", "num_consistent", "gipuma_all_views",
                 "gipuma_subpixel")
    return {name: getattr(config, name) for name in names}

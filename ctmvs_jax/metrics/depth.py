"""Depth-map errors against GT depth maps (numpy; the evaluation's, not the training's).

:func:`depth_errors` reports ``abs_err`` / ``abs_err_median`` / ``rmse`` / ``rel_err`` /
``within_{t}`` over any matching shapes. The jit-able per-image training metrics (``EPE``,
``abs_depth_error``, ``within_{t}mm``) are :func:`ctmvs_jax.losses.depth_metrics`.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

__all__ = ["depth_errors"]


def depth_errors(pred, gt, mask=None, thresholds: Sequence[float] = (2, 4, 8)) -> dict:
    """Depth-map errors over the valid pixels (any matching shapes, e.g. ``[H, W]``, ``[V, H, W]``).

    Args:
      pred, gt: depth arrays; mask: bool array (default ``gt > 0``; always ANDed with finite
        values).
      thresholds: absolute error thresholds in depth units (mm for DTU: 2, 4, 8).
    Returns:
      ``abs_err`` (mean |pred - gt|), ``abs_err_median``, ``rmse``, ``rel_err`` (mean
      |pred - gt| / gt), ``within_{t}`` (percent of pixels with |error| < t) per threshold,
      ``n_valid``.
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"depth_errors: pred shape {pred.shape} != gt shape {gt.shape}")
    valid = gt > 0 if mask is None else np.asarray(mask, bool)
    if valid.shape != gt.shape:
        raise ValueError(f"depth_errors: mask shape {valid.shape} != gt shape {gt.shape}")
    valid = valid & np.isfinite(pred) & np.isfinite(gt)
    err = np.abs(pred[valid] - gt[valid])
    out: dict[str, float] = {"n_valid": int(valid.sum())}
    if err.size == 0:
        out.update(abs_err=math.nan, abs_err_median=math.nan, rmse=math.nan, rel_err=math.nan)
        out.update({f"within_{t:g}": math.nan for t in thresholds})
        return out
    out["abs_err"] = float(err.mean())
    out["abs_err_median"] = float(np.median(err))
    out["rmse"] = float(np.sqrt(np.mean(err ** 2)))
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = err / np.abs(gt[valid])
    out["rel_err"] = float(np.mean(rel[np.isfinite(rel)])) if np.isfinite(rel).any() else math.nan
    for t in thresholds:
        out[f"within_{t:g}"] = float(100.0 * np.mean(err < t))
    return out

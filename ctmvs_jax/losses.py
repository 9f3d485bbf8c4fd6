"""Losses (pure, jit-able, batched, masked).

- :func:`cross_entropy_loss`: the official per-stage CE against the one-hot hypothesis nearest
  to the ground truth.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

CE_LOG_EPS = 1e-6


def nearest_hypothesis_index(hypotheses: jax.Array, depth_gt: jax.Array) -> jax.Array:
    """``argmin_d |hypotheses - gt|`` (first on ties), ``[B, H, W]`` int32.

    Args:
      hypotheses: ``[B, D, H, W]``; depth_gt: ``[B, H, W]``. A GT outside the hypotheses falls
      into the nearest edge bin (not masked), as the official code.
    """
    return jnp.argmin(jnp.abs(hypotheses - depth_gt[:, None]), axis=1).astype(jnp.int32)


def cross_entropy_loss(prob_volume: jax.Array, depth_gt: jax.Array, mask: jax.Array,
                       hypotheses: jax.Array, target_index: jax.Array | None = None) -> jax.Array:
    """Masked cross-entropy of one stage (official ``cross_entropy_loss``).

    ``mean_B( sum_hw(mask * -log(p[target] + 1e-6)) / (sum_hw(mask) + 1e-6) )``.

    Args:
      prob_volume, hypotheses: ``[B, D, H, W]``; depth_gt, mask: ``[B, H, W]`` (mask > 0.5 valid).
      target_index: optional ``[B, H, W]`` precomputed target bins.
    Returns:
      scalar loss.
    """
    if target_index is None:
        target_index = nearest_hypothesis_index(hypotheses, depth_gt)
    valid = (mask > 0.5).astype(jnp.float32)
    picked = jnp.take_along_axis(prob_volume.astype(jnp.float32), target_index[:, None], axis=1)[:, 0]
    per_pixel = -jnp.log(picked + CE_LOG_EPS)
    per_image = jnp.sum(per_pixel * valid, axis=(1, 2)) / (jnp.sum(valid, axis=(1, 2)) + CE_LOG_EPS)
    return jnp.mean(per_image)

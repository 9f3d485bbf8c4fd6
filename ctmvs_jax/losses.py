"""Losses and depth metrics (pure, jit-able, batched, masked).

- :func:`cross_entropy_loss`: the official per-stage CE against the one-hot hypothesis nearest
  to the ground truth.
- :func:`feature_metric_loss`: the paper's FM loss (Eqs. for ``p'_i``, ``p''``, ``upsilon``,
  ``Upsilon``), written correctly: normalised sampling, every sample of the batch, every source
  view, masks, on device and differentiable (the official code's bugs are listed in
  ``../shared/REFERENCE.md``).
- :func:`cascade_loss`: ``sum_s w_s (lambda1 CE_s + lambda2 FM_s)`` over the stages.
- :func:`depth_metrics`: EPE, absolute depth error and the share of pixels within 2 / 4 / 8 mm.

Shapes: depth maps ``[B, H, W]``, probability volumes / hypotheses ``[B, D, H, W]``, features
``[B, H, W, C]`` (NHWC), source-view maps ``[B, N-1, H, W]``, projection matrices
``[B, N, 2, 4, 4]`` (the official (extrinsic, intrinsic) layout at the stage's resolution).
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import jax
import jax.numpy as jnp

from ctmvs_jax.config import FM_FORMS
from ctmvs_jax.data.samples import STAGES
from ctmvs_jax.geometry import MIN_PROJECTED_DEPTH, bilinear_sample, compose_projection

CE_LOG_EPS = 1e-6
# The FM ratio's epsilon: keeps the denominator away from zero (the paper's varepsilon; 1e-8 as
# the official code).
FM_EPS = 1e-8
# The paper's acceptable range [upsilon_1, upsilon_2] of the feature ratio; the official code
# clamps to OFFICIAL_FM_CLAMP instead.
PAPER_FM_CLAMP = (0.6, 1.7)
OFFICIAL_FM_CLAMP = (1.2, 3.5)
# A source depth is read only where every bilinear corner that carries weight is valid GT.
FULL_COVERAGE = 1.0 - 1e-4
# Far outside every image: where a projection lands behind the camera.
OUTSIDE = -1e4
DEPTH_THRESHOLDS_MM = (2.0, 4.0, 8.0)


def nearest_hypothesis_index(hypotheses: jax.Array, depth_gt: jax.Array) -> jax.Array:
    """``argmin_d |hypotheses - gt|`` (first on ties), ``[B, H, W]`` int32.

    Args:
      hypotheses: ``[B, D, H, W]``; depth_gt: ``[B, H, W]``. A GT outside the hypotheses falls
      into the nearest edge bin (not masked), as the official code.
    """
    return jnp.argmin(jnp.abs(hypotheses - depth_gt[:, None]), axis=1).astype(jnp.int32)


def _masked_image_mean(values: jax.Array, valid: jax.Array, eps: float) -> jax.Array:
    """``sum_hw(valid * values) / (sum_hw(valid) + eps)`` per image, ``[B]``."""
    return jnp.sum(values * valid, axis=(1, 2)) / (jnp.sum(valid, axis=(1, 2)) + eps)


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
    return jnp.mean(_masked_image_mean(per_pixel, valid, CE_LOG_EPS))


def smooth_l1(x: jax.Array, beta: float = 1.0) -> jax.Array:
    """Elementwise ``torch.nn.functional.smooth_l1_loss`` (Huber with ``beta``), no reduction."""
    absolute = jnp.abs(x)
    return jnp.where(absolute < beta, 0.5 * jnp.square(x) / beta, absolute - 0.5 * beta)


# ----------------------------------------------------------------------------------------------
# Feature metric (FM) loss
# ----------------------------------------------------------------------------------------------

def transfer_pixels(x: jax.Array, y: jax.Array, depth: jax.Array, from_proj: jax.Array,
                    to_proj: jax.Array):
    """Lift pixels ``(x, y)`` of one camera with ``depth`` to 3D and project them into another.

    Args:
      x, y, depth: ``[B, ...]`` pixel coordinates (integer pixel centres) and camera-z depths.
      from_proj, to_proj: composed ``[B, 4, 4]`` projections (:func:`compose_projection`).
    Returns:
      ``(x', y', z')`` in the target camera, each ``[B, ...]``; ``x'``, ``y'`` are only meaningful
      where ``z' > MIN_PROJECTED_DEPTH``.
    """
    transform = jnp.matmul(to_proj, jnp.linalg.inv(from_proj), precision=jax.lax.Precision.HIGHEST)
    shape = x.shape
    batch = shape[0]
    homogeneous = jnp.stack([x * depth, y * depth, depth, jnp.ones_like(depth)], axis=1)
    homogeneous = homogeneous.reshape(batch, 4, -1)
    q = jnp.einsum("bij,bjp->bip", transform, homogeneous, precision=jax.lax.Precision.HIGHEST)
    z = q[:, 2]
    safe_z = jnp.where(z > MIN_PROJECTED_DEPTH, z, 1.0)
    return (q[:, 0] / safe_z).reshape(shape), (q[:, 1] / safe_z).reshape(shape), z.reshape(shape)


def _inside(x: jax.Array, y: jax.Array, height: int, width: int) -> jax.Array:
    """Points whose four bilinear corners all lie in the image (no zero padding mixed in)."""
    return (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)


def reproject_through_source(depth_pred, ref_proj, src_proj, src_depth, src_mask):
    """Reference pixel ``p`` -> ``p'_i`` (with the predicted depth) -> ``p''`` (with the source GT).

    Args:
      depth_pred: ``[B, H, W]``; ref_proj, src_proj: composed ``[B, 4, 4]``;
      src_depth, src_mask: ``[B, H, W]`` the source view's GT depth and validity.
    Returns:
      ``(x'', y'', valid)``, each ``[B, H, W]``: the back-projected reference coordinates and
      where the whole round trip is defined (in front of both cameras, inside both images,
      source GT valid at every bilinear corner used).
    """
    batch, height, width = depth_pred.shape
    ys, xs = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32),
                          jnp.arange(width, dtype=jnp.float32), indexing="ij")
    xs = jnp.broadcast_to(xs, (batch, height, width))
    ys = jnp.broadcast_to(ys, (batch, height, width))
    x_src, y_src, z_src = transfer_pixels(xs, ys, depth_pred, ref_proj, src_proj)
    in_front = z_src > MIN_PROJECTED_DEPTH
    x_src = jnp.where(in_front, x_src, OUTSIDE)
    y_src = jnp.where(in_front, y_src, OUTSIDE)
    valid_src = (src_mask > 0.5).astype(jnp.float32)
    depth_and_coverage = jnp.stack([src_depth * valid_src, valid_src], axis=-1)
    sampled = bilinear_sample(depth_and_coverage, x_src, y_src)
    coverage = sampled[..., 1]
    depth_src = sampled[..., 0] / jnp.maximum(coverage, FULL_COVERAGE)
    valid = in_front & (coverage >= FULL_COVERAGE) & (depth_src > MIN_PROJECTED_DEPTH)
    x_back, y_back, z_back = transfer_pixels(x_src, y_src, depth_src, src_proj, ref_proj)
    valid &= (z_back > MIN_PROJECTED_DEPTH) & _inside(x_back, y_back, height, width)
    return x_back, y_back, valid


def feature_metric_weight(depth_pred: jax.Array, feature_ori: jax.Array, feature_amt: jax.Array,
                          src_depths: jax.Array, src_masks: jax.Array, proj_matrices: jax.Array,
                          clamp: tuple[float, float] = PAPER_FM_CLAMP, eps: float = FM_EPS):
    """The paper's feature-metric weight ``Upsilon`` of every reference pixel.

    For source view ``i``: ``p'_i`` = ``p`` projected with the predicted depth ``D_0(p)``;
    ``D_i^gt`` read there bilinearly; ``p''`` = ``p'_i`` lifted with ``D_i^gt`` and projected
    back into the reference. Per channel ``|upsilon| = (|F^(p'') - F^(p)| + eps) /
    (|F(p'') - F(p)| + eps)`` (``F`` before AMT, ``F^`` after, sampled bilinearly at ``p''``;
    ``eps`` in the numerator too, so ``upsilon = 1`` where both differences vanish) and
    ``Upsilon_i = mean_c log(clip(|upsilon|, *clamp))``.

    Views are combined by averaging ``Upsilon_i`` over the views where the round trip is valid:
    each source view is an independent reprojection of ``p`` and gives its own ``p''``, so its
    ratio is a separate measurement (a geometric mean of the clipped ratios). Summing the warped
    features over views first, as the official code does, lets differences of different views
    cancel and makes the weight depend on the number of views.

    Args:
      depth_pred: ``[B, H, W]`` predicted (winner-take-all) depth; no gradient flows through it.
      feature_ori, feature_amt: ``[B, H, W, C]`` reference features before / after AMT.
      src_depths, src_masks: ``[B, N-1, H, W]`` source GT depths and validity.
      proj_matrices: ``[B, N, 2, 4, 4]`` at this stage's resolution.
      clamp: ``(upsilon_1, upsilon_2)``; eps: the ratio's epsilon.
    Returns:
      ``(weight [B, H, W], valid [B, H, W] bool)``: ``weight`` is 0 where no view is valid.
    """
    depth_pred = jax.lax.stop_gradient(depth_pred.astype(jnp.float32))
    feature_ori = feature_ori.astype(jnp.float32)
    feature_amt = feature_amt.astype(jnp.float32)
    proj = compose_projection(jnp.asarray(proj_matrices, jnp.float32))
    ref_proj = proj[:, 0]
    log_lo, log_hi = jnp.log(clamp[0]), jnp.log(clamp[1])

    def one_view(src_proj, src_depth, src_mask):
        x_back, y_back, valid = reproject_through_source(depth_pred, ref_proj, src_proj, src_depth,
                                                        src_mask)
        x_back, y_back = jax.lax.stop_gradient(x_back), jax.lax.stop_gradient(y_back)
        diff_ori = jnp.abs(bilinear_sample(feature_ori, x_back, y_back) - feature_ori)
        diff_amt = jnp.abs(bilinear_sample(feature_amt, x_back, y_back) - feature_amt)
        log_ratio = jnp.log(diff_amt + eps) - jnp.log(diff_ori + eps)
        weight = jnp.mean(jnp.clip(log_ratio, log_lo, log_hi), axis=-1)
        return jnp.where(valid, weight, 0.0), valid

    weights, valid = jax.vmap(one_view, in_axes=(1, 1, 1))(
        proj[:, 1:], src_depths.astype(jnp.float32), src_masks.astype(jnp.float32))
    count = jnp.sum(valid, axis=0)
    weight = jnp.sum(weights, axis=0) / jnp.maximum(count, 1)
    return weight, count > 0


def feature_metric_loss(depth_pred: jax.Array, depth_gt: jax.Array, mask: jax.Array,
                        feature_ori: jax.Array, feature_amt: jax.Array, src_depths: jax.Array,
                        src_masks: jax.Array, proj_matrices: jax.Array,
                        clamp: tuple[float, float] = PAPER_FM_CLAMP,
                        eps: float = FM_EPS, form: str = "paper") -> jax.Array:
    """The FM loss of one stage, in one of three forms (``form``):

    - ``"paper"`` (Eq. 10 as written): ``mean_B( sum_p(m * Upsilon * |D - D_gt|) / (sum_p(m)
      + 1e-6) )``: the weight outside the L2 norm of the (scalar) depth error;
    - ``"hybrid"``: the same with the official smooth-L1 of the error instead of its norm
      (what this project used before the forms were measured);
    - ``"official"`` (``models/loss.py``): ``mean_{B, p} smooth_l1(Upsilon * D - Upsilon *
      D_gt)``: the weight inside the smooth-L1 and the mean over *all* pixels (the official
      code has no mask; pixels without a valid source view get ``Upsilon = 0`` here).
      Use it with the official clamp ``(1.2, 3.5)``.

    ``m`` is the reference mask AND at least one valid source view
    (:func:`feature_metric_weight`). ``D`` is the winner-take-all depth, so the loss trains the
    network only through ``Upsilon`` (the features before and after AMT), and not where the
    clamp is active.

    Args:
      depth_pred, depth_gt, mask: ``[B, H, W]`` (mask > 0.5 valid).
      feature_ori, feature_amt: ``[B, H, W, C]``; src_depths, src_masks: ``[B, N-1, H, W]``;
      proj_matrices: ``[B, N, 2, 4, 4]``; clamp, eps: see :func:`feature_metric_weight`.
    Returns:
      scalar loss.
    """
    if form not in FM_FORMS:  # before the weight's warps, which run op by op outside jit
        raise ValueError(f"feature_metric_loss: form must be one of {', '.join(FM_FORMS)}, "
                         f"got {form!r}")
    weight, has_view = feature_metric_weight(depth_pred, feature_ori, feature_amt, src_depths,
                                             src_masks, proj_matrices, clamp, eps)
    depth_pred = jax.lax.stop_gradient(depth_pred.astype(jnp.float32))
    if form == "official":
        return jnp.mean(smooth_l1(weight * depth_pred - weight * depth_gt))
    valid = ((mask > 0.5) & has_view).astype(jnp.float32)
    if form == "paper":
        error = jnp.abs(depth_pred - depth_gt)
    else:
        error = smooth_l1(depth_pred - depth_gt)
    return jnp.mean(_masked_image_mean(weight * error, valid, CE_LOG_EPS))


# ----------------------------------------------------------------------------------------------
# The cascade's loss
# ----------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class LossWeights:
    """``sum_s stage_weights[s] * (ce_weight * CE_s + fm_weight * FM_s)`` (paper: 2, 1.2, 1/1/1).

    ``fm_weight = 0`` skips the FM loss entirely (then the batch needs no source-view GT).
    """

    ce_weight: float = 2.0
    fm_weight: float = 1.2
    stage_weights: tuple[float, ...] = (1.0, 1.0, 1.0)
    fm_clamp: tuple[float, float] = PAPER_FM_CLAMP
    fm_eps: float = FM_EPS
    fm_form: str = "paper"


def cascade_loss(outputs: Mapping, batch: Mapping, weights: LossWeights = LossWeights(),
                 target_index: Mapping[str, jax.Array] | None = None):
    """The training loss of the three-stage cascade.

    Args:
      outputs: the model's outputs (``outputs[stage]`` with ``prob_volume``, ``depth_values``,
        ``depth``, ``feature_ori``, ``feature_amt``).
      batch: ``depth[stage]``, ``mask[stage]`` ``[B, H_s, W_s]``; for the FM loss also
        ``src_depths[stage]``, ``src_masks[stage]`` ``[B, N-1, H_s, W_s]`` and
        ``proj_matrices[stage]`` ``[B, N, 2, 4, 4]``.
      weights: :class:`LossWeights`.
      target_index: optional ``{stage: [B, H_s, W_s]}`` CE target bins (teacher forcing).
    Returns:
      ``(total, terms)`` with ``terms[f"{stage}/ce"]``, ``[f"{stage}/fm"]`` (when used),
      ``[f"{stage}/loss"]`` and ``["total"]`` (scalars).
    """
    if len(weights.stage_weights) != len(STAGES):
        raise ValueError(f"LossWeights.stage_weights: expected {len(STAGES)} entries, got "
                         f"{weights.stage_weights}")
    terms = {}
    total = jnp.zeros((), jnp.float32)
    for stage, stage_weight in zip(STAGES, weights.stage_weights):
        out = outputs[stage]
        gt, mask = batch["depth"][stage], batch["mask"][stage]
        ce = cross_entropy_loss(out["prob_volume"], gt, mask, out["depth_values"],
                                None if target_index is None else target_index[stage])
        stage_loss = weights.ce_weight * ce
        terms[f"{stage}/ce"] = ce
        if weights.fm_weight:
            fm = feature_metric_loss(out["depth"], gt, mask, out["feature_ori"], out["feature_amt"],
                                     batch["src_depths"][stage], batch["src_masks"][stage],
                                     batch["proj_matrices"][stage], weights.fm_clamp,
                                     weights.fm_eps, weights.fm_form)
            stage_loss = stage_loss + weights.fm_weight * fm
            terms[f"{stage}/fm"] = fm
        terms[f"{stage}/loss"] = stage_loss
        total = total + stage_weight * stage_loss
    terms["total"] = total
    return total, terms


# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------

def depth_metrics(depth: jax.Array, depth_gt: jax.Array, mask: jax.Array,
                  thresholds: tuple[float, ...] = DEPTH_THRESHOLDS_MM) -> dict[str, jax.Array]:
    """Depth errors of each image over its valid pixels (jit-able; reduce over the batch yourself).

    Args:
      depth, depth_gt, mask: ``[B, H, W]`` (mask > 0.5 valid).
      thresholds: absolute error thresholds in depth units (mm on DTU).
    Returns:
      per image ``[B]``: ``abs_depth_error`` (mean |D - D_gt|, as the official
      ``AbsDepthError_metrics``), ``within_{t}mm`` (percent of valid pixels with error < t),
      and ``abs_error_sum`` / ``valid_pixels``, whose ratio pooled over a data set is the EPE
      (the end-point error of every valid pixel, not averaged per image first).
      Images without valid pixels give 0 (and ``valid_pixels`` 0).
    """
    valid = (mask > 0.5).astype(jnp.float32)
    error = jnp.abs(depth.astype(jnp.float32) - depth_gt)
    count = jnp.sum(valid, axis=(1, 2))
    safe = jnp.maximum(count, 1.0)
    out = {
        "abs_error_sum": jnp.sum(error * valid, axis=(1, 2)),
        "valid_pixels": count,
    }
    out["abs_depth_error"] = out["abs_error_sum"] / safe
    for t in thresholds:
        out[f"within_{t:g}mm"] = 100.0 * jnp.sum((error < t) * valid, axis=(1, 2)) / safe
    return out


def batch_depth_metrics(depth: jax.Array, depth_gt: jax.Array, mask: jax.Array,
                        thresholds: tuple[float, ...] = DEPTH_THRESHOLDS_MM
                        ) -> dict[str, jax.Array]:
    """:func:`depth_metrics` reduced over a batch: per-image means averaged over the images, and
    ``epe`` = all valid pixels' mean absolute error (scalars)."""
    per_image = depth_metrics(depth, depth_gt, mask, thresholds)
    out = {k: jnp.mean(v) for k, v in per_image.items()
           if k not in ("abs_error_sum", "valid_pixels")}
    out["epe"] = jnp.sum(per_image["abs_error_sum"]) / jnp.maximum(
        jnp.sum(per_image["valid_pixels"]), 1.0)
    return out

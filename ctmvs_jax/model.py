"""The CT-MVSNet cascade: FeatureNet -> AMT -> (cost volume -> [DFGA] -> 3D U-Net -> WTA) x 3.

Inputs follow the official layout; internally everything is channels-last.
"""

from __future__ import annotations

from typing import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from ctmvs_jax.attention import AMT
from ctmvs_jax.config import FLOAT32_PARTS, CTMVSNetConfig
from ctmvs_jax.cost_volume import DepthNet
from ctmvs_jax.feature_net import FeatureNet
from ctmvs_jax.geometry import (base_depth_interval, compose_projection, refined_depth_hypotheses,
                                uniform_depth_hypotheses)
from ctmvs_jax.op_forms import resolve_ops
from ctmvs_jax.unet3d import CostRegNet

SIZE_MULTIPLE = 32  # three stride-2 3D convs at 1/4 resolution


def check_image_size(height: int, width: int) -> None:
    """Raise ``ValueError`` unless H and W are multiples of 32, naming the nearest valid size."""
    if height % SIZE_MULTIPLE or width % SIZE_MULTIPLE:
        nearest = lambda s: max(SIZE_MULTIPLE, int(round(s / SIZE_MULTIPLE)) * SIZE_MULTIPLE)
        raise ValueError(
            f"CT-MVSNet needs image height and width that are multiples of {SIZE_MULTIPLE} (the "
            f"3D U-Net downsamples the 1/4-resolution cost volume three times); got "
            f"{height}x{width}, nearest valid size {nearest(height)}x{nearest(width)}")


def depth_from_probability(prob_volume: jax.Array, hypotheses: jax.Array):
    """Winner-take-all depth and photometric confidence.

    Args:
      prob_volume, hypotheses: ``[B, D, H, W]``.
    Returns:
      ``(depth [B, H, W], confidence [B, H, W])``: the hypothesis with the largest probability
      (first on ties) and that probability.
    """
    index = jnp.argmax(prob_volume, axis=1)
    depth = jnp.take_along_axis(hypotheses, index[:, None], axis=1)[:, 0]
    return depth, jnp.max(prob_volume, axis=1)


class CTMVSNet(nn.Module):
    """CT-MVSNet (Wang et al., MMM 2024).

    ``__call__(images, proj_matrices, depth_values, train=False)``:

    Args:
      images: ``[B, N, 3, H, W]`` RGB in [0, 1] (official layout; view 0 is the reference), or
        ``[B, N, H, W, 3]`` with ``images_layout="NHWC"``. H, W multiples of 32, N >= 2.
      proj_matrices: ``{"stage1": [B, N, 2, 4, 4], "stage2": ..., "stage3": ...}`` (extrinsic,
        intrinsic at the stage's resolution), or a sequence of three such arrays.
      depth_values: ``[B, D_full]`` depth range samples (only first, last and length are used).
      train: batch statistics in BatchNorm (call ``apply`` with ``mutable=["batch_stats"]``).
      stage_hypotheses: optional ``{stage_index: [B, D_s, H_s, W_s]}`` feeding a stage fixed
        depth hypotheses (teacher forcing, e.g. for parity checks).
    Returns:
      ``{"stage1": {...}, "stage2": {...}, "stage3": {...}, "depth", "photometric_confidence"}``;
      each stage holds ``depth [B, H_s, W_s]``, ``photometric_confidence [B, H_s, W_s]``,
      ``prob_volume [B, D_s, H_s, W_s]``, ``depth_values [B, D_s, H_s, W_s]`` (the hypotheses),
      ``feature_ori`` / ``feature_amt`` (reference-view features before / after AMT,
      ``[B, H_s, W_s, C_s]``).

    With ``mutable=["intermediates"]`` the features of every view are also returned
    (``intermediates/features_ori`` and ``features_amt``: per stage ``[B, N, H_s, W_s, C_s]``).
    """

    config: CTMVSNetConfig = CTMVSNetConfig()
    axis_name: str | None = None

    @nn.compact
    def __call__(self, images, proj_matrices, depth_values, train: bool = False,
                 images_layout: str = "NCHW",
                 stage_hypotheses: Mapping[int, jax.Array] | None = None):
        cfg = self.config
        dtype = jnp.dtype(cfg.dtype)
        if images_layout == "NCHW":
            if images.ndim != 5 or images.shape[2] != 3:
                raise ValueError(f"images: expected [B, N, 3, H, W], got shape {images.shape}")
            images = jnp.moveaxis(images, 2, -1)
        elif images_layout != "NHWC":
            raise ValueError(f"images_layout: expected 'NCHW' or 'NHWC', got {images_layout!r}")
        if images.ndim != 5 or images.shape[-1] != 3:
            raise ValueError(f"images: expected [B, N, H, W, 3] for NHWC, got shape {images.shape}")
        batch, views, height, width, _ = images.shape
        if views < 2:
            raise ValueError(
                f"images: CT-MVSNet needs N >= 2 views (a reference and a source), got N={views}")
        check_image_size(height, width)
        if isinstance(proj_matrices, Mapping):
            proj_matrices = [proj_matrices[f"stage{s + 1}"] for s in range(cfg.num_stages)]
        for stage, proj in enumerate(proj_matrices):
            if proj.shape != (batch, views, 2, 4, 4):
                raise ValueError(f"proj_matrices stage{stage + 1}: expected shape "
                                 f"{(batch, views, 2, 4, 4)}, got {proj.shape}")
        forms = resolve_ops(cfg.ops)  # "auto": by jax.default_backend() at trace time
        bn = dict(bn_decay=cfg.bn_momentum, bn_eps=cfg.bn_eps, axis_name=self.axis_name, dtype=dtype,
                  ops=forms)

        # Parts kept in float32 under a lower-precision dtype (CTMVSNetConfig.keep_float32).
        part = {name: jnp.float32 if name in cfg.keep_float32 else dtype for name in FLOAT32_PARTS}
        view_major = jnp.swapaxes(images, 0, 1)  # [N, B, H, W, 3]
        if train or self.is_initializing():
            # Views folded view-major into the batch; one BatchNorm group per view.
            pyramid = FeatureNet(cfg.feature_base_channels, remat_heads=cfg.remat_feature_heads,
                                 name="feature", **{**bn, "dtype": part["features"]})(
                view_major.reshape(views * batch, height, width, 3), train, views)
            pyramid = [f.reshape(views, batch, *f.shape[1:]) for f in pyramid]
        else:
            # Inference: one view at a time, so memory does not grow with N. Flax's default
            # (check_constancy_invariants=True) traces the scan body once more, to check that
            # the broadcast variables do not depend on the loop (nothing here writes them): the
            # same program, the forward traced in about half the time (docs/performance.md,
            # "Persistent compilation cache"). cost_volume.build_cost_volume's scan does too.
            per_view = nn.scan(FeatureNet, variable_broadcast=["params", "batch_stats"],
                               split_rngs={"params": False}, methods=["view_step"],
                               check_constancy_invariants=False)
            _, pyramid = per_view(cfg.feature_base_channels, name="feature",
                                  **{**bn, "dtype": part["features"]}).view_step(
                None, view_major)
        pyramid = [jnp.swapaxes(f, 0, 1) for f in pyramid]  # [B, N, h, w, C]
        self.sow("intermediates", "features_ori", tuple(pyramid))
        enhanced = AMT(cfg.amt_layers, cfg.amt_patch_sizes, cfg.attention_embed_dim,
                       cfg.attention_heads, cfg.amt_ffn_ratio, cfg.layer_norm_eps,
                       part["amt"], ops=forms, name="AMT")(pyramid)
        self.sow("intermediates", "features_amt", tuple(enhanced))

        depth_values = jnp.asarray(depth_values, jnp.float32)
        interval = base_depth_interval(depth_values)
        depth_net = DepthNet(remat_view_costs=cfg.remat_view_costs, name="DepthNet",
                             **{**bn, "dtype": part["cost_volume"]})
        outputs = {}
        prev_depth = prev_raw_cost = None
        for stage in range(cfg.num_stages):
            features = enhanced[stage]
            stage_h, stage_w = features.shape[2:4]
            num_depth = cfg.ndepths[stage]
            proj = compose_projection(jnp.asarray(proj_matrices[stage], jnp.float32))
            if stage_hypotheses is not None and stage in stage_hypotheses:
                hypotheses = jnp.asarray(stage_hypotheses[stage], jnp.float32)
            elif stage == 0:
                hypotheses = uniform_depth_hypotheses(depth_values, num_depth, stage_h, stage_w)
            else:
                hypotheses = refined_depth_hypotheses(
                    prev_depth, num_depth, cfg.depth_interval_ratios[stage] * interval,
                    (height, width), (stage_h, stage_w))
            raw_cost, cost = depth_net(stage, features, proj, hypotheses, prev_raw_cost, train)
            channels = features.shape[-1]
            logits = CostRegNet(
                cfg.cost_base_channels[stage], use_dfga_branch=stage > 0,
                dead_channels=channels + 2 if stage == 0 else channels,
                remat=cfg.remat_cost_regularizer, prob_dtype=part["prob_logits"],
                name=f"cost_regularization_{stage}", **{**bn, "dtype": part["regularizer"]})(
                    cost, train)
            prob_volume = jnp.exp(jax.nn.log_softmax(logits.astype(jnp.float32), axis=1))
            depth, confidence = depth_from_probability(prob_volume, hypotheses)
            outputs[f"stage{stage + 1}"] = {
                "depth": depth,
                "photometric_confidence": confidence,
                "prob_volume": prob_volume,
                "depth_values": hypotheses,
                "feature_ori": pyramid[stage][:, 0],
                "feature_amt": enhanced[stage][:, 0],
            }
            # The next stage's DFGA reads this stage's raw cost without gradient (the official
            # DepthNet returns ``coarse_cost.detach()``; the paper does not say), and its
            # hypotheses come from the depth without gradient (``depth.detach()``).
            prev_depth, prev_raw_cost = depth, jax.lax.stop_gradient(raw_cost)
        outputs["depth"] = outputs[f"stage{cfg.num_stages}"]["depth"]
        outputs["photometric_confidence"] = outputs[f"stage{cfg.num_stages}"]["photometric_confidence"]
        return outputs

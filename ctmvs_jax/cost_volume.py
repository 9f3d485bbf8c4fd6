"""Cost volume construction with per-view adaptive weights, and dual-feature guided aggregation.

Volumes are NDHWC: ``[B, D, H, W, C]``.

- :class:`SourceViewCost` / :func:`build_cost_volume`: for each source view, warp, squared
  difference to the reference, a per-view weight ``w`` from the official ``AggWeightNetVolume``
  (1x1x1 Conv3d C->1 + BN + ReLU, then 1->1 + BN + ReLU), accumulate ``(w + 1) * sq_diff`` and
  divide by ``N - 1``. Views are folded with ``nn.scan`` so memory does not grow with ``N``. (The
  paper writes a plain mean of ``V_i - V_0``; the official code, followed here, is this weighted
  variance.)
- :class:`DFGA`: ``Conv1x1[Conv3x3(up(C_coarse)), Conv3x3(C_fine), C_fine]`` with ``C x D``
  flattened into 2D channels; every channel count follows from the config.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from ctmvs_jax.conv_ops import add_dependency
from ctmvs_jax.geometry import warp_features
from ctmvs_jax.layers import Conv, ConvBnReLU, DeconvBnReLU
from ctmvs_jax.op_forms import OpForms, resolve_ops


class SourceViewCost(nn.Module):
    """One fold step: add source view ``i``'s weighted squared difference to the accumulator.

    ``__call__(accum [B, D, H, W, C], src_features [B, H, W, C], src_proj [B, 4, 4],
    ref_features [B, H, W, C], ref_proj [B, 4, 4], hypotheses [B, D, H, W])
    -> (accum + (w + 1) * (ref - warped)^2, None)``. Submodules ``w_net_0``, ``w_net_1``.
    ``remat``: recompute the view's term in the backward pass instead of keeping its warped
    volume and weight-net activations (under ``nn.scan`` these would be stacked over views).
    """

    train: bool = False
    bn_decay: float = 0.9
    bn_eps: float = 1e-5
    axis_name: str | None = None
    dtype: Any = jnp.float32
    remat: bool = False
    ops: OpForms | str | None = None  # op forms (ctmvs_jax.op_forms); None: "auto"

    @nn.compact
    def __call__(self, accum, src_features, src_proj, ref_features, ref_proj, hypotheses):
        term = nn.remat(SourceViewCost._view_term) if self.remat else SourceViewCost._view_term
        view_term = term(self, src_features, src_proj, ref_features, ref_proj, hypotheses)
        return accum + view_term.astype(accum.dtype), None

    def _view_term(self, src_features, src_proj, ref_features, ref_proj, hypotheses):
        """``(w + 1) * (ref - warped)^2``, ``[B, D, H, W, C]``."""
        sq_diff = warped_squared_difference(ref_features, src_features, src_proj, ref_proj,
                                            hypotheses, by_plane=not self.train
                                            and resolve_ops(self.ops).tuned("warp"))
        block = lambda name: ConvBnReLU(1, 1, 1, 0, ndim=3, bn_decay=self.bn_decay,
                                        bn_eps=self.bn_eps, axis_name=self.axis_name,
                                        dtype=self.dtype, ops=self.ops, name=name)
        weight = block("w_net_1")(block("w_net_0")(sq_diff, self.train), self.train)
        return (weight + 1) * sq_diff


def warped_squared_difference(ref_features, src_features, src_proj, ref_proj, hypotheses,
                              by_plane: bool):
    """``(ref - warp(src))^2``: ``[B, H, W, C]`` features, ``[B, 4, 4]`` composed projections,
    ``hypotheses [B, D, H, W]`` -> ``[B, D, H, W, C]``.

    ``by_plane``: one depth plane at a time (``lax.map``), same values. The warp gathers its four
    bilinear corners as four volume-sized buffers: at N=5 512x640 the stage-2 ones (670 MB) were
    the forward's peak. By plane: 1.67 GB peak RSS there (16 MiB steps: 1.76 GB); 8 % slower in
    the 128x160 train step (4.73 vs 4.38 s), hence inference only (op family ``warp``).
    """
    if not by_plane:
        warped = warp_features(src_features, src_proj, ref_proj, hypotheses)
        return jnp.square(ref_features[:, None] - warped)

    def plane(depth):  # [B, 1, H, W] -> [B, H, W, C]
        warped = warp_features(src_features, src_proj, ref_proj, depth)[:, 0]
        return jnp.square(ref_features - warped)

    planes = jax.lax.map(plane, jnp.moveaxis(hypotheses, 1, 0)[:, :, None])  # [D, B, H, W, C]
    return jnp.moveaxis(planes, 0, 1)


def build_cost_volume(module_name: str, ref_features, src_features, ref_proj, src_proj,
                      hypotheses, *, train, initializing, bn_decay, bn_eps, axis_name, dtype,
                      remat=False, ops=None):
    """Fold :class:`SourceViewCost` over the source views (call inside a compact module, passing
    its ``is_initializing()``).

    Args:
      ref_features: ``[B, H, W, C]``; src_features: ``[B, N-1, H, W, C]``.
      ref_proj: ``[B, 4, 4]``; src_proj: ``[B, N-1, 4, 4]`` composed projections.
      hypotheses: ``[B, D, H, W]``.
      remat: in training, recompute each view's term in the backward pass
        (:class:`SourceViewCost`).
      ops: op forms of the weight nets' convolutions (:mod:`ctmvs_jax.op_forms`).
    Returns:
      ``[B, D, H, W, C]`` cost volume.
    """
    batch, num_src = src_features.shape[:2]
    # A constant has no operands: XLA:CPU materialised all three stages' accumulators at the
    # start (378 MB through the feature network at N=5 512x640). Depend on this stage's inputs.
    accum = jnp.zeros(hypotheses.shape + (ref_features.shape[-1],), dtype)
    if resolve_ops(ops).tuned("schedule"):
        accum = add_dependency(accum, hypotheses, ref_features)
    if initializing:
        # Variables must exist before nn.scan can carry them: create them with one plain step
        # (same names and shapes; the values of an init pass do not matter).
        step = SourceViewCost(train, bn_decay, bn_eps, axis_name, dtype, ops=ops, name=module_name)
        accum, _ = step(accum, src_features[:, 0], src_proj[:, 0], ref_features, ref_proj,
                        hypotheses)
        return accum
    # Training updates the BatchNorm statistics once per source view (carried); inference
    # reads them.
    scanned = nn.scan(SourceViewCost,
                      variable_broadcast="params" if train else ["params", "batch_stats"],
                      variable_carry="batch_stats" if train else (),
                      split_rngs={"params": False}, check_constancy_invariants=False,  # model.py
                      in_axes=(0, 0, nn.broadcast, nn.broadcast, nn.broadcast))
    step = scanned(train, bn_decay, bn_eps, axis_name, dtype, remat and train, ops=ops,
                   name=module_name)
    accum, _ = step(accum, jnp.moveaxis(src_features, 1, 0), jnp.moveaxis(src_proj, 1, 0),
                    ref_features, ref_proj, hypotheses)
    return accum / num_src


def _volume_to_channels(volume: jax.Array) -> jax.Array:
    """``[B, D, H, W, C] -> [B, H, W, C*D]`` with channel ``c * D + d`` (PyTorch's view)."""
    batch, depth, height, width, channels = volume.shape
    return volume.transpose(0, 2, 3, 4, 1).reshape(batch, height, width, channels * depth)


class DFGA(nn.Module):
    """Dual-feature guided aggregation for stage ``s`` (2 or 3, i.e. ``level`` 1 or 2).

    ``__call__(coarse_cost [B, D', h, w, C'], fine_cost [B, D, 2h, 2w, C], level, train)
    -> [B, D, 2h, 2w, C + 2]``.

    Official names: ``upsample{level}`` (Deconv2d k4 s2 p1, ``C'D' -> CD``), ``conv0_{level-1}_0``
    (3x3, ``CD -> D``) and ``_1`` (1x1, ``D -> D``), shared by the upsampled coarse cost and the
    fine cost (two BatchNorm calls), and ``output{level}`` (1x1 with bias, ``(C+2)D``).
    """

    bn_decay: float = 0.9
    bn_eps: float = 1e-5
    axis_name: str | None = None
    dtype: Any = jnp.float32
    ops: OpForms | str | None = None  # op forms (ctmvs_jax.op_forms); None: "auto"

    @nn.compact
    def __call__(self, coarse_cost, fine_cost, level: int, train: bool):
        batch, depth, height, width, channels = fine_cost.shape
        bn = dict(bn_decay=self.bn_decay, bn_eps=self.bn_eps, axis_name=self.axis_name,
                  dtype=self.dtype, ops=self.ops)
        coarse = _volume_to_channels(coarse_cost)
        fine = _volume_to_channels(fine_cost)
        upsampled = DeconvBnReLU(channels * depth, 4, 2, 1, 0, ndim=2, name=f"upsample{level}",
                                 **bn)(coarse, train)
        upsampled = upsampled[:, :height, :width]
        conv0 = ConvBnReLU(depth, 3, ndim=2, name=f"conv0_{level - 1}_0", **bn)
        conv1 = ConvBnReLU(depth, 1, ndim=2, name=f"conv0_{level - 1}_1", **bn)
        if train:
            # The official coarse-to-fine, then fine-to-fine call: one batch, 2 BatchNorm groups.
            both = jnp.concatenate([upsampled, fine], axis=0)
            both = conv1(conv0(both, train, groups=2), train, groups=2)
            coarse_to_fine, fine_to_fine = both[:batch], both[batch:]
        else:
            # Running statistics: two calls, same values, no [2B, H, W, CD] concat (335 MB).
            coarse_to_fine = conv1(conv0(upsampled, train), train)
            fine_to_fine = conv1(conv0(fine, train), train)
        stacked = jnp.concatenate([
            coarse_to_fine[..., None, :], fine_to_fine[..., None, :],
            fine_cost.transpose(0, 2, 3, 4, 1)], axis=-2)  # [B, H, W, C + 2, D]
        flat = stacked.reshape(batch, height, width, (channels + 2) * depth)
        out = Conv((channels + 2) * depth, (1, 1), dtype=self.dtype, ops=self.ops,
                   name=f"output{level}")(flat)
        return out.reshape(batch, height, width, channels + 2, depth).transpose(0, 4, 1, 2, 3)


class DepthNet(nn.Module):
    """Per-stage cost volume (``weight_net_{s}``) and, for stages 2/3, DFGA (``dfga``).

    Called once per stage (the same instance, so the official ``DepthNet.*`` names hold):
    ``__call__(stage, features [B, N, H, W, C], proj [B, N, 4, 4], hypotheses [B, D, H, W],
    prev_raw_cost [B, D', H/2, W/2, C'] | None, train) -> (raw_cost [B, D, H, W, C],
    regulariser_input [B, D, H, W, C or C + 2])``. ``remat_view_costs``: see
    :func:`build_cost_volume`.
    """

    bn_decay: float = 0.9
    bn_eps: float = 1e-5
    axis_name: str | None = None
    dtype: Any = jnp.float32
    remat_view_costs: bool = False
    ops: OpForms | str | None = None  # op forms (ctmvs_jax.op_forms); None: "auto"

    @nn.compact
    def __call__(self, stage: int, features, proj, hypotheses, prev_raw_cost, train: bool):
        bn = dict(bn_decay=self.bn_decay, bn_eps=self.bn_eps, axis_name=self.axis_name,
                  dtype=self.dtype, ops=self.ops)
        raw_cost = build_cost_volume(f"weight_net_{stage}", features[:, 0], features[:, 1:],
                                     proj[:, 0], proj[:, 1:], hypotheses, train=train,
                                     initializing=self.is_initializing(),
                                     remat=self.remat_view_costs, **bn)
        if stage == 0:
            return raw_cost, raw_cost
        return raw_cost, DFGA(name="dfga", **bn)(prev_raw_cost, raw_cost, stage, train)

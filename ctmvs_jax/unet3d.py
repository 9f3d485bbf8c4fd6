"""The 3D U-Net cost regulariser (CasMVSNet's ``CostRegNet``), channels-last ``[B, D, H, W, C]``.

``conv0 -> conv1(s2) conv2 -> conv3(s2) conv4 -> conv5(s2) conv6``, then transposed convs
``conv7/9/11`` (k3 s2 p1 output_padding 1) with skip additions, and a bias-free ``prob`` conv to
one channel. D, H/s and W/s must be divisible by 8.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from ctmvs_jax.layers import Conv, ConvBnReLU, DeconvBnReLU
from ctmvs_jax.op_forms import OpForms


class CostRegNet(nn.Module):
    """3D U-Net regulariser of one stage.

    The official module holds two input branches: ``conv0_0`` (for ``C`` = the stage's feature
    channels, used by stage 1) and ``conv0_12`` (for ``C + 2``, the DFGA output of stages 2/3).
    The branch a stage does not use is dead but present in the official state_dict; it is
    created here at initialisation (with ``dead_channels`` inputs) so weights round-trip.

    ``__call__(cost [B, D, H, W, C_in], train) -> logits [B, D, H, W]``.
    """

    base_channels: int = 8
    use_dfga_branch: bool = False
    dead_channels: int = 0
    bn_decay: float = 0.9
    bn_eps: float = 1e-5
    axis_name: str | None = None
    dtype: Any = jnp.float32
    remat: bool = False
    prob_dtype: Any = None  # compute dtype of the final ``prob`` conv (the logits); None: dtype
    ops: OpForms | str | None = None  # op forms (ctmvs_jax.op_forms); None: "auto"

    @nn.compact
    def __call__(self, cost: jax.Array, train: bool = False) -> jax.Array:
        c = self.base_channels
        bn = dict(bn_decay=self.bn_decay, bn_eps=self.bn_eps, axis_name=self.axis_name,
                  dtype=self.dtype, ops=self.ops)
        block = nn.remat(ConvBnReLU, static_argnums=(2,)) if self.remat else ConvBnReLU
        deconv = nn.remat(DeconvBnReLU, static_argnums=(2,)) if self.remat else DeconvBnReLU
        conv3d = lambda name, features, stride=1: block(features, 3, stride, 1, ndim=3, name=name, **bn)
        up3d = lambda name, features: deconv(features, 3, 2, 1, 1, ndim=3, name=name, **bn)

        live, dead = ("conv0_12", "conv0_0") if self.use_dfga_branch else ("conv0_0", "conv0_12")
        if self.is_initializing() and self.dead_channels:
            conv3d(dead, c)(jnp.zeros((1, 1, 1, 1, self.dead_channels), self.dtype), False)
        conv0 = conv3d(live, c)(cost, train)
        conv2 = conv3d("conv2", 2 * c)(conv3d("conv1", 2 * c, 2)(conv0, train), train)
        conv4 = conv3d("conv4", 4 * c)(conv3d("conv3", 4 * c, 2)(conv2, train), train)
        x = conv3d("conv6", 8 * c)(conv3d("conv5", 8 * c, 2)(conv4, train), train)
        x = conv4 + up3d("conv7", 4 * c)(x, train)
        x = conv2 + up3d("conv9", 2 * c)(x, train)
        x = conv0 + up3d("conv11", c)(x, train)
        logits = Conv(1, (3, 3, 3), padding=[(1, 1)] * 3, use_bias=False,
                      dtype=self.prob_dtype or self.dtype, ops=self.ops, name="prob")(x)
        return logits[..., 0]

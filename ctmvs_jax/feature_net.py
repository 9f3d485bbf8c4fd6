"""FeatureNet: the FPN with deformable-convolution heads (TransMVSNet's, as CT-MVSNet uses).

Outputs per view: ``4c`` channels at 1/4, ``2c`` at 1/2 and ``c`` at full resolution
(``c = feature_base_channels``; 32/16/8 by default). Channels-last throughout.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from ctmvs_jax.deform_conv import DeformConv2d
from ctmvs_jax.geometry import upsample_nearest2x
from ctmvs_jax.layers import BatchNorm, Conv, ConvBnReLU
from ctmvs_jax.op_forms import OpForms


class FeatureNet(nn.Module):
    """Multi-scale features for every view.

    ``__call__(images [V, H, W, 3], train, groups) -> (stage1 [V, H/4, W/4, 4c],
    stage2 [V, H/2, W/2, 2c], stage3 [V, H, W, c])``. ``groups`` = number of views folded into
    the leading axis (each view is normalised separately in training, as the official per-view
    calls). ``remat_heads``: recompute the deformable heads in the backward pass (training
    memory; same values and gradients).
    """

    base_channels: int = 8
    bn_decay: float = 0.9
    bn_eps: float = 1e-5
    axis_name: str | None = None
    dtype: Any = jnp.float32
    remat_heads: bool = False
    ops: OpForms | str | None = None  # op forms (ctmvs_jax.op_forms); None: "auto"

    def _conv(self, name, features, kernel, stride=1):
        return ConvBnReLU(features, kernel, stride, kernel // 2, ndim=2, bn_decay=self.bn_decay,
                          bn_eps=self.bn_eps, axis_name=self.axis_name, dtype=self.dtype, ops=self.ops,
                          name=name)

    def _bn(self, name):
        return BatchNorm(self.bn_decay, self.bn_eps, self.axis_name, self.dtype, name=name)

    def _head(self, prefix, x, first_kernel, out_channels, train, groups):
        inner = x.shape[-1]
        x = self._conv(f"{prefix}_0", inner, first_kernel)(x, train, groups)
        for dcn_index in (1, 4):
            x = DeformConv2d(inner, dtype=self.dtype, ops=self.ops, name=f"{prefix}_{dcn_index}")(x)
            x = nn.relu(self._bn(f"{prefix}_{dcn_index + 1}")(x, train, groups))
        return DeformConv2d(out_channels, dtype=self.dtype, ops=self.ops, name=f"{prefix}_7")(x)

    @nn.compact
    def __call__(self, images: jax.Array, train: bool = False, groups: int = 1):
        c = self.base_channels
        x = images.astype(self.dtype)
        conv0 = self._conv("conv0_0", c, 3)(x, train, groups)
        conv0 = self._conv("conv0_1", c, 3)(conv0, train, groups)
        conv1 = self._conv("conv1_0", 2 * c, 5, 2)(conv0, train, groups)
        conv1 = self._conv("conv1_1", 2 * c, 3)(conv1, train, groups)
        conv1 = self._conv("conv1_2", 2 * c, 3)(conv1, train, groups)
        conv2 = self._conv("conv2_0", 4 * c, 5, 2)(conv1, train, groups)
        conv2 = self._conv("conv2_1", 4 * c, 3)(conv2, train, groups)
        conv2 = self._conv("conv2_2", 4 * c, 3)(conv2, train, groups)

        # (prefix, first_kernel, out_channels, train, groups) are static; argument 0 is the module.
        head = (nn.remat(FeatureNet._head, static_argnums=(1, 3, 4, 5, 6)) if self.remat_heads
                else FeatureNet._head)
        stage1 = head(self, "out1", conv2, 1, 4 * c, train, groups)
        inner = upsample_nearest2x(conv2) + Conv(4 * c, (1, 1), dtype=self.dtype, ops=self.ops,
                                                     name="inner1")(conv1)
        stage2 = head(self, "out2", inner, 3, 2 * c, train, groups)
        inner = upsample_nearest2x(inner) + Conv(4 * c, (1, 1), dtype=self.dtype, ops=self.ops,
                                                     name="inner2")(conv0)
        stage3 = head(self, "out3", inner, 3, c, train, groups)
        return stage1, stage2, stage3

    def view_step(self, carry, view_images: jax.Array):
        """Scan body over views for inference: ``view_images [B, H, W, 3]`` -> one view's pyramid.

        Used with ``nn.scan(FeatureNet, methods=["view_step"])`` so that only one view's
        full-resolution activations are alive at a time (inference only: in training the
        official per-view BatchNorm statistics need all views in one grouped call).
        """
        return carry, self(view_images, False, 1)


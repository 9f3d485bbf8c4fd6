"""Flax layers with PyTorch's exact semantics: BatchNorm (per-call statistics, synchronised
across devices), Conv/Deconv 2D/3D + BatchNorm + ReLU.

All layers are channels-last: 2D inputs ``[B, H, W, C]``, 3D inputs ``[B, D, H, W, C]``.
Kernels are stored in Flax layout ``[k..., C_in, C_out]``; transposed convolutions store
``kernel[k..., i, o] = W_torch[i, o, k...]`` (no flip).

The convolutions themselves are :mod:`ctmvs_jax.conv_ops` (CPU-tuned rewrites or plain XLA
ops); every layer takes ``ops`` (an :class:`~ctmvs_jax.op_forms.OpForms`, a spec string, or
``None`` = ``"auto"``: by ``jax.default_backend()``) choosing the form per op family.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

# Re-exported: the functional forms (tests and benchmarks import them from here too).
from ctmvs_jax.conv_ops import (add_dependency, conv, conv2d_kernel_grad,  # noqa: F401
                                conv3d_depth_folded, conv_nd, conv_transpose,
                                conv_transpose_dilated, conv_transpose_subpixel)
from ctmvs_jax.op_forms import OpForms, resolve_ops

Dtype = Any


# PyTorch's default conv init (kaiming_uniform with a=sqrt(5)): U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
# (Also far cheaper for XLA to compile than Flax's truncated-normal default.)
torch_default_kernel_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def torch_default_bias_init(fan_in: int):
    """PyTorch's default bias init of Conv and Linear layers: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
    with ``fan_in = C_in * prod(kernel_size)`` (``in_features`` for Linear)."""
    bound = 1.0 / float(fan_in) ** 0.5

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class Conv(nn.Module):
    """Drop-in for ``flax.linen.Conv`` (same ``kernel``/``bias`` params) that routes through
    :func:`conv` (3D and kernel-gradient forms chosen by ``ops``) and initialises like
    PyTorch."""

    features: int
    kernel_size: Sequence[int]
    strides: int = 1
    padding: Sequence[tuple[int, int]] | None = None  # default: k // 2 on every side
    use_bias: bool = True
    dtype: Dtype = jnp.float32
    kernel_init: Any = torch_default_kernel_init
    bias_init: Any = None  # None: PyTorch's U(+-1/sqrt(fan_in)) (torch_default_bias_init)
    param_dtype: Dtype = jnp.float32
    ops: OpForms | str | None = None  # op forms (ctmvs_jax.op_forms); None: "auto"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        ndim = len(self.kernel_size)
        padding = self.padding if self.padding is not None else [(k // 2, k // 2) for k in self.kernel_size]
        kernel = self.param("kernel", self.kernel_init,
                            tuple(self.kernel_size) + (x.shape[-1], self.features), self.param_dtype)
        y = conv(x.astype(self.dtype), kernel.astype(self.dtype), (self.strides,) * ndim, padding,
                 resolve_ops(self.ops))
        if self.use_bias:
            fan_in = x.shape[-1] * math.prod(self.kernel_size)
            bias_init = self.bias_init or torch_default_bias_init(fan_in)
            bias = self.param("bias", bias_init, (self.features,), self.param_dtype)
            y = y + bias.astype(self.dtype)
        return y


class BatchNorm(nn.Module):
    """BatchNorm with PyTorch's semantics, per-call statistics and cross-device synchronisation.

    - Normalises with the biased batch variance; updates the running variance with the unbiased
      one (``n / (n - 1)``), momentum ``1 - decay`` as ``torch.nn.BatchNorm``.
    - ``groups``: the leading axis holds ``groups`` consecutive chunks that the official code
      normalises in separate calls (e.g. FeatureNet runs once per view). Each chunk gets its own
      statistics and the running statistics receive one update per chunk, in order, exactly as
      ``groups`` sequential calls would (in closed form).
    - ``axis_name``: inside ``pmap``, statistics are averaged over that axis, which equals one
      device seeing the concatenated batch (synchronised BatchNorm).

    Variables: params ``scale``, ``bias``; batch_stats ``mean``, ``var``.
    """

    decay: float = 0.9
    epsilon: float = 1e-5
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool, groups: int = 1) -> jax.Array:
        channels = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (channels,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (channels,), jnp.float32)
        ra_mean = self.variable("batch_stats", "mean", jnp.zeros, (channels,), jnp.float32)
        ra_var = self.variable("batch_stats", "var", jnp.ones, (channels,), jnp.float32)
        if not train:
            mean = ra_mean.value
            var = ra_var.value
            inv = jax.lax.rsqrt(var + self.epsilon) * scale
            return (x * inv.astype(x.dtype) + (bias - mean * inv).astype(x.dtype)).astype(self.dtype)

        grouped = x.astype(jnp.float32).reshape(groups, -1, channels)
        count = grouped.shape[1]
        # Two passes (mean, then mean squared deviation): as accurate as PyTorch's kernels.
        mean = jnp.mean(grouped, axis=1)  # [G, C]
        if self.axis_name is not None:
            mean = jax.lax.pmean(mean, self.axis_name)
        var = jnp.mean(jnp.square(grouped - mean[:, None]), axis=1)
        if self.axis_name is not None:
            var = jax.lax.pmean(var, self.axis_name)
            count = count * jax.lax.psum(1, self.axis_name)
        inv = jax.lax.rsqrt(var + self.epsilon) * scale  # [G, C]
        normalized = (grouped - mean[:, None]) * inv[:, None] + bias
        if not self.is_initializing():
            momentum = 1.0 - self.decay
            unbiased = var * (count / jnp.maximum(count - 1, 1))
            new_mean, new_var = ra_mean.value, ra_var.value
            for g in range(groups):
                new_mean = self.decay * new_mean + momentum * mean[g]
                new_var = self.decay * new_var + momentum * unbiased[g]
            ra_mean.value, ra_var.value = new_mean, new_var
        return normalized.reshape(x.shape).astype(self.dtype)


class ConvBnReLU(nn.Module):
    """Official ``Conv2d``/``Conv3d`` block: convolution without bias, BatchNorm, optional ReLU.

    Submodules ``conv`` (param ``kernel [*k, C_in, C_out]``) and ``bn``.
    """

    features: int
    kernel_size: int = 3
    stride: int = 1
    padding: int | None = None  # default: kernel_size // 2
    ndim: int = 2
    relu: bool = True
    bn_decay: float = 0.9
    bn_eps: float = 1e-5
    axis_name: str | None = None
    dtype: Dtype = jnp.float32
    ops: OpForms | str | None = None  # op forms (ctmvs_jax.op_forms); None: "auto"

    @nn.compact
    def __call__(self, x: jax.Array, train: bool, groups: int = 1) -> jax.Array:
        pad = self.kernel_size // 2 if self.padding is None else self.padding
        x = Conv(self.features, (self.kernel_size,) * self.ndim, strides=self.stride,
                 padding=[(pad, pad)] * self.ndim, use_bias=False, dtype=self.dtype, ops=self.ops, name="conv")(x)
        x = BatchNorm(self.bn_decay, self.bn_eps, self.axis_name, self.dtype, name="bn")(
            x, train, groups)
        return nn.relu(x) if self.relu else x


class TransposedConv(nn.Module):
    """PyTorch ``ConvTranspose{2,3}d`` without bias (sub-pixel phases or XLA's dilated form, by
    ``ops``: :func:`conv_transpose`).

    Param ``kernel [*k, C_in, C_out]`` = ``W_torch.permute(2, 3, (4,) 0, 1)``.
    """

    features: int
    kernel_size: int
    stride: int = 2
    padding: int = 1
    output_padding: int = 0
    ndim: int = 2
    dtype: Dtype = jnp.float32
    ops: OpForms | str | None = None  # op forms (ctmvs_jax.op_forms); None: "auto"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        in_channels = x.shape[-1]
        # PyTorch's default init: uniform with bound 1/sqrt(C_out * k^d) for transposed convs.
        kernel = self.param(
            "kernel", nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform",
                                                       in_axis=-1, out_axis=-2),
            (self.kernel_size,) * self.ndim + (in_channels, self.features), jnp.float32)
        return conv_transpose(x.astype(self.dtype), kernel.astype(self.dtype), self.stride,
                              self.padding, self.output_padding, resolve_ops(self.ops))


class DeconvBnReLU(nn.Module):
    """Official ``Deconv2d``/``Deconv3d`` block: transposed conv, BatchNorm, ReLU.

    The 2D variant crops its output to ``2h x 2w`` as the official code (a no-op for k4/s2/p1).
    Submodules ``conv`` and ``bn``.
    """

    features: int
    kernel_size: int = 3
    stride: int = 2
    padding: int = 1
    output_padding: int = 0
    ndim: int = 3
    bn_decay: float = 0.9
    bn_eps: float = 1e-5
    axis_name: str | None = None
    dtype: Dtype = jnp.float32
    ops: OpForms | str | None = None  # op forms (ctmvs_jax.op_forms); None: "auto"

    @nn.compact
    def __call__(self, x: jax.Array, train: bool, groups: int = 1) -> jax.Array:
        spatial = x.shape[1:-1]
        y = TransposedConv(self.features, self.kernel_size, self.stride, self.padding,
                           self.output_padding, self.ndim, self.dtype, self.ops, name="conv")(x)
        if self.ndim == 2 and self.stride == 2:
            y = y[:, : 2 * spatial[0], : 2 * spatial[1]]
        y = BatchNorm(self.bn_decay, self.bn_eps, self.axis_name, self.dtype, name="bn")(
            y, train, groups)
        return nn.relu(y)

"""Layers with PyTorch's exact semantics: BatchNorm (per-call statistics, synchronised across
devices), Conv/Deconv 2D/3D + BatchNorm + ReLU.

All layers are channels-last: 2D inputs ``[B, H, W, C]``, 3D inputs ``[B, D, H, W, C]``.
Kernels are stored in Flax layout ``[k..., C_in, C_out]``; transposed convolutions store
``kernel[k..., i, o] = W_torch[i, o, k...]`` (no flip), see :func:`conv_transpose_subpixel`.
"""

from __future__ import annotations

import itertools
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any


def _spatial_dims(ndim: int) -> str:
    return {4: "HW", 5: "DHW"}[ndim]


def conv_nd(x: jax.Array, kernel: jax.Array, strides: Sequence[int],
            padding: Sequence[tuple[int, int]]) -> jax.Array:
    """Plain channels-last convolution (cross-correlation), ``x [B, *S, C_in]``,
    ``kernel [*k, C_in, C_out]``."""
    spatial = _spatial_dims(x.ndim)
    dimension_numbers = ("N" + spatial + "C", spatial + "IO", "N" + spatial + "C")
    return jax.lax.conv_general_dilated(
        x, kernel, window_strides=tuple(strides), padding=tuple(padding),
        dimension_numbers=dimension_numbers)


def _subpixel_taps(kernel_size: int, stride: int, padding: int, phase: int):
    """For output phase ``a`` of a transposed conv, the kernel taps and input offsets it uses.

    ``out[s*m + a] = sum_delta in[m + delta] * w[a + p - s*delta]``; returns the tap indices
    ordered by increasing ``delta`` and the (low, high) zero padding of the input.
    """
    deltas = [d for d in range(-kernel_size, kernel_size + 1)
              if 0 <= phase + padding - stride * d < kernel_size]
    taps = [phase + padding - stride * d for d in deltas]
    return taps, (max(0, -deltas[0]), max(0, deltas[-1]))


def conv_transpose_subpixel(x: jax.Array, kernel: jax.Array, stride: int, padding: int,
                            output_padding: int) -> jax.Array:
    """PyTorch ``ConvTranspose{2,3}d`` (no bias) as ``stride**d`` stride-1 convolutions.

    Each output phase ``(a_1, ..., a_d)`` only sees a fixed subset of the kernel taps, so it is a
    small stride-1 convolution of the input; the phases are interleaved (depth-to-space).
    This avoids XLA CPU's slow zero-dilated transposed convolution and wastes no FLOPs.

    Args:
      x: ``[B, *S, C_in]``.
      kernel: ``[*k, C_in, C_out]`` with ``kernel[k, i, o] = W_torch[i, o, k]``.
      stride, padding, output_padding: as in PyTorch; the output size per axis must be
        ``stride * S`` (true for k4/s2/p1 and k3/s2/p1/op1, the ones CT-MVSNet uses).
    Returns:
      ``[B, *(stride*S), C_out]``.
    """
    spatial_shape = x.shape[1:-1]
    ndim = len(spatial_shape)
    kernel_size = kernel.shape[0]
    for size in spatial_shape:
        out = (size - 1) * stride - 2 * padding + kernel_size + output_padding
        if out != stride * size:
            raise ValueError(
                f"conv_transpose_subpixel: output size {out} != stride*input {stride * size} "
                f"(kernel {kernel_size}, stride {stride}, padding {padding}, "
                f"output_padding {output_padding})")
    per_axis = [_subpixel_taps(kernel_size, stride, padding, a) for a in range(stride)]
    phases = []
    for phase in itertools.product(range(stride), repeat=ndim):
        taps = [per_axis[a][0] for a in phase]
        pads = [per_axis[a][1] for a in phase]
        sub_kernel = kernel[jnp.ix_(*[jnp.asarray(t) for t in taps])] if ndim else kernel
        phases.append(conv_nd(x, sub_kernel, (1,) * ndim, pads))
    # phases: stride**ndim arrays [B, *S, C_out] -> interleave to [B, *(stride*S), C_out]
    batch, channels = x.shape[0], kernel.shape[-1]
    stacked = jnp.stack(phases, axis=-2).reshape(batch, *spatial_shape, *([stride] * ndim), channels)
    order = [0]
    for axis in range(ndim):
        order += [1 + axis, 1 + ndim + axis]
    order.append(1 + 2 * ndim)
    out = stacked.transpose(order)
    return out.reshape(batch, *[stride * s for s in spatial_shape], channels)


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

    @nn.compact
    def __call__(self, x: jax.Array, train: bool, groups: int = 1) -> jax.Array:
        pad = self.kernel_size // 2 if self.padding is None else self.padding
        x = nn.Conv(self.features, (self.kernel_size,) * self.ndim, strides=self.stride,
                    padding=[(pad, pad)] * self.ndim, use_bias=False, dtype=self.dtype,
                    name="conv")(x)
        x = BatchNorm(self.bn_decay, self.bn_eps, self.axis_name, self.dtype, name="bn")(
            x, train, groups)
        return nn.relu(x) if self.relu else x


class TransposedConv(nn.Module):
    """PyTorch ``ConvTranspose{2,3}d`` without bias (computed in the sub-pixel form).

    Param ``kernel [*k, C_in, C_out]`` = ``W_torch.permute(2, 3, (4,) 0, 1)``.
    """

    features: int
    kernel_size: int
    stride: int = 2
    padding: int = 1
    output_padding: int = 0
    ndim: int = 2
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        in_channels = x.shape[-1]
        # PyTorch's default init: uniform with bound 1/sqrt(C_out * k^d) for transposed convs.
        kernel = self.param(
            "kernel", nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform",
                                                       in_axis=-1, out_axis=-2),
            (self.kernel_size,) * self.ndim + (in_channels, self.features), jnp.float32)
        return conv_transpose_subpixel(x.astype(self.dtype), kernel.astype(self.dtype),
                                       self.stride, self.padding, self.output_padding)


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

    @nn.compact
    def __call__(self, x: jax.Array, train: bool, groups: int = 1) -> jax.Array:
        spatial = x.shape[1:-1]
        y = TransposedConv(self.features, self.kernel_size, self.stride, self.padding,
                           self.output_padding, self.ndim, self.dtype, name="conv")(x)
        if self.ndim == 2 and self.stride == 2:
            y = y[:, : 2 * spatial[0], : 2 * spatial[1]]
        y = BatchNorm(self.bn_decay, self.bn_eps, self.axis_name, self.dtype, name="bn")(
            y, train, groups)
        return nn.relu(y)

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


def conv3d_depth_folded(x: jax.Array, kernel: jax.Array, strides: Sequence[int],
                        padding: Sequence[tuple[int, int]]) -> jax.Array:
    """3D convolution computed as one 2D convolution over (H, W) with the depth taps folded
    into the channels.

    The ``k_d`` depth-shifted (and depth-strided) copies of the input are concatenated along the
    channels and the batch absorbs the output depth: ``[B, D, H, W, C] -> [B*D', H, W, k_d*C]``,
    then a 2D conv with the kernel reshaped to ``[k_h, k_w, k_d*C, C_out]``. Same sums, same
    result (up to summation order) as ``conv_nd``. With CT-MVSNet's small channel counts
    (8-64) XLA's CPU backend runs this ~8-10x faster than its 3D convolution, forward and
    backward; it costs ``k_d`` times the input's memory.

    Args:
      x: ``[B, D, H, W, C]``; kernel: ``[k_d, k_h, k_w, C, C_out]``.
    Returns:
      ``[B, D', H', W', C_out]``.
    """
    batch, depth, height, width, channels = x.shape
    kd, kh, kw, _, out_channels = kernel.shape
    stride_d = strides[0]
    padded = jnp.pad(x, ((0, 0), padding[0], (0, 0), (0, 0), (0, 0)))
    out_depth = (padded.shape[1] - kd) // stride_d + 1
    limit = stride_d * (out_depth - 1) + 1
    stacked = jnp.concatenate([padded[:, a:a + limit:stride_d] for a in range(kd)], axis=-1)
    stacked = stacked.reshape(batch * out_depth, height, width, kd * channels)
    folded_kernel = kernel.transpose(1, 2, 0, 3, 4).reshape(kh, kw, kd * channels, out_channels)
    y = conv_nd(stacked, folded_kernel, strides[1:], padding[1:])
    return y.reshape(batch, out_depth, *y.shape[1:])


def conv(x: jax.Array, kernel: jax.Array, strides: Sequence[int],
         padding: Sequence[tuple[int, int]]) -> jax.Array:
    """Channels-last convolution; 3D ones take the depth-folded fast path."""
    if x.ndim == 5:
        return conv3d_depth_folded(x, kernel, strides, padding)
    return conv_nd(x, kernel, strides, padding)


# PyTorch's default conv init (kaiming_uniform with a=sqrt(5)): U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
# (Also far cheaper for XLA to compile than Flax's truncated-normal default.)
torch_default_kernel_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


class Conv(nn.Module):
    """Drop-in for ``flax.linen.Conv`` (same ``kernel``/``bias`` params) that routes through
    :func:`conv` (the fast 3D path) and initialises like PyTorch."""

    features: int
    kernel_size: Sequence[int]
    strides: int = 1
    padding: Sequence[tuple[int, int]] | None = None  # default: k // 2 on every side
    use_bias: bool = True
    dtype: Dtype = jnp.float32
    kernel_init: Any = torch_default_kernel_init

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        ndim = len(self.kernel_size)
        padding = self.padding if self.padding is not None else [(k // 2, k // 2) for k in self.kernel_size]
        kernel = self.param("kernel", self.kernel_init,
                            tuple(self.kernel_size) + (x.shape[-1], self.features), jnp.float32)
        y = conv(x.astype(self.dtype), kernel.astype(self.dtype), (self.strides,) * ndim, padding)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32).astype(self.dtype)
        return y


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
                            output_padding: int, combine_phases: bool | None = None) -> jax.Array:
    """PyTorch ``ConvTranspose{2,3}d`` (no bias) as ``stride**d`` stride-1 convolutions.

    Each output phase ``(a_1, ..., a_d)`` only sees a fixed subset of the kernel taps, so it is a
    small stride-1 convolution of the input; the phases are interleaved (depth-to-space).
    This avoids XLA CPU's slow zero-dilated transposed convolution and wastes no FLOPs.

    Args:
      x: ``[B, *S, C_in]``.
      kernel: ``[*k, C_in, C_out]`` with ``kernel[k, i, o] = W_torch[i, o, k]``.
      stride, padding, output_padding: as in PyTorch; the output size per axis must be
        ``stride * S`` (true for k4/s2/p1 and k3/s2/p1/op1, the ones CT-MVSNet uses).
      combine_phases: compute all phases with one convolution over the union of their taps
        (``stride**d * C_out`` outputs, zero weights where a phase has no tap), then
        depth-to-space. Faster for the U-Net's small 3D convs (k3/s2: 2x2x2 window); wasteful
        for k4 (3-tap window for 2-tap phases). Default: on for 3D, off for 2D.
    Returns:
      ``[B, *(stride*S), C_out]``.
    """
    spatial_shape = x.shape[1:-1]
    ndim = len(spatial_shape)
    kernel_size = kernel.shape[0]
    if combine_phases is None:
        combine_phases = ndim == 3
    for size in spatial_shape:
        out = (size - 1) * stride - 2 * padding + kernel_size + output_padding
        if out != stride * size:
            raise ValueError(
                f"conv_transpose_subpixel: output size {out} != stride*input {stride * size} "
                f"(kernel {kernel_size}, stride {stride}, padding {padding}, "
                f"output_padding {output_padding})")
    per_axis = [_subpixel_taps(kernel_size, stride, padding, a) for a in range(stride)]
    if combine_phases:
        return _conv_transpose_combined(x, kernel, stride, padding, per_axis)
    phases = []
    for phase in itertools.product(range(stride), repeat=ndim):
        taps = [per_axis[a][0] for a in phase]
        pads = [per_axis[a][1] for a in phase]
        sub_kernel = kernel[jnp.ix_(*[jnp.asarray(t) for t in taps])] if ndim else kernel
        phases.append(conv(x, sub_kernel, (1,) * ndim, pads))
    return _depth_to_space(jnp.stack(phases, axis=-2), stride)


def _depth_to_space(phases: jax.Array, stride: int) -> jax.Array:
    """``[B, *S, stride**d, C] -> [B, *(stride*S), C]`` interleaving phase ``(a_1..a_d)``."""
    batch, *spatial_shape, _, channels = phases.shape
    ndim = len(spatial_shape)
    stacked = phases.reshape(batch, *spatial_shape, *([stride] * ndim), channels)
    order = [0]
    for axis in range(ndim):
        order += [1 + axis, 1 + ndim + axis]
    order.append(1 + 2 * ndim)
    return stacked.transpose(order).reshape(batch, *[stride * s for s in spatial_shape], channels)


def _conv_transpose_combined(x, kernel, stride, padding, per_axis):
    """All sub-pixel phases as one convolution over the union of their input offsets."""
    ndim = x.ndim - 2
    kernel_size = kernel.shape[0]
    in_channels, out_channels = kernel.shape[-2:]
    low = max(pads[0] for _, pads in per_axis)
    high = max(pads[1] for _, pads in per_axis)
    window = low + high + 1  # input offsets -low .. high
    # tap_index[a][j]: kernel index used by phase a at window position j (offset j - low), or -1
    tap_index = [[a + padding - stride * (j - low) for j in range(window)] for a in range(stride)]
    tap_index = [[k if 0 <= k < kernel_size else -1 for k in row] for row in tap_index]
    blocks = []
    for position in itertools.product(range(window), repeat=ndim):
        phase_kernels = []
        for phase in itertools.product(range(stride), repeat=ndim):
            taps = [tap_index[a][j] for a, j in zip(phase, position)]
            if min(taps) < 0:
                phase_kernels.append(jnp.zeros((in_channels, out_channels), kernel.dtype))
            else:
                phase_kernels.append(kernel[tuple(taps)])
        blocks.append(jnp.stack(phase_kernels, axis=1))  # [C_in, stride**d, C_out]
    combined = jnp.stack(blocks).reshape((window,) * ndim + (in_channels, -1))
    y = conv(x, combined, (1,) * ndim, [(low, high)] * ndim)  # [B, *S, stride**d * C_out]
    return _depth_to_space(y.reshape(*y.shape[:-1], stride ** ndim, out_channels), stride)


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
        x = Conv(self.features, (self.kernel_size,) * self.ndim, strides=self.stride,
                 padding=[(pad, pad)] * self.ndim, use_bias=False, dtype=self.dtype, name="conv")(x)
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

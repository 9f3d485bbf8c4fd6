"""Functional convolutions (channels-last, cross-correlation) in two forms: the CPU-tuned
rewrites with hand-written gradients, and the plain XLA ops (:mod:`ctmvs_jax.op_forms`).

2D inputs ``[B, H, W, C]``, 3D inputs ``[B, D, H, W, C]``; kernels ``[k..., C_in, C_out]``;
transposed convolutions take ``kernel[k..., i, o] = W_torch[i, o, k...]`` (no flip).

The CPU-tuned forms (each exact, tested against the plain op in values and gradients; the
numbers are XLA:CPU on 2 cores, see ``benchmarks/bench_train.py``):

- 3D convolutions: depth taps folded into the channels of one 2D convolution
  (:func:`conv3d_depth_folded`), 8-10x faster than XLA's 3D convolution.
- Transposed convolutions: sub-pixel phases of stride-1 convolutions
  (:func:`conv_transpose_subpixel`) instead of XLA's zero-dilated form (80-90x slower;
  :func:`conv_transpose_dilated` is that plain form).
- 2D kernel gradients: matrix products tap by tap (:func:`conv2d_kernel_grad`) instead of
  XLA's transposed convolution, which uses the small batch as its feature dimension (4-9x
  slower at CT-MVSNet's shapes: 0.34 s instead of 2.9 s for a full-resolution DCN offset conv
  over 5 views at 256x320).
- The hand-written backward passes order XLA's schedule with data dependencies
  (:func:`add_dependency`): recomputations happen in the backward pass and kernel gradients
  right away, not at the end of the step while their operands wait in memory.

:func:`conv` and :func:`conv_transpose` pick the form of each family from an
:class:`~ctmvs_jax.op_forms.OpForms`.
"""

from __future__ import annotations

import functools
import itertools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ctmvs_jax.op_forms import CPU_TUNED, OpForms


def _spatial_dims(ndim: int) -> str:
    return {4: "HW", 5: "DHW"}[ndim]


def _xla_conv(x: jax.Array, kernel: jax.Array, strides: Sequence[int],
              padding: Sequence[tuple[int, int]]) -> jax.Array:
    spatial = _spatial_dims(x.ndim)
    dimension_numbers = ("N" + spatial + "C", spatial + "IO", "N" + spatial + "C")
    return jax.lax.conv_general_dilated(
        x, kernel, window_strides=tuple(strides), padding=tuple(padding),
        dimension_numbers=dimension_numbers)


def add_dependency(value: jax.Array, *deps: jax.Array) -> jax.Array:
    """``value + 0 * sum(deps)``: the same values, made data-dependent on ``deps``.

    XLA:CPU removes optimisation barriers before scheduling, so only data dependencies order its
    schedule. Used in the hand-written backward passes: (1) a backward pass's recomputation from
    forward values (padding, shifted copies) is made to depend on the output gradient, so XLA
    can neither merge it with the forward pass's identical computation nor hoist it into the
    forward pass and keep the result alive until the backward pass; (2) the input gradient is
    made to depend on the kernel gradient, so XLA computes the kernel gradient right away
    instead of deferring it (and its operands) to the end of the backward pass. Values are
    unchanged (``x + 0.0``) unless a dependency is non-finite, which makes the step non-finite
    (the train step then skips it) rather than silently wrong.
    """
    total = sum(jnp.sum(d.astype(jnp.float32)) for d in deps)
    return value + (0.0 * total).astype(value.dtype)


def conv_nd(x: jax.Array, kernel: jax.Array, strides: Sequence[int],
            padding: Sequence[tuple[int, int]], weight_grad: str = "dot") -> jax.Array:
    """Plain channels-last convolution (cross-correlation), ``x [B, *S, C_in]``,
    ``kernel [*k, C_in, C_out]``.

    ``weight_grad="dot"`` (2D only): same forward and input gradient, but the kernel gradient is
    computed by :func:`conv2d_kernel_grad` (matrix products) instead of XLA's transposed
    convolution, which XLA:CPU runs 4-9x slower when the batch is small (it uses the batch as the
    feature dimension: 1-5 images here). ``"xla"``: plain autodiff.
    """
    if weight_grad not in ("dot", "xla"):
        raise ValueError(f"weight_grad: expected 'dot' or 'xla', got {weight_grad!r}")
    strides = tuple(int(s) for s in strides)
    padding = tuple((int(lo), int(hi)) for lo, hi in padding)
    if x.ndim == 4 and weight_grad == "dot":
        return _CONV2D_DOT_KERNEL_GRAD[True](x, kernel, (strides, padding))
    return _xla_conv(x, kernel, strides, padding)


def _with_scheduled_vjp(forward, kernel_grad=None, schedule=True, backward_form=None):
    """``forward(x, kernel, *static)`` with a hand-written VJP that keeps only ``x`` and
    ``kernel`` and recomputes what it needs in the backward pass; with ``schedule`` it also
    orders XLA's schedule (:func:`add_dependency`): the recomputation waits for the output
    gradient and the input gradient waits for the kernel gradient.

    ``kernel_grad(x, out_grad, kernel, *static)`` computes the kernel gradient; without it,
    autodiff of ``backward_form`` (an equal function whose autodiff is faster; default
    ``forward``) gives both gradients. The result is called as ``wrapped(x, kernel, static)``
    with ``static`` a hashable tuple.
    """
    depend = add_dependency if schedule else (lambda value, *deps: value)
    backward_form = backward_form or forward

    @functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
    def wrapped(x, kernel, static):
        return forward(x, kernel, *static)

    def wrapped_fwd(x, kernel, static):
        return forward(x, kernel, *static), (x, kernel)

    def wrapped_bwd(static, residuals, out_grad):
        x, kernel = residuals
        x = depend(x, out_grad)  # recompute here, not in (or merged with) the forward
        if kernel_grad is None:
            _, vjp = jax.vjp(lambda x, k: backward_form(x, k, *static), x, kernel)
            x_grad, k_grad = vjp(out_grad)
        else:
            _, vjp = jax.vjp(lambda x: forward(x, kernel, *static), x)
            (x_grad,) = vjp(out_grad)
            k_grad = kernel_grad(x, out_grad, kernel, *static)
        return depend(x_grad, k_grad), k_grad.astype(kernel.dtype)

    wrapped.defvjp(wrapped_fwd, wrapped_bwd)
    return wrapped


def _dot_kernel_grad(x, out_grad, kernel, strides, padding):
    return conv2d_kernel_grad(x, out_grad, kernel.shape[:2], strides, padding)


# Keyed by ``schedule``.
_CONV2D_DOT_KERNEL_GRAD = {s: _with_scheduled_vjp(_xla_conv, _dot_kernel_grad, s)
                           for s in (True, False)}


def conv2d_kernel_grad(x: jax.Array, out_grad: jax.Array, kernel_size: Sequence[int],
                       strides: Sequence[int], padding: Sequence[tuple[int, int]]) -> jax.Array:
    """Gradient of a 2D convolution with respect to its kernel, as matrix products.

    ``dW[i, j] = sum_p x_pad[s * p + (i, j)]^T dy[p]`` over all batch and output pixels ``p``:
    one ``[C_in, P] x [P, C_out]`` product per tap, taps in a loop (``lax.map``) so that only
    one tap's shifted operand is alive at a time (XLA would otherwise schedule every tap's copy
    at once: 9 full-resolution copies per layer). The shifted operand is the input window, or,
    when ``C_in > 2 * C_out`` and the stride is 1, the output gradient placed at the tap's
    offset in a zero ``[B, H_pad, W_pad, C_out]`` array (shifting the narrower operand); when
    all taps' shifted output gradients together are no larger than the input, they are
    concatenated and the taps become one ``[C_in, P'] x [P', taps * C_out]`` product.
    Accumulates in float32.

    Args:
      x: ``[B, H, W, C_in]``; out_grad: ``[B, H', W', C_out]``; kernel_size ``(k_h, k_w)``.
    Returns:
      ``[k_h, k_w, C_in, C_out]`` float32.
    """
    kernel_h, kernel_w = kernel_size
    stride_h, stride_w = strides
    batch, in_channels = x.shape[0], x.shape[-1]
    _, out_h, out_w, out_channels = out_grad.shape
    padded = jnp.pad(x, ((0, 0), tuple(padding[0]), tuple(padding[1]), (0, 0)))
    contract_rows = (((0,), (0,)), ((), ()))
    shift_out_grad = in_channels > 2 * out_channels and (stride_h, stride_w) == (1, 1)
    padded_rows = padded.reshape(-1, in_channels)
    out_rows = out_grad.reshape(-1, out_channels)

    def tap_grad(tap):
        i, j = tap // kernel_w, tap % kernel_w
        if shift_out_grad:
            placed = jax.lax.dynamic_update_slice(
                jnp.zeros(padded.shape[:3] + (out_channels,), out_grad.dtype), out_grad,
                (0, i, j, 0))
            return jax.lax.dot_general(padded_rows, placed.reshape(-1, out_channels),
                                       contract_rows, preferred_element_type=jnp.float32)
        window = jax.lax.dynamic_slice(
            padded, (0, i, j, 0),
            (batch, stride_h * (out_h - 1) + 1, stride_w * (out_w - 1) + 1, in_channels))
        window = window[:, ::stride_h, ::stride_w].reshape(-1, in_channels)
        return jax.lax.dot_general(window, out_rows, contract_rows,
                                   preferred_element_type=jnp.float32)

    num_taps = kernel_h * kernel_w
    if num_taps == 1:
        return tap_grad(0)[None, None]
    if shift_out_grad and num_taps * out_channels <= in_channels:
        # All shifted output gradients side by side are no larger than the input: one product.
        pad_h, pad_w = padded.shape[1:3]
        shifted = jnp.concatenate(
            [jnp.pad(out_grad, ((0, 0), (i, pad_h - out_h - i), (j, pad_w - out_w - j), (0, 0)))
             for i in range(kernel_h) for j in range(kernel_w)], axis=-1)
        grad = jax.lax.dot_general(padded_rows, shifted.reshape(-1, num_taps * out_channels),
                                   contract_rows, preferred_element_type=jnp.float32)
        return grad.reshape(in_channels, kernel_h, kernel_w, out_channels).transpose(1, 2, 0, 3)
    taps = jax.lax.map(tap_grad, jnp.arange(num_taps))
    return taps.reshape(kernel_h, kernel_w, in_channels, out_channels)


def _conv3d_input_folded(x: jax.Array, kernel: jax.Array, strides: Sequence[int],
                         padding: Sequence[tuple[int, int]]) -> jax.Array:
    """3D convolution as one 2D convolution over (H, W) with the depth taps folded into the
    input channels: the ``k_d`` depth-shifted (and depth-strided) copies of the input are
    concatenated along the channels and the batch absorbs the output depth,
    ``[B, D, H, W, C] -> [B*D', H, W, k_d*C]``, then a 2D conv with the kernel reshaped to
    ``[k_h, k_w, k_d*C, C_out]``. Costs ``k_d`` times the input's memory."""
    batch, depth, height, width, channels = x.shape
    kd, kh, kw, _, out_channels = kernel.shape
    stride_d = strides[0]
    padded = jnp.pad(x, ((0, 0), padding[0], (0, 0), (0, 0), (0, 0)))
    out_depth = (padded.shape[1] - kd) // stride_d + 1
    limit = stride_d * (out_depth - 1) + 1
    stacked = jnp.concatenate([padded[:, a:a + limit:stride_d] for a in range(kd)], axis=-1)
    stacked = stacked.reshape(batch * out_depth, height, width, kd * channels)
    folded_kernel = kernel.transpose(1, 2, 0, 3, 4).reshape(kh, kw, kd * channels, out_channels)
    # XLA's own kernel gradient: with the depth in the batch it is the faster one here.
    y = conv_nd(stacked, folded_kernel, strides[1:], padding[1:], weight_grad="xla")
    return y.reshape(batch, out_depth, *y.shape[1:])


def _conv3d_output_folded(x: jax.Array, kernel: jax.Array, strides: Sequence[int],
                          padding: Sequence[tuple[int, int]]) -> jax.Array:
    """Depth stride 1 only: the depth taps folded into the output channels instead. One 2D conv
    of every (padded) depth slice with the kernel as ``[k_h, k_w, C, k_d*C_out]`` gives
    ``z[d, ..., a, :]``, the contribution of slice ``d`` through depth tap ``a``; then
    ``y[d] = sum_a z[d + a, ..., a, :]``. Its buffer is ``(D + 2p) * k_d * C_out`` channels
    per pixel against the input fold's ``D' * k_d * C``: smaller where ``C_out < C``."""
    batch, depth, height, width, channels = x.shape
    kd, kh, kw, _, out_channels = kernel.shape
    padded = jnp.pad(x, ((0, 0), padding[0], (0, 0), (0, 0), (0, 0)))
    padded_depth = padded.shape[1]
    out_depth = padded_depth - kd + 1
    per_tap_kernel = kernel.transpose(1, 2, 3, 0, 4).reshape(kh, kw, channels, kd * out_channels)
    z = conv_nd(padded.reshape(batch * padded_depth, height, width, channels), per_tap_kernel,
                strides[1:], padding[1:], weight_grad="xla")
    z = z.reshape(batch, padded_depth, *z.shape[1:3], kd, out_channels)
    return sum(z[:, a:a + out_depth, :, :, a] for a in range(kd))


def _folds_output(x_shape, kernel_shape, strides, padding) -> bool:
    """Whether :func:`_conv3d_output_folded` needs the smaller buffer (``C_out < C``, depth
    stride 1): the first layer of each cost-regularisation U-Net (C = the cost volume's
    channels, C_out = the U-Net's base width)."""
    depth, channels = x_shape[1], x_shape[-1]
    kd, out_channels = kernel_shape[0], kernel_shape[-1]
    if strides[0] != 1 or kd == 1:
        return False
    padded_depth = depth + sum(padding[0])
    return padded_depth * out_channels < (padded_depth - kd + 1) * channels


def _conv3d_depth_folded(x: jax.Array, kernel: jax.Array, strides: Sequence[int],
                         padding: Sequence[tuple[int, int]]) -> jax.Array:
    """3D convolution as one 2D convolution over (H, W) with the depth taps folded into the
    channels: of the input (:func:`_conv3d_input_folded`) or, where that buffer is smaller, of
    the output (:func:`_conv3d_output_folded`). Same sums, same result (up to summation order)
    as ``conv_nd``. With CT-MVSNet's small channel counts (8-64) XLA's CPU backend runs this
    ~8-10x faster than its 3D convolution, forward and backward. Measured on the U-Nets' first
    layers (XLA:CPU, 2 cores; [D, H, W, C] -> C_out = 8): the output fold's forward takes
    0.64 s instead of 0.96 s at [48, 128, 160, 32] with 219 instead of 485 MB of temporaries,
    1.14 vs 1.19 s and 446 vs 731 MB at [32, 256, 320, 18]; its autodiff backward is slower at
    the larger shape (7.8 vs 5.2 s), so the scheduled VJP differentiates the input fold.

    Args:
      x: ``[B, D, H, W, C]``; kernel: ``[k_d, k_h, k_w, C, C_out]``.
    Returns:
      ``[B, D', H', W', C_out]``.
    """
    if _folds_output(x.shape, kernel.shape, strides, padding):
        return _conv3d_output_folded(x, kernel, strides, padding)
    return _conv3d_input_folded(x, kernel, strides, padding)


def conv3d_depth_folded(x: jax.Array, kernel: jax.Array, strides: Sequence[int],
                        padding: Sequence[tuple[int, int]]) -> jax.Array:
    """3D convolution as one depth-folded 2D convolution (:func:`_conv3d_depth_folded`).

    The ``k_d`` depth-shifted copies of the input are built and dropped inside the forward
    pass and rebuilt in the backward pass (only ``x`` and ``kernel`` are kept for it), and the
    input gradient waits for the kernel gradient (:func:`add_dependency`).

    Args:
      x: ``[B, D, H, W, C]``; kernel: ``[k_d, k_h, k_w, C, C_out]``.
    Returns:
      ``[B, D', H', W', C_out]``.
    """
    return _CONV3D_FOLDED[True](x, kernel, (tuple(int(s) for s in strides),
                                           tuple((int(lo), int(hi)) for lo, hi in padding)))


_CONV3D_FOLDED = {s: _with_scheduled_vjp(_conv3d_depth_folded, schedule=s,
                                          backward_form=_conv3d_input_folded)
                  for s in (True, False)}


def conv(x: jax.Array, kernel: jax.Array, strides: Sequence[int],
         padding: Sequence[tuple[int, int]], forms: OpForms = CPU_TUNED) -> jax.Array:
    """Channels-last convolution (2D or 3D) in the forms ``forms`` picks: 3D by the ``conv3d``
    family (depth-folded or ``lax.conv_general_dilated``), 2D kernel gradients by
    ``kernel_grad`` (:func:`conv2d_kernel_grad` or autodiff), the hand-written backward passes'
    recomputation and ordering by ``schedule``."""
    strides = tuple(int(s) for s in strides)
    padding = tuple((int(lo), int(hi)) for lo, hi in padding)
    schedule = forms.tuned("schedule")
    if x.ndim == 5 and forms.tuned("conv3d"):
        if schedule:
            return _CONV3D_FOLDED[True](x, kernel, (strides, padding))
        return _conv3d_depth_folded(x, kernel, strides, padding)
    if x.ndim == 4 and forms.tuned("kernel_grad"):
        return _CONV2D_DOT_KERNEL_GRAD[schedule](x, kernel, (strides, padding))
    return _xla_conv(x, kernel, strides, padding)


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
                            output_padding: int, combine_phases: bool | None = None,
                            forms: OpForms = CPU_TUNED) -> jax.Array:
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
      forms: the forms of the stride-1 convolutions (:func:`conv`); with the CPU-tuned
        ``kernel_grad``, the 2D phases' kernel gradient is one :func:`conv2d_kernel_grad`.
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
        return _conv_transpose_combined(x, kernel, stride, padding, per_axis, forms)
    if ndim == 2 and forms.tuned("kernel_grad"):
        return _CONV_TRANSPOSE_PHASES_2D[forms.tuned("schedule")](
            x, kernel, (stride, padding, forms))
    return _conv_transpose_phases(x, kernel, stride, padding, forms)


def _conv_transpose_phases(x, kernel, stride, padding, forms=CPU_TUNED):
    """One stride-1 convolution per output phase, interleaved (depth-to-space)."""
    ndim = x.ndim - 2
    kernel_size = kernel.shape[0]
    per_axis = [_subpixel_taps(kernel_size, stride, padding, a) for a in range(stride)]
    phases = []
    for phase in itertools.product(range(stride), repeat=ndim):
        taps = [per_axis[a][0] for a in phase]
        pads = [per_axis[a][1] for a in phase]
        phases.append(conv(x, kernel[np.ix_(*taps)], (1,) * ndim, pads, forms))
    return _depth_to_space(jnp.stack(phases, axis=-2), stride)


def _conv_transpose_kernel_grad_2d(x, out_grad, kernel, stride, padding, forms=CPU_TUNED):
    """``dW[k] = sum_m x[m]^T dy[s * m + k - p]``: the kernel gradient of a stride-``s``
    convolution of the output gradient (padded by ``p`` low, ``k`` high) against ``x``, i.e.
    :func:`conv2d_kernel_grad` with the operands' roles swapped, straight into one kernel-sized
    array (autodiff of the phase convolutions would scatter per-phase gradients into zero-filled
    kernel-sized buffers: 4 x 48 MB for the stage-2 DFGA deconvolution)."""
    kernel_size = kernel.shape[0]
    pads = ((padding, kernel_size), (padding, kernel_size))
    swapped = conv2d_kernel_grad(out_grad, x, (kernel_size, kernel_size), (stride, stride), pads)
    return swapped.transpose(0, 1, 3, 2)  # [k, k, C_out, C_in] -> [k, k, C_in, C_out]


# Keyed by ``schedule``.
_CONV_TRANSPOSE_PHASES_2D = {
    s: _with_scheduled_vjp(_conv_transpose_phases, _conv_transpose_kernel_grad_2d, s)
    for s in (True, False)}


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


def _conv_transpose_combined(x, kernel, stride, padding, per_axis, forms=CPU_TUNED):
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
    y = conv(x, combined, (1,) * ndim, [(low, high)] * ndim, forms)  # [B, *S, stride**d * C_out]
    return _depth_to_space(y.reshape(*y.shape[:-1], stride ** ndim, out_channels), stride)


def conv_transpose_dilated(x: jax.Array, kernel: jax.Array, stride: int, padding: int,
                           output_padding: int) -> jax.Array:
    """PyTorch ``ConvTranspose{2,3}d`` (no bias) as XLA's plain transposed convolution: the
    spatially flipped kernel over the input dilated by ``stride`` (``lax.conv_transpose``'s
    form, what cuDNN and the TPU emitter run natively).

    Args:
      x: ``[B, *S, C_in]``; kernel: ``[*k, C_in, C_out]`` with ``kernel[k, i, o] = W_torch[i, o, k]``.
    Returns:
      ``[B, *((S - 1) * stride - 2 * padding + k + output_padding), C_out]``.
    """
    ndim = x.ndim - 2
    kernel_size = kernel.shape[0]
    low = kernel_size - 1 - padding
    spatial = _spatial_dims(x.ndim)
    return jax.lax.conv_general_dilated(
        x, jnp.flip(kernel, axis=tuple(range(ndim))), window_strides=(1,) * ndim,
        padding=[(low, low + output_padding)] * ndim, lhs_dilation=(stride,) * ndim,
        dimension_numbers=("N" + spatial + "C", spatial + "IO", "N" + spatial + "C"))


def conv_transpose(x: jax.Array, kernel: jax.Array, stride: int, padding: int,
                   output_padding: int, forms: OpForms = CPU_TUNED) -> jax.Array:
    """PyTorch ``ConvTranspose{2,3}d`` (no bias) in the form of ``forms.transpose``: sub-pixel
    phases (:func:`conv_transpose_subpixel`) or XLA's dilated form
    (:func:`conv_transpose_dilated`). ``x [B, *S, C_in]``, ``kernel [*k, C_in, C_out]``."""
    if forms.tuned("transpose"):
        return conv_transpose_subpixel(x, kernel, stride, padding, output_padding, forms=forms)
    return conv_transpose_dilated(x, kernel, stride, padding, output_padding)

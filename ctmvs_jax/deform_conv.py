"""Modulated deformable convolution (DCNv2), as ``torchvision.ops.deform_conv2d``, in NHWC.

Only the configuration the CT-MVSNet / TransMVSNet FPN heads use is supported: a 3x3 kernel,
stride 1, padding 1, dilation 1, one offset group, with a modulation mask and a bias.

Semantics (identical to torchvision). Tap ``k = ky * 3 + kx`` of output pixel ``(y, x)`` samples
the input bilinearly at ``(y - 1 + ky + dy_k, x - 1 + kx + dx_k)``; each of the 4 bilinear
corners that lies outside the image contributes 0. The sample is multiplied by the mask value
``m_k`` and by ``kernel[ky, kx]``, and everything is summed over taps and input channels::

    out[b, y, x, o] = bias[o] + sum_{k, c} m_k * bilinear(inputs[b, :, :, c], y_k, x_k)
                                             * kernel[ky, kx, c, o]

Gradients also follow torchvision: a corner that lies outside contributes nothing to the
value and nothing to the offset gradient, including at integer sample positions (e.g. the
offset gradient at sample row ``-1`` exactly uses the row-0 corner).

Layouts: inputs ``[B, H, W, C_in]``; offsets ``[B, H, W, 18]`` with channel ``2k`` = ``dy_k``
and ``2k + 1`` = ``dx_k`` (torchvision's order); mask ``[B, H, W, 9]`` (already in [0, 1]);
kernel ``[3, 3, C_in, C_out]`` (Flax layout, torch weight transposed ``(2, 3, 1, 0)``);
bias ``[C_out]``.

How the fast version works (and why), see ``benchmarks/bench_dcn.py`` for the numbers:

* **Project, then sample.** Bilinear sampling and the mask are linear, so
  ``sum_k m_k bilinear(x)(p_k) @ W_k == sum_k m_k bilinear(x @ W_k)(p_k)``. We first compute the
  table ``P[pixel, k, :] = inputs[pixel] @ kernel[k]`` (matmuls; formed one kernel row at a
  time, ``[B*H*W*3, C_out]``, a third of the memory of all 9 taps) and then gather
  ``C_out``-wide rows instead of ``C_in``-wide ones (4x fewer bytes for the 32 -> 8 head) and
  need no matmul after the sampling.
* **One fused pass per tap.** On XLA:CPU every materialised intermediate is expensive (fresh
  pages), and a gather is only fused into elementwise consumers, not into reductions or dots.
  So the forward pass is a ``lax.scan`` over the 3 kernel rows whose body adds the 12
  (tap, corner) gathers times their weights to the ``[B, H, W, C_out]`` accumulator: XLA fuses
  each step into one loop that reads table rows and writes only the accumulator. A single batched gather
  ``[B, H, W, 9, 4, C]`` followed by a reduction is 3-6x slower. (A fully unrolled 36-gather
  sum is as fast alone, but XLA fuses it into a consumer reduction such as BatchNorm
  statistics and then materialises every gather, ~6x slower; the loop carry prevents that.)
* **Custom VJP.** Autodiff of the gathers gives full-size scatters or materialises the
  ``[B, H, W, 9, 4, C]`` tensor. The hand-written backward is two scans over taps: one
  computes the 4 corner dot products ``<table[row], out_grad>`` per tap (for the offset and
  mask gradients), the other scatter-adds each corner's ``[B, H, W, C_out]`` updates into the
  table gradient in place; no large temporary is ever alive, and the two loops run
  concurrently.

Building blocks (public, shared with ``benchmarks/bench_dcn.py``'s variants):
:func:`tap_sample_coordinates` (absolute tap coordinates), :func:`corner_dot_grads` (the
coordinate and mask gradients of the backward passes), :func:`tap_major` (``[B, H, W, 9]``
-> ``[9, B, H, W]``), :func:`tap_corners` (the 4 bilinear corners of one tap as table rows and
weights), :func:`gather_rows` / :func:`scatter_add_rows` (row gather / in-place scatter-add of a
2-D table), :func:`dot_last_axis`, :func:`times_weight`, :func:`where_inside`.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ctmvs_jax.conv_ops import add_dependency
from ctmvs_jax.layers import Conv
from ctmvs_jax.op_forms import CPU_TUNED, OpForms, resolve_ops

KERNEL_SIZE = 3
NUM_TAPS = KERNEL_SIZE * KERNEL_SIZE
PADDING = 1  # "same" padding of the 3x3 kernel (stride 1, dilation 1)
OFFSET_CHANNELS = 2 * NUM_TAPS  # (dy, dx) per tap
OFFSET_MASK_CHANNELS = 3 * NUM_TAPS  # conv_offset_mask output: 18 offsets + 9 mask logits
CORNERS = ((0, 0), (0, 1), (1, 0), (1, 1))  # (row step, column step) from the top-left corner
_F32 = jnp.float32


# ----------------------------------------------------------------------------- shared helpers


def _check_shapes(inputs, offsets, mask, kernel):
    batch, height, width, in_channels = inputs.shape
    if offsets.shape != (batch, height, width, OFFSET_CHANNELS):
        raise ValueError(f"offsets must be [B, H, W, {OFFSET_CHANNELS}], got {offsets.shape}")
    if mask.shape != (batch, height, width, NUM_TAPS):
        raise ValueError(f"mask must be [B, H, W, {NUM_TAPS}], got {mask.shape}")
    if kernel.shape[:3] != (KERNEL_SIZE, KERNEL_SIZE, in_channels):
        raise ValueError(f"kernel must be [3, 3, {in_channels}, C_out], got {kernel.shape}")
    if batch * height * width * NUM_TAPS >= 2**31:
        raise ValueError("B*H*W*9 must fit in int32 row indices")


def tap_sample_coordinates(offsets: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Absolute float32 sampling coordinates of the 9 taps.

    Args:
      offsets: ``[B, H, W, 18]``, channel ``2k`` = dy and ``2k + 1`` = dx of tap ``k``.

    Returns:
      ``(sample_y, sample_x)``, each ``[B, H, W, 9]``: ``y - 1 + ky + dy_k`` and
      ``x - 1 + kx + dx_k``.
    """
    batch, height, width, _ = offsets.shape
    offsets = offsets.astype(_F32).reshape(batch, height, width, NUM_TAPS, 2)
    tap_row, tap_col = jnp.divmod(jnp.arange(NUM_TAPS), KERNEL_SIZE)
    base_y = (jnp.arange(height)[:, None, None] - PADDING + tap_row).astype(_F32)  # [H, 1, 9]
    base_x = (jnp.arange(width)[None, :, None] - PADDING + tap_col).astype(_F32)  # [1, W, 9]
    return base_y + offsets[..., 0], base_x + offsets[..., 1]


# ----------------------------------------------------------------------------- reference


def deform_conv2d_reference(
    inputs: jax.Array,
    offsets: jax.Array,
    mask: jax.Array,
    kernel: jax.Array,
    bias: jax.Array | None = None,
) -> jax.Array:
    """Plain, obviously-correct DCNv2 (slow; for tests). Same contract as :func:`deform_conv2d`.

    Gathers the 4 bilinear corners of every tap with explicit validity masks (one advanced-index
    gather ``[B, H, W, 9, 4, C_in]``), forms the masked bilinear samples ``[B, H, W, 9, C_in]``
    and contracts taps and channels with the kernel at the end.
    """
    _check_shapes(inputs, offsets, mask, kernel)
    batch, height, width, in_channels = inputs.shape
    sample_y, sample_x = tap_sample_coordinates(offsets)  # [B, H, W, 9]
    y_low, x_low = jnp.floor(sample_y)[..., None], jnp.floor(sample_x)[..., None]
    frac_y, frac_x = sample_y[..., None] - y_low, sample_x[..., None] - x_low
    row_step = jnp.array([step for step, _ in CORNERS], _F32)  # [4]
    col_step = jnp.array([step for _, step in CORNERS], _F32)
    corner_y, corner_x = y_low + row_step, x_low + col_step  # [B, H, W, 9, 4]
    weight_y = jnp.where(row_step == 1, frac_y, 1.0 - frac_y)
    weight_x = jnp.where(col_step == 1, frac_x, 1.0 - frac_x)
    inside = (corner_y >= 0) & (corner_y <= height - 1) & (corner_x >= 0) & (corner_x <= width - 1)
    corner_weights = jnp.where(inside, weight_y * weight_x, 0.0)
    rows = jnp.clip(corner_y, 0, height - 1).astype(jnp.int32)
    cols = jnp.clip(corner_x, 0, width - 1).astype(jnp.int32)
    batch_index = jnp.arange(batch)[:, None, None, None, None]
    corner_values = inputs[batch_index, rows, cols].astype(_F32)  # [B, H, W, 9, 4, C_in]
    samples = jnp.sum(corner_weights[..., None] * corner_values, axis=4)  # [B, H, W, 9, C_in]
    samples = samples * mask[..., None].astype(_F32)
    taps_kernel = kernel.reshape(NUM_TAPS, in_channels, -1).astype(_F32)  # [9, C_in, C_out]
    out = jnp.einsum("bhwkc,kco->bhwo", samples, taps_kernel, precision=lax.Precision.HIGHEST)
    if bias is not None:
        out = out + bias.astype(_F32)
    return out.astype(inputs.dtype)


# ----------------------------------------------------------------------------- fast version


def _axis_corners(coord, size):
    """The two bilinear corners of ``coord`` along one image axis of ``size`` pixels.

    Returns ``((index, inside, weight) for step 0, for step 1)``, each ``[B, H, W]``: the int32
    pixel index (clamped into the axis), whether the corner lies on the axis, and its float32
    linear weight. Written with ``lax`` ops (no ``jnp`` wrappers): this runs for every tap of
    every deformable layer, and the wrappers' tracing was seconds of the train step's compile.
    """
    low = lax.floor(coord)
    frac = lax.sub(coord, low)
    last = np.float32(size - 1)
    corners = []
    for step, weight in ((0, lax.sub(np.float32(1), frac)), (1, frac)):
        corner = low if step == 0 else lax.add(low, np.float32(1))
        index = lax.convert_element_type(lax.clamp(np.float32(0), corner, last), jnp.int32)
        inside = lax.bitwise_and(lax.ge(corner, np.float32(0)), lax.le(corner, last))
        corners.append((index, inside, weight))
    return corners


def tap_corners(y, x, tap_slot, table_taps=NUM_TAPS):
    """The 4 bilinear corners of one tap (:data:`CORNERS` order), as rows of the projected table.

    Args:
      y, x: ``[B, H, W]`` float32 sampling coordinates of the tap.
      tap_slot: the tap's slot in the table's rows (int, or an int32 scalar array): the tap
        ``k`` for a table of all 9 taps (``table_taps=9``), its kernel column for a table of
        one kernel row (``table_taps=3``).

    Returns:
      4 ``(rows, inside, weight)``, each ``[B, H, W]``: the int32 table row
      ``pixel * table_taps + tap_slot`` of the corner (clamped into the image), whether the
      corner lies in the image, and its float32 bilinear weight (ignoring ``inside``). The
      floors, fractions and clamped indices are formed once per axis and shared by the corners.
    """
    batch, height, width = y.shape
    pixel_base = lax.broadcast_in_dim(
        lax.mul(lax.iota(jnp.int32, batch), np.int32(height * width * table_taps)), y.shape, (0,))
    row_parts = [(lax.add(lax.add(pixel_base, lax.mul(index, np.int32(width * table_taps))),
                          jnp.asarray(tap_slot, jnp.int32)), inside, weight)
                 for index, inside, weight in _axis_corners(y, height)]
    col_parts = [(lax.mul(index, np.int32(table_taps)), inside, weight)
                 for index, inside, weight in _axis_corners(x, width)]
    return [(lax.add(row_parts[row_step][0], col_parts[col_step][0]),
             lax.bitwise_and(row_parts[row_step][1], col_parts[col_step][1]),
             lax.mul(row_parts[row_step][2], col_parts[col_step][2]))
            for row_step, col_step in CORNERS]


def gather_rows(table, rows):
    """``table[rows]`` for a 2-D table ``[R, D]`` and int32 ``rows`` ``[*S]`` -> ``[*S, D]``."""
    dims = lax.GatherDimensionNumbers(offset_dims=(rows.ndim,), collapsed_slice_dims=(0,),
                                      start_index_map=(0,))
    return lax.gather(table, rows[..., None], dims, slice_sizes=(1, table.shape[1]),
                      mode=lax.GatherScatterMode.CLIP)


def scatter_add_rows(table, rows, updates):
    """``table.at[rows].add(updates)``; ``rows`` ``[*S]`` int32 in range, updates ``[*S, D]``."""
    dims = lax.ScatterDimensionNumbers(update_window_dims=(rows.ndim,), inserted_window_dims=(0,),
                                       scatter_dims_to_operand_dims=(0,))
    return lax.scatter_add(table, rows[..., None], updates, dims,
                           mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS)


def split_last_axis(x):
    """``x`` ``[..., C]`` -> its ``C`` columns, each ``[..., 1]`` (one ``lax.split``)."""
    return lax.split(x, (1,) * x.shape[-1], axis=x.ndim - 1)


def dot_last_axis(a, b):
    """``sum(a * b, -1)`` written as explicit adds, so that a gather in ``a`` stays fused.

    ``b``: an array like ``a`` or its :func:`split_last_axis` columns (split once, reused).
    The columns come from one ``split`` each (not ``C`` index ops): the same HLO in a third
    of the traced equations (this sum is most of the train step's jaxpr)."""
    b_columns = split_last_axis(b) if hasattr(b, "shape") else b
    terms = [lax.mul(a_col, b_col) for a_col, b_col in zip(split_last_axis(a), b_columns)]
    return lax.squeeze(functools.reduce(lax.add, terms), (a.ndim - 1,))


def times_weight(values, weight):
    """``values [B, H, W, C] * weight[..., None]`` (``weight`` ``[B, H, W]``), in ``lax``."""
    return lax.mul(values, lax.broadcast_in_dim(weight, values.shape, (0, 1, 2)))


def where_inside(inside, values):
    """``values`` where ``inside``, else 0 (``jnp.where`` without its wrapper, see
    :func:`_axis_corners`)."""
    return lax.select(inside, values, lax.full_like(values, 0))


def _row_table(inputs_flat, row_kernel):
    """Projections of one kernel row's 3 taps: ``[B*H*W*3, C_out]``, row ``pixel * 3 + kx``.

    ``row_kernel``: ``[C_in, 3*C_out]``, one kernel row of ``kernel_rows``."""
    return jnp.dot(inputs_flat, row_kernel).reshape(-1, row_kernel.shape[-1] // KERNEL_SIZE)


def _kernel_rows_major(per_tap):
    """``[9, B, H, W]`` -> ``[3, 3, B, H, W]`` (kernel row, kernel column): a scan over the
    kernel rows gets each row's 3 taps as its ``xs``, indexed statically in the loop body."""
    return per_tap.reshape(KERNEL_SIZE, KERNEL_SIZE, *per_tap.shape[1:])


def _row_corners(row_y, row_x, row_mask=None):
    """``(rows, inside, weight)`` for the 12 (tap, corner) terms of a kernel row.

    ``row_y, row_x``: ``[3, B, H, W]``, the row's 3 taps; ``rows`` index the row's table. With
    ``row_mask`` (``[3, B, H, W]``) the weights are the masked corner weights, 0 outside."""
    for kernel_col in range(KERNEL_SIZE):
        tap_mask = None if row_mask is None else row_mask[kernel_col]
        for rows, inside, weight in tap_corners(row_y[kernel_col], row_x[kernel_col], kernel_col,
                                                table_taps=KERNEL_SIZE):
            if tap_mask is not None:
                weight = where_inside(inside, lax.mul(weight, tap_mask))
            yield rows, inside, weight


@jax.custom_vjp
def _deform_rows(inputs_flat, kernel_rows, sample_y, sample_x, mask):
    """Deformable sum with the tap projections formed one kernel row at a time.

    The projected table (``P[pixel, k, :] = inputs[pixel] @ kernel[k]``, see the module
    docstring) is never held for all 9 taps: each loop step projects its kernel row
    (``[B*H*W*3, C_out]``, a third of the memory) and gathers its 12 (tap, corner) terms from
    it. (The 9-tap table version is ``benchmarks/bench_dcn.py``'s ``scan`` variants.)

    Args:
      inputs_flat: ``[B*H*W, C_in]``.
      kernel_rows: ``[3, C_in, 3*C_out]``; ``kernel_rows[ky][:, kx*C_out + o] = kernel[ky, kx, :, o]``.
      sample_y, sample_x, mask: ``[9, B, H, W]`` float32 (tap-major).
    Returns:
      ``[B, H, W, C_out]`` float32.
    """
    _, batch, height, width = sample_y.shape
    out_channels = kernel_rows.shape[-1] // KERNEL_SIZE

    def add_kernel_row(out, row):
        row_kernel, row_y, row_x, row_mask = row
        table = _row_table(inputs_flat, row_kernel)
        for rows, _, corner_weight in _row_corners(row_y, row_x, row_mask):
            out = lax.add(out, times_weight(gather_rows(table, rows).astype(_F32), corner_weight))
        return out, None

    out = jnp.zeros((batch, height, width, out_channels), _F32)
    rows_major = tuple(map(_kernel_rows_major, (sample_y, sample_x, mask)))
    out, _ = lax.scan(add_kernel_row, out, (kernel_rows, *rows_major))
    return out


def _deform_rows_fwd(inputs_flat, kernel_rows, sample_y, sample_x, mask):
    return (_deform_rows(inputs_flat, kernel_rows, sample_y, sample_x, mask),
            (inputs_flat, kernel_rows, sample_y, sample_x, mask))


def corner_dot_grads(corner_dots, sample_y, sample_x, mask):
    """Gradients of the sampling coordinates and the mask from the corner dot products.

    Args:
      corner_dots: ``[9, 4, B, H, W]``: per tap and corner (:data:`CORNERS` order) the dot of
        the output gradient with that corner's kernel-weighted value.
      sample_y, sample_x, mask: ``[9, B, H, W]`` tap-major sampling coordinates and mask.
    Returns:
      ``(y_grad, x_grad, mask_grad)``, each ``[9, B, H, W]`` (bilinear interpolation's derivatives).
    """
    dot_00, dot_01, dot_10, dot_11 = jnp.moveaxis(corner_dots, 1, 0)  # each [9, B, H, W]
    frac_y = sample_y - jnp.floor(sample_y)
    frac_x = sample_x - jnp.floor(sample_x)
    mask_grad = ((1 - frac_y) * ((1 - frac_x) * dot_00 + frac_x * dot_01)
                 + frac_y * ((1 - frac_x) * dot_10 + frac_x * dot_11))
    y_grad = mask * ((1 - frac_x) * (dot_10 - dot_00) + frac_x * (dot_11 - dot_01))
    x_grad = mask * ((1 - frac_y) * (dot_01 - dot_00) + frac_y * (dot_11 - dot_10))
    return y_grad, x_grad, mask_grad


def _deform_rows_bwd(residuals, out_grad):
    """Table gradient by in-place scatter-add; coordinate / mask gradients from corner dots,
    one kernel row at a time (tables recomputed).

    With ``d_c = <table[row_c], out_grad>`` for the 4 corners (0 when outside) and the
    fractions ``fy, fx``: ``d mask = sum_c w_c d_c``,
    ``d y = mask * ((1 - fx)(d_10 - d_00) + fx (d_11 - d_01))`` and symmetrically for ``x``.
    Two independent scans over the kernel rows: corner dot products (offset and mask
    gradients) and in-place scatter-adds into the row's table gradient, which is folded into
    the input and kernel gradients by two matmuls before the next row.
    """
    inputs_flat, kernel_rows, sample_y, sample_x, mask = residuals
    out_grad = out_grad.astype(_F32)
    kernel_row_ids = jnp.arange(KERNEL_SIZE, dtype=jnp.int32)
    rows_major = tuple(map(_kernel_rows_major, (sample_y, sample_x, mask)))

    def row_corner_dots(all_dots, row):
        kernel_row, row_kernel, row_y, row_x, _ = row
        grad_columns = split_last_axis(out_grad)  # once for the row's 12 corners
        table = _row_table(inputs_flat, row_kernel)
        dots = [where_inside(inside, dot_last_axis(gather_rows(table, rows).astype(_F32),
                                                   grad_columns))
                for rows, inside, _ in _row_corners(row_y, row_x)]
        dots = jnp.stack(dots).reshape(KERNEL_SIZE, len(CORNERS), *out_grad.shape[:-1])
        return lax.dynamic_update_index_in_dim(all_dots, dots, kernel_row, 0), None

    def row_scatter(inputs_grad, row):
        row_kernel, row_y, row_x, row_mask = row
        table_shape = (inputs_flat.shape[0] * KERNEL_SIZE, out_grad.shape[-1])
        table_grad = jnp.zeros(table_shape, _F32)
        for rows, _, corner_weight in _row_corners(row_y, row_x, row_mask):
            table_grad = scatter_add_rows(table_grad, rows, times_weight(out_grad, corner_weight))
        table_grad = table_grad.reshape(inputs_flat.shape[0], -1).astype(inputs_flat.dtype)
        inputs_grad = inputs_grad + jnp.dot(table_grad, row_kernel.T).astype(_F32)
        return inputs_grad, jnp.dot(inputs_flat.T, table_grad)

    # The loops' full-size buffers are created from ``out_grad`` (add_dependency) so that XLA
    # cannot allocate them early, while the backward passes of later layers still run.
    dots_init = add_dependency(
        jnp.zeros((KERNEL_SIZE, KERNEL_SIZE, len(CORNERS)) + out_grad.shape[:-1], _F32), out_grad)
    corner_dots, _ = lax.scan(row_corner_dots, dots_init,
                              (kernel_row_ids, kernel_rows, *rows_major))  # [3, 3, 4, B, H, W]
    inputs_grad, kernel_rows_grad = lax.scan(
        row_scatter, add_dependency(jnp.zeros(inputs_flat.shape, _F32), out_grad),
        (kernel_rows, *rows_major))
    corner_dots = corner_dots.reshape(NUM_TAPS, len(CORNERS), *out_grad.shape[:-1])
    y_grad, x_grad, mask_grad = corner_dot_grads(corner_dots, sample_y, sample_x, mask)
    return (inputs_grad.astype(inputs_flat.dtype), kernel_rows_grad.astype(kernel_rows.dtype),
            y_grad, x_grad, mask_grad)


_deform_rows.defvjp(_deform_rows_fwd, _deform_rows_bwd)


@jax.custom_vjp
def gathered_sum(table, rows, weights):
    """``sum_t table[rows[t]] * weights[t][..., None]``: the deformable sum over its (tap,
    corner) terms ``t`` as plain gathers (XLA:GPU fuses them into the sum).

    Args: ``table`` ``[R, C]``; ``rows`` int32 ``[T, B, H, W]`` (in range); ``weights``
    float32 ``[T, B, H, W]``. Returns float32 ``[B, H, W, C]``.

    The VJP accumulates the table's gradient by scatter-adds chained into one float32 buffer
    (XLA updates it in place). Autodiff gave every gather's transpose a zero table of its own,
    and XLA:GPU created ~10 of them in one fusion, live at once: the N=5 512x640 train step
    compiled for an H100 (``benchmarks/gpu_aot.py``) had ten ``f32[14745600, 32]`` buffers of
    1.9 GB, 26.0 GB of temporaries in all. The weights' gradient is each gathered row's dot
    product with the output gradient.
    """
    return functools.reduce(lax.add, (
        times_weight(gather_rows(table, rows[term]).astype(_F32), weights[term])
        for term in range(rows.shape[0])))


def _gathered_sum_fwd(table, rows, weights):
    return gathered_sum(table, rows, weights), (table, rows, weights)


def _gathered_sum_bwd(residuals, out_grad):
    table, rows, weights = residuals
    table_grad = jnp.zeros(table.shape, _F32)
    weights_grad = []
    for term in range(rows.shape[0]):
        table_grad = scatter_add_rows(table_grad, rows[term], times_weight(out_grad, weights[term]))
        weights_grad.append(dot_last_axis(gather_rows(table, rows[term]).astype(_F32), out_grad))
    rows_grad = np.zeros(rows.shape, jax.dtypes.float0)  # integer indices: no gradient
    return table_grad.astype(table.dtype), rows_grad, jnp.stack(weights_grad)


gathered_sum.defvjp(_gathered_sum_fwd, _gathered_sum_bwd)


def _deform_gathers(inputs, kernel, sample_y, sample_x, mask):
    """The plain-XLA deformable sum: the table ``P[pixel * 9 + k] = inputs[pixel] @ kernel[k]``
    (one matmul), then the 36 (tap, corner) gathers times their weights summed
    (:func:`gathered_sum`); the coordinates' and the mask's gradients by autodiff.

    Args:
      inputs: ``[B, H, W, C_in]``; kernel ``[3, 3, C_in, C_out]``; sample_y, sample_x, mask:
        ``[9, B, H, W]`` float32 (tap-major).
    Returns:
      ``[B, H, W, C_out]`` float32.
    """
    in_channels, out_channels = kernel.shape[2:]
    taps_kernel = kernel.reshape(NUM_TAPS, in_channels, out_channels).transpose(1, 0, 2)
    table = jnp.dot(inputs.reshape(-1, in_channels),
                    taps_kernel.reshape(in_channels, NUM_TAPS * out_channels)).reshape(-1, out_channels)
    rows, weights = [], []
    for tap in range(NUM_TAPS):
        for corner_rows, inside, weight in tap_corners(sample_y[tap], sample_x[tap], tap):
            rows.append(corner_rows)
            weights.append(where_inside(inside, weight * mask[tap]))
    return gathered_sum(table, jnp.stack(rows), jnp.stack(weights))


def tap_major(per_tap: jax.Array) -> jax.Array:
    """``[B, H, W, 9]`` -> float32 ``[9, B, H, W]`` (each tap's plane contiguous)."""
    return jnp.moveaxis(per_tap.astype(_F32), -1, 0)


def deform_conv2d(
    inputs: jax.Array,
    offsets: jax.Array,
    mask: jax.Array,
    kernel: jax.Array,
    bias: jax.Array | None = None,
    forms: OpForms = CPU_TUNED,
) -> jax.Array:
    """Modulated deformable 3x3 convolution (stride 1, padding 1), torchvision semantics.

    Pure, jit-able, differentiable w.r.t. all array arguments. Computes in ``inputs.dtype``
    (e.g. bfloat16: the tap table and its gathers are bfloat16) while the sampling coordinates,
    the bilinear / mask weights and the accumulation are float32.

    Args:
      inputs: ``[B, H, W, C_in]``.
      offsets: ``[B, H, W, 18]``, channel ``2k`` = dy and ``2k + 1`` = dx of tap
        ``k = ky * 3 + kx``, in pixels.
      mask: ``[B, H, W, 9]`` modulation (already sigmoided).
      kernel: ``[3, 3, C_in, C_out]``.
      bias: optional ``[C_out]``.
      forms: ``forms.dcn`` picks the row-gather loops with their hand-written VJP
        (``cpu_tuned``) or plain gathers with autodiff (``xla``, :func:`_deform_gathers`).

    Returns:
      ``[B, H, W, C_out]`` in ``inputs.dtype``.
    """
    _check_shapes(inputs, offsets, mask, kernel)
    inputs, kernel = jnp.asarray(inputs), jnp.asarray(kernel)  # numpy params outside jit too
    sample_y, sample_x = tap_sample_coordinates(offsets)
    taps = tap_major(sample_y), tap_major(sample_x), tap_major(mask)
    if forms.tuned("dcn"):
        in_channels, out_channels = kernel.shape[2:]
        kernel_rows = kernel.transpose(0, 2, 1, 3).reshape(KERNEL_SIZE, in_channels,
                                                           KERNEL_SIZE * out_channels)
        out = _deform_rows(inputs.reshape(-1, in_channels), kernel_rows.astype(inputs.dtype),
                           *taps)
    else:
        out = _deform_gathers(inputs, kernel.astype(inputs.dtype), *taps)
    if bias is not None:
        out = out + bias.astype(_F32)
    return out.astype(inputs.dtype)


# ----------------------------------------------------------------------------- Flax module


class DeformConv2d(nn.Module):
    """DCNv2 layer: ``conv_offset_mask`` predicts offsets and mask, then :func:`deform_conv2d`.

    Mirrors the official ``DCN`` module (TransMVSNet / CT-MVSNet): the offset conv is a 3x3 conv
    with 27 outputs, zero-initialised, whose channels 0..17 are the interleaved offsets and
    18..26 the mask logits (sigmoid). Parameters: ``kernel`` ``[3, 3, C_in, features]``, ``bias``
    ``[features]`` and ``conv_offset_mask/{kernel, bias}``.

    Attributes:
      features: output channels.
      dtype: compute dtype (e.g. ``jnp.bfloat16``); coordinates and masks are float32.
      param_dtype: parameter dtype.
      ops: op forms (:mod:`ctmvs_jax.op_forms`) of the DCN and of its offset conv; None: "auto".
    """

    features: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    ops: OpForms | str | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """``x`` ``[B, H, W, C_in]`` -> ``[B, H, W, features]`` in ``dtype``."""
        in_channels = x.shape[-1]
        offset_mask = Conv(
            OFFSET_MASK_CHANNELS, (KERNEL_SIZE, KERNEL_SIZE), padding=((PADDING, PADDING),) * 2,
            use_bias=True, kernel_init=nn.initializers.zeros, bias_init=nn.initializers.zeros,
            dtype=self.dtype, param_dtype=self.param_dtype, ops=self.ops,
            name="conv_offset_mask")(x)
        offsets = offset_mask[..., :OFFSET_CHANNELS].astype(_F32)
        mask = jax.nn.sigmoid(offset_mask[..., OFFSET_CHANNELS:].astype(_F32))
        # torchvision / DCNv2 init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), fan_in = 9 * C_in.
        kernel = self.param("kernel", nn.initializers.variance_scaling(1 / 3, "fan_in", "uniform"),
                            (KERNEL_SIZE, KERNEL_SIZE, in_channels, self.features), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype)
        return deform_conv2d(x.astype(self.dtype), offsets, mask, kernel.astype(self.dtype),
                             bias.astype(self.dtype), resolve_ops(self.ops))

"""Benchmark: modulated deformable convolution (DCNv2) variants on the FPN-head sizes.

Prints one JSON object per (size, variant) line: ``size`` ``[B, H, W, C_in, C_out]``,
``variant``, ``fwd_ms`` and ``fwd_bwd_ms`` (median wall time of ``--repeats`` runs after
compilation; ``fwd_bwd`` = value and gradient w.r.t. inputs, offsets, mask and kernel),
``fwd_temp_mb`` / ``fwd_bwd_temp_mb`` (XLA temporary buffer size), ``fwd_compile_s`` /
``fwd_bwd_compile_s`` (a fresh ``lower + compile``), ``max_abs_err`` of the forward
against the reference and the 1-minute load average (the machine may be shared).

Variants (all exact; only the last is ``ctmvs_jax.deform_conv.deform_conv2d``):

* ``reference``: :func:`deform_conv2d_reference` (advanced-index corner gather, einsum) + autodiff.
* ``batched_sample_first``: one gather of input rows ``[B, H, W, 9, 4, C_in]``, weighted corner
  sum, one matmul with the ``[9*C_in, C_out]`` kernel; autodiff.
* ``batched_project_first``: project ``inputs @ kernel[k]`` first, one gather of
  ``[B, H, W, 9, 4, C_out]`` projected rows, weighted sum; autodiff.
* ``unrolled36_custom_vjp``: forward = one unrolled sum of the 36 (tap, corner) gathers (one
  fused loop when it is the jit output, but XLA fuses it into the loss reduction and then
  materialises every gather); backward = the 9-tap table's scan backward (below).
* ``scan_autodiff``: the 9-tap projected table (``project_taps``, kept here: the library forms
  it one kernel row at a time) sampled in a scan over kernel rows, with plain JAX autodiff.
* ``scan_custom_vjp``: the library forward and hand-written scan backward (``deform_conv2d``).

  python benchmarks/bench_dcn.py [--repeats 5] [--variants a,b] [--no-large]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from ctmvs_jax import deform_conv as dcn  # noqa: E402

SIZES = ((3, 128, 160, 32, 8), (3, 64, 80, 32, 16), (3, 32, 40, 32, 32))
LARGE_SIZE = (5, 512, 640, 32, 8)  # forward only: full-resolution FPN head, B*N = 5 views
LARGE_VARIANTS = ("scan_custom_vjp",)  # the batched ones would need 2-8 GB of temporaries
MAX_OFFSET_PX = 2.5  # offsets uniform in [-2.5, 2.5] px: some samples leave the image


# ------------------------------------------------------------- the 9-tap table forms (bench only)


@jax.custom_vjp
def _sample_projected(table, sample_y, sample_x, mask):
    """Masked bilinear sampling of the projected table, summed over taps.

    Args:
      table: ``[B*H*W*9, C_out]``, row ``pixel * 9 + k`` = ``inputs[pixel] @ kernel[k]``.
      sample_y, sample_x: ``[9, B, H, W]`` float32 coordinates (tap-major).
      mask: ``[9, B, H, W]`` float32.

    Returns:
      ``[B, H, W, C_out]`` float32: ``sum_k mask_k * bilinear(table[:, k])(sample_k)``.
    """
    _, batch, height, width = sample_y.shape

    def add_kernel_row(out, kernel_row):
        for kernel_col in range(dcn.KERNEL_SIZE):
            tap = kernel_row * dcn.KERNEL_SIZE + kernel_col
            for rows, inside, weight in dcn.tap_corners(sample_y[tap], sample_x[tap], tap):
                corner_weight = jnp.where(inside, weight * mask[tap], 0.0)
                out = out + dcn.gather_rows(table, rows).astype(jnp.float32) * corner_weight[..., None]
        return out, None

    # A loop over the 3 kernel rows (12 gathers per step), not one fused 36-gather sum: the
    # loop carry is always materialised, so XLA cannot fuse the sum into a consumer reduction
    # (e.g. BatchNorm statistics), which would materialise every gather separately (~6x slower).
    out = jnp.zeros((batch, height, width, table.shape[1]), jnp.float32)
    out, _ = jax.lax.scan(add_kernel_row, out, jnp.arange(dcn.KERNEL_SIZE, dtype=jnp.int32))
    return out


def _sample_projected_fwd(table, sample_y, sample_x, mask):
    return _sample_projected(table, sample_y, sample_x, mask), (table, sample_y, sample_x, mask)


def _sample_projected_bwd(residuals, out_grad):
    """Table gradient by in-place scatter-add; coordinate / mask gradients from corner dots.

    With ``d_c = <table[row_c], out_grad>`` for the 4 corners (0 when outside) and the
    fractions ``fy, fx``: ``d mask = sum_c w_c d_c``,
    ``d y = mask * ((1 - fx)(d_10 - d_00) + fx (d_11 - d_01))`` and symmetrically for ``x``.
    The dot products and the scatter-adds are two independent scans over the taps, so XLA runs
    them concurrently (each is a single-threaded loop on XLA:CPU).
    """
    table, sample_y, sample_x, mask = residuals
    out_grad = out_grad.astype(jnp.float32)
    taps = jnp.arange(dcn.NUM_TAPS, dtype=jnp.int32)

    def tap_corner_dots(carry, tap):
        dots = []
        for rows, inside, _ in dcn.tap_corners(sample_y[tap], sample_x[tap], tap):
            corner_dot = dcn.dot_last_axis(dcn.gather_rows(table, rows).astype(jnp.float32), out_grad)
            dots.append(jnp.where(inside, corner_dot, 0.0))
        return carry, jnp.stack(dots)

    def scatter_tap(table_grad, tap):
        for rows, inside, weight in dcn.tap_corners(sample_y[tap], sample_x[tap], tap):
            updates = jnp.where(inside, weight * mask[tap], 0.0)[..., None] * out_grad
            table_grad = dcn.scatter_add_rows(table_grad, rows, updates)
        return table_grad, None

    _, corner_dots = jax.lax.scan(tap_corner_dots, (), taps)  # [9, 4, B, H, W]
    table_grad, _ = jax.lax.scan(scatter_tap, jnp.zeros(table.shape, jnp.float32), taps)
    y_grad, x_grad, mask_grad = dcn.corner_dot_grads(corner_dots, sample_y, sample_x, mask)
    return table_grad.astype(table.dtype), y_grad, x_grad, mask_grad


_sample_projected.defvjp(_sample_projected_fwd, _sample_projected_bwd)


def project_taps(inputs: jax.Array, kernel: jax.Array) -> jax.Array:
    """The per-tap projections ``inputs @ kernel[k]`` as a row table.

    Args:
      inputs: ``[B, H, W, C_in]``.
      kernel: ``[3, 3, C_in, C_out]``.

    Returns:
      ``[B*H*W*9, C_out]`` with row ``pixel * 9 + k`` = ``inputs[pixel] @ kernel[k // 3, k % 3]``.
    """
    in_channels, out_channels = kernel.shape[2:]
    taps_kernel = kernel.reshape(dcn.NUM_TAPS, in_channels, out_channels).transpose(1, 0, 2)
    projected = jnp.dot(inputs.reshape(-1, in_channels),
                        taps_kernel.reshape(in_channels, dcn.NUM_TAPS * out_channels).astype(inputs.dtype))
    return projected.reshape(-1, out_channels)


# ------------------------------------------------------------- variants


def _bilinear_rows_and_weights(offsets, mask, height, width):
    """Batched corner rows (pixel index) and weights ``[B, H, W, 9, 4]`` incl. validity and mask."""
    batch = offsets.shape[0]
    sample_y, sample_x = dcn.tap_sample_coordinates(offsets)
    y_low, x_low = jnp.floor(sample_y), jnp.floor(sample_x)
    frac_y, frac_x = sample_y - y_low, sample_x - x_low
    steps = np.asarray(dcn.CORNERS)
    corner_y = y_low[..., None] + steps[:, 0]
    corner_x = x_low[..., None] + steps[:, 1]
    weight_y = jnp.where(steps[:, 0] == 1, frac_y[..., None], 1.0 - frac_y[..., None])
    weight_x = jnp.where(steps[:, 1] == 1, frac_x[..., None], 1.0 - frac_x[..., None])
    inside = (corner_y >= 0) & (corner_y <= height - 1) & (corner_x >= 0) & (corner_x <= width - 1)
    weights = jnp.where(inside, weight_y * weight_x, 0.0) * mask[..., None]
    rows = (jnp.clip(corner_y, 0, height - 1).astype(jnp.int32) * width
            + jnp.clip(corner_x, 0, width - 1).astype(jnp.int32))
    rows = rows + (jnp.arange(batch, dtype=jnp.int32) * (height * width))[:, None, None, None, None]
    return rows, weights


def batched_sample_first(inputs, offsets, mask, kernel, bias):
    batch, height, width, in_channels = inputs.shape
    rows, weights = _bilinear_rows_and_weights(offsets, mask, height, width)
    corners = jnp.take(inputs.reshape(-1, in_channels), rows, axis=0)  # [B, H, W, 9, 4, C_in]
    columns = (corners * weights[..., None]).sum(-2)  # [B, H, W, 9, C_in]
    out = columns.reshape(batch, height, width, -1) @ kernel.reshape(dcn.NUM_TAPS * in_channels, -1)
    return out + bias


def batched_project_first(inputs, offsets, mask, kernel, bias):
    _, height, width, _ = inputs.shape
    rows, weights = _bilinear_rows_and_weights(offsets, mask, height, width)
    table_rows = rows * dcn.NUM_TAPS + jnp.arange(dcn.NUM_TAPS, dtype=jnp.int32)[:, None]
    corners = jnp.take(project_taps(inputs, kernel), table_rows, axis=0)  # [B,H,W,9,4,C_out]
    return (corners * weights[..., None]).sum((-3, -2)) + bias


def _sample_args(inputs, offsets, mask, kernel):
    sample_y, sample_x = dcn.tap_sample_coordinates(offsets)
    return (project_taps(inputs, kernel), dcn.tap_major(sample_y), dcn.tap_major(sample_x),
            dcn.tap_major(mask))


@jax.custom_vjp
def _sample_unrolled36(table, sample_y, sample_x, mask):
    out = 0.0
    for tap in range(dcn.NUM_TAPS):
        for rows, inside, weight in dcn.tap_corners(sample_y[tap], sample_x[tap], tap):
            corner_weight = jnp.where(inside, weight * mask[tap], 0.0)
            out = out + dcn.gather_rows(table, rows) * corner_weight[..., None]
    return out


_sample_unrolled36.defvjp(lambda *args: (_sample_unrolled36(*args), args), _sample_projected_bwd)


def unrolled36_custom_vjp(inputs, offsets, mask, kernel, bias):
    return _sample_unrolled36(*_sample_args(inputs, offsets, mask, kernel)) + bias


def scan_autodiff(inputs, offsets, mask, kernel, bias):
    return _sample_projected.fun(*_sample_args(inputs, offsets, mask, kernel)) + bias


VARIANTS = {
    "reference": dcn.deform_conv2d_reference,
    "batched_sample_first": batched_sample_first,
    "batched_project_first": batched_project_first,
    "unrolled36_custom_vjp": unrolled36_custom_vjp,
    "scan_autodiff": scan_autodiff,
    "scan_custom_vjp": dcn.deform_conv2d,
}


def make_inputs(size, seed=0):
    batch, height, width, in_channels, out_channels = size
    rng = np.random.default_rng(seed)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return dict(
        inputs=f32(rng.standard_normal((batch, height, width, in_channels))),
        offsets=f32(rng.uniform(-MAX_OFFSET_PX, MAX_OFFSET_PX, (batch, height, width, dcn.OFFSET_CHANNELS))),
        mask=f32(rng.uniform(0.0, 1.0, (batch, height, width, dcn.NUM_TAPS))),
        kernel=f32(rng.standard_normal((3, 3, in_channels, out_channels)) / np.sqrt(9 * in_channels)),
        bias=f32(rng.standard_normal(out_channels) * 0.1),
        cotangent=f32(rng.standard_normal((batch, height, width, out_channels))),
    )


def median_ms(fn, args, repeats):
    jax.block_until_ready(fn(*args))  # compile + warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def temp_mb_and_compile_s(jitted, args):
    """XLA's temporary buffer size (MB) and the seconds of a fresh ``lower + compile``."""
    start = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = round(time.perf_counter() - start, 2)
    analysis = compiled.memory_analysis()
    return None if analysis is None else round(analysis.temp_size_in_bytes / 2**20, 1), compile_s


def bench(size, name, repeats, with_grad, reference_out):
    data = make_inputs(size)
    variant = VARIANTS[name]
    args = (data["inputs"], data["offsets"], data["mask"], data["kernel"], data["bias"])
    forward = jax.jit(variant)
    fwd_temp_mb, fwd_compile_s = temp_mb_and_compile_s(forward, args)  # before any call
    out = forward(*args)
    row = dict(size=list(size), variant=name, fwd_ms=round(median_ms(forward, args, repeats), 2),
               fwd_bwd_ms=None, fwd_bwd_temp_mb=None,
               max_abs_err=None if reference_out is None else float(jnp.max(jnp.abs(out - reference_out))))
    row["fwd_temp_mb"], row["fwd_compile_s"] = fwd_temp_mb, fwd_compile_s
    if with_grad:
        def loss(inputs, offsets, mask, kernel, bias):
            return jnp.sum(variant(inputs, offsets, mask, kernel, bias) * data["cotangent"])
        value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3)))
        row["fwd_bwd_temp_mb"], row["fwd_bwd_compile_s"] = temp_mb_and_compile_s(value_and_grad,
                                                                                   args)
        row["fwd_bwd_ms"] = round(median_ms(value_and_grad, args, repeats), 2)
    row["loadavg_1m"] = os.getloadavg()[0]
    print(json.dumps(row), flush=True)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--no-large", action="store_true", help="skip the 5x512x640 forward")
    args = parser.parse_args()
    names = args.variants.split(",")
    for size in SIZES:
        data = make_inputs(size)
        reference_out = jax.jit(dcn.deform_conv2d_reference)(
            data["inputs"], data["offsets"], data["mask"], data["kernel"], data["bias"])
        for name in names:
            bench(size, name, args.repeats, True, reference_out)
    if not args.no_large:
        for name in names:
            if name in LARGE_VARIANTS:
                bench(LARGE_SIZE, name, max(3, args.repeats // 2), False, None)


if __name__ == "__main__":
    main()

"""Modulated deformable convolution: fast vs reference vs plain conv, gradients, Flax module."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctmvs_jax.deform_conv import (
    NUM_TAPS,
    OFFSET_CHANNELS,
    DeformConv2d,
    deform_conv2d,
    deform_conv2d_reference,
    gather_rows,
    gathered_sum,
)
from ctmvs_jax.op_forms import PLAIN_XLA

BATCH, HEIGHT, WIDTH, IN_CHANNELS, OUT_CHANNELS = 2, 6, 7, 3, 4

fast = jax.jit(deform_conv2d)
reference = jax.jit(deform_conv2d_reference)


def conv_same(inputs, kernel, bias, padding="SAME"):
    """Plain 3x3 convolution (default SAME), NHWC / HWIO, plus bias."""
    out = jax.lax.conv_general_dilated(inputs, kernel, (1, 1), padding,
                                       dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return out + bias


def random_problem(seed=0, max_offset=3.5):
    """Inputs, fractional offsets (samples up to ~3.5 px outside the image), mask, kernel, bias."""
    rng = np.random.default_rng(seed)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    inputs = f32(rng.standard_normal((BATCH, HEIGHT, WIDTH, IN_CHANNELS)))
    offsets = rng.uniform(-max_offset, max_offset, (BATCH, HEIGHT, WIDTH, OFFSET_CHANNELS))
    offsets[0, :, :, :6] = np.round(offsets[0, :, :, :6])  # some exact integer positions
    offsets[1, :, :, :4] = np.round(offsets[1, :, :, :4]) + 0.5  # and exact half pixels
    mask = f32(rng.uniform(0.0, 1.0, (BATCH, HEIGHT, WIDTH, NUM_TAPS)))
    kernel = f32(rng.standard_normal((3, 3, IN_CHANNELS, OUT_CHANNELS)))
    bias = f32(rng.standard_normal(OUT_CHANNELS))
    return inputs, f32(offsets), mask, kernel, bias


def assert_close(actual, expected, rtol=1e-5):
    """Elementwise closeness relative to the largest magnitude of ``expected``."""
    expected = np.asarray(expected)
    scale = max(float(np.max(np.abs(expected))), 1e-12)
    np.testing.assert_allclose(np.asarray(actual), expected, rtol=0, atol=rtol * scale)


def test_zero_offsets_unit_mask_is_plain_conv():
    inputs, _, _, kernel, bias = random_problem()
    offsets = jnp.zeros((BATCH, HEIGHT, WIDTH, OFFSET_CHANNELS))
    mask = jnp.ones((BATCH, HEIGHT, WIDTH, NUM_TAPS))
    expected = conv_same(inputs, kernel, bias)
    assert_close(fast(inputs, offsets, mask, kernel, bias), expected)
    assert_close(reference(inputs, offsets, mask, kernel, bias), expected)
    assert_close(fast(inputs, offsets, mask, kernel), expected - bias)  # bias is optional


@pytest.mark.parametrize("shift_y, shift_x", [(1, 0), (0, -2), (-1, 1)])
def test_integer_offsets_are_a_shifted_conv(shift_y, shift_x):
    """Offset (dy, dx) on every tap == conv of the input shifted by (-dy, -dx), zero filled.

    Output (y, x) reads input rows y - 1 + dy .. y + 1 + dy: a VALID conv over the zero-padded
    input cropped to rows [dy - 1, H + dy] (and likewise for columns).
    """
    inputs, _, mask, kernel, bias = random_problem()
    offsets = jnp.tile(jnp.array([shift_y, shift_x], jnp.float32), (BATCH, HEIGHT, WIDTH, NUM_TAPS))
    pad = 3  # > max |shift| + 1
    padded = jnp.pad(inputs, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    top, left = pad + shift_y - 1, pad + shift_x - 1
    shifted = padded[:, top:top + HEIGHT + 2, left:left + WIDTH + 2]
    ones = jnp.ones_like(mask)
    expected = conv_same(shifted, kernel, bias, padding="VALID")
    assert_close(fast(inputs, offsets, ones, kernel, bias), expected)
    assert_close(reference(inputs, offsets, ones, kernel, bias), expected)


def test_fast_matches_reference_on_random_offsets():
    for seed in range(2):
        args = random_problem(seed)
        assert_close(fast(*args), reference(*args))


def test_gradients_match_reference():
    args = random_problem(seed=3)
    cotangent = jnp.asarray(np.random.default_rng(4).standard_normal((BATCH, HEIGHT, WIDTH, OUT_CHANNELS)),
                            jnp.float32)

    def loss(fn):
        return jax.jit(jax.grad(lambda *a: jnp.sum(fn(*a) * cotangent), argnums=(0, 1, 2, 3, 4)))

    fast_grads = loss(deform_conv2d)(*args)
    reference_grads = loss(deform_conv2d_reference)(*args)
    for name, got, want in zip(("inputs", "offsets", "mask", "kernel", "bias"), fast_grads, reference_grads):
        assert got.shape == want.shape, name
        assert float(jnp.max(jnp.abs(want))) > 0, name
        assert_close(got, want, rtol=1e-5)


def test_plain_form_gradients_match_reference():
    """The ``xla`` DCN form (plain gathers, :func:`gathered_sum`'s VJP) against the reference."""
    args = random_problem(seed=5)
    cotangent = jnp.asarray(np.random.default_rng(6).standard_normal((BATCH, HEIGHT, WIDTH, OUT_CHANNELS)),
                            jnp.float32)
    plain = lambda *a: deform_conv2d(*a, forms=PLAIN_XLA)  # noqa: E731
    assert_close(jax.jit(plain)(*args), reference(*args))
    grads = [jax.jit(jax.grad(lambda *a: jnp.sum(fn(*a) * cotangent), argnums=(0, 1, 2, 3, 4)))(*args)
             for fn in (plain, deform_conv2d_reference)]
    for name, got, want in zip(("inputs", "offsets", "mask", "kernel", "bias"), *grads):
        assert float(jnp.max(jnp.abs(want))) > 0, name
        assert_close(got, want, rtol=1e-5)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_gathered_sum_vjp_is_autodiffs(dtype):
    """The chained scatter-add VJP equals autodiff of the plain sum, rows hit by several terms
    (and several pixels) included; a bfloat16 table gets its gradient in bfloat16, summed in
    float32."""
    rng = np.random.default_rng(8)
    table = jnp.asarray(rng.standard_normal((10, 5)), dtype)
    rows = jnp.asarray(rng.integers(0, 4, size=(6, 2, 3, 2)), jnp.int32)  # 4 of 10 rows, repeated
    weights = jnp.asarray(rng.uniform(-1, 1, size=(6, 2, 3, 2)), jnp.float32)
    out_grad = jnp.asarray(rng.standard_normal((2, 3, 2, 5)), jnp.float32)

    def plain(table, weights):
        return sum(gather_rows(table, rows[t]).astype(jnp.float32) * weights[t][..., None]
                   for t in range(rows.shape[0]))

    def vjp_of(fn):
        out, pullback = jax.vjp(fn, table.astype(jnp.float32), weights)
        return out, pullback(out_grad)

    out, pullback = jax.vjp(lambda t, w: gathered_sum(t, rows, w), table, weights)
    table_grad, weights_grad = pullback(out_grad)
    want_out, (want_table_grad, want_weights_grad) = vjp_of(plain)
    assert table_grad.dtype == dtype
    tolerance = 1e-6 if dtype == jnp.float32 else 1e-2
    np.testing.assert_allclose(np.asarray(out), np.asarray(want_out), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(table_grad, np.float32), np.asarray(want_table_grad),
                               rtol=tolerance, atol=tolerance)
    assert float(jnp.abs(want_table_grad[4:]).max()) == 0  # rows never gathered get nothing
    np.testing.assert_allclose(np.asarray(weights_grad), np.asarray(want_weights_grad),
                               rtol=tolerance, atol=tolerance)


def single_channel_problem(offset_yx, output_pixel):
    """3x3 image with values 1..9, only the centre tap active; offset set at one output pixel."""
    image = jnp.arange(1.0, 10.0).reshape(1, 3, 3, 1)
    kernel = jnp.zeros((3, 3, 1, 1)).at[1, 1, 0, 0].set(1.0)
    centre_tap = 4
    offsets = jnp.zeros((1, 3, 3, OFFSET_CHANNELS))
    offsets = offsets.at[0, output_pixel[0], output_pixel[1], 2 * centre_tap:2 * centre_tap + 2].set(offset_yx)
    mask = jnp.full((1, 3, 3, NUM_TAPS), 0.8)
    return image, offsets, mask, kernel


@pytest.mark.parametrize("offset_yx, output_pixel, expected_sample", [
    # (1.5, 1.5): the 4 corners 5, 6, 8, 9 with weight 1/4 each.
    ((0.5, 0.5), (1, 1), (5 + 6 + 8 + 9) / 4),
    # (0.25, -0.5): corners at column -1 are outside and contribute 0.
    ((0.25, -0.5), (0, 0), 0.75 * 0.5 * 1 + 0.25 * 0.5 * 4),
    # (2.5, 1.0): row 3 is outside; x is integer, so only (2, 1) = 8 with weight 1/2.
    ((0.5, 0.0), (2, 1), 0.5 * 8),
    # (-1.0, 0.0) and beyond: all corners outside.
    ((-1.0, -1.0), (0, 1), 0.0),
])
def test_hand_computed_bilinear_sample(offset_yx, output_pixel, expected_sample):
    image, offsets, mask, kernel = single_channel_problem(offset_yx, output_pixel)
    for fn in (fast, reference):
        out = fn(image, offsets, mask, kernel)
        assert out[0, output_pixel[0], output_pixel[1], 0] == pytest.approx(0.8 * expected_sample, abs=1e-6)
        # The other pixels still sample their own centre (zero offset).
        untouched = np.ones((3, 3), bool)
        untouched[output_pixel] = False
        np.testing.assert_allclose(np.asarray(out[0, ..., 0])[untouched],
                                   0.8 * np.asarray(image[0, ..., 0])[untouched], atol=1e-6)


def test_offset_gradient_at_the_border_is_torchvisions():
    """At sample row -1 exactly (tap ky=0 of row 0, zero offset) the dy gradient is the
    right-sided derivative: only the row-0 corner counts (torchvision's convention)."""
    image = jnp.arange(1.0, 10.0).reshape(1, 3, 3, 1)
    kernel = jnp.zeros((3, 3, 1, 1)).at[0, 1, 0, 0].set(1.0)  # tap k=1: (ky, kx) = (0, 1)
    offsets = jnp.zeros((1, 3, 3, OFFSET_CHANNELS))
    mask = jnp.ones((1, 3, 3, NUM_TAPS))

    def value_at_origin(fn, offsets):
        return fn(image, offsets, mask, kernel)[0, 0, 0, 0]

    for fn in (deform_conv2d, deform_conv2d_reference):
        grad = jax.jit(jax.grad(lambda o, fn=fn: value_at_origin(fn, o)))(offsets)
        # Sample (-1 + dy, 0): value = dy * image[0, 0] for small dy > 0, 0 for dy < 0.
        assert grad[0, 0, 0, 2] == pytest.approx(float(image[0, 0, 0, 0]))
        assert grad[0, 0, 0, 3] == pytest.approx(0.0)  # dx: the row-0 corners are weighted 0


def test_module_init_shapes_and_zero_offset_behaviour():
    inputs, _, _, _, _ = random_problem()
    module = DeformConv2d(features=OUT_CHANNELS)
    params = jax.jit(module.init)(jax.random.PRNGKey(0), inputs)["params"]
    assert set(params) == {"conv_offset_mask", "kernel", "bias"}
    assert params["kernel"].shape == (3, 3, IN_CHANNELS, OUT_CHANNELS)
    assert params["bias"].shape == (OUT_CHANNELS,)
    assert params["conv_offset_mask"]["kernel"].shape == (3, 3, IN_CHANNELS, 3 * NUM_TAPS)
    assert params["conv_offset_mask"]["bias"].shape == (3 * NUM_TAPS,)
    assert not np.any(params["conv_offset_mask"]["kernel"]) and not np.any(params["conv_offset_mask"]["bias"])
    assert np.any(params["kernel"])

    params = dict(params, bias=jnp.linspace(-1.0, 1.0, OUT_CHANNELS))
    out = jax.jit(module.apply)({"params": params}, inputs)
    assert out.shape == (BATCH, HEIGHT, WIDTH, OUT_CHANNELS) and out.dtype == jnp.float32
    # Zero offsets, mask = sigmoid(0) = 1/2.
    expected = 0.5 * conv_same(inputs, params["kernel"], 0.0) + params["bias"]
    assert_close(out, expected)


def test_module_bfloat16_is_close_to_float32():
    inputs, _, _, _, _ = random_problem()
    module32 = DeformConv2d(OUT_CHANNELS)
    apply32 = jax.jit(module32.apply)
    params = jax.jit(module32.init)(jax.random.PRNGKey(0), inputs)["params"]
    rng = np.random.default_rng(5)
    offset_kernel = rng.standard_normal(params["conv_offset_mask"]["kernel"].shape) * 0.3
    params = dict(params, conv_offset_mask={"kernel": jnp.asarray(offset_kernel, jnp.float32),
                                            "bias": jnp.full((3 * NUM_TAPS,), 0.1)})
    out32 = apply32({"params": params}, inputs)
    module16 = DeformConv2d(OUT_CHANNELS, dtype=jnp.bfloat16)
    out16 = jax.jit(module16.apply)({"params": params}, inputs)
    assert out16.dtype == jnp.bfloat16
    assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(jax.eval_shape(module16.init, jax.random.PRNGKey(0), inputs)))
    assert_close(out16.astype(jnp.float32), out32, rtol=3e-2)
    # Offsets really moved the samples (the comparison is not just a plain conv).
    zero_offsets = dict(params, conv_offset_mask=jax.tree.map(jnp.zeros_like, params["conv_offset_mask"]))
    plain = apply32({"params": zero_offsets}, inputs)
    assert float(jnp.max(jnp.abs(plain - out32))) > 0.3

    grads = jax.jit(jax.grad(lambda p: jnp.sum(module16.apply({"params": p}, inputs).astype(jnp.float32))))(params)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))


def _equation_count(jaxpr) -> int:
    """Equations of a jaxpr, counting those of its sub-jaxprs (scan bodies, custom VJPs, ...)."""
    count = 0
    for eqn in jaxpr.eqns:
        count += 1
        for param in eqn.params.values():
            inner = getattr(param, "jaxpr", param)
            inner = getattr(inner, "jaxpr", inner)
            if hasattr(inner, "eqns"):
                count += _equation_count(inner)
    return count


def test_the_traced_backward_stays_small():
    """Compile time guard: the loops index each kernel row's taps statically (a traced tap index
    added ~50 bounds-arithmetic equations per corner), the corner sums take their columns with
    one split, and a tap's 4 corners share its floors, fractions and clamped indices. With 32
    output channels the value-and-gradient jaxpr had 5,594 equations, then 2,693, now 1,676
    (forward 674, now 329; jax 0.10); the bounds leave room for other jax versions."""
    in_channels, out_channels = 32, 32
    args = (jnp.ones((1, 8, 8, in_channels)), jnp.zeros((1, 8, 8, OFFSET_CHANNELS)),
            jnp.ones((1, 8, 8, NUM_TAPS)), jnp.ones((3, 3, in_channels, out_channels)))
    loss = lambda *a: jnp.sum(deform_conv2d(*a))  # noqa: E731
    forward = _equation_count(jax.make_jaxpr(loss)(*args).jaxpr)
    backward = _equation_count(jax.make_jaxpr(jax.grad(loss, argnums=(0, 1, 2, 3)))(*args).jaxpr)
    assert forward < 450, forward
    assert backward < 2200, backward

"""Layers: the sub-pixel transposed convolution and PyTorch-exact BatchNorm."""

import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import run_on_two_devices
from ctmvs_jax.conv_ops import conv
from ctmvs_jax.layers import BatchNorm, conv3d_depth_folded, conv_nd, conv_transpose_subpixel
from ctmvs_jax.op_forms import OpForms

UNSCHEDULED = OpForms(schedule="xla")  # depth-folded 3D convs, plain autodiff


def _conv_transpose_reference(x, kernel, stride, padding, output_padding):
    """PyTorch's ConvTranspose as a conv over the zero-dilated input with the flipped kernel."""
    ndim = x.ndim - 2
    k = kernel.shape[0]
    flipped = jnp.flip(kernel, axis=tuple(range(ndim)))
    spatial = "DHW"[-ndim:]
    return jax.lax.conv_general_dilated(
        x, flipped, window_strides=(1,) * ndim,
        padding=[(k - 1 - padding, k - 1 - padding + output_padding)] * ndim,
        lhs_dilation=(stride,) * ndim,
        dimension_numbers=("N" + spatial + "C", spatial + "IO", "N" + spatial + "C"))


@pytest.mark.parametrize("shape,kernel_size,padding,output_padding", [
    ((2, 5, 7, 6), 4, 1, 0),        # DFGA Deconv2d k4 s2 p1
    ((1, 4, 3, 5, 4), 3, 1, 1),     # U-Net Deconv3d k3 s2 p1 op1
])
@pytest.mark.parametrize("combine_phases", [False, True])
def test_subpixel_transposed_conv_is_exact(shape, kernel_size, padding, output_padding, combine_phases):
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    ndim = len(shape) - 2
    kernel = jnp.asarray(rng.normal(size=(kernel_size,) * ndim + (shape[-1], 3)), jnp.float32)
    ours_fn = lambda x, k, s, p, op: conv_transpose_subpixel(x, k, s, p, op, combine_phases)
    ours = ours_fn(x, kernel, 2, padding, output_padding)
    ref = _conv_transpose_reference(x, kernel, 2, padding, output_padding)
    assert ours.shape == ref.shape == (shape[0],) + tuple(2 * s for s in shape[1:-1]) + (3,)
    np.testing.assert_allclose(ours, ref, atol=1e-4)
    cotangent = jnp.asarray(rng.normal(size=ref.shape), jnp.float32)
    loss = lambda fn: lambda x, k: jnp.sum(fn(x, k, 2, padding, output_padding) * cotangent)
    ours_grads = jax.grad(loss(ours_fn), argnums=(0, 1))(x, kernel)
    ref_grads = jax.grad(loss(_conv_transpose_reference), argnums=(0, 1))(x, kernel)
    for a, b in zip(ours_grads, ref_grads):
        np.testing.assert_allclose(a, b, atol=1e-3, rtol=1e-5)


@pytest.mark.parametrize("kernel_size,stride,padding,channels,output_fold", [
    (3, 1, 1, (5, 4), False), (3, 2, 1, (5, 4), False), (1, 1, 0, (5, 4), False),
    (2, 1, 0, (5, 4), True), (3, 1, 1, (12, 4), True), (2, 1, 0, (12, 4), True),
    (3, 2, 1, (12, 4), False)])
def test_depth_folded_conv3d_equals_plain_conv(kernel_size, stride, padding, channels,
                                               output_fold):
    """Both folds (input channels; output channels where C_out < C, the U-Nets' first layers)."""
    rng = np.random.default_rng(1)
    in_channels, out_channels = channels
    x = jnp.asarray(rng.normal(size=(2, 6, 8, 10, in_channels)), jnp.float32)
    kernel = jnp.asarray(rng.normal(size=(kernel_size,) * 3 + channels), jnp.float32)
    args = ((stride,) * 3, [(padding, padding + (kernel_size == 2))] * 3)
    unscheduled = lambda x, k: conv(x, k, *args, forms=UNSCHEDULED)  # plain autodiff of the fold
    # The output fold's 2D conv has k_d * C_out output channels, the input fold's C_out.
    widths = {eqn.outvars[0].aval.shape[-1] for eqn in jax.make_jaxpr(unscheduled)(x, kernel).eqns
              if eqn.primitive.name == "conv_general_dilated"}
    assert widths == ({kernel_size * out_channels} if output_fold else {out_channels}), widths
    ours = conv3d_depth_folded(x, kernel, *args)
    ref = conv_nd(x, kernel, *args)
    assert ours.shape == ref.shape
    np.testing.assert_allclose(ours, ref, atol=1e-4)
    cotangent = jnp.asarray(rng.normal(size=ref.shape), jnp.float32)
    grad = lambda fn: jax.grad(lambda x, k: jnp.sum(fn(x, k) * cotangent), argnums=(0, 1))(x, kernel)
    ref_grads = grad(lambda x, k: conv_nd(x, k, *args))
    # The scheduled VJP (it differentiates the input fold) and autodiff of the chosen fold.
    for fn in (lambda x, k: conv3d_depth_folded(x, k, *args), unscheduled):
        for a, b in zip(grad(fn), ref_grads):
            np.testing.assert_allclose(a, b, atol=1e-3, rtol=1e-5)


def _lax_conv(x, kernel, strides, padding):
    return jax.lax.conv_general_dilated(x, kernel, strides, padding,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


@pytest.mark.parametrize("shape,kernel_size,out_channels,stride,padding", [
    ((3, 9, 11, 8), 3, 27, 1, (1, 1)),    # DCN offset conv: window loop (C_in <= 2 C_out)
    ((2, 8, 10, 40), 3, 8, 1, (1, 1)),    # shifted output gradient, one tap at a time
    ((2, 8, 10, 96), 3, 8, 1, (1, 1)),    # shifted output gradients concatenated: one product
    ((1, 6, 7, 48), 2, 8, 1, (1, 0)),     # a DFGA sub-pixel phase (asymmetric padding)
    ((3, 10, 12, 6), 5, 16, 2, (2, 2)),   # FeatureNet's stride-2 5x5
    ((2, 8, 12, 12), 4, 6, 4, (0, 0)),    # AMT patch embedding (stride = kernel)
    ((2, 9, 11, 5), 1, 7, 1, (0, 0)),     # 1x1
])
def test_conv_nd_dot_kernel_gradient_equals_autodiff(shape, kernel_size, out_channels, stride,
                                                     padding):
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    kernel = jnp.asarray(rng.normal(size=(kernel_size, kernel_size, shape[-1], out_channels)),
                         jnp.float32)
    strides, pads = (stride, stride), [padding, padding]
    ours = conv_nd(x, kernel, strides, pads, weight_grad="dot")
    ref = _lax_conv(x, kernel, strides, pads)
    np.testing.assert_array_equal(ours, ref)  # same forward op
    cotangent = jnp.asarray(rng.normal(size=ref.shape), jnp.float32)
    ours_grads = jax.grad(lambda x, k: jnp.sum(conv_nd(x, k, strides, pads) * cotangent),
                          argnums=(0, 1))(x, kernel)
    ref_grads = jax.grad(lambda x, k: jnp.sum(_lax_conv(x, k, strides, pads) * cotangent),
                         argnums=(0, 1))(x, kernel)
    np.testing.assert_array_equal(ours_grads[0], ref_grads[0])  # input gradient: XLA's own
    scale = float(jnp.max(jnp.abs(ref_grads[1])))
    np.testing.assert_allclose(ours_grads[1], ref_grads[1], atol=1e-5 * scale, rtol=1e-5)
    with pytest.raises(ValueError, match="weight_grad"):
        conv_nd(x, kernel, strides, pads, weight_grad="fast")


def test_subpixel_rejects_unsupported_geometry():
    with pytest.raises(ValueError, match="output size"):
        conv_transpose_subpixel(jnp.zeros((1, 4, 4, 1)), jnp.zeros((3, 3, 1, 1)), 2, 1, 0)


def _bn_apply(variables, x, train, groups=1):
    return BatchNorm().apply(variables, x, train, groups, mutable=["batch_stats"] if train else False)


def _bn_variables(channels, rng):
    return {"params": {"scale": jnp.asarray(rng.uniform(0.5, 1.5, channels), jnp.float32),
                       "bias": jnp.asarray(rng.normal(size=channels), jnp.float32)},
            "batch_stats": {"mean": jnp.asarray(rng.normal(size=channels), jnp.float32),
                            "var": jnp.asarray(rng.uniform(0.5, 2, channels), jnp.float32)}}


def test_batchnorm_train_matches_pytorch_formula():
    rng = np.random.default_rng(1)
    x = rng.normal(2.0, 3.0, size=(2, 5, 6, 4)).astype(np.float32)
    variables = _bn_variables(4, rng)
    out, state = _bn_apply(variables, x, True)
    flat = x.reshape(-1, 4).astype(np.float64)
    mean, var = flat.mean(0), flat.var(0)
    expected = (x - mean) / np.sqrt(var + 1e-5) * variables["params"]["scale"] + variables["params"]["bias"]
    np.testing.assert_allclose(out, expected, atol=1e-5)
    n = flat.shape[0]
    np.testing.assert_allclose(state["batch_stats"]["mean"],
                               0.9 * np.asarray(variables["batch_stats"]["mean"]) + 0.1 * mean, rtol=1e-5)
    np.testing.assert_allclose(state["batch_stats"]["var"],
                               0.9 * np.asarray(variables["batch_stats"]["var"]) + 0.1 * var * n / (n - 1),
                               rtol=1e-5)


def test_batchnorm_groups_equal_sequential_calls():
    rng = np.random.default_rng(2)
    chunks = [rng.normal(i, 1 + i, size=(1, 4, 5, 3)).astype(np.float32) for i in range(3)]
    variables = _bn_variables(3, rng)
    grouped_out, grouped_state = _bn_apply(variables, np.concatenate(chunks), True, groups=3)
    stats = variables["batch_stats"]
    outs = []
    for chunk in chunks:
        out, state = _bn_apply({"params": variables["params"], "batch_stats": stats}, chunk, True)
        outs.append(out)
        stats = state["batch_stats"]
    np.testing.assert_allclose(grouped_out, np.concatenate(outs), atol=1e-5)
    for key in ("mean", "var"):
        np.testing.assert_allclose(grouped_state["batch_stats"][key], stats[key], rtol=1e-5)


def test_batchnorm_eval_uses_running_statistics():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(2, 3, 3, 2)).astype(np.float32)
    variables = _bn_variables(2, rng)
    out = _bn_apply(variables, x, False)
    bs, p = variables["batch_stats"], variables["params"]
    expected = (x - bs["mean"]) / np.sqrt(np.asarray(bs["var"]) + 1e-5) * p["scale"] + p["bias"]
    np.testing.assert_allclose(out, expected, atol=1e-5)


SYNC_BN_SCRIPT = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax, jax.numpy as jnp, numpy as np
    from ctmvs_jax.layers import BatchNorm
    assert jax.local_device_count() == 2
    rng = np.random.default_rng(0)
    x = rng.normal(1.0, 2.0, size=(4, 3, 5, 3)).astype(np.float32)
    variables = {"params": {"scale": jnp.ones(3) * 1.5, "bias": jnp.zeros(3) + 0.1},
                 "batch_stats": {"mean": jnp.zeros(3), "var": jnp.ones(3)}}
    def run(axis_name, v, x):
        return BatchNorm(axis_name=axis_name).apply(v, x, True, mutable=["batch_stats"])
    single_out, single_state = run(None, variables, x)
    replicated = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), variables)
    pm_out, pm_state = jax.pmap(lambda v, x: run("batch", v, x), axis_name="batch")(
        replicated, x.reshape(2, 2, 3, 5, 3))
    np.testing.assert_allclose(np.asarray(pm_out).reshape(x.shape), single_out, atol=1e-5)
    for key in ("mean", "var"):
        np.testing.assert_allclose(pm_state["batch_stats"][key][0], single_state["batch_stats"][key], rtol=1e-5)
        np.testing.assert_allclose(pm_state["batch_stats"][key][1], single_state["batch_stats"][key], rtol=1e-5)
    print("SYNC_BN_OK")
""")


def test_synchronised_batchnorm_on_two_devices_equals_one_device():
    result = run_on_two_devices(SYNC_BN_SCRIPT, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "SYNC_BN_OK" in result.stdout

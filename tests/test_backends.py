"""Op forms (``CTMVSNetConfig.ops``): the spec, and the CPU-tuned forms against the plain XLA ops
on CPU for every layer that has two: values, input and parameter gradients, BatchNorm
statistics. One whole train step of a small model in both forms: ``test_train_step_variants.py``.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_trees_close, random_like
from ctmvs_jax.config import CTMVSNetConfig
from ctmvs_jax.deform_conv import DeformConv2d
from ctmvs_jax.layers import Conv, ConvBnReLU, DeconvBnReLU
from ctmvs_jax.op_forms import CPU_TUNED, PLAIN_XLA, resolve_ops

# Hand-written kernel gradients without the schedule ordering (custom VJP, no add_dependency).
TUNED_UNSCHEDULED = dataclasses.replace(CPU_TUNED, schedule="xla")


def test_resolve_ops_spec():
    assert resolve_ops("auto", backend="cpu") == CPU_TUNED
    # On GPUs the row-gather DCN (XLA:GPU's memory for the 512x640 train step: op_forms' docstring)
    assert resolve_ops("auto", backend="gpu") == dataclasses.replace(PLAIN_XLA, dcn="cpu_tuned")
    assert resolve_ops("auto,dcn=xla", backend="gpu") == PLAIN_XLA
    assert resolve_ops("xla,dcn=auto", backend="gpu").dcn == "cpu_tuned"
    assert resolve_ops(None, backend="tpu") == PLAIN_XLA
    assert resolve_ops("xla,dcn=cpu_tuned") == dataclasses.replace(PLAIN_XLA, dcn="cpu_tuned")
    assert resolve_ops("cpu_tuned, conv3d=auto", backend="gpu").conv3d == "xla"
    assert resolve_ops("auto") == resolve_ops("auto", backend=jax.default_backend())
    for forms in (CPU_TUNED, PLAIN_XLA, resolve_ops("auto", backend="gpu"), TUNED_UNSCHEDULED):
        assert resolve_ops(forms.spec()) == forms
    assert resolve_ops("auto", backend="gpu").spec() == "xla,dcn=cpu_tuned"
    for bad in ("fast", "xla,conv=xla", "xla,dcn=slow"):
        with pytest.raises(ValueError, match="CTMVSNetConfig.ops"):
            resolve_ops(bad)
    with pytest.raises(ValueError, match="CTMVSNetConfig.ops"):
        CTMVSNetConfig(ops="gpu")
    assert CTMVSNetConfig(ops="xla,transpose=cpu_tuned").ops == "xla,transpose=cpu_tuned"


def _run(module, variables, x, cotangent, train):
    """``(out, batch_stats, input grad, param grads)`` of ``sum(out * cotangent)``."""

    def loss(params, x):
        args = (x, train) if train is not None else (x,)
        out, updates = module.apply({**variables, "params": params}, *args,
                                    mutable=["batch_stats"])
        return jnp.sum(out * cotangent), (out, updates.get("batch_stats", {}))

    (_, (out, stats)), (p_grad, x_grad) = jax.jit(
        jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))(variables["params"], x)
    return out, stats, x_grad, p_grad


LAYERS = {
    # 3D convs (conv3d family): depth-folded vs lax.conv_general_dilated 3D.
    "conv3d_s1": (lambda ops: ConvBnReLU(8, 3, 1, ndim=3, ops=ops), (1, 8, 8, 8, 4), True),
    "conv3d_s2": (lambda ops: ConvBnReLU(8, 3, 2, ndim=3, ops=ops), (1, 8, 8, 8, 4), True),
    "conv3d_1x1x1": (lambda ops: ConvBnReLU(1, 1, 1, 0, ndim=3, ops=ops), (2, 4, 4, 4, 6), True),
    "conv3d_bias": (lambda ops: Conv(1, (3, 3, 3), ops=ops), (1, 8, 4, 4, 8), None),
    # 2D kernel gradients (kernel_grad / schedule): every branch of conv2d_kernel_grad.
    "conv2d_k5_s2": (lambda ops: ConvBnReLU(8, 5, 2, ndim=2, ops=ops), (2, 16, 16, 4), True),
    "conv2d_shift_out_grad": (lambda ops: ConvBnReLU(8, 3, ndim=2, ops=ops), (2, 8, 8, 32), True),
    "conv2d_one_product": (lambda ops: ConvBnReLU(2, 3, ndim=2, ops=ops), (2, 8, 8, 32), True),
    "conv2d_patch": (lambda ops: Conv(8, (2, 2), strides=2, padding=((0, 0),) * 2, ops=ops),
                     (2, 8, 8, 4), None),
    "conv2d_1x1": (lambda ops: Conv(6, (1, 1), ops=ops), (2, 8, 8, 4), None),
    # Transposed convs (transpose): sub-pixel phases vs lax's dilated form.
    "deconv3d": (lambda ops: DeconvBnReLU(4, 3, 2, 1, 1, ndim=3, ops=ops), (1, 4, 4, 4, 8), True),
    "deconv2d_dfga": (lambda ops: DeconvBnReLU(16, 4, 2, 1, 0, ndim=2, ops=ops), (1, 4, 6, 24),
                      True),
}


@pytest.mark.parametrize("name", sorted(LAYERS))
def test_layer_forms_agree(name):
    make, shape, train = LAYERS[name]
    x = jnp.asarray(np.random.default_rng(1).normal(size=shape), jnp.float32)
    args = (x, train) if train is not None else (x,)
    variables = make(CPU_TUNED).init(jax.random.PRNGKey(0), *args)
    variables = {**variables, "params": random_like(variables["params"], 2)}
    cotangent = None
    results = {}
    for forms in (CPU_TUNED, TUNED_UNSCHEDULED, PLAIN_XLA):
        module = make(forms)
        if cotangent is None:
            out_shape = jax.eval_shape(lambda: module.apply(variables, *args,
                                                            mutable=["batch_stats"])[0])
            cotangent = jnp.asarray(np.random.default_rng(3).normal(size=out_shape.shape),
                                    jnp.float32)
        results[forms] = _run(module, variables, x, cotangent, train)
    reference = results[PLAIN_XLA]
    assert float(jnp.abs(reference[2]).max()) > 0  # the input gradient is not trivially zero
    for forms in (CPU_TUNED, TUNED_UNSCHEDULED):
        for what, got, want in zip(("output", "batch_stats", "input grad", "param grads"),
                                   results[forms], reference):
            assert_trees_close(got, want, f"{name} {forms}: {what}")


def test_deform_conv_forms_agree():
    """Row-gather DCN (custom VJP) vs plain gathers + autodiff, offsets of several pixels
    (corners outside the image included)."""
    x = jnp.asarray(np.random.default_rng(4).normal(size=(2, 8, 8, 8)), jnp.float32)
    variables = DeformConv2d(4, ops=CPU_TUNED).init(jax.random.PRNGKey(0), x)
    params = random_like(variables["params"], 5)
    params["conv_offset_mask"] = random_like(params["conv_offset_mask"], 6, scale=1.0)
    variables = {"params": params}
    cotangent = jnp.asarray(np.random.default_rng(7).normal(size=(2, 8, 8, 4)), jnp.float32)
    tuned = _run(DeformConv2d(4, ops=CPU_TUNED), variables, x, cotangent, None)
    plain = _run(DeformConv2d(4, ops=PLAIN_XLA), variables, x, cotangent, None)
    assert float(jnp.abs(plain[0]).max()) > 0
    for what, got, want in zip(("output", "batch_stats", "input grad", "param grads"), tuned, plain):
        assert_trees_close(got, want, f"dcn: {what}")


def test_warp_forms_agree():
    """The warped squared difference one depth plane at a time (``warp=cpu_tuned``, inference)
    vs the whole volume: values and the gradients of both feature maps, on a rig whose
    hypotheses project partly outside the source image (zero-padded corners)."""
    from ctmvs_jax import cost_volume
    from ctmvs_jax.geometry import compose_projection

    rng = np.random.default_rng(9)
    batch, depth, height, width, channels = 2, 5, 6, 10, 3
    ref, src = (jnp.asarray(rng.normal(size=(batch, height, width, channels)), jnp.float32)
                for _ in range(2))
    extrinsic = np.eye(4, dtype=np.float32)
    intrinsic = np.array([[8.0, 0, 5, 0], [0, 8.0, 3, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)
    moved = extrinsic.copy()
    moved[:3, :3] = [[np.cos(0.3), 0, np.sin(0.3)], [0, 1, 0], [-np.sin(0.3), 0, np.cos(0.3)]]
    moved[:3, 3] = [-4.0, 0.5, 0.0]
    cameras = np.stack([np.stack([extrinsic, intrinsic]), np.stack([moved, intrinsic])])
    ref_proj, src_proj = (jnp.broadcast_to(compose_projection(jnp.asarray(c[None]))[0],
                                           (batch, 4, 4)) for c in cameras)
    hypotheses = jnp.asarray(rng.uniform(0.5, 30.0, size=(batch, depth, height, width)),
                             jnp.float32)
    cotangent = jnp.asarray(rng.normal(size=(batch, depth, height, width, channels)), jnp.float32)

    def loss(ref, src, by_plane):
        out = cost_volume.warped_squared_difference(ref, src, src_proj, ref_proj, hypotheses,
                                                    by_plane)
        return jnp.sum(out * cotangent), out

    def run(by_plane):
        grad = jax.value_and_grad(lambda r, s: loss(r, s, by_plane), argnums=(0, 1),
                                  has_aux=True)
        return jax.jit(grad)(ref, src)

    assert "scan" in str(jax.make_jaxpr(lambda r, s: loss(r, s, True))(ref, src))
    (_, by_plane_out), by_plane_grads = run(True)
    (_, volume_out), volume_grads = run(False)
    assert float(jnp.abs(volume_grads[1]).max()) > 0  # some hypotheses land inside the image
    assert_trees_close(by_plane_out, volume_out, "warp: values")
    assert_trees_close(by_plane_grads, volume_grads, "warp: feature gradients")

"""The official state_dict <-> Flax names and layouts (pure mapping; weights files are test_weights.py)."""

import jax
import numpy as np
import pytest
from flax.traverse_util import flatten_dict

from ctmvs_jax import convert
from ctmvs_jax.config import CTMVSNetConfig
from ctmvs_jax.model import CTMVSNet


@pytest.fixture(scope="module")
def variables():
    model = CTMVSNet(CTMVSNetConfig())
    images = np.zeros((1, 2, 3, 32, 32), np.float32)
    proj = {f"stage{s}": np.tile(np.eye(4, dtype=np.float32), (1, 2, 2, 1, 1)) for s in (1, 2, 3)}
    shapes = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), images, proj,
                                               np.linspace(400, 900, 192, dtype=np.float32)[None]))
    rng = np.random.default_rng(0)
    return jax.tree_util.tree_map(lambda s: rng.normal(size=s.shape).astype(np.float32), shapes)


def test_official_names_and_layouts(variables):
    state_dict = convert.flax_to_torch(variables)
    assert len(state_dict) == 495  # as the official state_dict, without num_batches_tracked
    shapes = {k: v.shape for k, v in state_dict.items()}
    assert shapes["feature.conv0.0.conv.weight"] == (8, 3, 3, 3)
    assert shapes["feature.out1.1.conv_offset_mask.weight"] == (27, 32, 3, 3)
    assert shapes["AMT.AMT2.PatchEmbed.proj.weight"] == (32, 16, 2, 2)
    assert shapes["AMT.AMT1.layers.0.linear1.weight"] == (64, 32)
    assert shapes["DepthNet.dfga.upsample1.conv.weight"] == (1536, 512, 4, 4)  # [in, out, k, k]
    assert shapes["cost_regularization.0.conv7.conv.weight"] == (64, 32, 3, 3, 3)
    assert shapes["cost_regularization.0.conv0_12.conv.weight"] == (8, 34, 3, 3, 3)  # dead branch
    assert shapes["DepthNet.weight_net.2.w_net.0.conv.weight"] == (1, 8, 1, 1, 1)
    assert "DepthNet.dfga.conv0_1.1.bn.running_var" in shapes
    assert "AMT.dim_reduction_1.weight" in shapes and "AMT.smooth_2.weight" in shapes
    total = sum(int(np.prod(v.shape)) for k, v in state_dict.items() if "running" not in k)
    assert total == 14_781_762  # the official parameter count


def test_round_trip_is_exact(variables):
    state_dict = convert.flax_to_torch(variables)
    mapped = convert.map_state_dict(state_dict, variables)
    assert not mapped.unknown
    flat = flatten_dict({k: variables[k] for k in ("params", "batch_stats")})
    assert mapped.variables.keys() == flat.keys()
    for path, value in mapped.variables.items():
        np.testing.assert_array_equal(value, flat[path])
        assert mapped.official_shapes[path] == state_dict[convert.flax_path_to_official(path)].shape


def test_mapping_reports_unknown_keys_and_ignores_buffers(variables):
    """The mapping only renames and transposes: unknown keys are reported, missing ones simply
    absent (the fit check, ctmvs_jax.weights.check_fit, judges both; test_weights.py)."""
    state_dict = convert.flax_to_torch(variables)
    state_dict["feature.bogus.weight"] = np.zeros(3)
    del state_dict["AMT.smooth_1.weight"]
    state_dict["feature.conv0.0.bn.num_batches_tracked"] = np.array(3)
    state_dict["AMT.AMT1.pos_encoding.pe"] = np.zeros((1, 4))
    mapped = convert.map_state_dict(state_dict, variables)
    assert mapped.unknown == ("feature.bogus.weight",)
    assert ("params", "AMT", "smooth_1", "kernel") not in mapped.variables
    assert len(mapped.variables) == len(state_dict) - 3


# ---------------------------------------------------------------------------------------------
# Each layer kind against a plain channels-first reference: a layout mistake made the same way
# in both directions passes the round trips above, but not these.
# ---------------------------------------------------------------------------------------------

def _conv_reference(x, weight, pad):
    """PyTorch ``Conv{2,3}d`` (cross-correlation, stride 1): x ``[N, C, *S]``, weight
    ``[O, C, *k]`` -> ``[N, O, *S']``, one kernel offset at a time."""
    spatial = x.ndim - 2
    padded = np.pad(x, [(0, 0), (0, 0)] + [(pad, pad)] * spatial)
    out_shape = [s + 2 * pad - k + 1 for s, k in zip(x.shape[2:], weight.shape[2:])]
    out = np.zeros((x.shape[0], weight.shape[0], *out_shape))
    for offset in np.ndindex(*weight.shape[2:]):
        window = padded[(slice(None), slice(None)) + tuple(
            slice(o, o + n) for o, n in zip(offset, out_shape))]
        out += np.einsum("nc...,oc->no...", window, weight[(slice(None), slice(None)) + offset])
    return out


def _conv_transpose_reference(x, weight, stride, pad, output_padding):
    """PyTorch ``ConvTranspose{2,3}d``: x ``[N, C, *S]``, weight ``[C, O, *k]``; input pixel
    ``p`` adds ``x[p] * weight[:, :, q]`` at output ``p * stride - pad + q``."""
    size = [(s - 1) * stride - 2 * pad + k + output_padding
            for s, k in zip(x.shape[2:], weight.shape[2:])]
    full = np.zeros((x.shape[0], weight.shape[1], *[n + 2 * pad for n in size]))
    for pos in np.ndindex(*x.shape[2:]):
        for offset in np.ndindex(*weight.shape[2:]):
            at = tuple(p * stride + q for p, q in zip(pos, offset))
            if all(a < n for a, n in zip(at, full.shape[2:])):
                full[(slice(None), slice(None)) + at] += np.einsum(
                    "nc,co->no", x[(slice(None), slice(None)) + pos],
                    weight[(slice(None), slice(None)) + offset])
    return full[(slice(None), slice(None)) + tuple(slice(pad, pad + n) for n in size)]


LAYER_KEYS = {  # kind -> an official key of that kind, its torch shape, its Flax module path
    "conv2d": ("feature.conv0.0.conv.weight", (3, 2, 3, 3), ("feature", "conv0_0", "conv")),
    "conv3d": ("cost_regularization.0.conv1.conv.weight", (3, 2, 3, 3, 3),
               ("cost_regularization_0", "conv1", "conv")),
    "deconv2d": ("DepthNet.dfga.upsample1.conv.weight", (2, 3, 4, 4),  # [in, out, k, k]
                 ("DepthNet", "dfga", "upsample1", "conv")),
    "deconv3d": ("cost_regularization.0.conv7.conv.weight", (2, 3, 3, 3, 3),
                 ("cost_regularization_0", "conv7", "conv")),
    "dcn": ("feature.out1.1.weight", (3, 2, 3, 3), ("feature", "out1_1")),
    "dcn_offsets": ("feature.out1.1.conv_offset_mask.weight", (27, 2, 3, 3),
                    ("feature", "out1_1", "conv_offset_mask")),
    "linear": ("AMT.AMT1.layers.0.linear1.weight", (3, 2),  # [out, in]
               ("AMT", "AMT1", "layers_0", "linear1")),
}


@pytest.fixture(scope="module")
def torch_layers():
    """Random torch-layout weights (no symmetry) and what the converter makes of them:
    ``(state_dict, {official key: Flax-layout kernel}, rng)``."""
    rng = np.random.default_rng(7)
    state_dict = {key: rng.normal(size=shape).astype(np.float32)
                  for key, shape, _ in LAYER_KEYS.values()}
    state_dict[LAYER_KEYS["dcn_offsets"][0]][:] = 0  # zero offsets, a constant mask per tap
    template = {"params": {}}  # the Flax paths of the same parameters (shapes play no part)
    for _, _, modules in LAYER_KEYS.values():
        node = template["params"]
        for part in modules:
            node = node.setdefault(part, {})
        node["kernel"] = jax.ShapeDtypeStruct((1,), np.float32)
    mapped = convert.map_state_dict(state_dict, template)
    assert not mapped.unknown
    converted = {key: mapped.variables[("params",) + modules + ("kernel",)]
                 for key, _, modules in LAYER_KEYS.values()}
    return state_dict, converted, rng


def _nhwc(x):
    return np.moveaxis(x, 1, -1)


@pytest.mark.parametrize("kind", ["conv2d", "conv3d"])
def test_converted_conv_kernel_equals_the_torch_convolution(torch_layers, kind):
    from ctmvs_jax.layers import Conv

    state_dict, converted, rng = torch_layers
    key, shape, _ = LAYER_KEYS[kind]
    weight = state_dict[key]
    x = rng.normal(size=(1, shape[1]) + (4, 5, 6)[: len(shape) - 2]).astype(np.float32)
    layer = Conv(shape[0], shape[2:], use_bias=False)
    out = layer.apply({"params": {"kernel": converted[key]}}, _nhwc(x))
    np.testing.assert_allclose(out, _nhwc(_conv_reference(x, weight, 1)), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("kind, output_padding", [("deconv2d", 0), ("deconv3d", 1)])
def test_converted_transposed_kernel_equals_the_torch_transposed_convolution(
        torch_layers, kind, output_padding):
    from ctmvs_jax.layers import TransposedConv

    state_dict, converted, rng = torch_layers
    key, shape, _ = LAYER_KEYS[kind]
    weight = state_dict[key]
    ndim = len(shape) - 2
    x = rng.normal(size=(1, shape[0]) + (3, 4, 2)[:ndim]).astype(np.float32)
    layer = TransposedConv(shape[1], shape[2], stride=2, padding=1, output_padding=output_padding,
                           ndim=ndim)
    out = layer.apply({"params": {"kernel": converted[key]}}, _nhwc(x))
    expected = _conv_transpose_reference(x, weight, 2, 1, output_padding)
    assert out.shape == _nhwc(expected).shape
    np.testing.assert_allclose(out, _nhwc(expected), rtol=1e-4, atol=1e-4)


def test_converted_dcn_kernel_equals_the_torch_convolution_with_zero_offsets(torch_layers):
    """DCN with zero offsets is a convolution whose taps are scaled by their mask values."""
    from ctmvs_jax.deform_conv import DeformConv2d

    state_dict, converted, rng = torch_layers
    key, shape, _ = LAYER_KEYS["dcn"]
    offsets_key = LAYER_KEYS["dcn_offsets"][0]
    weight = state_dict[key]
    x = rng.normal(size=(1, shape[1], 5, 6)).astype(np.float32)
    bias = rng.normal(size=shape[0]).astype(np.float32)
    logits = rng.normal(size=9).astype(np.float32)  # one mask value per tap k = ky * 3 + kx
    offset_bias = np.concatenate([np.zeros(18, np.float32), logits])
    params = {"kernel": converted[key], "bias": bias,
              "conv_offset_mask": {"kernel": converted[offsets_key], "bias": offset_bias}}
    out = DeformConv2d(shape[0]).apply({"params": params}, _nhwc(x))
    mask = 1.0 / (1.0 + np.exp(-logits.astype(np.float64)))
    expected = _conv_reference(x, weight * mask.reshape(1, 1, 3, 3), 1) + bias[None, :, None, None]
    np.testing.assert_allclose(out, _nhwc(expected), rtol=1e-4, atol=1e-4)


def test_converted_linear_kernel_equals_the_torch_linear(torch_layers):
    import flax.linen as nn

    state_dict, converted, rng = torch_layers
    key, shape, _ = LAYER_KEYS["linear"]
    x = rng.normal(size=(4, shape[1])).astype(np.float32)
    bias = rng.normal(size=shape[0]).astype(np.float32)
    out = nn.Dense(shape[0]).apply({"params": {"kernel": converted[key], "bias": bias}}, x)
    np.testing.assert_allclose(out, x @ state_dict[key].T + bias, rtol=1e-5, atol=1e-5)

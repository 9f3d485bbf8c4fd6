"""Every parameter starts from the official model's initialisation (``../shared/REFERENCE.md``,
"Initialisation"), checked by official name on a freshly initialised small model:

- Conv / Linear weights and biases: torch's default U(+-1/sqrt(fan_in)); for ConvTranspose
  torch's fan_in is ``weight.size(1) * k^d`` (the *output* channels);
- inside each AMT module (PatchEmbed, encoder layers): xavier_uniform for every weight with more
  than one dimension, torch's default for the biases; ``dim_reduction_*`` / ``smooth_*`` sit
  outside AMT and keep torch's default;
- DCN weights U(+-1/sqrt(9 C_in)) with a zero bias; ``conv_offset_mask`` zero;
- BatchNorm / LayerNorm weight 1, bias 0; running mean 0, variance 1.
"""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctmvs_jax import CTMVSNet, CTMVSNetConfig
from ctmvs_jax.convert import flax_to_torch
from ctmvs_jax.weights import init_variables

TRANSPOSED = re.compile(r"(dfga\.upsample\d|cost_regularization\.\d+\.conv(7|9|11))\.conv\.weight$")


@pytest.fixture(scope="module")
def state_dict():
    model = CTMVSNet(CTMVSNetConfig(ndepths=(16, 8, 8)))
    images = jnp.zeros((1, 3, 3, 32, 32))
    proj = {s: jnp.tile(jnp.eye(4)[None, None, None], (1, 3, 2, 1, 1))
            for s in ("stage1", "stage2", "stage3")}
    depth_values = jnp.linspace(425.0, 935.0, 192)[None]
    # The route training takes (weights.init_variables: the initialisers alone, rbg key), not
    # jit(model.init), which also traces the forward and compiles threefry for ~370 leaves.
    variables = init_variables(model, images, proj, depth_values, seed=3, keep_compiled=False)
    return flax_to_torch(jax.device_get(variables))


def _fans(weight: np.ndarray) -> tuple[int, int]:
    """torch's ``_calculate_fan_in_and_fan_out``: (size(1) * receptive, size(0) * receptive)."""
    receptive = math.prod(weight.shape[2:]) if weight.ndim > 2 else 1
    return weight.shape[1] * receptive, weight.shape[0] * receptive


def expected_rule(name: str, state_dict: dict) -> tuple[str, float]:
    """``("uniform", bound)``, ``("const", value)`` for the official initialisation of ``name``."""
    module, leaf = name.rsplit(".", 1)
    weight = state_dict.get(f"{module}.weight")
    if leaf == "running_mean":
        return "const", 0.0
    if leaf == "running_var":
        return "const", 1.0
    if "conv_offset_mask" in module:
        return "const", 0.0
    if weight is not None and weight.ndim == 1:  # BatchNorm / LayerNorm
        return "const", 1.0 if leaf == "weight" else 0.0
    is_dcn = f"{module}.conv_offset_mask.weight" in state_dict
    if is_dcn:
        return ("uniform", 1.0 / math.sqrt(weight.shape[1] * 9)) if leaf == "weight" else ("const", 0.0)
    fan_in, fan_out = _fans(weight)
    inside_amt = re.match(r"AMT\.AMT\d\.", name) is not None
    if leaf == "weight" and inside_amt:
        return "uniform", math.sqrt(6.0 / (fan_in + fan_out))
    return "uniform", 1.0 / math.sqrt(fan_in)  # weight or bias, torch default (transposed incl.)


def test_every_parameter_follows_the_official_rule(state_dict):
    checked = {"uniform": 0, "const": 0}
    for name, value in state_dict.items():
        value = np.asarray(value, np.float64)
        kind, arg = expected_rule(name, state_dict)
        checked[kind] += 1
        if kind == "const":
            np.testing.assert_array_equal(value, arg, err_msg=name)
            continue
        bound = arg
        assert np.max(np.abs(value)) <= bound * (1 + 1e-6), (name, np.max(np.abs(value)), bound)
        if value.size >= 16:  # a uniform fills its range (a zero or narrower init fails)
            assert np.max(np.abs(value)) >= 0.5 * bound, (name, np.max(np.abs(value)), bound)
        if value.size >= 512:  # and has its std: bound / sqrt(3)
            assert abs(value.std() / (bound / math.sqrt(3)) - 1) < 0.1, (name, value.std(), bound)
    assert checked["uniform"] > 100 and checked["const"] > 100, checked


def test_rules_cover_every_kind(state_dict):
    """The rule table distinguishes what the official code distinguishes (guards the test)."""
    names = list(state_dict)
    assert any(TRANSPOSED.search(n) for n in names)
    transposed = next(n for n in names if TRANSPOSED.search(n))
    w = state_dict[transposed]
    # torch's fan_in of a ConvTranspose weight [C_in, C_out, k, k] is C_out * k^d
    assert expected_rule(transposed, state_dict)[1] == pytest.approx(
        1 / math.sqrt(w.shape[1] * math.prod(w.shape[2:])))
    assert expected_rule("AMT.dim_reduction_1.weight", state_dict)[1] == pytest.approx(
        1 / math.sqrt(state_dict["AMT.dim_reduction_1.weight"].shape[1]))
    q = "AMT.AMT1.layers.0.attention.query_projection"
    assert expected_rule(f"{q}.bias", state_dict)[1] == pytest.approx(
        1 / math.sqrt(state_dict[f"{q}.weight"].shape[1]))
    assert expected_rule("feature.out1.1.bias", state_dict) == ("const", 0.0)

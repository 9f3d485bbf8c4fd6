"""The cascade end to end: shapes for several N/H/W, size errors, bfloat16 compute, each scan
over views traced once.

Gradients through the whole model are tested where a train step is compiled anyway (each
compile of the whole model's gradient costs minutes of the suite): that every parameter but
the official dead branches moves in one step and that loss and gradient norm are finite
(``test_train.py``), and that both op forms give the same step and bfloat16 gradients are
finite and close to float32's (``test_train_step_variants.py``, one shared float32 step).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import sideways_rig, small_model_config
from ctmvs_jax.config import CTMVSNetConfig
from ctmvs_jax.model import CTMVSNet, check_image_size

SMALL = small_model_config()


def _inputs(batch, views, height, width, num_depth=32, seed=0):
    rng = np.random.default_rng(seed)
    images = rng.uniform(size=(batch, views, 3, height, width)).astype(np.float32)
    proj = sideways_rig(batch, views, height, width)
    depth_values = np.tile(np.linspace(400, 900, num_depth, dtype=np.float32), (batch, 1))
    return images, proj, depth_values


def random_variables(model, seed=0):
    """Variables of the right structure without compiling ``init`` (shapes do not depend on
    the image size): parameters ~ N(0, 0.1), BatchNorm mean 0 / var 1."""
    images, proj, dv = _inputs(1, 2, 32, 32)
    shapes = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), images, proj, dv))
    rng = np.random.default_rng(seed)
    params = jax.tree_util.tree_map(lambda s: (0.1 * rng.normal(size=s.shape)).astype(np.float32),
                                    shapes["params"])
    stats = {k: v for k, v in shapes["batch_stats"].items()}
    stats = jax.tree_util.tree_map_with_path(
        lambda path, s: np.full(s.shape, 1.0 if path[-1].key == "var" else 0.0, np.float32), stats)
    return {"params": params, "batch_stats": stats}


@pytest.fixture(scope="module")
def small():
    model = CTMVSNet(SMALL)
    return model, jax.jit(model.apply, static_argnames=("images_layout",)), random_variables(model)


@pytest.mark.parametrize("batch,views,height,width", [(1, 2, 32, 64), (2, 3, 64, 32)])
def test_output_shapes(small, batch, views, height, width):
    _, apply, variables = small
    images, proj, dv = _inputs(batch, views, height, width)
    out = apply(variables, images, proj, dv)
    for stage, (scale, d, c) in enumerate(zip((4, 2, 1), SMALL.ndepths, SMALL.feature_channels), 1):
        h, w = height // scale, width // scale
        o = out[f"stage{stage}"]
        assert o["depth"].shape == (batch, h, w)
        assert o["photometric_confidence"].shape == (batch, h, w)
        assert o["prob_volume"].shape == (batch, d, h, w)
        assert o["depth_values"].shape == (batch, d, h, w)
        assert o["feature_ori"].shape == o["feature_amt"].shape == (batch, h, w, c)
        np.testing.assert_allclose(np.asarray(o["prob_volume"]).sum(1), 1.0, rtol=1e-5)
        # winner-take-all: the hypothesis of the most probable bin (not an expectation), where
        # the top two bins differ by more than float noise
        prob = np.asarray(o["prob_volume"])
        top2 = np.sort(prob, axis=1)[:, -2:]
        decided = top2[:, 1] - top2[:, 0] > 1e-5
        assert decided.mean() > 0.5
        wta = np.take_along_axis(np.asarray(o["depth_values"]), prob.argmax(1)[:, None], 1)[:, 0]
        np.testing.assert_array_equal(np.asarray(o["depth"])[decided], wta[decided])
    assert out["depth"].shape == (batch, height, width)
    assert np.isfinite(np.asarray(out["depth"])).all()


def test_nhwc_input_equals_nchw(small):
    _, apply, variables = small
    images, proj, dv = _inputs(1, 2, 32, 64)
    a = apply(variables, images, proj, dv)
    b = apply(variables, np.moveaxis(images, 2, -1), proj, dv, images_layout="NHWC")
    np.testing.assert_allclose(a["stage3"]["prob_volume"], b["stage3"]["prob_volume"], atol=1e-6)


def test_inference_features_per_view_equal_grouped_call(small):
    """Inference scans FeatureNet over views; train mode runs them grouped: same features
    when the BatchNorm statistics are the running ones."""
    model, apply, variables = small
    images, proj, dv = _inputs(1, 2, 32, 64)
    with_intermediates = jax.jit(functools.partial(model.apply, mutable=["intermediates"]))
    _, inter = with_intermediates(variables, images, proj, dv)
    from ctmvs_jax.feature_net import FeatureNet
    grouped = FeatureNet().apply({k: variables[k]["feature"] for k in ("params", "batch_stats")},
                                 np.moveaxis(images[0], 1, -1), False, 2)
    for stage in range(3):
        np.testing.assert_allclose(inter["intermediates"]["features_ori"][0][stage][0], grouped[stage],
                                   atol=1e-5)


@pytest.mark.parametrize("train", [False, True])
def test_scanned_modules_are_traced_once(small, train):
    """The scans over views (FeatureNet in inference, each stage's source-view cost) trace their
    body once: Flax's default ``check_constancy_invariants=True`` traced it a second time
    (tracing was half of a warm start's time; docs/performance.md, "Persistent compilation
    cache")."""
    from flax import linen as nn

    from ctmvs_jax.cost_volume import SourceViewCost
    from ctmvs_jax.feature_net import FeatureNet

    model, _, variables = small
    calls = {}

    def count(next_fun, args, kwargs, context):
        if context.method_name == "__call__" and isinstance(context.module,
                                                            (FeatureNet, SourceViewCost)):
            key = (type(context.module).__name__, tuple(context.module.path))
            calls[key] = calls.get(key, 0) + 1
        return next_fun(*args, **kwargs)

    def forward(variables, images, proj, dv):
        with nn.intercept_methods(count):
            return model.apply(variables, images, proj, dv, train=train, mutable=["batch_stats"])

    jax.eval_shape(forward, variables, *_inputs(1, 3, 32, 64))  # abstract: nothing compiles
    assert sum(name == "SourceViewCost" for name, _ in calls) == 3  # one per stage
    assert sum(name == "FeatureNet" for name, _ in calls) == 1
    assert set(calls.values()) == {1}, calls


def test_bad_sizes_raise_with_nearest_valid_size():
    with pytest.raises(ValueError, match=r"multiples of 32.*nearest valid size 64x96"):
        check_image_size(60, 100)
    model = CTMVSNet(SMALL)
    images, proj, dv = _inputs(1, 2, 32, 32)
    with pytest.raises(ValueError, match="N >= 2"):
        model.init(jax.random.PRNGKey(0), images[:, :1], {k: v[:, :1] for k, v in proj.items()}, dv)
    with pytest.raises(ValueError, match="expected shape"):
        model.init(jax.random.PRNGKey(0), images, {k: v[:, :1] for k, v in proj.items()}, dv)


def test_config_channel_counts_follow_ndepths_and_features():
    config = CTMVSNetConfig(ndepths=(16, 8, 8), feature_base_channels=8)
    model = CTMVSNet(config)
    images, proj, dv = _inputs(1, 2, 32, 32)
    variables = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), images, proj, dv))
    dfga = variables["params"]["DepthNet"]["dfga"]
    assert dfga["upsample1"]["conv"]["kernel"].shape == (4, 4, 32 * 16, 16 * 8)
    assert dfga["upsample2"]["conv"]["kernel"].shape == (4, 4, 16 * 8, 8 * 8)
    assert dfga["output1"]["kernel"].shape == (1, 1, 18 * 8, 18 * 8)
    assert dfga["conv0_1_0"]["conv"]["kernel"].shape == (3, 3, 8 * 8, 8)
    with pytest.raises(ValueError, match="multiple of 8"):
        CTMVSNetConfig(ndepths=(48, 32, 4))


def test_bfloat16_compute_keeps_float32_params(small):
    _, apply, variables = small
    model = CTMVSNet(CTMVSNetConfig(ndepths=SMALL.ndepths, dtype="bfloat16"))
    images, proj, dv = _inputs(1, 2, 32, 64)
    out = jax.jit(model.apply)(variables, images, proj, dv)
    assert out["stage1"]["prob_volume"].dtype == jnp.float32  # softmax in float32
    assert out["stage2"]["depth_values"].dtype == jnp.float32  # geometry in float32
    np.testing.assert_allclose(np.asarray(out["stage3"]["prob_volume"]).sum(1), 1.0, rtol=1e-5)
    ref = apply(variables, images, proj, dv)
    # same float32 weights: bfloat16 features stay close to the float32 ones
    a, b = np.asarray(out["stage1"]["feature_amt"], np.float32), np.asarray(ref["stage1"]["feature_amt"])
    assert np.abs(a - b).mean() < 0.05 * np.abs(b).mean()


def test_depth_from_probability_is_winner_take_all_on_a_bimodal_volume():
    """Two peaks at hypotheses 1 and 6 (the second slightly higher): the depth is the second
    peak's hypothesis, not the expectation between them (soft-argmax would give ~3.6 bins)."""
    from ctmvs_jax.model import depth_from_probability

    depth_values = np.array([400.0, 410.0, 420.0, 430.0, 440.0, 450.0, 460.0, 470.0], np.float32)
    prob = np.full((1, 8, 2, 3), 0.01, np.float32)
    prob[0, 1] = 0.4
    prob[0, 6] = 0.5
    prob /= prob.sum(axis=1, keepdims=True)
    hypotheses = np.broadcast_to(depth_values[None, :, None, None], prob.shape)
    depth, confidence = depth_from_probability(jnp.asarray(prob), jnp.asarray(hypotheses))
    np.testing.assert_array_equal(np.asarray(depth), 460.0)
    np.testing.assert_allclose(np.asarray(confidence), prob[:, 6], rtol=1e-6)
    expectation = (prob * hypotheses).sum(axis=1)
    assert np.abs(expectation - 460.0).min() > 20.0  # the bimodal case tells the rules apart


def test_depth_from_probability_takes_the_first_hypothesis_on_ties():
    from ctmvs_jax.model import depth_from_probability

    prob = np.zeros((2, 5, 1, 2), np.float32)
    prob[:, [1, 3]] = 0.5  # exact tie between hypotheses 1 and 3
    prob[1, :, 0, 1] = 0.2  # a flat column: all five tie
    hypotheses = np.broadcast_to(np.arange(5, dtype=np.float32)[None, :, None, None] * 10 + 500,
                                 prob.shape)
    depth, confidence = depth_from_probability(jnp.asarray(prob), jnp.asarray(hypotheses))
    np.testing.assert_array_equal(np.asarray(depth), [[[510.0, 510.0]], [[510.0, 500.0]]])
    np.testing.assert_array_equal(np.asarray(confidence),
                                  np.array([[[0.5, 0.5]], [[0.5, 0.2]]], np.float32))

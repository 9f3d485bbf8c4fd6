"""Losses and metrics on hand-computable cases: CE, the FM loss's geometry and weights, masks,
per-sample independence and gradients, the cascade's weighting, depth metrics."""

import math

import jax
import numpy as np
import pytest

from ctmvs_jax import losses
from ctmvs_jax.data.samples import STAGES
from ctmvs_jax.geometry import compose_projection
from ctmvs_jax.losses import (LossWeights, batch_depth_metrics, cascade_loss, cross_entropy_loss,
                              depth_metrics, nearest_hypothesis_index, smooth_l1)

# Jitted once per shape: op-by-op dispatch would compile every primitive separately.
feature_metric_loss = jax.jit(losses.feature_metric_loss, static_argnames=("clamp", "eps", "form"))
feature_metric_weight = jax.jit(losses.feature_metric_weight, static_argnames=("clamp", "eps"))
reproject_through_source = jax.jit(losses.reproject_through_source)
cascade_loss = jax.jit(cascade_loss, static_argnames=("weights",))

# A rectified pair: the source camera sits BASELINE mm to the right of the reference; the scene is
# the fronto-parallel plane z = PLANE, so every source GT depth is PLANE.
H, W, C = 12, 16, 4
FOCAL, BASELINE, PLANE, PREDICTED = 40.0, 20.0, 600.0, 650.0


def stereo_proj(batch=1):
    """``[B, 2, 2, 4, 4]`` official-layout matrices of the rectified pair."""
    m = np.zeros((batch, 2, 2, 4, 4), np.float32)
    for view in range(2):
        m[:, view, 0] = np.eye(4)
        m[:, view, 0, 0, 3] = -BASELINE * view
        m[:, view, 1, :3, :3] = [[FOCAL, 0, W / 2], [0, FOCAL, H / 2], [0, 0, 1]]
        m[:, view, 1, 3, 3] = 1
    return m


def ramp_features(batch=1):
    """Features linear in x (bilinear sampling reproduces them exactly): channel c = (c+1) x."""
    xs = np.arange(W, dtype=np.float32)
    f = np.stack([(c + 1) * np.broadcast_to(xs, (H, W)) for c in range(C)], -1)
    return np.broadcast_to(f, (batch, H, W, C)).copy()


def fm_inputs(batch=1, predicted=PREDICTED):
    return dict(
        depth_pred=np.full((batch, H, W), predicted, np.float32),
        depth_gt=np.full((batch, H, W), PLANE, np.float32),
        mask=np.ones((batch, H, W), np.float32),
        src_depths=np.full((batch, 1, H, W), PLANE, np.float32),
        src_masks=np.ones((batch, 1, H, W), np.float32),
        proj_matrices=stereo_proj(batch))


def fm(inputs, feature_ori, feature_amt, clamp=losses.PAPER_FM_CLAMP, form="hybrid"):
    return feature_metric_loss(inputs["depth_pred"], inputs["depth_gt"], inputs["mask"],
                               feature_ori, feature_amt, inputs["src_depths"], inputs["src_masks"],
                               inputs["proj_matrices"], clamp=clamp, eps=losses.FM_EPS, form=form)


# ---------------------------------------------------------------------------------------------- CE

def test_cross_entropy_hand_computed():
    prob = np.array([[0.2, 0.6], [0.5, 0.3], [0.3, 0.1]], np.float32)[None, :, None, :]  # [1,3,1,2]
    hyp = np.broadcast_to(np.array([1.0, 2.0, 3.0], np.float32)[None, :, None, None], (1, 3, 1, 2))
    gt = np.array([[[2.4, 0.5]]], np.float32)  # bins 1 and 0 (below the range: the edge bin)
    np.testing.assert_array_equal(nearest_hypothesis_index(hyp, gt), [[[1, 0]]])
    expected = (-math.log(0.5 + 1e-6) - math.log(0.6 + 1e-6)) / (2 + 1e-6)
    got = cross_entropy_loss(prob, gt, np.ones((1, 1, 2), np.float32), hyp)
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    masked = cross_entropy_loss(prob, gt, np.array([[[1.0, 0.0]]], np.float32), hyp)
    np.testing.assert_allclose(masked, -math.log(0.5 + 1e-6) / (1 + 1e-6), rtol=1e-6)
    # a batch is the mean of its images; ties pick the first bin
    tie = np.array([[[2.5, 2.5]]], np.float32)
    np.testing.assert_array_equal(nearest_hypothesis_index(hyp, tie), [[[1, 1]]])
    both = cross_entropy_loss(np.concatenate([prob, prob]), np.concatenate([gt, tie]),
                              np.ones((2, 1, 2), np.float32), np.concatenate([hyp, hyp]))
    second = (-math.log(0.5 + 1e-6) - math.log(0.3 + 1e-6)) / (2 + 1e-6)
    np.testing.assert_allclose(both, (expected + second) / 2, rtol=1e-6)


def test_smooth_l1_matches_torch_definition():
    x = np.array([-3.0, -1.0, -0.5, 0.0, 0.25, 2.0], np.float32)
    expected = np.where(np.abs(x) < 1, 0.5 * x ** 2, np.abs(x) - 0.5)
    np.testing.assert_allclose(smooth_l1(x), expected)


# ---------------------------------------------------------------------------------------------- FM

def test_round_trip_geometry_is_the_rectified_disparity_difference():
    proj = compose_projection(stereo_proj(batch=2))
    depth = np.full((2, H, W), PREDICTED, np.float32)
    depth[1] = PLANE  # the exact depth goes back to p itself
    x_back, y_back, valid = reproject_through_source(
        depth, proj[:, 0], proj[:, 1], np.full((2, H, W), PLANE, np.float32),
        np.ones((2, H, W), np.float32))
    xs = np.arange(W, dtype=np.float32)
    shift = FOCAL * BASELINE * (1 / PLANE - 1 / PREDICTED)
    inside = np.asarray(valid)[0]
    np.testing.assert_allclose(np.asarray(x_back)[0][inside], (np.broadcast_to(xs, (H, W)) + shift)[inside],
                               atol=1e-4)
    np.testing.assert_allclose(np.asarray(y_back)[0][inside],
                               np.broadcast_to(np.arange(H)[:, None], (H, W))[inside], atol=1e-4)
    # p'_i = x - f b / D leaves the source image on the left: those pixels are invalid
    disparity = FOCAL * BASELINE / PREDICTED
    assert not inside[:, : int(np.floor(disparity))].any()
    assert inside[:, int(np.ceil(disparity)) + 1: W - 2].all()
    np.testing.assert_allclose(np.asarray(x_back)[1][inside], np.broadcast_to(xs, (H, W))[inside],
                               atol=1e-4)


def test_fm_is_zero_where_amt_leaves_features_unchanged():
    rng = np.random.default_rng(0)
    features = rng.normal(size=(2, H, W, C)).astype(np.float32)
    inputs = fm_inputs(batch=2)
    weight, valid = feature_metric_weight(inputs["depth_pred"], features, features,
                                          inputs["src_depths"], inputs["src_masks"],
                                          inputs["proj_matrices"])
    assert np.asarray(valid).any()
    np.testing.assert_array_equal(np.asarray(weight), 0.0)
    assert float(fm(inputs, features, features)) == 0.0


@pytest.mark.parametrize("scale,clamp,expected_ratio", [
    (1.5, losses.PAPER_FM_CLAMP, 1.5),   # inside [0.6, 1.7]: Upsilon = log 1.5
    (3.0, losses.PAPER_FM_CLAMP, 1.7),   # clipped above
    (0.5, losses.PAPER_FM_CLAMP, 0.6),   # clipped below
    (1.0, losses.OFFICIAL_FM_CLAMP, 1.2),  # the official code's range never gives 1
])
def test_fm_value_on_a_linear_feature_ramp(scale, clamp, expected_ratio):
    inputs = fm_inputs(batch=2)
    features = ramp_features(batch=2)
    loss = fm(inputs, features, scale * features, clamp=clamp, form="hybrid")
    error = smooth_l1(np.float32(PREDICTED - PLANE))  # the same at every valid pixel
    np.testing.assert_allclose(loss, math.log(expected_ratio) * float(error), rtol=1e-5)


@pytest.mark.parametrize("form", ["paper", "hybrid", "official"])
def test_fm_forms_hand_computed(form):
    """The three FM forms on the ramp (Upsilon = log 1.5 wherever a view is valid), with half of
    the reference mask off: the paper / hybrid forms average over valid pixels, the official
    one over all pixels with the weight inside its smooth-L1 (no mask)."""
    inputs = fm_inputs(batch=1, predicted=PLANE + 4.0)  # error 4 mm: smooth-L1 != |e|
    inputs["mask"][:, :, : W // 2] = 0.0
    features = ramp_features(batch=1)
    weight, has_view = feature_metric_weight(inputs["depth_pred"], features, 1.5 * features,
                                             inputs["src_depths"], inputs["src_masks"],
                                             inputs["proj_matrices"])
    has_view = np.asarray(has_view)[0]
    assert 0 < has_view.mean() < 1  # some pixels have no valid source view (left border)
    # float32 round trips of a ~0.01 px disparity change: the ratio is 1.5 to ~1e-3
    np.testing.assert_allclose(np.asarray(weight)[0][has_view], math.log(1.5), rtol=2e-3)
    upsilon, error = math.log(1.5), 4.0

    def huber(x):
        return 0.5 * x * x if abs(x) < 1 else abs(x) - 0.5

    valid = has_view & (inputs["mask"][0] > 0.5)
    if form == "paper":  # Upsilon * ||D - D_gt||_2, mean over the valid pixels
        expected = upsilon * error
    elif form == "hybrid":
        expected = upsilon * huber(error)
    else:  # smooth_l1(Upsilon D - Upsilon D_gt) over every pixel; Upsilon = 0 without a view
        expected = huber(upsilon * error) * has_view.mean()
    assert valid.any()
    loss = fm(inputs, features, 1.5 * features, form=form)
    np.testing.assert_allclose(float(loss), expected, rtol=3e-3)


def test_fm_rejects_an_unknown_form():
    inputs = fm_inputs()
    with pytest.raises(ValueError, match="form"):
        losses.feature_metric_loss(inputs["depth_pred"], inputs["depth_gt"], inputs["mask"],
                                   ramp_features(), ramp_features(), inputs["src_depths"],
                                   inputs["src_masks"], inputs["proj_matrices"], form="l2")


def test_fm_is_per_sample_independent_and_jits():
    rng = np.random.default_rng(1)
    inputs = fm_inputs(batch=2)
    inputs["depth_pred"][1] = 630.0
    ori = rng.normal(size=(2, H, W, C)).astype(np.float32)
    amt = ori * rng.uniform(0.5, 2.0, size=(2, H, W, C)).astype(np.float32)
    jitted = jax.jit(lambda o, a: fm(inputs, o, a))
    both = float(jitted(ori, amt))
    singles = [float(fm({k: np.concatenate([v[i:i + 1]] * 2) for k, v in inputs.items()},
                        np.concatenate([ori[i:i + 1]] * 2), np.concatenate([amt[i:i + 1]] * 2)))
               for i in range(2)]  # each sample alone (twice, to reuse the compiled batch shape)
    np.testing.assert_allclose(both, np.mean(singles), rtol=1e-5)
    grad = jax.jit(jax.grad(lambda o, a: fm(inputs, o, a), argnums=(0, 1)))
    g_ori, g_amt = grad(ori, amt)
    perturbed = ori.copy()
    perturbed[0] += rng.normal(size=perturbed[0].shape).astype(np.float32)
    g_ori2, g_amt2 = grad(perturbed, amt)
    np.testing.assert_array_equal(np.asarray(g_amt2)[1], np.asarray(g_amt)[1])
    np.testing.assert_array_equal(np.asarray(g_ori2)[1], np.asarray(g_ori)[1])


def test_fm_gradients_are_finite_and_only_through_the_features():
    rng = np.random.default_rng(2)
    inputs = fm_inputs(batch=2)
    ori = rng.normal(size=(2, H, W, C)).astype(np.float32)
    amt = ori * 1.2 + 0.3 * rng.normal(size=ori.shape).astype(np.float32)

    def loss(depth_pred, o, a):
        return fm({**inputs, "depth_pred": depth_pred}, o, a)

    g_depth, g_ori, g_amt = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(inputs["depth_pred"], ori, amt)
    for g in (g_ori, g_amt):
        assert np.isfinite(np.asarray(g)).all()
        assert np.abs(np.asarray(g)).max() > 0
    np.testing.assert_array_equal(np.asarray(g_depth), 0.0)  # winner-take-all depth: no gradient


def test_fm_respects_reference_and_source_masks():
    rng = np.random.default_rng(3)
    inputs = fm_inputs(batch=2)
    inputs["depth_gt"] = (PLANE + rng.uniform(-20, 20, size=(2, H, W))).astype(np.float32)
    ori = rng.normal(size=(2, H, W, C)).astype(np.float32)
    amt = ori * rng.uniform(0.5, 2.0, size=ori.shape).astype(np.float32)
    weight, has_view = feature_metric_weight(inputs["depth_pred"], ori, amt, inputs["src_depths"],
                                             inputs["src_masks"], inputs["proj_matrices"])
    error = np.asarray(smooth_l1(inputs["depth_pred"] - inputs["depth_gt"]))
    mask = np.zeros((2, H, W), np.float32)
    mask[:, :, W // 2:] = 1
    keep = (mask > 0) & np.asarray(has_view)
    expected = np.mean([(np.asarray(weight) * error)[i][keep[i]].sum() / (keep[i].sum() + 1e-6)
                        for i in range(2)])
    np.testing.assert_allclose(fm({**inputs, "mask": mask}, ori, amt), expected, rtol=1e-5)
    # GT changes under the reference mask's zeros do not matter
    changed = inputs["depth_gt"].copy()
    changed[:, :, : W // 2] += 100
    np.testing.assert_allclose(fm({**inputs, "mask": mask, "depth_gt": changed}, ori, amt),
                               expected, rtol=1e-5)
    # no valid source GT: no pixel has a view, the loss is 0
    assert float(fm({**inputs, "src_masks": np.zeros_like(inputs["src_masks"])}, ori, amt)) == 0.0
    # invalid source GT where p'_i lands invalidates exactly those pixels
    src_masks = inputs["src_masks"].copy()
    src_masks[:, :, : H // 2] = 0
    _, partial = feature_metric_weight(inputs["depth_pred"], ori, amt, inputs["src_depths"],
                                       src_masks, inputs["proj_matrices"])
    partial = np.asarray(partial)
    assert not partial[:, : H // 2].any()
    np.testing.assert_array_equal(partial[:, H // 2 + 1:], np.asarray(has_view)[:, H // 2 + 1:])


def test_fm_averages_the_views():
    """Two identical source views give the single view's weight (averaged, not summed)."""
    rng = np.random.default_rng(4)
    inputs = fm_inputs(batch=2)
    ori = rng.normal(size=(2, H, W, C)).astype(np.float32)
    amt = ori * rng.uniform(0.5, 2.0, size=ori.shape).astype(np.float32)
    one, _ = feature_metric_weight(inputs["depth_pred"], ori, amt, inputs["src_depths"],
                                   inputs["src_masks"], inputs["proj_matrices"])
    proj = np.concatenate([inputs["proj_matrices"], inputs["proj_matrices"][:, 1:]], axis=1)
    two, _ = feature_metric_weight(inputs["depth_pred"], ori, amt,
                                   np.repeat(inputs["src_depths"], 2, 1),
                                   np.repeat(inputs["src_masks"], 2, 1), proj)
    np.testing.assert_allclose(two, one, rtol=1e-6, atol=1e-7)


# --------------------------------------------------------------------------------------- cascade

def _toy_outputs_and_batch(fm_inputs_too=False):
    rng = np.random.default_rng(5)
    outputs, batch = {}, {"depth": {}, "mask": {}}
    for stage, size in zip(STAGES, (4, 8, 16)):
        logits = rng.normal(size=(1, 8, size, size)).astype(np.float32)
        prob = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
        hyp = np.broadcast_to(np.linspace(500, 700, 8, dtype=np.float32)[None, :, None, None],
                              (1, 8, size, size))
        outputs[stage] = {"prob_volume": prob, "depth_values": hyp,
                          "depth": np.full((1, size, size), 600.0, np.float32),
                          "feature_ori": np.ones((1, size, size, 2), np.float32),
                          "feature_amt": np.ones((1, size, size, 2), np.float32)}
        batch["depth"][stage] = rng.uniform(500, 700, (1, size, size)).astype(np.float32)
        batch["mask"][stage] = np.ones((1, size, size), np.float32)
    return outputs, batch


def test_cascade_loss_weights_the_stages():
    outputs, batch = _toy_outputs_and_batch()
    weights = LossWeights(ce_weight=2.0, fm_weight=0.0, stage_weights=(1.0, 0.5, 2.0))
    total, terms = cascade_loss(outputs, batch, weights)
    ce = [float(cross_entropy_loss(outputs[s]["prob_volume"], batch["depth"][s], batch["mask"][s],
                                   outputs[s]["depth_values"])) for s in STAGES]
    np.testing.assert_allclose(total, 2.0 * (ce[0] + 0.5 * ce[1] + 2.0 * ce[2]), rtol=1e-6)
    assert not any(k.endswith("/fm") for k in terms)  # fm_weight = 0: not even computed
    np.testing.assert_allclose(terms["stage2/ce"], ce[1], rtol=1e-6)


def test_cascade_loss_adds_the_fm_term():
    outputs, batch = _toy_outputs_and_batch()
    for stage, size in zip(STAGES, (4, 8, 16)):
        proj = np.zeros((1, 2, 2, 4, 4), np.float32)
        proj[:, :, 0] = np.eye(4)
        proj[:, 1, 0, 0, 3] = -BASELINE
        proj[:, :, 1, :3, :3] = [[size, 0, size / 2], [0, size, size / 2], [0, 0, 1]]
        batch.setdefault("proj_matrices", {})[stage] = proj
        batch.setdefault("src_depths", {})[stage] = np.full((1, 1, size, size), 600.0, np.float32)
        batch.setdefault("src_masks", {})[stage] = np.ones((1, 1, size, size), np.float32)
        outputs[stage]["feature_amt"] = outputs[stage]["feature_ori"] * 1.5
    total, terms = cascade_loss(outputs, batch, LossWeights())
    expected = sum(2.0 * terms[f"{s}/ce"] + 1.2 * terms[f"{s}/fm"] for s in STAGES)
    np.testing.assert_allclose(total, expected, rtol=1e-6)


# --------------------------------------------------------------------------------------- metrics

def test_depth_metrics_hand_computed():
    pred = np.array([[[610.0, 601.0, 603.0, 0.0]], [[601.0, 601.0, 601.0, 700.0]]], np.float32)
    gt = np.full((2, 1, 4), 600.0, np.float32)
    mask = np.array([[[1, 0, 0, 0]], [[1, 1, 1, 0]]], np.float32)
    per_image = jax.tree.map(np.asarray, depth_metrics(pred, gt, mask))
    np.testing.assert_allclose(per_image["abs_depth_error"], [10.0, 1.0])
    np.testing.assert_allclose(per_image["within_2mm"], [0.0, 100.0])
    np.testing.assert_allclose(per_image["within_8mm"], [0.0, 100.0])
    reduced = jax.tree.map(float, batch_depth_metrics(pred, gt, mask))
    np.testing.assert_allclose(reduced["abs_depth_error"], 5.5)   # mean over images
    np.testing.assert_allclose(reduced["epe"], 13.0 / 4.0)        # mean over valid pixels
    np.testing.assert_allclose(reduced["within_4mm"], 50.0)
    empty = depth_metrics(pred, gt, np.zeros_like(mask))
    np.testing.assert_array_equal(np.asarray(empty["abs_depth_error"]), 0.0)

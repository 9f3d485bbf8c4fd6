"""Inference parity with the official PyTorch model (fixture written from the official code).

The fixture's path comes from ``CTMVS_PARITY_FIXTURE`` (default
``../shared/fixtures/reference_ctmvsnet_a.npz``). Tolerances are 10x the float32-vs-float64
differences the fixture's ``.json`` reports. Missing fixture: fails in CI, skips elsewhere.
"""

import json
import os
from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import SHARED_DIR, fixture_model_config, require_file
from ctmvs_jax import convert, weights
from ctmvs_jax.config import CTMVSNetConfig
from ctmvs_jax.model import CTMVSNet

FIXTURE = Path(os.environ.get("CTMVS_PARITY_FIXTURE",
                              SHARED_DIR / "fixtures" / "reference_ctmvsnet_a.npz"))
NOISE_FACTOR = 10.0


@pytest.fixture(scope="module")
def parity():
    require_file(FIXTURE, "parity fixture", "CTMVS_PARITY_FIXTURE")
    meta = json.loads(FIXTURE.with_suffix(".json").read_text())
    data = dict(np.load(FIXTURE))
    config = fixture_model_config(meta)
    model = CTMVSNet(config)
    images = data["inputs/imgs"]
    proj = {f"stage{s}": data[f"inputs/proj_matrices/stage{s}"] for s in (1, 2, 3)}
    depth_values = data["inputs/depth_values"]
    shapes = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), images, proj, depth_values))
    prefix = meta.get("state_dict_prefix", "state_dict/<key>").split("<")[0]
    state_dict = {k[len(prefix):]: v for k, v in data.items() if k.startswith(prefix)}
    variables = weights.variables_from_state_dict(state_dict, shapes)

    @jax.jit
    def run(variables, hypotheses):
        return model.apply(variables, images, proj, depth_values, stage_hypotheses=hypotheses,
                           mutable=["intermediates"])

    free, free_state = run(variables, None)
    forced_hypotheses = {s: data[f"outputs/stage{s + 1}/depth_values"] for s in range(3)}
    forced, _ = run(variables, forced_hypotheses)
    return dict(meta=meta, data=data, free=free, forced=forced,
                intermediates=free_state["intermediates"])


def _tol(meta, stage, key):
    return NOISE_FACTOR * meta["fp64_vs_fp32"][f"stage{stage}"][key]


def _nchw(x):
    return np.moveaxis(np.asarray(x), -1, -3)


@pytest.mark.parametrize("stage", [1, 2, 3])
def test_feature_net_and_amt(parity, stage):
    meta, data = parity["meta"], parity["data"]
    inter = parity["intermediates"]
    stats = meta["fp64_vs_fp32"][f"stage{stage}"]
    amt_tol = NOISE_FACTOR * stats["feature_amt_max_abs"]
    # FeatureNet has no float64 figure of its own: use the AMT output's relative float32 noise.
    relative_noise = stats["feature_amt_max_abs"] / stats["feature_amt_max_abs_value"]
    ours_ori = _nchw(inter["features_ori"][0][stage - 1])[0]  # [N, C, h, w]
    ours_amt = _nchw(inter["features_amt"][0][stage - 1])[0]
    ref_ori = data[f"hooks/featurenet/stage{stage}"]
    ref_amt = data[f"hooks/amt/stage{stage}"]
    ori_tol = NOISE_FACTOR * relative_noise * np.abs(ref_ori).max()
    np.testing.assert_allclose(ours_ori, ref_ori, rtol=0, atol=ori_tol)
    np.testing.assert_allclose(ours_amt, ref_amt, rtol=0, atol=amt_tol)
    out = parity["free"][f"stage{stage}"]
    np.testing.assert_allclose(_nchw(out["feature_ori"]), data[f"outputs/stage{stage}/feature_ori"],
                               rtol=0, atol=ori_tol)
    np.testing.assert_allclose(_nchw(out["feature_amt"]), data[f"outputs/stage{stage}/feature_amt"],
                               rtol=0, atol=amt_tol)


def _check_stage(meta, data, out, stage):
    prob_tol = _tol(meta, stage, "prob_volume_max_abs")
    np.testing.assert_allclose(out["prob_volume"], data[f"outputs/stage{stage}/prob_volume"],
                               rtol=0, atol=prob_tol)
    np.testing.assert_allclose(out["photometric_confidence"],
                               data[f"outputs/stage{stage}/photometric_confidence"],
                               rtol=0, atol=prob_tol)
    gap = data[f"diag/stage{stage}/prob_top1_minus_top2"]
    decided = gap > 2 * prob_tol
    assert decided.mean() > 0.5, "fixture has too few decided pixels to test depth"
    depth_error = np.abs(np.asarray(out["depth"]) - data[f"outputs/stage{stage}/depth"])
    assert depth_error[decided].max() <= _tol(meta, stage, "depth_max_abs_diff")


def test_stage1(parity):
    meta, data = parity["meta"], parity["data"]
    out = parity["free"]["stage1"]
    np.testing.assert_allclose(out["depth_values"], data["outputs/stage1/depth_values"], rtol=0,
                               atol=_tol(meta, 1, "hypotheses_max_abs_diff"))
    _check_stage(meta, data, out, 1)


@pytest.mark.parametrize("stage", [2, 3])
def test_later_stages_teacher_forced(parity, stage):
    _check_stage(parity["meta"], parity["data"], parity["forced"][f"stage{stage}"], stage)


@pytest.mark.parametrize("stage", [2, 3])
def test_later_stages_free_running(parity, stage):
    """Our own cascade: the hypotheses from our previous depth, and this stage, match the fixture.

    Precondition (asserted, not skipped): our previous stage picked the official bin at every
    pixel, as it does on the shipped fixture. A failure says at how many pixels it did not and
    how many of them are near ties (``test_later_stages_teacher_forced`` checks this stage on
    the official hypotheses either way).
    """
    meta, data = parity["meta"], parity["data"]
    prev = stage - 1
    prev_error = np.abs(np.asarray(parity["free"][f"stage{prev}"]["depth"])
                        - data[f"outputs/stage{prev}/depth"])
    flipped = prev_error > _tol(meta, prev, "depth_max_abs_diff")
    near_tie = data[f"diag/stage{prev}/prob_top1_minus_top2"] <= 2 * _tol(meta, prev,
                                                                          "prob_volume_max_abs")
    assert not flipped.any(), (
        f"stage {prev} picked another bin than the official code at {int(flipped.sum())} pixels "
        f"({int((flipped & near_tie).sum())} of them near ties), so the free-running stage "
        f"{stage} cannot be compared")
    out = parity["free"][f"stage{stage}"]
    np.testing.assert_allclose(out["depth_values"], data[f"outputs/stage{stage}/depth_values"],
                               rtol=0, atol=_tol(meta, stage, "hypotheses_max_abs_diff"))
    _check_stage(meta, data, out, stage)


def test_round_trip_of_official_weights(parity):
    data = parity["data"]
    state_dict = {k[len("state_dict/"):]: v for k, v in data.items() if k.startswith("state_dict/")}
    model = CTMVSNet(CTMVSNetConfig())
    images = data["inputs/imgs"]
    proj = {f"stage{s}": data[f"inputs/proj_matrices/stage{s}"] for s in (1, 2, 3)}
    shapes = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), images, proj,
                                               data["inputs/depth_values"]))
    back = convert.flax_to_torch(weights.variables_from_state_dict(state_dict, shapes))
    assert set(back) == set(state_dict)
    for key, value in state_dict.items():
        np.testing.assert_array_equal(back[key], value, err_msg=key)

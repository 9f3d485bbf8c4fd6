"""Train-mode parity with the official PyTorch code (one training iteration at step 0).

The fixture (``CTMVS_TRAIN_FIXTURE``, default ``../shared/fixtures/reference_ctmvsnet_train_a.npz``
and its ``.json``) holds fixture A's weights and inputs run through the official model in
``train()`` mode: outputs, the CE of each stage, the gradient of ``sum_s 2 CE_s`` for every
parameter, the BatchNorm running statistics after the forward and the parameters after one
``torch.optim.Adam`` step at lr 1e-3 / 3. The weights themselves are fixture A's
(``CTMVS_TRAIN_BASE_FIXTURE``, default: the base fixture named in the ``.json``, next to it).

We run the library's own pieces (``compute_gradients`` + ``TrainState.apply_gradients`` with the
recipe's optimiser and its frozen dead branches) once, jitted, and compare every quantity with
the ``.json``'s ``tolerance_advice`` (10x float32-vs-float64 noise). Stages 2/3 get the fixture's
hypotheses and every stage the fixture's CE target bins (teacher forcing, as the ``.json``
advises for near-tie pixels; training detaches the depth, so no gradient path changes); the
free-running cascade is checked separately. Missing fixture: fails in CI, skips elsewhere.

``python tests/test_train_parity.py`` prints the max error / tolerance of every quantity.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import SHARED_DIR, fixture_model_config, require_file  # noqa: E402

from ctmvs_jax import convert  # noqa: E402
from ctmvs_jax import train as T  # noqa: E402
from ctmvs_jax.config import OptimConfig  # noqa: E402
from ctmvs_jax.weights import variables_from_state_dict  # noqa: E402
from ctmvs_jax.data.samples import STAGES  # noqa: E402
from ctmvs_jax.geometry import base_depth_interval, refined_depth_hypotheses  # noqa: E402
from ctmvs_jax.losses import LossWeights, nearest_hypothesis_index  # noqa: E402
from ctmvs_jax.model import CTMVSNet  # noqa: E402

FIXTURE = Path(os.environ.get("CTMVS_TRAIN_FIXTURE",
                              SHARED_DIR / "fixtures" / "reference_ctmvsnet_train_a.npz"))
BIG_KERNEL = "DepthNet.dfga.upsample1.conv.weight"
STEPS_PER_EPOCH = 1000  # the fixture's assumed len(TrainImgLoader); irrelevant at step 0
DECIDED_FACTOR = 2.0  # pixels whose top-1/top-2 (or GT-bin) margin exceeds 2x the atol
def parameter_group(key: str) -> str:
    """The fixture's gradient group of an official parameter name (e.g. ``amt_stage2``)."""
    m = re.match(r"feature\.(conv\d|out\d|inner\d)", key)
    if m:
        part = m.group(1)
        if part.startswith("conv"):
            return "featurenet_trunk"
        return f"featurenet_stage{ {'out1': 1, 'out2': 2, 'inner1': 2, 'out3': 3, 'inner2': 3}[part]}_head"
    m = re.match(r"AMT\.(AMT(\d)|dim_reduction_(\d)|smooth_(\d))", key)
    if m:
        return f"amt_stage{m.group(2) or int(m.group(3) or m.group(4)) + 1}"
    m = re.match(r"(cost_regularization|DepthNet\.weight_net)\.(\d)", key)
    if m:
        return f"depthnet_stage{int(m.group(2)) + 1}"
    m = re.match(r"DepthNet\.dfga\.((upsample|output)(\d)|conv0_(\d))", key)
    if m:
        return f"depthnet_stage{int(m.group(3) or int(m.group(4)) + 1) + 1}"
    raise KeyError(f"no gradient group for {key}")


def gradient_tolerance(meta, key: str, reference: np.ndarray) -> tuple[float, str]:
    """``(tolerance, rule)`` for ``max|g - g_ref|`` of one tensor, the fixture's criterion: its
    per-tensor atol, or the coarser per-group rtol times ``max|g_ref|`` (structurally-zero and
    eps-only tensors: atol only)."""
    advice = meta["tolerance_advice"]["grads"]
    special = set(advice["structurally_zero"]["keys"]) | set(advice["eps_only"]["keys"])
    tolerance, rule = advice["atol_per_tensor"][key], "atol"
    if key not in special:
        group = advice["rtol_vs_tensor_max_per_group"][parameter_group(key)] * np.abs(reference).max()
        if group > tolerance:
            tolerance, rule = group, "group rtol"
    return float(tolerance), rule


def _base_fixture(meta) -> Path:
    default = FIXTURE.parent / Path(meta["base_fixture"]["path"]).name
    return Path(os.environ.get("CTMVS_TRAIN_BASE_FIXTURE", default))


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def big_kernel_gradient(inputs: np.ndarray, grad_output: np.ndarray) -> np.ndarray:
    """The ConvTranspose2d(k4, s2, p1) kernel gradient from its factors, float64, torch layout.

    ``dW[i, o, ky, kx] = sum_{b, y, x} in[b, i, y, x] * gout[b, o, 2y - 1 + ky, 2x - 1 + kx]``.
    """
    batch, c_in, h, w = inputs.shape
    c_out = grad_output.shape[1]
    padded = np.pad(grad_output.astype(np.float64), ((0, 0), (0, 0), (1, 1), (1, 1)))
    flat_in = inputs.astype(np.float64).transpose(1, 0, 2, 3).reshape(c_in, -1)
    grad = np.empty((c_in, c_out, 4, 4))
    for ky in range(4):
        for kx in range(4):
            window = padded[:, :, ky: ky + 2 * h: 2, kx: kx + 2 * w: 2]  # [B, O, h, w]
            grad[:, :, ky, kx] = flat_in @ window.transpose(1, 0, 2, 3).reshape(c_out, -1).T
    return grad


def _band_index(band_start: np.ndarray, width: int, out_channels: int) -> np.ndarray:
    """``[C_in, width]`` out-channels of each in-channel's cyclic band (the nonzero kernels)."""
    return (band_start[:, None] + np.arange(width)[None]) % out_channels


def _band(array: np.ndarray, band_start: np.ndarray, width: int) -> np.ndarray:
    """``array[i, (band_start[i] + j) % C_out]`` for every in-channel ``i`` and ``j < width``."""
    index = _band_index(band_start, width, array.shape[1])
    return np.take_along_axis(array, index[:, :, None, None], axis=1)


@functools.lru_cache(maxsize=1)
def load_parity():
    """Run one official training iteration through the port; everything the tests compare."""
    meta = json.loads(FIXTURE.with_suffix(".json").read_text())
    data = dict(np.load(FIXTURE))
    base_path = _base_fixture(meta)
    if not base_path.is_file():
        raise FileNotFoundError(base_path)
    if _sha256(base_path) != meta["base_fixture"]["sha256"]:
        raise ValueError(f"{base_path}: sha256 differs from the train fixture's base_fixture")
    with np.load(base_path) as base:
        state_dict = {k[len("state_dict/"):]: base[k] for k in base.files
                      if k.startswith("state_dict/")}
    config = fixture_model_config(meta)
    model = CTMVSNet(config)
    images = data["inputs/imgs"]
    proj = {s: data[f"inputs/proj_matrices/{s}"] for s in STAGES}
    depth_values = data["inputs/depth_values"]
    shapes = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), images, proj, depth_values))
    variables = variables_from_state_dict(state_dict, shapes)
    frozen = T.unused_parameters(model, variables, images, proj, depth_values)
    train_config = OptimConfig()  # the official recipe: lr 1e-3, warm-up from 1/3, wd 1e-4
    tx = T.make_optimizer(train_config, STEPS_PER_EPOCH, frozen)
    state = T.create_train_state(variables, tx)
    batch = {
        "images": images, "proj_matrices": proj, "depth_values": depth_values,
        "depth": {s: data[f"scene/gt_depth_ref/{s}"] for s in STAGES},
        "mask": {s: data[f"loss/mask/{s}"] for s in STAGES},
        "teacher_hypotheses": {s: data[f"outputs/{s}/depth_values"] for s in STAGES[1:]},
        "teacher_target_index": {s: data[f"loss/{s}/gt_index"] for s in STAGES},
    }
    weights = LossWeights(ce_weight=meta["loss"]["lam1"], fm_weight=0.0,
                          stage_weights=tuple(meta["loss"]["dlossw"]))

    @jax.jit
    def one_iteration(state, batch):
        terms, new_stats, outputs, grads = T.compute_gradients(
            state.params, state.batch_stats, batch, model=model, weights=weights)
        return terms, outputs, grads, state.apply_gradients(grads, tx, new_stats)

    terms, outputs, grads, new_state = jax.device_get(one_iteration(state, batch))

    # The fixture's own gradients through our optimiser (the isolated Adam check).
    reference_grads = {k[len("grads/"):]: v for k, v in data.items() if k.startswith("grads/")}
    big = big_kernel_gradient(data[f"grads_factors/{BIG_KERNEL}/input"],
                              data[f"grads_factors/{BIG_KERNEL}/grad_output"])
    exact_big = big.astype(np.float32)
    band_start = data["big/band_start"]
    band = data[f"grads_band/{BIG_KERNEL}"]
    index = _band_index(band_start, band.shape[1], exact_big.shape[1])
    np.put_along_axis(exact_big, index[:, :, None, None], band, axis=1)
    sample_index = data[f"grads_sample/{BIG_KERNEL}/flat_index"]
    exact_big.reshape(-1)[sample_index] = data[f"grads_sample/{BIG_KERNEL}/value"]
    full_reference = dict(reference_grads, **{BIG_KERNEL: exact_big})
    param_shapes = {"params": shapes["params"]}
    for key in convert.official_name_map(param_shapes):  # no-gradient parameters: zeros
        full_reference.setdefault(key, np.zeros_like(state_dict[key]))
    reference_tree = variables_from_state_dict(full_reference, param_shapes)["params"]
    updates, _ = jax.jit(tx.update)(reference_tree, state.opt_state, state.params)
    isolated = jax.device_get(jax.tree.map(lambda p, u: p + u, state.params, updates))

    return dict(
        meta=meta, data=data, state_dict=state_dict, frozen=frozen, config=config,
        terms=terms, outputs=outputs, lr=float(T.learning_rate_schedule(train_config, STEPS_PER_EPOCH)(0)),
        grads=convert.flax_to_torch({"params": grads}),
        params_after=convert.flax_to_torch({"params": new_state.params}),
        bn_after=convert.flax_to_torch({"batch_stats": new_state.batch_stats}),
        isolated=convert.flax_to_torch({"params": isolated}),
        big_reference=big)


@pytest.fixture(scope="module")
def parity():
    require_file(FIXTURE, "train parity fixture", "CTMVS_TRAIN_FIXTURE")
    require_file(FIXTURE.with_suffix(".json"), "train parity fixture description",
                 "CTMVS_TRAIN_FIXTURE")
    meta = json.loads(FIXTURE.with_suffix(".json").read_text())
    require_file(_base_fixture(meta), "the train fixture's base fixture (weights)",
                 "CTMVS_TRAIN_BASE_FIXTURE")
    return load_parity()


def _nchw(x):
    return np.moveaxis(np.asarray(x), -1, -3)


# ---------------------------------------------------------------------------------- comparisons
# Each returns {name: (max error, tolerance)}; a test passes when every error <= its tolerance.

def compare_outputs(p) -> dict:
    advice = p["meta"]["tolerance_advice"]
    out = {}
    for stage in STAGES:
        atol = advice["outputs_atol"][stage]
        ours = dict(p["outputs"][stage])
        ours["feature_ori"], ours["feature_amt"] = _nchw(ours["feature_ori"]), _nchw(ours["feature_amt"])
        for key in ("prob_volume", "photometric_confidence", "depth_values", "feature_ori",
                    "feature_amt"):
            error = np.abs(np.asarray(ours[key], np.float64) - p["data"][f"outputs/{stage}/{key}"])
            out[f"{stage}/{key}"] = (float(error.max()), atol[key])
        decided = p["data"][f"diag/{stage}/prob_top1_minus_top2"] >= DECIDED_FACTOR * atol["prob_volume"]
        depth_error = np.abs(np.asarray(ours["depth"], np.float64) - p["data"][f"outputs/{stage}/depth"])
        out[f"{stage}/depth (decided pixels)"] = (float(depth_error[decided].max()), atol["depth"])
    return out


def compare_losses(p) -> dict:
    atol = p["meta"]["tolerance_advice"]["loss_atol"]
    out = {f"{s}/ce": (abs(float(p["terms"][f"{s}/ce"]) - float(p["data"][f"loss/{s}/ce"])), atol[s])
           for s in STAGES}
    out["total"] = (abs(float(p["terms"]["total"]) - float(p["data"]["loss/total"])), atol["total"])
    return out


def compare_grads(p, strict: bool = False) -> dict:
    """Every gradient; ``strict``: the fixture's per-tensor atol only (for the report)."""
    advice = p["meta"]["tolerance_advice"]["grads"]["atol_per_tensor"]
    out = {}
    for key, reference in p["data"].items():
        if key.startswith("grads/"):
            name = key[len("grads/"):]
            tolerance = advice[name] if strict else gradient_tolerance(p["meta"], name, reference)[0]
            out[name] = (float(np.abs(p["grads"][name].astype(np.float64) - reference).max()),
                         tolerance)
    ours_big = p["grads"][BIG_KERNEL].astype(np.float64)
    atol = advice[BIG_KERNEL]
    out[f"{BIG_KERNEL} (vs factors)"] = (float(np.abs(ours_big - p["big_reference"]).max()), atol)
    band_start = p["data"]["big/band_start"]
    band = p["data"][f"grads_band/{BIG_KERNEL}"]
    out[f"{BIG_KERNEL} (band)"] = (float(np.abs(_band(ours_big, band_start, band.shape[1]) - band).max()),
                                  atol)
    index = p["data"][f"grads_sample/{BIG_KERNEL}/flat_index"]
    sample = p["data"][f"grads_sample/{BIG_KERNEL}/value"]
    out[f"{BIG_KERNEL} (sample)"] = (float(np.abs(ours_big.reshape(-1)[index] - sample).max()), atol)
    for name in p["meta"]["params_without_grad"]:
        out[f"{name} (no gradient)"] = (float(np.abs(p["grads"][name]).max()), 0.0)
    return out


def compare_batch_norm(p) -> dict:
    advice = p["meta"]["tolerance_advice"]["bn_after"]
    out = {}
    for key, atol in advice["atol_per_key"].items():
        error = np.abs(p["bn_after"][key].astype(np.float64) - p["data"][f"bn_after/{key}"])
        out[key] = (float(error.max()), atol)
    for module in advice["dead_bns_bit_identical"]:
        for leaf in ("running_mean", "running_var"):
            key = f"{module}.{leaf}"
            out[f"{key} (dead, bit-identical)"] = (
                float(np.abs(p["bn_after"][key] - p["state_dict"][key]).max()), 0.0)
    return out


def compare_adam_isolated(p) -> dict:
    atol = p["meta"]["tolerance_advice"]["params_after"]["isolated_atol"]
    out = {}
    for key, reference in p["data"].items():
        if key.startswith("params_after/"):
            name = key[len("params_after/"):]
            out[name] = (float(np.abs(p["isolated"][name].astype(np.float64) - reference).max()), atol)
    ours = p["isolated"][BIG_KERNEL].astype(np.float64)
    band_start = p["data"]["big/band_start"]
    band = p["data"][f"params_after_band/{BIG_KERNEL}"]
    out[f"{BIG_KERNEL} (band)"] = (float(np.abs(_band(ours, band_start, band.shape[1]) - band).max()), atol)
    index = p["data"][f"grads_sample/{BIG_KERNEL}/flat_index"]
    sample = p["data"][f"params_after_sample/{BIG_KERNEL}/value"]
    out[f"{BIG_KERNEL} (sample)"] = (float(np.abs(ours.reshape(-1)[index] - sample).max()), atol)
    return out


def _end_to_end(ours, reference, base, grad_ref, atol_grad, lr):
    """The ``.json``'s end-to-end rule with ``atol_grad`` = the gradient tolerance the gradient
    test holds that tensor to: (trusted max error, untrusted max |step|, trusted count)."""
    g_eff = grad_ref.astype(np.float64) + 1e-4 * base.astype(np.float64)
    trusted = np.abs(g_eff) > atol_grad + np.sqrt(lr * 1e-8 * atol_grad / 8e-7)
    error = np.abs(ours.astype(np.float64) - reference)
    step = np.abs(ours.astype(np.float64) - base)
    return (float(error[trusted].max()) if trusted.any() else 0.0,
            float(step[~trusted].max()) if (~trusted).any() else 0.0, int(trusted.sum()))


def compare_adam_end_to_end(p) -> dict:
    """Trusted elements: |p - p_ref| <= 1e-6; the others: |p - p_base| <= lr (1 + 1e-5) + 2e-7;
    no-gradient parameters bit-identical to the base."""
    data, lr = p["data"], p["lr"]
    atol = p["meta"]["tolerance_advice"]["grads"]["atol_per_tensor"]
    untrusted_tol = lr * (1 + 1e-5) + 2e-7
    out = {}
    for key, reference in data.items():
        if not key.startswith("params_after/"):
            continue
        name = key[len("params_after/"):]
        base = p["state_dict"][name]
        if name in p["meta"]["params_without_grad"]:
            out[f"{name} (no gradient, bit-identical)"] = (
                float(np.abs(p["params_after"][name] - base).max()), 0.0)
            continue
        grad_tol = gradient_tolerance(p["meta"], name, data[f"grads/{name}"])[0]
        trusted_err, untrusted_step, _ = _end_to_end(p["params_after"][name], reference, base,
                                                     data[f"grads/{name}"], grad_tol, lr)
        out[f"{name} (trusted)"] = (trusted_err, 1e-6)
        out[f"{name} (untrusted step)"] = (untrusted_step, untrusted_tol)
    band_start = data["big/band_start"]
    width = data[f"grads_band/{BIG_KERNEL}"].shape[1]
    base = p["state_dict"][BIG_KERNEL]
    ours = p["params_after"][BIG_KERNEL]
    index = data[f"grads_sample/{BIG_KERNEL}/flat_index"]
    for part, pick, reference, grad in (
            ("band", lambda a: _band(a, band_start, width), data[f"params_after_band/{BIG_KERNEL}"],
             data[f"grads_band/{BIG_KERNEL}"]),
            ("sample", lambda a: a.reshape(-1)[index], data[f"params_after_sample/{BIG_KERNEL}/value"],
             data[f"grads_sample/{BIG_KERNEL}/value"])):
        trusted_err, untrusted_step, _ = _end_to_end(pick(ours), reference, pick(base), grad,
                                                     atol[BIG_KERNEL], lr)
        out[f"{BIG_KERNEL} {part} (trusted)"] = (trusted_err, 1e-6)
        out[f"{BIG_KERNEL} {part} (untrusted step)"] = (untrusted_step, untrusted_tol)
    return out


def _assert_within(results: dict) -> None:
    failures = {k: v for k, v in results.items() if not v[0] <= v[1]}
    assert not failures, "\n".join(f"{k}: max error {e:.3g} > tolerance {t:.3g}"
                                   for k, (e, t) in sorted(failures.items()))


# ---------------------------------------------------------------------------------- tests

def test_step_zero_learning_rate_and_frozen_parameters(parity):
    assert parity["lr"] == pytest.approx(parity["meta"]["optimizer"]["lr_used_at_step0"], rel=1e-6)
    official = {convert.flax_path_to_official(("params",) + path) for path in parity["frozen"]}
    assert official == set(parity["meta"]["params_without_grad"])


def test_train_mode_outputs(parity):
    _assert_within(compare_outputs(parity))


def test_ce_targets_and_losses(parity):
    data, advice = parity["data"], parity["meta"]["tolerance_advice"]
    for stage in STAGES:
        ours = np.asarray(nearest_hypothesis_index(
            parity["outputs"][stage]["depth_values"], data[f"scene/gt_depth_ref/{stage}"]))
        clear = (data[f"diag/{stage}/gt_bin_margin"]
                 >= DECIDED_FACTOR * advice["outputs_atol"][stage]["depth_values"])
        np.testing.assert_array_equal(ours[clear], data[f"loss/{stage}/gt_index"][clear])
    _assert_within(compare_losses(parity))


def test_gradients_of_every_parameter(parity):
    _assert_within(compare_grads(parity))


def test_batch_norm_running_statistics(parity):
    _assert_within(compare_batch_norm(parity))


def test_adam_step_on_the_fixture_gradients(parity):
    _assert_within(compare_adam_isolated(parity))


def test_adam_step_end_to_end(parity):
    _assert_within(compare_adam_end_to_end(parity))


def test_free_running_cascade_builds_the_fixture_hypotheses(parity):
    """Our own stage-1 / stage-2 depths give the fixture's next-stage hypotheses (when no
    near-tie pixel picked another bin)."""
    data, config = parity["data"], parity["config"]
    advice = parity["meta"]["tolerance_advice"]["outputs_atol"]
    interval = base_depth_interval(jnp.asarray(data["inputs/depth_values"]))
    height, width = data["inputs/imgs"].shape[-2:]
    for stage in (1, 2):
        prev, name = STAGES[stage - 1], STAGES[stage]
        depth = np.asarray(parity["outputs"][prev]["depth"])
        if np.abs(depth - data[f"outputs/{prev}/depth"]).max() > advice[prev]["depth"]:
            pytest.skip(f"{prev} picked another bin at a near-tie pixel; the teacher-forced "
                        f"tests cover {name}")
        expected = data[f"outputs/{name}/depth_values"]
        hypotheses = refined_depth_hypotheses(
            jnp.asarray(depth), config.ndepths[stage], config.depth_interval_ratios[stage] * interval,
            (height, width), expected.shape[-2:])
        np.testing.assert_allclose(hypotheses, expected, rtol=0, atol=advice[name]["depth_values"])


if __name__ == "__main__":
    jax.config.update("jax_default_matmul_precision", "highest")
    results = load_parity()
    strict_grads = functools.partial(compare_grads, strict=True)
    for title, compare in (("outputs", compare_outputs), ("losses", compare_losses),
                           ("gradients", compare_grads),
                           ("gradients, fixture atol only", strict_grads),
                           ("batch norm", compare_batch_norm),
                           ("adam isolated", compare_adam_isolated),
                           ("adam end to end", compare_adam_end_to_end)):
        rows = compare(results)
        ratio = {k: e / t if t else (0.0 if e == 0 else np.inf) for k, (e, t) in rows.items()}
        worst = max(ratio, key=ratio.get)
        print(json.dumps({"quantity": title, "n": len(rows), "worst": worst,
                          "max_error": rows[worst][0], "tolerance": rows[worst][1],
                          "max_error_over_tolerance": ratio[worst],
                          "n_within": sum(e <= t for e, t in rows.values())}))

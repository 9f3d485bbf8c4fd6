"""Training: the schedule, the optimiser (coupled decay, frozen dead branches), the pmapped step
(2 devices == 1 device on the concatenated batch, in one subprocess), non-finite steps, a
synthetic run that learns, exact resume, corrupt and mismatched checkpoints, the CLI's errors,
recovery from a corrupt newest step, SIGTERM stops, unwritable folders and failed saves, and
resumes refused on changed settings.

One tiny model (ndepths 16/8/8) at 64x64, N=2, 2 samples per device: every in-process run shares
one compiled train step and one eval step (``build_step_functions`` caches them).
"""

import bisect
import dataclasses
import json
import logging
import os
import pickle
import shutil
import signal
import struct
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from flax.traverse_util import flatten_dict, unflatten_dict

from conftest import (adam_first_moments, adam_step_gradients, load_script, small_model_config,
                      start_on_two_devices)
from ctmvs_jax import convert, weights
from ctmvs_jax import train as T
from ctmvs_jax.config import Config, DataConfig, LossConfig, OptimConfig, TrainConfig, get_preset
from ctmvs_jax.data import layouts, synthetic

TINY = small_model_config()
SIZE, VIEWS, PER_DEVICE = 64, 2, 2
STEPS_FULL, STEPS_CUT = 6, 3
LEARNING_EPOCHS = 2
DEAD_BRANCHES = {(f"cost_regularization_{s}", branch, *leaf)
                 for s, branch in ((0, "conv0_12"), (1, "conv0_0"), (2, "conv0_0"))
                 for leaf in (("conv", "kernel"), ("bn", "scale"), ("bn", "bias"))}


def make_config(root, **train) -> Config:
    """The test run: fields that shape the optimiser are the same for every run (one compile)."""
    data = DataConfig(dataset="dtu", root=str(root), train_list=str(root / "train.txt"),
                      val_list=str(root / "val.txt"), num_views=VIEWS, height=SIZE, width=SIZE,
                      num_workers=1, prefetch=2)
    optim = OptimConfig(lr=1e-3, warmup_iters=5, lr_milestones=(100,))
    base = TrainConfig(batch_size=PER_DEVICE, epochs=LEARNING_EPOCHS, log_every=2, image_every=4,
                       max_val_batches=4)
    return Config("test", TINY, data, optim, LossConfig(), dataclasses.replace(base, **train))


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    scenes = synthetic.generate_scenes(2, seed=20, height=SIZE, width=SIZE, num_views=5)
    return layouts.write_dtu_train_layout(tmp_path_factory.mktemp("dtu_train"), scenes)


@pytest.fixture(scope="module")
def setup(data_root):
    return T.setup_training(make_config(data_root))


@pytest.fixture(scope="module")
def first_batch(setup):
    setup.train_pipe.restore({"epoch": 0, "step": 0})
    batch = T.device_arrays(next(iter(setup.train_pipe)))
    setup.train_pipe.restore({"epoch": 0, "step": 0})
    return batch


# ------------------------------------------------------------------------------ schedule, optimiser

def official_lr(step, config: OptimConfig, steps_per_epoch: int) -> float:
    """The official WarmupMultiStepLR.get_lr (utils.py), in plain Python."""
    milestones = [m * steps_per_epoch for m in config.lr_milestones]
    factor = 1.0
    if step < config.warmup_iters:
        alpha = step / config.warmup_iters
        factor = config.warmup_factor * (1 - alpha) + alpha
    return config.lr * factor * config.lr_gamma ** bisect.bisect_right(milestones, step)


@pytest.mark.parametrize("preset", ["dtu", "blendedmvs"])
def test_schedule_follows_the_official_warmup_multistep(preset):
    config = get_preset(preset).optim
    spe = 1000
    schedule = T.learning_rate_schedule(config, spe)
    steps = [0, 1, 250, 499, 500, 501, 5999, 6000, 7999, 8000, 9999, 10000, 11999, 12000, 13999,
             14000, 15999]
    for step in steps:
        np.testing.assert_allclose(float(schedule(step)), official_lr(step, config, spe), rtol=1e-6,
                                   err_msg=f"{preset} step {step}")
    np.testing.assert_allclose(float(schedule(0)), 1e-3 / 3 if preset == "dtu" else 2e-4 / 3, rtol=1e-6)
    assert float(schedule(13000)) == pytest.approx(config.lr * (0.125 if preset == "dtu" else 0.25))


def test_adam_has_coupled_decay_and_frozen_leaves_do_not_move():
    config = OptimConfig(warmup_iters=0)
    params = {"w": jnp.array([1.0, -2.0, 3e-1]), "dead": {"kernel": jnp.array([5.0, -5.0])}}
    grads = {"w": jnp.array([1e-5, -2.0, 0.0]), "dead": {"kernel": jnp.zeros(2)}}
    tx = T.make_optimizer(config, 10, frozen={("dead", "kernel")})
    state = tx.init(params)
    updates, _ = tx.update(grads, state, params)
    new = optax.apply_updates(params, updates)
    # torch step 1: g_eff = g + wd * p; p -= lr * g_eff / (|g_eff| + eps)
    g_eff = np.asarray(grads["w"]) + 1e-4 * np.asarray(params["w"])
    expected = np.asarray(params["w"]) - 1e-3 * g_eff / (np.abs(g_eff) + 1e-8)
    np.testing.assert_allclose(new["w"], expected, rtol=1e-6)
    np.testing.assert_array_equal(new["dead"]["kernel"], params["dead"]["kernel"])
    assert not any(np.shape(x) == (2,) for x in jax.tree.leaves(state))  # no Adam state for it


def test_dead_branches_are_found_from_the_model_structure(setup):
    assert setup.frozen == DEAD_BRANCHES


def test_batch_size_must_divide_over_the_devices():
    config = TrainConfig(global_batch_size=3)
    with pytest.raises(T.BatchSizeError, match=r"global_batch_size=3 does not divide over the 2 devices"):
        T.per_device_batch_size(config, device_count=2, local_device_count=2)
    assert T.per_device_batch_size(TrainConfig(global_batch_size=8), 4, 2) == 2
    assert T.per_device_batch_size(TrainConfig(batch_size=3), 4, 2) == 3


# ------------------------------------------------------------------------------ the step

TWO_DEVICE_SCRIPT = textwrap.dedent("""
    import os, pickle, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax
    import numpy as np
    jax.config.update("jax_default_matmul_precision", "highest")
    from flax.jax_utils import unreplicate
    from ctmvs_jax import train as T

    with open(sys.argv[1], "rb") as f:
        job = pickle.load(f)
    assert jax.local_device_count() == 2, jax.devices()
    steps = T.build_step_functions(job["model"], job["optim"], job["loss"], job["steps_per_epoch"],
                                   job["frozen"])
    state = T.replicate(job["state"])
    # [1 device, 2 samples] -> [2 devices, 1 sample]
    batch = jax.tree.map(lambda x: np.asarray(x).reshape((2, 1) + np.shape(x)[2:]), job["batch"])
    new_state, metrics, _ = steps.train_step(state, batch)
    new_state = jax.device_get(new_state)
    replicas_equal = all(np.array_equal(x[0], x[1]) for x in jax.tree.leaves(new_state))
    with open(sys.argv[2], "wb") as f:
        pickle.dump({"state": jax.tree.map(lambda x: x[0], new_state),
                     "metrics": jax.device_get(metrics), "replicas_equal": replicas_equal}, f)
""")


@pytest.fixture(scope="module")
def two_device_step(setup, first_batch, tmp_path_factory):
    """Start the 2-device run of one step in a subprocess (it compiles while we do other work)."""
    folder = tmp_path_factory.mktemp("two_devices")
    job = {"model": TINY, "optim": make_config(Path(".")).optim, "loss": LossConfig(),
           "steps_per_epoch": setup.train_pipe.steps_per_epoch, "frozen": setup.frozen,
           "state": jax.device_get(setup.state), "batch": first_batch}
    with open(folder / "job.pkl", "wb") as f:
        pickle.dump(job, f)
    process = start_on_two_devices(TWO_DEVICE_SCRIPT, folder / "job.pkl", folder / "out.pkl")
    yield process, folder / "out.pkl"
    if process.poll() is None:
        process.kill()


@pytest.fixture(scope="module")
def one_device_step(setup, first_batch):
    """One step on one device with the concatenated batch (the compiled step every run shares)."""
    new_state, metrics, _ = setup.steps.train_step(T.replicate(setup.state), first_batch)
    return jax.device_get(jax.tree.map(lambda x: x[0], new_state)), jax.device_get(metrics)


def test_pmap_on_two_devices_equals_one_device_on_the_concatenated_batch(two_device_step,
                                                                         one_device_step, setup):
    process, out_path = two_device_step
    log, _ = process.communicate(timeout=900)
    assert process.returncode == 0, log[-4000:]
    with open(out_path, "rb") as f:
        two = pickle.load(f)
    one_state, one_metrics = one_device_step
    assert two["replicas_equal"], "the devices' states diverged"
    for key in ("loss/total", "loss/stage1/ce", "loss/stage3/fm", "stage3/abs_depth_error"):
        np.testing.assert_allclose(two["metrics"][key][0], one_metrics[key][0], rtol=2e-5, err_msg=key)
    # Gradients (through Adam's first moment): float32 reduction-order noise only. Train-mode
    # gradients of this network amplify rounding noise (nearly uniform probabilities, ReLU and
    # BatchNorm kinks; see test_train_parity.py), so a single element may move by a few percent
    # of its tensor's max while the whole gradient agrees to ~1e-5; tensors whose gradient is
    # structurally zero (a DCN bias before a train-mode BatchNorm) hold pure rounding noise,
    # hence the floor relative to the largest gradient.
    two_mu = adam_first_moments(two["state"].opt_state)
    one_mu = adam_first_moments(one_state.opt_state)
    assert set(two_mu) == set(one_mu) == set(flatten_dict(one_state.params)) - DEAD_BRANCHES
    floor = 1e-6 * max(np.abs(b).max() for b in one_mu.values())
    for path, b in one_mu.items():
        np.testing.assert_allclose(two_mu[path], b, rtol=0, atol=5e-2 * np.abs(b).max() + floor,
                                   err_msg=str(path))
    flat = lambda moments: np.concatenate([np.ravel(moments[p]) for p in sorted(one_mu)])
    relative = np.linalg.norm(flat(two_mu) - flat(one_mu)) / np.linalg.norm(flat(one_mu))
    # AMD EPYC with AVX-512 (2026-12-21 and -22) gives 2.0e-3, deterministically; earlier
    # machines stayed under 1e-3. Where it lives (the moments dumped, 2026-12-22): the cost
    # U-Nets agree to 6e-7-5e-5 and DepthNet to 1e-4 (so both runs built the same stage
    # hypotheses: fixing them would not change this), AMT to 5e-4, the stage-2 feature head and
    # the trunk under it to 2-6e-3, the stage-1/3 heads to 2-3e-5. With fm_weight=0 the whole
    # is 4.8e-4: the FM term carries it (in the feature network its gradient is ~100x the CE's,
    # through clipped ratios). Without the gradient pmean each device would keep its own
    # sample's gradient, O(1) away.
    assert relative <= 5e-3, relative
    # The two-device grad_norm is the norm of the gradient it applied (the devices' mean, not a
    # mean of per-device norms; the one-device run's is checked in
    # test_one_step_updates_all_but_the_dead_branches). Across the runs the norms differ by at
    # most their gradients' difference (bounded above): measured 1.4e-5 and 1.3e-4 relative on
    # two data sets, while the gradients moved 6.5e-4 and 2.7e-3 (2026-12-24, AVX2).
    applied = adam_step_gradients(two["state"].opt_state, setup.state.params,
                                  make_config(Path(".")).optim)
    np.testing.assert_allclose(two["metrics"]["grad_norm"][0], np.linalg.norm(flat(applied)),
                               rtol=1e-4)
    for a, b in zip(jax.tree.leaves(two["state"].batch_stats), jax.tree.leaves(one_state.batch_stats)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # An Adam step-1 update is -lr * sign(g + wd * p): where the gradient is clearly away from 0
    # both runs take the same step; elsewhere float noise may flip it (at most 2 lr apart).
    lr = float(one_metrics["lr"][0])
    two_params = flatten_dict(two["state"].params)
    for path, b in flatten_dict(one_state.params).items():
        a = two_params[path]
        assert np.abs(a - b).max() <= 2 * lr * (1 + 1e-5), path
        if path in one_mu:
            clear = np.abs(one_mu[path]) > 0.1 * np.abs(one_mu[path]).max() + floor
            np.testing.assert_allclose(a[clear], b[clear], rtol=0, atol=1e-6, err_msg=str(path))


def test_one_step_updates_all_but_the_dead_branches(setup, one_device_step):
    new_state, metrics = one_device_step
    assert metrics["finite"][0] == 1.0 and int(new_state.step) == 1
    before = flatten_dict(setup.state.params)
    after = flatten_dict(new_state.params)
    unchanged = {path for path in before if np.array_equal(after[path], before[path])}
    assert unchanged == DEAD_BRANCHES
    np.testing.assert_allclose(metrics["lr"][0], 1e-3 / 3, rtol=1e-6)
    # grad_norm is the gradients' L2 norm: after one step Adam's first moment is
    # (1 - b1) * (g + wd * p), so g comes back from it up to float rounding.
    grads = adam_step_gradients(new_state.opt_state, setup.state.params,
                                make_config(Path(".")).optim).values()
    np.testing.assert_allclose(metrics["grad_norm"][0],
                               np.sqrt(sum(np.sum(np.square(g, dtype=np.float64)) for g in grads)),
                               rtol=1e-4)


def test_the_loop_waits_for_the_oldest_step_past_its_in_flight_limit():
    # ~0.1-0.5 s of matrix products per call, dispatched asynchronously
    @jax.jit
    def slow_step(x):
        for _ in range(8):
            x = jnp.tanh(x @ x)
        return x

    x = jnp.full((1024, 1024), 1e-3, jnp.float32)
    slow_step(x).block_until_ready()
    in_flight = T.StepsInFlight(limit=1)
    first = slow_step(x)
    in_flight.add(first)
    assert len(in_flight) == 1
    second = slow_step(first)
    in_flight.add(second)  # over the limit: returns only once the first has finished
    assert first.is_ready() and len(in_flight) == 1
    jax.block_until_ready(second)
    assert T.STEPS_IN_FLIGHT >= 1
    with pytest.raises(ValueError, match="limit must be >= 1"):
        T.StepsInFlight(limit=0)


def test_non_finite_loss_leaves_the_state_untouched(setup, first_batch):
    poisoned = dict(first_batch, images=np.full_like(first_batch["images"], np.nan))
    new_state, metrics, _ = setup.steps.train_step(T.replicate(setup.state), poisoned)
    new_state = jax.device_get(jax.tree.map(lambda x: x[0], new_state))
    assert metrics["finite"][0] == 0.0
    assert int(new_state.skipped_steps) == 1 and int(new_state.step) == 0
    for a, b in zip(jax.tree.leaves(new_state.params), jax.tree.leaves(setup.state.params)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(new_state.batch_stats), jax.tree.leaves(setup.state.batch_stats)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(new_state.opt_state), jax.tree.leaves(setup.state.opt_state)):
        np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------------------ runs

def _event_tags(workdir: Path) -> set[str]:
    """Tags in the TensorBoard event files (TFRecord framing, read with tensorboardX's protos)."""
    from tensorboardX.proto import event_pb2

    tags = set()
    for path in workdir.glob("events.out.tfevents.*"):
        data = path.read_bytes()
        offset = 0
        while offset + 12 <= len(data):
            (length,) = struct.unpack("<Q", data[offset:offset + 8])
            record = data[offset + 12: offset + 12 + length]
            offset += 12 + length + 4
            event = event_pb2.Event.FromString(record)
            tags.update(v.tag for v in event.summary.value)
    return tags


@pytest.fixture(scope="module")
def learning_run(data_root, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("learning")
    config = make_config(data_root, validate_at_start=True)
    return workdir, T.train_and_evaluate(config, workdir, progress=False)


def test_synthetic_run_learns(learning_run, setup):
    workdir, result = learning_run
    history = result["val_history"]
    assert [it for it, _ in history] == [0, setup.train_pipe.steps_per_epoch,
                                         2 * setup.train_pipe.steps_per_epoch]
    start = history[0][1]["val/stage3/abs_depth_error"]
    end = history[-1][1]["val/stage3/abs_depth_error"]
    assert end < 0.7 * start, [h["val/stage3/abs_depth_error"] for _, h in history]
    assert result["skipped_steps"] == 0
    tags = _event_tags(workdir)
    for tag in ("train/loss/total", "train/loss/stage1/ce", "train/loss/stage2/fm", "train/lr",
                "train/grad_norm", "train/skipped_steps", "train/stage3/within_2mm",
                "val/stage3/abs_depth_error", "val/stage3/epe", "train/ref_image",
                "train/depth_pred", "val/depth_gt", "val/depth_error"):
        assert tag in tags, tag
    checkpoints = T.Checkpoints(workdir / "checkpoints")
    steps = checkpoints.steps()
    checkpoints.close()
    assert steps[-1] == result["iteration"] == LEARNING_EPOCHS * setup.train_pipe.steps_per_epoch


@pytest.fixture(scope="module")
def resume_runs(data_root, tmp_path_factory):
    full_dir, cut_dir = tmp_path_factory.mktemp("full"), tmp_path_factory.mktemp("cut")
    full = T.train_and_evaluate(make_config(data_root, max_steps=STEPS_FULL,
                                            checkpoint_every=STEPS_CUT), full_dir, progress=False)
    cut = T.train_and_evaluate(make_config(data_root, max_steps=STEPS_CUT), cut_dir, progress=False)
    resumed = T.train_and_evaluate(make_config(data_root, max_steps=STEPS_FULL), cut_dir,
                                   resume=True, progress=False)
    return dict(full=full, cut=cut, resumed=resumed, full_dir=full_dir)


def test_interrupt_and_resume_equals_an_uninterrupted_run(resume_runs):
    full, cut, resumed = resume_runs["full"], resume_runs["cut"], resume_runs["resumed"]
    assert cut["iteration"] == STEPS_CUT and resumed["iteration"] == full["iteration"] == STEPS_FULL
    for part in ("params", "batch_stats", "opt_state", "step", "skipped_steps"):
        for a, b in zip(jax.tree.leaves(getattr(resumed["state"], part)),
                        jax.tree.leaves(getattr(full["state"], part))):
            np.testing.assert_array_equal(a, b, err_msg=part)
    assert not np.array_equal(jax.tree.leaves(cut["state"].params)[0],
                              jax.tree.leaves(full["state"].params)[0])


def test_a_corrupt_latest_checkpoint_is_reported_and_the_previous_used(resume_runs, setup,
                                                                      tmp_path, caplog):
    folder = tmp_path / "checkpoints"
    shutil.copytree(resume_runs["full_dir"] / "checkpoints", folder)
    listing = T.Checkpoints(folder)
    assert listing.steps() == [STEPS_CUT, STEPS_FULL]
    listing.close()
    for path in (folder / str(STEPS_FULL) / "state").rglob("*"):
        if path.is_file():
            path.write_bytes(b"\x00garbage" * 3)
    checkpoints = T.Checkpoints(folder)
    with caplog.at_level(logging.WARNING, logger="ctmvs_jax.training"):
        state, meta, step = checkpoints.restore(setup.state)
    checkpoints.close()
    assert step == STEPS_CUT and int(state.step) == STEPS_CUT
    assert meta["data"] == {"epoch": 0, "step": STEPS_CUT}
    assert f"checkpoint {folder / str(STEPS_FULL)} is unreadable" in caplog.text
    assert f"falling back to step {STEPS_CUT}" in caplog.text


def test_a_checkpoint_of_another_config_is_rejected_clearly(resume_runs, setup):
    path = ("feature", "conv0_0", "conv", "kernel")
    flat = flatten_dict(setup.state.params)
    flat[path] = np.zeros((3, 3, 3, 16), np.float32)  # a wider FeatureNet
    other = setup.state.replace(params=unflatten_dict(flat))
    checkpoints = T.Checkpoints(resume_runs["full_dir"] / "checkpoints")
    with pytest.raises(weights.WeightsMismatchError,
                       match=r"params/feature/conv0_0/conv/kernel \(official feature\.conv0\.0\.conv"
                             r"\.weight\): expected \(3, 3, 3, 16\), got \(3, 3, 3, 8\)"):
        checkpoints.restore(other)
    checkpoints.close()


# ------------------------------------------------------------------------------ the CLI

def _cli():
    return load_script("train.py")


def test_cli_reports_a_missing_data_folder(tmp_path, capsys):
    cli = _cli()
    missing = tmp_path / "nowhere"
    assert cli.main(["--preset", "synthetic", "--data", str(missing)]) == 2
    err = capsys.readouterr().err
    assert f"the data folder {missing.resolve()} does not exist" in err
    assert "--generate-synthetic" in err


def test_setup_checks_every_view_of_both_splits_before_compiling(data_root, tmp_path):
    """A view the pair list names but another writer left out (here: one image of the validation
    scan) is one error naming the file in the set-up, not a crash hours into the run."""
    from ctmvs_jax.data import build_dataset

    root = tmp_path / "dtu"
    shutil.copytree(data_root, root)
    config = make_config(root)
    datasets = {split: build_dataset(config.data, split) for split in ("train", "val")}
    T.check_inputs(datasets)
    val_scan = datasets["val"].scans[0]
    missing = root / "Rectified" / f"{val_scan}_train" / "rect_003_2_r5000.png"
    missing.unlink()
    with pytest.raises(FileNotFoundError, match=f"missing image: expected {missing.resolve()}"):
        T.check_inputs(datasets)
    with pytest.raises(FileNotFoundError, match="rect_003_2_r5000.png"):
        T.setup_training(config)  # raised before any compile


def test_cli_keeps_a_list_given_with_set_and_fills_in_the_other(data_root, tmp_path):
    cli = _cli()
    own = tmp_path / "val_own.txt"
    own.write_text("scan1\n")
    args = cli.build_parser("dtu").parse_args(["--preset", "dtu", "--data", str(data_root),
                                               "--set", f"data.val_list={own}"])
    data = cli.build_config(args).data
    assert data.val_list == str(own) and data.train_list == str(data_root / "train.txt")


def test_cli_overrides_and_presets(capsys, data_root):
    cli = _cli()
    assert cli.main(["--preset", "blendedmvs", "--data", str(data_root), "--set", "train.lr=5e-4",
                     "model.dtype=bfloat16", "--print-config"]) == 0
    import json

    printed = json.loads(capsys.readouterr().out)
    assert printed["optim"]["lr"] == 5e-4 and printed["model"]["dtype"] == "bfloat16"
    assert printed["data"]["num_views"] == 4 and printed["data"]["height"] == 576
    assert printed["optim"]["lr_milestones"] == [6, 10, 14]
    assert cli.main(["--preset", "dtu", "--set", "train.nonsense=1", "--print-config"]) == 2
    assert "TrainConfig has no field 'nonsense'" in capsys.readouterr().err


def test_load_variables_from_a_relative_checkpoint_folder(resume_runs, setup, monkeypatch):
    """``--init-from runs/x/checkpoints`` and ``python -m ctmvs_jax.demo export`` take paths
    relative to the working directory (orbax itself wants absolute ones)."""
    monkeypatch.chdir(resume_runs["full_dir"])
    template = {"params": setup.state.params, "batch_stats": setup.state.batch_stats}
    variables = weights.load_variables("checkpoints", template=template)
    for a, b in zip(jax.tree.leaves(variables["params"]),
                    jax.tree.leaves(resume_runs["full"]["state"].params)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("prefix", ["state_dict/", "module."])
def test_init_from_reads_prefixed_state_dicts(data_root, resume_runs, prefix, tmp_path):
    """``train.init_from`` goes through ctmvs_jax.weights like eval.py: a ``state_dict/``- or
    ``module.``-prefixed official-name .npz (which the old loader refused) starts the run with
    exactly its weights."""
    trained = resume_runs["full"]["state"]
    source = jax.device_get({"params": trained.params, "batch_stats": trained.batch_stats})
    path = tmp_path / "init.npz"
    weights.save_state_dict_npz(path, {prefix + k: v
                                       for k, v in convert.flax_to_torch(source).items()})
    started = T.setup_training(make_config(data_root, init_from=str(path)))
    got = {"params": started.state.params, "batch_stats": started.state.batch_stats}
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(source)):
        np.testing.assert_array_equal(a, b)
    assert int(started.state.step) == 0


def test_the_best_checkpoint_survives_a_restart(tmp_path):
    """Keep the last k plus the best by validation error, also across re-opened managers (a
    resumed run): the metrics must be on disk, not only in the first manager's memory."""
    state = {"w": np.arange(3, dtype=np.float32)}
    metric = T.BEST_METRIC
    first = T.Checkpoints(tmp_path, keep=1)
    first.save(1, state, {"i": 1}, {metric: 1.0})
    first.save(2, state, {"i": 2}, {metric: 5.0})
    first.close()
    second = T.Checkpoints(tmp_path, keep=1)
    second.save(3, state, {"i": 3}, {metric: 9.0})
    second.save(4, state, {"i": 4})  # an intermediate checkpoint without validation
    second.close()
    assert T.Checkpoints(tmp_path, keep=1).steps() == [1, 4]


def test_an_epoch_end_checkpoint_keeps_its_validation_metrics(data_root, setup, tmp_path,
                                                              caplog):
    """``checkpoint_every`` = the epoch length (the synthetic preset): the epoch-end step is saved
    once, with the validation metrics that the best-of retention ranks by. The run says when
    its first step starts compiling and when it is ready (a cold compile takes minutes)."""
    steps = setup.train_pipe.steps_per_epoch
    config = make_config(data_root, epochs=1, checkpoint_every=steps, image_every=0)
    caplog.set_level(logging.INFO, logger="ctmvs_jax.training.loop")
    T.train_and_evaluate(config, tmp_path, progress=False, setup=_reused(setup, steps))
    said = [r.getMessage() for r in caplog.records if r.name == "ctmvs_jax.training.loop"]
    ready = [m for m in said if m.startswith("train step ready after ")]
    assert len(ready) == 1 and float(ready[0].split()[-2]) >= 0, said
    assert said.index(ready[0]) == 1 + said.index(next(m for m in said if m.startswith(
        "compiling the train step")))
    step_dir = tmp_path / "checkpoints" / str(steps)
    assert sorted(p.name for p in step_dir.iterdir() if p.is_dir()) == ["meta", "metrics", "state"]
    assert T.BEST_METRIC in json.loads((step_dir / "metrics" / "metrics").read_text())


# ------------------------------------------------------------------------------ recovery and stops

def _reused(setup, total: int) -> T.TrainingSetup:
    """The module's set-up for another run of ``total`` iterations from the data's start (no new
    initialiser compile)."""
    setup.train_pipe.restore({"epoch": 0, "step": 0})
    return setup._replace(total_iterations=total)


def _copy_run(resume_runs, tmp_path) -> Path:
    workdir = tmp_path / "run"
    shutil.copytree(resume_runs["full_dir"] / "checkpoints", workdir / "checkpoints")
    return workdir


def _truncate_step(step_dir: Path) -> None:
    for path in (step_dir / "state").rglob("*"):
        if path.is_file():
            os.truncate(path, path.stat().st_size // 2)


def test_a_corrupt_newest_step_is_retrained_replaced_and_never_outlives_a_good_one(
        resume_runs, data_root, setup, tmp_path, caplog):
    workdir = _copy_run(resume_runs, tmp_path)
    folder = workdir / "checkpoints"
    _truncate_step(folder / str(STEPS_FULL))
    # eval.py --checkpoint DIR / train.py --init-from DIR: the newest readable step
    template = {"params": setup.state.params, "batch_stats": setup.state.batch_stats}
    loaded = weights.load_variables(folder, template=template)
    for a, b in zip(jax.tree.leaves(loaded["params"]),
                    jax.tree.leaves(resume_runs["cut"]["state"].params)):
        np.testing.assert_array_equal(a, b)
    with caplog.at_level(logging.WARNING, logger="ctmvs_jax.training"):
        resumed = T.train_and_evaluate(make_config(data_root, max_steps=STEPS_FULL,
                                                   keep_checkpoints=1),
                                       workdir, resume=True, progress=False,
                                       setup=_reused(setup, STEPS_FULL))
    assert f"moved to {folder / f'corrupt-{STEPS_FULL}'}" in caplog.text
    checkpoints = T.Checkpoints(folder, keep=1)
    # the retrained step replaced the corrupt one; retention (keep 1) dropped the older good one
    assert checkpoints.steps() == [STEPS_FULL]
    state, meta, step = checkpoints.restore(setup.state)
    checkpoints.close()
    assert step == STEPS_FULL and meta["iteration"] == STEPS_FULL
    for a, b, c in zip(jax.tree.leaves(state.params), jax.tree.leaves(resumed["state"].params),
                       jax.tree.leaves(resume_runs["full"]["state"].params)):
        np.testing.assert_array_equal(a, c)
        np.testing.assert_array_equal(b, c)


def test_sigterm_saves_the_current_step_and_the_run_resumes_exactly(resume_runs, data_root,
                                                                   setup, tmp_path):
    workdir = tmp_path / "preempted"

    def preempt(iteration):
        if iteration == 2:
            signal.raise_signal(signal.SIGTERM)

    before = signal.getsignal(signal.SIGTERM)
    stopped = T.train_and_evaluate(make_config(data_root, max_steps=STEPS_FULL), workdir,
                                   progress=False, on_step=preempt,
                                   setup=_reused(setup, STEPS_FULL))
    assert signal.getsignal(signal.SIGTERM) == before
    assert stopped["interrupted"] == signal.SIGTERM and stopped["iteration"] == 2
    checkpoints = T.Checkpoints(workdir / "checkpoints")
    assert checkpoints.steps() == [2]
    checkpoints.close()
    resumed = T.train_and_evaluate(make_config(data_root, max_steps=STEPS_FULL), workdir,
                                   resume=True, progress=False, setup=_reused(setup, STEPS_FULL))
    assert resumed["iteration"] == STEPS_FULL and resumed["interrupted"] is None
    for a, b in zip(jax.tree.leaves(resumed["state"]),
                    jax.tree.leaves(resume_runs["full"]["state"])):
        np.testing.assert_array_equal(a, b)


def test_the_cli_reports_a_stop_in_one_line(monkeypatch, capsys, tmp_path):
    from ctmvs_jax import compilation, training
    from ctmvs_jax.cli import train as train_cli

    monkeypatch.setattr(training, "setup_training", lambda config: None)
    monkeypatch.setattr(training, "train_and_evaluate", lambda *a, **k: {
        "interrupted": signal.SIGTERM, "iteration": 7})
    workloads = []  # the allocator settings train.py asks for
    monkeypatch.setattr(compilation, "prepare_cpu_process", workloads.append)
    code = train_cli.main(["--preset", "synthetic", "--workdir", str(tmp_path), "--no-progress"])
    assert code == 128 + signal.SIGTERM and workloads == ["training"]
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"train.py: stopped by SIGTERM at iteration 7; checkpoint saved in "
                       f"{tmp_path / 'checkpoints'}; continue with --resume")


def test_an_unwritable_run_folder_is_refused_before_compiling(monkeypatch, capsys, tmp_path):
    from ctmvs_jax import training
    from ctmvs_jax.cli import train as train_cli

    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setattr(training, "setup_training",
                        lambda config: pytest.fail("set up (compiled) before checking the folder"))
    code = train_cli.main(["--preset", "synthetic", "--workdir", str(blocker / "run"),
                           "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert f"run folder {(blocker / 'run').resolve()} is not writable" in err[0]


def test_a_failed_background_save_stops_the_run_at_the_next_step(data_root, setup, tmp_path,
                                                                  monkeypatch):
    import orbax.checkpoint as ocp

    saved = []
    original = ocp.CheckpointManager.save

    def save(self, step, *args, **kwargs):
        result = original(self, step, *args, **kwargs)
        saved.append(step)
        return result

    def check_for_errors(self):  # what orbax raises once the save thread has failed
        if saved:
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(ocp.CheckpointManager, "save", save)
    monkeypatch.setattr(ocp.CheckpointManager, "check_for_errors", check_for_errors)
    steps_run = []
    with pytest.raises(T.RunError, match=r"saving a checkpoint under .* failed \(OSError: "
                                         r"\[Errno 28\] No space left on device\)"):
        T.train_and_evaluate(make_config(data_root, max_steps=STEPS_FULL, checkpoint_every=1),
                             tmp_path / "full_disk", progress=False, on_step=steps_run.append,
                             setup=_reused(setup, STEPS_FULL))
    assert saved == [1] and steps_run == [1]  # stopped at the step after the failed save


def test_resume_refuses_changed_settings_naming_them(resume_runs, data_root, setup, tmp_path):
    workdir = _copy_run(resume_runs, tmp_path)
    config = make_config(data_root, max_steps=STEPS_FULL)
    changed = dataclasses.replace(
        config, optim=dataclasses.replace(config.optim, lr=5e-4),
        model=dataclasses.replace(config.model, attention_heads=4),
        train=dataclasses.replace(config.train, epochs=9))  # the loop's length may change
    with pytest.raises(T.ConfigChangedError) as err:
        T.train_and_evaluate(changed, workdir, resume=True, progress=False, setup=setup)
    message = str(err.value)
    assert "model.attention_heads: 8 -> 4; optim.lr: 0.001 -> 0.0005." in message
    assert "train.epochs" not in message and "--allow-config-change" in message
    checkpoints = T.Checkpoints(workdir / "checkpoints")
    assert checkpoints.steps() == [STEPS_CUT, STEPS_FULL]  # nothing touched
    checkpoints.close()


def test_config_differences_reads_older_stored_layouts():
    config = make_config(Path("/data"))
    stored = json.loads(json.dumps(dataclasses.asdict(config)))
    assert T.config_differences(stored, config) == []
    flat = dict(stored)  # a run stored before optim / loss had their own sections
    flat["train"] = {**stored["train"], **stored["optim"], **stored["loss"], "rng_seed_unused": 0}
    del flat["optim"], flat["loss"]
    assert T.config_differences(flat, config) == []
    faster = dataclasses.replace(config, optim=dataclasses.replace(config.optim, lr=2e-3),
                                 data=dataclasses.replace(config.data, root="/moved"))
    assert T.config_differences(flat, faster) == ["optim.lr: 0.001 -> 0.002"]


def test_a_checkpoint_with_the_old_rng_key_still_resumes(setup, tmp_path):
    state = jax.device_get(setup.state)
    legacy = {f.name: getattr(state, f.name) for f in dataclasses.fields(state)}
    legacy["rng"] = np.asarray(jax.random.key_data(jax.random.PRNGKey(0)))
    checkpoints = T.Checkpoints(tmp_path)
    checkpoints.save(5, legacy, {"data": {"epoch": 0, "step": 5}})
    checkpoints.wait()
    restored, meta, step = checkpoints.restore(setup.state)
    checkpoints.close()
    assert step == 5 and isinstance(restored, T.TrainState)
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(state)):
        np.testing.assert_array_equal(a, b)

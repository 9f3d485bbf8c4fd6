"""ctmvs_jax.weights: every weights format through every entry point that reads weights (the
weights API, eval.py's loader for the Predictor, the demo's export; training's ``--init-from`` is
in test_train.py), the one fit check and its error naming the parameter, the file errors, and the
initialisers. No network is compiled. The official fixture is used where present, never needed:
the state_dicts are made from our variables with the converter."""

import json
import logging
import os
import shutil

import jax
import numpy as np
import pytest
from flax import serialization
from flax.traverse_util import flatten_dict

from conftest import SHARED_DIR, fixture_model_config, load_script, small_model_config
from ctmvs_jax import convert, demo, weights
from ctmvs_jax.config import CTMVSNetConfig

SMALL = small_model_config()
OTHER = CTMVSNetConfig(ndepths=(16, 16, 8))  # DFGA shapes differ from SMALL's
FIXTURE = SHARED_DIR / "fixtures" / "reference_ctmvsnet_a.npz"
ORBAX_STEPS = (2, 5)


cli = load_script("eval.py")


def _assert_same_tree(a, b):
    fa, fb = flatten_dict(a), flatten_dict(b)
    assert fa.keys() == fb.keys()
    for key in fa:
        np.testing.assert_array_equal(np.asarray(fa[key]), np.asarray(fb[key]), err_msg=str(key))


@pytest.fixture(scope="module")
def small_variables():
    return weights.random_variables(SMALL, seed=3)


def _older(variables):
    return jax.tree.map(lambda a: a * 0.5 + 1.0, variables)


@pytest.fixture(scope="module")
def files(small_variables, tmp_path_factory):
    """One file (or folder) per format, all holding ``small_variables``."""
    from ctmvs_jax.train import Checkpoints

    root = tmp_path_factory.mktemp("weights")
    state_dict = convert.flax_to_torch(small_variables)
    paths = {}
    for name, prefix in (("npz", ""), ("npz_state_dict_prefix", "state_dict/"),
                         ("npz_module_prefix", "module.")):
        paths[name] = root / f"{name}.npz"
        weights.save_state_dict_npz(paths[name], {prefix + k: v for k, v in state_dict.items()})
    # the parity fixtures' layout: weights under state_dict/ beside other arrays
    paths["npz_fixture_layout"] = root / "fixture_layout.npz"
    weights.save_state_dict_npz(paths["npz_fixture_layout"], {
        **{"state_dict/" + k: v for k, v in state_dict.items()},
        "inputs/imgs": np.zeros((1, 3, 3, 8, 8), np.float32), "outputs/depth": np.ones(3)})
    paths["msgpack"] = root / "weights.msgpack"
    weights.save_variables_msgpack(paths["msgpack"], small_variables)
    run = root / "run" / "checkpoints"  # written by training's own checkpoint writer
    checkpoints = Checkpoints(run)
    for step, variables in zip(ORBAX_STEPS, (_older(small_variables), small_variables)):
        checkpoints.save(step, {**variables, "step": np.int32(step),
                                "opt_state": {"mu": np.zeros(3, np.float32)}}, {"step": step})
    checkpoints.close()
    paths["orbax_run_folder"] = run
    paths["orbax_one_step"] = run / str(ORBAX_STEPS[-1])
    return paths


FORMATS = ["npz", "npz_state_dict_prefix", "npz_module_prefix", "npz_fixture_layout", "msgpack",
           "orbax_run_folder", "orbax_one_step"]


@pytest.mark.parametrize("kind", FORMATS)
def test_every_format_through_the_weights_api(files, small_variables, kind):
    loaded = weights.read_weights(files[kind], SMALL)
    _assert_same_tree(loaded.variables, small_variables)
    assert all(leaf.dtype == np.float32 for leaf in jax.tree.leaves(loaded.variables))
    provenance = loaded.provenance
    assert provenance["checkpoint"] == os.fspath(files[kind].resolve())
    assert provenance["random_weights"] is False
    if kind.startswith("orbax"):
        assert provenance["format"] == "orbax" and provenance["step"] == ORBAX_STEPS[-1]
    else:
        assert provenance["sha256"] == weights.file_sha256(files[kind])
    # onto an explicit template (what training's --init-from fills)
    template = weights.template_variables(SMALL)
    _assert_same_tree(weights.load_variables(files[kind], template=template), small_variables)


@pytest.mark.parametrize("kind", FORMATS)
def test_every_format_through_eval_and_the_demo_export(files, small_variables, kind, tmp_path):
    loaded = cli.load_weights(files[kind], SMALL)  # what eval.py hands the Predictor
    _assert_same_tree(loaded.variables, small_variables)
    assert loaded.provenance["checkpoint"] == os.fspath(files[kind].resolve())
    exported = demo.export_checkpoint(files[kind], tmp_path / "demo.npz", SMALL)
    _assert_same_tree(weights.load_variables(exported, SMALL), small_variables)


def test_eval_without_a_checkpoint_is_random_and_says_so(small_variables):
    with pytest.warns(UserWarning, match="RANDOM"):
        loaded = cli.load_weights(None, SMALL, seed=3)
    _assert_same_tree(loaded.variables, small_variables)
    assert loaded.provenance == {"checkpoint": None, "random_weights": True, "seed": 3}


def test_the_official_fixture_loads_when_present():
    if not FIXTURE.is_file():
        pytest.skip(f"optional: {FIXTURE} absent (the other tests build state_dicts themselves)")
    meta = json.loads(FIXTURE.with_suffix(".json").read_text())
    loaded = weights.load_variables(FIXTURE, fixture_model_config(meta))
    with np.load(FIXTURE) as data:
        stored = {k[len("state_dict/"):]: data[k] for k in data.files
                  if k.startswith("state_dict/") and not k.endswith("num_batches_tracked")}
    back = convert.flax_to_torch(loaded)
    assert set(back) <= set(stored) and len(back) == 495
    for key, value in back.items():
        np.testing.assert_array_equal(value, stored[key], err_msg=key)


def test_torch_checkpoints_when_torch_is_installed(small_variables, tmp_path):
    torch = pytest.importorskip("torch", reason="torch is an optional extra (ctmvs_jax[torch])")
    state_dict = convert.flax_to_torch(small_variables)
    checkpoint = {"epoch": 15, "optimizer": {},
                  "model": {f"module.{k}": torch.from_numpy(v) for k, v in state_dict.items()}}
    torch.save(checkpoint, tmp_path / "model_000015.ckpt")
    torch.save(checkpoint, tmp_path / "legacy.pth", _use_new_zipfile_serialization=False)
    for name in ("model_000015.ckpt", "legacy.pth"):  # read without torch either way
        _assert_same_tree(weights.load_variables(tmp_path / name, SMALL), small_variables)


# -- the fit check ----------------------------------------------------------------------------

def _first_shape_difference(ours, theirs):
    """(our path, official name, expected, got) of the first leaf whose shape differs."""
    a, b = flatten_dict(weights.template_variables(ours)), flatten_dict(
        weights.template_variables(theirs))
    path = sorted(p for p in a if a[p].shape != b[p].shape)[0]
    return "/".join(path), convert.flax_path_to_official(path), b[path].shape, a[path].shape


@pytest.mark.parametrize("kind", ["npz", "msgpack", "orbax_run_folder"])
def test_weights_of_another_architecture_name_the_parameter(files, kind):
    name, official, expected, got = _first_shape_difference(SMALL, OTHER)
    with pytest.raises(weights.WeightsMismatchError) as err:
        weights.load_variables(files[kind], OTHER)
    message = str(err.value)
    assert f"{name} (official {official}): expected {tuple(expected)}, got {tuple(got)}" in message
    assert os.fspath(files[kind].resolve()) in message and "\n" not in message
    assert any(d.name == name and d.official == official for d in err.value.differences)


def test_missing_extra_and_unknown_keys_are_all_listed(small_variables, tmp_path):
    tree = jax.tree.map(np.asarray, small_variables)
    del tree["params"]["feature"]["conv0_0"]["conv"]["kernel"]
    tree["params"]["extra"] = {"kernel": np.zeros(3, np.float32)}
    path = tmp_path / "bad.msgpack"
    path.write_bytes(serialization.to_bytes(tree))
    with pytest.raises(weights.WeightsMismatchError) as err:
        weights.load_variables(path, SMALL)
    message = str(err.value)
    assert ("params/feature/conv0_0/conv/kernel (official feature.conv0.0.conv.weight): missing, "
            "expected (3, 3, 3, 8)") in message
    assert "params/extra/kernel: not in the model" in message
    state_dict = convert.flax_to_torch(small_variables)
    state_dict["feature.bogus.weight"] = np.zeros(3)
    state_dict["feature.conv0.0.conv.weight"] = np.zeros((8, 3, 5, 5), np.float32)
    state_dict["feature.conv0.0.bn.num_batches_tracked"] = np.array(3)  # ignored
    with pytest.raises(weights.WeightsMismatchError) as err:
        weights.variables_from_state_dict(state_dict, weights.template_variables(SMALL))
    message = str(err.value)
    assert "feature.bogus.weight (a state_dict key): not in the model" in message
    assert ("params/feature/conv0_0/conv/kernel (official feature.conv0.0.conv.weight): expected "
            "(3, 3, 3, 8), got (5, 5, 3, 8) (stored (8, 3, 5, 5))") in message
    assert "num_batches_tracked" not in message


def test_eval_cli_reports_a_mismatch_in_one_line(files, tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    code = cli.main(["--preset", "synthetic", "--data", str(data), "--checkpoint",
                     str(files["npz"]), "--out", str(tmp_path / "o"), "model.ndepths=(16,16,8)"])
    err = capsys.readouterr().err
    name, official, _, _ = _first_shape_difference(SMALL, OTHER)
    assert code == 2 and f"{name} (official {official})" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


# -- files ------------------------------------------------------------------------------------

def test_a_corrupt_newest_step_falls_back_to_the_previous_one(files, small_variables, tmp_path,
                                                             caplog):
    run = tmp_path / "checkpoints"
    shutil.copytree(files["orbax_run_folder"], run)
    for path in (run / str(ORBAX_STEPS[-1]) / "state").rglob("*"):
        if path.is_file():
            path.write_bytes(b"\x00garbage" * 3)
    with caplog.at_level(logging.WARNING, logger="ctmvs_jax.weights"):
        loaded = weights.read_weights(run, SMALL)
    _assert_same_tree(loaded.variables, _older(small_variables))
    assert loaded.provenance["step"] == ORBAX_STEPS[0]
    assert f"{run / str(ORBAX_STEPS[-1])} is unreadable" in caplog.text
    for path in (run / str(ORBAX_STEPS[0]) / "state").rglob("*"):
        if path.is_file():
            path.write_bytes(b"\x00garbage" * 3)
    with pytest.raises(weights.WeightsError, match="no readable checkpoint step"):
        weights.read_weights(run, SMALL)


def test_format_detection_and_unreadable_files(files, tmp_path):
    unnamed = tmp_path / "weights.bin"
    unnamed.write_bytes(files["msgpack"].read_bytes())
    assert weights.checkpoint_kind(unnamed) == "msgpack"
    no_suffix = tmp_path / "w_no_suffix"
    no_suffix.write_bytes(files["npz"].read_bytes())
    assert weights.checkpoint_kind(no_suffix) == "npz"
    assert weights.checkpoint_kind(files["orbax_one_step"]) == "orbax"
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "nope.ckpt")):
        weights.load_variables(tmp_path / "nope.ckpt", SMALL)
    junk = tmp_path / "junk.weights"
    junk.write_bytes(b"hello")
    with pytest.raises(weights.WeightsError, match="cannot tell the weights format"):
        weights.load_variables(junk, SMALL)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, obj=np.array([{"a": 1}], dtype=object))
    with pytest.raises(weights.WeightsError, match=rf"{pickled.name}: not a readable \.npz"):
        weights.load_variables(pickled, SMALL)
    empty = tmp_path / "empty_run"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="no checkpoint steps"):
        weights.load_variables(empty, SMALL)


def test_an_empty_npz_is_a_weights_error_naming_it(tmp_path):
    """A 0-byte .npz (an interrupted download or copy): np.load raises EOFError, which eval.py
    showed as a traceback; it is a WeightsError naming the file, as other unreadable .npz."""
    empty = tmp_path / "model.npz"
    empty.write_bytes(b"")
    with pytest.raises(weights.WeightsError, match=rf"{empty.name}: not a readable \.npz"):
        weights.load_variables(empty, SMALL)


# -- making variables -------------------------------------------------------------------------

def test_random_variables_fit_the_model(small_variables):
    template = flatten_dict(weights.template_variables(SMALL))
    flat = flatten_dict(small_variables)
    assert flat.keys() == template.keys()
    assert all(flat[k].shape == template[k].shape and flat[k].dtype == np.float32 for k in flat)
    offsets = [k for k in flat if "conv_offset_mask" in k and k[-1] == "kernel"]
    assert offsets and all(not flat[k].any() for k in offsets)  # zero-initialised as official
    kernel = flat[("params", "feature", "conv0_0", "conv", "kernel")]
    bound = 1.0 / np.sqrt(3 * 3 * 3)  # PyTorch's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
    assert np.abs(kernel).max() <= bound and np.abs(kernel).max() > 0.5 * bound

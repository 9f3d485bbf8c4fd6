"""ctmvs_jax.inference without compiling the network: the confidence rule, atomic writes, weight
loading (every format and its errors), the compile cache and the pmap batching (with a stand-in
forward function). The real network runs end to end in ``test_eval_cli.py``."""

import json
import os
import subprocess
import sys
import textwrap
import types

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization
from flax.traverse_util import flatten_dict

from conftest import REPO_ROOT
from ctmvs_jax import convert, inference
from ctmvs_jax.config import CTMVSNetConfig, get_preset
from ctmvs_jax.data import io as mvs_io

SMALL = CTMVSNetConfig(ndepths=(16, 8, 8))


@pytest.fixture(scope="module")
def small_variables():
    return inference.random_variables(SMALL, seed=3)


def _assert_same_tree(a, b):
    fa, fb = flatten_dict(a), flatten_dict(b)
    assert fa.keys() == fb.keys()
    for key in fa:
        np.testing.assert_array_equal(np.asarray(fa[key]), np.asarray(fb[key]), err_msg=str(key))


# -- presets ----------------------------------------------------------------------------------

def test_dtu_preset_is_the_official_test_setting():
    config = get_preset("dtu")
    assert config.model.ndepths == (48, 32, 8)
    # scripts/test_dtu.sh passes 4.0,1.0,0.5; test.py's own default 4,2,1 is wrong
    assert config.model.depth_interval_ratios == (4.0, 1.0, 0.5)
    assert (config.data.num_views, config.data.max_h, config.data.max_w) == (5, 864, 1152)
    assert config.data.interval_scale == 1.06 and config.data.num_depth == 192


# -- confidence -------------------------------------------------------------------------------

@pytest.mark.parametrize("src,dst", [((16, 24), (64, 96)), ((32, 48), (64, 96)), ((5, 7), (13, 29)),
                                     ((40, 60), (16, 24))])
def test_resize_bilinear_matches_cv2_inter_linear(src, dst):
    x = np.random.default_rng(0).uniform(size=src).astype(np.float32)
    ours = np.asarray(inference.resize_bilinear(jnp.asarray(x), dst))
    np.testing.assert_allclose(ours, cv2.resize(x, (dst[1], dst[0])), atol=2e-6)


def test_fused_confidence_is_the_official_product():
    rng = np.random.default_rng(1)
    c1, c2, c3 = (rng.uniform(size=(2, 64 // s, 96 // s)).astype(np.float32) for s in (4, 2, 1))
    ours = np.asarray(inference.fused_confidence([c1, c2, c3], (64, 96)))
    for b in range(2):  # test.py: photometric_confidence * resize(conf_1) * resize(conf_2)
        expected = c3[b] * cv2.resize(c1[b], (96, 64)) * cv2.resize(c2[b], (96, 64))
        np.testing.assert_allclose(ours[b], expected, rtol=1e-5, atol=1e-7)


# -- atomic writes ----------------------------------------------------------------------------

def test_atomic_writes_leave_old_file_or_complete_new_one(tmp_path):
    target = tmp_path / "depth_est" / "00000000.pfm"
    inference.write_pfm_atomic(target, np.full((4, 6), 7.0, np.float32))
    with pytest.raises(RuntimeError, match="crash"):
        with inference.atomic_path(target) as tmp:
            tmp.write_bytes(b"Pf\n6 4\n-1.0\n" + b"\0" * 10)  # truncated payload
            raise RuntimeError("crash mid-write")
    np.testing.assert_array_equal(mvs_io.read_pfm(target)[0], 7.0)
    assert sorted(p.name for p in target.parent.iterdir()) == ["00000000.pfm"]  # no temp left
    assert (target.stat().st_mode & 0o777) == 0o644
    camera = mvs_io.Camera(np.eye(4), np.diag([100.0, 100.0, 1.0]), 425.0, 2.5, 192, 905.0)
    inference.write_cam_atomic(tmp_path / "cams" / "00000000_cam.txt", camera)
    back = mvs_io.read_cam(tmp_path / "cams" / "00000000_cam.txt")
    assert (back.depth_min, back.num_depth, back.depth_max) == (425.0, 192, 905.0)


# -- weights ----------------------------------------------------------------------------------

def test_random_variables_fit_the_model(small_variables):
    template = flatten_dict(inference.template_variables(SMALL))
    flat = flatten_dict(small_variables)
    assert flat.keys() == template.keys()
    assert all(flat[k].shape == template[k].shape and flat[k].dtype == np.float32 for k in flat)
    offsets = [k for k in flat if "conv_offset_mask" in k and k[-1] == "kernel"]
    assert offsets and all(not flat[k].any() for k in offsets)  # zero-initialised as official


@pytest.mark.parametrize("prefix", ["", "state_dict/", "module."])
def test_load_npz_state_dict(tmp_path, small_variables, prefix):
    state_dict = {prefix + k: v for k, v in convert.flax_to_torch(small_variables).items()}
    path = tmp_path / "weights.npz"
    convert.save_state_dict_npz(path, state_dict)
    _assert_same_tree(inference.load_variables(path, SMALL), small_variables)


def test_load_msgpack_and_content_sniffing(tmp_path, small_variables):
    path = tmp_path / "weights.msgpack"
    inference.save_variables_msgpack(path, small_variables)
    _assert_same_tree(inference.load_variables(path, SMALL, (2, 32, 32)), small_variables)
    unnamed = tmp_path / "weights.bin"
    unnamed.write_bytes(path.read_bytes())
    assert inference.checkpoint_kind(unnamed) == "msgpack"
    inference.save_variables_npz(tmp_path / "w.npz", small_variables)
    os.replace(tmp_path / "w.npz", tmp_path / "w_no_suffix")
    assert inference.checkpoint_kind(tmp_path / "w_no_suffix") == "npz"


def test_load_errors_name_the_problem(tmp_path, small_variables):
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "nope.ckpt")):
        inference.load_variables(tmp_path / "nope.ckpt", SMALL)
    # msgpack with one leaf missing and one mis-shaped
    tree = jax.tree.map(np.asarray, small_variables)
    del tree["params"]["feature"]["conv0_0"]["conv"]["kernel"]
    tree["params"]["AMT"] = jax.tree.map(lambda a: np.zeros(a.shape + (1,), a.dtype),
                                         tree["params"]["AMT"])
    path = tmp_path / "bad.msgpack"
    path.write_bytes(serialization.to_bytes(tree))
    with pytest.raises(inference.CheckpointError) as err:
        inference.load_variables(path, SMALL)
    message = str(err.value)
    assert ("missing: params/feature/conv0_0/conv/kernel (official feature.conv0.0.conv.weight)"
            in message)
    assert "model expects" in message and str(path) in message
    # an npz of another architecture
    npz = tmp_path / "other.npz"
    inference.save_variables_npz(npz, small_variables)
    with pytest.raises(inference.CheckpointError, match="mis-shaped keys"):
        inference.load_variables(npz, CTMVSNetConfig(ndepths=(16, 16, 8)))
    junk = tmp_path / "junk.weights"
    junk.write_bytes(b"hello")
    with pytest.raises(inference.CheckpointError, match="cannot tell the checkpoint format"):
        inference.load_variables(junk, SMALL)


def test_torch_checkpoint_without_torch_is_a_clear_import_error(tmp_path, monkeypatch):
    path = tmp_path / "model_dtu.ckpt"
    path.write_bytes(b"\x80\x02not really")
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch -> ImportError
    with pytest.raises(ImportError, match="needs torch"):
        inference.load_variables(path, SMALL)


def test_orbax_directory_is_delegated_to_train(tmp_path, monkeypatch, small_variables):
    ckpt = tmp_path / "checkpoints"
    ckpt.mkdir()
    monkeypatch.setitem(sys.modules, "ctmvs_jax.train", types.ModuleType("ctmvs_jax.train"))
    with pytest.raises(inference.CheckpointError,
                       match=r"needs ctmvs_jax\.train\.restore_variables\(path\[, template\]\)"):
        inference.load_variables(ckpt, SMALL)
    seen = {}

    def restore_variables(path, template):
        seen["args"] = (path, template)
        return small_variables

    module = types.ModuleType("ctmvs_jax.train")
    module.restore_variables = restore_variables
    monkeypatch.setitem(sys.modules, "ctmvs_jax.train", module)
    _assert_same_tree(inference.load_variables(ckpt, SMALL), small_variables)
    assert seen["args"][0] == ckpt and "params" in seen["args"][1]


# -- predictor --------------------------------------------------------------------------------

def _fake_forward(variables, images, proj, depth_values):
    """Stand-in network: depth = red channel of the reference view x w + first sweep value."""
    depth = images[:, 0, 0] * variables["params"]["w"] + depth_values[:, :1, None]
    h, w = depth.shape[-2:]
    lead = depth.shape[:-2]
    stages = (jnp.full(lead + (h // 4, w // 4), 0.5), jnp.full(lead + (h // 2, w // 2), 0.5),
              jnp.ones_like(depth))
    return {"depth": depth, "confidence": inference.fused_confidence(stages, (h, w)),
            "stage_confidences": stages}


def _sample(views, height, width, seed):
    rng = np.random.default_rng(seed)
    proj = {k: np.tile(np.eye(4, dtype=np.float32), (views, 2, 1, 1))
            for k in ("stage1", "stage2", "stage3")}
    return {"images": rng.uniform(size=(views, 3, height, width)).astype(np.float32),
            "proj_matrices": proj, "depth_values": np.arange(8, dtype=np.float32) + seed}


def test_predictor_compiles_once_per_shape_and_keeps_order():
    predictor = inference.Predictor({"params": {"w": np.float32(2.0)}, "batch_stats": {}},
                                    forward_fn=_fake_forward, devices=jax.local_devices()[:1])
    samples = [_sample(2, 32, 32, 0), _sample(2, 32, 64, 1), _sample(2, 32, 32, 2),
               _sample(3, 32, 32, 3)]
    first = predictor.predict(samples)
    assert predictor.compiled_shapes == ((2, 32, 32, 8), (2, 32, 64, 8), (3, 32, 32, 8))
    again = predictor.predict(samples[::-1])
    assert len(predictor.compiled_shapes) == 3 and len(predictor.compile_seconds) == 3
    for sample, pred, pred2 in zip(samples, first, again[::-1]):
        expected = sample["images"][0, 0] * 2.0 + sample["depth_values"][0]
        np.testing.assert_allclose(pred.depth, expected, rtol=1e-6)
        np.testing.assert_array_equal(pred.depth, pred2.depth)
        np.testing.assert_allclose(pred.confidence, 0.25)
        h, w = sample["images"].shape[-2:]
        shapes = [c.shape for c in pred.stage_confidences]
        assert shapes == [(h // 4, w // 4), (h // 2, w // 2), (h, w)]


def test_with_variables_reuses_the_compiled_network():
    predictor = inference.Predictor({"params": {"w": np.float32(2.0)}, "batch_stats": {}},
                                    forward_fn=_fake_forward, devices=jax.local_devices()[:1])
    sample = _sample(2, 32, 32, 0)
    first = predictor.predict([sample])[0]
    other = predictor.with_variables({"params": {"w": np.float32(-1.0)}, "batch_stats": {}})
    second = other.predict([sample])[0]
    assert other.compiled_shapes == predictor.compiled_shapes == ((2, 32, 32, 8),)
    np.testing.assert_allclose(second.depth, sample["images"][0, 0] * -1.0 + 0.0, rtol=1e-6)
    np.testing.assert_array_equal(predictor.predict([sample])[0].depth, first.depth)  # unchanged
    with pytest.raises(ValueError, match="tree differs"):
        predictor.with_variables({"params": {"w": np.float32(1.0), "b": np.float32(0.0)},
                                  "batch_stats": {}})


def test_predictor_pmaps_over_devices_and_pads_the_last_batch(tmp_path):
    """Two forced host devices, five reference views, two per device: batches of 4, the last
    one padded from 1 to 4."""
    script = textwrap.dedent(f"""
        import json, sys
        import numpy as np, jax
        sys.path.insert(0, {str(REPO_ROOT / 'tests')!r})
        from test_inference import _fake_forward, _sample
        from ctmvs_jax.inference import Predictor
        p = Predictor({{"params": {{"w": np.float32(3.0)}}, "batch_stats": {{}}}},
                      forward_fn=_fake_forward, per_device_batch=2)
        samples = [_sample(2, 32, 32, s) for s in range(5)]
        out = p.predict(samples)
        err = max(float(np.abs(o.depth - (s["images"][0, 0] * 3 + s["depth_values"][0])).max())
                  for o, s in zip(out, samples))
        print(json.dumps({{"devices": p.num_devices, "batch": p.batch_size, "n": len(out),
                          "compiled": len(p.compiled_shapes), "err": err}}))
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result == {"devices": 2, "batch": 4, "n": 5, "compiled": 1, "err": result["err"]}
    assert result["err"] < 1e-5

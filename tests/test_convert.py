"""Weights in and out: official state_dict <-> Flax variables."""

import sys

import jax
import numpy as np
import pytest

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
    back = convert.torch_to_flax(state_dict, variables)
    flat_a = jax.tree_util.tree_leaves_with_path(back)
    flat_b = dict(jax.tree_util.tree_leaves_with_path(
        {k: variables[k] for k in ("params", "batch_stats")}))
    assert len(flat_a) == len(flat_b)
    for path, value in flat_a:
        np.testing.assert_array_equal(value, flat_b[path])


def test_bad_state_dicts_list_every_problem(variables):
    state_dict = convert.flax_to_torch(variables)
    state_dict["feature.bogus.weight"] = np.zeros(3)
    del state_dict["AMT.smooth_1.weight"]
    state_dict["feature.conv0.0.conv.weight"] = np.zeros((8, 3, 5, 5), np.float32)
    state_dict["feature.conv0.0.bn.num_batches_tracked"] = np.array(3)  # ignored
    with pytest.raises(convert.ConversionError) as info:
        convert.torch_to_flax(state_dict, variables)
    message = str(info.value)
    assert "unknown keys (1): feature.bogus.weight" in message
    assert "missing keys (1): AMT.smooth_1.weight" in message
    assert "feature.conv0.0.conv.weight" in message and "mis-shaped" in message


def test_npz_round_trip(tmp_path, variables):
    state_dict = convert.flax_to_torch(variables)
    convert.save_state_dict_npz(tmp_path / "w.npz", state_dict)
    loaded = convert.load_state_dict_npz(tmp_path / "w.npz")
    assert set(loaded) == set(state_dict)


def test_load_torch_checkpoint_without_torch_says_how_to_install(tmp_path, monkeypatch):
    path = tmp_path / "model.ckpt"
    path.write_bytes(b"not a real checkpoint")
    monkeypatch.setitem(sys.modules, "torch", None)  # makes `import torch` fail
    with pytest.raises(ImportError, match=r"needs torch.*pip install 'ctmvs_jax\[torch\]'"):
        convert.load_torch_checkpoint(path)
    with pytest.raises(FileNotFoundError, match="missing.ckpt"):
        convert.load_torch_checkpoint(tmp_path / "missing.ckpt")


def test_load_torch_checkpoint_reads_official_format(tmp_path, variables):
    torch = pytest.importorskip("torch", reason="torch is an optional extra (ctmvs_jax[torch])")
    state_dict = convert.flax_to_torch(variables)
    checkpoint = {"epoch": 15, "model": {f"module.{k}": torch.from_numpy(v) for k, v in state_dict.items()},
                  "optimizer": {}}
    torch.save(checkpoint, tmp_path / "model_000015.ckpt")
    loaded = convert.load_torch_checkpoint(tmp_path / "model_000015.ckpt")
    assert set(loaded) == set(state_dict)
    back = convert.torch_to_flax(loaded, variables)
    np.testing.assert_array_equal(back["params"]["AMT"]["smooth_1"]["kernel"],
                                  variables["params"]["AMT"]["smooth_1"]["kernel"])

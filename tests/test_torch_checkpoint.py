"""PyTorch checkpoints read without PyTorch (``ctmvs_jax.torch_checkpoint``).

The fixtures in ``tests/data/torch_checkpoints/`` were written by PyTorch 2.14 itself
(``make_fixtures.py`` there): one checkpoint in the zip format and one in the legacy format, and
what each must hold (``expected.npz``)."""

import io
import os
import pickle
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ctmvs_jax import weights
from ctmvs_jax.torch_checkpoint import Opaque, TorchCheckpointError, read_torch_checkpoint

FIXTURES = Path(__file__).parent / "data" / "torch_checkpoints"


@pytest.fixture(scope="module")
def expected():
    with np.load(FIXTURES / "expected.npz") as data:
        return {k: data[k] for k in data.files}


@pytest.mark.parametrize("name", ["zip.ckpt", "legacy.ckpt"])
def test_checkpoints_written_by_torch_read_without_it(name, expected, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch -> ImportError
    checkpoint = read_torch_checkpoint(FIXTURES / name)
    assert checkpoint["epoch"] == 15 and set(checkpoint) == {"epoch", "model", "optimizer", "args"}
    model = checkpoint["model"]
    assert [f"model/{k}" for k in model] == [k for k in expected if k.startswith("model/")]
    for key, value in model.items():
        want = expected[f"model/{key}"]
        assert value.shape == want.shape, key
        np.testing.assert_array_equal(np.asarray(value, want.dtype), want, err_msg=key)
    assert model["module.half"].dtype == np.float16 and model["module.bf16"].dtype.name == "bfloat16"
    assert model["module.feature.bn0.num_batches_tracked"].dtype == np.int64
    for index, state in checkpoint["optimizer"]["state"].items():
        for key, value in state.items():
            np.testing.assert_array_equal(value, expected[f"optimizer/state/{index}/{key}"])
    assert checkpoint["optimizer"]["param_groups"][0]["betas"] == (0.9, 0.999)
    args = checkpoint["args"]  # an argparse.Namespace: recorded, never imported
    assert isinstance(args, Opaque) and (args.module, args.name) == ("argparse", "Namespace")
    assert args.state == {"lr": 1e-3, "ndepths": "48,32,8"}


def test_weights_reads_the_state_dict_without_its_prefix(expected):
    state_dict = weights.read_state_dict(FIXTURES / "zip.ckpt")
    assert "feature.conv0.weight" in state_dict and not any(k.startswith("module.")
                                                             for k in state_dict)
    np.testing.assert_array_equal(state_dict["feature.bn0.running_var"],
                                  expected["model/module.feature.bn0.running_var"])


class _Payload:
    """What a malicious checkpoint pickles: a call of ``os.system`` when unpickled."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_a_pickled_call_is_recorded_not_run(tmp_path):
    marker = tmp_path / "ran"
    body = pickle.dumps({"model": {}, "hook": _Payload(marker)}, protocol=2)
    path = tmp_path / "evil.ckpt"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("evil/data.pkl", body)
        archive.writestr("evil/byteorder", "little")
    checkpoint = read_torch_checkpoint(path)
    assert not marker.exists()
    hook = checkpoint["hook"]
    assert isinstance(hook, Opaque) and hook.name == "system" and hook.args == (f"touch {marker}",)
    with pytest.raises(weights.WeightsError, match=r"evil.ckpt: expected \{'model'"):
        weights.read_state_dict(path)


def test_truncated_and_corrupt_checkpoints_name_the_file(tmp_path):
    legacy = (FIXTURES / "legacy.ckpt").read_bytes()
    (tmp_path / "short.ckpt").write_bytes(legacy[:-100])  # the last storage cut short
    with pytest.raises(TorchCheckpointError, match=r"short.ckpt: storage \S+ holds"):
        read_torch_checkpoint(tmp_path / "short.ckpt")
    with zipfile.ZipFile(FIXTURES / "zip.ckpt") as source, \
            zipfile.ZipFile(tmp_path / "gap.ckpt", "w") as target:
        for item in source.infolist():
            if not item.filename.endswith("/data/0"):  # one storage missing
                target.writestr(item.filename, source.read(item))
    with pytest.raises(TorchCheckpointError, match=r"gap.ckpt: storage 0 is missing"):
        read_torch_checkpoint(tmp_path / "gap.ckpt")
    (tmp_path / "noise.ckpt").write_bytes(b"\x80\x02" + bytes(range(256)))
    with pytest.raises(TorchCheckpointError, match=r"noise.ckpt: not a readable PyTorch"):
        read_torch_checkpoint(tmp_path / "noise.ckpt")
    with pytest.raises(weights.WeightsError, match=r"noise.ckpt: not a readable PyTorch"):
        weights.read_state_dict(tmp_path / "noise.ckpt")


def test_a_tensor_outside_its_storage_is_refused(tmp_path):
    """A zip checkpoint whose one tensor claims more elements than its storage holds."""
    with zipfile.ZipFile(FIXTURES / "zip.ckpt") as source:
        names = source.namelist()
        prefix = next(n for n in names if n.endswith("data.pkl"))[:-len("data.pkl")]
        members = {n: source.read(n) for n in names}
    members[f"{prefix}data/0"] = members[f"{prefix}data/0"][:8]  # 2 of the elements left
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as target:
        for name, data in members.items():
            target.writestr(name, data)
    (tmp_path / "small.ckpt").write_bytes(buffer.getvalue())
    with pytest.raises(TorchCheckpointError, match=r"small.ckpt: storage 0 holds 2 of"):
        read_torch_checkpoint(tmp_path / "small.ckpt")

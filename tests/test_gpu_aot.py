"""benchmarks/gpu_aot.py without JAX's CUDA plugin: the abstract programs it compiles (the
device check's builder with compile-only arguments), its plan (the same programs and T&T size
fallback as the device check, by memory instead of by a failed run), the target description,
the kernel counts and the error when the plugin is missing."""

from __future__ import annotations

import json
import sys

import jax
import pytest

from conftest import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
import device_check  # noqa: E402
import gpu_aot  # noqa: E402


def test_targets_name_their_card_and_memory():
    assert gpu_aot.target_field(gpu_aot.TARGETS["h100"], "device_description_str") == \
        "NVIDIA H100 80GB HBM3"
    assert int(gpu_aot.target_field(gpu_aot.TARGETS["h100"], "device_memory_size")) == 84929347584
    assert int(gpu_aot.target_field(gpu_aot.TARGETS["h200"], "device_memory_size")) > 140e9
    with pytest.raises(ValueError, match="'device_memory_size'"):
        gpu_aot.target_field("gpu_device_info { core_count: 1 }", "device_memory_size")


def test_kernel_counts_reads_fusions_and_custom_calls():
    text = ('%a = f32[2] fusion(%p), kind=kLoop\n%b = f32[2] fusion(%a), kind=kInput\n'
            '%c = (f32[2], u8[0]) custom-call(%b), custom_call_target="__cudnn$convForward"\n'
            '%d = (f32[2], u8[0]) custom-call(%c), custom_call_target="__cudnn$convForward"\n'
            '%e = f32[2] custom-call(%d), custom_call_target="__cublas$gemm"\n')
    assert gpu_aot.kernel_counts(text) == {
        "fusions": 2, "custom_calls": {"__cudnn$convForward": 2, "__cublas$gemm": 1}}


def test_missing_plugin_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "jax_plugins.xla_cuda12", None)  # import -> ImportError
    with pytest.raises(SystemExit, match=r"CUDA plugin is not installed: pip install -e "
                                         r"\"\.\[gpu-aot\]\""):
        gpu_aot.compile_only_sharding(gpu_aot.TARGETS["h100"])


@pytest.mark.parametrize("kind", ["forward", "train"])
def test_build_program_with_a_sharding_gives_abstract_arguments(kind):
    """What gpu_aot compiles: the device check's program with ``ShapeDtypeStruct`` arguments
    on the given sharding (here the CPU's; lowered, not compiled), the same shapes as the
    concrete program's."""
    spec = {"kind": kind, "ops": "xla", "views": 2, "height": 32, "width": 32, "batch": 2,
            "dtype": "float32"}
    sharding = jax.sharding.SingleDeviceSharding(jax.devices("cpu")[0])
    fn, args = device_check.build_program(spec, sharding)
    leaves = jax.tree.leaves(args)
    assert leaves and all(isinstance(x, jax.ShapeDtypeStruct) and x.sharding == sharding
                          for x in leaves)
    images = args[1] if kind == "forward" else args[1]["images"]
    assert images.shape == ((1 if kind == "forward" else 2), 2, 3, 32, 32)
    out = fn.lower(*args).out_info
    if kind == "forward":
        assert out.shape == (1, 32, 32)
    else:
        state_out, metrics = out
        assert jax.tree.structure(state_out) == jax.tree.structure(args[0])
        assert metrics["loss/total"].shape == ()


def test_main_compiles_each_program_and_falls_back_by_memory(monkeypatch, capsys):
    seen = []

    def fake_spawn(spec, timeout, script):
        assert script.endswith("gpu_aot.py") and "target_config" in spec
        seen.append(spec)
        fits = spec["name"] != "forward-tnt" or spec["height"] * spec["width"] <= 864 * 1536
        return {"compile_s": 1.0, "memory_gb": {"total": 1.0}, "fits": fits}

    monkeypatch.setattr(device_check, "spawn_child", fake_spawn)
    for name, value in gpu_aot.CHILD_ENV.items():  # main() sets them; restored afterwards
        monkeypatch.setenv(name, value)
    assert gpu_aot.main(["--ops", "xla", "--only", "forward-tnt", "train-b2-bfloat16"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["device"] == "NVIDIA H100 80GB HBM3" and result["device_memory_gb"] == 84.93
    names = [(r["name"], r["height"], r["width"]) for r in result["runs"]]
    assert names == [("train-b2-bfloat16", 512, 640), ("forward-tnt", 1088, 1920),
                     ("forward-tnt", 1024, 1792), ("forward-tnt", 864, 1536)]
    assert result["runs"][-1]["fallback_from"] == [10, 1088, 1920]
    assert all(r["ops"] == "xla" for r in result["runs"])

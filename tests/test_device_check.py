"""benchmarks/device_check.py's orchestration, without an accelerator: the size fallback, the
budget, the error reports and the JSON it prints (the timed child programs are faked; a lent
device has 15 minutes, so these paths must work before they meet one)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
import device_check  # noqa: E402


class FakeChildren:
    """Stands in for ``device_check.spawn_child``: every child takes ``seconds_each`` of a fake clock;
    forwards with more than ``max_pixels`` pixels per view run out of memory."""

    def __init__(self, seconds_each: float, max_pixels: int, fail_names=()):
        self.now, self.seconds_each, self.max_pixels = 0.0, seconds_each, max_pixels
        self.fail_names, self.specs = set(fail_names), []

    def clock(self) -> float:
        return self.now

    def spawn(self, spec: dict, timeout: float) -> dict:
        assert timeout > 0, spec
        self.specs.append(spec)
        self.now += self.seconds_each
        if spec["kind"] == "equality":
            return {"passed": True, "train_grads_rel": 1e-6}
        if spec["name"] in self.fail_names:
            return {"error": "XlaRuntimeError: INTERNAL: something else"}
        if spec["kind"] == "forward" and spec["height"] * spec["width"] > self.max_pixels:
            return {"error": "out of memory"}
        return {"compile_s": 1.0, "median_s": 0.1, "peak_bytes_in_use_gb": 2.0}


def run_main(monkeypatch, capsys, children: FakeChildren, *argv) -> dict:
    monkeypatch.setattr(device_check, "spawn_child", children.spawn)
    monkeypatch.setattr(device_check.time, "perf_counter", children.clock)
    assert device_check.main(list(argv)) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1, out  # stdout is one JSON object (progress goes to stderr)
    return json.loads(out[0])


def runs_named(result: dict, name: str, ops: str) -> list[dict]:
    return [run for run in result["runs"] if run["name"] == name and run["ops"] == ops]


def test_device_check_falls_back_to_the_largest_tnt_size_that_fits(monkeypatch, capsys):
    sizes = device_check.FULL["forward-tnt"]
    fits = sizes[2]  # the first two sizes run out of memory, the third fits
    children = FakeChildren(seconds_each=1.0, max_pixels=fits[1] * fits[2])
    result = run_main(monkeypatch, capsys, children, "--budget-s", "1000")
    assert result["bench"] == "device_check" and result["quick"] is False
    assert result["equality"] == {"passed": True, "train_grads_rel": 1e-6}
    assert result["skipped"] == []
    for ops in ("xla", "cpu_tuned"):
        tnt = runs_named(result, "forward-tnt", ops)
        assert [(r["views"], r["height"], r["width"]) for r in tnt] == [tuple(s) for s in sizes[:3]]
        assert [r.get("error") for r in tnt] == ["out of memory", "out of memory", None]
        assert "fallback_from" not in tnt[0]
        assert tnt[1]["fallback_from"] == tnt[2]["fallback_from"] == list(sizes[0])
        dtu = runs_named(result, "forward-dtu", ops)
        assert len(dtu) == 1 and dtu[0]["median_s"] == 0.1 and "fallback_from" not in dtu[0]
        trains = [r for r in result["runs"] if r["kind"] == "train" and r["ops"] == ops]
        assert sorted((r["batch"], r["dtype"]) for r in trains) == [
            (1, "bfloat16"), (1, "float32"), (2, "bfloat16"), (2, "float32")]
        assert all((r["views"], r["height"], r["width"]) == device_check.FULL["train"]
                   for r in trains)
    # The plain-XLA forms (what "auto" picks on an accelerator) run first.
    assert [s["ops"] for s in children.specs[1:6]] == ["xla"] * 5


def test_device_check_does_not_shrink_after_other_errors(monkeypatch, capsys):
    children = FakeChildren(seconds_each=1.0, max_pixels=10**9, fail_names={"forward-tnt"})
    result = run_main(monkeypatch, capsys, children, "--budget-s", "1000")
    for ops in ("xla", "cpu_tuned"):
        tnt = runs_named(result, "forward-tnt", ops)
        assert len(tnt) == 1 and tnt[0]["error"].startswith("XlaRuntimeError")


def test_device_check_lists_what_the_budget_left_out(monkeypatch, capsys):
    # 415 s of budget, 100 s per child, and a child starts only while 20 s are left: the
    # equality and three runs start; the fourth would have had 15 s.
    children = FakeChildren(seconds_each=100.0, max_pixels=10**9)
    result = run_main(monkeypatch, capsys, children, "--budget-s", "415", "--quick")
    assert result["quick"] is True
    assert [r["name"] for r in result["runs"]] == ["forward-dtu", "train-b1-float32",
                                                   "train-b1-bfloat16"]
    planned = device_check.plan(device_check.QUICK, repeats=3)
    assert len(result["runs"]) + len(result["skipped"]) == len(planned)
    assert all(line.endswith("budget spent") for line in result["skipped"])
    assert result["skipped"][0].startswith("train-b2-float32 xla ")
    assert result["wall_s"] == 400.0


@pytest.mark.parametrize("stderr, expected", [
    ("jaxlib.XlaRuntimeError: RESOURCE_EXHAUSTED: Out of memory while trying to allocate",
     "out of memory"),
    ("Traceback ...\nline two\nValueError: bad size", "Traceback ... | line two | ValueError: bad size"),
])
def test_spawn_reports_a_failed_child(monkeypatch, stderr, expected):
    failed = subprocess.CompletedProcess(args=[], returncode=1, stdout="", stderr=stderr)
    monkeypatch.setattr(device_check.subprocess, "run", lambda *a, **k: failed)
    assert device_check.spawn_child({"kind": "forward"}, timeout=5) == {"error": expected}


def test_spawn_reports_a_timeout_and_reads_the_last_json_line(monkeypatch):
    def too_slow(*args, timeout, **kwargs):
        raise subprocess.TimeoutExpired(args[0], timeout)

    monkeypatch.setattr(device_check.subprocess, "run", too_slow)
    assert device_check.spawn_child({"kind": "forward"}, timeout=12.4) == {"error": "timed out after 12 s"}
    done = subprocess.CompletedProcess(args=[], returncode=0, stderr="",
                                       stdout='a log line\n{"median_s": 1}\n{"median_s": 2}\n')
    monkeypatch.setattr(device_check.subprocess, "run", lambda *a, **k: done)
    assert device_check.spawn_child({"kind": "forward"}, timeout=5) == {"median_s": 2}


def test_child_run_times_a_forward_and_reports_its_memory():
    """The timed child itself (in this process, a tiny forward): what it reports, so that an
    API change (``memory_analysis``, ``memory_stats``) shows here and not on a lent device."""
    result = device_check.child_run({"kind": "forward", "ops": "cpu_tuned", "views": 2,
                                     "height": 32, "width": 32, "batch": 1,
                                     "dtype": "float32", "repeats": 2})
    assert set(result) == {"compile_s", "median_s", "runs_s", "peak_bytes_in_use_gb",
                           "xla_memory_gb"}
    assert result["compile_s"] > 0 and len(result["runs_s"]) == 2
    assert min(result["runs_s"]) <= result["median_s"] <= max(result["runs_s"])
    # Arguments (the default model's variables are 59 MB of float32) + outputs + temporaries.
    assert 0.059 < result["xla_memory_gb"] < 2.0
    assert result["peak_bytes_in_use_gb"] is None  # the CPU client keeps no memory statistics


def test_auto_forms_are_timed_first_where_they_are_a_mix():
    """On a GPU ``auto`` mixes the forms (the row-gather DCN): its programs come first; on the
    CPU it is the CPU-tuned forms throughout, timed once."""
    from ctmvs_jax.op_forms import resolve_ops

    assert device_check.ops_specs(resolve_ops("auto", backend="cpu")) == ["xla", "cpu_tuned"]
    gpu = device_check.ops_specs(resolve_ops("auto", backend="gpu"))
    assert gpu == ["xla,dcn=cpu_tuned", "xla", "cpu_tuned"]
    runs = device_check.plan(device_check.QUICK, repeats=1, forms=gpu)
    assert len(runs) == 3 * 6 and {r["ops"] for r in runs[:6]} == {"xla,dcn=cpu_tuned"}
    assert device_check._config(runs[0]["ops"]).ops == "xla,dcn=cpu_tuned"

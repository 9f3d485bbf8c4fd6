"""Where the train step's (or the forward's) wall time goes, by model module and by kernel.

Compiles the library's pmapped train step as ``bench_train.py`` does (``--forward``: the
inference forward of ``bench_model.py``), reads the ``op_name`` that XLA keeps for every
instruction of the optimised program (``compiled.as_text()``), traces ``--steps`` steps with
``jax.profiler`` (perfetto JSON) and gives every instant of every step to the ops in flight at
that instant, split evenly between them. Per step, in seconds::

    {"bench": "train_step_profile", "config": "3-128-160", "steps_s": [...], "covered_s": ...,
     "by_module": {"bwd feature/out3_1": ..., "fwd DepthNet/dfga": ..., ...},
     "by_kernel": {"conv_general_dilated": ..., "wrapped_scatter": ..., ...}, ...}

``by_module`` groups by forward (``fwd``) or backward (``bwd``, the transposed part of the
program) and the first ``--depth`` Flax module names of the op's path (``(outside the model)``:
the loss and the optimiser update; an instruction XLA made without an ``op_name``, such as the
convolutions of a convolution's gradients, counts for the module of its first named operand:
``inferred_module_s`` says how much time that covers, ``? (no op_name)`` what stays unnamed);
``by_kernel`` by the instruction's name without its number. ``steps_s`` and ``covered_s`` are
per traced step: the step's wall time and the part of it in which some op was in flight (the
rest is the runtime between ops). Each step is traced on its own: one trace of two N=5 512x640
forwards lost events (8.4 s of each 14-15 s forward covered), one trace of one covered all of it.

Why in flight and not the events' durations: XLA:CPU runs convolutions and matrix products
asynchronously on its Eigen thread pool. Their trace events mark the launch (tens of
microseconds) and an ``end: <op>`` event the completion, so summed event durations miss most
of their time (on 2026-12-24, 1.9 s of events in a 2.8 s step, the stage-2 DFGA deconvolution's
0.2 s showing as 0.3 ms). An op without an end marker counts for its event's duration
(``async_markers`` says whether the trace had any). The tracing itself slows a step by ~10 %.
Usage::

    python benchmarks/profile_step.py                       # 3-128-160, CE, 2 traced steps
    python benchmarks/profile_step.py --config 5-256-320 --depth 3 --top 40
    python benchmarks/profile_step.py --set model.remat_view_costs=false
    python benchmarks/profile_step.py --forward --config 5-512-640   # inference instead
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time

from bench_model import build_forward  # benchmarks/ is on sys.path
from bench_train import CONFIGS, bench_config, build_step, synthetic_batch

STEP_ANNOTATION = "ctmvs_jax_profiled_step"
END_PREFIX = "end: "
# Trace events that are not one of the program's instructions.
NOT_AN_OP = ("ThunkExecutor", "ThreadpoolListener", "Wait for", "$", "PjitFunction", "while.",
             "call.", "conditional", STEP_ANNOTATION)
# op_name parts that are transformations or control flow, not Flax modules.
NOT_A_MODULE = re.compile(r"^(while|body|cond|closed_call|checkpoint|rematted_computation|"
                          r"branch_\d+_fun|.*[()].*|.*\..*)$")
MODEL_SCOPE = "CTMVSNet"  # the model's own scope (the forward's op_names start with it)
INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = (.*)$")
OP_NAME = re.compile(r'op_name="([^"]*)"')
OPERAND = re.compile(r"%([\w.\-]+)")


def instruction_op_names(hlo_text: str) -> tuple[dict[str, str], set[str]]:
    """``({instruction name: op_name}, inferred)`` of an optimised HLO module's text.

    Instructions that XLA rewrote without metadata (e.g. the convolutions it makes of a
    convolution's gradients) take the ``op_name`` of their first operand that has one, up to
    three operands deep; ``inferred`` names them."""
    names, operands = {}, {}
    for line in hlo_text.splitlines():
        match = INSTRUCTION.match(line)
        if not match:
            continue
        name, rest = match.groups()
        op_name = OP_NAME.search(rest)
        if op_name:
            names[name] = op_name.group(1)
        operands[name] = OPERAND.findall(rest.split(", metadata=")[0])
    inferred = set()
    for name in [n for n in operands if n not in names]:  # text order: operands come first
        frontier = operands[name]
        for _ in range(3):
            found = next((names[o] for o in frontier if o in names), None)
            if found is not None:
                names[name] = found
                inferred.add(name)
                break
            frontier = [n for o in frontier for n in operands.get(o, ())]
    return names, inferred


def module_of(op_name: str | None, depth: int) -> str:
    """``"fwd feature/out3_1"`` / ``"bwd DepthNet/dfga"``: pass and first ``depth`` modules."""
    if op_name is None:
        return "? (no op_name)"
    backward = "transpose(" in op_name
    # The path's last part is the primitive; a module seen twice (a rematerialised method's
    # scope repeats its module's name) counts once.
    parts = [p for p in op_name.split("/")[:-1] if p and not NOT_A_MODULE.match(p)]
    parts = [p for p in dict.fromkeys(parts) if p != MODEL_SCOPE][:depth]
    return f"{'bwd' if backward else 'fwd'} {'/'.join(parts) or '(outside the model)'}"


def op_intervals(events: list[dict]) -> tuple[list[tuple[float, float, str]], bool]:
    """``[(start_us, end_us, instruction)]``: launch to ``end:`` marker where there is one."""
    events = sorted(events, key=lambda e: e["ts"])
    open_ops = collections.defaultdict(collections.deque)
    intervals, markers = [], False
    for event in events:
        name = event["name"]
        if name.startswith(END_PREFIX):
            started = open_ops.get(name[len(END_PREFIX):])
            if started:
                markers = True
                launch = started.popleft()
                intervals.append((launch["ts"], max(event["ts"], launch["ts"] + launch["dur"]),
                                  launch["name"]))
        elif not name.startswith(NOT_AN_OP):
            open_ops[name].append(event)
    for pending in open_ops.values():  # no end marker: the event's own duration
        intervals.extend((e["ts"], e["ts"] + e["dur"], e["name"]) for e in pending)
    return intervals, markers


def wall_shares(intervals, windows) -> tuple[collections.Counter, float]:
    """Each instant of each ``(start, end)`` window split evenly between the ops in flight:
    ``({instruction: microseconds}, covered microseconds)``."""
    shares, covered = collections.Counter(), 0.0
    for start, end in windows:
        points = []
        for a, b, name in intervals:
            if b > start and a < end:
                points += [(max(a, start), 1, name), (min(b, end), -1, name)]
        points.sort(key=lambda p: (p[0], p[1]))
        active, in_flight, previous = collections.Counter(), 0, start
        for time_us, change, name in points:
            if in_flight and time_us > previous:
                each = (time_us - previous) / in_flight
                for op, count in active.items():
                    shares[op] += each * count
                covered += time_us - previous
            previous = time_us
            active[name] += change
            in_flight += change
            if not active[name]:
                del active[name]
    return shares, covered


def train_program(views: int, height: int, width: int, loss: str, overrides):
    """``(compiled, run, compile_s)``: the compiled pmapped train step, a callable running one
    step, and the seconds of lowering and compiling it."""
    import jax

    batch = synthetic_batch(views, height, width)
    train_step, state = build_step(bench_config(False, "float32", loss, "auto", overrides), batch)
    start = time.perf_counter()
    compiled = train_step.lower(state, batch).compile()
    compile_s = time.perf_counter() - start
    carried = {"state": state}

    def run():
        carried["state"], metrics, _ = compiled(carried["state"], batch)
        jax.block_until_ready(metrics)

    return compiled, run, compile_s


def forward_program(views: int, height: int, width: int, overrides):
    """``(compiled, run, compile_s)`` of ``bench_model.py``'s inference forward."""
    import jax

    model_config = bench_config(False, "float32", "full", "auto", overrides).model
    forward, args = build_forward(model_config, views, height, width)
    start = time.perf_counter()
    compiled = forward.lower(*args).compile()
    compile_s = time.perf_counter() - start
    return compiled, lambda: jax.block_until_ready(compiled(*args)), compile_s


def traced_events(run) -> list[dict]:
    """The complete (``"X"``) events of a ``jax.profiler`` trace of one ``run()``."""
    import jax

    with tempfile.TemporaryDirectory() as trace_dir:
        jax.profiler.start_trace(trace_dir, create_perfetto_trace=True)
        with jax.profiler.TraceAnnotation(STEP_ANNOTATION):
            run()
        jax.profiler.stop_trace()
        traces = glob.glob(os.path.join(trace_dir, "plugins", "profile", "*",
                                        "perfetto_trace.json.gz"))
        if not traces:
            raise RuntimeError(f"jax.profiler wrote no perfetto_trace.json.gz under {trace_dir}")
        with gzip.open(traces[0]) as handle:
            return [e for e in json.load(handle)["traceEvents"] if e.get("ph") == "X"]


def profile(config_name: str, steps: int, depth: int, top: int, loss: str, overrides,
            forward: bool = False) -> dict:
    from ctmvs_jax.compilation import prepare_cpu_process

    prepare_cpu_process("inference" if forward else "training")  # as eval.py / train.py
    import jax

    views, height, width = CONFIGS[config_name]
    compiled, run, compile_s = (forward_program(views, height, width, overrides) if forward
                                else train_program(views, height, width, loss, overrides))
    op_names, inferred = instruction_op_names(compiled.as_text())
    for _ in range(2):  # warm: the first runs fault in the runtime's buffers
        run()
    shares, step_s, covered_s, ops, markers = collections.Counter(), [], [], 0, False
    for _ in range(steps):  # one trace per step: a long trace overflows the profiler's buffer
        events = traced_events(run)
        windows = [(e["ts"], e["ts"] + e["dur"]) for e in events if e["name"] == STEP_ANNOTATION]
        if len(windows) != 1:
            raise RuntimeError(f"expected one '{STEP_ANNOTATION}' event in the trace, found "
                               f"{len(windows)}")
        intervals, step_markers = op_intervals(events)
        step_shares, covered = wall_shares(intervals, windows)
        shares.update(step_shares)
        step_s.append(round((windows[0][1] - windows[0][0]) * 1e-6, 3))
        covered_s.append(round(covered * 1e-6, 3))
        ops, markers = ops + len(intervals), markers or step_markers
    per_step = 1e-6 / steps  # microseconds over all steps -> seconds per step
    by_module, by_kernel = collections.Counter(), collections.Counter()
    inferred_s = sum(share for name, share in shares.items() if name in inferred) * per_step
    for name, share in shares.items():
        by_module[module_of(op_names.get(name), depth)] += share * per_step
        by_kernel[re.sub(r"\.\d+$", "", name)] += share * per_step
    device = jax.devices()[0]
    rounded = lambda counter: {k: round(v, 4) for k, v in counter.most_common(top)}
    return {"bench": "forward_profile" if forward else "train_step_profile",
            "config": config_name, "views": views, "height": height, "width": width,
            "loss": None if forward else loss, "overrides": list(overrides),
            "steps_s": step_s, "covered_s": covered_s, "compile_s": round(compile_s, 1),
            "ops_per_step": round(ops / steps), "async_markers": markers,
            "inferred_module_s": round(inferred_s, 3),
            "by_module": rounded(by_module), "by_kernel": rounded(by_kernel),
            "device": device.platform, "device_kind": device.device_kind,
            "jax": jax.__version__}


def main():
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="3-128-160", choices=sorted(CONFIGS))
    parser.add_argument("--steps", type=int, default=2, help="traced steps (after 2 untraced)")
    parser.add_argument("--depth", type=int, default=2, help="module names kept per op path")
    parser.add_argument("--top", type=int, default=25, help="entries per grouping")
    parser.add_argument("--loss", default="ce", choices=["full", "ce"])
    parser.add_argument("--forward", action="store_true",
                        help="profile the inference forward (bench_model.py's) instead")
    parser.add_argument("--set", dest="overrides", nargs="+", default=[], metavar="OVERRIDE",
                        help="section.field=value overrides (train.py --set syntax)")
    args = parser.parse_args()
    if args.steps < 1:
        parser.error("--steps must be at least 1")
    print(json.dumps(profile(args.config, args.steps, args.depth, args.top, args.loss,
                             args.overrides, args.forward)), flush=True)


if __name__ == "__main__":
    sys.exit(main())

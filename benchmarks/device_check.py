"""The accelerator check: both op forms equal on the device, then speed and memory of both.

One JSON object on stdout (progress lines on stderr)::

    {"bench": "device_check", "device": "NVIDIA H100 80GB HBM3", "backend": "gpu",
     "auto_ops": {...}, "equality": {...},
     "runs": [{"name": "forward-dtu", "ops": "xla", "views": 5, "height": 864, "width": 1152,
               "batch": 1, "dtype": "float32", "compile_s": ..., "median_s": ...,
               "steps_per_s": ..., "peak_bytes_in_use_gb": ..., "xla_memory_gb": ...}, ...],
     "skipped": [...], "wall_s": ...}

- ``equality``: the CPU-tuned and the plain-XLA forms (``CTMVSNetConfig.ops``) on this device,
  float32 at the highest matmul precision: the forward's per-stage probability volumes and
  depths, and the gradients and BatchNorm statistics of one train step (relative differences).
- ``forward-dtu``: inference at N=5 864x1152 (DTU's test size); ``forward-tnt``: T&T N=10
  1088x1920, or the largest of a few smaller sizes that fits (``"fallback_from"`` says so).
- ``train-*``: train steps per second at N=5 512x640, batch 1 and 2, float32 and bfloat16 (CE
  loss, one device).
- Each run is a fresh process, so ``peak_bytes_in_use`` (``device.memory_stats()``) is its own;
  ``xla_memory_gb`` is XLA's buffer assignment of the compiled program (arguments + outputs +
  temporaries, less the outputs that alias the donated state). Random weights (timing does not
  depend on them). ``benchmarks/gpu_aot.py`` compiles the same programs for a GPU that is not
  there (XLA:GPU's memory and kernels, no timing).

Runs are ordered by priority (:func:`ops_specs`: on a GPU ``auto``'s forms first, the plain
XLA ops with the row-gather DCN, then the plain-XLA forms throughout, then the CPU-tuned ones)
and stop when ``--budget-s`` (default 450 s, to stay under 8 minutes on one H100) is spent; the
rest are listed under ``skipped``. ``--quick``: tiny sizes, for a CPU smoke run. Usage::

    python benchmarks/device_check.py            # on the accelerator
    python benchmarks/device_check.py --quick    # CPU smoke run (7.5 min on 2 cores, budget-bound)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))

FULL = {
    "equality": {"views": 3, "height": 128, "width": 160, "train_views": 2, "train_height": 64,
                 "train_width": 96},
    "forward-dtu": [(5, 864, 1152)],
    "forward-tnt": [(10, 1088, 1920), (10, 1024, 1792), (10, 864, 1536), (10, 736, 1280),
                    (10, 544, 960)],
    "train": (5, 512, 640),
}
QUICK = {
    "equality": {"views": 2, "height": 32, "width": 32, "train_views": 2, "train_height": 32,
                 "train_width": 32},
    "forward-dtu": [(3, 64, 96)],
    "forward-tnt": [(3, 96, 128)],
    "train": (2, 64, 64),
}


def _config(ops: str, dtype: str = "float32"):
    from ctmvs_jax.config import CTMVSNetConfig

    return CTMVSNetConfig(ops=ops, dtype=dtype)


def _peak_gb():
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else round(peak / 1e9, 3)


def _xla_memory_gb(compiled):
    """XLA's buffer assignment of ``compiled`` in GB: arguments + outputs + temporaries, less the
    outputs that alias donated arguments (the train step's new state reuses the old one's
    buffers); ``None`` where the backend gives no analysis."""
    analysis = compiled.memory_analysis()
    if analysis is None:
        return None
    return round((analysis.argument_size_in_bytes + analysis.output_size_in_bytes
                  + analysis.temp_size_in_bytes - analysis.alias_size_in_bytes) / 1e9, 3)


def build_program(spec: dict, sharding=None):
    """``(jitted function, its arguments)`` of one device-check program: ``spec`` = kind
    (``forward`` / ``train``), ops, views, height, width, batch, dtype.

    The forward returns the depth maps; the train step (CE loss, the state donated) returns the
    new state and its metrics. Random weights (timing and memory do not depend on them). With
    ``sharding`` (a ``jax.sharding.Sharding``, e.g. of a compile-only device of
    ``jax.experimental.topologies``) the arguments are ``jax.ShapeDtypeStruct``s placed there,
    for compiling without the device (``benchmarks/gpu_aot.py``); otherwise arrays on the
    default device.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from bench_common import synthetic_inputs  # benchmarks/ is on sys.path
    from ctmvs_jax.model import CTMVSNet
    from ctmvs_jax.weights import random_variables

    if sharding is None:
        place = jax.device_put
    else:
        place = lambda tree: jax.tree.map(lambda x: jax.ShapeDtypeStruct(
            np.shape(x), jnp.result_type(x), sharding=sharding), tree)
    config = _config(spec["ops"], spec["dtype"])
    model = CTMVSNet(config)
    variables = random_variables(config)
    inputs = synthetic_inputs(spec["views"], spec["height"], spec["width"])
    if spec["kind"] == "forward":
        fn = jax.jit(lambda v, i, p, d: model.apply(v, i, p, d)["depth"])
        return fn, [place(variables), *place(inputs)]
    from bench_compile import train_batch

    from ctmvs_jax import train as T
    from ctmvs_jax.config import LossConfig, OptimConfig

    tx = T.make_optimizer(OptimConfig(), 100)
    schedule = T.learning_rate_schedule(OptimConfig(), 100)
    step = lambda s, b: T.train_step(s, b, model=model, tx=tx,
                                     weights=T.loss_weights(LossConfig(fm_weight=0.0)),
                                     schedule=schedule, axis_name=None)[:2]
    make_state = lambda v: T.create_train_state(v, tx)
    state = (make_state(place(variables)) if sharding is None
             else place(jax.eval_shape(make_state, variables)))
    return (jax.jit(step, donate_argnums=(0,)),
            [state, place(train_batch(*inputs, batch_size=spec["batch"]))])


def child_run(spec: dict) -> dict:
    """One timed program in this process: ``spec`` = kind, ops, views, height, width, batch,
    dtype, repeats."""
    import jax
    import numpy as np

    fn, args = build_program(spec)
    start = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(spec["repeats"] + 1):  # the first run warms up
        start = time.perf_counter()
        out = compiled(*args)
        if spec["kind"] == "train":
            args[0] = out[0]
            jax.block_until_ready(out[1]["loss/total"])
        else:
            jax.block_until_ready(out)
        times.append(time.perf_counter() - start)
    median = float(np.median(times[1:]))
    result = {"compile_s": round(compile_s, 2), "median_s": round(median, 4),
              "runs_s": [round(t, 4) for t in times[1:]],
              "peak_bytes_in_use_gb": _peak_gb(), "xla_memory_gb": _xla_memory_gb(compiled)}
    if spec["kind"] == "train":
        result["steps_per_s"] = round(1.0 / median, 3)
        result["loss_finite"] = bool(np.isfinite(float(out[1]["loss/total"])))
    return result


def child_equality(spec: dict) -> dict:
    """Both op forms on this device: forward outputs and one train step's gradients."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_default_matmul_precision", "highest")
    from bench_common import synthetic_inputs
    from bench_compile import train_batch

    from ctmvs_jax import train as T
    from ctmvs_jax.config import LossConfig
    from ctmvs_jax.model import CTMVSNet
    from ctmvs_jax.weights import random_variables

    rng = np.random.default_rng(0)
    variables = random_variables(_config("xla"))
    # Non-zero DCN offsets, so that the deformable sampling is exercised.
    variables = jax.tree_util.tree_map_with_path(
        lambda path, v: (0.05 * rng.normal(size=v.shape)).astype(v.dtype)
        if "conv_offset_mask" in jax.tree_util.keystr(path) else v, variables)
    inputs = synthetic_inputs(spec["views"], spec["height"], spec["width"])
    train_inputs = synthetic_inputs(spec["train_views"], spec["train_height"], spec["train_width"])
    batch = train_batch(*train_inputs)

    def rel(a, b):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))

    outputs = {}
    for ops in ("cpu_tuned", "xla"):
        model = CTMVSNet(_config(ops))
        forward = jax.jit(lambda v, i, p, d: model.apply(v, i, p, d))(variables, *inputs)
        grads = jax.jit(lambda v, b: T.compute_gradients(
            v["params"], v["batch_stats"], b, model=model,
            weights=T.loss_weights(LossConfig(fm_weight=0.0)))[::3])(variables, batch)
        outputs[ops] = jax.device_get((forward, grads))
    (fwd_a, (terms_a, grads_a)), (fwd_b, (terms_b, grads_b)) = outputs["cpu_tuned"], outputs["xla"]
    result = {}
    for stage in ("stage1", "stage2", "stage3"):
        result[f"{stage}_prob_volume_rel"] = rel(fwd_a[stage]["prob_volume"],
                                                 fwd_b[stage]["prob_volume"])
        result[f"{stage}_depth_max_abs_mm"] = float(np.abs(
            np.asarray(fwd_a[stage]["depth"]) - np.asarray(fwd_b[stage]["depth"])).max())
    flat_a = jnp.concatenate([jnp.ravel(g) for g in jax.tree.leaves(grads_a)])
    flat_b = jnp.concatenate([jnp.ravel(g) for g in jax.tree.leaves(grads_b)])
    result["train_loss_rel"] = rel(terms_a["total"], terms_b["total"])
    result["train_grads_rel"] = rel(flat_a, flat_b)
    result["train_grads_worst_leaf_rel"] = max(
        rel(a, b) for a, b in zip(jax.tree.leaves(grads_a), jax.tree.leaves(grads_b))
        if np.linalg.norm(np.asarray(b)) > 1e-6 * float(jnp.linalg.norm(flat_b)))
    result["passed"] = bool(result["train_grads_rel"] < 1e-3 and result["train_loss_rel"] < 1e-4
                            and all(result[f"{s}_prob_volume_rel"] < 1e-3
                                    for s in ("stage1", "stage2", "stage3")))
    return result


def spawn_child(spec: dict, timeout: float, script: str = __file__) -> dict:
    """Run one ``spec`` (:func:`child_run` / :func:`child_equality`; ``script --child SPEC``) in
    a fresh Python process, stopped after ``timeout`` seconds: its last JSON line, or
    ``{"error": ...}`` with ``"out of memory"``, ``"timed out after N s"`` or the tail of its
    stderr."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [HERE, os.path.dirname(HERE), os.environ.get("PYTHONPATH", "")])}
    try:
        out = subprocess.run([sys.executable, script, "--child", json.dumps(spec)], env=env,
                             capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    lines = [line for line in out.stdout.splitlines() if line.startswith("{")]
    if out.returncode or not lines:
        tail = out.stderr.strip().splitlines()[-3:]
        oom = "RESOURCE_EXHAUSTED" in out.stderr or "out of memory" in out.stderr.lower()
        return {"error": "out of memory" if oom else " | ".join(tail)[-600:]}
    return json.loads(lines[-1])


def plan(sizes: dict, repeats: int, forms=("xla", "cpu_tuned")) -> list[dict]:
    """The runs in priority order: every program for each of ``forms``
    (``CTMVSNetConfig.ops``) in turn."""
    views, height, width = sizes["train"]
    runs = []
    for ops in forms:
        runs.append({"name": "forward-dtu", "kind": "forward", "ops": ops, "batch": 1,
                     "dtype": "float32", "repeats": repeats, "sizes": sizes["forward-dtu"]})
        for batch, dtype in ((1, "float32"), (1, "bfloat16"), (2, "float32"), (2, "bfloat16")):
            runs.append({"name": f"train-b{batch}-{dtype}", "kind": "train", "ops": ops,
                         "batch": batch, "dtype": dtype, "repeats": repeats,
                         "sizes": [(views, height, width)]})
        runs.append({"name": "forward-tnt", "kind": "forward", "ops": ops, "batch": 1,
                     "dtype": "float32", "repeats": repeats, "sizes": sizes["forward-tnt"]})
    return runs


def sized_specs(run: dict):
    """The child specs of one :func:`plan` entry, one per size, largest first (a caller stops
    at the first that fits); the smaller ones say ``fallback_from`` the first size."""
    first = list(run["sizes"][0])
    for views, height, width in run["sizes"]:
        spec = {k: v for k, v in run.items() if k != "sizes"}
        spec.update(views=views, height=height, width=width)
        if [views, height, width] != first:
            spec["fallback_from"] = first
        yield spec


def ops_specs(auto) -> list[str]:
    """The op forms to time: ``auto``'s mix of families first where it is neither form
    throughout (on GPUs: ``op_forms.AUTO_EXCEPTIONS``), then the plain XLA forms (what
    ``auto`` picks on accelerators for the rest), then the CPU-tuned ones."""
    from ctmvs_jax.op_forms import CPU_TUNED, PLAIN_XLA

    return ([] if auto in (CPU_TUNED, PLAIN_XLA) else [auto.spec()]) + ["xla", "cpu_tuned"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes (CPU smoke run)")
    parser.add_argument("--budget-s", type=float, default=450.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        spec = json.loads(args.child)
        result = child_equality(spec) if spec.get("kind") == "equality" else child_run(spec)
        print(json.dumps(result))
        return 0
    start = time.perf_counter()
    import jax

    from ctmvs_jax.op_forms import resolve_ops

    sizes = QUICK if args.quick else FULL
    result = {"bench": "device_check", "quick": args.quick,
              "device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
              "auto_ops": vars(resolve_ops("auto"))}
    left = lambda: args.budget_s - (time.perf_counter() - start)
    result["equality"] = spawn_child({"kind": "equality", **sizes["equality"]}, max(left(), 1))
    print(json.dumps({"equality": result["equality"]}), file=sys.stderr, flush=True)
    result["runs"], result["skipped"] = [], []
    for run in plan(sizes, args.repeats, ops_specs(resolve_ops("auto"))):
        for spec in sized_specs(run):
            if left() < 20:
                result["skipped"].append(f"{run['name']} {run['ops']} {spec['views']}x"
                                         f"{spec['height']}x{spec['width']}: budget spent")
                break
            measured = spawn_child(spec, min(left(), 240))
            entry = {**spec, **measured}
            result["runs"].append(entry)
            print(json.dumps(entry), file=sys.stderr, flush=True)
            if measured.get("error") != "out of memory":
                break  # fits (or failed otherwise): no smaller size
    result["wall_s"] = round(time.perf_counter() - start, 1)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Training benchmark: steps per second and peak memory of the library's pmapped train step.

The full step (train-mode forward with synchronised BatchNorm, CE + FM losses on the three
stages, backward, pmean, Adam) on one device with batch 1, on random images with a plausible
camera rig. One JSON object per line, e.g.::

    {"bench": "train_step", "config": "3-128-160", "views": 3, "height": 128, "width": 160,
     "remat": false, "dtype": "float32", "median_s": ..., "steps_per_s": ..., "compile_s": ...,
     "peak_memory_gb": ..., "memory_kind": "process_peak_rss", "device": "cpu", ...}

Each configuration runs in two subprocesses sharing a persistent compilation cache: the first
compiles (``compile_s``, ``compile_peak_rss_gb``), the second loads the compiled step from the
cache and trains. ``peak_memory_gb`` is the peak RSS during the timed steps on CPU (Linux
``VmHWM`` reset after the first step: the JAX runtime, the compiled step, model, optimiser state
and batch, but not the compiler's working memory, which ``process_peak_rss_gb`` includes) and
``peak_bytes_in_use`` on accelerators. Times are after compilation, median of ``--repeats``
steps. ``minor_page_faults_per_step`` and ``system_s_per_step`` are the kernel's share of the
timed steps (``getrusage``), ``cpu_malloc`` whether glibc's allocator settings
(:func:`ctmvs_jax.compilation.set_cpu_malloc`) were applied: off as in the CLIs,
``CTMVS_JAX_CPU_MALLOC=1`` runs with them, for an A/B across processes (the timed steps run in
a process that loads the step from the cache, where the settings pay; in a process that compiled
it they do not: docs/performance.md, "glibc's allocator"). ``--loss ce`` drops the FM loss (the
official timing's loss: CE on the three stages). Usage::

    python benchmarks/bench_train.py                    # 3-128-160, 5-512-640 with / without remat
    python benchmarks/bench_train.py --only 5-256-320 --repeats 2 --loss ce
    python benchmarks/bench_train.py --only 5-512-640 --remat --dtype bfloat16
    python benchmarks/bench_train.py --only 3-128-160 --loss ce \
        --versus model.remat_feature_heads=false model.remat_view_costs=false

``--versus OVERRIDE ...`` is an A/B in one process: variant A is the step the other flags
describe, variant B the same with ``section.field=value`` overrides (``train.py --set``
syntax, ``model``, ``optim`` and ``loss`` sections). Both steps are compiled in that process
and timed in alternating pairs (A B, then B A, ...), so that the machine's drift, up to 25 %
within minutes on a shared CPU, falls on both alike; a 2-5 % difference is only visible this
way. It prints one ``{"bench": "train_step_ab", ...}`` line: per variant the median step and
the compile time (compiled in turn, no persistent cache; identical settings share one
compiled step, which is how the tool's noise floor is measured), the loss of the first step, and
``b_over_a``, the median of the per-pair step-time ratios. (No per-variant memory: both states
are resident at once.)
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

from bench_common import peak_memory_gb, reset_peak_rss, synthetic_inputs  # benchmarks/ is on sys.path

CONFIGS = {
    # The synthetic recipe's candidate training sizes (docs/training.md, "A recipe that learns
    # on a CPU").
    "3-64-96": (3, 64, 96),
    "3-96-128": (3, 96, 128),
    "5-64-96": (5, 64, 96),
    "3-128-160": (3, 128, 160),
    "5-256-320": (5, 256, 320),
    "5-512-640": (5, 512, 640),
}
DEFAULT_RUNS = (("3-128-160", False), ("5-512-640", False), ("5-512-640", True))
NUM_DEPTH = 192
SCENE_DEPTH = 650.0


def synthetic_batch(views: int, height: int, width: int) -> dict:
    """A batch of one sample (leading device axis of 1): ``bench_common.synthetic_inputs``'
    images and rig plus a fronto-parallel GT plane at every stage (reference and source views,
    for the FM loss)."""
    import numpy as np

    images, proj, depth_values = synthetic_inputs(views, height, width, NUM_DEPTH)
    sample = {"images": images, "proj_matrices": proj, "depth_values": depth_values,
              "depth": {}, "mask": {}, "src_depths": {}, "src_masks": {},
              "valid": np.ones((1,), bool)}
    for stage, scale in (("stage1", 4), ("stage2", 2), ("stage3", 1)):
        h, w = height // scale, width // scale
        sample["depth"][stage] = np.full((1, h, w), SCENE_DEPTH, np.float32)
        sample["mask"][stage] = np.ones((1, h, w), np.float32)
        sample["src_depths"][stage] = np.full((1, views - 1, h, w), SCENE_DEPTH, np.float32)
        sample["src_masks"][stage] = np.ones((1, views - 1, h, w), np.float32)
    return {k: add_device_axis(v) for k, v in sample.items()}


def add_device_axis(value):
    import numpy as np

    if isinstance(value, dict):
        return {k: add_device_axis(v) for k, v in value.items()}
    return np.asarray(value)[None]


def bench_config(remat: bool, dtype: str, loss: str, ops: str, overrides=()):
    """The :class:`~ctmvs_jax.config.Config` of one measured step: the flags' model and loss
    settings, the default optimiser, then ``overrides`` (``section.field=value``)."""
    from ctmvs_jax.config import Config, CTMVSNetConfig, LossConfig
    from ctmvs_jax.overrides import apply_overrides

    config = Config(model=CTMVSNetConfig(remat_cost_regularizer=remat, dtype=dtype, ops=ops),
                    loss=LossConfig(fm_weight=0.0 if loss == "ce" else LossConfig().fm_weight))
    return apply_overrides(config, overrides)


def build_step(config, batch):
    """``(train_step, state)`` for ``config`` (model, optim and loss sections), initialised and
    frozen as ``train.py`` does, on the first sample of ``batch``."""
    import jax

    from ctmvs_jax import train as T
    from ctmvs_jax.model import CTMVSNet
    from ctmvs_jax.weights import init_variables

    host = jax.tree.map(lambda x: x[0], batch)
    inputs = (host["images"], host["proj_matrices"], host["depth_values"])
    model = CTMVSNet(config.model)
    variables = init_variables(model, *inputs, keep_compiled=False)  # as train.py
    frozen = T.unused_parameters(model, variables, *inputs)
    steps = T.build_step_functions(config.model, config.optim, config.loss, 1000, frozen)
    return steps.train_step, T.replicate(T.create_train_state(variables, steps.tx))


def timed_step(train_step, state, batch):
    """One step to completion: ``(new_state, metrics, seconds)``."""
    import jax

    start = time.perf_counter()
    state, metrics, _ = train_step(state, batch)
    jax.block_until_ready(metrics)
    return state, metrics, time.perf_counter() - start


def run_one(name: str, repeats: int, remat: bool, dtype: str, loss: str, cache: str,
            ops: str = "auto") -> dict:
    from ctmvs_jax.compilation import prepare_cpu_process

    prepared = prepare_cpu_process()  # as the CLIs (CTMVS_JAX_CPU_XLA_FLAGS=0 / _CPU_MALLOC=1)
    import jax
    import numpy as np

    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

    views, height, width = CONFIGS[name]
    batch = synthetic_batch(views, height, width)
    train_step, state = build_step(bench_config(remat, dtype, loss, ops), batch)
    state, metrics, compile_s = timed_step(train_step, state, batch)
    device = jax.devices()[0]
    lifetime_peak_gb = peak_memory_gb(device)
    # CPU: measure the training steps' own peak RSS (everything resident -- runtime, compiled
    # step, state, batch -- but not the compiler's working memory).
    reset = device.platform == "cpu" and reset_peak_rss()
    runs = []
    usage_before = resource.getrusage(resource.RUSAGE_SELF)
    for _ in range(repeats):
        state, metrics, seconds = timed_step(train_step, state, batch)
        runs.append(seconds)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    median = float(np.median(runs))
    return {"bench": "train_step", "config": name, "views": views, "height": height,
            "width": width, "remat": remat, "dtype": dtype, "loss": loss, "ops": ops,
            "median_s": median,
            "steps_per_s": 1.0 / median, "runs_s": runs, "compile_s": compile_s,
            "loss_value": float(metrics["loss/total"][0]), "finite": bool(metrics["finite"][0]),
            "peak_memory_gb": peak_memory_gb(device), "process_peak_rss_gb": lifetime_peak_gb,
            "memory_kind": ("peak_bytes_in_use" if device.platform != "cpu" else
                            "peak_rss_during_steps" if reset else "process_peak_rss"),
            "minor_page_faults_per_step": (usage.ru_minflt - usage_before.ru_minflt) / repeats,
            "system_s_per_step": (usage.ru_stime - usage_before.ru_stime) / repeats,
            "cpu_malloc": prepared["malloc"],
            "device": device.platform, "device_kind": device.device_kind, "jax": jax.__version__}


def run_ab(name: str, repeats: int, remat: bool, dtype: str, loss: str, ops: str,
           overrides) -> dict:
    """``--versus``: variants A (the flags) and B (plus ``overrides``) compiled and timed in
    alternating pairs in this process (see the module docstring)."""
    from ctmvs_jax.compilation import prepare_cpu_process

    prepare_cpu_process()
    import jax
    import numpy as np

    # Both configs first: a bad override fails before anything compiles.
    configs = {key: (extra, bench_config(remat, dtype, loss, ops, extra))
               for key, extra in (("a", ()), ("b", tuple(overrides)))}
    views, height, width = CONFIGS[name]
    batch = synthetic_batch(views, height, width)
    variants = {}
    for key, (extra, config) in configs.items():
        train_step, state = build_step(config, batch)
        state, metrics, compile_s = timed_step(train_step, state, batch)
        variants[key] = {"step": train_step, "state": state, "runs_s": [],
                         "result": {"overrides": list(extra), "compile_s": compile_s,
                                    "first_loss": float(metrics["loss/total"][0]),
                                    "finite": bool(metrics["finite"][0])}}
    for pair in range(repeats):
        for key in ("ab" if pair % 2 == 0 else "ba"):
            variant = variants[key]
            variant["state"], _, seconds = timed_step(variant["step"], variant["state"], batch)
            variant["runs_s"].append(seconds)
    result = {"bench": "train_step_ab", "config": name, "views": views, "height": height,
              "width": width, "remat": remat, "dtype": dtype, "loss": loss, "ops": ops,
              "pairs": repeats}
    for key, variant in variants.items():
        result[key] = {**variant["result"], "median_s": float(np.median(variant["runs_s"])),
                       "runs_s": variant["runs_s"]}
    ratios = np.asarray(variants["b"]["runs_s"]) / np.asarray(variants["a"]["runs_s"])
    device = jax.devices()[0]
    return {**result, "b_over_a": float(np.median(ratios)), "pair_ratios": ratios.tolist(),
            "device": device.platform, "device_kind": device.device_kind, "jax": jax.__version__}


def main():
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", choices=sorted(CONFIGS), action="append")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--remat", action="store_true", help="rematerialise the 3D U-Nets")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    parser.add_argument("--loss", default="full", choices=["full", "ce"],
                        help="full: CE + FM (the paper); ce: CE only (the official timing)")
    parser.add_argument("--ops", default="auto",
                        help="CTMVSNetConfig.ops spec, e.g. 'cpu_tuned,warp=xla' (op forms A/B)")
    parser.add_argument("--versus", nargs="+", metavar="OVERRIDE",
                        help="A/B in one process against these section.field=value overrides "
                             "(--repeats alternating pairs; see above)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--cache", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(run_one(args.only[0], args.repeats, args.remat, args.dtype, args.loss,
                                 args.cache, args.ops)), flush=True)
        return
    if args.versus:
        for name in args.only or [DEFAULT_RUNS[0][0]]:
            print(json.dumps(run_ab(name, args.repeats, args.remat, args.dtype, args.loss,
                                    args.ops, args.versus)), flush=True)
        return
    runs = [(name, args.remat) for name in args.only] if args.only else DEFAULT_RUNS
    for name, remat in runs:
        with tempfile.TemporaryDirectory(prefix="bench_train_cache_") as cache:
            results = []
            for repeats in (0, args.repeats):  # compile (and fill the cache), then train
                cmd = [sys.executable, __file__, "--worker", "--only", name, "--repeats",
                       str(max(repeats, 1)), "--dtype", args.dtype, "--loss", args.loss,
                       "--ops", args.ops, "--cache", cache] + (["--remat"] if remat else [])
                result = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
                line = result.stdout.strip().splitlines()[-1] if result.stdout.strip() else ""
                if result.returncode != 0 or not line.startswith("{"):
                    results = None
                    print(json.dumps({"config": name, "remat": remat,
                                      "error": result.stderr.strip()[-2000:]}), flush=True)
                    break
                results.append(json.loads(line))
            if results:
                compiled, trained = results
                trained.update(compile_s=compiled["compile_s"],
                               compile_peak_rss_gb=compiled["peak_memory_gb"],
                               cached_load_s=trained["compile_s"])
                print(json.dumps(trained), flush=True)


if __name__ == "__main__":
    main()

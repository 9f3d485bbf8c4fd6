"""Model benchmark: inference forward time and peak memory at three sizes, and one training step.

The training step (``train-3-128-160``) is the library's pmapped train step with the CE loss (the
official timing's), measured by ``bench_train.run_one``.

Prints one JSON object per line (machine-readable), e.g.::

    {"bench": "forward", "views": 3, "height": 128, "width": 160, "median_s": ..., "runs_s": [...],
     "compile_s": ..., "peak_rss_gb": ..., "device": "cpu", ...}

Each configuration runs in its own subprocess so that peak memory is per configuration (on CPU
the peak RSS during the timed runs, i.e. everything resident but not the compiler's working
memory, which ``process_peak_rss_gb`` includes; ``peak_bytes_in_use`` on accelerators). Times are after compilation, median of
``--repeats`` runs (default 3); ``minor_page_faults_per_run`` and ``system_s_per_run`` are the
kernel's share of the timed runs (``getrusage``), ``cpu_malloc`` whether glibc's allocator
settings were applied (:func:`ctmvs_jax.compilation.set_cpu_malloc`: as in the CLIs, only with
``CTMVS_JAX_CPU_MALLOC=1``, and then the training ones for the train step). Usage::

    python benchmarks/bench_model.py                  # all configurations
    python benchmarks/bench_model.py --only forward-3-128-160
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

from bench_common import peak_memory_gb, reset_peak_rss, synthetic_inputs  # benchmarks/ is on sys.path

CONFIGS = {
    "forward-3-128-160": ("forward", 3, 128, 160),
    "forward-5-256-320": ("forward", 5, 256, 320),
    "forward-5-512-640": ("forward", 5, 512, 640),
    "train-3-128-160": ("train", 3, 128, 160),
}


def build_forward(model_config, views: int, height: int, width: int):
    """``(forward, args)``: the jitted inference forward (final depth) of ``CTMVSNet(model_config)``
    on ``bench_common.synthetic_inputs`` with freshly initialised weights, and its arguments."""
    import jax

    from ctmvs_jax.model import CTMVSNet

    model = CTMVSNet(model_config)
    images, proj, depth_values = synthetic_inputs(views, height, width)
    variables = jax.jit(model.init)(jax.random.PRNGKey(0), images, proj, depth_values)
    forward = jax.jit(lambda v, i, p, d: model.apply(v, i, p, d)["depth"])
    return forward, (variables, images, proj, depth_values)


def run_one(name: str, repeats: int, remat: bool, ops: str = "auto") -> dict:
    from ctmvs_jax.compilation import prepare_cpu_process

    kind, views, height, width = CONFIGS[name]
    # as the CLIs (CTMVS_JAX_CPU_XLA_FLAGS=0: no flags; CTMVS_JAX_CPU_MALLOC=1: the allocator
    # settings, the training ones for a train step)
    prepared = prepare_cpu_process("training" if kind == "train" else "inference")
    import jax
    import numpy as np

    from ctmvs_jax.config import CTMVSNetConfig

    if kind == "train":
        # The library's own pmapped train step (CE loss, as the official timing), measured by
        # bench_train (one implementation of the training benchmark).
        import tempfile

        from bench_train import run_one as run_train_step

        with tempfile.TemporaryDirectory(prefix="bench_model_cache_") as cache:
            return run_train_step(name.split("-", 1)[1], repeats, remat, "float32", "ce", cache,
                                  ops)
    step, args = build_forward(CTMVSNetConfig(remat_cost_regularizer=remat, ops=ops), views,
                               height, width)

    start = time.perf_counter()
    jax.block_until_ready(step(*args))
    compile_s = time.perf_counter() - start
    device = jax.devices()[0]
    lifetime_peak_gb = peak_memory_gb(device)
    reset = device.platform == "cpu" and reset_peak_rss()  # measure the runs, not the compiler
    resident_gb = peak_memory_gb(device) if reset else None  # before the runs (CPU)
    runs = []
    usage_before = resource.getrusage(resource.RUSAGE_SELF)
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(step(*args))
        runs.append(time.perf_counter() - start)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return {"bench": kind, "config": name, "views": views, "height": height, "width": width,
            "remat": remat, "ops": ops, "median_s": float(np.median(runs)), "runs_s": runs,
            "compile_s": compile_s, "peak_memory_gb": peak_memory_gb(device),
            "process_peak_rss_gb": lifetime_peak_gb, "resident_before_runs_gb": resident_gb,
            "memory_kind": ("peak_bytes_in_use" if device.platform != "cpu" else
                            "peak_rss_during_runs" if reset else "process_peak_rss"),
            "minor_page_faults_per_run": (usage.ru_minflt - usage_before.ru_minflt) / repeats,
            "system_s_per_run": (usage.ru_stime - usage_before.ru_stime) / repeats,
            "cpu_malloc": prepared["malloc"],
            "device": device.platform, "device_kind": device.device_kind,
            "jax": jax.__version__}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", choices=sorted(CONFIGS), action="append")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--remat", action="store_true", help="rematerialise the 3D U-Nets")
    parser.add_argument("--ops", default="auto",
                        help="CTMVSNetConfig.ops spec, e.g. 'cpu_tuned,warp=xla' (op forms A/B)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(run_one(args.only[0], args.repeats, args.remat, args.ops)), flush=True)
        return
    for name in args.only or list(CONFIGS):
        cmd = [sys.executable, __file__, "--worker", "--only", name, "--repeats", str(args.repeats),
               "--ops", args.ops]
        if args.remat:
            cmd.append("--remat")
        result = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
        line = result.stdout.strip().splitlines()[-1] if result.stdout.strip() else ""
        if result.returncode != 0 or not line.startswith("{"):
            print(json.dumps({"config": name, "error": result.stderr.strip()[-2000:]}), flush=True)
        else:
            print(line, flush=True)


if __name__ == "__main__":
    main()

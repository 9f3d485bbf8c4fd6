"""Time to the first result with JAX's persistent compilation cache: a cold and a warm process.

Runs each measured program twice, each time in a fresh Python process sharing one empty cache
directory (:func:`ctmvs_jax.compilation.enable_compilation_cache`): the first run compiles and
writes the cache, the second loads it. Programs: ``forward`` (inference, the default
``CTMVSNetConfig`` at N=3 128x160) and ``train`` (one jitted train step, CE loss, batch 1).
Prints one JSON object::

    {"bench": "compile", "views": 3, "height": 128, "width": 160,
     "forward": {"first": {"compile_s": ..., "first_result_s": ..., "process_s": ...},
                 "second": {...}},
     "train": {...}}

Each process starts as the CLIs do (:func:`ctmvs_jax.compilation.prepare_cpu_process`:
XLA:CPU's flags, which cost compile time, docs/performance.md, "XLA:CPU flags"; switched off
with ``CTMVS_JAX_CPU_XLA_FLAGS=0``; glibc's allocator settings only with
``CTMVS_JAX_CPU_MALLOC=1``, as in the CLIs since 2026-12-25; from 2026-12-24 18:30 UTC until
then the ``train`` processes ran with them). ``compile_s``: ``lower +
compile``; ``first_result_s``: from the start of the process's work (after imports) to the
first result on the host; ``process_s``: the whole child process.
Usage::

    python benchmarks/bench_compile.py                      # forward and train
    python benchmarks/bench_compile.py --programs forward --height 128 --width 160
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def train_batch(images, proj, depth_values, batch_size: int = 1):
    """A train-step batch of ``batch_size`` copies of batch-1 inputs (``synthetic_inputs``) plus
    random GT depths inside the depth range and full masks per stage."""
    import numpy as np

    rng = np.random.default_rng(0)
    tile = lambda a: np.concatenate([a] * batch_size, axis=0)
    height, width = images.shape[-2:]
    batch = {"images": tile(images), "proj_matrices": {k: tile(v) for k, v in proj.items()},
             "depth_values": tile(depth_values), "depth": {}, "mask": {}}
    for stage, scale in (("stage1", 4), ("stage2", 2), ("stage3", 1)):
        shape = (batch_size, height // scale, width // scale)
        batch["depth"][stage] = rng.uniform(depth_values[0, 10], depth_values[0, -10],
                                            size=shape).astype(np.float32)
        batch["mask"][stage] = np.ones(shape, np.float32)
    return batch


def child(program: str, views: int, height: int, width: int, cache: str, ops: str) -> dict:
    """One measured process: enable the cache, build, compile, run once."""
    start = time.perf_counter()
    from ctmvs_jax.compilation import prepare_cpu_process

    prepare_cpu_process("training" if program == "train" else "inference")  # as the CLIs
    import jax

    from bench_common import synthetic_inputs  # benchmarks/ is on sys.path
    from ctmvs_jax.compilation import enable_compilation_cache
    from ctmvs_jax.config import CTMVSNetConfig, LossConfig, OptimConfig
    from ctmvs_jax.model import CTMVSNet
    from ctmvs_jax.weights import random_variables

    enable_compilation_cache(cache)
    imported = time.perf_counter()
    config = CTMVSNetConfig(ops=ops)
    model = CTMVSNet(config)
    variables = random_variables(config)
    inputs = synthetic_inputs(views, height, width)
    if program == "forward":
        fn = jax.jit(lambda v, i, p, d: model.apply(v, i, p, d)["depth"])
        args = (variables, *inputs)
    else:
        from ctmvs_jax import train as T

        optim_config, loss_config = OptimConfig(), LossConfig(fm_weight=0.0)
        tx = T.make_optimizer(optim_config, 100)
        state = T.create_train_state(variables, tx)
        # The new state is an output: returning only the loss would let XLA drop the backward
        # pass and the update (the loss depends on the forward alone).
        def step(s, b):
            new_state, metrics, _ = T.train_step(
                s, b, model=model, tx=tx, weights=T.loss_weights(loss_config),
                schedule=T.learning_rate_schedule(optim_config, 100), axis_name=None)
            return new_state, metrics["loss/total"]

        fn = jax.jit(step)
        args = (state, train_batch(*inputs))
    lowered_at = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compiled_at = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    done = time.perf_counter()
    return {"compile_s": round(compiled_at - lowered_at, 2),
            "first_result_s": round(done - imported, 2),
            "imports_s": round(imported - start, 2)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--programs", nargs="+", default=["forward", "train"],
                        choices=["forward", "train"])
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--ops", default="auto", help="CTMVSNetConfig.ops")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--cache", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.views, args.height, args.width, args.cache,
                               args.ops)))
        return 0
    import jax

    result = {"bench": "compile", "views": args.views, "height": args.height,
              "width": args.width, "ops": args.ops, "device": jax.devices()[0].device_kind}
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [HERE, os.path.dirname(HERE), os.environ.get("PYTHONPATH", "")])}
    for program in args.programs:
        with tempfile.TemporaryDirectory(prefix="bench_compile_cache_") as cache:
            runs = {}
            for run in ("first", "second"):
                start = time.perf_counter()
                out = subprocess.run(
                    [sys.executable, __file__, "--child", program, "--cache", cache,
                     "--views", str(args.views), "--height", str(args.height),
                     "--width", str(args.width), "--ops", args.ops],
                    env=env, capture_output=True, text=True, check=False)
                if out.returncode:
                    sys.stderr.write(out.stderr)
                    raise SystemExit(f"bench_compile: the {run} {program} process failed")
                runs[run] = {**json.loads(out.stdout.strip().splitlines()[-1]),
                             "process_s": round(time.perf_counter() - start, 2)}
                print(json.dumps({program: {run: runs[run]}}), file=sys.stderr, flush=True)
            runs["cache_mb"] = round(sum(
                os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(cache)
                for f in files) / 1e6, 1)
            result[program] = runs
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""bfloat16 vs float32 forward with the shipped weights: how many final depths move, time, memory.

On a synthetic scene (the shipped checkpoint's domain) it runs the float32 forward and the
bfloat16 forward with every ``keep_float32`` setting asked for (``--keep``, each a
comma-separated list of ``CTMVSNetConfig.keep_float32`` parts; ``none`` = everything in
bfloat16; ``default`` = the config's default), and prints one JSON object::

    {"bench": "precision", "views": 3, "height": 128, "width": 160, "interval_mm": ...,
     "float32": {"median_s": ..., "memory_gb": ..., "compile_s": ...},  # compile_s: 0 if cached
     "bfloat16": [{"keep_float32": [...], "fraction_off": ..., "fraction_off_stage1": ...,
                   "mean_abs_diff_mm": ..., "median_s": ..., "memory_gb": ..., ...}, ...]}

``float32.fraction_off_bf16_rounded_weights``: the same float32 program with only the weights
rounded to bfloat16 (the floor any bfloat16 compute inherits). ``fraction_off``: the fraction of final-depth pixels more than ``--intervals`` (default 4) depth
intervals from the float32 result; one interval is the model's base interval
``(dv[-1] - dv[0]) / len(dv)`` (2.65 mm on this scene as on DTU). ``fraction_off_stage{1,2}``:
the same for the coarser stages (their own pixels). ``memory_gb``: XLA's buffer assignment of
the compiled forward (arguments + outputs + temporaries; the same number on every backend),
plus ``peak_bytes_in_use`` on accelerators. Usage::

    python benchmarks/bench_precision.py                       # N=3 128x160
    python benchmarks/bench_precision.py --height 512 --width 640 --keep none default
    python benchmarks/bench_precision.py --checkpoint other.npz --keep none prob_logits,amt
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time


def scene_inputs(views: int, height: int, width: int, seed: int = 7):
    """``(images [1, N, 3, H, W], proj {stage: [1, N, 2, 4, 4]}, depth_values [1, 192])`` of a
    rendered synthetic scene (reference view 0, its ring neighbours as sources)."""
    import numpy as np

    from ctmvs_jax.data import samples, synthetic

    scene = synthetic.generate_scene(seed, height=height, width=width, num_views=max(views, 5))
    order = [0] + list(range(1, views))
    light = min(3, scene.images.shape[1] - 1)
    images = scene.images[order, light].astype(np.float32) / 255.0  # [N, H, W, 3] in [0, 1]
    intrinsics = scene.intrinsics[order].astype(np.float32).copy()
    intrinsics[:, :2] /= 4.0  # stage-1 (1/4 resolution) intrinsics
    proj = samples.stage_proj_matrices(scene.extrinsics[order].astype(np.float32), intrinsics)
    depth_values = (synthetic.DTU_DEPTH_MIN + synthetic.DTU_DEPTH_INTERVAL * 1.06
                    * np.arange(synthetic.DTU_NUM_DEPTH)).astype(np.float32)
    return (np.moveaxis(images, -1, 1)[None], {k: v[None] for k, v in proj.items()},
            depth_values[None])


def measure(model, variables, inputs, repeats: int) -> dict:
    """Compile, run ``repeats`` times; outputs (numpy), median time, compile time, memory."""
    import jax
    import numpy as np

    def forward(v, images, proj, dv):
        out = model.apply(v, images, proj, dv)
        return {s: out[s]["depth"] for s in ("stage1", "stage2", "stage3")}

    start = time.perf_counter()
    compiled = jax.jit(forward).lower(variables, *inputs).compile()
    compile_s = time.perf_counter() - start
    analysis = compiled.memory_analysis()
    memory = None if analysis is None else (analysis.argument_size_in_bytes
                                            + analysis.output_size_in_bytes
                                            + analysis.temp_size_in_bytes) / 1e9
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(compiled(variables, *inputs))
        times.append(time.perf_counter() - start)
    device = jax.devices()[0]
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    result = {"median_s": round(float(np.median(times)), 3), "compile_s": round(compile_s, 1),
              "memory_gb": None if memory is None else round(memory, 3)}
    if stats and "peak_bytes_in_use" in stats:
        result["peak_bytes_in_use_gb"] = round(stats["peak_bytes_in_use"] / 1e9, 3)
    return {"depths": {k: np.asarray(v, np.float64) for k, v in out.items()},
            "compiled": compiled, **result}


def parse_keep(text: str, default: tuple[str, ...]) -> tuple[str, ...]:
    if text == "default":
        return tuple(default)
    if text == "none":
        return ()
    return tuple(part.strip() for part in text.split(",") if part.strip())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--checkpoint", default=None,
                        help="weights (default: the shipped ctmvs_jax/assets checkpoint)")
    parser.add_argument("--keep", nargs="+", default=["none", "default"],
                        help="keep_float32 settings to measure: 'none', 'default' or part lists")
    parser.add_argument("--intervals", type=float, default=4.0)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--ops", default="auto", help="CTMVSNetConfig.ops")
    parser.add_argument("--cache", default=None,
                        help="persistent compilation cache directory (default: the library's, "
                             "ctmvs_jax.compilation; CTMVS_JAX_COMPILATION_CACHE=0 disables it)")
    args = parser.parse_args(argv)
    from ctmvs_jax.compilation import enable_compilation_cache

    enable_compilation_cache(args.cache)  # repeated settings load their compiled forwards

    import numpy as np

    from ctmvs_jax import weights
    from ctmvs_jax.config import CTMVSNetConfig, get_preset
    from ctmvs_jax.demo import demo_checkpoint
    from ctmvs_jax.model import CTMVSNet

    base = dataclasses.replace(get_preset("synthetic").model, ops=args.ops)
    checkpoint = args.checkpoint or demo_checkpoint()
    variables = weights.load_variables(checkpoint, base)
    inputs = scene_inputs(args.views, args.height, args.width)
    interval = float((inputs[2][0, -1] - inputs[2][0, 0]) / inputs[2].shape[1])
    reference = measure(CTMVSNet(base), variables, inputs, args.repeats)
    result = {"bench": "precision", "views": args.views, "height": args.height,
              "width": args.width, "checkpoint": os.fspath(checkpoint),
              "interval_mm": round(interval, 4), "intervals": args.intervals,
              "float32": {k: v for k, v in reference.items() if k not in ("depths", "compiled")},
              "bfloat16": []}
    # The sensitivity floor: the float32 program with the weights rounded to bfloat16 (what
    # every bfloat16 layer computes with), no other change.
    import jax
    import jax.numpy as jnp

    rounded = jax.tree.map(lambda a: np.asarray(jnp.asarray(a, jnp.bfloat16), np.float32),
                           variables)
    depth = np.asarray(reference["compiled"](rounded, *inputs)["stage3"], np.float64)
    result["float32"]["fraction_off_bf16_rounded_weights"] = round(float(np.mean(
        np.abs(depth - reference["depths"]["stage3"]) > args.intervals * interval)), 4)
    for text in args.keep:
        keep = parse_keep(text, CTMVSNetConfig.keep_float32)
        config = dataclasses.replace(base, dtype="bfloat16", keep_float32=keep)
        run = measure(CTMVSNet(config), variables, inputs, args.repeats)
        entry = {"keep_float32": list(keep)}
        for stage in ("stage1", "stage2", "stage3"):
            diff = np.abs(run["depths"][stage] - reference["depths"][stage])
            key = "fraction_off" if stage == "stage3" else f"fraction_off_{stage}"
            entry[key] = round(float(np.mean(diff > args.intervals * interval)), 4)
            if stage == "stage3":
                entry["mean_abs_diff_mm"] = round(float(diff.mean()), 3)
        entry.update({k: v for k, v in run.items() if k not in ("depths", "compiled")})
        result["bfloat16"].append(entry)
        print(json.dumps(entry), file=sys.stderr, flush=True)  # progress
    result["device"] = jax.devices()[0].device_kind
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

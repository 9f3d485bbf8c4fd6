"""Evaluation benchmark: seconds per scene for inference + fusion + metrics.

A synthetic 49-view scene at 512x640 in the DTU-eval layout (with GT depth and GT cloud) is
evaluated exactly as ``eval.py --preset dtu`` would (full model: N=5, ndepths 48/32/8, 192-plane
sweep x1.06, previews on, gipuma fusion unless ``--fusion``), then the same fusion + metrics are
timed once more on the GT depth maps ("oracle": a realistic, dense cloud; random weights give
few fused points, which makes the metrics step unrepresentatively cheap). Prints one JSON
object, e.g.::

    {"bench": "eval", "views": 49, "height": 512, "width": 640, "inference_s": ...,
     "compile_s": ..., "inference_s_per_view": ..., "fusion_s": ..., "metrics_s": ...,
     "scene_s": ..., "oracle": {"fusion_s": ..., "metrics_s": ..., "points": ...}, ...}

``scene_s`` = inference (with its one compilation) + fusion + metrics. Scene generation is
timed separately (``generate_s``) and excluded. Usage::

    python benchmarks/bench_eval.py                       # random weights (timing only)
    python benchmarks/bench_eval.py --checkpoint model_dtu.ckpt --views 49
    python benchmarks/bench_eval.py --views 7 --height 128 --width 160   # a quick check
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))


def _generate(root: Path, views: int, height: int, width: int, seed: int) -> float:
    from ctmvs_jax.demo import make_demo_scene

    start = time.perf_counter()
    make_demo_scene(root, seed=seed, height=height, width=width, num_views=views)
    return time.perf_counter() - start


def _oracle(data_root: Path, out_dir: Path, scan: str, fusion_config, views: int) -> dict:
    """Fusion + metrics of the GT depth maps (confidence 1) in the layout inference wrote."""
    import numpy as np

    from ctmvs_jax.data import io as mvs_io
    from ctmvs_jax.evaluation import dtu_scan_number, evaluate_dtu_scan, fuse_scene, ply_name_for
    from ctmvs_jax.scene_outputs import write_pfm_atomic

    scan_dir = out_dir / "oracle" / scan
    shutil.copytree(out_dir / scan, scan_dir, ignore=shutil.ignore_patterns("mask", "*.png"))
    for view in range(views):
        gt = mvs_io.read_pfm(data_root / scan / "depth_gt" / f"{view:08d}.pfm")[0]
        write_pfm_atomic(scan_dir / "depth_est" / f"{view:08d}.pfm", gt)
        write_pfm_atomic(scan_dir / "confidence" / f"{view:08d}.pfm", np.ones_like(gt))
    ply = out_dir / "oracle" / ply_name_for(scan, "dtu")
    start = time.perf_counter()
    result = fuse_scene(scan_dir, data_root / scan / "pair.txt", fusion_config, ply)
    fusion_s = time.perf_counter() - start
    start = time.perf_counter()
    metrics = evaluate_dtu_scan(ply, dtu_scan_number(scan), data_root)
    return {"fusion_s": round(fusion_s, 2), "metrics_s": round(time.perf_counter() - start, 2),
            "points": result.summary["total_points"], "accuracy": metrics["accuracy"],
            "completeness": metrics["completeness"]}


def _finite_or_none(value):
    """JSON has no NaN: metrics of an empty cloud become null."""
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, float) and value != value:
        return None
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--views", type=int, default=49)
    parser.add_argument("--height", type=int, default=512)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--seed", type=int, default=1, help="scene seed (scan<seed>)")
    parser.add_argument("--checkpoint", type=Path, help="weights (default: random, timing only)")
    parser.add_argument("--fusion", default=None, help="normal | dynamic | gipuma (default: dtu's)")
    parser.add_argument("--no-previews", action="store_true")
    parser.add_argument("--work", type=Path,
                        help="working folder (default: a temp folder, removed)")
    parser.add_argument("overrides", nargs="*",
                        help="section.field=value overrides (ctmvs_jax.overrides)")
    args = parser.parse_args(argv)

    work = args.work or Path(tempfile.mkdtemp(prefix="bench_eval_"))
    data_root, out_dir = work / "data", work / "out"
    generate_s = _generate(data_root, args.views, args.height, args.width, args.seed)

    import jax

    from ctmvs_jax import weights
    from ctmvs_jax.config import fusion_preset, get_preset
    from ctmvs_jax.evaluation import run_evaluation
    from ctmvs_jax.overrides import apply_overrides

    config = get_preset("dtu")  # as eval.py --preset dtu [--fusion M] --set ...
    if args.fusion:
        config = dataclasses.replace(config, fusion=fusion_preset(args.fusion, "dtu"))
    config = apply_overrides(config, list(args.overrides))
    config = dataclasses.replace(config, data=dataclasses.replace(config.data, root=str(data_root)))
    fusion_config = config.fusion
    start = time.perf_counter()
    variables = (weights.load_variables(args.checkpoint, config.model) if args.checkpoint
                 else weights.random_variables(config.model, seed=0))
    load_s = time.perf_counter() - start
    scan = f"scan{args.seed}"
    summary = run_evaluation(config, out_dir, variables=variables, fusion_config=fusion_config,
                             scans=[scan], previews=not args.no_previews, progress=False)
    record = summary["per_scan"][scan]
    inf = record["inference"]
    metrics_s = record.get("metrics_seconds", 0.0)
    result = {
        "bench": "eval", "views": args.views, "height": args.height, "width": args.width,
        "num_views_per_sample": config.data.num_views, "ndepths": list(config.model.ndepths),
        "fusion": fusion_config.method, "previews": not args.no_previews,
        "random_weights": args.checkpoint is None, "device": jax.devices()[0].platform,
        "cpu_count": os.cpu_count(), "machine": platform.machine(),
        "generate_s": round(generate_s, 2), "load_weights_s": round(load_s, 2),
        "compile_s": round(inf["compile_seconds"], 2),
        "inference_s": round(inf["seconds"]["total"], 2),
        "inference_s_per_view": round((inf["seconds"]["total"] - inf["compile_seconds"])
                                      / inf["num_views"], 3),
        "inference_breakdown_s": {k: round(v, 2) for k, v in inf["seconds"].items()},
        "fusion_s": round(record["fusion"]["seconds"], 2),
        "points": record["fusion"]["total_points"],
        "metrics_s": round(metrics_s, 2),
        "scene_s": round(inf["seconds"]["total"] + record["fusion"]["seconds"] + metrics_s, 2),
        "metrics": {k: record.get("metrics", {}).get(k) for k in ("accuracy", "completeness")},
        "oracle": _oracle(data_root, out_dir, scan, fusion_config, args.views),
        "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 2),
    }
    print(json.dumps(_finite_or_none(result)))
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

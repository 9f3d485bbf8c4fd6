#!/usr/bin/env python
"""Held-out DTU-layout scenes through the demo's code path: depth metrics, the fused cloud and
its ratio to the same scene's GT-depth fusion, for a checkpoint and several views per depth map.

Scenes are ``ctmvs_jax.demo.make_demo_scene(root, seed=S)`` (7 views; pick seeds other than the
demo's, 1), evaluated as ``eval.py --demo`` does (the synthetic preset, normal fusion), with
``eval.num_views`` set per run. One JSON line per (seed, views)::

    python benchmarks/eval_heldout.py --checkpoint ctmvs_jax/assets/ctmvsnet_synthetic.npz \\
        --seeds 11,12,13,14,15,16 --views 3,5 --size 128x160 --out /tmp/heldout

(``docs/training.md``'s "Evaluated with 5 views per depth map" table.) ``--renderer mesh``
makes the scenes with the second, independent renderer instead
(``ctmvs_jax.demo.make_demo_scene(renderer="mesh")``; ``docs/training.md``'s "Scenes of another
renderer"), in folders named ``mesh_seed{S}_{size}``. ``--set
section.field=value`` overrides the demo config for both clouds, e.g. ``--set
fusion.thres_view=4``: the GT-depth cloud goes through the same fusion, so the ratio compares
like with like (``docs/training.md``'s fusion thresholds table). A ``model.*`` override changes
the network for the model's cloud only, e.g. ``--set model.depth_interval_ratios=4,2,0.5``
(stage 2's planes twice as far apart: it reaches twice as far from stage 1's depth).
``--eval-size HxW`` evaluates scenes rendered at ``--size`` through the loader's resize bound
(``data.max_h`` / ``data.max_w``, as ``eval.py --set data.max_h=.. data.max_w=..`` does), e.g.
DTU-size renderings at the checkpoint's scale (``docs/training.md``'s "Image size" paragraph);
the GT-depth cloud stays at ``--size``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--seeds", default="11,12,13,14,15,16")
    parser.add_argument("--views", default="3,5")
    parser.add_argument("--size", default="128x160", metavar="HxW")
    parser.add_argument("--eval-size", default=None, metavar="HxW",
                        help="resize bound for the network's input (default: --size)")
    parser.add_argument("--renderer", choices=("analytic", "mesh"), default="analytic",
                        help="scenes of the training stream's renderer (the demo's) or of the "
                             "independent mesh rasteriser (ctmvs_jax.data.mesh_scenes)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.FIELD=VALUE",
                        help="config override for both clouds (repeatable), e.g. fusion.thres_view=4")
    args = parser.parse_args(argv)

    from ctmvs_jax.compilation import prepare_cpu_process

    prepare_cpu_process("inference")  # as eval.py
    from ctmvs_jax import demo, weights
    from ctmvs_jax.cli.common import parse_height_width
    from ctmvs_jax.config import get_preset
    from ctmvs_jax.evaluation import run_evaluation
    from ctmvs_jax.overrides import apply_overrides
    from ctmvs_jax.predictor import Predictor

    height, width = parse_height_width(args.size, "--size")
    eval_height, eval_width = parse_height_width(args.eval_size or args.size, "--eval-size")
    at = "" if (eval_height, eval_width) == (height, width) else f"_at{eval_height}x{eval_width}"
    # The view count changes the data, not the network; ``model.*`` overrides (e.g. the
    # hypotheses per stage) change the network that reads the checkpoint.
    model = apply_overrides(get_preset("synthetic"), args.overrides).model
    predictor = Predictor(weights.read_weights(args.checkpoint, model).variables, model)
    for seed in (int(s) for s in args.seeds.split(",")):
        scene_dir = args.out / f"{'mesh_' if args.renderer == 'mesh' else ''}seed{seed}_{args.size}"
        root, scan = scene_dir / "data", f"scan{seed}"
        if not (root / scan).is_dir():
            demo.make_demo_scene(root, seed=seed, height=height, width=width,
                                 renderer=args.renderer)
        fusion = demo.demo_config(root, height, width, args.overrides).fusion
        suffix = "".join(f"_{o}" for o in args.overrides)  # one output folder per setting
        gt = demo.gt_depth_cloud(root, scan, fusion, scene_dir / f"gt_depth{suffix}")
        for views in (int(v) for v in args.views.split(",")):
            config = demo.demo_config(root, eval_height, eval_width,
                                      [*args.overrides, f"eval.num_views={views}"])
            summary = run_evaluation(
                config, scene_dir / f"views{views}{suffix}{at}", variables=None,
                predictor=predictor, fusion_config=config.fusion, scans=[scan], progress=False,
                overwrite=True)
            record = summary["per_scan"][scan]
            overall, gt_overall = record["metrics"]["overall"], gt["metrics"]["overall"]
            print(json.dumps({
                "seed": seed, "renderer": args.renderer, "size": args.size, "eval_size": f"{eval_height}x{eval_width}",
                "views": views, "checkpoint": args.checkpoint,
                "overrides": args.overrides,
                "within_4mm": record["depth_metrics"]["within_4"],
                "abs_err_mm": record["depth_metrics"]["abs_err"],
                "accuracy_mm": record["metrics"]["accuracy"],
                "completeness_mm": record["metrics"]["completeness"],
                "overall_mm": overall, "gt_overall_mm": gt_overall,
                "overall_ratio": overall / gt_overall,
                "fused_points": record["fusion"]["total_points"],
                "gt_fused_points": gt["fusion"]["total_points"]}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The official PyTorch CT-MVSNet (github wscstrive/CT-MVSNet) timed on the same inputs as
``bench_model.py`` (forward) and ``bench_train.py --loss ce`` (train step), for same-window
comparisons: a machine's speed drifts within the hour and differs between CPUs, so a ratio to
the official code means something only when both ran back to back on one machine.

Needs torch (and the official code's imports: torchvision, einops, timm, opencv, matplotlib) and
a checkout of the official code, passed as ``--official-src DIR`` (or
``$CTMVS_OFFICIAL_SRC``); this project measured commit b3feb62 with torch 2.14.1.

* ``forward-V-H-W``: ``model.eval()`` under ``torch.no_grad()``, inputs of
  ``bench_common.synthetic_inputs(V, H, W)`` (the same rig, numpy rng and depth values as the
  JAX benchmarks; its layouts are the official ones: images [1,V,3,H,W], proj_matrices
  {stage1..3: [1,V,2,4,4]}, depth_values [1,192]).
* ``train-V-H-W``: ``model.train()``, one step as the official ``train.py::train_sample``:
  ``optimizer.zero_grad()``, forward, ``models.loss.ctmvsnet_loss`` (CE weight 2 per stage, stage
  weights 1,1,1) with its FM term replaced by 0 (the official FM loss hard-codes ``cuda``; the
  JAX side's ``--loss ce`` drops it too), the ``loss.item()`` NaN check, ``backward()``,
  ``Adam(lr=1e-3, betas=(0.9, 0.999), weight_decay=1e-4)``. GT: a fronto-parallel plane at
  650 mm and a mask of ones at each stage (as ``bench_train.synthetic_batch``).

Model: ``CTMVSNet(refine=False, ndepths=[48,32,8], depth_interals_ratio=<--depth-inter-r>,
share_cr=False, cr_base_chs=[8,8,8], grad_method="detach")``: the constructor call of the
official train.py / test.py with the values scripts/train.sh and scripts/test_dtu.sh pass,
``torch.manual_seed(0)`` (random init), ``torch.set_num_threads(2)``.

Each configuration runs in its own subprocess; one warm-up run, then the median of ``--repeats``
timed runs; ``peak_rss_gb`` is VmHWM during the timed runs (reset after the warm-up as
``bench_common.reset_peak_rss``). One JSON line per configuration::

    python benchmarks/bench_official.py --official-src ../CT-MVSNet
    python benchmarks/bench_official.py --official-src ../CT-MVSNet --only forward-5-512-640
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time

from bench_common import peak_memory_gb, reset_peak_rss, synthetic_inputs  # benchmarks/ on sys.path

SRC_ENV = "CTMVS_OFFICIAL_SRC"

CONFIGS = {
    "forward-3-64-96": ("forward", 3, 64, 96),      # tiny smoke-test sizes
    "train-3-64-96": ("train", 3, 64, 96),
    "forward-3-128-160": ("forward", 3, 128, 160),
    "forward-5-256-320": ("forward", 5, 256, 320),
    "forward-5-512-640": ("forward", 5, 512, 640),
    "train-3-128-160": ("train", 3, 128, 160),
    "train-5-256-320": ("train", 5, 256, 320),
}
DEFAULT_RUN = ["forward-3-128-160", "forward-5-256-320", "forward-5-512-640", "train-3-128-160"]
NUM_DEPTH = 192
SCENE_DEPTH = 650.0


def run_one(name: str, repeats: int, ratios: list[float], src: str) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(2)
    sys.path.insert(0, src)
    import models.loss as official_loss
    from models import CTMVSNet

    kind, views, height, width = CONFIGS[name]
    images, proj, depth_values = synthetic_inputs(views, height, width, NUM_DEPTH)
    imgs = torch.from_numpy(images)                                   # [1, V, 3, H, W]
    proj_t = {k: torch.from_numpy(v) for k, v in proj.items()}        # [1, V, 2, 4, 4]
    dv = torch.from_numpy(depth_values)                               # [1, 192]

    torch.manual_seed(0)
    with contextlib.redirect_stdout(sys.stderr):  # the constructor prints a banner
        model = CTMVSNet(refine=False, ndepths=[48, 32, 8], depth_interals_ratio=ratios,
                         share_cr=False, cr_base_chs=[8, 8, 8], grad_method="detach")
    num_params = sum(p.numel() for p in model.parameters())

    if kind == "forward":
        model.eval()

        def step():
            with torch.no_grad():
                out = model(imgs, proj_t, dv)
            return out["depth"]
    else:
        # FM term off (hard-codes cuda; the JAX benchmark's --loss ce drops it as well).
        official_loss.feature_metric_loss = lambda *a, **k: torch.zeros((), dtype=torch.float32)
        model.train()
        depth_gt_ms, mask_ms, depth_src = {}, {}, {}
        for stage, scale in (("stage1", 4), ("stage2", 2), ("stage3", 1)):
            h, w = height // scale, width // scale
            depth_gt_ms[stage] = torch.full((1, h, w), SCENE_DEPTH, dtype=torch.float32)
            mask_ms[stage] = torch.ones((1, h, w), dtype=torch.float32)
            depth_src[stage] = torch.full((1, views - 1, h, w), SCENE_DEPTH, dtype=torch.float32)
        # As official train.py (lr default 0.001, --wd 0.0001 in scripts/train.sh).
        optimizer = torch.optim.Adam(filter(lambda p: p.requires_grad, model.parameters()),
                                     lr=1e-3, betas=(0.9, 0.999), weight_decay=1e-4)
        losses = []

        def step():
            model.train()
            optimizer.zero_grad()
            outputs = model(imgs, proj_t, dv)
            loss, epe, ce_stages, fm_stages = official_loss.ctmvsnet_loss(
                outputs, depth_gt_ms, depth_src, mask_ms, proj_t, dlossw=[1.0, 1.0, 1.0],
                depth_values=dv)
            value = loss.item()
            if np.isnan(value):
                raise FloatingPointError("NaN loss")
            loss.backward()
            optimizer.step()
            losses.append([value] + [float(c) for c in ce_stages])
            return loss

    start = time.perf_counter()
    step()
    warmup_s = time.perf_counter() - start
    lifetime_peak = peak_memory_gb(None)
    reset = reset_peak_rss()
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        runs.append(time.perf_counter() - start)
    result = {"bench": "forward" if kind == "forward" else "train_step", "impl": "official",
              "config": name, "views": views, "height": height, "width": width,
              "median_s": float(np.median(runs)), "runs_s": runs, "warmup_s": warmup_s,
              "peak_rss_gb": peak_memory_gb(None), "process_peak_rss_gb": lifetime_peak,
              "memory_kind": "peak_rss_during_runs" if reset else "process_peak_rss",
              "threads": torch.get_num_threads(), "num_params": num_params,
              "depth_inter_r": ratios, "torch": torch.__version__}
    if kind == "train":
        result["loss"] = "ce (2*CE per stage, dlossw 1,1,1; FM off)"
        result["loss_values"] = [l[0] for l in losses]          # warm-up first
        result["ce_stages_first_step"] = losses[0][1:]
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", choices=sorted(CONFIGS), action="append")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--depth-inter-r", default="4.0,1.0,0.5",
                        help="depth_interals_ratio (scripts/train.sh & test_dtu.sh: 4.0,1.0,0.5; "
                             "the constructor's / test.py's default: 4,2,1). Shapes and cost "
                             "are the same either way.")
    parser.add_argument("--official-src", default=os.environ.get(SRC_ENV),
                        help=f"checkout of the official code (default ${SRC_ENV})")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if not args.official_src or not os.path.isfile(os.path.join(args.official_src, "models",
                                                                "__init__.py")):
        parser.error(f"--official-src {args.official_src!r}: expected a checkout of the official "
                     f"CT-MVSNet code (a folder with models/__init__.py)")
    ratios = [float(r) for r in args.depth_inter_r.split(",") if r]
    if args.worker:
        print(json.dumps(run_one(args.only[0], args.repeats, ratios, args.official_src)),
              flush=True)
        return
    for name in args.only or DEFAULT_RUN:
        cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--only", name,
               "--repeats", str(args.repeats), "--depth-inter-r", args.depth_inter_r,
               "--official-src", os.path.abspath(args.official_src)]
        result = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
        lines = [l for l in result.stdout.strip().splitlines() if l.startswith("{")]
        if result.returncode != 0 or not lines:
            print(json.dumps({"config": name, "impl": "official", "returncode": result.returncode,
                              "error": result.stderr.strip()[-2000:]}), flush=True)
        else:
            print(lines[-1], flush=True)


if __name__ == "__main__":
    main()

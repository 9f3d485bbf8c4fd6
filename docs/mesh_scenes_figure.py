"""Make ``docs/mesh_scenes.png``: scenes of the second renderer (``ctmvs_jax.data.mesh_scenes``)
through the shipped checkpoint: reference image, GT depth, estimated depth, absolute error.

    python benchmarks/eval_heldout.py --checkpoint ctmvs_jax/assets/ctmvsnet_synthetic.npz \\
        --renderer mesh --seeds 11,12,13 --views 5 --size 128x160 --out OUT
    python docs/mesh_scenes_figure.py OUT docs/mesh_scenes.png --seeds 11,12,13 --size 128x160
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from ctmvs_jax import visualize
from ctmvs_jax.data import io
from ctmvs_jax.data.pfm import read_pfm

MAX_ERROR_MM = 8.0  # the error panel's colour scale: 0 (dark) to this many mm (bright)


def scene_row(scene_dir: Path, seed: int, views: int, view: int) -> list[tuple[np.ndarray, str]]:
    scan = f"scan{seed}"
    photo = io.read_image(scene_dir / "data" / scan / "images" / f"{view:08d}.jpg")
    gt, _ = read_pfm(scene_dir / "data" / scan / "depth_gt" / f"{view:08d}.pfm")
    est, _ = read_pfm(scene_dir / f"views{views}" / scan / "depth_est" / f"{view:08d}.pfm")
    valid = gt > 0
    vmin, vmax = visualize.robust_range(gt, valid)
    error = np.where(valid, np.abs(est - gt), 0.0)
    within = 100.0 * np.mean(error[valid] <= 4.0)
    error_rgb = visualize.colorize(error, 0.0, MAX_ERROR_MM, cmap="magma", mask=valid)
    return [(np.round(photo * 255).astype(np.uint8), f"scan{seed}, view {view}"),
            (visualize.colorize(gt, vmin, vmax, mask=valid), "GT depth"),
            (visualize.colorize(est, vmin, vmax), "estimate"),
            (error_rgb, f"|error| 0-{MAX_ERROR_MM:g} mm, {within:.0f}% <= 4")]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out_dir", type=Path, help="eval_heldout.py's --out")
    parser.add_argument("figure", type=Path)
    parser.add_argument("--seeds", default="11,12,13")
    parser.add_argument("--size", default="128x160")
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--view", type=int, default=0, help="the reference view shown")
    args = parser.parse_args(argv)
    rows = [scene_row(args.out_dir / f"mesh_seed{s}_{args.size}", int(s), args.views, args.view)
            for s in args.seeds.split(",")]
    canvas = visualize.panel_grid(rows)
    args.figure.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(args.figure, optimize=True)
    print(f"wrote {args.figure} ({args.figure.stat().st_size / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

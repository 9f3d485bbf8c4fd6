#!/usr/bin/env python
"""Rendered photos -> structure from motion -> depth maps -> fused cloud, scored against the GT.

The README's two "Your own photos" commands on a rendered scene whose truth is known: its photos
alone (no cams) go through ``python -m ctmvs_jax.data.colmap`` (pycolmap) and ``eval.py``; the
recovered cameras are mapped onto the GT cameras by the similarity of their centres (Umeyama),
and the fused cloud by the same similarity onto the GT cloud. One JSON line::

    python benchmarks/photos_to_cloud.py --renderer mesh --seed 11 --out /tmp/photos

``--renderer analytic`` renders the training stream's kind of scene
(``ctmvs_jax.data.synthetic``, one light), ``mesh`` the second renderer's
(``ctmvs_jax.data.mesh_scenes``, one camera for every photo unless ``--per-view-focal``).
Distances are in per cent of the scene size (the GT cloud's bounding-box diagonal). Folders
already under ``--out`` are reused (photos, SfM, eval), so a rerun only scores.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--renderer", choices=("analytic", "mesh"), default="mesh")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--size", default="256x320", metavar="HxW", help="photo size")
    parser.add_argument("--views", type=int, default=14)
    parser.add_argument("--per-view-focal", action="store_true",
                        help="mesh scenes: each photo its own focal length (a zooming camera)")
    parser.add_argument("--checkpoint", default=str(REPO / "ctmvs_jax/assets/ctmvsnet_synthetic.npz"))
    parser.add_argument("--eval-size", default="256x320", metavar="HxW",
                        help="eval.py's resize bound (data.max_h x data.max_w)")
    parser.add_argument("--sfm-args", default="", help="extra arguments for the SfM command")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)

    import trimesh
    from scipy.spatial import cKDTree

    from ctmvs_jax.cli.common import parse_height_width
    from ctmvs_jax.data import cameras as cam
    from ctmvs_jax.data import io
    from ctmvs_jax.metrics.tnt_toolbox import estimate_similarity

    height, width = parse_height_width(args.size, "--size")
    max_h, max_w = parse_height_width(args.eval_size, "--eval-size")
    root = args.out / f"{args.renderer}_seed{args.seed}_{args.size}"
    start = time.perf_counter()
    if args.renderer == "mesh":
        from ctmvs_jax.data.mesh_scenes import make_mesh_scene

        scene = make_mesh_scene(args.seed, height, width, num_views=args.views,
                                shared_camera=not args.per_view_focal)
    else:
        from ctmvs_jax.data import synthetic

        scene = synthetic.generate_scene(args.seed, height=height, width=width,
                                         num_views=args.views, num_lights=1)
    photos = root / "photos"
    photos.mkdir(parents=True, exist_ok=True)
    for v in range(scene.num_views):
        io.write_image(photos / f"view_{v:03d}.png", scene.images[v, 0])
    rendered = time.perf_counter()
    scan = root / "scene" / "scan1"
    if not scan.is_dir():
        subprocess.run([sys.executable, "-m", "ctmvs_jax.data.colmap", "--images", str(photos),
                        "--out", str(scan), *args.sfm_args.split()], check=True, cwd=REPO)
    mapped = time.perf_counter()
    eval_dir = root / "eval"
    if not (eval_dir / "scan1.ply").is_file():
        subprocess.run([sys.executable, str(REPO / "eval.py"), "--preset", "synthetic",
                        "--data", str(root / "scene"), "--checkpoint", args.checkpoint,
                        "--out", str(eval_dir), "--no-progress", "data.dataset=general",
                        f"data.max_h={max_h}", f"data.max_w={max_w}", "fusion.thres_view=3"],
                       check=True, cwd=REPO)
    evaluated = time.perf_counter()

    names = (scan / "image_names.txt").read_text().split()
    gt_index = [int(Path(n).stem.split("_")[1]) for n in names]
    extrinsics = np.stack([io.read_cam(scan / "cams" / f"{v:08d}_cam.txt").extrinsic
                           for v in range(len(names))]).astype(np.float64)
    gt_extrinsics = scene.extrinsics[gt_index].astype(np.float64)
    centres, gt_centres = cam.camera_centers(extrinsics), cam.camera_centers(gt_extrinsics)
    similarity = estimate_similarity(centres, gt_centres)
    scale = np.cbrt(np.linalg.det(similarity[:3, :3]))

    def to_gt(points):
        return np.asarray(points, np.float64) @ similarity[:3, :3].T + similarity[:3, 3]

    size = float(np.linalg.norm(scene.points.max(0) - scene.points.min(0)))
    rotation = similarity[:3, :3] / scale
    angles = [np.degrees(np.arccos(np.clip((np.trace(e[:3, :3] @ rotation.T @ g[:3, :3].T) - 1)
                                           / 2, -1, 1))) for e, g in zip(extrinsics, gt_extrinsics)]
    cloud = np.asarray(trimesh.load(eval_dir / "scan1.ply").vertices, np.float64)
    distances = cKDTree(scene.points).query(to_gt(cloud))[0]
    print(json.dumps({
        "renderer": args.renderer, "seed": args.seed, "size": args.size,
        "per_view_focal": args.per_view_focal, "photos": scene.num_views,
        "registered": len(names), "checkpoint": args.checkpoint,
        "camera_centre_error_pct_max": round(100 * float(
            np.linalg.norm(to_gt(centres) - gt_centres, axis=1).max()) / size, 3),
        "rotation_error_deg_max": round(float(max(angles)), 3),
        "points": len(cloud), "median_distance_pct": round(100 * float(np.median(distances)) / size, 3),
        "p90_distance_pct": round(100 * float(np.percentile(distances, 90)) / size, 3),
        "scene_size_mm": round(size, 1), "render_s": round(rendered - start, 1),
        "sfm_s": round(mapped - rendered, 1), "eval_s": round(evaluated - mapped, 1)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

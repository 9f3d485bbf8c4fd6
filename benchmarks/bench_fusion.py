"""Benchmark: seconds per scene for fusion + metrics on a synthetic 49-view DTU-sized scene.

The scene is analytic (ground plane + spheres, mm units, ~600 mm from 49 cameras on a 7x7 grid
of a spherical cap like DTU's), with depth maps ray cast at 512x640 and perturbed by 0.2 %
multiplicative noise plus 3 % gross outliers; confidences are lower where the noise is. Pairs:
each view's 10 nearest cameras. It does not depend on ``ctmvs_jax.data.synthetic``.

Prints one JSON object: device, scene size, and per method the cold (first call, includes jit
compilation) and warm fusion seconds, PLY write seconds, DTU-evaluation seconds (thinning at
0.2 mm + both KD-tree directions) and the resulting accuracy / completeness. Wall seconds and
process CPU seconds (``*_cpu_s``, all threads) are given, with the load average, because
shared machines make wall times noisy.

  python benchmarks/bench_fusion.py [--views 49] [--height 512] [--width 640]
      [--methods normal,dynamic,gipuma] [--out /tmp/bench_fusion]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import trimesh  # noqa: E402,F401  (imported up front so write_ply timings exclude it)

from ctmvs_jax import fusion, metrics, ply  # noqa: E402

SPHERES = ((0.0, 0.0, 60.0, 60.0), (110.0, -50.0, 40.0, 40.0), (-90.0, 70.0, 30.0, 30.0),
           (40.0, 110.0, 25.0, 25.0))


def look_at(center, target):
    z = (target - center) / np.linalg.norm(target - center)
    down = np.array([0.0, 0.0, -1.0])
    y = down - down.dot(z) * z
    y /= np.linalg.norm(y)
    rot = np.stack([np.cross(y, z), y, z])
    ext = np.eye(4)
    ext[:3, :3], ext[:3, 3] = rot, -rot @ center
    return ext


def ray_cast(k, ext, height, width):
    rot, center = ext[:3, :3], -ext[:3, :3].T @ ext[:3, 3]
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    dirs = np.stack([x, y, np.ones_like(x)], -1) @ np.linalg.inv(k).T @ rot
    best = np.where(dirs[..., 2] < 0, -center[2] / np.minimum(dirs[..., 2], -1e-12), np.inf)
    for cx, cy, cz, r in SPHERES:
        oc = center - np.array([cx, cy, cz])
        a, b, c = (dirs * dirs).sum(-1), 2 * (dirs @ oc), oc @ oc - r * r
        disc = b * b - 4 * a * c
        t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        best = np.where((disc >= 0) & (t > 0) & (t < best), t, best)
    return np.where(np.isfinite(best), best, 0.0), center + best[..., None] * dirs


def make_scene(num_views: int, height: int, width: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(num_views)))
    az = np.deg2rad(np.linspace(-60, 60, side))
    el = np.deg2rad(np.linspace(35, 70, side))
    centers = [600 * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
               for e in el for a in az][:num_views]
    focal = 1.6 * width
    k = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])
    target = np.array([0.0, 0.0, 30.0])
    exts = np.stack([look_at(c, target) for c in centers])
    depths, images, gt = [], [], []
    for ext in exts:
        depth, pts = ray_cast(k, ext, height, width)
        depths.append(depth)
        images.append(np.stack([0.5 + 0.4 * np.sin(pts[..., 0] / 9), 0.5 + 0.4 * np.sin(pts[..., 1] / 7),
                                0.5 + 0.4 * np.cos(pts[..., 2] / 5)], -1))
        gt.append(pts[depth > 0][::4])
    depths = np.stack(depths)
    noise = rng.standard_normal(depths.shape)
    noisy = depths * (1 + 0.002 * noise)
    outlier = rng.uniform(size=depths.shape) < 0.03
    noisy[outlier] *= rng.uniform(0.8, 1.2, outlier.sum())
    conf = np.clip(1.0 - 0.25 * np.abs(noise), 0, 1)
    conf[outlier] *= 0.2
    cams = np.stack(centers)
    pairs = [(r, [int(v) for v in np.argsort(np.linalg.norm(cams - cams[r], axis=1))[1:11]])
             for r in range(num_views)]
    return dict(depths=noisy.astype(np.float32), confidences=conf.astype(np.float32),
                images=np.stack(images).astype(np.float32), intrinsics=np.repeat(k[None], num_views, 0).astype(np.float32),
                extrinsics=exts.astype(np.float32), pairs=pairs, gt=np.concatenate(gt))


def timed(fn, *args, **kwargs):
    """(result, wall seconds, process CPU seconds) of one call; CPU time is less sensitive to
    other processes on a shared machine than wall time."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, round(time.perf_counter() - wall, 2), round(time.process_time() - cpu, 2)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--views", type=int, default=49)
    parser.add_argument("--height", type=int, default=512)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--methods", default="normal,dynamic,gipuma")
    parser.add_argument("--out", default="/tmp/bench_fusion")
    args = parser.parse_args()

    t0 = time.perf_counter()
    scene = make_scene(args.views, args.height, args.width)
    report = {"device": str(jax.devices()[0]), "backend": jax.default_backend(),
              "cpu_count": os.cpu_count(), "load_average_before": os.getloadavg()[0],
              "views": args.views, "height": args.height, "width": args.width,
              "scene_seconds": round(time.perf_counter() - t0, 2), "gt_points": int(len(scene["gt"])),
              "methods": {}}
    inputs = [scene[k] for k in ("depths", "confidences", "images", "intrinsics", "extrinsics", "pairs")]
    for method in args.methods.split(","):
        entry = {}
        (result, entry["fuse_cold_s"], _) = timed(fusion.fuse, *inputs, method=method)
        (result, entry["fuse_warm_s"], entry["fuse_warm_cpu_s"]) = timed(fusion.fuse, *inputs, method=method)
        entry["points"] = int(len(result.points))
        ply_path = os.path.join(args.out, f"{method}.ply")
        (_, entry["write_ply_s"], entry["write_ply_cpu_s"]) = timed(ply.write_ply, ply_path, result.points, result.colors)
        (ev, entry["dtu_eval_s"], entry["dtu_eval_cpu_s"]) = timed(metrics.dtu_evaluate, result.points, scene["gt"], min_dist=0.2)
        entry.update(accuracy=round(ev["accuracy"], 4), completeness=round(ev["completeness"], 4),
                     overall=round(ev["overall"], 4), reduced_points=ev["n_reduced"])
        entry["scene_total_warm_s"] = round(entry["fuse_warm_s"] + entry["write_ply_s"] + entry["dtu_eval_s"], 2)
        report["methods"][method] = entry
        print(json.dumps({method: entry}), file=sys.stderr, flush=True)
    report["load_average_after"] = os.getloadavg()[0]
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()

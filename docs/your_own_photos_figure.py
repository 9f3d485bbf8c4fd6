"""Make ``docs/your_own_photos.png``: an input photo, and the fused cloud seen from that photo's
camera and from another one (coloured by depth).

    python docs/your_own_photos_figure.py SCENE_DIR CLOUD.ply docs/your_own_photos.png [--view 0]

``SCENE_DIR``: a scene made by ``python -m ctmvs_jax.data.colmap --images ... --out SCENE_DIR``;
``CLOUD.ply``: ``eval.py``'s fused cloud of it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh

from ctmvs_jax import visualize
from ctmvs_jax.data import cameras as cam
from ctmvs_jax.data import io


def splat(points: np.ndarray, values: np.ndarray, intrinsic: np.ndarray, extrinsic: np.ndarray,
          height: int, width: int, radius: int = 1, background=255) -> np.ndarray:
    """Z-buffered square splats (``2 * radius + 1`` px) of ``points [P, 3]`` with ``values
    [P, 3]`` (uint8) seen by a camera -> uint8 ``[H, W, 3]``."""
    u, v, z = cam.project(points, intrinsic, extrinsic)
    image = np.full((height, width, 3), background, np.uint8)
    depth = np.full((height, width), np.inf)
    order = np.argsort(-z)  # far first: near points overwrite
    for du in range(-radius, radius + 1):
        for dv in range(-radius, radius + 1):
            x = np.round(u[order]).astype(int) + du
            y = np.round(v[order]).astype(int) + dv
            ok = (z[order] > 0) & (x >= 0) & (x < width) & (y >= 0) & (y < height)
            x, y, zz, val = x[ok], y[ok], z[order][ok], values[order][ok]
            nearer = zz < depth[y, x]
            depth[y[nearer], x[nearer]] = zz[nearer]
            image[y[nearer], x[nearer]] = val[nearer]
    return image


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scene", type=Path)
    parser.add_argument("cloud", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--view", type=int, default=0, help="the photo shown (default 0)")
    parser.add_argument("--other", type=int, default=None, help="the second camera (default: the "
                                                                "one farthest from --view)")
    args = parser.parse_args(argv)
    mesh = trimesh.load(args.cloud)
    points = np.asarray(mesh.vertices, np.float64)
    colors = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.uint8)
    num_views = len(list((args.scene / "cams").glob("*_cam.txt")))
    cams = [io.read_cam(args.scene / "cams" / f"{v:08d}_cam.txt") for v in range(num_views)]
    centers = cam.camera_centers(np.stack([c.extrinsic for c in cams]).astype(np.float64))
    other = args.other if args.other is not None else int(
        np.argmax(np.linalg.norm(centers - centers[args.view], axis=1)))
    photo = np.round(io.read_image(args.scene / "images" / f"{args.view:08d}.jpg") * 255).astype(np.uint8)
    height, width = photo.shape[:2]
    ref = splat(points, colors, cams[args.view].intrinsic, cams[args.view].extrinsic, height, width)
    _, _, z = cam.project(points, cams[other].intrinsic, cams[other].extrinsic)
    vmin, vmax = np.percentile(z[z > 0], [2, 98])
    by_depth = visualize.colorize(z, vmin, vmax)  # uint8 [P, 3]
    side = splat(points, by_depth, cams[other].intrinsic, cams[other].extrinsic, height, width)
    panels = [(photo, f"photo (view {args.view})"), (ref, f"fused cloud, view {args.view}"),
              (side, f"fused cloud, view {other} (depth)")]
    canvas = visualize.panel_grid([panels], label_height=18)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(args.out, optimize=True)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KB, {len(points)} points)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

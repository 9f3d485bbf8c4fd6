"""Deterministic synthetic MVS scenes with exact ground truth, written in the real data sets'
on-disk layouts.

A scene is a textured table with several objects on it -- curved (ellipsoids, lying cylinders),
planar (boxes), thin (rods, cards) and at least one occluder in front of the others -- textured
with real photographs and procedural patterns (:mod:`ctmvs_jax.data.textures`), lit under
several lighting conditions, and rendered by vectorised ray casting
(:mod:`ctmvs_jax.data.render`) from a DTU-like rig (:func:`ctmvs_jax.data.cameras.dtu_like_ring`).
Units are millimetres; every surface lies 425-905 mm from the cameras (DTU's depth range).

Writers (:mod:`ctmvs_jax.data.layouts`): :func:`write_dtu_train_layout`,
:func:`write_dtu_eval_layout`, :func:`write_blendedmvs_layout`, :func:`write_tanks_layout`.

Command line::

    python -m ctmvs_jax.data.synthetic OUT --scenes K [--height 128 --width 160 --views 49
        --lights 7 --seed 0 --layout dtu_train|dtu_eval|blendedmvs|tnt|all]

``--layout all`` writes ``OUT/dtu_train``, ``OUT/dtu_eval``, ``OUT/blendedmvs`` and ``OUT/tnt``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from . import cameras as cam
from .layouts import (write_blendedmvs_layout, write_dtu_eval_layout, write_dtu_train_layout,
                      write_tanks_layout)
from .render import BOX, CYLINDER, ELLIPSOID, SUPERSAMPLE, Lights, Primitives, render_views
from .scene import DTU_DEPTH_INTERVAL, DTU_DEPTH_MIN, DTU_NUM_DEPTH, DTU_NUM_LIGHTS, Scene
from .textures import texture_atlas

# Slots per primitive kind (fixed so one compiled renderer serves every scene).
SLOTS = {ELLIPSOID: 3, BOX: 3, CYLINDER: 4}
TABLE_RADIUS = 230.0

__all__ = ["Scene", "generate_scene", "ground_truth", "generate_scenes", "make_primitives", "make_lights",
           "write_dtu_train_layout", "write_dtu_eval_layout", "write_blendedmvs_layout",
           "write_tanks_layout", "main"]


# ----------------------------------------------------------------------------------------------
# Scene composition
# ----------------------------------------------------------------------------------------------

def _object_specs(rng: np.random.Generator) -> list[dict]:
    """The table plus 4-7 objects, as ``{kind, center, rot (local-to-world), size, tile}`` dicts."""
    specs = [{"kind": CYLINDER, "center": np.array([0.0, 0.0, -6.0]), "rot": np.eye(3),
              "size": np.array([TABLE_RADIUS, TABLE_RADIUS * rng.uniform(0.9, 1.0), 6.0]),
              "tile": rng.uniform(90, 140)}]
    # Each builder returns (kind, local-to-world rotation, size, centre height, footprint radius).
    def ellipsoid():
        a, b, c = rng.uniform(28, 55), rng.uniform(25, 50), rng.uniform(22, 55)
        rot = cam.axis_rotation(2, rng.uniform(0, np.pi)) @ cam.axis_rotation(0, rng.uniform(-0.2, 0.2))
        return ELLIPSOID, rot, np.array([a, b, c]), c * 0.95, max(a, b)

    def box():
        a, b, c = rng.uniform(20, 50), rng.uniform(20, 50), rng.uniform(18, 55)
        return BOX, cam.axis_rotation(2, rng.uniform(0, np.pi)), np.array([a, b, c]), c, np.hypot(a, b)

    def card():  # thin planar object standing upright
        a, c = rng.uniform(35, 60), rng.uniform(40, 75)
        return BOX, cam.axis_rotation(2, rng.uniform(-0.6, 0.6)), np.array([a, rng.uniform(1.5, 3.0), c]), c, a

    def rod():  # thin cylinder, upright or slightly tilted
        r, h = rng.uniform(3.0, 6.0), rng.uniform(55, 95)
        rot = cam.axis_rotation(2, rng.uniform(0, 2 * np.pi)) @ cam.axis_rotation(0, rng.uniform(-0.25, 0.25))
        return CYLINDER, rot, np.array([r, r, h]), h * 0.98, 12.0

    def lying_cylinder():
        r, h = rng.uniform(18, 35), rng.uniform(35, 70)
        rot = cam.axis_rotation(2, rng.uniform(0, np.pi)) @ cam.axis_rotation(1, np.pi / 2)
        return CYLINDER, rot, np.array([r, r * rng.uniform(0.8, 1.0), h]), r, h

    def standing_cylinder():
        r, h = rng.uniform(18, 40), rng.uniform(25, 70)
        return CYLINDER, np.eye(3), np.array([r, r * rng.uniform(0.7, 1.0), h]), h, r

    builders = [ellipsoid, box, rod, lying_cylinder]  # always: curved, planar, thin, lying
    extra = [ellipsoid, box, card, standing_cylinder]
    builders += [extra[i] for i in rng.choice(len(extra), size=rng.integers(0, 4), replace=False)]
    used = {k: 0 for k in SLOTS}
    used[CYLINDER] = 1  # the table
    placed: list[tuple[np.ndarray, float]] = []
    for build in builders:
        kind, rot, size, z, footprint = build()
        if used[kind] >= SLOTS[kind]:
            continue
        # The thin rod is the occluder: in front of the others, as seen from the rig (-y side).
        for _ in range(200):
            if build is rod:
                xy = np.array([rng.uniform(-60, 60), rng.uniform(-150, -110)])
            else:
                rad, ang = 125 * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
                xy = np.array([rad * np.cos(ang), rad * np.sin(ang) * 0.8 + 15])
            if all(np.linalg.norm(xy - p) > 0.8 * (footprint + f) for p, f in placed):
                break
        placed.append((xy, footprint))
        used[kind] += 1
        specs.append({"kind": kind, "center": np.array([xy[0], xy[1], z]), "rot": rot,
                      "size": size, "tile": rng.uniform(35, 110)})
    return specs


def make_primitives(seed: int, num_textures: int) -> Primitives:
    """The seeded solids of one scene, in the renderer's fixed slots (unused slots inactive)."""
    rng = np.random.default_rng([seed, 1])
    specs = _object_specs(rng)
    rows = []
    for kind in (ELLIPSOID, BOX, CYLINDER):
        mine = [s for s in specs if s["kind"] == kind]
        for k in range(SLOTS[kind]):
            if k < len(mine):
                s = mine[k]
                rows.append(dict(kind=kind, center=s["center"], rotation=s["rot"].T, size=s["size"],
                                 active=1.0, texture=rng.integers(num_textures), tile=s["tile"],
                                 uv_offset=rng.random(2), tint=rng.uniform(0.65, 1.15, 3)))
            else:
                rows.append(dict(kind=kind, center=np.zeros(3), rotation=np.eye(3), size=np.ones(3),
                                 active=0.0, texture=0, tile=1.0, uv_offset=np.zeros(2),
                                 tint=np.ones(3)))
    f32 = np.float32
    return Primitives(
        kind=np.array([r["kind"] for r in rows], np.int32),
        center=np.array([r["center"] for r in rows], f32),
        rotation=np.array([r["rotation"] for r in rows], f32),
        size=np.array([r["size"] for r in rows], f32),
        active=np.array([r["active"] for r in rows], f32),
        texture=np.array([r["texture"] for r in rows], np.int32),
        tile=np.array([r["tile"] for r in rows], f32),
        uv_offset=np.array([r["uv_offset"] for r in rows], f32),
        tint=np.array([r["tint"] for r in rows], f32))


def make_lights(seed: int, num_lights: int = DTU_NUM_LIGHTS) -> Lights:
    """``num_lights`` lighting conditions: directional lights around the rig plus ambient.

    Condition 3 (DTU's test lighting) is the frontal, brightest one; the others circle it.
    """
    rng = np.random.default_rng([seed, 2])
    dirs, colors, ambient = [], [], []
    for k in range(num_lights):
        frontal = k == min(3, num_lights - 1)
        az = np.radians(-90.0 + (0.0 if frontal else (k - 3) * 55.0 + rng.uniform(-10, 10)))
        el = np.radians(55.0 if frontal else rng.uniform(20, 70))
        dirs.append([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        warm = rng.uniform(-0.1, 0.1)
        level = 0.8 if frontal else rng.uniform(0.4, 0.95)
        colors.append(level * np.array([1 + warm, 1.0, 1 - warm]))
        ambient.append(np.full(3, 0.3 if frontal else rng.uniform(0.1, 0.3)))
    ambient = np.array(ambient)
    return Lights(direction=np.array(dirs, np.float32), color=np.array(colors, np.float32),
                  ambient=ambient.astype(np.float32), background=(0.25 * ambient).astype(np.float32))


def _surface_points(depths, masks, intrinsics, extrinsics, colors, spacing, stride):
    """Lift every ``stride``-th valid pixel of every view; one point per ``spacing`` mm voxel."""
    pts, cols = [], []
    for d, m, k, e, c in zip(depths, masks, intrinsics, extrinsics, colors):
        world = cam.backproject(d, k, e)[::stride, ::stride]
        sel = m[::stride, ::stride]
        pts.append(world[sel])
        cols.append(c[::stride, ::stride][sel])
    pts = np.concatenate(pts)
    cols = np.concatenate(cols)
    if spacing > 0 and len(pts):
        cells = np.floor(pts / spacing).astype(np.int64)
        cells -= cells.min(axis=0)
        span = cells.max(axis=0) + 1
        keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]  # one int64 per voxel
        _, first = np.unique(keys, return_index=True)
        first.sort()
        pts, cols = pts[first], cols[first]
    return pts.astype(np.float32), cols.astype(np.uint8)


def ground_truth(depths, masks, intrinsics, extrinsics, colors, seed: int,
                 point_spacing: float = 1.0, point_stride: int = 2, score_points: int = 20000):
    """A rendered scene's GT cloud and view-selection scores, from its GT depth maps.

    ``depths [V, H, W]``, ``masks [V, H, W]`` (the pixels with GT), cameras ``[V, 3, 3]`` /
    ``[V, 4, 4]``, ``colors [V, H, W, 3]`` uint8. Returns ``(points float32 [P, 3], point
    colours uint8 [P, 3], pair scores float64 [V, V])``: every ``point_stride``-th GT pixel
    lifted, one per ``point_spacing`` mm voxel; scores from ``score_points`` of them (sampled
    with ``seed``) and their visibility in the depth maps."""
    points, point_colors = _surface_points(depths, masks, intrinsics, extrinsics, colors,
                                           point_spacing, point_stride)
    rng = np.random.default_rng([seed, 3])
    sample = points[rng.choice(len(points), size=min(score_points, len(points)), replace=False)]
    vis = cam.point_visibility(sample, np.where(masks, depths, 0), intrinsics, extrinsics)
    return points, point_colors, cam.view_selection_scores(sample, vis,
                                                           cam.camera_centers(extrinsics))


def generate_scene(seed: int, height: int = 128, width: int = 160, num_views: int = 49,
                   num_lights: int = DTU_NUM_LIGHTS, name: str | None = None,
                   point_spacing: float = 1.0, point_stride: int = 2,
                   score_points: int = 20000, supersample: int = SUPERSAMPLE) -> Scene:
    """Generate and render one scene (deterministic in ``seed``).

    The camera rig depends only on ``(num_views, height, width)``, so scenes of one size share
    their cameras (as DTU's scans do, which the DTU training layout requires).

    Args:
      seed: selects objects, placement, textures, tints and light jitter.
      height, width: image size (any; loaders resize or crop to multiples of 32).
      num_views: cameras in the rig; num_lights: lighting conditions (DTU has 7).
      name: scene name (default ``f"scan{seed}"``).
      point_spacing: voxel size (mm) thinning the GT point cloud (0 keeps every lifted pixel).
      point_stride: pixel stride when lifting depth maps to the GT cloud.
      score_points: GT points sampled for the view-selection scores.
      supersample: rays per pixel side for the images (:func:`~ctmvs_jax.data.render.render_view`).
    """
    intrinsics, extrinsics = cam.dtu_like_ring(num_views, height, width)
    atlas = texture_atlas()
    prims = make_primitives(seed, len(atlas))
    lights = make_lights(seed, num_lights)
    depths, _, images = render_views(prims, intrinsics, extrinsics, height, width, atlas, lights,
                                     supersample)
    depth_max = DTU_DEPTH_MIN + DTU_DEPTH_INTERVAL * DTU_NUM_DEPTH
    masks = (depths >= DTU_DEPTH_MIN) & (depths <= depth_max)
    ref_light = min(3, num_lights - 1)
    points, colors, scores = ground_truth(depths, masks, intrinsics, extrinsics,
                                          images[:, ref_light], seed, point_spacing, point_stride,
                                          score_points)
    return Scene(name=name or f"scan{seed}", seed=seed, images=images, depths=depths, masks=masks,
                 intrinsics=intrinsics, extrinsics=extrinsics, points=points, point_colors=colors,
                 pair_scores=scores, primitives=prims, lights=lights, atlas=atlas)


def generate_scenes(num_scenes: int, seed: int = 0, **kwargs) -> list[Scene]:
    """``num_scenes`` scenes with seeds ``seed + 1 ... seed + K`` named ``scan{seed + k}``."""
    return [generate_scene(seed + k, **kwargs) for k in range(1, num_scenes + 1)]


LAYOUTS = {"dtu_train": write_dtu_train_layout, "dtu_eval": write_dtu_eval_layout,
           "blendedmvs": write_blendedmvs_layout, "tnt": write_tanks_layout}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m ctmvs_jax.data.synthetic",
        description="Write a synthetic MVS data set in the DTU / BlendedMVS / T&T layouts.")
    parser.add_argument("out", type=Path, help="output folder")
    parser.add_argument("--scenes", type=int, default=2, help="number of scenes (default 2)")
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--views", type=int, default=49)
    parser.add_argument("--lights", type=int, default=DTU_NUM_LIGHTS)
    parser.add_argument("--seed", type=int, default=0, help="scene k gets seed SEED + k")
    parser.add_argument("--layout", default="all", choices=[*LAYOUTS, "all"])
    args = parser.parse_args(argv)
    start = time.perf_counter()
    scenes = generate_scenes(args.scenes, args.seed, height=args.height, width=args.width,
                             num_views=args.views, num_lights=args.lights)
    generated = time.perf_counter() - start
    names = list(LAYOUTS) if args.layout == "all" else [args.layout]
    for name in names:
        LAYOUTS[name](args.out / name if args.layout == "all" else args.out, scenes)
    print(json.dumps({"out": str(args.out), "scenes": [s.name for s in scenes], "layouts": names,
                      "generate_s": round(generated, 3),
                      "total_s": round(time.perf_counter() - start, 3)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

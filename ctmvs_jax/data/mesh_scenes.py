"""Scenes of the second renderer (:mod:`ctmvs_jax.data.mesh_render`): meshes, not the training
stream's solids, for testing what a trained network learned.

Everything differs from the training scenes of :mod:`ctmvs_jax.data.synthetic` except the units
and the DTU depth range: the geometry is triangle meshes (displaced spheres, lathe-turned vases,
tori, capsules, cones, boxes and cylinders with sharp or smooth edges, on a floor disc, sometimes
in front of a wall), the textures are other photographs and other procedural patterns (pink
noise, Worley cells, drawn clutter, wood grain) applied by triplanar projection, the light casts
shadows and highlights, the camera rig is jittered (distance, aim, roll, focal length, principal
point) and every pixel averages ``4 x 4`` samples. A network that does multi-view stereo should
do about as well on these as on its own renderer's held-out scenes; one that learned the
renderer will not.

    scene = make_mesh_scene(seed=3, height=128, width=160, num_views=7)
    write_dtu_eval_layout("data/mesh", [scene], depth_gt=True)  # then eval.py --data data/mesh

or ``python -m ctmvs_jax.data.mesh_scenes data/mesh --scenes 3`` (:func:`main`).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
import trimesh

from . import cameras as cam
from .mesh_render import Lighting, Mesh, ShadowMap, render_mesh_view
from .scene import DTU_DEPTH_INTERVAL, DTU_DEPTH_MIN, DTU_NUM_DEPTH, Scene
from .synthetic import ground_truth
from .textures import square_resize

TEXTURE_SIZE = 256
# scikit-image sample images the training atlas (textures.py) does not use.
PHOTOS = ("coins", "page", "clock", "text", "retina", "colorwheel", "cell", "microaneurysms")
SUPERSAMPLE = 4  # samples per pixel side (the training renderer: 3, centred)
CREASE_DEGREES = 35.0  # edges sharper than this are shaded flat (boxes, caps), others smooth

__all__ = ["make_mesh_scene", "mesh_textures", "scene_mesh", "main", "PHOTOS"]


def _pink_noise(rng) -> np.ndarray:
    freq = np.fft.fftfreq(TEXTURE_SIZE)
    radius = np.sqrt(freq[:, None] ** 2 + freq[None] ** 2)
    spectrum = (rng.normal(size=radius.shape) + 1j * rng.normal(size=radius.shape))
    spectrum /= np.maximum(radius, 1.0 / TEXTURE_SIZE) ** 1.6
    field = np.real(np.fft.ifft2(spectrum))
    return (field - field.min()) / (np.ptp(field) + 1e-12)


def _worley(rng, cells: int = 40) -> np.ndarray:
    seeds = rng.random((cells, 2)) * TEXTURE_SIZE
    y, x = np.mgrid[:TEXTURE_SIZE, :TEXTURE_SIZE]
    best = np.full(x.shape, np.inf)
    for dy in (-TEXTURE_SIZE, 0, TEXTURE_SIZE):  # wrap, so the texture tiles
        for dx in (-TEXTURE_SIZE, 0, TEXTURE_SIZE):
            for sx, sy in seeds:
                best = np.minimum(best, np.hypot(x - sx - dx, y - sy - dy))
    return best / best.max()


def _clutter(rng) -> np.ndarray:
    canvas = np.empty((TEXTURE_SIZE, TEXTURE_SIZE, 3), np.uint8)
    canvas[:] = rng.integers(70, 200, 3)
    for _ in range(60):
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        kind = rng.integers(3)
        p = tuple(int(c) for c in rng.integers(0, TEXTURE_SIZE, 2))
        if kind == 0:
            cv2.circle(canvas, p, int(rng.integers(3, 25)), color, -1, cv2.LINE_AA)
        elif kind == 1:
            q = tuple(int(c) for c in rng.integers(0, TEXTURE_SIZE, 2))
            cv2.line(canvas, p, q, color, int(rng.integers(1, 5)), cv2.LINE_AA)
        else:
            cv2.putText(canvas, "".join(rng.choice(list("ABCDEFGHKMNPRSTXYZ0123456789"), 3)), p,
                        cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.4, 1.2)), color, 2,
                        cv2.LINE_AA)
    return canvas.astype(np.float32) / 255.0


def _wood(rng) -> np.ndarray:
    y, x = np.mgrid[:TEXTURE_SIZE, :TEXTURE_SIZE] / TEXTURE_SIZE
    warp = _pink_noise(rng)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (12 * x + 3.0 * warp))
    light, dark = np.array([0.75, 0.55, 0.35]), np.array([0.45, 0.28, 0.15])
    return dark + (light - dark) * rings[..., None]


@functools.lru_cache(maxsize=1)
def mesh_textures() -> np.ndarray:
    """float32 ``[T, S, S, 3]`` *linear* RGB: :data:`PHOTOS` and 8 procedural patterns."""
    import skimage.data as skdata

    out = []
    for name in PHOTOS:
        image = np.asarray(getattr(skdata, name)())
        image = image[..., :3] if image.ndim == 3 else np.repeat(image[..., None], 3, axis=2)
        out.append(square_resize(image, TEXTURE_SIZE).astype(np.float32) / 255.0)
    rng = np.random.default_rng(20261225)
    for k in range(2):
        out.append(np.repeat(_pink_noise(rng)[..., None], 3, 2) * rng.uniform(0.5, 1.0, 3))
        out.append(np.repeat(_worley(rng)[..., None], 3, 2) * rng.uniform(0.5, 1.0, 3))
        out.append(_clutter(rng))
        out.append(_wood(rng))
    return np.stack([np.clip(t, 0, 1) ** 2.2 for t in out]).astype(np.float32)


def _rotation(yaw: float, tilt: float = 0.0) -> np.ndarray:
    """Tilted about x, then turned about z (yaw)."""
    return cam.axis_rotation(2, yaw) @ cam.axis_rotation(0, tilt)


def _homogeneous(rotation: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation
    return out


def _object(rng):
    """One random object as a trimesh mesh in its local frame (z up), lying flat if it falls."""
    kind = rng.choice(["blob", "vase", "torus", "capsule", "cone", "box", "cylinder", "blob"])
    size = rng.uniform(28, 70)
    tilt = 0.0
    if kind == "blob":
        mesh = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
        n = mesh.vertices
        bump = sum(rng.uniform(0.05, 0.2) * np.sin(n @ rng.normal(size=3) * rng.uniform(1, 4)
                                                   + rng.uniform(0, 6.3)) for _ in range(4))
        mesh.vertices = n * (1 + bump)[:, None] * size * rng.uniform(0.7, 1.3, 3)
    elif kind == "vase":
        heights = np.linspace(0, rng.uniform(1.5, 3.5), 24) * size
        radii = size * (0.5 + 0.35 * np.sin(np.linspace(0, rng.uniform(2, 6), 24)
                                             + rng.uniform(0, 6.3))) * rng.uniform(0.6, 1.1)
        profile = np.column_stack([np.r_[0, radii, 0], np.r_[0, heights, heights[-1]]])
        mesh = trimesh.creation.revolve(profile, sections=48)
    elif kind == "torus":
        mesh = trimesh.creation.torus(major_radius=size, minor_radius=size * rng.uniform(0.2, 0.45))
        tilt = rng.choice([0.0, np.pi / 2])
    elif kind == "capsule":
        mesh = trimesh.creation.capsule(height=size * rng.uniform(1, 3), radius=size * 0.45)
        tilt = rng.choice([0.0, np.pi / 2])
    elif kind == "cone":
        mesh = trimesh.creation.cone(radius=size, height=size * rng.uniform(1, 2.5), sections=48)
    elif kind == "box":
        mesh = trimesh.creation.box(extents=size * rng.uniform(0.8, 2.2, 3))
    else:
        mesh = trimesh.creation.cylinder(radius=size * rng.uniform(0.4, 0.9),
                                         height=size * rng.uniform(0.5, 3), sections=48)
        tilt = rng.choice([0.0, np.pi / 2])
    mesh.apply_transform(_homogeneous(_rotation(rng.uniform(0, 2 * np.pi), tilt)))
    return mesh


def _grid(half_x: float, half_y: float, cells: int = 24):
    """A flat ``[-half_x, half_x] x [-half_y, half_y]`` grid at z = 0 (small triangles keep the
    rasteriser's bounding boxes tight)."""
    xs, ys = np.linspace(-half_x, half_x, cells + 1), np.linspace(-half_y, half_y, cells + 1)
    gx, gy = np.meshgrid(xs, ys)
    vertices = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    i = np.arange(cells)[:, None] * (cells + 1) + np.arange(cells)[None]
    a, b, c, d = i.ravel(), i.ravel() + 1, i.ravel() + cells + 1, i.ravel() + cells + 2
    faces = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    return trimesh.Trimesh(vertices, faces, process=False)


def scene_mesh(seed: int, num_textures: int) -> Mesh:
    """The seeded geometry and materials of one scene, as one :class:`Mesh` (world, mm)."""
    rng = np.random.default_rng([seed, 101])
    parts, frames = [], []  # (mesh, planar, texture frame)
    floor = _grid(1.0, 1.0)
    radius = rng.uniform(200, 240)
    floor.vertices[:, :2] *= radius  # a square floor of the rig's reach, turned
    floor.apply_transform(_homogeneous(_rotation(rng.uniform(0, np.pi / 2))))
    parts.append((floor, True))
    if rng.random() < 0.4:  # a wall behind the objects, facing the rig (-y)
        wall = _grid(220.0, 120.0)
        wall.vertices = wall.vertices[:, [0, 2, 1]] + np.array([0.0, rng.uniform(150, 200), 120.0])
        parts.append((wall, False))
    placed: list[tuple[np.ndarray, float]] = []
    for _ in range(rng.integers(3, 7)):
        mesh = _object(rng)
        footprint = float(np.linalg.norm(mesh.extents[:2])) / 2
        for _ in range(100):
            r, a = 130 * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
            xy = np.array([r * np.cos(a), r * np.sin(a) * 0.8 + 10])
            if all(np.linalg.norm(xy - p) > 0.85 * (footprint + f) for p, f in placed):
                break
        placed.append((xy, footprint))
        mesh.apply_translation([xy[0] - mesh.centroid[0], xy[1] - mesh.centroid[1],
                                -mesh.bounds[0, 2] - 1.0])  # resting on the floor
        parts.append((mesh, False))
    vertices, faces, normals, material = [], [], [], []
    offset = 0
    for m, (part, planar) in enumerate(parts):
        shaded = trimesh.graph.smooth_shade(part, angle=np.radians(CREASE_DEGREES))
        vertices.append(shaded.vertices)
        faces.append(shaded.faces + offset)
        normals.append(shaded.vertex_normals[shaded.faces])
        material.append(np.full(len(shaded.faces), m))
        offset += len(shaded.vertices)
        tile = rng.uniform(60, 200) if planar else rng.uniform(40, 140)
        frame = np.eye(4)
        frame[:3, :3] = _rotation(rng.uniform(0, 2 * np.pi), rng.uniform(0, 0.5)) / tile
        frame[:3, 3] = rng.random(3)
        frames.append((frame, planar))
    num = len(parts)
    glossy = rng.random(num) < 0.6
    return Mesh(vertices=np.concatenate(vertices), faces=np.concatenate(faces).astype(np.int64),
                corner_normals=np.concatenate(normals), material=np.concatenate(material),
                texture=rng.integers(num_textures, size=num),
                tint=rng.uniform(0.6, 1.2, (num, 3)),
                to_texture=np.stack([f for f, _ in frames]),
                planar=np.array([p for _, p in frames]),
                specular=np.where(glossy, rng.uniform(0.1, 0.6, num), 0.0),
                shininess=rng.uniform(10, 120, num))


def _rig(rng, num_views: int, height: int, width: int, shared: np.ndarray | None):
    """Two rows of jittered cameras on the -y side, each aimed near the objects, rolled a little;
    focal length and principal point drawn per view, or ``shared`` by all."""
    rows = [num_views - num_views // 2, num_views // 2]
    elevations = (rng.uniform(15, 28), rng.uniform(32, 50))
    step = rng.uniform(8, 14)
    intrinsics, extrinsics = [], []
    for row, (count, elev) in enumerate(zip(rows, elevations)):
        azimuths = -90 + rng.uniform(-15, 15) + (np.arange(count) - (count - 1) / 2) * step
        for az in (azimuths if row == 0 else azimuths[::-1]):
            e, a = np.radians(elev + rng.uniform(-3, 3)), np.radians(az)
            distance = rng.uniform(540, 660)
            target = np.array([0.0, 10.0, 40.0]) + rng.uniform(-15, 15, 3)
            eye = target + distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a),
                                                np.sin(e)])
            ext = cam.look_at(eye, target)
            roll = np.radians(rng.uniform(-4, 4))
            extrinsics.append(_homogeneous(cam.axis_rotation(2, roll)) @ ext)
            own = _intrinsic(rng, height, width)  # drawn either way: the same poses in both modes
            intrinsics.append(own if shared is None else shared)
    return np.asarray(intrinsics, np.float32), np.asarray(extrinsics, np.float32)


def _intrinsic(rng, height: int, width: int) -> np.ndarray:
    focal = rng.uniform(0.85, 1.2) * 1446.0 / 640.0 * width  # about DTU's field of view
    return np.array([[focal, 0, width / 2 + rng.uniform(-0.03, 0.03) * width],
                     [0, focal, height / 2 + rng.uniform(-0.03, 0.03) * height], [0, 0, 1]])


def _lighting(rng) -> Lighting:
    def direction(az, el):
        az, el = np.radians(az), np.radians(el)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])

    key_az = rng.uniform(-160, -20)
    warmth = rng.uniform(-0.15, 0.15)
    return Lighting(key_direction=direction(key_az, rng.uniform(35, 75)),
                    key_color=rng.uniform(0.7, 1.0) * np.array([1 + warmth, 1.0, 1 - warmth]),
                    fill_direction=direction(key_az + 180 + rng.uniform(-40, 40), rng.uniform(10, 40)),
                    fill_color=np.full(3, rng.uniform(0.08, 0.3)),
                    sky=np.full(3, rng.uniform(0.12, 0.3)), ground=np.full(3, rng.uniform(0.03, 0.1)),
                    background=np.full(3, rng.uniform(0.01, 0.08)))


def make_mesh_scene(seed: int, height: int = 128, width: int = 160, num_views: int = 7,
                    name: str | None = None, supersample: int = SUPERSAMPLE,
                    shared_camera: bool = False) -> Scene:
    """Render one mesh scene (deterministic in ``seed``) as a :class:`Scene` with one lighting
    condition, ready for the layout writers (``write_dtu_eval_layout`` etc.).

    ``shared_camera``: one focal length and principal point for every view, as photos of one
    camera (structure from motion estimates one); by default each view draws its own (focal
    0.85-1.2x DTU's, principal point within 3 % of the centre), which the cams carry."""
    if num_views < 2:
        raise ValueError(f"make_mesh_scene: expected num_views >= 2, got {num_views}")
    textures = mesh_textures()
    mesh = scene_mesh(seed, len(textures))
    rng = np.random.default_rng([seed, 102])
    shared = (_intrinsic(np.random.default_rng([seed, 103]), height, width) if shared_camera
              else None)
    intrinsics, extrinsics = _rig(rng, num_views, height, width, shared)
    lighting = _lighting(rng)
    shadows = ShadowMap(mesh, lighting.key_direction)
    depths, images = [], []
    for k, e in zip(intrinsics, extrinsics):
        depth, radiance = render_mesh_view(mesh, textures, lighting, k, e, height, width,
                                           supersample, shadows)
        exposed = np.clip(radiance * rng.uniform(0.85, 1.15), 0, 1) ** (1 / 2.2)
        noisy = exposed + rng.normal(0, 1.5 / 255, exposed.shape)
        depths.append(depth)
        images.append(np.clip(np.round(noisy * 255), 0, 255).astype(np.uint8)[None])
    depths, images = np.stack(depths), np.stack(images)
    depth_max = DTU_DEPTH_MIN + DTU_DEPTH_INTERVAL * DTU_NUM_DEPTH
    masks = (depths >= DTU_DEPTH_MIN) & (depths <= depth_max)
    points, colors, scores = ground_truth(depths, masks, intrinsics, extrinsics, images[:, 0], seed)
    return Scene(name=name or f"scan{seed}", seed=seed, images=images, depths=depths, masks=masks,
                 intrinsics=intrinsics, extrinsics=extrinsics, points=points, point_colors=colors,
                 pair_scores=scores)


def main(argv: list[str] | None = None) -> int:
    """``python -m ctmvs_jax.data.mesh_scenes OUT``: mesh scenes in the DTU-eval layout, with
    their GT clouds and GT depth maps, for ``eval.py --preset synthetic --data OUT``."""
    import argparse
    import json
    import time
    from pathlib import Path

    from .layouts import write_dtu_eval_layout

    parser = argparse.ArgumentParser(prog="python -m ctmvs_jax.data.mesh_scenes",
                                     description=main.__doc__.split("\n")[0].split(": ", 1)[1])
    parser.add_argument("out", type=Path, help="output folder (the data root for eval.py)")
    parser.add_argument("--scenes", type=int, default=2, help="number of scenes (default 2)")
    parser.add_argument("--seed", type=int, default=100, help="scene k gets seed SEED + k")
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--views", type=int, default=7)
    parser.add_argument("--shared-camera", action="store_true",
                        help="one focal length and principal point for every view")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    scenes = [make_mesh_scene(args.seed + k, args.height, args.width, args.views,
                              shared_camera=args.shared_camera)
              for k in range(1, args.scenes + 1)]
    write_dtu_eval_layout(args.out, scenes, depth_gt=True)
    print(json.dumps({"out": str(args.out), "scenes": [s.name for s in scenes],
                      "seconds": round(time.perf_counter() - start, 2)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

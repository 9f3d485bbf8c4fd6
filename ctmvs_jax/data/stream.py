"""Training samples that do not run out: a fresh synthetic scene and camera rig per seed,
rendered on the fly in the input pipeline's workers.

:class:`SyntheticStream` is a map-style dataset (``len`` / ``getitem``, so
:class:`~ctmvs_jax.data.Pipeline` shuffles, shards and resumes it like any other): sample ``i``
of split ``s`` is the scene of seed ``stream_seed(s, i)``, deterministic in that seed alone
(any worker, any process, any order gives the same arrays). Training and validation seeds
never overlap (validation draws from a separate range), so validation is on scenes no training
step has seen.

What varies per seed (so that the network has to match, not memorise a layout):

- geometry: a ground slab (table or floor) with 3-9 objects of random kind, size and pose
  (ellipsoids, boxes, cards, rods, cylinders, standing or lying), sometimes a backdrop wall;
- textures: photographs and procedural patterns of :mod:`ctmvs_jax.data.textures` at random
  scale, offset and tint per object;
- light: one directional light of random direction, colour and strength, random ambient;
- exposure: a per-view gain and gamma (the views of a sample do not share a camera response);
- the rig: distance, target, elevation and azimuth of the reference camera, the baselines and
  rolls of the sources, the focal length (in pixels: the pixel scale of 128x160 to 320x400 DTU
  images) and the principal point (a random crop of a larger image);
- the depth sweep: DTU's fixed one (425 mm + 2.65 mm x 192) or one fitted around the reference
  view's depths with random margins.

Units are millimetres, as DTU's. Sample dicts have the layout of the DTU training loader
(:mod:`ctmvs_jax.data.samples`).
"""

from __future__ import annotations

import numpy as np

from . import cameras as cam
from .render import BOX, CYLINDER, ELLIPSOID, SUPERSAMPLE, Lights, Primitives, render_views
from .samples import STAGES, depth_hypotheses, nearest_pyramid, stack_pyramids, stage_proj_matrices
from .scene import DTU_DEPTH_INTERVAL, DTU_DEPTH_MIN
from .textures import texture_atlas

__all__ = ["SyntheticStream", "stream_seed", "random_primitives", "random_rig",
           "VAL_SEED_BASE", "MAX_BASE_SEED"]

# Validation seeds start here; training seeds are ``base + index`` below it.
VAL_SEED_BASE = 1 << 30
SEED_STRIDE = 10_000_019  # training seeds of base_seed b: b * SEED_STRIDE + index
MAX_BASE_SEED = 100  # the last base's seeds stay below VAL_SEED_BASE for its first 70 M indices
SLOTS = {ELLIPSOID: 4, BOX: 5, CYLINDER: 5}  # fixed, so one compiled renderer serves every scene
DTU_SWEEP = (DTU_DEPTH_MIN, DTU_DEPTH_INTERVAL * 1.06)  # DTU's sweep, interval x1.06 (mm)
MIN_VALID_FRACTION = 0.35


def stream_seed(split: str, index: int, base_seed: int = 0) -> int:
    """The scene seed of sample ``index`` of ``split`` ("train" or "val"); ``base_seed`` shifts
    the training seeds only, so every run validates on the same held-out scenes."""
    if split == "val":
        return VAL_SEED_BASE + index
    return int(base_seed * SEED_STRIDE + index) % (1 << 62)


def random_primitives(rng: np.random.Generator, num_textures: int) -> Primitives:
    """A random scene: ground slab, 3-9 objects, sometimes a backdrop wall (world z up, mm)."""
    rows: list[dict] = []

    def add(kind, center, rot, size, tile=None):
        rows.append(dict(kind=kind, center=np.asarray(center, float), rotation=rot.T,
                         size=np.asarray(size, float), texture=rng.integers(num_textures),
                         tile=tile or rng.uniform(25, 140), uv_offset=rng.random(2),
                         tint=rng.uniform(0.6, 1.2, 3)))

    ground = rng.uniform(170, 320)
    if rng.random() < 0.5:  # round table
        add(CYLINDER, (0, 0, -6), np.eye(3), (ground, ground * rng.uniform(0.8, 1.0), 6))
    else:  # rectangular slab / floor
        add(BOX, (0, 0, -6), cam.axis_rotation(2, rng.uniform(0, np.pi)), (ground, ground, 6))
    if rng.random() < 0.4:  # backdrop wall behind the objects (seen from the -y side)
        add(BOX, (rng.uniform(-60, 60), rng.uniform(120, 220), rng.uniform(60, 160)),
            cam.axis_rotation(2, rng.uniform(-0.5, 0.5)), (rng.uniform(150, 300), 5, rng.uniform(70, 170)))
    placed: list[tuple[np.ndarray, float]] = []
    for _ in range(rng.integers(3, 10)):
        kind = rng.choice([ELLIPSOID, BOX, CYLINDER, BOX, CYLINDER])
        scale = rng.uniform(0.6, 1.6)
        yaw = cam.axis_rotation(2, rng.uniform(0, 2 * np.pi))
        if kind == ELLIPSOID:
            size = scale * rng.uniform(15, 55, 3)
            rot, z, foot = yaw @ cam.axis_rotation(0, rng.uniform(-0.4, 0.4)), size[2] * 0.9, max(size[:2])
        elif kind == BOX:
            size = scale * rng.uniform(10, 50, 3)
            if rng.random() < 0.3:  # a thin card
                size[1] = rng.uniform(1.5, 4.0)
            rot, z, foot = yaw, size[2], np.hypot(size[0], size[1])
        else:
            r = scale * rng.uniform(4, 35)
            h = scale * rng.uniform(20, 70)
            size = np.array([r, r * rng.uniform(0.7, 1.0), h])
            if rng.random() < 0.35:  # lying
                rot, z, foot = yaw @ cam.axis_rotation(1, np.pi / 2), r, h
            else:
                rot, z, foot = yaw @ cam.axis_rotation(0, rng.uniform(-0.3, 0.3)), h * 0.98, r
        for _ in range(50):
            rad, ang = 0.75 * ground * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
            xy = np.array([rad * np.cos(ang), rad * np.sin(ang)])
            if all(np.linalg.norm(xy - p) > 0.7 * (foot + f) for p, f in placed):
                break
        placed.append((xy, foot))
        add(kind, (xy[0], xy[1], z + rng.uniform(-3, 3)), rot, size)
    return _to_slots(rows)


def _to_slots(rows: list[dict]) -> Primitives:
    out = []
    for kind in (ELLIPSOID, BOX, CYLINDER):
        mine = [dict(r, active=1.0) for r in rows if r["kind"] == kind][:SLOTS[kind]]
        mine += [dict(kind=kind, center=np.zeros(3), rotation=np.eye(3), size=np.ones(3),
                      active=0.0, texture=0, tile=1.0, uv_offset=np.zeros(2), tint=np.ones(3))
                 ] * (SLOTS[kind] - len(mine))
        out += mine
    f32 = np.float32
    return Primitives(**{k: np.array([r[k] for r in out], np.int32 if k in ("kind", "texture") else f32)
                         for k in ("kind", "center", "rotation", "size", "active", "texture",
                                   "tile", "uv_offset", "tint")})


def random_lights(rng: np.random.Generator) -> Lights:
    """One lighting condition: a directional light from the camera side plus ambient."""
    az, el = np.radians(rng.uniform(-170, -10)), np.radians(rng.uniform(15, 80))
    direction = np.array([[np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]])
    color = rng.uniform(0.45, 1.0) * (1 + rng.uniform(-0.12, 0.12, 3))
    ambient = np.full(3, rng.uniform(0.08, 0.4))
    return Lights(direction=direction.astype(np.float32), color=color[None].astype(np.float32),
                  ambient=ambient[None].astype(np.float32),
                  background=(rng.uniform(0.05, 0.4) * np.ones((1, 3))).astype(np.float32))


def random_rig(rng: np.random.Generator, num_views: int, height: int, width: int):
    """Reference + sources: ``(intrinsics [V, 3, 3], extrinsics [V, 4, 4])`` float32.

    The reference looks at a random point of the scene from 480-820 mm, 15-65 degrees above
    the ground, from the -y half; each source is 4-22 degrees away from it on the sphere around
    the target (DTU's neighbours are ~10-25 degrees apart), with its own distance and roll.
    The focal length is 2.26 x a virtual width of 128-400 px (DTU's 1446 px at 640), the
    principal point off-centre by up to 15 % (a random crop of a larger image).
    """
    target = np.array([rng.uniform(-90, 90), rng.uniform(-90, 90), rng.uniform(0, 60)])
    distance = rng.uniform(480, 820)
    az0, el0 = rng.uniform(-150, -30), rng.uniform(15, 65)
    focal = 2.26 * np.exp(rng.uniform(np.log(128), np.log(400)))
    intrinsics, extrinsics = [], []
    for v in range(num_views):
        if v == 0:
            az, el, dist = az0, el0, distance
        else:
            baseline, direction = rng.uniform(4, 22), rng.uniform(0, 2 * np.pi)
            az = az0 + baseline * np.cos(direction) / max(np.cos(np.radians(el0)), 0.3)
            el = np.clip(el0 + baseline * np.sin(direction), 5, 80)
            dist = distance * rng.uniform(0.9, 1.1)
        a, e = np.radians(az), np.radians(el)
        eye = target + dist * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        ext = cam.look_at(eye, target + rng.normal(0, 8, 3))
        roll = cam.axis_rotation(2, np.radians(rng.uniform(-6, 6)))
        ext[:3, :4] = roll @ ext[:3, :4]
        k = np.array([[focal, 0, width / 2 + rng.uniform(-0.15, 0.15) * width],
                      [0, focal, height / 2 + rng.uniform(-0.15, 0.15) * height], [0, 0, 1]])
        intrinsics.append(k)
        extrinsics.append(ext)
    return np.array(intrinsics, np.float32), np.array(extrinsics, np.float32)


def _exposure(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    gain, gamma = rng.uniform(0.8, 1.2), rng.uniform(0.85, 1.15)
    noise = rng.normal(0, rng.uniform(0, 2.0), image.shape)
    out = 255.0 * np.clip(image / 255.0 * gain, 0, 1) ** gamma + noise
    return np.clip(out, 0, 255).astype(np.float32) / 255.0


class SyntheticStream:
    """On-the-fly synthetic training data (see the module docstring).

    Args:
      num_views: views per sample; height, width: image size (multiples of 32).
      split: "train" or "val" (held-out seeds); length: samples per epoch.
      base_seed: shifts the training seeds (different runs see different scenes); the
        validation scenes are the same for every base.
      num_depth: planes of the sweep; dtu_sweep_fraction: share of samples with DTU's sweep.
      supersample: rays per pixel side of the images (:data:`~ctmvs_jax.data.render.SUPERSAMPLE`).
    """

    def __init__(self, num_views: int, height: int, width: int, split: str = "train",
                 length: int = 100_000, base_seed: int = 0, num_depth: int = 192,
                 dtu_sweep_fraction: float = 0.5, supersample: int = SUPERSAMPLE):
        if split not in ("train", "val"):
            raise ValueError(f"SyntheticStream: split must be 'train' or 'val', got {split!r}")
        if height % 32 or width % 32 or height <= 0 or width <= 0:
            raise ValueError(f"SyntheticStream: height and width must be positive multiples of "
                             f"32, got {height}x{width}")
        if not 0 <= base_seed < MAX_BASE_SEED:
            raise ValueError(f"SyntheticStream: base_seed (data.stream_seed) must be in [0, "
                             f"{MAX_BASE_SEED}): larger shifts reach the validation seeds; got "
                             f"{base_seed}")
        if num_views < 2 or length < 1 or num_depth < 1:
            raise ValueError(f"SyntheticStream: expected num_views >= 2, length >= 1 and "
                             f"num_depth >= 1, got {num_views}, {length}, {num_depth}")
        self.num_views, self.height, self.width = num_views, height, width
        self.split, self.length, self.base_seed = split, length, base_seed
        self.num_depth, self.dtu_sweep_fraction = num_depth, dtu_sweep_fraction
        self.supersample = supersample

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.length:
            raise IndexError(f"SyntheticStream: index {index} outside [0, {self.length})")
        return self.sample(stream_seed(self.split, index, self.base_seed))

    def epoch_item(self, epoch: int, index: int) -> dict:
        """Sample ``index`` of ``epoch`` (what :class:`~ctmvs_jax.data.Pipeline` asks for):
        training epochs visit fresh seeds (``epoch * len + index``); validation is the same
        held-out scenes every epoch."""
        if not 0 <= index < self.length:
            raise IndexError(f"SyntheticStream: index {index} outside [0, {self.length})")
        if self.split == "train":
            index = epoch * self.length + index
        return self.sample(stream_seed(self.split, index, self.base_seed))

    def sample(self, seed: int) -> dict:
        """The sample of scene ``seed`` (deterministic in ``seed``)."""
        rng = np.random.default_rng([seed, 7])
        atlas = texture_atlas()
        prims = random_primitives(rng, len(atlas))
        lights = random_lights(rng)
        h, w = self.height, self.width
        for _ in range(20):  # re-aim until the reference sees enough surface
            intr, extr = random_rig(rng, self.num_views, h, w)
            ref_depth, _, _ = render_views(prims, intr[:1], extr[:1], h, w)
            if np.mean(ref_depth[0] > 0) >= MIN_VALID_FRACTION:
                break
        depths, _, images = render_views(prims, intr, extr, h, w, atlas, lights, self.supersample)
        depth_min, interval = self._sweep(rng, depths[0])
        depth_max = depth_min + interval * self.num_depth
        masks = ((depths >= depth_min) & (depths <= depth_max)).astype(np.float32)
        images = np.stack([_exposure(rng, im[0]) for im in images])
        depth_pyr = [nearest_pyramid(d.astype(np.float32)) for d in depths]
        mask_pyr = [nearest_pyramid(m) for m in masks]
        intr_quarter = intr.copy()
        intr_quarter[:, :2] /= 4.0
        return dict(
            images=np.ascontiguousarray(images.transpose(0, 3, 1, 2)),
            proj_matrices=stage_proj_matrices(extr, intr_quarter),
            depth_values=depth_hypotheses(depth_min, interval, self.num_depth),
            depth={s: depth_pyr[0][s] for s in STAGES},
            mask={s: mask_pyr[0][s] for s in STAGES},
            src_depths=stack_pyramids(depth_pyr[1:], h, w),
            src_masks=stack_pyramids(mask_pyr[1:], h, w))

    def _sweep(self, rng: np.random.Generator, ref_depth: np.ndarray) -> tuple[float, float]:
        if rng.random() < self.dtu_sweep_fraction:
            return DTU_SWEEP
        valid = ref_depth[ref_depth > 0]
        if valid.size == 0:
            return DTU_SWEEP
        lo, hi = np.percentile(valid, 1), np.percentile(valid, 99)
        span = max(hi - lo, 50.0)
        lo -= span * rng.uniform(0.05, 0.6)
        hi += span * rng.uniform(0.05, 0.6)
        lo = max(lo, 50.0)
        return float(lo), float((hi - lo) / self.num_depth)

"""Tests of ctmvs_jax.fusion on a small analytic scene (planes + spheres, mm units).

The scene: a ground plane z = 0 with three spheres resting on it, seen by 7 cameras on a 150
degree arc (radius 260 mm, 430 mm up, ~500 mm from the objects), 64x80 depth maps ray cast
exactly in NumPy. Scene scale ~400 mm, pixel footprint ~5 mm.
"""

from __future__ import annotations

import json
import os

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from ctmvs_jax import fusion
from ctmvs_jax.data import io as mvs_io
from ctmvs_jax.fusion import FusionConfig, fuse
from ctmvs_jax.metrics import dtu_evaluate, dtu_ply_name
from ctmvs_jax.ply import read_ply, write_ply

HEIGHT, WIDTH, NUM_VIEWS = 64, 80, 7
SCENE_SCALE = 400.0  # mm, the extent of the visible scene
SPHERES = ((0.0, 0.0, 60.0, 60.0), (95.0, -45.0, 35.0, 35.0), (-80.0, 60.0, 28.0, 28.0))


# --------------------------------------------------------------------------------------------
# The analytic scene
# --------------------------------------------------------------------------------------------


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera ``[4, 4]`` of a camera at ``center`` looking at ``target`` (y down)."""
    z = (target - center) / np.linalg.norm(target - center)
    down = np.array([0.0, 0.0, -1.0])
    y = down - down.dot(z) * z
    y /= np.linalg.norm(y)
    rot = np.stack([np.cross(y, z), y, z])
    ext = np.eye(4)
    ext[:3, :3], ext[:3, 3] = rot, -rot @ center
    return ext


def make_cameras(num_views: int, height: int, width: int):
    angles = np.deg2rad(np.linspace(-75.0, 75.0, num_views))
    focal = 1.25 * width
    k = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])
    target = np.array([0.0, 0.0, 30.0])
    exts = [look_at(np.array([260 * np.cos(a), 260 * np.sin(a), 430.0]), target) for a in angles]
    return np.repeat(k[None], num_views, 0), np.stack(exts)


def ray_cast(k: np.ndarray, ext: np.ndarray, height: int, width: int):
    """Depth ``[H, W]`` (camera z) and world points ``[H, W, 3]`` of the first hit."""
    rot, center = ext[:3, :3], -ext[:3, :3].T @ ext[:3, 3]
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    dirs = np.stack([x, y, np.ones_like(x)], -1) @ np.linalg.inv(k).T @ rot  # camera z = 1
    best = np.where(dirs[..., 2] < 0, -center[2] / np.minimum(dirs[..., 2], -1e-12), np.inf)
    for cx, cy, cz, r in SPHERES:
        oc = center - np.array([cx, cy, cz])
        a, b, c = (dirs * dirs).sum(-1), 2 * (dirs @ oc), oc @ oc - r * r
        disc = b * b - 4 * a * c
        t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        best = np.where((disc >= 0) & (t > 0) & (t < best), t, best)
    return np.where(np.isfinite(best), best, 0.0), center + best[..., None] * dirs


def surface_distance(points: np.ndarray) -> np.ndarray:
    """Exact distance of ``[N, 3]`` points to the analytic surface."""
    points = np.asarray(points, np.float64)
    dist = np.abs(points[:, 2])
    for cx, cy, cz, r in SPHERES:
        dist = np.minimum(dist, np.abs(np.linalg.norm(points - np.array([cx, cy, cz]), axis=1) - r))
    return dist


def texture(points: np.ndarray) -> np.ndarray:
    return np.stack([0.5 + 0.4 * np.sin(points[..., 0] / 9.0),
                     0.5 + 0.4 * np.sin(points[..., 1] / 7.0 + 1.0),
                     0.5 + 0.4 * np.cos((points[..., 0] + points[..., 2]) / 11.0)], -1)


def make_scene(num_views=NUM_VIEWS, height=HEIGHT, width=WIDTH) -> dict:
    ks, exts = make_cameras(num_views, height, width)
    depths, images = zip(*[(d, texture(p)) for d, p in
                           (ray_cast(k, e, height, width) for k, e in zip(ks, exts))])
    centers = np.stack([-e[:3, :3].T @ e[:3, 3] for e in exts])
    pairs = [(r, sorted((v for v in range(num_views) if v != r),
                        key=lambda v: np.linalg.norm(centers[v] - centers[r])))
             for r in range(num_views)]
    return dict(depths=np.stack(depths).astype(np.float32), images=np.stack(images).astype(np.float32),
                intrinsics=ks.astype(np.float32), extrinsics=exts.astype(np.float32), pairs=pairs,
                confidences=np.ones((num_views, height, width), np.float32))


@pytest.fixture(scope="module")
def scene():
    return make_scene()


@pytest.fixture(scope="module")
def gt_cloud():
    """The visible GT surface: the same cameras ray cast at 3x resolution."""
    ks, exts = make_cameras(NUM_VIEWS, 3 * HEIGHT, 3 * WIDTH)  # the focal scales with the width
    return np.concatenate([ray_cast(k, e, 3 * HEIGHT, 3 * WIDTH)[1].reshape(-1, 3)
                           for k, e in zip(ks, exts)])


@pytest.fixture(scope="module")
def noisy_scene(scene):
    rng = np.random.default_rng(0)
    noisy = dict(scene)
    noisy["depths"] = (scene["depths"] * (1 + 0.004 * rng.standard_normal(scene["depths"].shape))
                       ).astype(np.float32)
    noisy["confidences"] = rng.uniform(0, 1, scene["depths"].shape).astype(np.float32)
    return noisy


def run_fuse(data: dict, method: str, config: FusionConfig | None = None, depths=None):
    return fuse(data["depths"] if depths is None else depths, data["confidences"], data["images"],
                data["intrinsics"], data["extrinsics"], data["pairs"], method=method, config=config)


# --------------------------------------------------------------------------------------------
# NumPy references (float64, loops over views, vectorised over pixels)
# --------------------------------------------------------------------------------------------


def np_bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray, border: bool) -> np.ndarray:
    """Explicit bilinear sampling, pixel centres on integers; zero or clamped taps."""
    h, w = image.shape[:2]
    x = np.nan_to_num(x, nan=-5.0, posinf=w + 5.0, neginf=-5.0).clip(-5, w + 5)
    y = np.nan_to_num(y, nan=-5.0, posinf=h + 5.0, neginf=-5.0).clip(-5, h + 5)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    out = np.zeros(x.shape + image.shape[2:])
    for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                        (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        val = image[yi.clip(0, h - 1), xi.clip(0, w - 1)]
        if not border:
            wgt = np.where(inside, wgt, 0.0)
        out += (wgt[..., None] if image.ndim == 3 else wgt) * val
    return out


def np_reproject(d_ref, k_ref, e_ref, d_src, k_src, e_src):
    """The official ``reproject_with_depth`` + ``check_geometric_consistency`` in float64."""
    h, w = d_ref.shape
    x, y = np.meshgrid(np.arange(w), np.arange(h))
    x, y = x.reshape(-1), y.reshape(-1)
    xyz_ref = np.linalg.inv(k_ref) @ (np.vstack([x, y, np.ones_like(x)]) * d_ref.reshape(-1))
    xyz_src = (e_src @ np.linalg.inv(e_ref) @ np.vstack([xyz_ref, np.ones_like(x)]))[:3]
    kxyz = k_src @ xyz_src
    with np.errstate(divide="ignore", invalid="ignore"):
        xy_src = kxyz[:2] / kxyz[2:3]
    sampled = np_bilinear(d_src.astype(np.float64), xy_src[0], xy_src[1], border=False)
    xyz_src2 = np.linalg.inv(k_src) @ (np.vstack([xy_src, np.ones_like(x)]) * sampled)
    xyz_back = (e_ref @ np.linalg.inv(e_src) @ np.vstack([xyz_src2, np.ones_like(x)]))[:3]
    kxyz2 = k_ref @ xyz_back
    with np.errstate(divide="ignore", invalid="ignore"):
        xy_back = kxyz2[:2] / kxyz2[2:3]
        dist = np.sqrt((xy_back[0] - x) ** 2 + (xy_back[1] - y) ** 2)
        rel = np.abs(xyz_back[2] - d_ref.reshape(-1)) / d_ref.reshape(-1)
    valid = (d_ref.reshape(-1) > 0) & (xyz_src[2] > 0) & (sampled > 0) & (xyz_back[2] > 0)
    return [a.reshape(h, w) for a in (dist, rel, xyz_back[2], valid, xy_src[0], xy_src[1])]


def np_backproject(depth, k, e, x=None, y=None):
    h, w = depth.shape
    if x is None:
        x, y = np.meshgrid(np.arange(w), np.arange(h))
    pix = np.stack([x.reshape(-1), y.reshape(-1), np.ones(x.size)])
    cam = np.linalg.inv(k) @ (pix * depth.reshape(-1))
    return (np.linalg.inv(e) @ np.vstack([cam, np.ones(x.size)]))[:3].T.reshape(h, w, 3)


def np_fuse_reprojection(data: dict, cfg: FusionConfig):
    """Normal / dynamic fusion as in the official scripts, one reference view at a time."""
    d, conf = data["depths"].astype(np.float64), data["confidences"]
    ks, es = data["intrinsics"].astype(np.float64), data["extrinsics"].astype(np.float64)
    masks, points = np.zeros(d.shape, bool), []
    levels = list(cfg.dynamic_levels)
    for ref, srcs in data["pairs"]:
        srcs = srcs[:cfg.max_src_views]
        depth_sum, count = np.zeros(d.shape[1:]), np.zeros(d.shape[1:], int)
        level_counts = {i: np.zeros(d.shape[1:], int) for i in levels}
        for s in srcs:
            dist, rel, depth_back, valid, _, _ = np_reproject(d[ref], ks[ref], es[ref], d[s], ks[s], es[s])
            if cfg.method == "normal":
                ok = valid & (dist < cfg.pix_threshold) & (rel < cfg.rel_depth_threshold)
            else:
                for i in levels:
                    level_counts[i] += valid & (dist < i * cfg.dynamic_pix_step) & (rel < i * cfg.dynamic_rel_step)
                i = levels[-1]
                ok = valid & (dist < i * cfg.dynamic_pix_step) & (rel < i * cfg.dynamic_rel_step)
            count += ok
            depth_sum += np.where(ok, depth_back, 0.0)
        geo = count >= cfg.thres_view
        if cfg.method == "dynamic":
            for i in levels:
                geo |= level_counts[i] >= i
        final = (conf[ref] > cfg.conf_threshold) & geo & (d[ref] > 0)
        xyz = np_backproject((depth_sum + d[ref]) / (count + 1), ks[ref], es[ref])
        masks[ref] = final
        points.append(xyz[final])
    return masks, np.concatenate(points)


def np_fuse_gipuma(data: dict, cfg: FusionConfig):
    """fusibile's algorithm: sequential reference cameras, used-pixel marks, all other views."""
    ks, es = data["intrinsics"].astype(np.float64), data["extrinsics"].astype(np.float64)
    d = np.where(data["confidences"] < cfg.conf_threshold, 0.0, data["depths"]).astype(np.float64)
    images = data["images"].astype(np.float64)
    v_count, h, w = d.shape
    used = np.zeros(d.shape, bool)
    masks, points, colors = np.zeros(d.shape, bool), [], []
    centers = [np.linalg.inv(e)[:3, 3] for e in es]
    for ref in range(v_count):
        xyz = np_backproject(d[ref], ks[ref], es[ref])
        x_sum, c_sum, count = xyz.copy(), images[ref].copy(), np.zeros((h, w), int)
        marks = []
        for s in range(v_count):
            if s == ref:
                continue
            cam = xyz @ es[s][:3, :3].T + es[s][:3, 3]
            pix = cam @ ks[s].T
            with np.errstate(divide="ignore", invalid="ignore"):
                u, v = pix[..., 0] / pix[..., 2], pix[..., 1] / pix[..., 2]
            inside = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (cam[..., 2] > 0)
            ds = np_bilinear(d[s], u, v, border=True)
            base = np.linalg.norm(centers[ref] - centers[s])
            with np.errstate(divide="ignore", invalid="ignore"):
                ok = inside & (ds > 0) & (np.abs(ks[ref][0, 0] * base / cam[..., 2]
                                                 - ks[ref][0, 0] * base / ds) < cfg.disp_threshold)
            ui = np.where(inside, np.floor(np.nan_to_num(u)), 0).clip(0, w - 1).astype(int)
            vi = np.where(inside, np.floor(np.nan_to_num(v)), 0).clip(0, h - 1).astype(int)
            xs = np_backproject(ds, ks[s], es[s], ui, vi)
            x_sum += np.where(ok[..., None], xs, 0)
            c_sum += np.where(ok[..., None], np_bilinear(images[s], u, v, border=True), 0)
            count += ok
            marks.append((s, ok, ui, vi))
        accepted = (d[ref] > 0) & (count >= cfg.num_consistent) & ~used[ref]
        for s, ok, ui, vi in marks:
            sel = ok & accepted
            used[s][vi[sel], ui[sel]] = True
        masks[ref] = accepted
        points.append((x_sum / (count + 1)[..., None])[accepted])
        colors.append((c_sum / (count + 1)[..., None])[accepted])
    return masks, np.concatenate(points), np.concatenate(colors)


# --------------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------------


def test_sample_image_matches_numpy_and_cv2_remap():
    rng = np.random.default_rng(1)
    image = cv2.GaussianBlur(rng.uniform(0, 1, (23, 31)).astype(np.float32), (5, 5), 1.5)
    x = rng.uniform(-2.5, 33.5, (40, 50)).astype(np.float32)
    y = rng.uniform(-2.5, 25.5, (40, 50)).astype(np.float32)
    for border in (False, True):
        ours = np.asarray(fusion.sample_image(jnp.asarray(image), jnp.asarray(x), jnp.asarray(y),
                                              padding="border" if border else "zeros"))
        np.testing.assert_allclose(ours, np_bilinear(image, x, y, border), atol=2e-6)
    # cv2.remap (what the official fusion calls) quantises weights to 1/32 pixel
    ref = cv2.remap(image, x, y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0)
    ours = np.asarray(fusion.sample_image(jnp.asarray(image), jnp.asarray(x), jnp.asarray(y)))
    assert np.abs(ours - ref).max() < 0.02
    # colour images and non-finite coordinates (sample as outside -> 0)
    rgb = np.stack([image, 2 * image, 3 * image], -1)
    out = np.asarray(fusion.sample_image(jnp.asarray(rgb), jnp.asarray([np.nan, 3.25]),
                                         jnp.asarray([1.0, np.inf])))
    assert out.shape == (2, 3) and np.all(out == 0)


def jax_index(check, i):
    """The i-th source of a batched GeometricCheck, as NumPy arrays."""
    return type(check)(*(np.asarray(a)[i] for a in check))


def test_check_geometric_consistency_matches_numpy(noisy_scene):
    data, ref, srcs = noisy_scene, 3, [2, 4, 0]
    d, ks, es = data["depths"], data["intrinsics"], data["extrinsics"]
    multi = fusion.check_geometric_consistency_multi(d[ref], ks[ref], es[ref], d[srcs], ks[srcs], es[srcs])
    for i, s in enumerate(srcs):
        single = fusion.check_geometric_consistency(d[ref], ks[ref], es[ref], d[s], ks[s], es[s])
        dist, rel, depth_back, valid, x_src, y_src = np_reproject(
            d[ref].astype(np.float64), ks[ref].astype(np.float64), es[ref].astype(np.float64),
            d[s].astype(np.float64), ks[s].astype(np.float64), es[s].astype(np.float64))
        near = valid & (dist < 5)  # where the thresholds are decided: tight agreement
        for check in (single, jax_index(multi, i)):
            assert np.array_equal(np.asarray(check.valid), valid)
            np.testing.assert_allclose(np.asarray(check.x_src), x_src, atol=2e-3)
            np.testing.assert_allclose(np.asarray(check.y_src), y_src, atol=2e-3)
            err = np.asarray(check.reproj_error)
            np.testing.assert_allclose(err[near], dist[near], atol=2e-3)
            np.testing.assert_allclose(err[valid], dist[valid], rtol=3e-4, atol=2e-3)
            np.testing.assert_allclose(np.asarray(check.rel_depth_diff)[near], rel[near], atol=2e-5)
            back = np.asarray(check.depth_reprojected)
            np.testing.assert_allclose(back[near], depth_back[near], rtol=2e-5)
            np.testing.assert_allclose(back[valid], depth_back[valid], rtol=2e-4, atol=0.02)
            assert np.all(np.isinf(err[~valid]))
        assert valid.mean() > 0.5  # the views overlap: the check is not vacuous


# --------------------------------------------------------------------------------------------
# Fusion of GT depth maps reproduces the surface
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method,config", [
    ("normal", None),
    ("dynamic", None),
    ("gipuma", None),
    ("gipuma", FusionConfig(method="gipuma", conf_threshold=0.01, gipuma_subpixel=True)),
])
def test_gt_depth_fusion_reproduces_surface(scene, gt_cloud, method, config):
    result = run_fuse(scene, method, config)
    num_pixels = NUM_VIEWS * HEIGHT * WIDTH
    assert result.points.dtype == np.float32 and result.colors.dtype == np.uint8
    assert result.view_masks.shape == (NUM_VIEWS, HEIGHT, WIDTH)
    assert len(result.points) == result.view_masks.sum() == sum(result.summary["points_per_view"].values())
    assert len(result.points) > 0.25 * num_pixels
    exact = surface_distance(result.points)
    # fusibile's truncated-pixel lifting biases points by up to a pixel footprint (~5 mm here)
    bound = 0.004 * SCENE_SCALE if (method == "gipuma" and config is None) else 0.0005 * SCENE_SCALE
    assert exact.mean() < bound, exact.mean()
    assert np.quantile(exact, 0.99) < 0.015 * SCENE_SCALE
    metrics = dtu_evaluate(result.points, gt_cloud, min_dist=0.2)
    assert metrics["accuracy"] < bound
    assert metrics["completeness"] < 0.015 * SCENE_SCALE, metrics
    # colours are the texture of the surface points (averaged for gipuma)
    expected = (texture(result.points.astype(np.float64)) * 255).clip(0, 255)
    assert np.median(np.abs(result.colors.astype(np.float64) - expected)) < 8.0


@pytest.mark.parametrize("method", ["normal", "dynamic", "gipuma"])
def test_corrupted_view_is_rejected(scene, method):
    bad = 3
    clean = run_fuse(scene, method)
    depths = scene["depths"].copy()
    depths[bad] *= 1.05  # a 5 % (~25 mm) depth error on one view
    result = run_fuse(scene, method, depths=depths)
    assert clean.view_masks[bad].mean() > 0.2
    assert result.view_masks[bad].mean() < 0.002
    others = [v for v in range(NUM_VIEWS) if v != bad]
    assert result.view_masks[others].sum() > 0.5 * clean.view_masks[others].sum()
    # no point of the corrupted surface (25 mm off) makes it into the cloud
    assert np.mean(surface_distance(result.points) > 10.0) < 1e-3


# --------------------------------------------------------------------------------------------
# Agreement with the NumPy references
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["normal", "dynamic"])
def test_reprojection_fusion_matches_numpy_reference(noisy_scene, method):
    cfg = FusionConfig(method=method, conf_threshold=0.3, thres_view=3 if method == "normal" else 5)
    result = run_fuse(noisy_scene, method, cfg)
    ref_masks, ref_points = np_fuse_reprojection(noisy_scene, cfg)
    both = result.view_masks & ref_masks
    assert 0.05 < ref_masks.mean() < 0.9  # thresholds are active in both directions
    assert np.mean(result.view_masks != ref_masks) < 1e-3
    # compare the points of the pixels kept by both
    ours = np.zeros(result.view_masks.shape + (3,), np.float64)
    theirs = np.zeros_like(ours)
    ours[result.view_masks] = result.points
    theirs[ref_masks] = ref_points
    np.testing.assert_allclose(ours[both], theirs[both], atol=0.02)


def test_gipuma_fusion_matches_numpy_reference(noisy_scene):
    cfg = FusionConfig(method="gipuma", conf_threshold=0.2)
    result = run_fuse(noisy_scene, "gipuma", cfg)
    ref_masks, ref_points, ref_colors = np_fuse_gipuma(noisy_scene, cfg)
    assert 0.02 < ref_masks.mean() < 0.9
    assert np.mean(result.view_masks != ref_masks) < 2e-3
    both = result.view_masks & ref_masks
    ours = np.zeros(result.view_masks.shape + (3,), np.float64)
    theirs = np.zeros_like(ours)
    ours[result.view_masks] = result.points
    theirs[ref_masks] = ref_points
    np.testing.assert_allclose(ours[both], theirs[both], atol=0.02)
    ours_c = np.zeros_like(ours)
    theirs_c = np.zeros_like(ours)
    ours_c[result.view_masks] = result.colors
    theirs_c[ref_masks] = fusion.colors_to_uint8(ref_colors)
    assert np.abs(ours_c[both] - theirs_c[both]).max() <= 1.0
    # the used-pixel marks remove duplicates: later views emit fewer points
    per_view = result.summary["points_per_view"]
    assert per_view[0] > per_view[NUM_VIEWS - 1]


# --------------------------------------------------------------------------------------------
# Configuration, validation, files
# --------------------------------------------------------------------------------------------


def test_presets_carry_official_values():
    from ctmvs_jax.config import default_fusion, fusion_preset, get_preset

    assert fusion_preset("normal", "dtu") == FusionConfig()
    assert (FusionConfig().conf_threshold, FusionConfig().thres_view) == (0.03, 5)
    tnt = fusion_preset("dynamic", "tnt")
    assert (tnt.method, tnt.conf_threshold, tnt.thres_view) == ("dynamic", 0.18, 5)
    assert tnt.dynamic_levels == tuple(range(2, 11))
    assert (tnt.dynamic_pix_step, tnt.dynamic_rel_step) == (0.25, 1 / 1300)
    dtu_dynamic = fusion_preset("dynamic", "dtu")
    assert (dtu_dynamic.conf_threshold, dtu_dynamic.thres_view) == (0.3, 3)
    g = fusion_preset("gipuma", "dtu")
    assert (g.conf_threshold, g.disp_threshold, g.num_consistent) == (0.01, 0.25, 3)
    assert fusion_preset("gipuma", "tnt") == g  # no official T&T setting: DTU's
    assert default_fusion("dynamic") == tnt
    # the method per preset: the official scripts' (test_dtu.sh gipuma, test_tnt.sh dynamic)
    assert get_preset("dtu").fusion == g and get_preset("tnt").fusion == tnt
    assert get_preset("synthetic").fusion == FusionConfig()
    with pytest.raises(ValueError, match="method"):
        FusionConfig(method="fusibile")


def test_fuse_rejects_bad_inputs(scene):
    args = [scene[k] for k in ("depths", "confidences", "images", "intrinsics", "extrinsics")]
    with pytest.raises(ValueError, match="images must be"):
        fuse(args[0], args[1], args[2][:, :10], *args[3:], scene["pairs"])
    with pytest.raises(ValueError, match="intrinsics"):
        fuse(*args[:3], args[3][:2], args[4], scene["pairs"])
    with pytest.raises(ValueError, match="outside"):
        fuse(*args, [(0, [1, 99])])
    with pytest.raises(ValueError, match="itself"):
        fuse(*args, [(0, [0, 1])])
    with pytest.raises(ValueError, match="twice"):
        fuse(*args, [(0, [1, 2]), (0, [2, 3])])
    with pytest.raises(ValueError, match="config.method"):
        fuse(*args, scene["pairs"], method="normal", config=FusionConfig(method="dynamic"))
    with pytest.raises(ValueError, match="unknown method"):
        fuse(*args, scene["pairs"], method="median")


def test_write_ply_roundtrip_and_atomic(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    points = rng.normal(size=(500, 3)).astype(np.float32)
    points[10] = points[11]  # duplicates must survive (no vertex merging)
    colors = rng.integers(0, 256, (500, 3)).astype(np.uint8)
    path = tmp_path / dtu_ply_name(1)
    assert path.name == "mvsnet001_l3.ply"
    write_ply(path, points, colors)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian")
    back_points, back_colors = read_ply(path)
    np.testing.assert_array_equal(back_points.astype(np.float32), points)
    np.testing.assert_array_equal(back_colors, colors)
    # a crash during the write leaves the previous file intact and no temp file behind
    before = path.read_bytes()

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        write_ply(path, points[:10], colors[:10])
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    with pytest.raises(ValueError, match="uint8"):
        write_ply(tmp_path / "x.ply", points, colors.astype(np.float32))


def test_save_fusion_writes_cloud_masks_and_summary(tmp_path, scene):
    result = run_fuse(scene, "normal")
    ply = fusion.save_fusion(tmp_path, result, dtu_ply_name(9))
    assert os.path.basename(ply) == "mvsnet009_l3.ply"
    assert len(read_ply(ply)[0]) == len(result.points)
    final = cv2.imread(str(tmp_path / "mask" / "00000002_final.png"), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(final > 127, result.view_masks[2])
    # three masks per view, written through atomic temp files (none left behind)
    views = sorted(int(v) for v in result.summary["views"])
    assert sorted(p.name for p in (tmp_path / "mask").iterdir()) == sorted(
        f"{v:08d}_{kind}.png" for v in views for kind in ("photo", "geo", "final"))
    summary = json.loads((tmp_path / "fusion_summary.json").read_text())
    assert summary["method"] == "normal" and summary["total_points"] == len(result.points)
    assert summary["config"]["conf_threshold"] == 0.03
    assert summary["thresholds"] == {"conf_threshold": 0.03, "pix_threshold": 1.0,
                                     "rel_depth_threshold": 0.01, "thres_view": 5, "max_src_views": 10}
    assert sum(summary["points_per_view"].values()) == len(result.points)


def test_relabel_views_names_compact_rows_by_view_id(tmp_path, scene):
    result = run_fuse(scene, "normal")
    ids = [10 * v + 7 for v in range(len(result.view_masks))]
    named = fusion.relabel_views(result, ids)
    np.testing.assert_array_equal(named.source_view, np.asarray(ids)[result.source_view])
    per_view = result.summary["points_per_view"]
    assert named.summary["points_per_view"] == {ids[v]: n for v, n in per_view.items()}
    assert named.mask_row(27) == 2 and result.mask_row(2) == 2
    fusion.save_fusion(tmp_path, named)
    final = cv2.imread(str(tmp_path / "mask" / "00000027_final.png"), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(final > 127, result.view_masks[2])
    with pytest.raises(ValueError, match="view ids for"):
        fusion.relabel_views(result, ids[:-1])


def test_pair_file_is_read_by_the_one_pair_reader(tmp_path):
    """Fusion takes its pairs from ``data.io.read_pair`` (scores dropped, views without sources
    skipped by the caller)."""
    (tmp_path / "pair.txt").write_text("3\n0\n2 1 100.5 2 50.0\n1\n0\n2\n1 0 10.0\n")
    entries = mvs_io.read_pair(tmp_path / "pair.txt")
    assert entries == [(0, [1, 2], [100.5, 50.0]), (1, [], []), (2, [0], [10.0])]
    assert [(r, s) for r, s, _ in entries if s] == [(0, [1, 2]), (2, [0])]
    (tmp_path / "bad.txt").write_text("2\n0\n3 1 1.0\n")
    with pytest.raises(mvs_io.MVSFormatError, match="bad.txt"):
        mvs_io.read_pair(tmp_path / "bad.txt")


def test_default_config_rejects_a_point_two_pixels_off():
    """``FusionConfig()`` (the official DTU ``normal`` fusion): a reference pixel whose round trip
    through every source lands 2 px away is dropped, 0.5 px away kept. Fronto-parallel cameras
    250 px of disparity apart; the sources' constant depth ``Z2`` moves the round trip by
    ``e = 250 (Z / Z2 - 1)`` px along x while the depth differs by under 1 %, so only the pixel
    bound decides."""
    height, width, focal, depth, disparity = 2, 264, 100.0, 10.0, 250.0
    baseline = disparity * depth / focal
    num_sources = FusionConfig().thres_view  # the default needs this many consistent sources
    intrinsics = np.tile(np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]],
                                  np.float32), (num_sources + 1, 1, 1))
    extrinsics = np.tile(np.eye(4, dtype=np.float32), (num_sources + 1, 1, 1))
    extrinsics[1:, 0, 3] = -baseline
    pairs = [(0, list(range(1, num_sources + 1)))]
    kept = {}
    for error in (0.5, 2.0):
        source_depth = focal * baseline / (disparity + error)
        assert abs(source_depth - depth) / depth < FusionConfig().rel_depth_threshold
        depths = np.full((num_sources + 1, height, width), source_depth, np.float32)
        depths[0] = depth
        result = fuse(depths, np.ones_like(depths), None, intrinsics, extrinsics, pairs,
                      method=None, config=FusionConfig())
        kept[error] = int(result.view_masks[0].sum())
    assert kept[0.5] >= height * 10  # the pixels that see into the sources (x >= 250)
    assert kept[2.0] == 0

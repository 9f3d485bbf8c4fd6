"""The synthetic scene generator: determinism, exact geometry, multi-view consistency, the view
selection score, textures and lighting, and the layout writers / command line."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from conftest import REPO_ROOT
from ctmvs_jax.data import cameras as cam
from ctmvs_jax.data import io, layouts, samples, synthetic
from ctmvs_jax.data.render import (BOX, CYLINDER, ELLIPSOID, SUPERSAMPLE, render_view,
                                   supersampled_intrinsic)
from ctmvs_jax.data.textures import texture_atlas, texture_names

H, W, V = 128, 160, 7


@pytest.fixture(scope="module")
def scene():
    return synthetic.generate_scene(5, H, W, num_views=V)


def test_generation_is_deterministic_in_the_seed(scene):
    again = synthetic.generate_scene(5, H, W, num_views=V)
    np.testing.assert_array_equal(again.images, scene.images)
    np.testing.assert_array_equal(again.depths, scene.depths)
    np.testing.assert_array_equal(again.points, scene.points)
    np.testing.assert_array_equal(again.pair_scores, scene.pair_scores)
    other = synthetic.make_primitives(6, len(scene.atlas))
    assert not np.allclose(other.center, scene.primitives.center)


def test_scene_arrays_shapes_and_dtu_depth_range(scene):
    assert scene.images.shape == (V, 7, H, W, 3) and scene.images.dtype == np.uint8
    assert scene.depths.shape == (V, H, W) and scene.masks.dtype == bool
    assert scene.intrinsics.shape == (V, 3, 3) and scene.extrinsics.shape == (V, 4, 4)
    valid = scene.depths[scene.masks]
    assert valid.min() > 425.0 and valid.max() < 905.0
    assert np.all(scene.depths[~scene.masks] == 0)  # nothing rendered outside the range
    assert 0.4 < scene.masks.mean() < 0.95  # objects on a table, background visible


def test_objects_are_varied(scene):
    prims = scene.primitives
    active = prims.active > 0
    kinds = prims.kind[active]
    assert {ELLIPSOID, BOX, CYLINDER} <= set(kinds.tolist())
    assert active.sum() >= 5  # the table plus at least four objects
    thin = active & (prims.kind == CYLINDER) & (prims.size[:, 0] < 8)
    assert thin.any()  # a thin rod
    # The rod stands in front of the others as seen from the rig (-y side): it occludes.
    rod_y = prims.center[thin, 1].max()
    others = active & ~thin & (prims.size[:, 0] < 200)
    assert rod_y < prims.center[others, 1].min()


def test_depth_is_exact_on_the_analytic_surfaces(scene):
    depth, prim_id, _ = render_view(scene.primitives, scene.intrinsics[0], scene.extrinsics[0], H, W)
    np.testing.assert_allclose(depth, scene.depths[0] * (scene.depths[0] > 0) + depth * (scene.depths[0] == 0),
                               rtol=1e-6)
    pts = cam.backproject(depth, scene.intrinsics[0], scene.extrinsics[0])
    prims = scene.primitives
    checked = 0
    for k in np.flatnonzero(prims.active > 0):
        sel = prim_id == k
        if sel.sum() < 5:
            continue
        local = (pts[sel] - prims.center[k]) @ prims.rotation[k].T.astype(np.float64)
        q = np.abs(local / prims.size[k])
        if prims.kind[k] == ELLIPSOID:
            residual = np.abs(np.sum(q ** 2, -1) - 1)
        elif prims.kind[k] == BOX:
            residual = np.abs(q.max(-1) - 1)
        else:
            residual = np.minimum(np.abs(np.hypot(q[:, 0], q[:, 1]) - 1), np.abs(q[:, 2] - 1))
        # Largest residuals over seeds 0-11, 2 views each, 128x160 (2026-12-24, with and without
        # XLA's optimisations alike): ellipsoids 1.5e-5, boxes 7.4e-5, cylinders 4.0e-5 (the
        # textbook quadratic left 1.9e-4 and 3.0e-3).
        assert residual.max() < 3e-4, (k, residual.max())
        checked += 1
    assert checked >= 4


def test_views_are_geometrically_and_photometrically_consistent(scene):
    light = 3
    for ref, src in [(0, 1), (2, 3), (0, 4)]:
        r = cam.reproject_depth(scene.depths[ref], scene.intrinsics[ref], scene.extrinsics[ref],
                                scene.depths[src], scene.intrinsics[src], scene.extrinsics[src])
        consistent = (r["pixel_error"] < 1.0) & (r["depth_error"] < 0.01) & scene.masks[ref]
        assert consistent.sum() > 0.6 * scene.masks[ref].sum()
        warped, inside = cam.warp_image(scene.images[src, light] / 255.0, r["u_src"], r["v_src"])
        ok = consistent & inside
        err = np.abs(warped - scene.images[ref, light] / 255.0).mean(-1)[ok]
        assert np.median(err) < 0.03
        # Control: a 3-pixel shift of the source breaks the photometric match.
        shifted, inside2 = cam.warp_image(scene.images[src, light] / 255.0, r["u_src"] + 3, r["v_src"])
        err2 = np.abs(shifted - scene.images[ref, light] / 255.0).mean(-1)[ok & inside2]
        assert np.median(err2) > 2 * np.median(err)


def test_supersampled_images_are_the_box_filtered_fine_render(scene):
    k, e = scene.intrinsics[0], scene.extrinsics[0]
    s = SUPERSAMPLE
    assert s > 1
    depth, prim, images = render_view(scene.primitives, k, e, H, W, scene.atlas, scene.lights,
                                      supersample=s)
    fine_depth, fine_prim, fine_images = render_view(
        scene.primitives, supersampled_intrinsic(k, s), e, H * s, W * s, scene.atlas, scene.lights)
    blocks = fine_images.reshape(len(scene.lights), H, s, W, s, 3).astype(np.float64)
    # The fine grid's rays are computed another way (its own K^-1), equal up to float32
    # rounding, which flips a few silhouette hits: all but those agree to the rounding.
    off = np.abs(images - blocks.mean(axis=(2, 4))) > 0.5 + 1e-6
    assert off.mean() < 2e-3, off.mean()
    np.testing.assert_array_equal(images, scene.images[0])  # the generator's default
    # Depth and ids are the centre ray's: exactly the point-sampled render's, not a blend.
    point_depth, point_prim, _ = render_view(scene.primitives, k, e, H, W)
    np.testing.assert_array_equal(depth, point_depth)
    np.testing.assert_array_equal(prim, point_prim)
    centre = (slice(s // 2, None, s),) * 2
    assert np.mean(prim != fine_prim[centre]) < 2e-3
    same = prim == fine_prim[centre]
    # float32 ray rounding, amplified to ~0.1 mm on surfaces seen at grazing angles.
    np.testing.assert_allclose(depth[same], fine_depth[centre][same], rtol=1e-5, atol=0.15)
    with pytest.raises(ValueError, match="odd factor"):
        render_view(scene.primitives, k, e, H, W, scene.atlas, scene.lights, supersample=2)


def test_supersampling_makes_views_match_photometrically():
    """Point sampling aliases the fine textures differently in each view; the box filter does
    not, so a source warped onto the reference matches it better."""
    height, width, light = 64, 80, 3
    errors = {}
    for s in (1, SUPERSAMPLE):
        small = synthetic.generate_scene(5, height, width, num_views=3, supersample=s)
        r = cam.reproject_depth(small.depths[0], small.intrinsics[0], small.extrinsics[0],
                                small.depths[1], small.intrinsics[1], small.extrinsics[1])
        warped, inside = cam.warp_image(small.images[1, light] / 255.0, r["u_src"], r["v_src"])
        ok = (r["pixel_error"] < 1.0) & (r["depth_error"] < 0.01) & small.masks[0] & inside
        errors[s] = np.abs(warped - small.images[0, light] / 255.0).mean(-1)[ok].mean()
    assert errors[SUPERSAMPLE] < 0.8 * errors[1], errors


def test_lighting_conditions_differ_but_geometry_does_not(scene):
    imgs = scene.images[0].astype(np.float32)
    diffs = [np.abs(imgs[k] - imgs[3]).mean() for k in range(7) if k != 3]
    assert min(diffs) > 3.0  # grey levels out of 255


def test_gt_point_cloud_lies_on_the_rendered_surfaces(scene):
    pts = scene.points
    assert len(pts) > 5000 and scene.point_colors.shape == (len(pts), 3)
    vis = cam.point_visibility(pts, scene.depths, scene.intrinsics, scene.extrinsics, rel_tol=2e-3)
    assert vis.any(axis=0).mean() > 0.99
    # No two points share a 1 mm voxel.
    cells = np.floor(pts / 1.0).astype(np.int64)
    assert len(np.unique(cells, axis=0)) == len(pts)


def test_view_selection_score_matches_a_direct_implementation():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(40, 3)) * 50
    centers = rng.normal(size=(4, 3)) * 300 + [0, 0, 600]
    vis = rng.random((4, 40)) > 0.3
    fast = cam.view_selection_scores(points, vis, centers)
    slow = np.zeros((4, 4))
    for i in range(4):
        for j in range(4):
            if i == j:
                continue
            for p in range(40):
                if vis[i, p] and vis[j, p]:
                    a, b = centers[i] - points[p], centers[j] - points[p]
                    theta = np.degrees(np.arccos(a @ b / np.linalg.norm(a) / np.linalg.norm(b)))
                    sigma = 1.0 if theta <= 5.0 else 10.0
                    slow[i, j] += np.exp(-(theta - 5.0) ** 2 / (2 * sigma ** 2))
    np.testing.assert_allclose(fast, slow, rtol=1e-10)


def test_select_views_breaks_ties_by_camera_distance():
    """Views sharing no sparse point with the reference (score 0) come nearest first."""
    centers = np.array([[0, 0, 0], [9, 0, 0], [1, 0, 0], [5, 0, 0], [2, 0, 0]], float)
    scores = np.zeros((5, 5))
    scores[0, 3] = scores[3, 0] = 2.0
    pairs = cam.select_views(scores, 3, centers)
    assert pairs[0] == (0, [3, 2, 4], [2.0, 0.0, 0.0])  # the scored view, then the nearest
    assert pairs[1][1] == [3, 4, 2]
    assert cam.select_views(scores, 3)[0][1] == [3, 1, 2]  # no centres: the lower id


def test_pairs_rank_neighbouring_cameras_first(scene):
    centers = cam.camera_centers(scene.extrinsics)
    for ref, srcs, scores in scene.pairs():
        assert ref not in srcs and len(srcs) == V - 1
        assert scores == sorted(scores, reverse=True)
        dist = np.linalg.norm(centers - centers[ref], axis=1)
        dist[ref] = np.inf
        assert srcs[0] in np.argsort(dist)[:2]


def test_rig_is_dtu_like():
    intr, ext = cam.dtu_like_ring(49, 512, 640)
    assert intr.shape == (49, 3, 3) and ext.shape == (49, 4, 4)
    np.testing.assert_allclose(intr[0, 0, 0], 1446.0, rtol=1e-6)
    centers = cam.camera_centers(ext)
    dist = np.linalg.norm(centers - [0, 0, 40], axis=1)
    np.testing.assert_allclose(dist, 650.0, rtol=1e-5)
    # Every camera looks at the target: it projects to the principal point.
    for k, e in zip(intr, ext):
        u, v, z = cam.project(np.array([0.0, 0.0, 40.0]), k, e)
        np.testing.assert_allclose([u, v, z], [320, 256, 650], atol=1e-3)
    np.testing.assert_allclose(ext[:, :3, :3] @ ext[:, :3, :3].transpose(0, 2, 1),
                               np.broadcast_to(np.eye(3), (49, 3, 3)), atol=1e-6)


def test_textures_include_real_photographs():
    atlas, names = texture_atlas(), texture_names()
    assert atlas.shape[1:] == (256, 256, 3) and atlas.dtype == np.float32
    assert {"astronaut", "coffee", "brick"} <= set(names)
    assert any(n.startswith("procedural") for n in names)
    assert 0.0 <= atlas.min() and atlas.max() <= 1.0
    assert all(atlas[i].std() > 0.03 for i in range(len(atlas)))


def test_dtu_train_layout_raw_depth_prepares_onto_the_images(scene, tmp_path):
    root = layouts.write_dtu_train_layout(tmp_path / "dtu", [scene])
    raw, _ = io.read_pfm(root / "Depths_raw" / scene.name / "depth_map_0002.pfm")
    assert raw.shape == (2 * round(H * 600 / 512), 2 * round(W * 800 / 640)) == (300, 400)
    prepared = samples.prepare_dtu_hr(raw, H, W)
    # The same rays as the image render; only a silhouette pixel may round the other way.
    close = np.isclose(prepared, np.where(scene.masks[2], scene.depths[2], 0), rtol=1e-4, atol=0)
    assert close.mean() > 0.999
    mask = samples.prepare_dtu_hr(io.read_mask(root / "Depths_raw" / scene.name / "depth_visual_0002.png"), H, W)
    assert np.mean(mask != scene.masks[2]) < 1e-3
    names = {p.name for p in (root / "Rectified" / f"{scene.name}_train").iterdir()}
    assert names == {f"rect_{v + 1:03d}_{l}_r5000.png" for v in range(V) for l in range(7)}
    cam4 = io.read_cam(root / "Cameras" / "train" / "00000003_cam.txt")
    np.testing.assert_allclose(cam4.intrinsic[:2] * 4, scene.intrinsics[3][:2], rtol=1e-6)
    assert cam4.depth_fields == (425.0, 2.5)
    assert len(io.read_pair(root / "Cameras" / "pair.txt")) == V
    low, _ = io.read_pfm(root / "Depths" / f"{scene.name}_train" / "depth_map_0002.pfm")
    assert low.shape == (H // 4, W // 4)
    assert io.read_list(root / "train.txt") == io.read_list(root / "val.txt") == [scene.name]


def test_writers_reject_mismatched_rigs_and_light_counts(scene, tmp_path):
    moved = dataclasses.replace(scene, name="scan6", extrinsics=scene.extrinsics + 1.0)
    with pytest.raises(ValueError, match="share one camera rig"):
        layouts.write_dtu_train_layout(tmp_path, [scene, moved])
    two_lights = dataclasses.replace(scene, images=scene.images[:, :2])
    with pytest.raises(ValueError, match="7 lighting conditions"):
        layouts.write_dtu_train_layout(tmp_path, [two_lights])


def test_eval_layout_writes_dtu_named_gt_cloud(scene, tmp_path):
    root = layouts.write_dtu_eval_layout(tmp_path / "eval", [scene])
    ply = root / "Points" / "stl" / "stl005_total.ply"
    cloud = trimesh.load(ply)
    np.testing.assert_allclose(np.asarray(cloud.vertices), scene.points, atol=1e-3)
    cam0 = io.read_cam(root / scene.name / "cams" / "00000000_cam.txt")
    np.testing.assert_allclose(cam0.intrinsic, scene.intrinsics[0], rtol=1e-6)
    img = io.read_image(root / scene.name / "images" / "00000000.jpg")
    assert np.abs(img - scene.images[0, 3] / 255.0).mean() < 0.02


def test_command_line_writes_a_data_set(tmp_path, capsys):
    assert synthetic.main([str(tmp_path / "out"), "--scenes", "1", "--views", "3", "--height", "64",
                           "--width", "96", "--lights", "7", "--layout", "dtu_eval"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["scenes"] == ["scan1"] and report["layouts"] == ["dtu_eval"]
    assert len(io.read_pair(tmp_path / "out" / "scan1" / "pair.txt")) == 3
    assert (tmp_path / "out" / "Points" / "stl" / "stl001_total.ply").is_file()
    # The module entry point resolves its imports (no circular import under -m).
    help_text = subprocess.run([sys.executable, "-m", "ctmvs_jax.data.synthetic", "--help"],
                               capture_output=True, text=True, check=True,
                               cwd=REPO_ROOT).stdout
    assert "--layout" in help_text and "dtu_train" in help_text

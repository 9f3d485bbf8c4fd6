"""The second renderer (mesh rasterisation) and its scenes: exact depth, agreement with the
analytic ray caster on the same solid, shadows, supersampling, and the scene generator."""

import numpy as np
import pytest
import trimesh

from ctmvs_jax.data import cameras as cam
from ctmvs_jax.data import mesh_render, mesh_scenes
from ctmvs_jax.data.render import BOX, Primitives, render_view

H, W = 48, 64
K = np.array([[70.0, 0, W / 2 - 0.3], [0, 70.0, H / 2 + 0.2], [0, 0, 1]])


def _mesh(part: trimesh.Trimesh, specular: float = 0.0) -> mesh_render.Mesh:
    faces = np.asarray(part.faces, np.int64)
    return mesh_render.Mesh(
        vertices=np.asarray(part.vertices, np.float64), faces=faces,
        corner_normals=np.asarray(part.face_normals)[:, None].repeat(3, 1),
        material=np.zeros(len(faces), np.int64), texture=np.zeros(1, np.int64),
        tint=np.ones((1, 3)), to_texture=np.eye(4)[None] / 50.0, planar=np.array([False]),
        specular=np.array([specular]), shininess=np.array([30.0]))


def _lighting(key=(0.0, 0.0, 1.0)) -> mesh_render.Lighting:
    return mesh_render.Lighting(
        key_direction=np.asarray(key, float), key_color=np.ones(3),
        fill_direction=np.array([0.0, 0.0, 1.0]), fill_color=np.zeros(3), sky=np.zeros(3),
        ground=np.zeros(3), background=np.zeros(3))


def _flat_textures() -> np.ndarray:
    return np.full((1, 8, 8, 3), 0.5, np.float32)


def test_tilted_plane_depth_is_exact_at_pixel_centres():
    # A plane through (0, 0, 500) with normal n, seen by a camera at the origin looking down +z:
    # the depth of pixel (u, v) is 500 n.z / (n . K^-1 [u, v, 1]).
    normal = np.array([0.3, -0.2, 1.0])
    normal /= np.linalg.norm(normal)
    a = np.cross(normal, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    grid = np.array([[i, j] for i in (-1, 0, 1) for j in (-1, 0, 1)], float) * 600
    vertices = np.array([0, 0, 500.0]) + grid[:, :1] * a + grid[:, 1:] * b
    faces = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4], [3, 4, 7], [3, 7, 6],
                      [4, 5, 8], [4, 8, 7]])
    pix = vertices @ K.T
    face, weights, depth = mesh_render.rasterize(pix[:, :2] / pix[:, 2:], vertices[:, 2], faces,
                                                 H, W)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    expected = 500 * normal[2] / (rays @ normal)
    assert np.all(face >= 0)
    np.testing.assert_allclose(depth, expected, rtol=1e-10)
    # The weights put the interpolated point on the ray: its z is the depth.
    points = np.einsum("hwk,hwkc->hwc", weights, vertices[faces[face]])
    np.testing.assert_allclose(points[..., 2], depth, rtol=1e-10)
    np.testing.assert_allclose(weights.sum(-1), 1.0, atol=1e-12)


def test_box_depth_agrees_with_the_analytic_ray_caster():
    center, half = np.array([5.0, -8.0, 0.0]), np.array([40.0, 25.0, 30.0])
    yaw = 0.4
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    box = trimesh.creation.box(extents=2 * half)
    box.apply_transform(np.block([[rot, center[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
    ext = cam.look_at([150.0, -420.0, 260.0], [0.0, 0.0, 0.0])
    k = np.array([[200.0, 0, W / 2 + 0.4], [0, 200.0, H / 2 - 0.1], [0, 0, 1]])
    depth_mesh, _ = mesh_render.render_mesh_view(_mesh(box), _flat_textures(), _lighting(), k, ext,
                                                 H, W, supersample=1)
    prims = Primitives(kind=np.array([BOX], np.int32), center=center[None].astype(np.float32),
                       rotation=rot.T[None].astype(np.float32),
                       size=half[None].astype(np.float32), active=np.ones(1, np.float32),
                       texture=np.zeros(1, np.int32), tile=np.ones(1, np.float32),
                       uv_offset=np.zeros((1, 2), np.float32), tint=np.ones((1, 3), np.float32))
    depth_rays, _, _ = render_view(prims, k, ext, H, W)
    both = (depth_mesh > 0) & (depth_rays > 0)
    assert both.sum() > 0.2 * H * W
    # Silhouettes may differ by a pixel where a centre lies on an edge; nowhere else.
    assert np.sum((depth_mesh > 0) != (depth_rays > 0)) < 0.02 * H * W
    np.testing.assert_allclose(depth_mesh[both], depth_rays[both], rtol=2e-5)


def test_a_card_above_the_floor_casts_a_shadow_and_supersampling_averages_samples():
    floor = trimesh.Trimesh([[-300, -300, 0], [300, -300, 0], [300, 300, 0], [-300, 300, 0]],
                            [[0, 1, 2], [0, 2, 3]], process=False)
    card = trimesh.Trimesh([[-40, -40, 60], [40, -40, 60], [40, 40, 60], [-40, 40, 60]],
                           [[0, 1, 2], [0, 2, 3]], process=False)
    scene = _mesh(trimesh.util.concatenate([floor, card]))
    # Light from +x, 63 deg up: the card at z = 60 shades the floor's x in [-70, 10].
    lighting = _lighting(key=np.array([1.0, 0.0, 2.0]) / np.sqrt(5.0))
    shadows = mesh_render.ShadowMap(scene, lighting.key_direction)
    lit = shadows.lit(np.array([[0.0, 0.0, 0.0], [-60.0, 0.0, 0.0], [150.0, 0.0, 0.0],
                                [-90.0, 0.0, 0.0], [0.0, 0.0, 60.0]]), np.array([[0, 0, 1.0]] * 5))
    np.testing.assert_array_equal(lit, [0.0, 0.0, 1.0, 1.0, 1.0])
    ext = cam.look_at([0.0, -1.0, 500.0], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    depth, image = mesh_render.render_mesh_view(scene, _flat_textures(), lighting, K, ext, H, W,
                                                supersample=1, shadow_map=shadows)
    centre, corner = (H // 2, W // 2), (2, 2)
    assert abs(depth[centre] - 440.0) < 0.5 and abs(depth[corner] - 500.0) < 1.0
    cos = 2.0 / np.sqrt(5.0)  # Lambert: flat floor and card under the slanted light
    np.testing.assert_allclose(image[centre], 0.5 * cos, rtol=1e-6)  # the lit card
    np.testing.assert_allclose(image[corner], 0.5 * cos, rtol=1e-6)
    # Floor pixels just left of the card lie in its shadow: black (no ambient, no fill).
    shadow_pixel = (np.abs(depth - 500.0) < 2.0) & (image[..., 0] == 0.0)
    assert shadow_pixel.sum() > 4
    _, fine = mesh_render.render_mesh_view(scene, _flat_textures(), lighting, K, ext, H, W,
                                           supersample=3, shadow_map=shadows)
    # Pixels entirely on one surface keep their value; edge pixels mix card and shadow.
    np.testing.assert_allclose(fine[centre], 0.5 * cos, rtol=1e-6)
    assert np.any((fine[..., 0] > 0.05) & (fine[..., 0] < 0.4))


def test_mesh_scenes_are_deterministic_in_range_and_view_consistent():
    scene = mesh_scenes.make_mesh_scene(3, 32, 40, num_views=3, supersample=2)
    again = mesh_scenes.make_mesh_scene(3, 32, 40, num_views=3, supersample=2)
    np.testing.assert_array_equal(scene.images, again.images)
    np.testing.assert_array_equal(scene.depths, again.depths)
    other = mesh_scenes.make_mesh_scene(4, 32, 40, num_views=3, supersample=2)
    assert not np.array_equal(other.depths, scene.depths)
    assert scene.images.shape == (3, 1, 32, 40, 3) and scene.images.dtype == np.uint8
    valid = scene.depths[scene.masks]
    assert valid.min() >= 425.0 and valid.max() <= 905.0 and scene.masks.mean() > 0.3
    # The GT cloud lifted from view 0 reprojects onto view 1's depth map where view 1 sees it.
    vis = cam.point_visibility(scene.points, np.where(scene.masks, scene.depths, 0),
                               scene.intrinsics, scene.extrinsics)
    assert vis[1].mean() > 0.3
    assert len(scene.pairs(2)) == 3
    one_camera = mesh_scenes.make_mesh_scene(3, 32, 40, num_views=3, supersample=2,
                                             shared_camera=True)
    assert np.ptp(one_camera.intrinsics, axis=0).max() == 0  # photos of one camera
    assert np.ptp(scene.intrinsics[:, 0, 0]) > 0  # by default each view its own focal length
    np.testing.assert_array_equal(one_camera.extrinsics, scene.extrinsics)  # the same poses
    with pytest.raises(ValueError, match="another renderer"):
        scene.render(scene.intrinsics[0], scene.extrinsics[0], 32, 40)


def test_mesh_textures_are_not_the_training_atlas():
    from ctmvs_jax.data.textures import SKIMAGE_COLOR, SKIMAGE_GREY

    assert not set(mesh_scenes.PHOTOS) & set(SKIMAGE_COLOR + SKIMAGE_GREY)
    textures = mesh_scenes.mesh_textures()
    assert textures.ndim == 4 and textures.shape[-1] == 3
    assert 0.0 <= textures.min() and textures.max() <= 1.0
    assert len(textures) == len(mesh_scenes.PHOTOS) + 8


def test_the_shipped_checkpoint_does_multi_view_stereo_on_the_other_renderer(tmp_path):
    """The shipped weights never saw this renderer's meshes, shadows, highlights or textures.
    On seed 11 at 128x160 (5 views per depth map) 71.5 % of the GT pixels come within 4 mm
    (seeds 11-16: 54-71 %, mean 66.6 %; its own renderer's held-out scenes: 65.3 %); the
    untrained network gets ~1 %, and a network that had learned its renderer's layout rather
    than matching (the 320-iteration checkpoint of 2026-12-16: 30 % on the demo scene) would
    fail the bound."""
    from ctmvs_jax import demo, weights
    from ctmvs_jax.config import get_preset
    from ctmvs_jax.evaluation import run_evaluation
    from ctmvs_jax.predictor import Predictor

    root = demo.make_demo_scene(tmp_path / "data", seed=11, height=128, width=160, renderer="mesh")
    config = demo.demo_config(root, 128, 160)
    model = get_preset("synthetic").model
    predictor = Predictor(weights.read_weights(demo.demo_checkpoint(), model).variables, model)
    summary = run_evaluation(config, tmp_path / "out", variables=None, predictor=predictor,
                             scans=["scan11"], run_fusion=False, previews=False, progress=False)
    depth = summary["per_scan"]["scan11"]["depth_metrics"]
    assert depth["within_4"] > 60.0, depth


def test_command_line_writes_an_evaluation_data_set(tmp_path, capsys):
    import dataclasses
    import json

    from ctmvs_jax.config import evaluation_config, get_preset
    from ctmvs_jax.data import io
    from ctmvs_jax.evaluation import build_eval_dataset

    assert mesh_scenes.main([str(tmp_path), "--scenes", "1", "--seed", "20", "--height", "64",
                             "--width", "64", "--views", "3", "--shared-camera"]) == 0
    assert json.loads(capsys.readouterr().out)["scenes"] == ["scan21"]
    scan = tmp_path / "scan21"
    assert sorted(p.name for p in (scan / "depth_gt").glob("*.pfm")) == [
        "00000000.pfm", "00000001.pfm", "00000002.pfm"]
    depth, _ = io.read_pfm(scan / "depth_gt" / "00000001.pfm")
    cam_1 = io.read_cam(scan / "cams" / "00000001_cam.txt")
    assert depth.shape == (64, 64) and (depth > 0).mean() > 0.3
    assert cam_1.depth_min == 425.0
    assert (tmp_path / "Points" / "stl" / "stl021_total.ply").is_file()
    config = evaluation_config(get_preset("synthetic"))
    data = dataclasses.replace(config.data, root=str(tmp_path), num_views=3, max_h=64, max_w=64)
    dataset = build_eval_dataset(data, io.read_list(tmp_path / "test.txt"))  # as eval.py
    dataset.validate()  # images, cams, pair.txt as eval.py reads them
    assert len(dataset) == 3

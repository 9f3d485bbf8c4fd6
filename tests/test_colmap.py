"""COLMAP sparse models: text / binary round trips, and the conversion to the MVSNet scene layout
on a synthetic model written from a synthetic scene with known depths (ranges contain the GT,
pair.txt is the data layer's view-selection ranking, the folder loads with the general loader),
the errors of non-pinhole cameras and missing files, and the command line."""

import dataclasses
import json
import logging
import shutil
import struct

import numpy as np
import pytest

from ctmvs_jax.config import DataConfig
from ctmvs_jax.data import cameras as cam
from ctmvs_jax.data import colmap, io, synthetic
from ctmvs_jax.data.datasets import MVSEvalDataset, build_dataset

import colmap_writers as writers

H, W, V = 64, 96, 9
NAMES = [f"frames/view_{v:03d}.{'png' if v % 2 == 0 else 'jpg'}" for v in range(V)]
IDS = [100 - 3 * v for v in range(V)]  # ids in the opposite order of the names


@pytest.fixture(scope="module")
def scene():
    return synthetic.generate_scene(7, H, W, num_views=V, num_lights=1)


@pytest.fixture(scope="module")
def sparse(scene):
    """Sparse points on the GT surface seen by >= 2 views, visibility from the GT depth maps."""
    rng = np.random.default_rng(0)
    points = scene.points[rng.choice(len(scene.points), 3000, replace=False)].astype(np.float64)
    vis = cam.point_visibility(points, np.where(scene.masks, scene.depths, 0), scene.intrinsics,
                               scene.extrinsics)
    keep = vis.sum(0) >= 2
    return points[keep], vis[:, keep]


def make_model(scene, points, vis, **kw):
    return writers.model_from_views(scene.intrinsics, scene.extrinsics, H, W, NAMES, points, vis,
                                   np.full((len(points), 3), 200, np.uint8), image_ids=IDS, **kw)


@pytest.fixture(scope="module")
def setup(scene, sparse, tmp_path_factory):
    base = tmp_path_factory.mktemp("colmap")
    model = make_model(scene, *sparse)
    images = base / "images"
    (images / "frames").mkdir(parents=True)
    for v, name in enumerate(NAMES):
        io.write_image(images / name, scene.images[v, 0], jpeg_quality=100)
    return {"base": base, "model": model, "images": images,
            "txt": writers.write_model(base / "sparse_txt", model, ".txt"),
            "bin": writers.write_model(base / "sparse_bin", model, ".bin")}


@pytest.fixture(scope="module")
def converted(setup):
    out = {}
    for fmt in ("txt", "bin"):
        path = setup["base"] / "scenes" / f"from_{fmt}"
        out[fmt] = colmap.convert(setup[fmt], setup["images"], path)
    return out


# ---------------------------------------------------------------------------------------------- formats

def test_rotation_quaternion_round_trip():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    r = colmap.qvec_to_rotmat(q)
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    np.testing.assert_allclose(colmap.rotmat_to_qvec(r), q, atol=1e-10)
    np.testing.assert_allclose(colmap.qvec_to_rotmat([1, 0, 0, 0]), np.eye(3))


@pytest.mark.parametrize("fmt", ["txt", "bin"])
def test_model_round_trip_is_exact(setup, fmt, tmp_path):
    model = setup["model"]
    back = colmap.read_model(setup[fmt])
    assert back.format == ("text" if fmt == "txt" else "binary")
    assert back.cameras == model.cameras
    assert list(back.images) == list(model.images) and back.images == model.images
    assert back.points == model.points
    assert back.paths["cameras"] == (setup[fmt] / f"cameras.{fmt}").resolve()
    # Writing what was read gives the same bytes.
    again = writers.write_model(tmp_path / "again", back, f".{fmt}")
    for name in ("cameras", "images", "points3D"):
        assert (again / f"{name}.{fmt}").read_bytes() == (setup[fmt] / f"{name}.{fmt}").read_bytes()


def test_model_cameras_match_the_scene(scene, setup):
    model = colmap.read_model(setup["bin"])
    for v, image_id in enumerate(IDS):
        image = model.images[image_id]
        assert image.name == NAMES[v]
        np.testing.assert_allclose(image.extrinsic, scene.extrinsics[v], atol=1e-4)
        k = colmap.pinhole_intrinsic(model.cameras[image.camera_id], half_pixel=True)
        np.testing.assert_allclose(k, scene.intrinsics[v], atol=1e-9)
        # Keypoints are the projections (COLMAP pixels: +0.5) of their 3D points.
        rows = image.point3d_ids - 1
        u, w, _ = cam.project(model.points.xyz[rows], scene.intrinsics[v], scene.extrinsics[v])
        np.testing.assert_allclose(image.xys, np.stack([u, w], -1) + 0.5, atol=1e-6)


def test_text_and_binary_format_errors(setup, tmp_path):
    bad = tmp_path / "cameras.txt"
    bad.write_text("# comment\n1 PINHOLE 96 64 100 100 48\n")
    with pytest.raises(io.MVSFormatError, match=r"cameras.txt:2: expected 4 parameters for a PINHOLE"):
        colmap.read_cameras_text(bad)
    bad.write_text("1 WEIRD 96 64 100\n")
    with pytest.raises(io.MVSFormatError, match="unknown camera model 'WEIRD'"):
        colmap.read_cameras_text(bad)
    data = (setup["bin"] / "points3D.bin").read_bytes()
    cut = tmp_path / "points3D.bin"
    cut.write_bytes(data[:-5])
    with pytest.raises(io.MVSFormatError, match=r"points3D.bin: truncated at byte \d+: expected point"):
        colmap.read_points3d_binary(cut)
    images = tmp_path / "images.txt"
    images.write_text("1 1 0 0 0 0 0 0 1 a.png\n1.0 2.0\n")
    with pytest.raises(io.MVSFormatError, match=r"images.txt:2: expected 'X Y POINT3D_ID' triples"):
        colmap.read_images_text(images)
    # An image without keypoints has an empty second line (kept, not skipped).
    images.write_text("1 1 0 0 0 0 0 0 1 a.png\n\n2 1 0 0 0 0 0 1 1 b.png\n3 4 -1\n")
    parsed = colmap.read_images_text(images)
    assert len(parsed[1].xys) == 0 and parsed[2].point3d_ids.tolist() == [-1]



@pytest.mark.parametrize("encode", [lambda t: b"\xef\xbb\xbf" + t.encode(),
                                    lambda t: t.encode("utf-16"),
                                    lambda t: t.replace("\n# ", "\n  # ").encode()],
                         ids=["utf8-bom", "utf16-bom", "indented-comment"])
def test_text_models_as_other_tools_write_them(setup, encode, tmp_path):
    """Windows tools' byte-order marks and indented comments (COLMAP skips those too)."""
    for name in colmap.MODEL_FILES:
        text = (setup["txt"] / f"{name}.txt").read_text(encoding="utf-8")
        (tmp_path / f"{name}.txt").write_bytes(encode(text))
    back = colmap.read_model(tmp_path)
    assert back.cameras == setup["model"].cameras and back.images == setup["model"].images
    assert back.points == setup["model"].points


def test_image_names_keep_their_inner_spaces(tmp_path):
    images = tmp_path / "images.txt"
    images.write_text("1 1 0 0 0 0 0 0 1 sub dir/my  photo 1.png  \r\n\r\n")
    assert colmap.read_images_text(images)[1].name == "sub dir/my  photo 1.png"
    images.write_text("1 1 0 0 0 0 0 0 1 a.png\n2 1 0 0 0 0 0 0 1 b c.png\n")  # no POINTS2D lines
    with pytest.raises(io.MVSFormatError, match=r"images.txt:2: expected 'X Y POINT3D_ID' triples "
                                                r"for image 1 .*\(each image line is followed by"):
        colmap.read_images_text(images)
    images.write_text("1 1 0 0 0 0 0 0 1 a.png\n2 1 0 0 0 0 0 0 1 b.png\n")  # 10 fields
    with pytest.raises(io.MVSFormatError, match=r"images.txt:2: .*each image line is followed by"):
        colmap.read_images_text(images)


def test_invalid_models_name_the_file_and_what_was_expected(tmp_path):
    bad = tmp_path / "points3D.bin"
    bad.write_bytes(b"# 3D point list with one line of data per point:\n")  # text saved as .bin
    with pytest.raises(io.MVSFormatError, match=r"points3D.bin: the header says \d+ points, but "
                                                r"the 41 bytes after it hold at most 0"):
        colmap.read_points3d_binary(bad)
    images = tmp_path / "images.txt"
    images.write_text("1 1 0 0 0 0 0 0 1 a.png\n\n1 1 0 0 0 0 0 0 1 b.png\n\n")
    with pytest.raises(io.MVSFormatError, match=r"images.txt:3: image id 1 appears twice"):
        colmap.read_images_text(images)
    images.write_text("1 0 0 0 0 0 0 0 1 a.png\n\n")
    with pytest.raises(io.MVSFormatError, match=r"images.txt:1: image 1: expected a finite pose "
                                                r"with a non-zero quaternion"):
        colmap.read_images_text(images)
    points = tmp_path / "points3D.txt"
    points.write_text("7 0 0 1 1 2 3 0.5\n7 0 0 2 1 2 3 0.5\n")
    with pytest.raises(io.MVSFormatError, match=r"points3D.txt: point3D id 7 appears 2 times"):
        colmap.read_points3d_text(points)
    camera = colmap.ColmapCamera(4, "PINHOLE", W, H, [0, 100, 48, 32])
    with pytest.raises(ValueError, match=r"camera 4 in .*cameras.txt \(PINHOLE\): expected finite "
                                         r"positive focal lengths.*fx 0.0"):
        colmap.pinhole_intrinsic(camera, tmp_path / "cameras.txt")


def test_camera_models_of_colmap_3_12(tmp_path):
    """Ids 12-17 (pycolmap / COLMAP 3.12+): exact pinholes when distortion-free, else refused."""
    models = [(12, [100, 48, 32, 0]), (13, [100, 110, 48, 32, 0]), (16, [100, 110, 48, 32, 0, 1.3]),
              (13, [100, 110, 48, 32, 0.1]), (14, [100, 48, 32]), (15, [100, 110, 48, 32]),
              (17, [96, 64])]
    data = struct.pack("<Q", len(models)) + b"".join(
        struct.pack("<iiQQ", k, model_id, W, H) + np.array(params, "<f8").tobytes()
        for k, (model_id, params) in enumerate(models))
    (tmp_path / "cameras.bin").write_bytes(data)
    cameras = colmap.read_cameras_binary(tmp_path / "cameras.bin")
    assert [c.model for c in cameras.values()] == ["SIMPLE_DIVISION", "DIVISION", "EUCM", "DIVISION",
                                                  "SIMPLE_FISHEYE", "FISHEYE", "EQUIRECTANGULAR"]
    np.testing.assert_allclose(colmap.pinhole_intrinsic(cameras[0]), [[100, 0, 47.5], [0, 100, 31.5], [0, 0, 1]])
    for k in (1, 2):
        np.testing.assert_allclose(colmap.pinhole_intrinsic(cameras[k]),
                                   [[100, 0, 47.5], [0, 110, 31.5], [0, 0, 1]])
    for k, what in ((3, r"distortion parameters \[0.1\]"), (4, "fisheye or spherical"),
                    (6, "fisheye or spherical")):
        with pytest.raises(colmap.UnsupportedCameraError, match=f"camera {k} .*{what}.*image_undistorter"):
            colmap.pinhole_intrinsic(cameras[k])


def test_pycolmap_written_rig_model_reads_as_pycolmap_has_it(tmp_path):
    """A COLMAP 3.12+ model (two rigs of two cameras: rigs/frames files beside the three) written
    by pycolmap, binary and text: every camera, pose, keypoint and track as pycolmap has them."""
    pycolmap = pytest.importorskip("pycolmap")
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 2, 2, 3
    options.num_points3D, options.camera_model_id = 50, pycolmap.CameraModelId.PINHOLE
    options.camera_params = [100.0, 110.0, 48.0, 32.0]
    rec = pycolmap.synthesize_dataset(options)
    for kind in ("binary", "text"):
        (tmp_path / kind).mkdir()
        getattr(rec, f"write_{kind}")(str(tmp_path / kind))
        assert (tmp_path / kind / ("rigs.bin" if kind == "binary" else "rigs.txt")).is_file()
        model = colmap.read_model(tmp_path / kind)
        assert {i: (c.model, c.width, c.height, c.params.tolist()) for i, c in model.cameras.items()} \
            == {i: (c.model.name, c.width, c.height, c.params.tolist()) for i, c in rec.cameras.items()}
        assert sorted(model.images) == sorted(rec.images)
        for image_id, image in rec.images.items():
            ours = model.images[image_id]
            assert (ours.name, ours.camera_id) == (image.name, image.camera_id)
            np.testing.assert_allclose(ours.extrinsic[:3], image.cam_from_world().matrix(), atol=1e-12)
            assert ours.point3d_ids.tolist() == [p.point3D_id if p.has_point3D() else -1
                                                 for p in image.points2D]
        pts = model.points
        for row, point_id in enumerate(pts.ids):
            point = rec.points3D[int(point_id)]
            np.testing.assert_array_equal(pts.xyz[row], point.xyz)
            a, b = pts.track_offsets[row:row + 2]
            assert list(zip(pts.track_image_ids[a:b], pts.track_point2d_idx[a:b])) == \
                [(e.image_id, e.point2D_idx) for e in point.track.elements]


# ---------------------------------------------------------------------------------------------- conversion

def test_output_layout_and_cams(scene, setup, converted):
    result = converted["txt"]
    out = result.out
    assert result.names == NAMES and result.image_ids == IDS
    assert (out / "image_names.txt").read_text().splitlines() == NAMES
    meta = json.loads((out / "colmap_views.json").read_text())
    assert [m["image_id"] for m in meta["views"]] == IDS and meta["model_format"] == "text"
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"{v:08d}.jpg" for v in range(V)]
    # JPEG sources are copied byte for byte.
    assert (out / "images" / "00000001.jpg").read_bytes() == (setup["images"] / NAMES[1]).read_bytes()
    assert not list(out.parent.glob(".*tmp-*"))  # the temp folder was renamed
    for v in range(V):
        c = io.read_cam(out / "cams" / f"{v:08d}_cam.txt")
        np.testing.assert_allclose(c.extrinsic, scene.extrinsics[v], atol=1e-4)
        np.testing.assert_allclose(c.intrinsic, scene.intrinsics[v], rtol=1e-6)
        assert c.num_depth == 192 and c.depth_max is not None
        assert c.depth_min == pytest.approx(result.depth_min[v])
        assert c.depth_max == pytest.approx(result.depth_max[v])
        assert c.depth_interval == pytest.approx((c.depth_max - c.depth_min) / 191)
    # Text and binary models give the same scene.
    other = converted["bin"].out
    for rel in ["pair.txt", *[f"cams/{v:08d}_cam.txt" for v in range(V)]]:
        assert (out / rel).read_text() == (other / rel).read_text()


@pytest.mark.parametrize("fmt", ["txt", "bin"])
def test_depth_ranges_contain_the_true_depths(scene, converted, fmt):
    result = converted[fmt]
    assert not result.fallback.any() and (result.num_points >= 100).all()
    for v in range(V):
        gt = scene.depths[v][scene.masks[v]]
        lo, hi = result.depth_min[v], result.depth_max[v]
        assert 0 < lo < gt.min() * 1.02 and hi > gt.max() * 0.98
        inside = np.mean((gt >= lo) & (gt <= hi))
        assert inside >= 0.99, (v, inside, lo, hi, gt.min(), gt.max())
        assert hi - lo < 2.0 * (gt.max() - gt.min()) + 0.25 * gt.max()  # not absurdly wide


def test_depth_range_is_percentiles_with_margin(converted, scene, sparse):
    points, vis = sparse
    result = converted["bin"]
    for v in (0, 4):
        _, _, z = cam.project(points[vis[v]], scene.intrinsics[v], scene.extrinsics[v])
        lo, hi = np.percentile(z, [1, 99])
        assert result.depth_min[v] == pytest.approx(lo * 0.9, rel=1e-5)
        assert result.depth_max[v] == pytest.approx(hi * 1.1, rel=1e-5)


def test_pair_is_the_view_selection_ranking(scene, sparse, converted):
    points, vis = sparse
    centers = cam.camera_centers(scene.extrinsics)
    expected = cam.select_views(cam.view_selection_scores(points, vis, centers), 10, centers)
    pairs = io.read_pair(converted["txt"].out / "pair.txt")
    assert len(pairs) == V
    for (ref, srcs, scores), (eref, esrcs, escores) in zip(pairs, expected):
        assert ref == eref and srcs == esrcs
        np.testing.assert_allclose(scores, escores, rtol=1e-6)
    # Chunking the points does not change the sum.
    chunked = colmap.view_selection(points, *np.nonzero(vis), cam.camera_centers(scene.extrinsics),
                                    chunk_points=100)
    np.testing.assert_allclose(chunked, cam.view_selection_scores(
        points, vis, cam.camera_centers(scene.extrinsics)), rtol=1e-9)


def test_converted_scene_loads_with_the_general_loader(scene, converted, setup):
    out = converted["bin"].out
    config = DataConfig(dataset="general", root=str(out.parent), num_views=5, interval_scale=1.0,
                        max_h=H, max_w=W)
    ds = build_dataset(config, "test", scans=[out.name])
    assert isinstance(ds, MVSEvalDataset) and len(ds) == V
    pairs = io.read_pair(out / "pair.txt")
    model = setup["model"]
    for index in (0, 5):
        sample = ds[index]
        views = sample["view_ids"].tolist()
        assert views == [index, *pairs[index][1][:4]]
        assert sample["images"].shape == (5, 3, H, W)
        imgs = sample["images"].transpose(0, 2, 3, 1)
        written = np.stack([io.read_image(out / "images" / f"{v:08d}.jpg") for v in views])
        np.testing.assert_array_equal(imgs, written)  # no resize at 64x96
        # The JPEG (4:2:0) of the right originals: ~0.023 (another view's would be ~0.12).
        assert np.abs(imgs - scene.images[views, 0] / 255.0).mean() < 0.04
        proj = sample["proj_matrices"]["stage3"]
        np.testing.assert_allclose(proj[:, 0], scene.extrinsics[views], atol=1e-4)
        np.testing.assert_allclose(proj[:, 1, :3, :3], scene.intrinsics[views], rtol=1e-6)
        # The COLMAP keypoints are where the loader's matrices project the 3D points (- 0.5).
        for n, v in enumerate(views):
            image = model.images[IDS[v]]
            u, w, _ = cam.project(model.points.xyz[image.point3d_ids - 1], proj[n, 1, :3, :3], proj[n, 0])
            np.testing.assert_allclose(np.stack([u, w], -1), image.xys - 0.5, atol=2e-3)
        d = sample["depth_values"]
        assert len(d) == 192
        assert d[0] == pytest.approx(converted["bin"].depth_min[index], rel=1e-6)
        assert d[-1] == pytest.approx(converted["bin"].depth_max[index], rel=1e-5)


def test_sparse_view_falls_back_to_the_global_range(scene, sparse, setup, tmp_path, caplog):
    points, vis = sparse
    vis = vis.copy()
    vis[4] = False
    vis[4, :5] = True  # five points: fewer than min_points
    keep = vis.sum(0) >= 1
    model = make_model(scene, points[keep], vis[:, keep])
    sparse_dir = writers.write_model(tmp_path / "sparse", model, ".txt")
    with caplog.at_level(logging.WARNING, logger="ctmvs_jax.data.colmap"):
        result = colmap.convert(sparse_dir, setup["images"], tmp_path / "out", min_points=20)
    assert result.fallback.tolist() == [v == 4 for v in range(V)] and result.num_points[4] == 5
    assert any(NAMES[4] in r.getMessage() and "global depth range" in r.getMessage()
               for r in caplog.records)
    view, point = colmap.observations(model, IDS)
    depths = colmap.observation_depths(model.points.xyz, scene.extrinsics, view, point)
    lo, hi = np.percentile(depths, [1, 99])
    assert result.depth_min[4] == pytest.approx(lo * 0.9) and result.depth_max[4] == pytest.approx(hi * 1.1)
    gt = scene.depths[4][scene.masks[4]]
    assert np.mean((gt >= result.depth_min[4]) & (gt <= result.depth_max[4])) >= 0.99


def test_model_without_points_in_front_is_refused_naming_points3d(scene, setup, tmp_path):
    empty = dataclasses.replace(setup["model"], points=colmap.Points3D.empty())
    sparse_dir = writers.write_model(tmp_path / "sparse", empty, ".bin")
    with pytest.raises(ValueError, match=r"points3D.bin: 0 3D points.*none in front.*"
                                         r"point_triangulator"):
        colmap.convert(sparse_dir, setup["images"], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_views_seeing_their_points_behind_them_are_named(caplog):
    depths = np.array([5.0, 6.0, -5.0, -6.0, 7.0, np.nan, np.inf])
    view = np.array([0, 0, 1, 1, 1, 0, 0])
    with caplog.at_level(logging.WARNING, logger="ctmvs_jax.data.colmap"):
        colmap.check_observations(depths, view, ["a.png", "b.png"], "points3D.bin", 4)
    [record] = caplog.records
    assert "1 image(s)" in record.getMessage() and "b.png" in record.getMessage()
    assert "a.png" not in record.getMessage() and "camera-to-world" in record.getMessage()
    lo, hi, _, counts = colmap.depth_ranges(depths, view, 2, min_points=1)
    assert np.isfinite(hi).all() and counts.tolist() == [2, 1]  # NaN / inf depths ignored


def test_far_world_origin_warns_of_float32_rounding(scene, setup, tmp_path, caplog):
    """Geo-referenced coordinates (origin ~1e6 away): the float32 cams' rounding is warned of."""
    model, offset = setup["model"], np.array([4.5e5, 5.2e6, 30.0])
    images = {i: dataclasses.replace(im, tvec=im.tvec - colmap.qvec_to_rotmat(im.qvec) @ offset)
              for i, im in model.images.items()}
    points = dataclasses.replace(model.points, xyz=model.points.xyz + offset)
    far = dataclasses.replace(model, images=images, points=points)
    sparse_dir = writers.write_model(tmp_path / "sparse", far, ".bin")
    with caplog.at_level(logging.WARNING, logger="ctmvs_jax.data.colmap"):
        result = colmap.convert(sparse_dir, setup["images"], tmp_path / "out")
    assert any("float32" in r.getMessage() and "model_transformer" in r.getMessage()
               for r in caplog.records)
    ext = np.stack([far.images[i].extrinsic for i in result.image_ids])
    k = np.stack([scene.intrinsics[IDS.index(i)] for i in result.image_ids])
    bound = colmap.float32_pixel_error(k, ext, result.depth_min)
    local = np.stack([model.images[i].extrinsic for i in result.image_ids])
    near = colmap.float32_pixel_error(k, local, result.depth_min)
    assert bound.min() > 0.1 and near.max() < 1e-3
    # The bound is of the order of what float32 actually costs the points of view 0.
    x = points.xyz[:50]
    u64 = np.stack(cam.project(x, k[0], ext[0])[:2], -1)
    u32 = np.stack(cam.project(x, k[0], ext[0].astype(np.float32).astype(np.float64))[:2], -1)
    assert 0.05 * bound[0] < np.abs(u64 - u32).max() < 2 * bound[0]


def test_depth_ranges_options_and_clipping():
    depths = np.concatenate([np.linspace(10, 20, 101), np.linspace(1, 2, 101)])
    view = np.repeat([0, 1], 101)
    lo, hi, fallback, counts = colmap.depth_ranges(depths, view, 3, (0, 100), 0.2, min_points=50)
    np.testing.assert_allclose([lo[0], hi[0], lo[1], hi[1]], [8, 24, 0.8, 2.4])
    assert fallback.tolist() == [False, False, True] and counts.tolist() == [101, 101, 0]
    np.testing.assert_allclose([lo[2], hi[2]], [0.8, 24])
    lo, hi, _, _ = colmap.depth_ranges(depths, view, 2, (0, 100), margin=1.5, min_points=1)
    assert (lo > 0).all() and (lo < hi).all()
    with pytest.raises(ValueError, match="percentiles"):
        colmap.depth_ranges(depths, view, 2, (99, 1))
    with pytest.raises(ValueError, match="in front of any camera"):
        colmap.depth_ranges(-depths, view, 2)


def test_isolated_depth_tails_are_dropped_but_skewed_spreads_kept():
    rng = np.random.default_rng(3)
    core = rng.uniform(450, 900, 200)
    strays = np.array([5000.0, 5200.0, 5800.0, 60.0])  # wrong matches: far and near strays
    depths = np.concatenate([core, strays])
    view = np.zeros(len(depths), np.int64)
    lo, hi, _, _ = colmap.depth_ranges(depths, view, 1, (0, 100), margin=0.0)
    assert lo == pytest.approx(core.min()) and hi == pytest.approx(core.max())
    lo, hi, _, _ = colmap.depth_ranges(depths, view, 1, (0, 100), margin=0.0, outlier_tail=0)
    assert lo == pytest.approx(60.0) and hi == pytest.approx(5800.0)
    # A continuous skewed spread (a few near points in front, no gap) is kept whole.
    skewed = np.concatenate([rng.uniform(600, 900, 190), np.linspace(300, 600, 10)])
    lo, hi, _, _ = colmap.depth_ranges(skewed, np.zeros(200, np.int64), 1, (0, 100), margin=0.0)
    assert lo == pytest.approx(300.0) and hi == pytest.approx(skewed.max())
    # More strays than the tail fraction: kept (a wide range rather than a cut surface).
    many = np.concatenate([core, np.full(40, 5000.0)])
    _, hi, _, _ = colmap.depth_ranges(many, np.zeros(len(many), np.int64), 1, (0, 100), margin=0.0)
    assert hi == pytest.approx(5000.0)


def test_metric_scale_from_two_cameras(scene, setup, converted, tmp_path):
    centers = cam.camera_centers(scene.extrinsics.astype(np.float64))
    current = np.linalg.norm(centers[0] - centers[3])
    result = colmap.convert(setup["bin"], setup["images"], tmp_path / "metric",
                            scale_from_cameras=(NAMES[0], NAMES[3], 2.5 * current))
    assert result.scale == pytest.approx(2.5, rel=1e-6)
    cams = [io.read_cam(tmp_path / "metric" / "cams" / f"{v:08d}_cam.txt") for v in range(V)]
    scaled = cam.camera_centers(np.stack([c.extrinsic for c in cams]).astype(np.float64))
    assert np.linalg.norm(scaled[0] - scaled[3]) == pytest.approx(2.5 * current, rel=1e-5)
    np.testing.assert_allclose(scaled, 2.5 * centers, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(result.depth_min, 2.5 * converted["bin"].depth_min, rtol=1e-6)
    np.testing.assert_allclose(result.depth_max, 2.5 * converted["bin"].depth_max, rtol=1e-6)
    np.testing.assert_allclose(cams[1].intrinsic, scene.intrinsics[1], rtol=1e-6)  # K unchanged
    settings = json.loads((tmp_path / "metric" / "colmap_views.json").read_text())["settings"]
    assert settings["scale"] == pytest.approx(2.5, rel=1e-6)
    with pytest.raises(ValueError, match="'nope.png' not registered"):
        colmap.convert(setup["bin"], setup["images"], tmp_path / "bad",
                       scale_from_cameras=("nope.png", NAMES[3], 1.0))
    with pytest.raises(ValueError, match="positive distance"):
        colmap.convert(setup["bin"], setup["images"], tmp_path / "bad",
                       scale_from_cameras=(NAMES[0], NAMES[3], 0.0))
    assert not (tmp_path / "bad").exists()


# ---------------------------------------------------------------------------------------------- errors

@pytest.mark.parametrize("fmt", [".txt", ".bin"])
def test_non_pinhole_camera_is_a_clear_error(setup, fmt, tmp_path):
    model = dataclasses.replace(setup["model"], cameras=dict(setup["model"].cameras))
    c = model.cameras[3]
    fx, fy, cx, cy = c.params
    model.cameras[3] = colmap.ColmapCamera(3, "OPENCV", W, H, [fx, fy, cx, cy, 0.1, 0, 0, 0])
    sparse_dir = writers.write_model(tmp_path / "sparse", model, fmt)
    with pytest.raises(colmap.UnsupportedCameraError) as info:
        colmap.convert(sparse_dir, setup["images"], tmp_path / "out")
    message = str(info.value)
    for part in ("camera 3", "OPENCV", str((sparse_dir / f"cameras{fmt}").resolve()),
                 "colmap image_undistorter", "PINHOLE"):
        assert part in message, (part, message)
    assert not (tmp_path / "out").exists()


def test_pinhole_equivalent_models():
    pin = colmap.pinhole_intrinsic(colmap.ColmapCamera(1, "PINHOLE", W, H, [100, 110, 48, 32]))
    np.testing.assert_allclose(pin, [[100, 0, 47.5], [0, 110, 31.5], [0, 0, 1]])
    simple = colmap.ColmapCamera(1, "SIMPLE_PINHOLE", W, H, [100, 48, 32])
    np.testing.assert_allclose(colmap.pinhole_intrinsic(simple, half_pixel=False),
                               [[100, 0, 48], [0, 100, 32], [0, 0, 1]])
    zero = colmap.ColmapCamera(1, "OPENCV", W, H, [100, 110, 48, 32, 0, 0, 0, 0])
    np.testing.assert_allclose(colmap.pinhole_intrinsic(zero), pin)
    radial = colmap.ColmapCamera(2, "SIMPLE_RADIAL", W, H, [100, 48, 32, 0.0])
    np.testing.assert_allclose(colmap.pinhole_intrinsic(radial)[0], [100, 0, 47.5])
    fisheye = colmap.ColmapCamera(5, "OPENCV_FISHEYE", W, H, [100, 110, 48, 32, 0, 0, 0, 0])
    with pytest.raises(colmap.UnsupportedCameraError, match="camera 5 .*OPENCV_FISHEYE with a fisheye"):
        colmap.pinhole_intrinsic(fisheye)


def test_missing_files_name_the_full_path(setup, tmp_path):
    sparse_dir = tmp_path / "sparse"
    shutil.copytree(setup["txt"], sparse_dir)
    (sparse_dir / "points3D.txt").unlink()
    with pytest.raises(FileNotFoundError) as info:
        colmap.convert(sparse_dir, setup["images"], tmp_path / "out")
    assert str((sparse_dir / "points3D.txt").resolve()) in str(info.value)
    with pytest.raises(FileNotFoundError) as info:
        colmap.read_model(tmp_path / "nothing")
    assert str((tmp_path / "nothing" / "cameras.bin").resolve()) in str(info.value)
    assert str((tmp_path / "nothing" / "points3D.txt").resolve()) in str(info.value)
    # A missing image: full path, and nothing is left behind.
    images = tmp_path / "images"
    shutil.copytree(setup["images"], images)
    (images / NAMES[6]).unlink()
    with pytest.raises(FileNotFoundError) as info:
        colmap.convert(setup["txt"], images, tmp_path / "out")
    assert str((images / NAMES[6]).resolve()) in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["images", "sparse"]


def test_image_paths_windows_separators_and_all_missing_at_once(tmp_path):
    (tmp_path / "cam0").mkdir()
    (tmp_path / "cam0" / "0001.png").write_bytes(b"")
    (tmp_path / "a b.png").write_bytes(b"")
    assert colmap.image_paths(tmp_path, ["cam0\\0001.png", "a b.png"]) == [
        tmp_path / "cam0" / "0001.png", tmp_path / "a b.png"]
    with pytest.raises(FileNotFoundError, match=r"missing image\(s\): 4 of the 5 .*cam1/x.png, "
                                                r".*y.png, .*z.png \.\.\."):
        colmap.image_paths(tmp_path, ["a b.png", "cam1/x.png", "y.png", "z.png", "w.png"])


def test_wrong_image_size_is_a_clear_error(setup, tmp_path):
    images = tmp_path / "images"
    shutil.copytree(setup["images"], images)
    io.write_image(images / NAMES[2], np.zeros((H + 1, W, 3), np.uint8))
    with pytest.raises(io.MVSFormatError, match=rf"view_002.png: expected {W}x{H} \(camera 3's"):
        colmap.convert(setup["txt"], images, tmp_path / "out")


def test_existing_output_is_not_overwritten_unless_asked(setup, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        colmap.convert(setup["txt"], setup["images"], out)
    assert (out / "keep.txt").read_text() == "mine"
    colmap.convert(setup["txt"], setup["images"], out, overwrite=True)
    assert not (out / "keep.txt").exists() and (out / "pair.txt").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    with pytest.raises(ValueError, match="contains the input"):
        colmap.convert(setup["txt"], setup["images"], setup["images"].parent, overwrite=True)
    empty = tmp_path / "empty"
    empty.mkdir()
    colmap.convert(setup["bin"], setup["images"], empty, max_sources=3)
    assert all(len(s) == 3 for _, s, _ in io.read_pair(empty / "pair.txt"))


# ---------------------------------------------------------------------------------------------- CLI

def test_command_line(setup, tmp_path, capsys):
    out = tmp_path / "scene"
    rc = colmap.main([str(setup["bin"]), str(setup["images"]), str(out), "--num-depth", "64",
                      "--percentiles", "5", "95", "--margin", "0.2", "--max-sources", "4",
                      "--keep-principal-point"])
    assert rc == 0
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert summary.startswith(f"colmap -> mvsnet: {V} views (binary model") and str(out) in summary
    c = io.read_cam(out / "cams" / "00000000_cam.txt")
    assert c.num_depth == 64
    assert c.intrinsic[0, 2] == pytest.approx(setup["model"].cameras[1].params[2])  # no -0.5 shift
    assert all(len(s) == 4 for _, s, _ in io.read_pair(out / "pair.txt"))
    settings = json.loads((out / "colmap_views.json").read_text())["settings"]
    assert settings["percentiles"] == [5.0, 95.0] and settings["margin"] == 0.2
    # Refuses a non-empty OUT with a message, replaces it with --overwrite.
    assert colmap.main([str(setup["bin"]), str(setup["images"]), str(out)]) == 2
    err = capsys.readouterr().err
    assert "--overwrite" in err and len(err.strip().splitlines()) == 1
    assert colmap.main([str(setup["txt"]), str(setup["images"]), str(out), "--overwrite"]) == 0
    with pytest.raises(SystemExit) as info:
        colmap.main(["--help"])
    assert info.value.code == 0
    assert "image_undistorter" in capsys.readouterr().out


def test_command_line_named_spelling_and_usage_errors(setup, tmp_path, capsys):
    out = tmp_path / "scene"
    assert colmap.main(["--sparse", str(setup["txt"]), "--images", str(setup["images"]), "--out",
                        str(out), "--scale-from-cameras", NAMES[0], NAMES[1], "10"]) == 0
    assert "world scaled by" in capsys.readouterr().out.strip().splitlines()[-1]
    settings = json.loads((out / "colmap_views.json").read_text())["settings"]
    assert settings["scale_from_cameras"] == [NAMES[0], NAMES[1], 10.0]
    for argv in ([str(setup["txt"]), str(setup["images"])],  # two positionals
                 ["--images", str(setup["images"])],  # no --out
                 [str(setup["txt"]), str(setup["images"]), str(out), "--out", str(out)],
                 ["--images", "x", "--out", "y", "--scale-from-cameras", "a", "b", "far"]):
        with pytest.raises(SystemExit) as info:
            colmap.main(argv)
        assert info.value.code == 2
        assert "error:" in capsys.readouterr().err


def test_command_line_passes_the_sfm_options(tmp_path, monkeypatch, capsys):
    """The photos route hands its SfM options to ``reconstruct`` (replaced here: no pycolmap)."""
    calls = []

    def fake_reconstruct(images, out, **options):
        calls.append(options)
        raise colmap.SfmError("stopped by the test")

    monkeypatch.setattr(colmap.cli, "reconstruct", fake_reconstruct)
    photos = ["--images", str(tmp_path), "--out", str(tmp_path.parent / "scene")]
    assert colmap.main(photos) == 2
    assert colmap.main(photos + ["--no-guided-matching", "--peak-threshold", "0.01"]) == 2
    assert colmap.main(photos + ["--camera-mode", "per-image"]) == 2
    assert "stopped by the test" in capsys.readouterr().err
    options = [(call["guided_matching"], call["peak_threshold"], call["camera_mode"])
               for call in calls]
    assert options == [(True, colmap.PEAK_THRESHOLD, "single"), (False, 0.01, "single"),
                       (True, colmap.PEAK_THRESHOLD, "per-image")]
    with pytest.raises(SystemExit):  # argparse: not one of the modes
        colmap.main(photos + ["--camera-mode", "per-camera"])
    assert "invalid choice: 'per-camera'" in capsys.readouterr().err
    assert list(colmap.CAMERA_MODES) == ["single", "per-image", "per-folder"]

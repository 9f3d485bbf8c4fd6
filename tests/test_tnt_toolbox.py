"""Tests of ctmvs_jax.metrics.tnt_toolbox: the official T&T protocol (readers, crop, similarity,
RANSAC, ICP, the whole protocol on a synthetic scene) and its wiring into the evaluation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ctmvs_jax.metrics import tnt_toolbox as tb
from ctmvs_jax.ply import write_ply


def rotation(axis, angle):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def similarity(scale, rot, trans):
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = scale * rot, trans
    return out


def surfaces(rng, n):
    """Random points on a ground square, two walls and a sphere (GT-frame units)."""
    ground = np.c_[rng.uniform(-1.5, 1.5, (n, 2)), np.zeros(n)]
    a, b = rng.uniform(0, 1, (2, n // 3, 2))
    wall1 = np.c_[np.full(n // 3, -1.0), a[:, 0] * 2 - 1, a[:, 1]]
    wall2 = np.c_[b[:, 0] * 2 - 1, np.full(n // 3, 1.0), b[:, 1]]
    d = rng.normal(size=(n // 4, 3))
    sphere = 0.3 * d / np.linalg.norm(d, axis=1, keepdims=True) + [0.3, -0.2, 0.4]
    return np.concatenate([ground, wall1, wall2, sphere])


POLYGON = [[-1.2, -1.2, 0], [1.2, -1.2, 0], [1.3, 0.2, 0], [1.2, 1.2, 0], [-1.2, 1.2, 0]]


def crop_json(polygon=POLYGON, axis="Z", lo=-0.1, hi=0.9, **drop):
    data = {"class_name": "SelectionPolygonVolume", "orthogonal_axis": axis, "axis_min": lo,
            "axis_max": hi, "bounding_polygon": polygon, "version_major": 1, "version_minor": 0}
    return {k: v for k, v in data.items() if k not in drop}


# --------------------------------------------------------------------------------------------
# readers and the crop
# --------------------------------------------------------------------------------------------


def test_crop_volume_reader_and_polygon_crop(tmp_path):
    path = tmp_path / "Barn.json"
    path.write_text(json.dumps(crop_json([[0, 0, 5], [2, 0, 5], [2, 1, 5], [1, 1, 5], [1, 2, 5],
                                          [0, 2, 5]], axis="Z", lo=-1.0, hi=1.0)))
    vol = tb.read_crop_volume(path)
    assert vol.orthogonal_axis == "Z" and (vol.axis_min, vol.axis_max) == (-1.0, 1.0)
    pts = np.array([[0.5, 0.5, 0.0],    # inside the L
                    [1.5, 0.5, 0.9],    # inside, lower arm
                    [1.5, 1.5, 0.0],    # in the bounding box but in the L's notch: outside
                    [0.5, 1.5, 1.0],    # on axis_max: inside (inclusive)
                    [0.5, 1.5, -1.0],   # on axis_min: inside
                    [0.5, 1.5, 1.0 + 1e-9], [0.5, 0.5, -1.0 - 1e-9],   # just beyond
                    [3.0, 0.5, 0.0], [-0.1, 0.5, 0.0]])               # beside the polygon
    np.testing.assert_array_equal(vol.contains(pts), [1, 1, 0, 1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(vol.crop(pts), pts[[0, 1, 3, 4]])
    # orthogonal Y: the polygon test on (x, z), the polygon's y ignored
    path.write_text(json.dumps(crop_json([[0, 7, 0], [1, 7, 0], [1, -7, 1], [0, 7, 1]],
                                         axis="Y", lo=0.0, hi=2.0)))
    vol = tb.read_crop_volume(path)
    np.testing.assert_array_equal(vol.contains([[0.5, 1.0, 0.5], [0.5, 2.5, 0.5],
                                                [0.5, 1.0, 1.5], [0.5, 0.0, 0.5]]), [1, 0, 0, 1])


def test_alignment_and_trajectory_readers(tmp_path):
    trans = similarity(2.0, rotation([1, 2, 3], 0.3), [1, -2, 3])
    np.savetxt(tmp_path / "Barn_trans.txt", trans)
    np.testing.assert_allclose(tb.read_alignment(tmp_path / "Barn_trans.txt"), trans)
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, :3] = [rotation([0, 0, 1], a) for a in (0.1, 0.2, 0.3)]
    poses[:, :3, 3] = [[1, 2, 3], [4, 5, 6], [-7, 8.5, 9e-3]]
    tb.write_trajectory(tmp_path / "ours.log", poses)
    np.testing.assert_allclose(tb.read_trajectory(tmp_path / "ours.log"), poses, atol=1e-11)
    # the toolbox's own layout: tabs, blank lines, a trailing newline missing
    text = "0 0 2\n1\t0\t0\t5\n0 1 0 6\n0 0 1 7\n0 0 0 1\n\n1 1 2\n" + "1 0 0 0\n0 1 0 0\n" \
           "0 0 1 -1.5e2\n0 0 0 1"
    (tmp_path / "Barn_COLMAP_SfM.log").write_text(text)
    traj = tb.read_trajectory(tmp_path / "Barn_COLMAP_SfM.log")
    assert traj.shape == (2, 4, 4)
    np.testing.assert_allclose(tb.camera_centres(traj), [[5, 6, 7], [0, 0, -150]])


@pytest.mark.parametrize("name, content, match", [
    ("Barn.json", json.dumps(crop_json(bounding_polygon=None)), "no 'bounding_polygon' field"),
    ("Barn.json", json.dumps(crop_json(axis="W")), "orthogonal_axis is 'W'"),
    ("Barn.json", json.dumps(crop_json(polygon=[[0, 0, 0], [1, 1, 1]])), "at least 3 finite"),
    ("Barn.json", json.dumps(crop_json(lo=2.0, hi=1.0)), "min <= max"),
    ("Barn.json", "{not json", "not a JSON file"),
    ("Barn.json", json.dumps({**crop_json(), "class_name": "AxisAlignedBoundingBox"}),
     "class_name is 'AxisAlignedBoundingBox'"),
    ("Barn_trans.txt", "1 0 0 0\n0 1 0 0\n0 0 1 0\n", r"4x4 matrix .*shape \(3, 4\)"),
    ("Barn_trans.txt", "1 0 0\n0 1 0\n0 0 1\n", r"shape \(3, 3\)"),
    ("Barn_trans.txt", "1 0 0 a\n", "not a matrix of numbers"),
    ("Barn.log", "0 0 0\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n1 1 0\n1 0 0 0\n",
     "7 non-empty lines, not a multiple of 5"),
    ("Barn.log", "0 0\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "line 1: expected the 3 integers"),
    ("Barn.log", "0 0 0\n1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n", "line 3: expected row 1 of camera 0"),
])
def test_malformed_toolbox_files_name_the_file(tmp_path, name, content, match):
    path = tmp_path / name
    path.write_text(content)
    reader = {"json": tb.read_crop_volume, "txt": tb.read_alignment,
              "log": tb.read_trajectory}[name.rsplit(".", 1)[1]]
    with pytest.raises(tb.TNTFormatError, match=match) as info:
        reader(path)
    assert str(path.resolve()) in str(info.value)
    with pytest.raises(FileNotFoundError, match="missing"):
        reader(tmp_path / f"missing_{name}")


# --------------------------------------------------------------------------------------------
# similarity, RANSAC, ICP
# --------------------------------------------------------------------------------------------


def test_estimate_similarity_recovers_scale_rotation_translation():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(40, 3))
    truth = similarity(3.7, rotation([1, -2, 0.5], 2.1), [10.0, -4.0, 0.25])
    out = tb.estimate_similarity(src, tb.apply_transform(truth, src))
    np.testing.assert_allclose(out, truth, atol=1e-12)
    # without scaling: the rotation and translation of a rigid motion, exactly
    rigid = similarity(1.0, rotation([0, 1, 0], -0.4), [1, 2, 3])
    np.testing.assert_allclose(tb.estimate_similarity(src, tb.apply_transform(rigid, src),
                                                      with_scaling=False), rigid, atol=1e-12)
    # a mirror image is not a rotation: the estimate stays proper (det > 0)
    mirrored = src * [1, 1, -1]
    assert np.linalg.det(tb.estimate_similarity(src, mirrored)[:3, :3]) > 0
    assert np.array_equal(tb.estimate_similarity(src[:2], src[:2]), np.eye(4))


def test_ransac_similarity_ignores_wrong_cameras_and_is_seeded():
    rng = np.random.default_rng(2)
    centres = rng.uniform(-5, 5, (30, 3))
    truth = similarity(0.4, rotation([2, 1, 1], 1.0), [3.0, 1.0, -2.0])
    target = tb.apply_transform(truth, centres) + rng.normal(scale=0.005, size=(30, 3))
    wrong = [3, 7, 11, 19, 25, 28]
    target[wrong] += rng.uniform(1.0, 3.0, (len(wrong), 3))   # mismatched cameras
    out, inliers = tb.ransac_similarity(centres, target, threshold=0.2, seed=0)
    assert np.flatnonzero(~inliers).tolist() == wrong
    assert np.abs(out - truth).max() < 0.01
    again, _ = tb.ransac_similarity(centres, target, threshold=0.2, seed=0)
    np.testing.assert_array_equal(out, again)
    # a least-squares fit over all cameras is pulled away by the wrong ones
    assert np.abs(tb.estimate_similarity(centres, target) - truth).max() > 0.05


def test_icp_recovers_a_small_similarity():
    rng = np.random.default_rng(3)
    cloud = surfaces(rng, 6000)
    truth = similarity(1.02, rotation([1, 1, 0], np.radians(2.0)), [0.04, -0.03, 0.02])
    moved = tb.apply_transform(truth, cloud) + rng.normal(scale=0.005, size=cloud.shape)
    result = tb.icp_similarity(cloud, moved, threshold=0.2)
    err = np.linalg.norm(tb.apply_transform(result.transformation, cloud)
                         - tb.apply_transform(truth, cloud), axis=1)
    # measured: from 0.106 at most (identity) to 3.1e-4 at most, 1.4e-4 on average (noise
    # sigma 5e-3), scale 1.01991, 18 iterations, inlier RMSE 8.2e-3 (the noise)
    assert err.max() < 1e-3
    assert np.cbrt(np.linalg.det(result.transformation[:3, :3])) == pytest.approx(1.02, abs=5e-4)
    assert result.fitness == 1.0 and result.inlier_rmse < 0.01
    # the initial transform is composed in: starting from the truth it stays there (measured:
    # 6.5e-5 off after 1 iteration)
    near = tb.icp_similarity(cloud, moved, threshold=0.2, init=truth)
    assert np.abs(near.transformation - truth).max() < 3e-4 and near.iterations < result.iterations
    # without scaling the 2% scale cannot be recovered
    rigid = tb.icp_similarity(cloud, moved, threshold=0.2, with_scaling=False)
    assert np.cbrt(np.linalg.det(rigid.transformation[:3, :3])) == pytest.approx(1.0, abs=1e-9)


# --------------------------------------------------------------------------------------------
# the whole protocol on a synthetic scene
# --------------------------------------------------------------------------------------------


def synthetic_scene(seed=0, scale=1.0):
    """GT and reconstruction of the same surfaces (tau = 0.05 * scale): the reconstruction in
    our own frame (``ours = Q colmap``), noisy, 1/30 of it floaters 3-10 tau off the surfaces;
    a COLMAP trajectory; trans.txt = the COLMAP -> GT similarity ``G`` perturbed by 0.6 deg,
    0.4% scale, 0.04 * scale in translation."""
    rng = np.random.default_rng(seed)
    tau = 0.05 * scale
    gt = surfaces(rng, 12000) * scale
    rec = surfaces(rng, 10000) * scale
    rec = rec + rng.normal(scale=0.2 * tau, size=rec.shape)
    dirs = rng.normal(size=(len(rec) // 30, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    floaters = rec[rng.choice(len(rec), len(dirs), replace=False)] \
        + dirs * rng.uniform(3, 10, (len(dirs), 1)) * tau
    rec = np.concatenate([rec, floaters])
    colmap_to_gt = similarity(2.0, rotation([1, 2, 3], 0.7), np.array([5, -3, 1]) * scale)
    colmap_to_ours = similarity(0.5, rotation([0, 1, 1], -0.5), np.array([1, 2, -1]) * scale)
    truth = colmap_to_gt @ np.linalg.inv(colmap_to_ours)        # ours -> GT
    trans = similarity(1.004, rotation([3, -1, 2], np.radians(0.6)),
                       np.array([0.03, -0.02, 0.01]) * scale) @ colmap_to_gt
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    centres_gt = np.c_[2.5 * np.cos(angles), 2.5 * np.sin(angles), np.full(24, 1.5)] * scale
    poses = np.tile(np.eye(4), (24, 1, 1))
    poses[:, :3, :3] = [rotation([0, 0, 1], a) for a in angles]
    poses[:, :3, 3] = tb.apply_transform(np.linalg.inv(colmap_to_gt), centres_gt)
    ours = tb.apply_transform(colmap_to_ours, poses[:, :3, 3])
    ours += rng.normal(scale=0.002 * scale, size=ours.shape)
    volume = tb.CropVolume("Z", -0.1 * scale, 0.9 * scale, np.asarray(POLYGON) * scale)
    return dict(points=tb.apply_transform(np.linalg.inv(truth), rec), gt=gt, truth=truth,
                trans=trans, poses=poses, centres=ours, volume=volume, tau=tau,
                colmap_to_ours=colmap_to_ours)


def test_toolbox_protocol_on_a_synthetic_scene():
    s = synthetic_scene()
    result = tb.tnt_toolbox_evaluate(s["points"], s["gt"], s["volume"], s["trans"], s["tau"],
                                     centres=s["centres"], colmap_poses=s["poses"])
    direct = tb.evaluate_histo(s["points"], s["gt"], s["truth"], s["volume"], s["tau"])
    assert result["alignment"].startswith("trajectory RANSAC (24 of 24 cameras")
    # measured: F 0.98806 against 0.98805 in the GT frame; the final transform puts the points
    # 0.09 tau from where the truth does on average, 0.22 tau at most (the trajectory start:
    # 0.82 / 1.0 tau), scale 3.986 (true 4)
    assert result["fscore"] == pytest.approx(direct["fscore"], abs=0.005)
    assert result["recall"] > 0.99 and 0.95 < result["precision"] < 0.99   # floaters: ~3%
    err = np.linalg.norm(tb.apply_transform(result["transform"], s["points"])
                         - tb.apply_transform(s["truth"], s["points"]), axis=1)
    start = np.linalg.norm(tb.apply_transform(result["initial_transform"], s["points"])
                           - tb.apply_transform(s["truth"], s["points"]), axis=1)
    assert err.mean() < 0.2 * s["tau"] and err.max() < 0.5 * s["tau"] < start.max()
    assert len(result["icp"]) == 3 and result["icp"][2]["fitness"] > 0.95
    assert result["scale"] == pytest.approx(4.0, rel=0.01)
    # unaligned, the same clouds score nothing
    assert tb.evaluate_histo(s["points"], s["gt"], s["trans"], s["volume"], s["tau"])["fscore"] \
        < 0.05
    hist = result["histograms"]
    assert len(hist["edges_source"]) == len(np.arange(0, 5 * s["tau"], s["tau"] / 100))
    assert np.all(np.diff(hist["cum_source"]) >= 0) and hist["cum_target"][-1] <= 1.0
    # the cumulative curve at the edge just below tau is the precision, up to one bin
    at_tau = np.searchsorted(hist["edges_source"], s["tau"] - 1e-12) - 1
    assert hist["cum_source"][at_tau] == pytest.approx(result["precision"], abs=0.02)


def test_toolbox_protocol_without_a_usable_trajectory_starts_from_trans():
    s = synthetic_scene(seed=4)
    colmap_frame = tb.apply_transform(np.linalg.inv(s["colmap_to_ours"]), s["points"])
    plain = tb.tnt_toolbox_evaluate(colmap_frame, s["gt"], s["volume"], s["trans"], s["tau"])
    assert plain["alignment"] == "trans.txt (step 1 skipped: no COLMAP SfM log)"
    np.testing.assert_array_equal(plain["initial_transform"], s["trans"])
    direct = tb.evaluate_histo(s["points"], s["gt"], s["truth"], s["volume"], s["tau"])
    assert plain["fscore"] == pytest.approx(direct["fscore"], abs=0.005)
    # our frame is not COLMAP's and the camera counts differ: trans alone cannot align it
    fewer = tb.tnt_toolbox_evaluate(s["points"], s["gt"], s["volume"], s["trans"], s["tau"],
                                    centres=s["centres"][:20], colmap_poses=s["poses"])
    assert fewer["alignment"].startswith("trans.txt (step 1 skipped: 20 cameras against 24")
    assert fewer["fscore"] < 0.2


# --------------------------------------------------------------------------------------------
# the evaluation's T&T branch
# --------------------------------------------------------------------------------------------


def write_scene(tmp_path, s, scene, log=True, views=None):
    """The GT folder ``data/{scene}`` (cloud, crop, trans, optionally the COLMAP log) and the
    output ``out/{scene}.ply`` with ``out/{scene}/cams`` and (empty) depth maps: camera ``i`` at
    ``s["centres"][i]``, turned 0.3 i about z, as view ``views[i]`` (default ``i``)."""
    from ctmvs_jax.data.io import Camera, write_cam

    gt_dir = tmp_path / "data" / scene
    write_ply(gt_dir / f"{scene}.ply", s["gt"])
    (gt_dir / f"{scene}.json").write_text(json.dumps(crop_json(
        (s["volume"].bounding_polygon).tolist(), lo=s["volume"].axis_min,
        hi=s["volume"].axis_max)))
    np.savetxt(gt_dir / f"{scene}_trans.txt", s["trans"])
    if log:
        tb.write_trajectory(gt_dir / f"{scene}_COLMAP_SfM.log", s["poses"])
    out = tmp_path / "out"
    (out / scene / "cams").mkdir(parents=True)
    (out / scene / "depth_est").mkdir(parents=True)
    views = range(len(s["centres"])) if views is None else views
    for i, (view, centre) in enumerate(zip(views, s["centres"], strict=True)):
        cam_to_world = similarity(1.0, rotation([0, 0, 1], 0.3 * i), centre)
        write_cam(out / scene / "cams" / f"{view:08d}_cam.txt",
                  Camera(np.linalg.inv(cam_to_world), np.diag([100.0, 100.0, 1.0]), 0.0, 0.0))
        (out / scene / "depth_est" / f"{view:08d}.pfm").write_bytes(b"")
    write_ply(out / f"{scene}.ply", s["points"])
    return tmp_path / "data", out


def test_the_camera_log_of_the_written_cams_reads_back_in_view_id_order(tmp_path):
    """:func:`ctmvs_jax.scene_outputs.write_tnt_log`: per written view, in id order (ids of 8, 9
    and 10 digits: not the order of the names), the inverse of its cam file's extrinsic."""
    from ctmvs_jax import scene_outputs as so

    s = synthetic_scene(seed=5, scale=0.2)
    views = [(v, 99_999_900 + v, 10**8 + v, 3 * 10**9 + v)[v % 4] for v in range(24)]
    _, out = write_scene(tmp_path, s, "Barn", views=views)
    assert so.write_tnt_log(out / "Barn", out / "Barn.log") == sorted(views)
    order = np.argsort(views)
    expected = [similarity(1.0, rotation([0, 0, 1], 0.3 * i), s["centres"][i]) for i in order]
    poses = tb.read_trajectory(out / "Barn.log")
    np.testing.assert_allclose(poses, expected, atol=1e-6)  # the cams hold float32
    lines = (out / "Barn.log").read_text().splitlines()
    assert len(lines) == 5 * 24 and lines[0] == "0 0 0" and lines[5 * 23] == "23 23 0"
    assert sorted(p.name for p in out.iterdir()) == ["Barn", "Barn.log", "Barn.ply"]  # no temp
    with pytest.raises(FileNotFoundError, match="no written views"):
        so.write_tnt_log(tmp_path / "empty", tmp_path / "empty.log")
    assert not (tmp_path / "empty.log").exists()


def test_evaluation_runs_the_toolbox_with_the_written_cams(tmp_path):
    from ctmvs_jax.scan_metrics import cloud_metrics

    s = synthetic_scene(seed=5, scale=0.2)                      # tau 0.01: Barn's
    data, out = write_scene(tmp_path, s, "Barn")
    family, key, result = cloud_metrics("tnt", "Barn", out / "Barn.ply", data, data, None)
    assert (family, key, result["tau"], result["tau_from"]) == (
        "tnt", "Barn", 0.01, "the toolbox's per-scene tau")
    assert result["alignment"].startswith("trajectory RANSAC (24 of 24")
    direct = tb.evaluate_histo(s["points"], s["gt"], s["truth"], s["volume"], 0.01)
    assert result["fscore"] == pytest.approx(direct["fscore"], abs=0.01)
    hist = json.loads((out / "Barn_tnt_histograms.json").read_text())
    assert result["histograms_file"] == str(out / "Barn_tnt_histograms.json")
    assert len(hist["cum_source"]) == len(hist["edges_source"]) - 1 and hist["tau"] == 0.01
    # metrics.json / .md: the transform and the ICP stages recorded, the table of the scalars
    from ctmvs_jax.config import Config
    from ctmvs_jax.scan_metrics import save_metric_tables

    files = save_metric_tables(out, Config(), {"tnt": {"Barn": result}}, {}, None)
    saved = json.loads((out / "metrics.json").read_text())["results"]["Barn"]
    np.testing.assert_allclose(saved["transform"], result["transform"])
    assert [stage["fitness"] for stage in saved["icp"]] == [r["fitness"] for r in result["icp"]]
    table = (out / "metrics.md").read_text()
    assert "(tau: per scene)" in table and "| fscore |" in table and files["metrics"]
    # without the COLMAP log the start is trans.txt, said in the result; an explicit tau wins
    (data / "Barn" / "Barn_COLMAP_SfM.log").unlink()
    _, _, result = cloud_metrics("tnt", "Barn", out / "Barn.ply", data, data, 0.02)
    assert result["alignment"] == "trans.txt (step 1 skipped: no COLMAP SfM log)"
    assert (result["tau"], result["tau_from"]) == (0.02, "tnt_tau")
    # without the crop file: the F-score alone (today's behaviour)
    (data / "Barn" / "Barn.json").unlink()
    _, _, result = cloud_metrics("tnt", "Barn", out / "Barn.ply", data, data, None)
    assert result["protocol"].startswith("F-score only") and "alignment" not in result
    # not a training scene and no tau: no F-score
    write_ply(data / "Family" / "Family.ply", s["gt"][:100])
    assert cloud_metrics("tnt", "Family", out / "Barn.ply", data, data, None) is None

"""Tests of ctmvs_jax.metrics: DTU protocol, thinning, T&T F-score, depth metrics, saving."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.io import savemat
from scipy.spatial import cKDTree

from ctmvs_jax import metrics
from ctmvs_jax.metrics import (dtu_evaluate, evaluate_dtu_scans, format_dtu_table,
                               load_dtu_sample_set, reduce_points, save_results, tnt_fscore)
from ctmvs_jax.ply import read_ply, write_ply


def plane_grid(spacing=0.5, half=20.0, normal=(0.0, 0.0, 1.0), skip_band=None):
    """Points of a square grid on the plane through the origin with the given normal."""
    n = np.asarray(normal, np.float64)
    n /= np.linalg.norm(n)
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    s = np.arange(-half, half + 1e-9, spacing)
    u, v = np.meshgrid(s, s, indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    if skip_band is not None:
        keep = np.abs(u) >= skip_band
        u, v = u[keep], v[keep]
    return u[:, None] * a + v[:, None] * b, n


def sequential_reduce(points, min_dist, order):
    """reducePts_haa.m line by line (a loop over the random order)."""
    tree = cKDTree(points)
    keep = np.ones(len(points), bool)
    for idx in order:
        if keep[idx]:
            keep[tree.query_ball_point(points[idx], min_dist)] = False
            keep[idx] = True
    return keep


# --------------------------------------------------------------------------------------------
# Thinning
# --------------------------------------------------------------------------------------------


def test_reduce_points_equals_matlab_sequential_rule():
    rng = np.random.default_rng(3)
    points = rng.uniform(0, 2.0, (2500, 3))
    points = np.concatenate([points, points[:40]])           # exact duplicates
    points = np.concatenate([points, points[40:60] + 0.2])   # neighbours at exactly 0.2 (inclusive)
    order = rng.permutation(len(points))
    expected = sequential_reduce(points, 0.2, order)
    assert 0.05 < expected.mean() < 0.6
    for chunk in (10 ** 6, 611, 64):
        kept, mask = reduce_points(points, 0.2, order=order, chunk_size=chunk, return_mask=True)
        np.testing.assert_array_equal(mask, expected)
        np.testing.assert_array_equal(kept, points[expected])
    # properties: kept points are > min_dist apart, every removed point has a kept neighbour
    kept = reduce_points(points, 0.2, seed=7)
    assert cKDTree(kept).query(kept, k=2)[0][:, 1].min() > 0.2
    assert cKDTree(kept).query(points)[0].max() <= 0.2 + 1e-12
    # seeded: same seed, same result; a different order generally differs
    np.testing.assert_array_equal(reduce_points(points, 0.2, seed=7), kept)
    assert len(reduce_points(points, 0.0)) == len(points)
    with pytest.raises(ValueError, match="permutation"):
        reduce_points(points, 0.2, order=np.zeros(len(points), int))


# --------------------------------------------------------------------------------------------
# DTU protocol
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("offset", [0.05, 0.3, 1.7])
def test_dtu_metric_of_shifted_cloud_is_the_offset(offset):
    gt, normal = plane_grid(spacing=0.5, normal=(0.3, -0.5, 1.0))
    data = gt + offset * normal
    result = dtu_evaluate(data, gt, min_dist=0.2)
    assert result["n_reduced"] == len(data)  # 0.5 mm grid: nothing to thin at 0.2 mm
    for key in ("accuracy", "completeness", "overall", "acc_median", "comp_median"):
        assert result[key] == pytest.approx(offset, abs=1e-9), key
    assert result["n_acc"] == result["n_comp"] == len(gt)


def test_dtu_obs_mask_plane_and_outliers():
    gt, _ = plane_grid(spacing=0.5, half=20.0, skip_band=1.0)   # z = 0, |u| >= 1 mm
    axis = 1                                                     # the grid's u axis is world y
    coord = gt[:, axis]
    left = coord < 0
    data = gt.copy()
    data[left, 2] += 0.2      # observed half: 0.2 mm off
    data[~left, 2] += 1.0     # unobserved half: 1.0 mm off
    outliers = gt[left][:50] + np.array([0.0, 0.0, 30.0])       # 30 mm above: discarded (>= 20)
    far = np.array([[500.0, 0.0, 0.0]])                          # outside BB: distance 60
    data = np.concatenate([data, outliers, far])
    bb = np.array([[-30.0, -30.0, -40.0], [30.0, 30.0, 40.0]])
    res = 1.0
    shape = tuple(int(v) for v in np.round((bb[1] - bb[0]) / res) + 1)
    obs = np.zeros(shape, bool)
    # MATLAB voxel of coordinate c: round((c - BB_min) / Res + 1), 1-based
    centre = int(np.round((0.0 - bb[0, axis]) / res + 1)) - 1
    index = [slice(None)] * 3
    index[axis] = slice(0, centre)
    obs[tuple(index)] = True                                    # coordinate < -0.5 along `axis`
    plane = np.zeros(4)
    plane[axis] = 1.0
    plane[3] = -5.0                                              # GT with coordinate > 5 counts
    result = dtu_evaluate(data, gt, obs_mask=obs, plane=plane, bounding_box=bb, resolution=res,
                          min_dist=0.2)
    assert result["accuracy"] == pytest.approx(0.2, abs=1e-9)
    assert result["n_acc"] == left.sum()                         # outliers and far point dropped
    assert result["n_data_in_mask"] == left.sum() + len(outliers)
    assert result["completeness"] == pytest.approx(1.0, abs=1e-9)
    assert result["n_gt_above_plane"] == np.sum(coord > 5.0)
    assert result["overall"] == pytest.approx(0.6, abs=1e-9)
    # without a mask every in-box point counts (the far point is outside the GT box + 10 mm)
    loose = dtu_evaluate(data, gt, min_dist=0.2)
    assert loose["n_acc"] == len(gt) and loose["accuracy"] == pytest.approx(0.6, abs=1e-3)


def test_obs_mask_lookup_rounds_like_matlab():
    obs = np.zeros((4, 1, 1), bool)
    obs[2] = True                                 # MATLAB index 3
    bb = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    pts = np.array([[1.5, 0, 0], [1.49, 0, 0], [2.49, 0, 0], [2.5, 0, 0], [-0.6, 0, 0]])
    # round(1.5 + 1) = 3 (half away from zero; numpy's round would give 2)
    np.testing.assert_array_equal(metrics.obs_mask_lookup(pts, obs, bb, 1.0),
                                  [True, False, True, False, False])


def write_sample_set(root, scan, bb, res=1.0, drop=None):
    (root / "ObsMask").mkdir(parents=True, exist_ok=True)
    shape = tuple(int(v) for v in np.round((bb[1] - bb[0]) / res) + 1)
    fields = {"ObsMask": np.ones(shape, np.uint8), "BB": bb, "Res": np.array([[res]])}
    if drop:
        fields.pop(drop)
    savemat(root / "ObsMask" / f"ObsMask{scan}_10.mat", fields)
    savemat(root / "ObsMask" / f"Plane{scan}.mat", {"P": np.array([[0.0], [0.0], [1.0], [100.0]])})


def test_load_dtu_sample_set_and_errors(tmp_path):
    bb = np.array([[-5.0, -5.0, -5.0], [5.0, 5.0, 5.0]])
    write_sample_set(tmp_path, 1, bb)
    sample = load_dtu_sample_set(tmp_path, 1)
    assert sample.obs_mask.dtype == bool and sample.obs_mask.shape == (11, 11, 11)
    np.testing.assert_array_equal(sample.bounding_box, bb)
    assert sample.resolution == 1.0 and sample.plane.tolist() == [0.0, 0.0, 1.0, 100.0]
    with pytest.raises(FileNotFoundError, match="ObsMask4_10.mat"):
        load_dtu_sample_set(tmp_path, 4)
    write_sample_set(tmp_path, 9, bb, drop="Res")
    with pytest.raises(ValueError, match=r"ObsMask9_10\.mat has no field 'Res'"):
        load_dtu_sample_set(tmp_path, 9)
    savemat(tmp_path / "ObsMask" / "Plane1.mat", {"Q": np.zeros(4)})
    with pytest.raises(ValueError, match=r"Plane1\.mat has no field 'P'"):
        load_dtu_sample_set(tmp_path, 1)
    (tmp_path / "ObsMask" / "ObsMask2_10.mat").write_bytes(b"not a mat file")
    with pytest.raises(ValueError, match="ObsMask2_10.mat"):
        load_dtu_sample_set(tmp_path, 2)


@pytest.mark.parametrize("executor", ["thread", "process"])
def test_evaluate_dtu_scans_in_parallel_and_save(tmp_path, executor):
    gt, normal = plane_grid(spacing=0.5, half=10.0)
    bb = np.array([[-15.0, -15.0, -15.0], [15.0, 15.0, 15.0]])
    offsets = {1: 0.25, 4: 0.75}
    (tmp_path / "gt" / "Points" / "stl").mkdir(parents=True)
    for scan, offset in offsets.items():
        write_sample_set(tmp_path / "gt", scan, bb)
        write_ply(tmp_path / "gt" / "Points" / "stl" / f"stl{scan:03d}_total.ply", gt)
        write_ply(tmp_path / "out" / metrics.dtu_ply_name(scan), gt + offset * normal)
    results = evaluate_dtu_scans(tmp_path / "out", tmp_path / "gt", scans=[1, 4], max_workers=2,
                                 executor=executor, verbose=False)
    assert list(results) == [1, 4]
    for scan, offset in offsets.items():
        assert results[scan]["accuracy"] == pytest.approx(offset, abs=1e-5)
        assert results[scan]["completeness"] == pytest.approx(offset, abs=1e-5)
    table = format_dtu_table(results, method="ours")
    assert "| Method | Acc. (mm) | Comp. (mm) | Overall (mm) |" in table
    assert "| ours | 0.500 | 0.500 | 0.500 |" in table
    assert "| 4 | 0.750 | 0.750 | 0.750 |" in table
    json_path, md_path = save_results(tmp_path / "out", results, name="dtu")
    saved = json.loads(open(json_path).read())
    assert saved["mean"]["overall"] == pytest.approx(0.5, abs=1e-5)
    assert saved["results"]["1"]["accuracy"] == pytest.approx(0.25, abs=1e-5)
    assert open(md_path).read().strip() == format_dtu_table(results)
    with pytest.raises(FileNotFoundError, match="mvsnet009_l3.ply"):
        evaluate_dtu_scans(tmp_path / "out", tmp_path / "gt", scans=[9], verbose=False)


# --------------------------------------------------------------------------------------------
# Tanks and Temples, depth maps, saving
# --------------------------------------------------------------------------------------------


def test_tnt_fscore_thresholds_alignment_and_partial_clouds():
    gt, normal = plane_grid(spacing=0.5, half=10.0)
    shifted = gt + 0.3 * normal
    assert tnt_fscore(shifted, gt, tau=0.5, voxel_size=0) == (1.0, 1.0, 1.0)
    assert tnt_fscore(shifted, gt, tau=0.2, voxel_size=0) == (0.0, 0.0, 0.0)
    # the alignment is applied to the reconstruction before comparing
    angle = 0.4
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    moved = gt @ rot.T + np.array([3.0, -2.0, 7.0])
    align = np.eye(4)
    align[:3, :3], align[:3, 3] = rot.T, -rot.T @ np.array([3.0, -2.0, 7.0])
    assert tnt_fscore(moved, gt, tau=0.1, transform=align).fscore == pytest.approx(1.0)
    assert tnt_fscore(moved, gt, tau=0.1).fscore < 0.1
    # half of the reconstruction: precision 1, recall ~ 1/2, F = 2/3
    half = gt[gt[:, 0] < 0]
    p, r, f = tnt_fscore(half, gt, tau=0.1, voxel_size=0)
    assert p == 1.0 and r == pytest.approx(len(half) / len(gt), abs=0.03)
    assert f == pytest.approx(2 * p * r / (p + r))
    # a cropped comparison ignores what lies outside the box
    crop = np.array([[-10.0, -10.0, -1.0], [-0.25, 10.0, 1.0]])
    assert tnt_fscore(half, gt, tau=0.1, crop_bbox=crop, voxel_size=0).recall == pytest.approx(1.0)


def test_voxel_downsample_averages_per_voxel():
    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.2, 0.0, 0.0]])
    out = metrics.voxel_downsample(pts, 1.0)
    np.testing.assert_allclose(sorted(map(tuple, out)), [(0.2, 0.2, 0.2), (1.2, 0.0, 0.0)])


def test_voxel_downsample_grid_is_open3d_s():
    # Open3D anchors the grid half a voxel below the minimum: 0.0 and 0.6 fall in two voxels
    # (a grid at the minimum would average them into one at 0.3)
    pts = np.array([[0.0, 0.0, 0.0], [0.6, 0.0, 0.0], [1.4, 0.0, 0.0]])
    np.testing.assert_allclose(metrics.voxel_downsample(pts, 1.0), [[0.0, 0, 0], [1.0, 0, 0]])


def test_voxel_downsample_and_fscore_with_a_far_stray_point():
    # one stray point 1e9 from the rest: the voxel grid has more cells than an int64 counts
    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.2, 0.0, 0.0], [1e9, 1e9, 1e9]])
    out = metrics.voxel_downsample(pts, 1e-3)
    np.testing.assert_allclose(out, pts)  # every point its own voxel, in lexicographic order
    out = metrics.voxel_downsample(pts, 1.0)
    np.testing.assert_allclose(out, [(0.2, 0.2, 0.2), (1.2, 0.0, 0.0), (1e9, 1e9, 1e9)])
    assert tnt_fscore(pts, pts[:3], tau=0.01).recall == 1.0


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_metrics_refuse_non_finite_points_naming_the_cloud(bad):
    gt = np.random.default_rng(0).uniform(0, 10, (50, 3))
    data = gt.copy()
    data[7, 1] = bad
    with pytest.raises(ValueError, match=r"dtu_evaluate: points has 1 of 50 points with "
                                         r"non-finite coordinates \(first at row 7"):
        metrics.dtu_evaluate(data, gt)
    with pytest.raises(ValueError, match="dtu_evaluate: gt_points has 1 of 50"):
        metrics.dtu_evaluate(gt, data)
    with pytest.raises(ValueError, match="tnt_fscore: gt_points has 1 of 50"):
        tnt_fscore(gt, data, tau=0.1)


def test_depth_errors():
    gt = np.array([[100.0, 200.0, 0.0], [300.0, 400.0, 500.0]])
    pred = np.array([[101.0, 195.0, 50.0], [303.0, 400.0, np.nan]])
    m = metrics.depth_errors(pred, gt)           # valid: gt > 0 and finite -> 4 pixels
    assert m["n_valid"] == 4
    assert m["abs_err"] == pytest.approx((1 + 5 + 3 + 0) / 4)
    assert m["within_2"] == pytest.approx(50.0)
    assert m["within_4"] == pytest.approx(75.0)
    assert m["within_8"] == pytest.approx(100.0)
    assert m["rmse"] == pytest.approx(np.sqrt((1 + 25 + 9) / 4))
    masked = metrics.depth_errors(pred, gt, mask=np.array([[True, False, False], [False, True, False]]))
    assert masked["n_valid"] == 2 and masked["abs_err"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="shape"):
        metrics.depth_errors(pred[:1], gt)


def test_save_results_generic(tmp_path):
    results = {"Family": {"precision": 0.9, "recall": 0.8, "fscore": 0.847}, "Horse": {"precision": 0.5,
               "recall": 0.5, "fscore": 0.5}}
    json_path, md_path = save_results(tmp_path / "res", results, name="tnt", title="T&T")
    assert json.loads(open(json_path).read())["results"]["Horse"]["fscore"] == 0.5
    md = open(md_path).read()
    assert md.startswith("# T&T") and "| Family | 0.9 | 0.8 | 0.847 |" in md


def test_write_json_is_strict_json(tmp_path):
    """The one JSON writer: numpy values become Python values, named tuples dicts, paths
    strings and non-finite floats null (strict JSON), atomically."""
    from ctmvs_jax.atomic import write_json

    value = {"score": metrics.FScore(np.float32(0.5), 0.25, np.nan), 3: np.arange(2),
             "path": tmp_path, "inf": [np.float64(np.inf)], "ok": np.bool_(True)}
    write_json(tmp_path / "out" / "x.json", value)
    text = (tmp_path / "out" / "x.json").read_text()
    assert json.loads(text) == {"score": {"precision": 0.5, "recall": 0.25, "fscore": None},
                                "3": [0, 1], "path": str(tmp_path), "inf": [None], "ok": True}
    assert "NaN" not in text and "Infinity" not in text
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["x.json"]


def test_read_ply_of_an_empty_cloud_is_empty(tmp_path):
    write_ply(tmp_path / "empty.ply", np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))
    points, colors = read_ply(tmp_path / "empty.ply")
    assert points.shape == (0, 3) and colors is None
    write_ply(tmp_path / "two.ply", np.eye(3, dtype=np.float32)[:2], np.full((2, 3), 7, np.uint8))
    points, colors = read_ply(tmp_path / "two.ply")
    np.testing.assert_array_equal(points, np.eye(3)[:2])
    np.testing.assert_array_equal(colors, np.full((2, 3), 7))


def test_read_ply_of_a_truncated_file_names_it(tmp_path):
    write_ply(tmp_path / "cut.ply", np.eye(3, dtype=np.float32))
    data = (tmp_path / "cut.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:-5])
    with pytest.raises(ValueError, match=f"read_ply: {tmp_path / 'cut.ply'}: expected a PLY"):
        read_ply(tmp_path / "cut.ply")

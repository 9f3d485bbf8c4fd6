"""eval.py end to end on a tiny synthetic DTU-eval scene (one subprocess run of the real network:
depth / confidence PFMs, previews, fused PLY, metrics JSON + Markdown), fusion of GT depth
through the written layout, and the CLI's errors and defaults."""

import importlib.util
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT
from ctmvs_jax import demo, inference
from ctmvs_jax.config import CTMVSNetConfig
from ctmvs_jax.data.cameras import project
from ctmvs_jax.data import io as mvs_io
from ctmvs_jax.fusion import FusionConfig

HEIGHT, WIDTH, VIEWS = 64, 96, 6
SMALL = CTMVSNetConfig(ndepths=(16, 8, 8))


def _load_cli():
    spec = importlib.util.spec_from_file_location("ctmvs_eval_cli", REPO_ROOT / "eval.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


cli = _load_cli()


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "dtu_eval"
    return demo.make_demo_scene(root, seed=1, height=HEIGHT, width=WIDTH, num_views=VIEWS)


@pytest.fixture(scope="module")
def run(data_root, tmp_path_factory):
    """One eval.py run: random weights saved as an official-name .npz (the loading path)."""
    work = tmp_path_factory.mktemp("eval")
    checkpoint = work / "random_small.npz"
    inference.save_variables_npz(checkpoint, inference.random_variables(SMALL, seed=0))
    out = work / "out"
    command = [sys.executable, "eval.py", "--preset", "synthetic", "--data", str(data_root),
               "--checkpoint", str(checkpoint), "--out", str(out), "--stage-previews",
               "--no-progress", "model.ndepths=(16,8,8)", "data.num_views=3",
               # random weights: accept every confident-enough pixel seen by one source
               "fusion.thres_view=1", "fusion.conf_threshold=0.0"]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    done = subprocess.run(command, cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    return out, done


def test_depth_and_confidence_in_the_official_layout(run, data_root):
    out, _ = run
    scan = out / "scan1"
    for view in range(VIEWS):
        name = f"{view:08d}"
        depth = mvs_io.read_pfm(scan / "depth_est" / f"{name}.pfm")[0]
        conf = mvs_io.read_pfm(scan / "confidence" / f"{name}.pfm")[0]
        assert depth.shape == conf.shape == (HEIGHT, WIDTH)
        assert np.isfinite(depth).all() and (conf >= 0).all() and (conf <= 1).all()
        cam = mvs_io.read_cam(scan / "cams" / f"{name}_cam.txt")
        source = mvs_io.read_cam(data_root / "scan1" / "cams" / f"{name}_cam.txt")
        np.testing.assert_allclose(cam.intrinsic, source.intrinsic, rtol=1e-6)  # no resize here
        np.testing.assert_allclose(cam.extrinsic, source.extrinsic, rtol=1e-6)
        assert cam.depth_min == 425.0 and cam.num_depth == 192  # the sweep used, x1.06 interval
        assert abs(cam.depth_interval - 2.5 * 1.06) < 1e-4
        assert mvs_io.read_image(scan / "images" / f"{name}.jpg").shape == (HEIGHT, WIDTH, 3)
        previews = [scan / "depth_est" / f"{name}.png", scan / "confidence" / f"{name}_final.png",
                    scan / "depth_error" / f"{name}.png"]
        previews += [scan / "confidence" / f"{name}_{s}.png" for s in (1, 2, 3)]
        assert all(p.stat().st_size > 1000 for p in previews)
    leftovers = [p for p in out.rglob("*") if ".tmp" in p.name]
    assert not leftovers


def test_fused_cloud_metrics_and_summaries(run):
    out, done = run
    points = inference.read_cloud(out / "mvsnet001_l3.ply")
    assert len(points) > 100
    summary = json.loads((out / "scan1" / "fusion_summary.json").read_text())
    assert summary["total_points"] == len(points)
    assert sum(summary["points_per_view"].values()) == len(points)
    assert sorted((out / "scan1" / "mask").iterdir())[0].name == "00000000_final.png"
    metrics = json.loads((out / "metrics.json").read_text())
    assert np.isfinite(metrics["results"]["1"]["accuracy"])
    assert metrics["results"]["1"]["protocol"].startswith("bounding box")
    assert "| Method | Acc. (mm) |" in (out / "metrics.md").read_text()
    depth = json.loads((out / "depth_metrics.json").read_text())["results"]["scan1"]
    assert depth["views_with_gt"] == VIEWS and depth["n_valid"] > 0
    run_summary = json.loads((out / "eval_summary.json").read_text())
    assert run_summary["random_weights"] is False and run_summary["model"]["ndepths"] == [16, 8, 8]
    assert list(run_summary["compile_seconds"]) == ["3x64x96x192"]
    assert "mvsnet001_l3.ply" in done.stdout and "RANDOM" not in done.stderr


def test_fusing_gt_depth_through_the_written_layout_is_accurate(run, data_root, tmp_path):
    """Replace the predicted depth by GT (confidence 1): the written layout (cams, images) and
    fusion must then put every point back on its reference pixel at the GT depth."""
    out, _ = run
    scan = tmp_path / "scan1"
    shutil.copytree(out / "scan1", scan, ignore=shutil.ignore_patterns("mask", "*.png"))
    gts = []
    for view in range(VIEWS):
        gts.append(mvs_io.read_pfm(data_root / "scan1" / "depth_gt" / f"{view:08d}.pfm")[0])
        inference.write_pfm_atomic(scan / "depth_est" / f"{view:08d}.pfm", gts[-1])
        inference.write_pfm_atomic(scan / "confidence" / f"{view:08d}.pfm", np.ones_like(gts[-1]))
    config = FusionConfig(method="normal", conf_threshold=0.5, thres_view=2)
    result = inference.fuse_scene(scan, data_root / "scan1" / "pair.txt", config,
                                  tmp_path / "mvsnet001_l3.ply")
    assert result.summary["total_points"] > 2000
    errors = []
    for view in range(VIEWS):
        cam = mvs_io.read_cam(data_root / "scan1" / "cams" / f"{view:08d}_cam.txt")
        u, v, z = project(result.points[result.source_view == view], cam.intrinsic, cam.extrinsic)
        ui, vi = np.round(u).astype(int), np.round(v).astype(int)
        assert np.abs(u - ui).max() < 1e-2 and np.abs(v - vi).max() < 1e-2  # on pixel centres
        errors.append(np.abs(z - gts[view][vi, ui]))
    errors = np.concatenate(errors)
    assert np.median(errors) < 0.01 and np.mean(errors < 1.0) > 0.95
    # against the GT cloud: as good as lifting the GT depth maps directly (the cloud is sparse
    # at this size, ~3 mm per pixel, which bounds the accuracy at ~1.5 mm)
    metrics = inference.evaluate_dtu_scan(tmp_path / "mvsnet001_l3.ply", 1, data_root)
    assert metrics["accuracy"] < 2.0 and metrics["completeness"] < 5.0


def test_cli_errors_name_the_missing_path(data_root, tmp_path, capsys):
    missing = tmp_path / "no_such_data"
    assert cli.main(["--data", str(missing), "--out", str(tmp_path / "o")]) == 2
    assert f"data folder not found: {missing}" in capsys.readouterr().err
    ckpt = tmp_path / "missing.ckpt"
    assert cli.main(["--preset", "synthetic", "--data", str(data_root), "--checkpoint", str(ckpt),
                     "--out", str(tmp_path / "o")]) == 2
    assert f"checkpoint not found: {ckpt}" in capsys.readouterr().err
    assert cli.main(["--preset", "synthetic", "--data", str(data_root),
                     "--out", str(tmp_path / "o"), "fusion.no_such_field=1"]) == 2
    assert "FusionConfig" in capsys.readouterr().err


def test_fusion_defaults_and_overrides():
    dtu = cli.fusion_config_for("dtu", "dtu", None, [])
    assert (dtu.method, dtu.conf_threshold, dtu.num_consistent) == ("gipuma", 0.01, 3)
    tnt = cli.fusion_config_for("tnt", "tnt", None, [])
    assert (tnt.method, tnt.conf_threshold, tnt.thres_view) == ("dynamic", 0.18, 5)
    normal = cli.fusion_config_for("synthetic", "dtu", None, ["fusion.thres_view=2"])
    assert (normal.method, normal.thres_view, normal.conf_threshold) == ("normal", 2, 0.03)
    args = cli.build_parser().parse_intermixed_args(
        ["--scans", "scan1", "model.ndepths=(16,8,8)", "--preset", "dtu", "fusion.thres_view=3"])
    cli._reclaim_overrides(args)
    assert args.scans == ["scan1"]
    assert sorted(args.overrides) == ["fusion.thres_view=3", "model.ndepths=(16,8,8)"]

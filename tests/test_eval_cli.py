"""eval.py end to end on a tiny synthetic DTU-eval scene (one subprocess run of the real network:
depth / confidence PFMs, previews, fused PLY, metrics JSON + Markdown), fusion of GT depth
through the written layout, and the CLI's errors and defaults."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT, load_script, small_model_config, tnt_layout_scene
from ctmvs_jax import demo, weights
from ctmvs_jax.data.cameras import project
from ctmvs_jax.data import io as mvs_io
from ctmvs_jax.evaluation import compact_pairs, evaluate_dtu_scan, fuse_scene
from ctmvs_jax.fusion import FusionConfig
from ctmvs_jax.ply import read_ply
from ctmvs_jax.scene_outputs import write_pfm_atomic

HEIGHT, WIDTH, VIEWS = 64, 96, 6
SMALL = small_model_config()


cli = load_script("eval.py")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "dtu_eval"
    return demo.make_demo_scene(root, seed=1, height=HEIGHT, width=WIDTH, num_views=VIEWS)


@pytest.fixture(scope="module")
def run(data_root, tmp_path_factory):
    """One eval.py run: random weights saved as an official-name .npz (the loading path)."""
    work = tmp_path_factory.mktemp("eval")
    checkpoint = work / "random_small.npz"
    weights.save_variables_npz(checkpoint, weights.random_variables(SMALL, seed=0))
    out = work / "out"
    command = [sys.executable, "eval.py", "--preset", "synthetic", "--data", str(data_root),
               "--checkpoint", str(checkpoint), "--out", str(out), "--stage-previews",
               "--no-progress", "model.ndepths=(16,8,8)", "eval.num_views=3",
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
    points = read_ply(out / "mvsnet001_l3.ply")[0]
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
        write_pfm_atomic(scan / "depth_est" / f"{view:08d}.pfm", gts[-1])
        write_pfm_atomic(scan / "confidence" / f"{view:08d}.pfm", np.ones_like(gts[-1]))
    config = FusionConfig(method="normal", conf_threshold=0.5, thres_view=2)
    result = fuse_scene(scan, data_root / "scan1" / "pair.txt", config,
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
    metrics = evaluate_dtu_scan(tmp_path / "mvsnet001_l3.ply", 1, data_root)
    assert metrics["accuracy"] < 2.0 and metrics["completeness"] < 5.0


def test_compact_pairs_renumbers_to_the_views_with_outputs():
    pairs = [(120, [240, 360, 999]), (240, [999]), (360, [120]), (999, [120])]
    assert compact_pairs(pairs, [120, 240, 360]) == [(0, [1, 2]), (2, [0])]


def test_fusing_views_with_large_sparse_ids(run, data_root, tmp_path):
    """View ids are file names ({id:08}): frame numbers such as 100000, 101000, ... are valid.
    Fusion holds one row per view, not per id up to the highest (which needed ~10 GB here), and
    gives the same cloud under the new names."""
    out, _ = run
    config = FusionConfig(method="normal", conf_threshold=0.0, thres_view=1)
    plain = fuse_scene(out / "scan1", data_root / "scan1" / "pair.txt", config, tmp_path / "a.ply")
    rename = {v: 100000 + 1000 * v for v in range(VIEWS)}
    scan = tmp_path / "scan1"
    for folder, suffix in (("depth_est", ".pfm"), ("confidence", ".pfm"), ("images", ".jpg"),
                           ("cams", "_cam.txt")):
        (scan / folder).mkdir(parents=True)
        for v, new in rename.items():
            shutil.copy(out / "scan1" / folder / f"{v:08d}{suffix}",
                        scan / folder / f"{new:08d}{suffix}")
    mvs_io.write_pair(tmp_path / "pair.txt", [
        (rename[r], [rename[s] for s in srcs], scores)
        for r, srcs, scores in mvs_io.read_pair(data_root / "scan1" / "pair.txt")])
    renamed = fuse_scene(scan, tmp_path / "pair.txt", config, tmp_path / "b.ply")
    np.testing.assert_array_equal(renamed.points, plain.points)
    np.testing.assert_array_equal(renamed.source_view, [rename[v] for v in plain.source_view])
    assert renamed.view_masks.shape[0] == VIEWS
    summary = json.loads((scan / "fusion_summary.json").read_text())
    assert summary["points_per_view"] == {str(rename[v]): n
                                          for v, n in plain.summary["points_per_view"].items()}
    assert (scan / "mask" / "00105000_final.png").is_file()


def _cli_args(data_root, out, checkpoint=None, *extra):
    args = ["--preset", "synthetic", "--data", str(data_root), "--out", str(out), "--no-progress",
            "model.ndepths=(16,8,8)", "eval.num_views=3", *extra]
    return args + (["--checkpoint", str(checkpoint)] if checkpoint else [])


def test_the_run_records_its_provenance_per_scan(run):
    out, _ = run
    checkpoint = out.parent / "random_small.npz"
    manifest = json.loads((out / "scan1" / "manifest.json").read_text())
    assert manifest["weights"]["checkpoint"] == str(checkpoint.resolve())
    assert manifest["weights"]["sha256"] == weights.file_sha256(checkpoint)
    assert manifest["weights"]["random_weights"] is False and manifest["complete"] is True
    assert sorted(map(int, manifest["views"])) == list(range(VIEWS))
    assert manifest["resolution"] == [HEIGHT, WIDTH]


def test_a_second_run_into_a_used_out_is_refused(run, data_root, capsys):
    out, _ = run
    before = {p: p.read_bytes() for p in (out / "scan1" / "depth_est").glob("*.pfm")}
    assert cli.main(_cli_args(data_root, out, None, "--no-fusion")) == 2  # random weights now
    err = capsys.readouterr().err.strip().splitlines()
    assert "already holds depth maps of scan1" in err[-1] and "--overwrite" in err[-1]
    assert not any(line.startswith("Traceback") for line in err)
    assert {p: p.read_bytes() for p in before} == before
    assert json.loads((out / "eval_summary.json").read_text())["random_weights"] is False


def test_skip_inference_keeps_the_provenance_and_refuses_mixed_sets(run, data_root, tmp_path,
                                                                    capsys):
    out, _ = run
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    args = _cli_args(data_root, copy, None, "--skip-inference", "--no-fusion", "--no-metrics")
    assert cli.main(args) == 0
    summary = json.loads((copy / "eval_summary.json").read_text())
    assert summary["checkpoint"] == str((out.parent / "random_small.npz").resolve())
    assert summary["random_weights"] is False and summary["reused_depth_maps"] is True
    assert "RANDOM" not in capsys.readouterr().err
    # half of a second run beside the first one's views, one view missing
    write_pfm_atomic(copy / "scan1" / "depth_est" / "00000001.pfm",
                     np.full((HEIGHT, WIDTH), 500.0, np.float32))
    (copy / "scan1" / "depth_est" / "00000004.pfm").unlink()
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing views 4" in err[0] and "views 1 differ" in err[0]
    assert cli.main(args[:-3] + ["--no-fusion", "--overwrite", "--skip-inference"]) == 2
    assert "pass one of the two" in capsys.readouterr().err


def test_cli_errors_name_the_missing_path(data_root, tmp_path, capsys, monkeypatch):
    from ctmvs_jax import compilation

    workloads = []  # the allocator settings eval.py asks for (before the data are checked)
    monkeypatch.setattr(compilation, "prepare_cpu_process", workloads.append)
    missing = tmp_path / "no_such_data"
    assert cli.main(["--data", str(missing), "--out", str(tmp_path / "o")]) == 2
    assert workloads == ["inference"]
    assert f"data folder not found: {missing}" in capsys.readouterr().err
    ckpt = tmp_path / "missing.ckpt"
    assert cli.main(["--preset", "synthetic", "--data", str(data_root), "--checkpoint", str(ckpt),
                     "--out", str(tmp_path / "o")]) == 2
    assert f"checkpoint not found: {ckpt}" in capsys.readouterr().err
    assert cli.main(["--preset", "synthetic", "--data", str(data_root),
                     "--out", str(tmp_path / "o"), "fusion.no_such_field=1"]) == 2
    assert "FusionConfig" in capsys.readouterr().err


def test_resolve_scans_names_a_scene_folder_given_as_the_data_root(data_root, tmp_path):
    """``--data my_scene/scan1`` (the scene itself) or a general root without scenes: one clear
    error instead of "no samples"."""
    import argparse
    import dataclasses

    from ctmvs_jax.config import DataConfig

    args = argparse.Namespace(scans=None, scan_list=None)
    general = DataConfig(dataset="general", root=str(data_root))
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "pair.txt").write_text("0\n")
    (tmp_path / "empty").mkdir()
    assert cli.resolve_scans(args, general) == mvs_io.read_list(data_root / "test.txt")
    (tmp_path / "listless").mkdir()
    shutil.copytree(data_root / "scan1", tmp_path / "listless" / "scan1")
    assert cli.resolve_scans(args, dataclasses.replace(general, root=str(tmp_path / "listless"))
                             ) == ["scan1"]
    for kind in ("general", "dtu"):
        config = dataclasses.replace(general, dataset=kind, root=str(tmp_path / "scene"))
        with pytest.raises(ValueError, match=f"holds a pair.txt itself.*--data {tmp_path}\\)"):
            cli.resolve_scans(args, config)
    with pytest.raises(ValueError, match="no scene folders found: expected <name>/pair.txt"):
        cli.resolve_scans(args, dataclasses.replace(general, root=str(tmp_path / "empty")))


def test_an_unusable_out_is_a_one_line_error(data_root, tmp_path, capsys, monkeypatch):
    a_file = tmp_path / "out.txt"
    a_file.write_text("not a folder")
    args = ["--preset", "synthetic", "--data", str(data_root), "--no-fusion"]
    assert cli.main(args + ["--out", str(a_file)]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert a_file.read_text() == "not a folder"
    monkeypatch.setattr(os, "access", lambda path, mode: False)  # root ignores chmod: simulate
    assert cli.main(args + ["--out", str(tmp_path / "new" / "out")]) == 2
    err = capsys.readouterr().err
    assert "is not writable" in err and "Traceback" not in err


def test_a_truncated_image_is_refused_before_anything_runs(data_root, tmp_path, capsys, run):
    """Every input of a scan is checked before inference: a truncated JPEG names its file, and
    no output folder is written."""
    broken = tmp_path / "data"
    shutil.copytree(data_root, broken)
    image = sorted((broken / "scan1" / "images").glob("*.jpg"))[-1]
    image.write_bytes(image.read_bytes()[: image.stat().st_size // 2])
    out = tmp_path / "out"
    checkpoint = run[0].parent / "random_small.npz"
    assert cli.main(["--preset", "synthetic", "--data", str(broken), "--checkpoint",
                     str(checkpoint), "--out", str(out), "--no-progress",
                     "--set", "model.ndepths=(16,8,8)", "eval.num_views=3"]) == 2
    err = capsys.readouterr().err
    assert image.name in err and "Traceback" not in err
    assert not (out / "scan1").exists()


def test_tnt_preset_end_to_end(tmp_path, run):
    """``--preset tnt`` on a generated T&T-layout scene with its GT cloud: the official cams_1
    sweep, dynamic fusion, and the F-score at ``--tnt-tau`` in metrics.json."""
    root = tnt_layout_scene(tmp_path / "tnt", "Family", height=HEIGHT, width=WIDTH,
                            num_views=VIEWS)
    out = tmp_path / "out"
    checkpoint = run[0].parent / "random_small.npz"
    assert cli.main(["--preset", "tnt", "--data", str(root), "--checkpoint", str(checkpoint),
                     "--out", str(out), "--no-progress", "--tnt-tau", "5",
                     "--set", "model.ndepths=(16,8,8)", "data.num_views=3",
                     f"data.max_h={HEIGHT}", f"data.max_w={WIDTH}"]) == 0
    summary = json.loads((out / "eval_summary.json").read_text())
    assert summary["data"]["tnt_cams"] == "cams_1" and summary["fusion"]["method"] == "dynamic"
    assert (out / "Family.ply").is_file() and (out / "Family.log").is_file()
    metrics = json.loads((out / "metrics.json").read_text())
    text = json.dumps(metrics)
    assert "Family" in text and "fscore" in text.lower()


def test_fusion_defaults_and_overrides():
    def config(*argv):
        return cli.build_config(cli.build_parser().parse_intermixed_args(list(argv)))

    dtu = config("--preset", "dtu").fusion
    assert (dtu.method, dtu.conf_threshold, dtu.num_consistent) == ("gipuma", 0.01, 3)
    tnt = config("--preset", "tnt").fusion
    assert (tnt.method, tnt.conf_threshold, tnt.thres_view) == ("dynamic", 0.18, 5)
    normal = config("--preset", "synthetic", "--set", "fusion.thres_view=2").fusion
    assert (normal.method, normal.thres_view, normal.conf_threshold) == ("normal", 2, 0.03)
    # --fusion takes the method's official thresholds; the older positional spelling still works
    old = config("fusion.thres_view=3", "--preset", "dtu", "--fusion", "normal", "--seed", "4")
    assert (old.fusion.method, old.fusion.thres_view, old.eval.random_seed) == ("normal", 3, 4)
    both = config("--scans", "scan1", "--set", "model.ndepths=(16,8,8)", "data.num_views=3")
    assert both.model.ndepths == (16, 8, 8) and both.data.num_views == 3
    # an override after --scans is not silently taken for a scan, nor silently moved
    with pytest.raises(ValueError, match=r"write overrides as --set model\.ndepths=\(16,8,8\)"):
        config("--scans", "scan1", "model.ndepths=(16,8,8)")


def test_image_sizes_parse_as_height_by_width_or_name_the_option():
    from ctmvs_jax.cli.common import parse_height_width

    assert parse_height_width("512x640", "--demo-size") == (512, 640)
    assert parse_height_width("96X128", "--size") == (96, 128)
    for bad in ("512", "512x640x3", "512xwide", ""):
        with pytest.raises(ValueError, match=r"^--eval-size '.*': expected HxW, e\.g\. 256x320$"):
            parse_height_width(bad, "--eval-size")

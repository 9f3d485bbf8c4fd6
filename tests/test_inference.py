"""The Predictor and the scene pipeline without compiling the network (a stand-in forward
function): the confidence rule, the compile cache and the pmap batching, atomic writes, the
per-scan manifest, refusing a used folder, ``overwrite`` replacing a scan whole (also when the new
run crashes), reusing depth maps only as one complete set, and a T&T run's outputs (the camera
log, no stale histograms). The real network runs end to end in ``test_eval_cli.py``; weights
files are ``test_weights.py``."""

import dataclasses
import hashlib
import json
import re
import shutil
import textwrap

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import run_on_two_devices, small_model_config, tnt_layout_scene
from ctmvs_jax import demo, scene_outputs as so
from ctmvs_jax.atomic import atomic_path
from ctmvs_jax.config import get_preset
from ctmvs_jax.data import io as mvs_io
from ctmvs_jax.evaluation import build_eval_dataset, infer_scene, run_evaluation, scan_views
from ctmvs_jax.predictor import Predictor, fused_confidence, resize_bilinear_cv2

SMALL = small_model_config()


# -- presets ----------------------------------------------------------------------------------

def test_dtu_preset_is_the_official_test_setting():
    config = get_preset("dtu")
    assert config.model.ndepths == (48, 32, 8)
    # scripts/test_dtu.sh passes 4.0,1.0,0.5; test.py's own default 4,2,1 is wrong
    assert config.model.depth_interval_ratios == (4.0, 1.0, 0.5)
    assert (config.data.num_views, config.data.max_h, config.data.max_w) == (5, 864, 1152)
    assert config.data.interval_scale == 1.06 and config.data.num_depth == 192


# -- confidence -------------------------------------------------------------------------------

@pytest.mark.parametrize("src,dst", [((16, 24), (64, 96)), ((32, 48), (64, 96)), ((5, 7), (13, 29)),
                                     ((40, 60), (16, 24))])
def test_resize_bilinear_matches_cv2_inter_linear(src, dst):
    x = np.random.default_rng(0).uniform(size=src).astype(np.float32)
    ours = np.asarray(resize_bilinear_cv2(jnp.asarray(x), dst))
    np.testing.assert_allclose(ours, cv2.resize(x, (dst[1], dst[0])), atol=2e-6)


def test_fused_confidence_is_the_official_product():
    rng = np.random.default_rng(1)
    c1, c2, c3 = (rng.uniform(size=(2, 64 // s, 96 // s)).astype(np.float32) for s in (4, 2, 1))
    ours = np.asarray(fused_confidence([c1, c2, c3], (64, 96)))
    for b in range(2):  # test.py: photometric_confidence * resize(conf_1) * resize(conf_2)
        expected = c3[b] * cv2.resize(c1[b], (96, 64)) * cv2.resize(c2[b], (96, 64))
        np.testing.assert_allclose(ours[b], expected, rtol=1e-5, atol=1e-7)


# -- atomic writes ----------------------------------------------------------------------------

def test_atomic_writes_leave_old_file_or_complete_new_one(tmp_path):
    target = tmp_path / "depth_est" / "00000000.pfm"
    so.write_pfm_atomic(target, np.full((4, 6), 7.0, np.float32))
    with pytest.raises(RuntimeError, match="crash"):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"Pf\n6 4\n-1.0\n" + b"\0" * 10)  # truncated payload
            raise RuntimeError("crash mid-write")
    np.testing.assert_array_equal(mvs_io.read_pfm(target)[0], 7.0)
    assert sorted(p.name for p in target.parent.iterdir()) == ["00000000.pfm"]  # no temp left
    assert (target.stat().st_mode & 0o777) == 0o644
    camera = mvs_io.Camera(np.eye(4), np.diag([100.0, 100.0, 1.0]), 425.0, 2.5, 192, 905.0)
    so.write_cam_atomic(tmp_path / "cams" / "00000000_cam.txt", camera)
    back = mvs_io.read_cam(tmp_path / "cams" / "00000000_cam.txt")
    assert (back.depth_min, back.num_depth, back.depth_max) == (425.0, 192, 905.0)


# -- predictor --------------------------------------------------------------------------------

def _fake_forward(variables, images, proj, depth_values):
    """Stand-in network: depth = red channel of the reference view x w + first sweep value."""
    depth = images[:, 0, 0] * variables["params"]["w"] + depth_values[:, :1, None]
    h, w = depth.shape[-2:]
    lead = depth.shape[:-2]
    stages = (jnp.full(lead + (h // 4, w // 4), 0.5), jnp.full(lead + (h // 2, w // 2), 0.5),
              jnp.ones_like(depth))
    return {"depth": depth, "confidence": fused_confidence(stages, (h, w)),
            "stage_confidences": stages}


def _fake_variables(w: float) -> dict:
    return {"params": {"w": np.float32(w)}, "batch_stats": {}}


def _sample(views, height, width, seed):
    rng = np.random.default_rng(seed)
    proj = {k: np.tile(np.eye(4, dtype=np.float32), (views, 2, 1, 1))
            for k in ("stage1", "stage2", "stage3")}
    return {"images": rng.uniform(size=(views, 3, height, width)).astype(np.float32),
            "proj_matrices": proj, "depth_values": np.arange(8, dtype=np.float32) + seed}


def test_predictor_compiles_once_per_shape_and_keeps_order():
    predictor = Predictor(_fake_variables(2.0), forward_fn=_fake_forward,
                          devices=jax.local_devices()[:1])
    samples = [_sample(2, 32, 32, 0), _sample(2, 32, 64, 1), _sample(2, 32, 32, 2),
               _sample(3, 32, 32, 3)]
    first = predictor.predict(samples)
    assert predictor.compiled_shapes == ((2, 32, 32, 8), (2, 32, 64, 8), (3, 32, 32, 8))
    again = predictor.predict(samples[::-1])
    assert len(predictor.compiled_shapes) == 3 and len(predictor.compile_seconds) == 3
    for sample, pred, pred2 in zip(samples, first, again[::-1]):
        expected = sample["images"][0, 0] * 2.0 + sample["depth_values"][0]
        np.testing.assert_allclose(pred.depth, expected, rtol=1e-6)
        np.testing.assert_array_equal(pred.depth, pred2.depth)
        np.testing.assert_allclose(pred.confidence, 0.25)
        h, w = sample["images"].shape[-2:]
        shapes = [c.shape for c in pred.stage_confidences]
        assert shapes == [(h // 4, w // 4), (h // 2, w // 2), (h, w)]


def test_with_variables_reuses_the_compiled_network():
    predictor = Predictor(_fake_variables(2.0), forward_fn=_fake_forward,
                          devices=jax.local_devices()[:1])
    sample = _sample(2, 32, 32, 0)
    first = predictor.predict([sample])[0]
    other = predictor.with_variables(_fake_variables(-1.0))
    second = other.predict([sample])[0]
    assert other.compiled_shapes == predictor.compiled_shapes == ((2, 32, 32, 8),)
    np.testing.assert_allclose(second.depth, sample["images"][0, 0] * -1.0 + 0.0, rtol=1e-6)
    np.testing.assert_array_equal(predictor.predict([sample])[0].depth, first.depth)  # unchanged
    with pytest.raises(ValueError, match="tree differs"):
        predictor.with_variables({"params": {"w": np.float32(1.0), "b": np.float32(0.0)},
                                  "batch_stats": {}})


def test_predictor_pmaps_over_devices_and_pads_the_last_batch(tmp_path):
    """Two forced host devices, five reference views, two per device: batches of 4, the last
    one padded from 1 to 4."""
    script = textwrap.dedent(f"""
        import json
        import numpy as np, jax
        from test_inference import _fake_forward, _sample
        from ctmvs_jax.predictor import Predictor
        p = Predictor({{"params": {{"w": np.float32(3.0)}}, "batch_stats": {{}}}},
                      forward_fn=_fake_forward, per_device_batch=2)
        samples = [_sample(2, 32, 32, s) for s in range(5)]
        out = p.predict(samples)
        err = max(float(np.abs(o.depth - (s["images"][0, 0] * 3 + s["depth_values"][0])).max())
                  for o, s in zip(out, samples))
        print(json.dumps({{"devices": p.num_devices, "batch": p.batch_size, "n": len(out),
                          "compiled": len(p.compiled_shapes), "err": err}}))
    """)
    done = run_on_two_devices(script, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result == {"devices": 2, "batch": 4, "n": 5, "compiled": 1, "err": result["err"]}
    assert result["err"] < 1e-5


# -- the scene pipeline: manifest, refusal, overwrite, reuse ----------------------------------

VIEWS = 4


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A 4-view 64x96 DTU-eval scene and its config (3 views per sample)."""
    root = demo.make_demo_scene(tmp_path_factory.mktemp("scene") / "data", seed=1, height=64,
                                width=96, num_views=VIEWS)
    config = get_preset("synthetic")
    data = dataclasses.replace(config.data, dataset="dtu_eval", root=str(root), num_views=3)
    # eval.num_views=None: data.num_views is the views per depth map (the preset's 5 > 4 views)
    return dataclasses.replace(config, model=SMALL, data=data,
                               eval=dataclasses.replace(config.eval, num_views=None))


@pytest.fixture(scope="module")
def fake_predictor():
    return Predictor(_fake_variables(2.0), SMALL, forward_fn=_fake_forward,
                     devices=jax.local_devices()[:1])


class _CrashAfter:
    """A predictor that fails on its ``n``-th call (a run dying mid-scan)."""

    def __init__(self, predictor, n):
        self.inner, self.n, self.calls = predictor, n, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def predict(self, samples):
        self.calls += 1
        if self.calls >= self.n:
            raise RuntimeError("killed mid-scan")
        return self.inner.predict(samples)


def _evaluate(config, out, predictor, weights, **kwargs):
    return run_evaluation(config, out, variables=None, predictor=predictor, scans=["scan1"],
                          run_fusion=False,
                          run_metrics=False, previews=False, progress=False, weights=weights,
                          **kwargs)


def _depth(out, view):
    return mvs_io.read_pfm(out / "scan1" / "depth_est" / f"{view:08d}.pfm")[0]


def test_the_manifest_records_what_produced_each_depth_map(scene, fake_predictor, tmp_path):
    weights = {"checkpoint": "/ckpt/a.npz", "sha256": "ab" * 32, "random_weights": False}
    summary = _evaluate(scene, tmp_path, fake_predictor, weights)
    manifest = json.loads((tmp_path / "scan1" / so.MANIFEST_NAME).read_text())
    assert manifest["weights"] == weights and manifest["complete"] is True
    assert manifest["expected_views"] == list(range(VIEWS)) and manifest["resolution"] == [64, 96]
    assert manifest["config_digest"] == so.config_digest(scene.model, scene.data)
    for view in range(VIEWS):
        record = manifest["views"][str(view)]
        depth_file = tmp_path / "scan1" / "depth_est" / f"{view:08d}.pfm"
        assert record["depth_sha256"] == hashlib.sha256(depth_file.read_bytes()).hexdigest()
    assert summary["checkpoint"] == "/ckpt/a.npz" and summary["random_weights"] is False
    assert summary["per_scan"]["scan1"]["provenance"]["weights"] == weights
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left
    # another digest for other inputs, the same for another data root or loader threads
    other = dataclasses.replace(scene.data, num_views=2)
    assert so.config_digest(scene.model, other) != manifest["config_digest"]
    moved = dataclasses.replace(scene.data, root="/elsewhere", num_workers=7)
    assert so.config_digest(scene.model, moved) == manifest["config_digest"]


def test_a_new_run_into_a_used_folder_is_refused(scene, fake_predictor, tmp_path):
    _evaluate(scene, tmp_path, fake_predictor, {"checkpoint": "first"})
    before = _depth(tmp_path, 0)
    second = fake_predictor.with_variables(_fake_variables(-5.0))
    with pytest.raises(so.OutputsError, match=r"already holds depth maps of scan1 .*--overwrite"):
        _evaluate(scene, tmp_path, second, {"checkpoint": "second"})
    np.testing.assert_array_equal(_depth(tmp_path, 0), before)
    with pytest.raises(so.OutputsError, match="--overwrite"):  # the pipeline's own entry too
        infer_scene(second, build_eval_dataset(scene.data, ["scan1"]), "scan1", tmp_path, progress=False)
    assert json.loads((tmp_path / "eval_summary.json").read_text())["checkpoint"] == "first"


def test_overwrite_replaces_a_scan_whole_even_when_the_new_run_crashes(scene, fake_predictor,
                                                                       tmp_path):
    _evaluate(scene, tmp_path, fake_predictor, {"checkpoint": "first"})
    old = [_depth(tmp_path, v) for v in range(VIEWS)]
    second = fake_predictor.with_variables(_fake_variables(-5.0))
    with pytest.raises(RuntimeError, match="killed mid-scan"):  # dies after view 0 is written
        _evaluate(scene, tmp_path, _CrashAfter(second, 2), {"checkpoint": "second"},
                  overwrite=True)
    for view in range(VIEWS):  # the old set, complete and still consistent with its manifest
        np.testing.assert_array_equal(_depth(tmp_path, view), old[view])
    manifest = so.verify_scan(tmp_path / "scan1", range(VIEWS))
    assert manifest["weights"] == {"checkpoint": "first"}
    assert not (tmp_path / "eval_summary.json").exists()  # no stale claim of a complete run
    _evaluate(scene, tmp_path, second, {"checkpoint": "second"}, overwrite=True)
    manifest = so.verify_scan(tmp_path / "scan1", range(VIEWS))
    assert manifest["weights"] == {"checkpoint": "second"}
    for view in range(VIEWS):
        assert not np.array_equal(_depth(tmp_path, view), old[view])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_a_dtu_eval_root_that_is_missing_or_holds_no_gt_is_said(scene, fake_predictor, tmp_path,
                                                                 caplog):
    """``dtu_eval_root`` (``--dtu-eval-root``) mistyped: an error naming it before any work (it
    gave a run without cloud metrics, silently); a folder without this scan's GT: a warning
    naming the files looked for."""
    out = tmp_path / "out"
    missing = tmp_path / "SampleSet"
    with pytest.raises(FileNotFoundError, match=re.escape(f"not found: {missing.resolve()}")):
        _evaluate(scene, out, fake_predictor, None, dtu_eval_root=missing)
    assert not out.exists()
    missing.mkdir()
    with caplog.at_level("WARNING", logger="ctmvs_jax.scan_metrics"):
        summary = run_evaluation(scene, out, variables=None, predictor=fake_predictor,
                                 scans=["scan1"], fusion_config=scene.fusion, previews=False,
                                 progress=False, dtu_eval_root=missing)
    assert "metrics" not in summary["per_scan"]["scan1"]
    assert (f"scan1: no cloud metrics: no GT for scan 1 under {missing.resolve()} (expected "
            f"ObsMask/ObsMask1_10.mat or Points/stl/stl001_total.ply)") in caplog.text


def test_outputs_that_would_replace_the_input_scan_folder_are_refused(scene, fake_predictor,
                                                                      tmp_path):
    """``--out`` equal to ``--data`` made ``OUT/scan1`` the input folder: the swap-in of the
    outputs deleted its images, cams and pair.txt. Refused before any work, the input kept."""
    root = tmp_path / "data"
    shutil.copytree(scene.data.root, root)
    config = dataclasses.replace(scene, data=dataclasses.replace(scene.data, root=str(root)))
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    for out in (root, tmp_path / "data" / "."):
        with pytest.raises(so.OutputsError, match=re.escape(
                f"would replace its input folder {(root / 'scan1').resolve()}")):
            _evaluate(config, out, fake_predictor, None)
    with pytest.raises(so.OutputsError, match="would replace its input folder"):
        infer_scene(fake_predictor, build_eval_dataset(config.data, ["scan1"]), "scan1", root,
                    progress=False)
    with pytest.raises(so.OutputsError, match="would replace its input folder"):
        _evaluate(config, root, None, None, run_inference=False)
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before
    so.refuse_input_folder(root / "scan1" / "out" / "scan1", root / "scan1")  # inside: fine


def test_a_truncated_gt_depth_map_is_refused_before_any_inference(scene, fake_predictor,
                                                                   tmp_path):
    """GT depth maps (``depth_gt/``, read for the error previews and depth metrics) are checked
    with the other inputs: a truncated one stopped the run only after inference."""
    root = tmp_path / "data"
    shutil.copytree(scene.data.root, root)
    config = dataclasses.replace(scene, data=dataclasses.replace(scene.data, root=str(root)))
    gt = root / "scan1" / "depth_gt" / "00000002.pfm"
    gt.write_bytes(gt.read_bytes()[:-100])
    counting = _CrashAfter(fake_predictor, 10 ** 6)
    with pytest.raises(mvs_io.MVSFormatError, match=re.escape(f"{gt}:4: expected 6144 float32")):
        _evaluate(config, tmp_path / "out", counting, None)
    assert counting.calls == 0


def test_reuse_refuses_incomplete_or_mixed_sets_and_keeps_the_provenance(scene, fake_predictor,
                                                                         tmp_path):
    weights = {"checkpoint": None, "random_weights": True, "seed": 3}
    _evaluate(scene, tmp_path, fake_predictor, weights)
    reused = _evaluate(scene, tmp_path, None, None, run_inference=False)
    assert reused["random_weights"] is True and reused["checkpoint"] is None
    assert reused["per_scan"]["scan1"]["provenance"]["weights"] == weights
    assert reused["reused_depth_maps"] is True
    scan_dir = tmp_path / "scan1"
    # a view of another run beside these ones, and one missing
    so.write_pfm_atomic(scan_dir / "depth_est" / "00000002.pfm", np.zeros((64, 96), np.float32))
    (scan_dir / "depth_est" / "00000003.pfm").unlink()
    with pytest.raises(so.OutputsError) as err:
        _evaluate(scene, tmp_path, None, None, run_inference=False)
    message = str(err.value)
    assert "missing views 3" in message and "views 2 differ" in message
    assert "\n" not in message
    so.write_pfm_atomic(scan_dir / "depth_est" / "00000007.pfm", np.zeros((64, 96), np.float32))
    with pytest.raises(so.OutputsError, match="views 7 not written by the run"):
        so.verify_scan(scan_dir, [0, 1])
    (scan_dir / so.MANIFEST_NAME).unlink()
    with pytest.raises(so.OutputsError, match="no manifest.json"):
        so.verify_scan(scan_dir, [0, 1])
    # nothing there at all (--skip-inference into a new --out): said as such
    with pytest.raises(so.OutputsError, match=r"scan9: no depth maps to reuse .*run inference "
                                              r"first, without --skip-inference"):
        so.verify_scan(tmp_path / "scan9", [0, 1])
    assert scan_views(build_eval_dataset(scene.data, ["scan1"]), "scan1") == list(range(VIEWS))


def test_written_views_reads_ids_of_any_width(tmp_path):
    """``{vid:08}`` widens beyond 8 digits for ids >= 1e8: those names are views too; an
    all-digit name that is no id's ``{vid:08}`` (``1.pfm``) is refused, naming the file."""
    depth_est = tmp_path / "depth_est"
    depth_est.mkdir()
    for name in ("00000005.pfm", "123456789.pfm", "1234567890.pfm", "00000005.png",
                 "00000005_final.pfm", "abc.pfm", ".00000007.pfm.x.tmp.pfm"):
        (depth_est / name).write_bytes(b"")
    assert so.written_views(tmp_path) == [5, 123456789, 1234567890]
    assert so.scan_is_used(tmp_path)
    for name in ("1.pfm", "000000012.pfm"):
        (depth_est / name).write_bytes(b"")
        with pytest.raises(so.OutputsError, match=re.escape(f"{depth_est.resolve() / name}: not a")):
            so.written_views(tmp_path)
        (depth_est / name).unlink()


@pytest.fixture
def tnt_run(fake_predictor, tmp_path):
    """``(evaluate, gt_dir, out)``: a 4-view T&T-layout scene with the toolbox's crop file and
    trans.txt beside its GT, and ``evaluate(**kwargs)``, :func:`run_evaluation` of it into
    ``out`` with the stand-in network (its scan's record; the whole summary with
    ``full_summary=True``)."""
    root = tnt_layout_scene(tmp_path / "tnt", "Family", num_views=VIEWS)
    config = get_preset("tnt")
    config = dataclasses.replace(config, model=SMALL, data=dataclasses.replace(
        config.data, root=str(root), num_views=3, max_h=64, max_w=96))
    gt_dir = root / "intermediate" / "Family"
    big = 1e4
    (gt_dir / "Family.json").write_text(json.dumps({
        "class_name": "SelectionPolygonVolume", "orthogonal_axis": "Z", "axis_min": -big,
        "axis_max": big, "bounding_polygon": [[-big, -big, 0], [big, -big, 0], [big, big, 0],
                                              [-big, big, 0]]}))
    np.savetxt(gt_dir / "Family_trans.txt", np.eye(4))
    out = tmp_path / "out"

    def evaluate(full_summary: bool = False, **kwargs):
        summary = run_evaluation(config, out, variables=None, predictor=fake_predictor,
                                 fusion_config=config.fusion, scans=["Family"], tnt_tau=5.0,
                                 previews=False, progress=False, **kwargs)
        return summary if full_summary else summary["per_scan"]["Family"]

    return evaluate, gt_dir, out


def test_a_tnt_run_without_the_toolbox_protocol_leaves_no_stale_histograms(tnt_run):
    """The histograms of an earlier run with the toolbox protocol would contradict this run's
    metrics.json: a run that writes none removes them (``overwrite`` and reuse alike)."""
    evaluate, gt_dir, out = tnt_run
    histograms = out / "Family_tnt_histograms.json"
    first = evaluate()
    assert first["metrics"]["histograms_file"] == str(histograms) and histograms.is_file()
    (gt_dir / "Family.json").unlink()  # the crop file gone: the F-score alone
    second = evaluate(overwrite=True)
    assert second["metrics"]["protocol"].startswith("F-score only")
    assert "histograms_file" not in json.loads((out / "metrics.json").read_text())["results"][
        "Family"]
    assert not histograms.exists()
    histograms.write_text("{}")  # reusing the depth maps (fusion, metrics again) as well
    evaluate(run_inference=False)
    assert not histograms.exists()


def test_a_run_without_cloud_metrics_leaves_no_earlier_metric_tables(tnt_run):
    """metrics.json / .md of an earlier run describe another cloud: a run that computes none
    (metrics off, or no GT) removes them instead of leaving them beside its own outputs."""
    evaluate, gt_dir, out = tnt_run
    evaluate()
    assert (out / "metrics.json").is_file() and (out / "metrics.md").is_file()
    summary = evaluate(full_summary=True, run_metrics=False, overwrite=True)
    assert summary["metrics_files"] == {}
    assert not (out / "metrics.json").exists() and not (out / "metrics.md").exists()
    evaluate(overwrite=True)
    (gt_dir / "Family.ply").unlink()  # no GT cloud: fusion runs, no cloud metrics
    evaluate(run_inference=False)
    assert not (out / "metrics.json").exists()


def test_overwrite_refused_by_the_input_check_keeps_the_earlier_results(tnt_run):
    """``overwrite`` with an input that fails the check before compiling (here a truncated
    image): nothing new is written, so the earlier cloud, camera log, metric tables and summary
    stay (they were deleted before the check, leaving the scan folder without its cloud)."""
    evaluate, gt_dir, out = tnt_run
    evaluate()
    kept = ["Family.ply", "Family.log", "metrics.json", "metrics.md", "eval_summary.json"]
    before = {name: (out / name).read_bytes() for name in kept}
    image = gt_dir / "images" / "00000002.jpg"
    image.write_bytes(image.read_bytes()[:200])
    with pytest.raises(mvs_io.MVSFormatError, match=re.escape(f"{image}: expected a complete")):
        evaluate(overwrite=True)
    assert {name: (out / name).read_bytes() for name in kept} == before


def test_a_tnt_run_writes_the_camera_log_beside_the_cloud(tnt_run):
    """``{scene}.log`` beside ``{scene}.ply``: the written cams' camera-to-world poses in the
    toolbox's format, views in id order (the cameras of the input, T&T keeps extrinsics)."""
    from ctmvs_jax.metrics import read_trajectory

    evaluate, gt_dir, out = tnt_run
    record = evaluate()
    assert record["fusion"]["log"] == str(out / "Family.log")
    assert (out / "Family.ply").is_file()
    views = so.written_views(out / "Family")
    assert views == list(range(VIEWS))
    poses = read_trajectory(out / "Family.log")
    extrinsics = [mvs_io.read_cam(out / "Family" / "cams" / f"{v:08d}_cam.txt").extrinsic
                  for v in views]
    np.testing.assert_allclose(poses, np.linalg.inv(np.asarray(extrinsics, np.float64)),
                               atol=1e-9)
    inputs = [mvs_io.read_cam(gt_dir / "cams_1" / f"{v:08d}_cam.txt", require_sweep=False)
              for v in views]
    np.testing.assert_allclose(poses @ [c.extrinsic for c in inputs],
                               np.tile(np.eye(4), (VIEWS, 1, 1)), atol=1e-5)
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]

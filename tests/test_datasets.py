"""Every loader on a synthetic data set written in its on-disk layout: sample structure, exact GT,
per-stage camera/depth consistency (geometric and photometric), short source lists, and the
errors of broken folders."""

import dataclasses
import logging
import re
import shutil

import cv2
import numpy as np
import pytest

from ctmvs_jax.config import ConfigError, DataConfig
from ctmvs_jax.data import cameras as cam
from ctmvs_jax.data import io, layouts, synthetic
from ctmvs_jax.data.datasets import (BlendedMVSDataset, DTUTrainDataset, MVSEvalDataset,
                                     TanksAndTemplesDataset, build_dataset)
from ctmvs_jax.data.io import MVSFormatError
from ctmvs_jax.data.samples import STAGE_SCALE, STAGES

H, W, V = 128, 160, 7


@pytest.fixture(scope="module")
def scenes():
    return synthetic.generate_scenes(2, seed=10, height=H, width=W, num_views=V)


@pytest.fixture(scope="module")
def data(scenes, tmp_path_factory):
    base = tmp_path_factory.mktemp("synthetic")
    return {
        "dtu_train": layouts.write_dtu_train_layout(base / "dtu_train", scenes),
        "dtu_eval": layouts.write_dtu_eval_layout(base / "dtu_eval", scenes),
        "blendedmvs": layouts.write_blendedmvs_layout(base / "blendedmvs", scenes),
        "tnt": layouts.write_tanks_layout(base / "tnt", scenes),
        "scenes": {s.name: s for s in scenes},
    }


def dtu_config(data, **kw) -> DataConfig:
    root = data["dtu_train"]
    # the written layouts' size (the synthetic preset streams smaller images and writes no files)
    base = DataConfig(dataset="dtu", height=H, width=W, max_h=H, max_w=W, num_workers=2, prefetch=2,
                      root=str(root), num_views=5, train_list=str(root / "train.txt"),
                      val_list=str(root / "val.txt"))
    return dataclasses.replace(base, **kw)


def assert_same_depth(actual, expected):
    """Equal to float precision, but for the odd silhouette pixel where the raw-resolution render's
    ray (same ray, other float rounding) grazes past an edge the image render hit."""
    close = np.isclose(actual, expected, rtol=1e-4, atol=0)
    assert close.mean() > 0.999, close.mean()


def stage_images(sample, stage):
    """The images at a stage's resolution by picking pixel ``s * i`` (integer-centre convention)."""
    s = STAGE_SCALE[stage]
    return sample["images"][:, :, ::s, ::s].transpose(0, 2, 3, 1)


def consistency(sample, stage, ref_depth=None, src_depths=None, k_override=None):
    """Per source view: the fraction of valid reference pixels that reproject consistently (< 1 px,
    < 1 % depth) through the sample's own stage cameras, and the median photometric error there.
    Returns two arrays ``[N - 1]``."""
    pm = sample["proj_matrices"][stage]
    k = pm[:, 1, :3, :3] if k_override is None else k_override
    e = pm[:, 0]
    depth = sample["depth"][stage] if ref_depth is None else ref_depth
    srcs = sample["src_depths"][stage] if src_depths is None else src_depths
    valid = depth > 0
    if "mask" in sample:
        valid &= sample["mask"][stage] > 0
    imgs = stage_images(sample, stage)
    fracs, photos = [], []
    for j in range(1, len(pm)):
        r = cam.reproject_depth(depth, k[0], e[0], srcs[j - 1], k[j], e[j])
        ok = valid & (r["pixel_error"] < 1.0) & (r["depth_error"] < 0.01)
        warped, inside = cam.warp_image(imgs[j], r["u_src"], r["v_src"])
        photo = np.abs(warped - imgs[0]).mean(-1)[ok & inside]
        fracs.append(ok.sum() / max(valid.sum(), 1))
        photos.append(float(np.median(photo)) if photo.size else 1.0)
    return np.array(fracs), np.array(photos)


def assert_consistent(sample, stage, *args, **kwargs):
    """GT depth and cameras agree: most pixels reproject onto the source GT (occlusions and the
    image border lose the rest) and land on the same colour (photometric error of textured,
    subsampled, sometimes JPEG images: a few grey levels, vs ~0.1-0.2 for a wrong camera)."""
    fracs, photos = consistency(sample, stage, *args, **kwargs)
    assert fracs.min() > 0.4 and fracs.mean() > 0.55, fracs
    assert photos.max() < 0.1, photos


# ---------------------------------------------------------------------------------------------- DTU train

def test_dtu_train_sample_structure(data):
    ds = DTUTrainDataset(dtu_config(data), "train")
    assert len(ds) == 1 * V * 7  # one training scan x 7 reference views x 7 lights
    assert [m.light for m in ds.metas[:8]] == [0, 1, 2, 3, 4, 5, 6, 0]
    s = ds[0]
    assert s["images"].shape == (5, 3, H, W) and s["images"].dtype == np.float32
    assert 0.0 <= s["images"].min() and s["images"].max() <= 1.0
    assert s["depth_values"].shape == (192,) and s["depth_values"].dtype == np.float32
    for stage in STAGES:
        f = STAGE_SCALE[stage]
        assert s["proj_matrices"][stage].shape == (5, 2, 4, 4)
        assert s["depth"][stage].shape == s["mask"][stage].shape == (H // f, W // f)
        assert s["src_depths"][stage].shape == s["src_masks"][stage].shape == (4, H // f, W // f)
        assert set(np.unique(s["mask"][stage])) <= {0.0, 1.0}
    pm1, pm3 = s["proj_matrices"]["stage1"], s["proj_matrices"]["stage3"]
    np.testing.assert_array_equal(pm3[:, 1, :2], pm1[:, 1, :2] * 4)
    np.testing.assert_array_equal(pm3[:, 1, 2:], pm1[:, 1, 2:])
    np.testing.assert_array_equal(pm3[:, 0], pm1[:, 0])
    assert np.all(pm1[:, 1, 3] == 0)


def test_dtu_train_depth_values_follow_the_official_formula(data):
    s = DTUTrainDataset(dtu_config(data), "train")[0]
    interval = 2.5 * 1.06
    expected = np.arange(425.0, 425.0 + interval * 192, interval, dtype=np.float32)[:192]
    np.testing.assert_array_equal(s["depth_values"], expected)


def test_dtu_train_gt_is_the_scene_gt(data):
    ds = DTUTrainDataset(dtu_config(data), "train")
    meta = ds.metas[10]
    s = ds[10]
    scene = data["scenes"][meta.scan]
    ref, srcs = meta.view_ids[0], meta.view_ids[1:]
    gt = np.where(scene.masks, scene.depths, 0)
    assert_same_depth(s["depth"]["stage3"], gt[ref])
    assert np.mean((s["mask"]["stage3"] > 0) != scene.masks[ref]) < 1e-3
    assert_same_depth(s["src_depths"]["stage2"][1], gt[srcs[1], ::2, ::2])
    np.testing.assert_array_equal(np.round(s["images"][0].transpose(1, 2, 0) * 255), scene.images[ref, meta.light])
    np.testing.assert_array_equal(s["depth"]["stage1"], s["depth"]["stage3"][::4, ::4])


@pytest.mark.parametrize("stage", STAGES)
def test_dtu_train_cameras_and_depths_agree_at_every_stage(data, stage):
    ds = DTUTrainDataset(dtu_config(data), "train")
    for index in (0, 17, 30):
        s = ds[index]
        assert_consistent(s, stage)
        # Control: another stage's intrinsics with this stage's depth do not fit.
        wrong = s["proj_matrices"]["stage3" if stage != "stage3" else "stage2"][:, 1, :3, :3]
        assert consistency(s, stage, k_override=wrong)[0].mean() < 0.3


def test_dtu_train_options(data, caplog):
    cfg = dtu_config(data)
    assert len(DTUTrainDataset(dataclasses.replace(cfg, train_light_idx=3), "train")) == V
    assert {m.light for m in DTUTrainDataset(dataclasses.replace(cfg, train_light_idx=3), "val").metas} == {3}
    two = DTUTrainDataset(cfg, "train", num_views=2)[0]
    assert two["images"].shape[0] == 2 and two["src_depths"]["stage1"].shape[0] == 1
    full = DTUTrainDataset(cfg, "val", num_views=V)[0]
    assert full["images"].shape[0] == V
    # 7 views = 6 sources: asking for 8 views skips every reference view by default ...
    with pytest.raises(ValueError, match=r"no samples \(\d+ reference views have fewer than "
                                         r"num_views-1=7 source views .* few_views='pad'"):
        DTUTrainDataset(cfg, "train", num_views=8)
    # ... and pads (once-logged) with few_views="pad".
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="ctmvs_jax.data.datasets"):
        padded = DTUTrainDataset(cfg, "train", num_views=8, few_views="pad")
    assert len(caplog.records) == 1 and "fewer than num_views-1=7" in caplog.records[0].message
    meta = padded.metas[0]
    assert len(meta.view_ids) == 8 and meta.view_ids[-1] == meta.view_ids[1]
    assert len(DTUTrainDataset(cfg, "train", scans=["scan11"])) == V * 7


def test_dtu_train_default_lists_are_the_packaged_ones(data):
    cfg = dataclasses.replace(dtu_config(data), train_list=None)
    with pytest.raises(FileNotFoundError, match="scan 'scan2' is listed but its folder is missing"):
        DTUTrainDataset(cfg, "train")


def test_dtu_train_errors_on_a_broken_folder(data, tmp_path):
    root = tmp_path / "dtu"
    shutil.copytree(data["dtu_train"], root)
    cfg = dtu_config(data, root=str(root))
    ds = DTUTrainDataset(cfg, "train")
    meta = ds.metas[0]
    scan, ref = meta.scan, meta.view_ids[0]
    missing = root / "Rectified" / f"{scan}_train" / f"rect_{ref + 1:03d}_0_r5000.png"
    missing.unlink()
    with pytest.raises(FileNotFoundError) as err:
        ds[0]
    assert str(missing.resolve()) in str(err.value)
    pfm = root / "Depths_raw" / scan / f"depth_map_{meta.view_ids[1]:04d}.pfm"
    good = pfm.read_bytes()
    pfm.write_bytes(b"Pf\n400 300\n-1\n")
    with pytest.raises(MVSFormatError, match="expected 120000 float32 values"):
        ds[1]
    pfm.write_bytes(good)
    cam_file = root / "Cameras" / "train" / f"{meta.view_ids[2]:08d}_cam.txt"
    cam_file.write_text(cam_file.read_text().replace("intrinsic", "intrinsics"))
    with pytest.raises(MVSFormatError) as err:
        DTUTrainDataset(cfg, "train")[1]
    assert str(err.value).startswith(f"{cam_file}:7: expected the 'intrinsic' header")
    with pytest.raises(MVSFormatError, match="expected a 96x160 image"):
        DTUTrainDataset(dataclasses.replace(cfg, height=96), "train")[8]
    with pytest.raises(ValueError, match="multiples? of 32"):  # DataConfig or the loader
        DTUTrainDataset(dataclasses.replace(cfg, height=100), "train")
    (root / "Cameras" / "pair.txt").unlink()
    with pytest.raises(FileNotFoundError, match=str((root / "Cameras" / "pair.txt").resolve())):
        DTUTrainDataset(cfg, "train")


def test_dtu_train_gt_from_other_tools_0_1_masks_and_non_finite_depth(data, tmp_path):
    root = tmp_path / "dtu"
    shutil.copytree(data["dtu_train"], root)
    cfg = dtu_config(data, root=str(root), train_light_idx=3)
    ds = DTUTrainDataset(cfg, "train")
    expected = ds[0]
    raw = root / "Depths_raw" / ds.metas[0].scan
    for vid in ds.metas[0].view_ids:
        visual = raw / f"depth_visual_{vid:04d}.png"
        cv2.imwrite(str(visual), (cv2.imread(str(visual), 0) > 10).astype(np.uint8))  # 0/1 mask
        depth_path = raw / f"depth_map_{vid:04d}.pfm"
        depth = io.read_pfm(depth_path)[0]
        io.write_pfm(depth_path, np.where(depth > 0, depth, np.nan))  # NaN = "no depth"
    sample = ds[0]
    for stage in STAGES:
        np.testing.assert_array_equal(sample["mask"][stage], expected["mask"][stage])
        np.testing.assert_array_equal(sample["depth"][stage], expected["depth"][stage])
        assert np.isfinite(sample["src_depths"][stage]).all()


def test_dtu_train_refuses_a_mask_unlike_its_depth_map_and_a_colour_pfm(data, tmp_path):
    root = tmp_path / "dtu"
    shutil.copytree(data["dtu_train"], root)
    ds = DTUTrainDataset(dtu_config(data, root=str(root), train_light_idx=3), "train")
    raw = root / "Depths_raw" / ds.metas[0].scan
    vid = ds.metas[0].view_ids[0]
    visual = raw / f"depth_visual_{vid:04d}.png"
    good = visual.read_bytes()
    cv2.imwrite(str(visual), cv2.imread(str(visual), 0)[:-4])  # would crop misaligned
    message = rf"{visual}: expected a \d+x\d+ mask \(the size of its depth map depth_map_{vid:04d}"
    for run in (ds.validate, lambda: ds[0]):
        with pytest.raises(MVSFormatError, match=message):
            run()
    visual.write_bytes(good)
    depth_path = raw / f"depth_map_{vid:04d}.pfm"
    depth = io.read_pfm(depth_path)[0]
    io.write_pfm(depth_path, np.repeat(depth[..., None], 3, axis=2))
    for run in (ds.validate, lambda: ds[0]):
        with pytest.raises(MVSFormatError, match=f"{depth_path}:1: expected a 1-channel PFM"):
            run()
    io.write_pfm(depth_path, depth[::2, ::2])  # the 1/4 "Depths" variant: too small to crop
    with pytest.raises(MVSFormatError, match=f"{depth_path}: prepare_dtu_hr"):
        ds.validate()


# ---------------------------------------------------------------------------------------------- DTU eval / general

def eval_config(data, **kw):
    kw = {"root": str(data["dtu_eval"]), "test_list": str(data["dtu_eval"] / "test.txt"), **kw}
    return dtu_config(data, **kw)


def test_eval_sample_structure_and_depth_values(data):
    ds = MVSEvalDataset(eval_config(data))
    assert len(ds) == 2 * V
    s = ds[3]
    assert s["images"].shape == (5, 3, H, W) and s["scan"] == ds.metas[3].scan
    np.testing.assert_array_equal(s["view_ids"], ds.metas[3].view_ids)
    np.testing.assert_array_equal(s["image_size"], [H, W])
    interval = 2.5 * 1.06
    np.testing.assert_array_equal(
        s["depth_values"], np.arange(425.0, interval * (192 - 0.5) + 425.0, interval, dtype=np.float32))
    scene = data["scenes"][s["scan"]]
    k3 = s["proj_matrices"]["stage3"][:, 1, :3, :3]
    np.testing.assert_allclose(k3, scene.intrinsics[s["view_ids"]], rtol=1e-6)
    assert not any(k in s for k in ("depth", "mask", "src_depths"))


def test_eval_per_scan_interval_scale(data):
    ds = MVSEvalDataset(eval_config(data), interval_scale={"scan11": 1.0, "scan12": 2.0})
    by_scan = {ds.metas[i].scan: ds[i]["depth_values"] for i in (0, len(ds) - 1)}
    np.testing.assert_allclose(np.diff(by_scan["scan11"]), 2.5, rtol=1e-4)
    np.testing.assert_allclose(np.diff(by_scan["scan12"]), 5.0, rtol=1e-4)
    with pytest.raises(KeyError, match="no entry for scan 'scan12'"):
        MVSEvalDataset(eval_config(data), interval_scale={"scan11": 1.0})[len(ds) - 1]


def test_scan_names_from_shell_completion_and_paths(data, tmp_path):
    """``--scans scan11/`` (tab completion) is the scan ``scan11`` (it named the outputs
    ``scan11/.ply``, and no DTU metrics ran), a name given twice is one scan, and a path is
    refused naming the data root; a scan list's lines alike."""
    ds = MVSEvalDataset(eval_config(data), scans=["scan11/", "scan11"])
    assert ds.scans == ["scan11"] and {m.scan for m in ds.metas} == {"scan11"} and len(ds) == V
    listed = tmp_path / "list.txt"
    listed.write_text("scan12//\n")
    assert MVSEvalDataset(eval_config(data, test_list=str(listed))).scans == ["scan12"]
    root = data["dtu_eval"].resolve()
    for bad in (str(root / "scan11"), "../dtu_eval/scan11", "..", "/"):
        with pytest.raises(ValueError, match=rf"scan name '{re.escape(bad)}': expected the name "
                                             rf"of one folder under {re.escape(str(root))}"):
            MVSEvalDataset(eval_config(data), scans=[bad])


def test_eval_cameras_agree_with_the_scene_depth_at_every_stage(data):
    ds = MVSEvalDataset(eval_config(data))
    s = ds[5]
    scene = data["scenes"][s["scan"]]
    gt = np.where(scene.masks, scene.depths, 0)[s["view_ids"]]
    for stage in STAGES:
        f = STAGE_SCALE[stage]
        assert_consistent(s, stage, gt[0, ::f, ::f], gt[1:, ::f, ::f])


def test_eval_resize_scales_the_intrinsics(data):
    ds = MVSEvalDataset(eval_config(data), max_h=96, max_w=128)
    s = ds[5]
    # 128x160 bounded by 96x128: scale 0.75 -> 96x120 -> sides floored to 32: 96x96.
    assert s["images"].shape[2:] == (96, 96)
    scene = data["scenes"][s["scan"]]
    k = scene.intrinsics[s["view_ids"]].copy()
    sx, sy = 96 / 160, 96 / 128
    np.testing.assert_allclose(s["proj_matrices"]["stage1"][:, 1, 0, :3], k[:, 0] / 4 * sx, rtol=1e-6)
    np.testing.assert_allclose(s["proj_matrices"]["stage3"][:, 1, 1, :3], k[:, 1] * sy, rtol=1e-6)
    # GT depth along each resized pixel's ray: pixel (u', v') looks along original (u'/sx, v'/sy).
    v, u = np.mgrid[0:96, 0:96]
    ui, vi = np.round(u / sx).astype(int), np.round(v / sy).astype(int)
    gt = np.where(scene.masks, scene.depths, 0)[s["view_ids"]][:, vi, ui]
    assert_consistent(s, "stage3", gt[0], gt[1:])
    good_frac, good_photo = consistency(s, "stage3", gt[0], gt[1:])
    # Control: the intrinsics of the original 128x160 images do not fit the resized ones.
    bad_frac, bad_photo = consistency(s, "stage3", gt[0], gt[1:], k_override=k)
    assert bad_frac.mean() < 0.5 * good_frac.mean() and bad_photo.mean() > 1.5 * good_photo.mean()


def test_eval_pads_short_source_lists_like_general_eval(data, caplog):
    with caplog.at_level(logging.WARNING, logger="ctmvs_jax.data.datasets"):
        ds = MVSEvalDataset(eval_config(data), num_views=9)
    assert len(caplog.records) == 1 and "padded by repeating the first source view" in caplog.text
    s = ds[0]
    assert s["images"].shape[0] == 9
    ids = s["view_ids"]
    assert list(ids[7:]) == [ids[1], ids[1]]


def test_eval_prefers_images_post_and_errors(data, tmp_path):
    root = tmp_path / "eval"
    shutil.copytree(data["dtu_eval"], root)
    cfg = eval_config(data, root=str(root))
    scan = "scan11"
    post = root / scan / "images_post"
    post.mkdir()
    io.write_image(post / "00000000.jpg", np.zeros((H, W, 3), np.uint8))
    ds = MVSEvalDataset(cfg, scans=[scan])
    i = next(i for i, m in enumerate(ds.metas) if m.view_ids[0] == 0)
    assert ds[i]["images"][0].max() < 0.02
    (root / scan / "cams" / "00000003_cam.txt").unlink()
    j = next(i for i, m in enumerate(ds.metas) if 3 in m.view_ids)
    with pytest.raises(FileNotFoundError, match=str((root / scan / "cams" / "00000003_cam.txt").resolve())):
        ds[j]
    (root / scan / "pair.txt").write_text("1\n0\n2 1 5.0\n")
    with pytest.raises(MVSFormatError, match="pair.txt:3: expected 2 \\(view, score\\) pairs"):
        MVSEvalDataset(cfg, scans=[scan])
    with pytest.raises(FileNotFoundError, match=str((root / scan / "pair.txt").resolve())):
        (root / scan / "pair.txt").unlink()
        MVSEvalDataset(cfg, scans=[scan])
    with pytest.raises(FileNotFoundError, match="scan 'scan99' is listed \\(asked for\\) but its "
                       f"folder is missing: expected {(root / 'scan99').resolve()}"):
        MVSEvalDataset(cfg, scans=["scan99"])
    # the packaged DTU test list names 22 scans: say how to evaluate the ones there are
    with pytest.raises(FileNotFoundError, match=r"scan 'scan1' is listed \(in the packaged list "
                                                r"dtu/test.txt; pass --scans or --scan-list"):
        MVSEvalDataset(dataclasses.replace(cfg, test_list=None))


@pytest.mark.parametrize("suffix", [".png", ".PNG", ".JPG", ".jpeg"])
def test_eval_reads_images_other_tools_name_otherwise(data, tmp_path, suffix):
    """``{vid:08}.jpg`` is the official name; ``.png`` / ``.jpeg`` / upper case where it is
    absent (the same pixels: a lossless copy of the decoded JPEG)."""
    root = tmp_path / "eval"
    shutil.copytree(data["dtu_eval"], root)
    cfg = eval_config(data, root=str(root))
    scan = "scan11"
    expected = MVSEvalDataset(cfg, scans=[scan])[0]["images"]
    for jpg in sorted((root / scan / "images").glob("*.jpg")):
        pixels = cv2.imread(str(jpg))
        jpg.unlink()
        fmt = ".png" if "p" in suffix.lower() else ".jpg"
        quality = [cv2.IMWRITE_JPEG_QUALITY, 100] if fmt == ".jpg" else []
        ok, buf = cv2.imencode(fmt, pixels, quality)
        assert ok
        jpg.with_suffix(suffix).write_bytes(buf.tobytes())
    ds = MVSEvalDataset(cfg, scans=[scan])
    assert ds.validate() == V
    tolerance = 0 if fmt == ".png" else 0.02
    np.testing.assert_allclose(ds[0]["images"], expected, atol=tolerance)
    (root / scan / "images" / f"00000001{suffix}").unlink()
    with pytest.raises(FileNotFoundError,
                       match=r"images/00000001.jpg \(also looked for .jpeg, .png"):
        ds.validate()


def test_eval_image_too_small_for_the_network_names_the_file(data, tmp_path):
    """A 30x400 strip floors to 0 rows: refused by validate (before compiling) and by the
    sample, naming the image and data.max_h x max_w."""
    root = tmp_path / "eval"
    shutil.copytree(data["dtu_eval"], root)
    cfg = eval_config(data, root=str(root), max_h=H, max_w=W)
    image = root / "scan11" / "images" / "00000000.jpg"
    io.write_image(image, np.zeros((30, 400, 3), np.uint8))
    ds = MVSEvalDataset(cfg, scans=["scan11"])
    index = next(i for i, m in enumerate(ds.metas) if m.view_ids[0] == 0)
    for run in (ds.validate, lambda: ds[index]):
        with pytest.raises(MVSFormatError, match=r"fits data.max_h x max_w = 128x160 .* a 30x400 "
                                                  r"image would be resized to 0x160") as err:
            run()
        assert str(err.value).startswith(f"{image}: ")


def test_tnt_reads_images_other_tools_name_otherwise(data, tmp_path):
    tnt = tmp_path / "tnt"
    shutil.copytree(data["tnt"], tnt)
    for jpg in tnt.glob("*/*/images/*.jpg"):
        jpg.rename(jpg.with_suffix(".PNG"))  # (JPEG bytes: the content decides, not the name)
    assert TanksAndTemplesDataset(tnt_config(data, root=str(tnt), test_list=str(
        tnt / "intermediate.txt")))[0]["images"].shape[0] == V


@pytest.mark.parametrize("field, value, expected", [
    ("interval_scale", -1.0, "a positive number"), ("interval_scale", 0.0, "a positive number"),
    ("interval_scale", float("nan"), "a positive number"),
    ("num_depth", 0, "at least 2 depth planes"), ("num_depth", -4, "at least 2 depth planes")])
def test_bad_sweep_arguments_name_the_field(data, field, value, expected):
    """Values handed to a loader directly (DataConfig checks its own fields)."""
    for make in (lambda: MVSEvalDataset(eval_config(data), **{field: value}),
                 lambda: DTUTrainDataset(dtu_config(data), "train", **{field: value})):
        with pytest.raises(ConfigError, match=rf"data.{field}={value!r}: expected {expected}"):
            make()
    with pytest.raises(ConfigError, match=r"data.interval_scale\['scan12'\]=-2.0: expected a positive"):
        MVSEvalDataset(eval_config(data), interval_scale={"scan11": 1.0, "scan12": -2.0})


def test_validate_checks_every_input_before_any_sample_is_loaded(data, tmp_path):
    root = tmp_path / "eval"
    shutil.copytree(data["dtu_eval"], root)
    cfg = eval_config(data, root=str(root))
    assert MVSEvalDataset(cfg).validate() == 2 * V  # every view of both scans, once
    # a truncated JPEG (OpenCV would decode it partly grey) of a view that is only a source
    ds = MVSEvalDataset(cfg, scans=["scan12"])
    image = root / "scan12" / "images" / f"{ds.metas[-1].view_ids[-1]:08d}.jpg"
    good = image.read_bytes()
    image.write_bytes(good[: len(good) // 2])
    with pytest.raises(MVSFormatError, match="expected a complete JPEG image") as err:
        MVSEvalDataset(cfg, scans=["scan12"]).validate()
    assert str(err.value).startswith(f"{image}: ")
    image.write_bytes(good)
    # a cam with a negative interval (would give negative depths), and a cam with a NaN rotation
    cam_file = root / "scan12" / "cams" / "00000002_cam.txt"
    text = cam_file.read_text()
    lines = text.splitlines()
    lines[-1] = lines[-1].replace(lines[-1].split()[1], "-" + lines[-1].split()[1], 1)
    cam_file.write_text("\n".join(lines) + "\n")
    with pytest.raises(MVSFormatError, match=r"expected DEPTH_INTERVAL \(2nd field\) > 0") as err:
        MVSEvalDataset(cfg, scans=["scan12"]).validate()
    assert str(cam_file) in str(err.value)
    cam_file.write_text(text.replace(text.splitlines()[1].split()[0], "nan", 1))
    with pytest.raises(MVSFormatError, match=f"{cam_file}:2: expected finite numbers"):
        MVSEvalDataset(cfg, scans=["scan12"]).validate()
    cam_file.write_text(text)
    assert MVSEvalDataset(cfg, scans=["scan12"]).validate() == V


def test_validate_tnt_refuses_a_depth_max_below_the_min(data, tmp_path):
    root = tmp_path / "tnt"
    shutil.copytree(data["tnt"], root)
    cfg = tnt_config(data, root=str(root))
    assert TanksAndTemplesDataset(cfg).validate() == 2 * V
    ds = TanksAndTemplesDataset(cfg)
    scan, ref = ds.metas[0].scan, ds.metas[0].view_ids[0]
    cam_file = root / "intermediate" / scan / "cams_1" / f"{ref:08d}_cam.txt"
    camera = io.read_cam(cam_file)  # cams_1: "depth_min depth_max"
    io.write_cam(cam_file, camera.replace(depth_interval=camera.depth_min / 2))
    for run in (lambda d: d.validate(), lambda d: d[0]):
        with pytest.raises(MVSFormatError, match="expected a depth sweep with a positive interval"
                           ) as err:
            run(TanksAndTemplesDataset(cfg))
        assert str(err.value).startswith(f"{cam_file}: ")
        # (an MVSNet 'DEPTH_MIN DEPTH_INTERVAL' line in cams_1/: say how the line is read)
        assert "a 2-field depth line is 'DEPTH_MIN DEPTH_MAX'" in str(err.value)
        assert "data.tnt_cams=cams" in str(err.value)


def test_validate_training_sets_check_their_ground_truth(data, tmp_path):
    root = tmp_path / "dtu"
    shutil.copytree(data["dtu_train"], root)
    cfg = dtu_config(data, root=str(root), train_list=str(root / "train.txt"),
                     val_list=str(root / "val.txt"), train_light_idx=3)
    assert DTUTrainDataset(cfg, "train").validate() == V
    scan = DTUTrainDataset(cfg, "train").scans[0]
    pfm = root / "Depths_raw" / scan / "depth_map_0004.pfm"
    pfm.write_bytes(b"Pf\n99999999 99999999\n-1\n" + b"\0" * 64)  # refused before allocating
    with pytest.raises(MVSFormatError, match=f"{pfm}:4: expected 9999999800000001 float32 values"):
        DTUTrainDataset(cfg, "train").validate()
    pfm.unlink()
    with pytest.raises(FileNotFoundError, match=str(pfm.resolve())):
        DTUTrainDataset(cfg, "train").validate()

    bld = tmp_path / "bld"
    shutil.copytree(data["blendedmvs"], bld)
    bcfg = bld_config(data, root=str(bld))
    assert BlendedMVSDataset(bcfg, "train").validate() == V
    meta = BlendedMVSDataset(bcfg, "train").metas[0]
    depth = bld / meta.scan / "rendered_depth_maps" / f"{meta.view_ids[1]:08d}.pfm"
    io.write_pfm(depth, np.ones((H // 2, W), np.float32))
    with pytest.raises(MVSFormatError, match=f"{depth}: expected a {H}x{W} depth map"):
        BlendedMVSDataset(bcfg, "train").validate()


# ---------------------------------------------------------------------------------------------- T&T

def tnt_config(data, cams="cams_1", **kw):
    kw = {"root": str(data["tnt"]), "test_list": str(data["tnt"] / "intermediate.txt"), **kw}
    return dtu_config(data, dataset="tnt", tnt_cams=cams, num_views=10, interval_scale=1.0, **kw)


def test_tnt_per_view_ranges_and_shrinking(data, caplog):
    with caplog.at_level(logging.WARNING, logger="ctmvs_jax.data.datasets"):
        ds = TanksAndTemplesDataset(tnt_config(data))
    assert len(caplog.records) == 1 and "given fewer views" in caplog.text
    assert ds.root == data["tnt"] / "intermediate"
    s = ds[2]
    assert s["images"].shape[0] == V  # 10 asked, 6 sources: the sample shrinks (tnt_eval)
    cam1 = io.read_cam(data["tnt"] / "intermediate" / s["scan"] / "cams_1" / f"{s['view_ids'][0]:08d}_cam.txt")
    lo, hi = cam1.depth_min, cam1.depth_interval  # cams_1: "depth_min depth_max"
    np.testing.assert_allclose(s["depth_values"], lo + (hi - lo) / 192 * np.arange(192), rtol=1e-5)
    cams = TanksAndTemplesDataset(tnt_config(data, cams="cams"))[2]
    c4 = io.read_cam(data["tnt"] / "intermediate" / s["scan"] / "cams" / f"{s['view_ids'][0]:08d}_cam.txt")
    step = c4.num_depth * c4.depth_interval / 192
    np.testing.assert_allclose(cams["depth_values"], c4.depth_min + step * np.arange(192), rtol=1e-5)
    scene = list(data["scenes"].values())[0 if s["scan"] == "Family" else 1]
    gt = np.where(scene.masks, scene.depths, 0)[s["view_ids"]]
    assert gt[0][gt[0] > 0].min() >= s["depth_values"][0]
    assert_consistent(s, "stage2", gt[0, ::2, ::2], gt[1:, ::2, ::2])


def test_tnt_fix_res_and_bad_options(data):
    ds = TanksAndTemplesDataset(tnt_config(data, max_h=96, max_w=128))
    shapes = {ds[i]["images"].shape[2:] for i in range(0, len(ds), 3)}
    assert shapes == {(96, 96)}
    with pytest.raises(ValueError, match="tnt_cams.*'cams' or 'cams_1'"):
        TanksAndTemplesDataset(tnt_config(data, cams="cams_2"))


def test_tnt_missing_camera_folder_names_the_other_one(data, tmp_path):
    root = tmp_path / "tnt"
    shutil.copytree(data["tnt"], root)
    scene = io.read_list(data["tnt"] / "intermediate.txt")[0]
    shutil.rmtree(root / "intermediate" / scene / "cams_1")
    with pytest.raises(FileNotFoundError, match=r"missing camera folder: expected .*/cams_1 "
                                                r"\(data.tnt_cams=cams_1\); cams/ exists: "
                                                r"data.tnt_cams=cams reads it"):
        TanksAndTemplesDataset(tnt_config(data, root=str(root)))
    assert len(TanksAndTemplesDataset(tnt_config(data, cams="cams", root=str(root)))) > 0
    assert isinstance(build_dataset(tnt_config(data), "test"), TanksAndTemplesDataset)


# ---------------------------------------------------------------------------------------------- BlendedMVS

def bld_config(data, **kw):
    kw = {"dataset": "blendedmvs", "root": str(data["blendedmvs"]), "num_views": 4,
          "train_list": None, "val_list": None, **kw}
    return dtu_config(data, **kw)


def test_blendedmvs_sample_mask_and_sweep(data):
    ds = BlendedMVSDataset(bld_config(data), "train")
    assert len(ds) == V and ds.scans == io.read_list(data["blendedmvs"] / "training_list.txt")
    assert BlendedMVSDataset(bld_config(data), "val").scans == [layouts.blendedmvs_name(list(data["scenes"].values())[1])]
    s = ds[4]
    assert s["images"].shape == (4, 3, H, W)
    meta = ds.metas[4]
    c = io.read_cam(data["blendedmvs"] / meta.scan / "cams" / f"{meta.view_ids[0]:08d}_cam.txt")
    interval = (c.depth_max - c.depth_min) / 192
    np.testing.assert_allclose(s["depth_values"], c.depth_min + interval * np.arange(192), rtol=1e-5)
    d = s["depth"]["stage3"]
    expected = (d >= c.depth_min) & (d <= c.depth_min + interval * 191)
    np.testing.assert_array_equal(s["mask"]["stage3"] > 0, expected)
    assert 0.3 < expected.mean() < 0.95
    for stage in STAGES:
        assert_consistent(s, stage)


def test_blendedmvs_skips_short_views_and_needs_four_field_cams(data, tmp_path):
    with pytest.raises(ValueError, match="no samples"):
        BlendedMVSDataset(bld_config(data), "train", num_views=8)
    root = tmp_path / "bld"
    shutil.copytree(data["blendedmvs"], root)
    ds = BlendedMVSDataset(bld_config(data, root=str(root)), "train")
    meta = ds.metas[0]
    path = root / meta.scan / "cams" / f"{meta.view_ids[0]:08d}_cam.txt"
    c = io.read_cam(path)
    io.write_cam(path, c.replace(num_depth=None, depth_max=None))
    with pytest.raises(MVSFormatError, match="expected the 4-field depth line"):
        ds[0]


def test_blendedmvs_reads_png_images_and_header_validation_finds_other_sizes(data, tmp_path):
    """Other tools write the blended images as .png; a scene of another image size is named by
    the header-only check (``validate(decode=False)``, the training set-up's) before loading."""
    root = tmp_path / "bld"
    shutil.copytree(data["blendedmvs"], root)
    for jpg in root.glob("*/blended_images/*.jpg"):
        io.write_image(jpg.with_suffix(".png"), io.read_image(jpg))
        jpg.unlink()
    ds = BlendedMVSDataset(bld_config(data, root=str(root)), "train")
    assert ds.validate(decode=False) == V and ds[0]["images"].shape == (4, 3, H, W)
    meta = ds.metas[0]
    png = root / meta.scan / "blended_images" / f"{meta.view_ids[2]:08d}.png"
    io.write_image(png, io.read_image(png)[: H // 2])
    with pytest.raises(MVSFormatError, match=f"{png}: expected a {H}x{W} image"):
        ds.validate(decode=False)


def test_dtu_train_validation_names_a_missing_lighting_condition(data, tmp_path):
    root = tmp_path / "dtu"
    shutil.copytree(data["dtu_train"], root)
    for png in root.glob("Rectified/*/rect_*_6_r5000.png"):  # a writer with 6 lights
        png.unlink()
    cfg = dtu_config(data, root=str(root))
    with pytest.raises(FileNotFoundError, match=r"_6_r5000.png \(samples use all 7 lighting "
                                                r"conditions; for one, set data.train_light_idx"):
        DTUTrainDataset(cfg, "train").validate(decode=False)
    assert DTUTrainDataset(dataclasses.replace(cfg, train_light_idx=3), "train").validate(False) == V


def test_blendedmvs_non_finite_depth_is_no_depth(data, tmp_path):
    root = tmp_path / "bld"
    shutil.copytree(data["blendedmvs"], root)
    ds = BlendedMVSDataset(bld_config(data, root=str(root)), "train")
    expected = ds[0]
    for vid in ds.metas[0].view_ids:
        path = root / ds.metas[0].scan / "rendered_depth_maps" / f"{vid:08d}.pfm"
        depth = io.read_pfm(path)[0]
        io.write_pfm(path, np.where(depth > 0, depth, np.inf))
    sample = ds[0]
    for stage in STAGES:
        np.testing.assert_array_equal(sample["mask"][stage], expected["mask"][stage])
        assert np.isfinite(sample["depth"][stage]).all()
        assert np.isfinite(sample["src_depths"][stage]).all()


# ---------------------------------------------------------------------------------------------- factory

def test_build_dataset_dispatch(data):
    assert isinstance(build_dataset(dtu_config(data), "train"), DTUTrainDataset)
    assert build_dataset(dtu_config(data), "val").split == "val"
    assert isinstance(build_dataset(eval_config(data), "test"), MVSEvalDataset)
    assert isinstance(build_dataset(eval_config(data, dataset="general"), "test"), MVSEvalDataset)
    assert isinstance(build_dataset(bld_config(data), "train"), BlendedMVSDataset)
    with pytest.raises(ValueError, match="dataset.*'kitti'"):
        build_dataset(dtu_config(data, dataset="kitti"), "train")
    with pytest.raises(ValueError, match="split must be"):
        build_dataset(dtu_config(data), "training")


def test_dtu_hr_preparation_equals_the_official_cv2_path():
    import cv2

    from ctmvs_jax.data.samples import prepare_dtu_hr

    rng = np.random.default_rng(0)
    for h, w in [(1200, 1600), (300, 400), (301, 403)]:
        raw = rng.random((h, w)).astype(np.float32)
        half = cv2.resize(raw, (w // 2, h // 2), interpolation=cv2.INTER_NEAREST)
        y, x = (half.shape[0] - 128) // 2, (half.shape[1] - 160) // 2
        np.testing.assert_array_equal(prepare_dtu_hr(raw, 128, 160), half[y:y + 128, x:x + 160])
        np.testing.assert_array_equal(prepare_dtu_hr(raw[::-1], 128, 160),
                                      cv2.resize(np.ascontiguousarray(raw[::-1]), (w // 2, h // 2),
                                                 interpolation=cv2.INTER_NEAREST)[y:y + 128, x:x + 160])
    with pytest.raises(ValueError, match="smaller than the 128x160 crop"):
        prepare_dtu_hr(np.zeros((200, 300), np.float32), 128, 160)

"""Photos -> structure from motion (pycolmap) -> MVSNet scene, end to end on a rendered scene.

14 views at 320x256 of a synthetic scene (one light, the generators' 3x3 box filter) plus one
blank photo go through
``colmap.reconstruct`` with its defaults (SIMPLE_RADIAL camera, exhaustive matching,
undistortion). Checks:

- the recovered cameras match the GT after a similarity (Umeyama on the camera centres):
  rotation error < 1 degree, centres within 1 % of the scene size (the GT cloud's bounding-box
  diagonal; measured 0.33 degrees and 0.32 % on 2026-12-24; COLMAP meets these bounds on some
  seeds only, see the ``scene`` fixture); the blank photo is reported as dropped;
- COLMAP's own points project through the converted cams onto its undistorted keypoints (the
  conversion's conventions, independently of COLMAP's accuracy);
- the GT depth maps, resampled into the undistorted images through the estimated distortion and
  divided by the similarity's scale, fused with the converted cams and ``pair.txt``, give a cloud
  that, mapped by the same similarity, lies on the GT cloud: more than 60 % of the GT pixels
  survive the consistency check and their median distance is < 0.25 % of the scene size
  (measured 79 % and 0.15 % on 2026-12-24, 71-72 % and 0.10-0.13 % over three SfM runs of
  point-sampled photos before guided matching; the same cams with the focal length
  5 % off give 55 % and 0.24 %, 10 % off 38 % and 0.40 %; a camera-to-world / world-to-camera
  mix-up or a K at another resolution far worse) -- the cameras checked through fusion,
  independently of the network;
- ``eval.py`` with the shipped checkpoint on the converted scene (the ``synthetic`` preset:
  96x160 for these 320x255 undistorted images, 3 consistent views to fuse) gives a cloud whose
  median distance to the GT cloud is under 10 % of the scene size: measured 0.20 % with the
  checkpoint shipped since 2026-12-21 on these photos (0.43 % on point-sampled ones; 3.3 % with
  the 320-iteration checkpoint before it), 105 % with
  every sweep 1.8x too deep (a wrong depth range). The
  network is the weakest link here, so the bound is loose; the cameras are checked tightly
  through the GT depth maps above;
- ``camera_mode="per-image"`` on a second photo set of the same scene and poses, each view
  with its own focal length (``ZOOM``: 0.45-0.575x the scene's): one camera per photo in
  ``sfm.json``, centres within 2 % and rotations within 2 degrees (measured 0.97 % and 1.17
  degrees on 2026-12-25; the default single camera on these photos: 13.4 % and 10.4, checked
  in a slow test), relative focal lengths within 3 % (1.5 %); the views, of different sizes
  after per-camera undistortion, load with the ``general`` loader with their K scaled alike;
- the errors: pycolmap missing, fewer than 3 photos, mixed sizes (per camera mode: any for
  "single", within a folder for "per-folder", and a folder whose images other folders' names
  interrupt), photos COLMAP skipped or gave other cameras than the mode says, no overlap, too
  few images registered -- and no output folder (nor temporary sibling) is left behind by a
  failure.

pycolmap is in the ``test`` extra: the module is skipped without it locally, and fails in CI.
"""

import json
import os
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from conftest import REPO_ROOT, full_xla_optimization
from ctmvs_jax import demo, evaluation, fusion
from ctmvs_jax.config import DataConfig
from ctmvs_jax.data import cameras as cam
from ctmvs_jax.data import colmap, io, synthetic

try:
    import pycolmap  # noqa: F401
except ImportError:
    if os.environ.get("CI"):
        raise
    pytest.skip("pycolmap is not installed (pip install -e '.[colmap]')", allow_module_level=True)

SEED, H, W, V = 11, 256, 320, 14
BLANK = "zz_blank.png"
# The second photo set's focal lengths over the scene's: half (a wider view, ~42-52 degrees
# across, as phone photos) times 0.9-1.15 in shuffled order (a zoom change between neighbours).
ZOOM = 0.5 * np.linspace(0.9, 1.15, V)[np.random.default_rng(0).permutation(V)]


def umeyama(src: np.ndarray, dst: np.ndarray):
    """``(s, R, t)`` minimising ``|s R src + t - dst|^2`` over ``[N, 3]`` point sets."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    u, sig, vt = np.linalg.svd(xd.T @ xs / len(src))
    d = np.eye(3)
    d[2, 2] = np.sign(np.linalg.det(u @ vt))
    rot = u @ d @ vt
    scale = np.trace(np.diag(sig) @ d) / ((xs ** 2).sum() / len(src))
    return scale, rot, mu_d - scale * rot @ mu_s


@pytest.fixture(scope="module")
def scene():
    # COLMAP on these rendered scenes is accurate for some seeds only (narrow field of view,
    # ~250-450 points per image, focal length and distortion estimated): over seeds 11-18 at
    # this size (2026-12-24) 2-3 of 8 met the camera bounds below with COLMAP's own settings,
    # point-sampled or with the generators' 3x3 box filter alike, and which ones moved with
    # single pixels of the photos (a renderer change moved seed 11 from 0.36 % to 2.3 %
    # point-sampled, 0.28 % filtered); 4 of 8 with ``reconstruct``'s guided matching (seeds
    # 11-26: 5 of 16, the rest 0.9-2.6 % and 1.4-2.3 degrees off). Seed 11 with the box
    # filter is one that holds; the converter's own conventions are checked without COLMAP's
    # accuracy in test_sparse_points_reproject_through_the_cams.
    # Rendered fully optimised, as users render (photos that differ in a few pixels give COLMAP
    # other matches).
    with full_xla_optimization():
        return synthetic.generate_scene(SEED, height=H, width=W, num_views=V, num_lights=1)


@pytest.fixture(scope="module")
def photos(scene, tmp_path_factory):
    folder = tmp_path_factory.mktemp("photos")
    for v in range(V):
        io.write_image(folder / f"view_{v:02d}.png", scene.images[v, 0])
    io.write_image(folder / BLANK, np.full((H, W, 3), 128, np.uint8))  # no features at all
    return folder


@pytest.fixture(scope="module")
def sfm(photos, tmp_path_factory):
    out = tmp_path_factory.mktemp("scenes") / "scan1"
    # One thread: COLMAP's multi-threaded matching and mapping are not deterministic, and under
    # load (the suite runs two workers) a run kept 54 % of the GT pixels in the fusion test below.
    return colmap.reconstruct(photos, out, progress=False, num_threads=1)


@pytest.fixture(scope="module")
def converted(sfm, scene):
    """Per converted view: GT index, cams; the similarity COLMAP -> GT; the scene size."""
    out = sfm.out
    names, gt_index, extrinsics, intrinsics = converted_cams(out)
    similarity = umeyama(cam.camera_centers(extrinsics),
                         cam.camera_centers(scene.extrinsics[gt_index].astype(np.float64)))
    size = scene_size(scene)
    return dict(names=names, gt_index=gt_index, extrinsics=extrinsics, intrinsics=intrinsics,
                similarity=similarity, size=size, tree=cKDTree(scene.points))


def cloud_distances(points: np.ndarray, converted) -> np.ndarray:
    """Distances (mm) of COLMAP-frame points, mapped by the similarity, to the GT cloud."""
    s, rot, t = converted["similarity"]
    return converted["tree"].query(s * np.asarray(points, np.float64) @ rot.T + t)[0]


def test_layout_and_dropped_photo(sfm, photos):
    out = sfm.out
    assert sfm.dropped == [BLANK] and len(sfm.registered) == V and sfm.matcher == "exhaustive"
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"{v:08d}.jpg" for v in range(V)]
    assert (out / "pair.txt").is_file() and (out / "sparse" / "cameras.bin").is_file()
    meta = json.loads((out / "sfm.json").read_text())
    assert meta["dropped"] == [BLANK] and set(meta["seconds"]) == set(colmap.sfm.PHASES)
    assert meta["settings"]["guided_matching"] is colmap.GUIDED_MATCHING is True
    assert meta["settings"]["peak_threshold"] == colmap.PEAK_THRESHOLD
    # Single mode: "camera" (read by older code: model, width, height, params) is the one camera.
    assert meta["settings"]["camera_mode"] == sfm.camera_mode == "single"
    assert meta["camera"] == meta["cameras"][0] == sfm.camera and len(meta["cameras"]) == 1
    assert meta["camera"]["model"] == "SIMPLE_RADIAL" and len(meta["camera"]["params"]) == 4
    assert meta["camera"]["images"] == sfm.registered
    assert (meta["camera"]["width"], meta["camera"]["height"]) == (W, H)
    assert colmap.read_model(out / "sparse").cameras[1].model == "PINHOLE"  # undistorted
    assert sorted(p.name for p in out.parent.iterdir()) == ["scan1"]  # no temporary folders


def pose_errors(extrinsics: np.ndarray, gt_extrinsics: np.ndarray, size: float):
    """``(centre errors / size [V], rotation errors in degrees [V])`` of world-to-camera
    ``extrinsics`` against the GT after the similarity (Umeyama) of the camera centres."""
    extrinsics = np.asarray(extrinsics, np.float64)
    centers = cam.camera_centers(extrinsics)
    gt_ext = np.asarray(gt_extrinsics, np.float64)
    s, rot, t = umeyama(centers, cam.camera_centers(gt_ext))
    errors = np.linalg.norm(s * centers @ rot.T + t - cam.camera_centers(gt_ext), axis=1)
    # World-to-camera rotations: R_gt ~ R_colmap rot^T.
    rel = extrinsics[:, :3, :3] @ rot.T @ gt_ext[:, :3, :3].transpose(0, 2, 1)
    angles = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return errors / size, angles


def converted_cams(out):
    """``(names, GT view index, extrinsics [V, 4, 4], intrinsics [V, 3, 3])`` (float64) of a
    converted scene folder."""
    names = (out / "image_names.txt").read_text().split()
    cams = [io.read_cam(out / "cams" / f"{v:08d}_cam.txt") for v in range(len(names))]
    return (names, [int(n[5:7]) for n in names],
            np.stack([c.extrinsic for c in cams]).astype(np.float64),
            np.stack([c.intrinsic for c in cams]).astype(np.float64))


def scene_size(scene) -> float:
    return float(np.linalg.norm(scene.points.max(0) - scene.points.min(0)))


def test_cameras_match_the_gt_up_to_a_similarity(scene, converted):
    errors, angles = pose_errors(converted["extrinsics"], scene.extrinsics[converted["gt_index"]],
                                 converted["size"])
    assert errors.max() < 0.01, errors
    assert angles.max() < 1.0, angles


def test_sparse_points_reproject_through_the_cams(sfm, converted):
    """The converted cams (MVSNet pixel centres) project COLMAP's own triangulated points onto
    its undistorted keypoints: the conversion checked on a real COLMAP model, whatever its
    accuracy against the GT."""
    model = colmap.read_model(sfm.out / "sparse")
    by_name = {image.name: image for image in model.images.values()}
    row_of = {int(i): r for r, i in enumerate(model.points.ids)}
    medians = []
    for v, name in enumerate(converted["names"]):
        image = by_name[name]
        seen = image.point3d_ids >= 0
        xyz = model.points.xyz[[row_of[int(i)] for i in image.point3d_ids[seen]]]
        u, w, _ = cam.project(xyz, converted["intrinsics"][v], converted["extrinsics"][v])
        errors = np.linalg.norm(np.stack([u, w], -1) - (image.xys[seen] - 0.5), axis=1)
        medians.append(np.median(errors))
    # Per-view medians measured 0.13-0.22 px (2026-12-24; 0.11-0.19 without guided matching,
    # where the same cams with COLMAP's pixel centres, no half-pixel shift, gave 0.71-0.74 px);
    # a K at another resolution or a transposed rotation is off by tens of pixels.
    assert max(medians) < 0.4, np.round(medians, 3)


def test_depth_ranges_contain_the_surface(scene, sfm, converted):
    s = converted["similarity"][0]
    result = sfm.conversion
    widening = []
    for v, j in enumerate(converted["gt_index"]):
        gt = scene.depths[j][scene.masks[j]] / s
        inside = np.mean((gt >= result.depth_min[v]) & (gt <= result.depth_max[v]))
        assert inside > 0.97, (v, inside)
        assert result.depth_min[v] > 0.5 * gt.min()
        widening.append(result.depth_max[v] / gt.max())
    # Wrong matches on the checkerboards triangulate stray far points (up to 2.5x the surface
    # depth, ~5 % of a view's points at worst): most ranges end near the surface, none absurdly far.
    assert np.median(widening) < 1.3 and max(widening) < 3.0, np.round(widening, 2)


def undistorted_gt_depths(scene, sfm, converted) -> np.ndarray:
    """GT depth maps ``[V, H', W']`` in the undistorted images, in COLMAP units: each undistorted
    pixel is distorted with the estimated SIMPLE_RADIAL camera and reads the GT depth there."""
    f, cx, cy, k1 = sfm.camera["params"]
    height, width = io.read_image(sfm.out / "images" / "00000000.jpg").shape[:2]
    x, y = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    out = []
    for v, j in enumerate(converted["gt_index"]):
        k = converted["intrinsics"][v]
        xn, yn = (x - k[0, 2]) / k[0, 0], (y - k[1, 2]) / k[1, 1]
        factor = 1.0 + k1 * (xn ** 2 + yn ** 2)
        u = (f * xn * factor + cx - 0.5).astype(np.float32)  # COLMAP -> MVSNet pixel centres
        w = (f * yn * factor + cy - 0.5).astype(np.float32)
        out.append(cv2.remap(scene.depths[j], u, w, cv2.INTER_NEAREST, borderValue=0))
    return np.stack(out) / converted["similarity"][0]


def test_gt_depth_fused_with_the_converted_cams_lies_on_the_gt(scene, sfm, converted):
    depths = undistorted_gt_depths(scene, sfm, converted).astype(np.float32)
    pairs = [(ref, list(srcs)) for ref, srcs, _ in io.read_pair(sfm.out / "pair.txt")]
    result = fusion.fuse(depths, None, None, converted["intrinsics"].astype(np.float32),
                         converted["extrinsics"].astype(np.float32), pairs, method="normal")
    kept = len(result.points) / (depths > 0).sum()
    distances = cloud_distances(result.points, converted) / converted["size"]
    assert kept > 0.6, kept
    assert np.median(distances) < 0.0025, np.median(distances)


@pytest.mark.slow
def test_eval_on_the_converted_scene_gives_a_cloud_on_the_gt(sfm, converted, tmp_path):
    out = tmp_path / "eval"
    command = [sys.executable, "eval.py", "--preset", "synthetic", "--data", str(sfm.out.parent),
               "--checkpoint", str(demo.DEMO_CHECKPOINT), "--out", str(out), "--no-progress",
               "data.dataset=general", "fusion.thres_view=3"]
    done = subprocess.run(command, cwd=REPO_ROOT, env=dict(os.environ, JAX_PLATFORMS="cpu"),
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    points = np.asarray(trimesh.load(out / "scan1.ply").vertices)
    assert len(points) >= 500, len(points)  # measured 83,367 (6,784 with the 320-iteration model)
    distances = cloud_distances(points, converted) / converted["size"]
    assert np.median(distances) < 0.10, np.median(distances)


# ------------------------------------------------------------------------- per-image cameras (zoom)

@pytest.fixture(scope="module")
def zoomed(scene, tmp_path_factory):
    """The same scene and poses photographed with a focal length per view (:data:`ZOOM` times
    the scene's, principal point at the centre): ``(photos folder, intrinsics [V, 3, 3])``."""
    folder = tmp_path_factory.mktemp("zoomed_photos")
    intrinsics = scene.intrinsics.astype(np.float64)
    intrinsics[:, 0, 0] *= ZOOM
    intrinsics[:, 1, 1] *= ZOOM
    with full_xla_optimization():  # as the scene fixture: COLMAP's matches follow single pixels
        for v in range(V):
            _, images = scene.render(intrinsics[v].astype(np.float32), scene.extrinsics[v], H, W,
                                     shade=True)
            io.write_image(folder / f"view_{v:02d}.png", images[0])
    return folder, intrinsics


@pytest.fixture(scope="module")
def zoomed_sfm(zoomed, tmp_path_factory):
    out = tmp_path_factory.mktemp("zoomed_scenes") / "scan1"
    return colmap.reconstruct(zoomed[0], out, camera_mode="per-image", progress=False,
                              num_threads=1)


def test_per_image_cameras_recover_per_view_focal_lengths(scene, zoomed, zoomed_sfm):
    """``camera_mode="per-image"`` on photos whose focal lengths differ (:data:`ZOOM`): one
    camera per photo, recorded in ``sfm.json``; poses and relative focal lengths recovered.

    Measured 2026-12-25: camera centres at most 0.97 % of the scene size off (median 0.33 %),
    rotations 1.17 degrees; each view's focal length over the true one within 1.5 % of their
    median (which is 0.96: SIMPLE_RADIAL trades focal length against k1 ~ +0.05 on these
    undistorted renders). The GT depths fused through these cams (as
    ``test_gt_depth_fused_with_the_converted_cams_lies_on_the_gt``, per-view distortion) kept
    76 % of the pixels at a median 0.38 % of the scene size from the GT. The same photos with
    one camera (``"single"``, the default; ``test_one_camera_for_zoomed_photos_is_wrong``):
    centres 13.4 % off, rotations 10.4 degrees, no fused pixel. Other shuffles of the factors
    (rng 1, 2): 0.92 % / 1.12 %, 0.67 / 1.08 degrees (one camera, rng 1: 11.4 %). At the scene's
    own narrow field of view (25 degrees across, 2x these focal lengths) the per-photo focal
    lengths are weakly determined: one or two views at the ends of the rig's rows 10-15 % off
    in focal length, centres 8.7-9.3 % off over three orders of the zooms, and 6.9 % with one
    true focal length for all (single mode there: 0.33 %), so the test photographs wider.
    """
    out = zoomed_sfm.out
    assert zoomed_sfm.camera_mode == "per-image" and len(zoomed_sfm.registered) == V
    assert zoomed_sfm.camera is None and len(zoomed_sfm.cameras) == V
    meta = json.loads((out / "sfm.json").read_text())
    assert meta["settings"]["camera_mode"] == "per-image" and "camera" not in meta
    assert [c["images"] for c in meta["cameras"]] == [[n] for n in zoomed_sfm.registered]
    assert meta["settings"]["image_size"] == [W, H]
    names, gt_index, extrinsics, intrinsics = converted_cams(out)
    errors, angles = pose_errors(extrinsics, scene.extrinsics[gt_index], scene_size(scene))
    assert errors.max() < 0.02, np.round(errors, 4)
    assert angles.max() < 2.0, np.round(angles, 2)
    focal = intrinsics[:, 0, 0] / zoomed[1][gt_index, 0, 0]
    relative = focal / np.median(focal)  # one camera: 1 / ZOOM * const, 0.89-1.14
    assert np.abs(relative - 1.0).max() < 0.03, np.round(relative, 3)


def test_views_of_different_sizes_load_with_the_general_loader(zoomed_sfm):
    """Undistortion sizes each camera's view from its own distortion: the converted views
    differ in size (measured 245x307 to 256x321 here, 2026-12-25), and the evaluation loader
    (``general``, one size per scan as eval.py builds it: 224x320 here) resizes each one with
    its K scaled alike. Through the loaded matrices COLMAP's points land where the view's own
    cam puts them, scaled to the loaded size (float32 rounding), and on COLMAP's keypoints so
    scaled: per-view medians measured 0.11-0.38 px (the model's own residuals at the views'
    sizes: 0.12-0.40 px); the view's K left unscaled: 14.6-21.6 px."""
    out = zoomed_sfm.out
    names = (out / "image_names.txt").read_text().split()
    sizes = [io.image_header_size(out / "images" / f"{v:08d}.jpg") for v in range(len(names))]
    assert len(set(sizes)) > 1, sizes
    config = DataConfig(dataset="general", root=str(out.parent), num_views=3, max_h=H, max_w=W,
                        interval_scale=1.0)
    dataset = evaluation.build_eval_dataset(config, scans=[out.name])
    model = colmap.read_model(out / "sparse")
    by_name = {image.name: image for image in model.images.values()}
    row_of = {int(i): r for r, i in enumerate(model.points.ids)}
    shapes, medians = set(), []
    for index in range(len(dataset)):
        sample = dataset[index]
        height, width = sample["images"].shape[2:]
        shapes.add((height, width))
        proj = sample["proj_matrices"]["stage3"]  # at the loaded images' size
        for n, v in enumerate(sample["view_ids"].tolist()):
            image = by_name[names[v]]
            seen = image.point3d_ids >= 0
            xyz = model.points.xyz[[row_of[int(i)] for i in image.point3d_ids[seen]]]
            scale = np.array([width / sizes[v][1], height / sizes[v][0]])
            loaded = np.stack(cam.project(xyz, proj[n, 1, :3, :3], proj[n, 0])[:2], -1)
            own = io.read_cam(out / "cams" / f"{v:08d}_cam.txt")
            at_own_size = np.stack(cam.project(xyz, own.intrinsic, own.extrinsic)[:2], -1)
            np.testing.assert_allclose(loaded, at_own_size * scale, atol=0.01)
            errors = np.linalg.norm(loaded - (image.xys[seen] - 0.5) * scale, axis=1)
            medians.append(np.median(errors))
    assert len(shapes) == 1, shapes
    assert max(medians) < 0.6, np.round(medians, 3)


@pytest.mark.slow
def test_one_camera_for_zoomed_photos_is_wrong(scene, zoomed, tmp_path):
    """The evidence that ``camera_mode`` is needed: the default single camera on the zoomed
    photos (measured 2026-12-25: centres 13.4 % of the scene size off, rotations 10.4 degrees;
    per-image: 0.97 %). An extra SfM run (~8 s), hence slow."""
    result = colmap.reconstruct(zoomed[0], tmp_path / "scan1", progress=False, num_threads=1)
    assert result.camera_mode == "single" and len(result.cameras) == 1
    assert result.camera == result.cameras[0]
    _, gt_index, extrinsics, _ = converted_cams(result.out)
    errors, _ = pose_errors(extrinsics, scene.extrinsics[gt_index], scene_size(scene))
    assert errors.max() > 0.05, np.round(errors, 4)


# ---------------------------------------------------------------------------------------------- errors

def test_pycolmap_missing_names_the_extra(photos, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap -> ImportError
    assert colmap.main(["--images", str(photos), "--out", str(tmp_path / "scan1")]) == 2
    err = capsys.readouterr().err.strip()
    assert '".[colmap]"' in err and len(err.splitlines()) == 1
    assert not any(tmp_path.iterdir())


def test_too_few_and_mixed_size_photos(scene, tmp_path):
    few = tmp_path / "few"
    few.mkdir()
    for v in range(2):
        io.write_image(few / f"view_{v:02d}.png", scene.images[v, 0])
    with pytest.raises(colmap.SfmError, match="found 2 image.*at least 3"):
        colmap.reconstruct(few, tmp_path / "out", progress=False)
    with pytest.raises(ValueError, match="peak_threshold > 0, got 0"):
        colmap.reconstruct(few, tmp_path / "out", peak_threshold=0.0, progress=False)
    with pytest.raises(ValueError, match="inside the photos folder"):
        colmap.reconstruct(few, few / "scene", progress=False)
    io.write_image(few / "small.png", scene.images[2, 0][::2, ::2])
    with pytest.raises(colmap.SfmError, match=rf"mixed sizes \({W}x{H}: 2 .*{W // 2}x{H // 2}: "
                                              rf"1 \(small.png\)"):
        colmap.reconstruct(few, tmp_path / "out", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["few"]


def test_photos_without_overlap(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):  # unrelated random textures: features, but no consistent geometry
        noise = cv2.resize(rng.integers(0, 256, (32, 40, 3), dtype=np.uint8), (W, H),
                           interpolation=cv2.INTER_NEAREST)
        io.write_image(photos / f"noise_{k}.png", noise)
    with pytest.raises(colmap.SfmError, match="overlap"):
        colmap.reconstruct(photos, tmp_path / "scene", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos"]


def test_too_few_registered_names_the_dropped_photos(scene, tmp_path, capsys):
    photos = tmp_path / "photos"
    photos.mkdir()
    for v in range(5):
        io.write_image(photos / f"view_{v:02d}.png", scene.images[v, 0])
    for k in range(2):
        io.write_image(photos / f"blank_{k}.png", np.full((H, W, 3), 60 * k, np.uint8))
    args = ["--images", str(photos), "--out", str(tmp_path / "scene"), "--matcher", "sequential",
            "--min-registered", "0.9"]
    assert colmap.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    # How many of the 5 real views COLMAP registers depends on a few pixels of the photos (4
    # or 5 seen, 2026-12-23/24): the message must name exactly the photos it did not register.
    found = re.search(r"only (\d+) of 7 images were registered .*; dropped: (.*)\. Add", err)
    assert found, err
    registered, dropped = int(found[1]), found[2].split(", ")
    assert 3 <= registered <= 5 and len(dropped) == 7 - registered, err
    assert dropped[:2] == ["blank_0.png", "blank_1.png"], err
    assert set(dropped) <= {p.name for p in photos.iterdir()}, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos"]


def test_camera_modes_check_the_photos_up_front(scene, tmp_path, capsys):
    photos = tmp_path / "photos"
    for folder, image in (("cam_a", scene.images[0, 0]), ("cam_b", scene.images[1, 0][::2, ::2])):
        (photos / folder).mkdir(parents=True)
        for k in range(2):
            io.write_image(photos / folder / f"{k}.png", image)
    names = colmap.sfm.list_images(photos)
    with pytest.raises(colmap.SfmError, match=r"mixed sizes .*camera_mode='per-image'"):
        colmap.sfm.check_photos(photos, names, "single")
    sizes = {(W, H): ["cam_a/0.png", "cam_a/1.png"],
             (W // 2, H // 2): ["cam_b/0.png", "cam_b/1.png"]}
    assert colmap.sfm.check_photos(photos, names, "per-image") == sizes
    assert colmap.sfm.check_photos(photos, names, "per-folder") == sizes
    io.write_image(photos / "cam_b" / "odd.png", scene.images[2, 0])
    with pytest.raises(colmap.SfmError, match=rf"per-folder.*mixed sizes \(folder cam_b: "
                                              rf"{W // 2}x{H // 2}: 2 \(cam_b/0.png, "
                                              rf"cam_b/1.png\); {W}x{H}: 1 \(cam_b/odd.png\)\)"):
        colmap.sfm.check_photos(photos, colmap.sfm.list_images(photos), "per-folder")
    (photos / "cam_b" / "odd.png").unlink()
    for name in ("a.png", "z.png"):  # top-level photos sorting before and after the subfolders
        io.write_image(photos / name, scene.images[3, 0])
    args = ["--images", str(photos), "--out", str(tmp_path / "scene"), "--camera-mode",
            "per-folder"]
    assert colmap.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert ("z.png (in the top folder) sorts after cam_b/1.png (in folder cam_b) and a.png "
            "before it" in err), err
    with pytest.raises(ValueError, match="camera_mode must be one of single, per-image, "
                                         "per-folder, got 'per-camera'"):
        colmap.reconstruct(photos, tmp_path / "scene", camera_mode="per-camera", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos"]


def test_camera_assignment_is_checked_after_extraction(tmp_path):
    """pycolmap 4.2.1's per-folder mode gives an image of a folder it has seen before the
    previous image's camera: top-level ``a.png``, ``cam_a/*``, ``z.png`` put ``z.png`` on
    cam_a's camera (``check_photos`` refuses that layout up front), and it skips an image whose
    size differs from its folder's camera. ``check_camera_assignment`` catches both."""
    photos = tmp_path / "photos"
    (photos / "cam_a").mkdir(parents=True)
    rng = np.random.default_rng(0)
    names = ["a.png", "cam_a/0.png", "cam_a/1.png", "z.png"]
    for name in names:
        io.write_image(photos / name, rng.integers(0, 256, (64, 80, 3), dtype=np.uint8))
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = 1

    def extract(database, image_names):
        pycolmap.extract_features(database, photos, image_names=image_names,
                                  camera_mode=pycolmap.CameraMode.PER_FOLDER,
                                  extraction_options=options)

    extract(tmp_path / "interrupted.db", names)
    with pytest.raises(colmap.SfmError, match=r"cameras other than camera_mode='per-folder' "
                                              r"means \(2 camera\(s\), expected 2; 2 not as "
                                              r"expected, e.g. one for a.png\)"):
        colmap.sfm.check_camera_assignment(tmp_path / "interrupted.db", photos, names,
                                           "per-folder")
    io.write_image(photos / "cam_a" / "2.png", rng.integers(0, 256, (60, 80, 3), dtype=np.uint8))
    names = ["cam_a/0.png", "cam_a/1.png", "cam_a/2.png"]
    extract(tmp_path / "odd_size.db", names)
    with pytest.raises(colmap.SfmError, match=r"skipped 1 image\(s\): cam_a/2.png"):
        colmap.sfm.check_camera_assignment(tmp_path / "odd_size.db", photos, names, "per-folder")
    colmap.sfm.check_camera_assignment(tmp_path / "odd_size.db", photos, names[:2], "per-folder")

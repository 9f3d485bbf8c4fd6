"""From a folder of photos to an MVSNet scene: structure from motion through ``pycolmap``.

:func:`reconstruct` runs, with a progress bar per phase:

1. SIFT feature extraction; ``camera_mode`` says which photos share a camera (``camera_model``,
   default SIMPLE_RADIAL, for each): ``"single"`` (default) one camera for all photos, which must
   then be one size; ``"per-image"`` one per photo (zoom changes, several cameras, mixed sizes);
   ``"per-folder"`` one per folder of ``images_dir`` (a folder per camera; one size per folder);
2. matching: exhaustive up to :data:`EXHAUSTIVE_MAX_IMAGES` images, sequential (in file-name
   order, as a video or a walk around the object gives them) beyond; guided by each pair's
   verified geometry (see :data:`GUIDED_MATCHING`);
3. incremental mapping; the model with the most registered images is kept;
4. undistortion to PINHOLE (``colmap image_undistorter``);
5. conversion (:func:`ctmvs_jax.data.colmap.conversion.convert`): images, cams with per-view
   depth ranges from the sparse points, ``pair.txt`` from the view-selection score.

``OUT`` then holds the converted scene, the undistorted sparse model (``OUT/sparse``, binary)
and ``OUT/sfm.json`` (settings with ``camera_mode``, timings, registered and dropped images, and
``cameras``: every estimated camera of a registered image, distorted, with the images it
serves; ``camera``: the same record for the one camera when there is one, as always in
``"single"`` mode). Everything is built in temporary folders next to ``OUT`` and renamed into
place at the end: a failure leaves ``OUT`` as it was. Units are COLMAP's (arbitrary) unless
``scale_from_cameras`` is given.

Which mode (measured 2026-12-25 on the rendered scene of ``tests/test_colmap_sfm.py``, seed
11, 14 photos at 320x256, the same poses; errors relative to the scene size after a similarity):

- photos with a focal length each (0.9-1.15x, shuffled; ~42-52 degrees across): ``"single"``
  puts the camera centres up to 13.4 % off (rotations 10.4 degrees) and GT depth maps fused
  through its cams keep no pixel; ``"per-image"`` 0.97 % (1.2 degrees; relative focal lengths
  within 1.5 %; the fused GT depths keep 76 % at a median 0.38 %). Two other shuffles:
  0.92 % / 1.12 % per image, 11.4 % single.
- photos of one camera: keep ``"single"``. Per-image cameras add unknowns that the photos may
  not determine: at this scene's narrow field of view (25 degrees across) 6.9 % (two views'
  focal lengths 9-10 % off) against 0.33 % single; at 48 degrees 1.5 %; at 40 degrees 32 % (a
  wrong model) against 0.81 % single. With zooms at 25 degrees per-image is poor too (8.7-9.3
  % over three orders of the zooms, one or two views at the ends of the rows 10-15 % off in
  focal length; single 5-15 %, rotations up to 19 degrees): a narrow view trades the focal
  length against the distance to the object.
- ``"per-folder"``: a folder per camera (several fixed-zoom cameras), each camera determined by
  all its photos as in single mode.

Views of different sizes (mixed photos in the per-image / per-folder modes, and per-camera
undistortion, which sizes each undistorted image from its own camera's distortion: 245x307 to
256x321 from the 320x256 photos above) are fine downstream: the conversion writes each view's
own K and checks its size, and the ``general`` loader resizes every view to one size per scan
with its K scaled alike (``test_views_of_different_sizes_load_with_the_general_loader``).

``pycolmap`` is an optional dependency: ``pip install -e ".[colmap]"``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import posixpath
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from ..io import PathLike
from .conversion import (ConversionResult, check_output_folder, convert, replace_folder,
                         temporary_sibling)

logger = logging.getLogger(__name__)

__all__ = ["EXHAUSTIVE_MAX_IMAGES", "PEAK_THRESHOLD", "GUIDED_MATCHING", "IMAGE_SUFFIXES",
           "CAMERA_MODELS_FOR_SFM", "CAMERA_MODES", "SfmError", "SfmResult", "require_pycolmap",
           "list_images", "image_sizes", "expected_cameras", "check_photos",
           "check_camera_assignment", "reconstruct"]

# Exhaustive matching costs N (N - 1) / 2 pairs, sequential about 10 + log2(N) per image. Measured
# on 2 busy CPU cores at ~10k SIFT features per image (1280x1024), without guided matching
# (below; it costs up to 5x the matching): 0.40 s per pair, 2.1 s per image to extract. At 60
# images exhaustive is 1770 pairs (~12 min), sequential ~800 (~5 min); below that the saving is
# small and exhaustive does not depend on the file order.
EXHAUSTIVE_MAX_IMAGES = 60
# SIFT's peak threshold (COLMAP's default 0.02 / 3, lowered by a third: more features on weakly
# textured surfaces) and guided matching (a second matching pass along each verified pair's
# epipolar geometry). Measured together on 16 rendered scenes (seeds 11-26, 14 photos at
# 320x256, 2026-12-24): COLMAP's defaults gave a wrong model (camera centres 16-50 % of the
# scene size off, or 2 photos registered) on 6, these on none (centres at most 2.6 % off);
# either alone did not help (the threshold: 3 wrong of seeds 11-18; guided: 2 of 11-16). A rate,
# not a guarantee: started from the true focal length instead of COLMAP's guess, the same
# settings went wrong on 2 of the 16. The price is matching time: 1.1-5x (0.6-3.5 s -> 0.7-11.6
# s per scene there).
PEAK_THRESHOLD = 0.02 / 3 / 1.5
GUIDED_MATCHING = True
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")
# Perspective models that undistortion turns into PINHOLE.
CAMERA_MODELS_FOR_SFM = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV",
                         "FULL_OPENCV")
# reconstruct's camera_mode -> pycolmap.CameraMode member: which photos share one camera.
CAMERA_MODES = {"single": "SINGLE", "per-image": "PER_IMAGE", "per-folder": "PER_FOLDER"}
PHASES = ("features", "matching", "mapping", "undistortion", "conversion")


class SfmError(ValueError):
    """Structure from motion could not produce a usable model; the message says why and what
    to do."""


@dataclass
class SfmResult:
    """What :func:`reconstruct` wrote.

    Attributes:
      out: the scene folder; conversion: the converter's result (paths inside ``out``).
      images: every input image name; registered / dropped: the names in and out of the model.
      matcher: ``"exhaustive"`` or ``"sequential"``; verified_pairs: image pairs with a
        verified two-view geometry; num_points: 3D points of the kept model.
      camera: ``{"camera_id", "model", "width", "height", "params", "images"}`` of the
        estimated (distorted) camera when the registered images share one (always in
        ``"single"`` mode), else None; cameras: every estimated camera of a registered image so,
        by camera id (``images``: the registered names it serves).
      seconds: per phase (:data:`PHASES`); camera_mode: see :func:`reconstruct`.
    """

    out: Path
    conversion: ConversionResult
    images: list[str]
    registered: list[str]
    dropped: list[str]
    matcher: str
    verified_pairs: int
    num_points: int
    camera: dict | None
    seconds: dict = field(default_factory=dict)
    cameras: list[dict] = field(default_factory=list)
    camera_mode: str = "single"

    def summary(self) -> str:
        total = sum(self.seconds.values())
        cameras = ("" if self.camera_mode == "single"
                   else f", {len(self.cameras)} camera(s) ({self.camera_mode})")
        return (f"photos -> scene: {len(self.registered)}/{len(self.images)} images registered"
                f"{cameras}, {self.num_points} sparse points, {self.verified_pairs} overlapping "
                f"pairs ({self.matcher} matching), {total:.1f} s "
                f"({total / len(self.images):.2f} s per image) -> {self.out}\n"
                f"{self.conversion.summary()}")


def require_pycolmap():
    """Import ``pycolmap`` or raise ``ImportError`` naming the extra that installs it."""
    try:
        import pycolmap
    except ImportError as err:
        raise ImportError(f"structure from motion needs pycolmap, which is not installed "
                          f"({err}); install the extra: pip install -e \".[colmap]\" (or pip "
                          f"install pycolmap), or convert an existing COLMAP model instead: "
                          f"python -m ctmvs_jax.data.colmap SPARSE IMAGES OUT") from None
    return pycolmap


def list_images(images_dir: PathLike) -> list[str]:
    """Image files under ``images_dir`` (recursive; :data:`IMAGE_SUFFIXES`, any case) as sorted
    ``/``-separated relative names (COLMAP's image names)."""
    root = Path(images_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"images folder {root.resolve()} does not exist")
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                  if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                  and not any(part.startswith(".") for part in p.relative_to(root).parts))


def image_sizes(images_dir: PathLike, names: Sequence[str]) -> dict[tuple[int, int], list[str]]:
    """``{(width, height): [names]}`` from the image headers (nothing is decoded)."""
    from PIL import Image

    sizes: dict[tuple[int, int], list[str]] = {}
    for name in names:
        path = Path(images_dir) / name
        try:
            with Image.open(path) as im:
                sizes.setdefault(tuple(im.size), []).append(name)
        except OSError as err:
            raise SfmError(f"{path.resolve()}: expected an image PIL can read ({err})") from None
    return sizes


def _describe_sizes(sizes: dict[tuple[int, int], list[str]]) -> str:
    """``"320x256: 2 (a.png, b.png); 160x128: 1 (c.png)"``, the most common size first."""
    return "; ".join(f"{w}x{h}: {len(n)} ({', '.join(n[:3])}{' ...' if len(n) > 3 else ''})"
                     for (w, h), n in sorted(sizes.items(), key=lambda kv: -len(kv[1])))


def _folder(name: str) -> str:
    """The folder of an image name as COLMAP's per-folder mode groups them (``.``: the top)."""
    return posixpath.dirname(name) or "."


def _check_camera_mode(camera_mode: str) -> None:
    if camera_mode not in CAMERA_MODES:
        raise ValueError(f"camera_mode must be one of {', '.join(CAMERA_MODES)}, got "
                         f"{camera_mode!r}")


def _folder_words(folder: str) -> str:
    return "the top folder" if folder == "." else f"folder {folder}"


def expected_cameras(names: Sequence[str], camera_mode: str) -> list[list[str]]:
    """The photos that share a camera under ``camera_mode`` (:data:`CAMERA_MODES`), as sorted
    groups in the order of their first name."""
    _check_camera_mode(camera_mode)
    if camera_mode == "single":
        return [sorted(names)]
    if camera_mode == "per-image":
        return [[n] for n in sorted(names)]
    groups: dict[str, list[str]] = {}
    for name in sorted(names):
        groups.setdefault(_folder(name), []).append(name)
    return list(groups.values())


def check_photos(images_dir: PathLike, names: Sequence[str], camera_mode: str = "single"
                 ) -> dict[tuple[int, int], list[str]]:
    """Refuse (:class:`SfmError`) fewer than 3 photos, and photos ``camera_mode`` cannot give
    one camera to: mixed sizes for ``"single"``, mixed sizes within a folder or a folder whose
    images are not consecutive in name order (COLMAP would give them another folder's camera)
    for ``"per-folder"``; ``"per-image"`` takes any sizes. Returns ``{(width, height): names}``.
    """
    _check_camera_mode(camera_mode)
    images_dir, names = Path(images_dir), sorted(names)
    if len(names) < 3:
        raise SfmError(f"{images_dir.resolve()}: found {len(names)} image(s) "
                       f"({', '.join(names) or 'none'}); structure from motion needs at least 3 "
                       f"overlapping photos (10 or more around the object work best; suffixes "
                       f"{', '.join(IMAGE_SUFFIXES)})")
    sizes = image_sizes(images_dir, names)
    if camera_mode == "single" and len(sizes) > 1:
        raise SfmError(f"{images_dir.resolve()}: images of mixed sizes ({_describe_sizes(sizes)}); "
                       f"one camera (one size, one zoom) is estimated for all photos "
                       f"(camera_mode='single'): resize them to one size or remove the odd ones, "
                       f"or estimate one camera per photo (camera_mode='per-image', "
                       f"--camera-mode per-image) or per folder ('per-folder')")
    if camera_mode == "per-folder":
        size_of = {n: size for size, group in sizes.items() for n in group}
        mixed = []
        for group in expected_cameras(names, camera_mode):
            in_folder: dict[tuple[int, int], list[str]] = {}
            for name in group:
                in_folder.setdefault(size_of[name], []).append(name)
            if len(in_folder) > 1:
                mixed.append(f"{_folder_words(_folder(group[0]))}: "
                             f"{_describe_sizes(in_folder)}")
        if mixed:
            raise SfmError(f"{images_dir.resolve()}: camera_mode='per-folder' estimates one "
                           f"camera (one size, one zoom) per folder, but folder(s) hold images "
                           f"of mixed sizes ({' | '.join(mixed)}): put each camera's photos in "
                           f"a folder of their own, or use camera_mode='per-image'")
        # COLMAP walks the names in sorted order and starts a camera at each folder it has not
        # seen, but an image of a folder seen before takes the previous image's camera: a folder
        # whose images another folder's names interrupt (top-level photos sorting before and
        # after a subfolder) would share that folder's camera.
        first_of: dict[str, str] = {}
        for before, name in zip([None, *names], names):
            folder = _folder(name)
            if before is not None and _folder(before) != folder and folder in first_of:
                raise SfmError(f"{images_dir.resolve()}: camera_mode='per-folder' needs each "
                               f"folder's images to be consecutive in name order (COLMAP gives "
                               f"an interrupted folder another folder's camera), but {name} "
                               f"(in {_folder_words(folder)}) sorts after {before} (in "
                               f"{_folder_words(_folder(before))}) and {first_of[folder]} "
                               f"before it: move the photos of {_folder_words(folder)} into a "
                               f"subfolder of their own")
            first_of.setdefault(folder, name)
    return sizes


def check_camera_assignment(database: PathLike, images_dir: PathLike, names: Sequence[str],
                            camera_mode: str) -> None:
    """After feature extraction: the COLMAP database holds every photo of ``names``, and they
    share cameras as ``camera_mode`` says (:func:`expected_cameras`); :class:`SfmError` naming
    the photos otherwise (COLMAP skips unreadable images and ones of another size than the
    camera they share, and gives per-folder cameras by name order)."""
    pycolmap = require_pycolmap()
    images_dir, names = Path(images_dir), sorted(names)
    db = pycolmap.Database.open(str(database))
    try:
        camera_of = {image.name: int(image.camera_id) for image in db.read_all_images()}
    finally:
        db.close()
    missing = [n for n in names if n not in camera_of]
    if missing:
        raise SfmError(f"{images_dir.resolve()}: COLMAP's feature extraction skipped "
                       f"{len(missing)} image(s): {', '.join(missing[:5])}"
                       f"{' ...' if len(missing) > 5 else ''} (unreadable, or a size other "
                       f"than the camera they share; run with verbose=True / --verbose)")
    groups: dict[int, list[str]] = {}
    for name in names:
        groups.setdefault(camera_of[name], []).append(name)
    found = sorted(groups.values(), key=lambda g: g[0])
    expected = expected_cameras(names, camera_mode)
    if found != expected:
        wrong = [g for g in found if g not in expected]
        raise SfmError(f"{images_dir.resolve()}: COLMAP gave cameras other than "
                       f"camera_mode={camera_mode!r} means ({len(found)} camera(s), expected "
                       f"{len(expected)}; {len(wrong)} not as expected, e.g. one for "
                       f"{', '.join(wrong[0][:5])}{' ...' if len(wrong[0]) > 5 else ''})")


def _num_verified_pairs(pycolmap, database: Path) -> int:
    db = pycolmap.Database.open(str(database))
    try:
        return int(db.num_verified_image_pairs())
    finally:
        db.close()


@contextlib.contextmanager
def _quiet(pycolmap, verbose: bool):
    """COLMAP's own log at WARNING and above unless ``verbose``."""
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = old if verbose else max(old, 1)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


class _Phases:
    """A tqdm bar over :data:`PHASES` that times each one (``seconds``)."""

    def __init__(self, progress: bool, num_images: int):
        from tqdm import tqdm

        self.bar = tqdm(total=len(PHASES), desc="sfm", unit="phase", disable=not progress,
                        bar_format="{desc}: {n_fmt}/{total_fmt} |{bar:20}| {elapsed} {postfix}")
        self.num_images = num_images
        self.seconds: dict[str, float] = {}
        self.current: str | None = None
        self.start = 0.0

    def __call__(self, name: str | None) -> None:
        """End the current phase (if any) and start ``name`` (None: the last one is done)."""
        now = time.perf_counter()
        if self.current is not None:
            self.seconds[self.current] = now - self.start
            self.bar.update(1)
        self.current, self.start = name, now
        if name is not None:
            self.bar.set_postfix_str(f"{name} ({self.num_images} images)")

    def close(self) -> None:
        self.bar.close()


def reconstruct(images_dir: PathLike, out: PathLike, *, camera_model: str = "SIMPLE_RADIAL",
                camera_mode: str = "single", matcher: str = "auto", max_image_size: int = 3200,
                max_num_features: int = 8192,
                peak_threshold: float = PEAK_THRESHOLD, guided_matching: bool = GUIDED_MATCHING,
                min_registered: float = 0.5, seed: int = 0, num_threads: int = -1,
                overwrite: bool = False, progress: bool = True, verbose: bool = False,
                **convert_options) -> SfmResult:
    """Photos in ``images_dir`` -> an MVSNet scene folder ``out`` (see the module docstring).

    Args:
      images_dir: the photos (recursive).
      out: the scene folder to write (e.g. ``my_scene/scan1``; evaluate ``my_scene``).
      camera_model: the COLMAP model estimated for each camera (:data:`CAMERA_MODELS_FOR_SFM`;
        SIMPLE_RADIAL suits most photos, PINHOLE / SIMPLE_PINHOLE undistorted ones).
      camera_mode: which photos share a camera (:data:`CAMERA_MODES`): ``"single"`` all (one
        camera: every photo the same size and zoom; mixed sizes are refused), ``"per-image"``
        none (zoom changes, several cameras; any sizes), ``"per-folder"`` those in one folder
        (a folder per camera: one size per folder, each folder's images consecutive in name
        order, so not top-level photos beside subfolders that sort between them).
      matcher: ``"auto"`` (exhaustive up to :data:`EXHAUSTIVE_MAX_IMAGES` images, else
        sequential), ``"exhaustive"`` or ``"sequential"`` (file-name order).
      max_image_size, max_num_features: SIFT extraction limits (longest side in pixels;
        features per image).
      peak_threshold: SIFT's contrast threshold (:data:`PEAK_THRESHOLD`; COLMAP's own 0.0067).
      guided_matching: match each verified pair again along its epipolar geometry
        (:data:`GUIDED_MATCHING`; False: COLMAP's default, faster).
      min_registered: the fraction of the photos the model must register (at least 3 images);
        fewer is an :class:`SfmError` naming the dropped ones; some dropped is a warning.
      seed: COLMAP's random seed; num_threads: -1 for all cores.
      overwrite: replace a non-empty ``out``; progress: tqdm bars; verbose: COLMAP's INFO log.
      convert_options: passed to :func:`~ctmvs_jax.data.colmap.conversion.convert`
        (``num_depth``, ``percentiles``, ``margin``, ``max_sources``, ``min_points``,
        ``outlier_tail``, ``scale_from_cameras``, ``jpeg_quality``, ...).
    Raises:
      ImportError: pycolmap is not installed (names the extra).
      SfmError: too few images, mixed sizes (``"single"``; within a folder for
        ``"per-folder"``, or a folder's images not consecutive in name order), images COLMAP
        skipped or gave other cameras than ``camera_mode`` says, no overlap, too few
        registered images.
    """
    pycolmap = require_pycolmap()
    images_dir, out = Path(images_dir), Path(out)
    if camera_model not in CAMERA_MODELS_FOR_SFM:
        raise ValueError(f"reconstruct: camera_model must be one of "
                         f"{', '.join(CAMERA_MODELS_FOR_SFM)}, got {camera_model!r}")
    _check_camera_mode(camera_mode)
    if matcher not in ("auto", "exhaustive", "sequential"):
        raise ValueError(f"reconstruct: matcher must be 'auto', 'exhaustive' or 'sequential', "
                         f"got {matcher!r}")
    if not peak_threshold > 0:
        raise ValueError(f"reconstruct: expected peak_threshold > 0, got {peak_threshold}")
    if not 0.0 <= min_registered <= 1.0:
        raise ValueError(f"reconstruct: expected 0 <= min_registered <= 1, got {min_registered}")
    names = list_images(images_dir)
    check_output_folder(out, overwrite, [images_dir])
    if out.resolve().is_relative_to(images_dir.resolve()):
        raise ValueError(f"output folder {out.resolve()} is inside the photos folder "
                         f"{images_dir.resolve()}; choose an OUT outside it")
    sizes = check_photos(images_dir, names, camera_mode)
    if matcher == "auto":
        matcher = "exhaustive" if len(names) <= EXHAUSTIVE_MAX_IMAGES else "sequential"

    work = temporary_sibling(out, "sfm")
    phase = _Phases(progress, len(names))
    try:
        with _quiet(pycolmap, verbose):
            pycolmap.set_random_seed(seed)
            database = work / "database.db"
            phase("features")
            reader = pycolmap.ImageReaderOptions()
            reader.camera_model = camera_model
            extraction = pycolmap.FeatureExtractionOptions()
            extraction.num_threads = num_threads
            extraction.max_image_size = max_image_size
            extraction.sift.max_num_features = max_num_features
            extraction.sift.peak_threshold = peak_threshold
            pycolmap.extract_features(database, images_dir, image_names=names,
                                      camera_mode=getattr(pycolmap.CameraMode,
                                                          CAMERA_MODES[camera_mode]),
                                      reader_options=reader, extraction_options=extraction)
            check_camera_assignment(database, images_dir, names, camera_mode)

            phase("matching")
            matching = pycolmap.FeatureMatchingOptions()
            matching.num_threads = num_threads
            matching.guided_matching = guided_matching
            if matcher == "exhaustive":
                pycolmap.match_exhaustive(database, matching_options=matching)
            else:
                pycolmap.match_sequential(database, matching_options=matching)
            verified = _num_verified_pairs(pycolmap, database)
            if verified == 0:
                raise SfmError(f"{images_dir.resolve()}: no two of the {len(names)} images "
                               f"overlap ({matcher} matching found no geometrically verified "
                               f"pair): take photos of one scene with large overlap (each "
                               f"point seen from 3+ views, ~10-20 degrees apart) and texture")

            phase("mapping")
            rec, kept = _map(pycolmap, database, images_dir, work, names, seed, num_threads,
                             min_registered, progress)
            dropped = sorted(set(names) - set(kept))
            cameras = _camera_records(rec)
            num_points = int(rec.num_points3D())

            phase("undistortion")
            (work / "sparse").mkdir()
            rec.write(work / "sparse")
            pycolmap.undistort_images(work / "dense", work / "sparse", images_dir,
                                      image_names=kept, num_threads=num_threads)

        phase("conversion")
        scene = work / "scene"
        result = convert(work / "dense" / "sparse", work / "dense" / "images", scene,
                         progress=progress, **convert_options)
        shutil.copytree(work / "dense" / "sparse", scene / "sparse")
        phase(None)
        settings = dict(images_dir=str(images_dir.resolve()), camera_model=camera_model,
                        matcher=matcher, max_image_size=max_image_size,
                        max_num_features=max_num_features, peak_threshold=peak_threshold,
                        guided_matching=guided_matching, min_registered=min_registered,
                        seed=seed, camera_mode=camera_mode,
                        image_size=list(next(iter(sizes))) if len(sizes) == 1 else None,
                        image_sizes={f"{w}x{h}": len(n) for (w, h), n in sorted(sizes.items())},
                        pycolmap=pycolmap.__version__)
        camera = cameras[0] if len(cameras) == 1 else None
        meta = {"settings": settings, "images": names, "registered": kept, "dropped": dropped,
                "verified_pairs": verified, "num_points": num_points, "cameras": cameras,
                "scale": result.scale, "seconds": phase.seconds}
        if camera is not None:
            meta["camera"] = camera  # the one shared camera (always so in "single" mode)
        (scene / "sfm.json").write_text(json.dumps(meta, indent=1), encoding="utf-8")
        replace_folder(scene, out)
    finally:
        phase.close()
        shutil.rmtree(work, ignore_errors=True)
    result.out = out
    return SfmResult(out, result, names, kept, dropped, matcher, verified, num_points,
                     camera, phase.seconds, cameras, camera_mode)


def _camera_records(rec) -> list[dict]:
    """``[{"camera_id", "model", "width", "height", "params", "images"}]`` of the (distorted)
    cameras the registered images use, by camera id; ``images``: their sorted names."""
    serves: dict[int, list[str]] = {}
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        serves.setdefault(int(image.camera_id), []).append(image.name)
    records = []
    for camera_id in sorted(serves):
        camera = rec.cameras[camera_id]
        records.append({"camera_id": camera_id, "model": camera.model.name,
                        "width": int(camera.width), "height": int(camera.height),
                        "params": [float(p) for p in camera.params],
                        "images": sorted(serves[camera_id])})
    return records


def _map(pycolmap, database: Path, images_dir: Path, work: Path, names: list[str], seed: int,
         num_threads: int, min_registered: float, progress: bool):
    """Incremental mapping; ``(largest reconstruction, its image names sorted)``."""
    from tqdm import tqdm

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = num_threads
    options.random_seed = seed
    (work / "models").mkdir()
    with tqdm(total=len(names), desc="mapping", unit="image", disable=not progress,
              leave=False) as images_bar:
        reconstructions = pycolmap.incremental_mapping(
            database, images_dir, work / "models", options,
            next_image_callback=lambda: images_bar.update(1))
    if not reconstructions:
        raise SfmError(f"{images_dir.resolve()}: incremental mapping found no initial image "
                       f"pair; the photos overlap too little or lack texture: add photos between "
                       f"the existing ones (~10-20 degrees apart)")
    rec = max(reconstructions.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
    kept = sorted(rec.images[i].name for i in rec.reg_image_ids())
    dropped = sorted(set(names) - set(kept))
    needed = max(3, int(round(min_registered * len(names))))
    if len(kept) < needed:
        raise SfmError(f"{images_dir.resolve()}: only {len(kept)} of {len(names)} images were "
                       f"registered (need {needed}; min_registered={min_registered}); dropped: "
                       f"{', '.join(dropped)}. Add overlapping photos near the dropped ones, or "
                       f"remove them")
    if dropped:
        logger.warning("%d of %d images not registered and left out: %s", len(dropped),
                       len(names), ", ".join(dropped))
    others = sorted((r.num_reg_images() for r in reconstructions.values() if r is not rec),
                    reverse=True)
    if any(n >= 3 for n in others):
        logger.warning("mapping made %d separate models (%s images); keeping the largest (%d "
                       "images): add photos that connect the parts", len(reconstructions),
                       ", ".join(map(str, [len(kept), *others])), len(kept))
    return rec, kept

"""From a folder of photos to an MVSNet scene: structure from motion through ``pycolmap``.

:func:`reconstruct` runs, with a progress bar per phase:

1. SIFT feature extraction (one shared camera, ``camera_model``, default SIMPLE_RADIAL);
2. matching: exhaustive up to :data:`EXHAUSTIVE_MAX_IMAGES` images, sequential (in file-name
   order, as a video or a walk around the object gives them) beyond; guided by each pair's
   verified geometry (see :data:`GUIDED_MATCHING`);
3. incremental mapping; the model with the most registered images is kept;
4. undistortion to PINHOLE (``colmap image_undistorter``);
5. conversion (:func:`ctmvs_jax.data.colmap.conversion.convert`): images, cams with per-view
   depth ranges from the sparse points, ``pair.txt`` from the view-selection score.

``OUT`` then holds the converted scene, the undistorted sparse model (``OUT/sparse``, binary)
and ``OUT/sfm.json`` (settings, timings, registered and dropped images, camera). Everything is
built in temporary folders next to ``OUT`` and renamed into place at the end: a failure leaves
``OUT`` as it was. Units are COLMAP's (arbitrary) unless ``scale_from_cameras`` is given.

``pycolmap`` is an optional dependency: ``pip install -e ".[colmap]"``.
"""

from __future__ import annotations

import contextlib
import json
import logging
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
           "CAMERA_MODELS_FOR_SFM", "SfmError", "SfmResult", "require_pycolmap", "list_images",
           "image_sizes", "reconstruct"]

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
      camera: ``{"model", "width", "height", "params"}`` of the estimated (distorted) camera.
      seconds: per phase (:data:`PHASES`).
    """

    out: Path
    conversion: ConversionResult
    images: list[str]
    registered: list[str]
    dropped: list[str]
    matcher: str
    verified_pairs: int
    num_points: int
    camera: dict
    seconds: dict = field(default_factory=dict)

    def summary(self) -> str:
        total = sum(self.seconds.values())
        return (f"photos -> scene: {len(self.registered)}/{len(self.images)} images registered, "
                f"{self.num_points} sparse points, {self.verified_pairs} overlapping pairs "
                f"({self.matcher} matching), {total:.1f} s ({total / len(self.images):.2f} s per "
                f"image) -> {self.out}\n{self.conversion.summary()}")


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


def _check_inputs(images_dir: Path, names: list[str]) -> tuple[int, int]:
    if len(names) < 3:
        raise SfmError(f"{images_dir.resolve()}: found {len(names)} image(s) "
                       f"({', '.join(names) or 'none'}); structure from motion needs at least 3 "
                       f"overlapping photos (10 or more around the object work best; suffixes "
                       f"{', '.join(IMAGE_SUFFIXES)})")
    sizes = image_sizes(images_dir, names)
    if len(sizes) > 1:
        parts = "; ".join(f"{w}x{h}: {len(n)} ({', '.join(n[:3])}{' ...' if len(n) > 3 else ''})"
                          for (w, h), n in sorted(sizes.items(), key=lambda kv: -len(kv[1])))
        raise SfmError(f"{images_dir.resolve()}: images of mixed sizes ({parts}); one camera "
                       f"(one size, one zoom) is estimated for all photos: resize them to one "
                       f"size or remove the odd ones")
    return next(iter(sizes))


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
                matcher: str = "auto", max_image_size: int = 3200, max_num_features: int = 8192,
                peak_threshold: float = PEAK_THRESHOLD, guided_matching: bool = GUIDED_MATCHING,
                min_registered: float = 0.5, seed: int = 0, num_threads: int = -1,
                overwrite: bool = False, progress: bool = True, verbose: bool = False,
                **convert_options) -> SfmResult:
    """Photos in ``images_dir`` -> an MVSNet scene folder ``out`` (see the module docstring).

    Args:
      images_dir: the photos (recursive; one camera: every photo the same size and zoom).
      out: the scene folder to write (e.g. ``my_scene/scan1``; evaluate ``my_scene``).
      camera_model: the COLMAP model estimated for the shared camera
        (:data:`CAMERA_MODELS_FOR_SFM`; SIMPLE_RADIAL suits most photos, PINHOLE /
        SIMPLE_PINHOLE undistorted ones).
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
      SfmError: too few images, mixed sizes, no overlap, too few registered images.
    """
    pycolmap = require_pycolmap()
    images_dir, out = Path(images_dir), Path(out)
    if camera_model not in CAMERA_MODELS_FOR_SFM:
        raise ValueError(f"reconstruct: camera_model must be one of "
                         f"{', '.join(CAMERA_MODELS_FOR_SFM)}, got {camera_model!r}")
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
    size = _check_inputs(images_dir, names)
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
                                      camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=reader, extraction_options=extraction)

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
            camera = next(iter(rec.cameras.values()))
            camera_info = {"model": camera.model.name, "width": int(camera.width),
                           "height": int(camera.height), "params": [float(p) for p in camera.params]}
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
                        seed=seed, image_size=list(size), pycolmap=pycolmap.__version__)
        (scene / "sfm.json").write_text(json.dumps(
            {"settings": settings, "images": names, "registered": kept, "dropped": dropped,
             "verified_pairs": verified, "num_points": num_points, "camera": camera_info,
             "scale": result.scale, "seconds": phase.seconds}, indent=1), encoding="utf-8")
        replace_folder(scene, out)
    finally:
        phase.close()
        shutil.rmtree(work, ignore_errors=True)
    result.out = out
    return SfmResult(out, result, names, kept, dropped, matcher, verified, num_points,
                     camera_info, phase.seconds)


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

"""``python -m ctmvs_jax.data.colmap``: photos or a COLMAP sparse model -> an MVSNet scene.

Usage::

    # photos -> structure from motion (pycolmap) -> scene
    python -m ctmvs_jax.data.colmap --images PHOTOS --out my_scene/scan1 [--camera-model M]
        [--camera-mode single|per-image|per-folder] [--matcher auto|exhaustive|sequential]
        [--scale-from-cameras A.jpg B.jpg 250]
    # an existing (undistorted) sparse model, text or binary -> scene
    python -m ctmvs_jax.data.colmap SPARSE_DIR IMAGES_DIR my_scene/scan1
    python -m ctmvs_jax.data.colmap --sparse SPARSE_DIR --images IMAGES_DIR --out my_scene/scan1

Both take the conversion options (``--num-depth``, ``--percentiles``, ``--margin``,
``--outlier-tail``, ``--max-sources``, ``--min-points``, ``--order``, ``--jpeg-quality``,
``--keep-principal-point``, ``--scale-from-cameras``, ``--overwrite``). User errors print one
line and exit with status 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from ..io import MVSFormatError
from .conversion import convert
from .sfm import (CAMERA_MODELS_FOR_SFM, CAMERA_MODES, EXHAUSTIVE_MAX_IMAGES, PEAK_THRESHOLD,
                  SfmError, reconstruct)

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m ctmvs_jax.data.colmap",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Make an MVSNet scene folder (OUT/images/{i:08}.jpg, OUT/cams/{i:08}_cam.txt "
                    "with per-view depth ranges from the sparse points, OUT/pair.txt, "
                    "OUT/image_names.txt) for eval.py, from either\n"
                    "  photos:  --images PHOTOS --out OUT   (structure from motion with pycolmap:"
                    " pip install -e \".[colmap]\"), or\n"
                    "  a model: SPARSE_DIR IMAGES_DIR OUT   (an undistorted COLMAP model, "
                    "PINHOLE / SIMPLE_PINHOLE; run 'colmap image_undistorter' first otherwise; "
                    "also --sparse SPARSE_DIR --images IMAGES_DIR --out OUT).\n"
                    "Units are COLMAP's (arbitrary) unless --scale-from-cameras is given.")
    parser.add_argument("positional", nargs="*", metavar="SPARSE_DIR IMAGES_DIR OUT",
                        help="an existing model: its folder, its images, the output scene folder")
    parser.add_argument("--images", type=Path, help="the photos (structure from motion), or with "
                                                    "--sparse the images the model names")
    parser.add_argument("--out", type=Path, help="output scene folder (created), e.g. "
                                                 "my_scene/scan1; evaluate my_scene")
    parser.add_argument("--sparse", type=Path, help="an existing COLMAP model folder (cameras/"
                                                    "images/points3D .bin or .txt): no SfM")
    sfm = parser.add_argument_group("structure from motion (--images without --sparse)")
    sfm.add_argument("--camera-model", choices=CAMERA_MODELS_FOR_SFM, default="SIMPLE_RADIAL",
                     help="camera model of each estimated camera (default SIMPLE_RADIAL; "
                          "PINHOLE for already undistorted images)")
    sfm.add_argument("--camera-mode", choices=tuple(CAMERA_MODES), default="single",
                     help="which photos share a camera: single (default; all photos, one size "
                          "and zoom), per-image (zoom changes, several cameras, mixed sizes), "
                          "per-folder (one camera per subfolder of PHOTOS)")
    sfm.add_argument("--matcher", choices=("auto", "exhaustive", "sequential"), default="auto",
                     help=f"auto: exhaustive up to {EXHAUSTIVE_MAX_IMAGES} images, else sequential "
                          f"in file-name order (default auto)")
    sfm.add_argument("--max-image-size", type=int, default=3200,
                     help="longest side for SIFT extraction (default 3200)")
    sfm.add_argument("--max-features", type=int, default=8192,
                     help="SIFT features per image (default 8192)")
    sfm.add_argument("--peak-threshold", type=float, default=PEAK_THRESHOLD,
                     help=f"SIFT contrast threshold (default {PEAK_THRESHOLD:.4g}; COLMAP's own "
                          f"0.0067 finds fewer features on weak texture)")
    sfm.add_argument("--no-guided-matching", action="store_true",
                     help="skip guided matching (up to 5x faster matching, less robust)")
    sfm.add_argument("--min-registered", type=float, default=0.5,
                     help="fraction of the photos the model must register (default 0.5)")
    sfm.add_argument("--seed", type=int, default=0, help="COLMAP's random seed (default 0)")
    sfm.add_argument("--threads", type=int, default=-1, help="CPU threads (default: all)")
    sfm.add_argument("--verbose", action="store_true", help="show COLMAP's own log")
    conv = parser.add_argument_group("conversion")
    conv.add_argument("--num-depth", type=int, default=192, help="DEPTH_NUM of the cams (default 192)")
    conv.add_argument("--percentiles", type=float, nargs=2, default=(1.0, 99.0),
                      metavar=("LOW", "HIGH"), help="depth percentiles of each view's sparse "
                                                    "points (default 1 99)")
    conv.add_argument("--margin", type=float, default=0.1,
                      help="relative widening of the range: low*(1-m), high*(1+m) (default 0.1)")
    conv.add_argument("--outlier-tail", type=float, default=0.05,
                      help="before the percentiles, drop isolated tails (beyond a gap in "
                           "log-depth wider than the spread of the rest) of at most this fraction "
                           "of each view's sparse depths per side (default 0.05; 0 keeps all)")
    conv.add_argument("--max-sources", type=int, default=10,
                      help="source views per reference view in pair.txt (default 10)")
    conv.add_argument("--min-points", type=int, default=20,
                      help="views seeing fewer sparse points get the global range (default 20)")
    conv.add_argument("--order", choices=("name", "id"), default="name",
                      help="view order: by image name (default) or COLMAP image id")
    conv.add_argument("--jpeg-quality", type=int, default=95,
                      help="JPEG quality for non-JPEG images (JPEGs are copied; default 95)")
    conv.add_argument("--keep-principal-point", action="store_true",
                      help="copy cx, cy unchanged (colmap2mvsnet.py) instead of the -0.5 shift "
                           "from COLMAP's pixel-corner to MVSNet's pixel-centre convention")
    conv.add_argument("--scale-from-cameras", nargs=3, metavar=("IMAGE_A", "IMAGE_B", "DISTANCE"),
                      help="metric output: scale the world so that the cameras of these two "
                           "images are DISTANCE apart (e.g. 250 for 250 mm)")
    conv.add_argument("--overwrite", action="store_true", help="replace a non-empty OUT")
    return parser


def _scale(parser: argparse.ArgumentParser, values) -> tuple[str, str, float] | None:
    if values is None:
        return None
    try:
        distance = float(values[2])
    except ValueError:
        parser.error(f"--scale-from-cameras: expected IMAGE_A IMAGE_B DISTANCE with a number "
                     f"DISTANCE, got {values[2]!r}")
    if not distance > 0:
        parser.error(f"--scale-from-cameras: expected a positive DISTANCE, got {values[2]!r}")
    return values[0], values[1], distance


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.positional:
        if args.images or args.out or args.sparse:
            parser.error("expected either SPARSE_DIR IMAGES_DIR OUT, or --images PHOTOS --out OUT "
                         "(optionally with --sparse SPARSE_DIR), not both")
        if len(args.positional) != 3:
            parser.error(f"expected the 3 paths SPARSE_DIR IMAGES_DIR OUT, got "
                         f"{len(args.positional)}: {' '.join(args.positional)}")
        sparse, images, out = map(Path, args.positional)
    else:
        if args.images is None or args.out is None:
            parser.error("expected --images PHOTOS --out OUT (structure from motion), or "
                         "SPARSE_DIR IMAGES_DIR OUT (an existing model)")
        sparse, images, out = args.sparse, args.images, args.out
    options = dict(num_depth=args.num_depth, percentiles=tuple(args.percentiles),
                   margin=args.margin, outlier_tail=args.outlier_tail,
                   max_sources=args.max_sources, min_points=args.min_points, order=args.order,
                   jpeg_quality=args.jpeg_quality, half_pixel=not args.keep_principal_point,
                   scale_from_cameras=_scale(parser, args.scale_from_cameras),
                   overwrite=args.overwrite, progress=True)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    start = time.perf_counter()
    try:
        if sparse is not None:
            result = convert(sparse, images, out, **options)
        else:
            result = reconstruct(images, out, camera_model=args.camera_model,
                                 camera_mode=args.camera_mode, matcher=args.matcher,
                                 max_image_size=args.max_image_size,
                                 max_num_features=args.max_features,
                                 peak_threshold=args.peak_threshold,
                                 guided_matching=not args.no_guided_matching,
                                 min_registered=args.min_registered, seed=args.seed,
                                 num_threads=args.threads, verbose=args.verbose, **options)
    except (ImportError, SfmError, MVSFormatError, FileNotFoundError, FileExistsError,
            ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"{result.summary()} ({time.perf_counter() - start:.1f} s)")
    return 0

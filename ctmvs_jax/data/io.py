"""The file formats of the MVS data sets, read and written exactly as they ship.

- **PFM** (``.pfm``): :mod:`ctmvs_jax.data.pfm` (re-exported here): ``PF`` / ``Pf``, ``W H``, a
  scale whose sign gives the byte order, then ``H * W * C`` float32 values bottom row first.
- **MVSNet camera** (``*_cam.txt``)::

      extrinsic
      E00 E01 E02 E03        # 4x4 world-to-camera
      E10 E11 E12 E13
      E20 E21 E22 E23
      0 0 0 1

      intrinsic
      fx 0 cx                # 3x3 pinhole
      0 fy cy
      0 0 1

      DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]

  The official loaders read the lines by position (1-4 extrinsic, 7-9 intrinsic, 11 depth); this
  reader finds the two headers, so trailing blanks, CRLF endings, a byte-order mark or a missing
  blank line are accepted, and anything else raises :class:`MVSFormatError` with the file, line
  and expectation. The values are checked too (:func:`read_cam`): all finite, and the rules of
  :mod:`ctmvs_jax.data.camera_values` (``R`` a rotation within ``ROTATION_TOLERANCE`` = 1e-3,
  ``K`` invertible with positive focal lengths, a usable depth sweep).
- **pair.txt**: the number of views, then per view a line with the reference id and a line
  ``M src_1 score_1 ... src_M score_M`` (ids >= 0; a view may not be its own source nor be
  listed twice as a reference).
- **Images** (``.png``/``.jpg``) as float32 RGB in [0, 1]; **masks** (DTU ``depth_visual_*.png``)
  as ``value > 10`` (the official threshold on the 8-bit grey value; a 0/1 mask as
  ``value > 0``). A JPEG must hold its EOI marker and a PNG its IEND chunk (a truncated file is
  an error, not a partly grey image; data appended after the end, as phones write, is allowed);
  :func:`check_image` also decodes the whole stream strictly with PIL, which catches corrupt
  data inside it (OpenCV only prints libjpeg's warning and returns the image).
- **Scan lists**: one name per line (``#`` comment lines ignored).

Text files may start with a byte-order mark (UTF-8 or UTF-16, as Windows tools write them):
they read as without (:mod:`ctmvs_jax.data.file_bytes`).

All arrays are numpy; matrices and images are float32.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from importlib import resources
from io import BytesIO
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from PIL import Image

from . import file_bytes
from .camera_values import ROTATION_TOLERANCE, intrinsic_problem, rotation_problem, sweep_problem
from .errors import MVSFormatError, PathLike, require_file
from .pfm import pfm_shape, read_pfm, write_pfm

# The official DTU mask threshold: depth_visual pixels brighter than this are valid.
MASK_THRESHOLD = 10

__all__ = [
    "MVSFormatError", "Camera", "read_pfm", "write_pfm", "read_cam", "write_cam", "read_pair",
    "write_pair", "read_image", "write_image", "read_mask", "write_mask", "read_list",
    "write_list", "packaged_list", "require_file", "check_image", "image_header_size", "pfm_shape", "MASK_THRESHOLD",
    "ROTATION_TOLERANCE",
]


# ----------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------

@dataclass
class Camera:
    """One MVSNet ``cam.txt``.

    Attributes:
      extrinsic: float32 ``[4, 4]`` world-to-camera (``x_cam = E @ x_world``).
      intrinsic: float32 ``[3, 3]`` pinhole matrix at the resolution the file was written for.
      depth_min: first depth of the sweep.
      depth_interval: spacing of the sweep (second field of the depth line).
      num_depth: third field, if present (written as a float by some tools; stored as int).
      depth_max: fourth field, if present.
    """

    extrinsic: np.ndarray
    intrinsic: np.ndarray
    depth_min: float
    depth_interval: float
    num_depth: int | None = None
    depth_max: float | None = None

    def __post_init__(self):
        self.extrinsic = np.asarray(self.extrinsic, dtype=np.float32).reshape(4, 4)
        self.intrinsic = np.asarray(self.intrinsic, dtype=np.float32).reshape(3, 3)
        self.depth_min = float(self.depth_min)
        self.depth_interval = float(self.depth_interval)
        self.num_depth = None if self.num_depth is None else int(self.num_depth)
        self.depth_max = None if self.depth_max is None else float(self.depth_max)

    @property
    def depth_fields(self) -> tuple[float, ...]:
        """The depth line's fields as written (2, 3 or 4 values)."""
        fields: tuple[float, ...] = (self.depth_min, self.depth_interval)
        if self.num_depth is not None:
            fields += (float(self.num_depth),)
            if self.depth_max is not None:
                fields += (self.depth_max,)
        return fields

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, float64 ``[3]``."""
        r = self.extrinsic[:3, :3].astype(np.float64)
        return -r.T @ self.extrinsic[:3, 3].astype(np.float64)

    def replace(self, **changes) -> "Camera":
        return dataclasses.replace(self, **changes)


def _parse_floats(path, lineno: int, text: str, count: int | tuple[int, ...], what: str) -> list[float]:
    tokens = text.split()
    counts = (count,) if isinstance(count, int) else count
    if len(tokens) not in counts:
        expected = " or ".join(str(c) for c in counts)
        raise MVSFormatError(path, lineno, f"expected {expected} numbers ({what}), got "
                                           f"{len(tokens)}: {text.strip()!r}")
    try:
        return [float(t) for t in tokens]
    except ValueError:
        raise MVSFormatError(path, lineno, f"expected numbers ({what}), got {text.strip()!r}") from None


def read_cam(path: PathLike, *, require_sweep: bool = True) -> Camera:
    """Read an MVSNet ``cam.txt`` (see the module docstring for the layout) and check its values.

    The depth line may have 2 (``depth_min interval``), 3 (``+ num_depth``) or 4
    (``+ depth_max``) fields. Every value must be finite, the extrinsic's rotation block
    orthonormal (``max|R^T R - I| <= ROTATION_TOLERANCE``) with ``det R > 0``, and the intrinsic
    invertible with positive focal lengths ``K[0, 0]``, ``K[1, 1]``.

    Args:
      require_sweep: the depth line must describe a depth sweep: ``DEPTH_INTERVAL > 0``,
        ``DEPTH_NUM >= 1`` and ``DEPTH_MAX > DEPTH_MIN`` where given (what every data set's
        input cams hold). False accepts any finite line, e.g. the ``0 0 0 0`` the official
        ``test.py`` writes into its output cams.
    Raises:
      MVSFormatError naming the file, the line and the expectation on any deviation;
      FileNotFoundError with the full path if the file does not exist.
    """
    path = require_file(path, "camera file")
    lines = file_bytes.read_lines(path)
    # (lineno, text) of the non-empty lines, 1-based numbering as an editor shows it.
    rows = [(i + 1, line) for i, line in enumerate(lines) if line.strip()]
    pos = 0

    def expect_header(name: str) -> None:
        nonlocal pos
        if pos >= len(rows):
            raise MVSFormatError(path, len(lines) + 1, f"expected the '{name}' header, "
                                                       f"found the end of the file")
        lineno, text = rows[pos]
        if text.strip().lower() != name:
            raise MVSFormatError(path, lineno, f"expected the '{name}' header, got {text.strip()!r}")
        pos += 1

    def take_matrix(n: int, what: str) -> tuple[np.ndarray, list[int]]:
        nonlocal pos
        values, numbers = [], []
        for r in range(n):
            if pos >= len(rows):
                raise MVSFormatError(path, len(lines) + 1, f"expected row {r} of the {what} "
                                                           f"({n} numbers), found the end of the file")
            lineno, text = rows[pos]
            row = _parse_floats(path, lineno, text, n, f"row {r} of the {n}x{n} {what}")
            if not np.all(np.isfinite(row)):
                raise MVSFormatError(path, lineno, f"expected finite numbers in row {r} of the "
                                                   f"{what}, got {text.strip()!r}")
            values.append(row)
            numbers.append(lineno)
            pos += 1
        return np.array(values, dtype=np.float64), numbers

    expect_header("extrinsic")
    extrinsic, ext_lines = take_matrix(4, "extrinsic")
    if not np.allclose(extrinsic[3], [0, 0, 0, 1], atol=1e-6):
        raise MVSFormatError(path, rows[pos - 1][0], f"expected the extrinsic's last row to be "
                                                     f"'0 0 0 1', got {rows[pos - 1][1].strip()!r}")
    problem = rotation_problem(extrinsic[:3, :3])
    if problem:
        raise MVSFormatError(path, ext_lines[0], f"{problem} (the extrinsic's 3x3 block, lines "
                                                 f"{ext_lines[0]}-{ext_lines[2]})")
    expect_header("intrinsic")
    intrinsic, int_lines = take_matrix(3, "intrinsic")
    problem = intrinsic_problem(intrinsic)
    if problem:
        raise MVSFormatError(path, int_lines[problem[0]], problem[1])
    if pos >= len(rows):
        raise MVSFormatError(path, len(lines) + 1, "expected the depth line 'DEPTH_MIN "
                                                   "DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]', "
                                                   "found the end of the file")
    lineno, text = rows[pos]
    fields = _parse_floats(path, lineno, text, (2, 3, 4),
                           "DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]")
    if pos + 1 < len(rows):
        extra_no, extra = rows[pos + 1]
        raise MVSFormatError(path, extra_no, f"expected nothing after the depth line, got "
                                             f"{extra.strip()!r}")
    if not np.all(np.isfinite(fields)):
        raise MVSFormatError(path, lineno, f"expected finite numbers in the depth line, got "
                                           f"{text.strip()!r}")
    num_depth = None
    if len(fields) >= 3:
        # (0 is accepted without require_sweep: the official test.py writes "0.0 0.0 0.0 0.0".)
        if fields[2] != int(fields[2]) or fields[2] < 0:
            raise MVSFormatError(path, lineno, f"expected DEPTH_NUM (3rd field) to be a "
                                               f"non-negative integer, got {fields[2]}")
        num_depth = int(fields[2])
    problem = sweep_problem(fields) if require_sweep else None
    if problem:
        raise MVSFormatError(path, lineno, problem)
    return Camera(extrinsic=extrinsic, intrinsic=intrinsic, depth_min=fields[0],
                  depth_interval=fields[1], num_depth=num_depth,
                  depth_max=fields[3] if len(fields) == 4 else None)


def _fmt(x: float) -> str:
    """Shortest text that reads back to the same float32 (what the arrays hold)."""
    text = str(np.float32(x))
    return text[:-2] if text.endswith(".0") else text


def write_cam(path: PathLike, camera: Camera) -> None:
    """Write ``camera`` in the MVSNet ``cam.txt`` layout (exact float32 round trip).

    The depth line has 2, 3 or 4 fields depending on which of ``num_depth`` / ``depth_max`` are
    set; ``depth_max`` without ``num_depth`` cannot be written (the fields are positional).
    """
    if camera.depth_max is not None and camera.num_depth is None:
        raise ValueError(f"write_cam({os.fspath(path)}): depth_max needs num_depth (the depth "
                         f"line's fields are positional: min interval num max)")
    lines = ["extrinsic"]
    lines += [" ".join(_fmt(v) for v in row) for row in np.asarray(camera.extrinsic)]
    lines += ["", "intrinsic"]
    lines += [" ".join(_fmt(v) for v in row) for row in np.asarray(camera.intrinsic)]
    depth = [repr(float(camera.depth_min)), repr(float(camera.depth_interval))]
    if camera.num_depth is not None:
        depth.append(str(int(camera.num_depth)))
        if camera.depth_max is not None:
            depth.append(repr(float(camera.depth_max)))
    lines += ["", " ".join(depth), ""]
    with open(path, "w", encoding="ascii") as f:
        f.write("\n".join(lines))


# ----------------------------------------------------------------------------------------------
# pair.txt
# ----------------------------------------------------------------------------------------------

Pair = tuple[int, list[int], list[float]]


def read_pair(path: PathLike) -> list[Pair]:
    """Read a ``pair.txt``: ``[(ref_view, [src_views...], [scores...]), ...]`` in file order.

    Views with an empty source list (``0``) are kept (loaders decide what to do with them); a
    view listed as its own source, twice as a reference, or a negative id is an error.
    """
    path = require_file(path, "pair file")
    lines = file_bytes.read_lines(path)
    rows = [(i + 1, line.strip()) for i, line in enumerate(lines) if line.strip()]
    if not rows:
        raise MVSFormatError(path, 1, "expected the number of views, found an empty file")
    lineno, text = rows[0]
    try:
        num_views = int(text)
    except ValueError:
        raise MVSFormatError(path, lineno, f"expected the number of views (an integer), "
                                           f"got {text!r}") from None
    if len(rows) < 1 + 2 * num_views:
        last = rows[-1][0]
        raise MVSFormatError(path, last + 1, f"expected {num_views} views (2 lines each), the file "
                                             f"ends after {(len(rows) - 1) // 2} complete views")
    pairs: list[Pair] = []
    first_line: dict[int, int] = {}  # reference view -> its line
    for k in range(num_views):
        ref_no, ref_text = rows[1 + 2 * k]
        src_no, src_text = rows[2 + 2 * k]
        try:
            ref = int(ref_text)
        except ValueError:
            raise MVSFormatError(path, ref_no, f"expected the reference view id of entry {k} "
                                               f"(an integer), got {ref_text!r}") from None
        tokens = src_text.split()
        try:
            count = int(tokens[0])
        except ValueError:
            raise MVSFormatError(path, src_no, f"expected 'M src_1 score_1 ... src_M score_M' for "
                                               f"view {ref}, got {src_text[:60]!r}") from None
        if len(tokens) != 1 + 2 * count:
            raise MVSFormatError(path, src_no, f"expected {count} (view, score) pairs for view "
                                               f"{ref} ({1 + 2 * count} fields), got "
                                               f"{len(tokens)} fields")
        try:
            srcs = [int(t) for t in tokens[1::2]]
            scores = [float(t) for t in tokens[2::2]]
        except ValueError:
            raise MVSFormatError(path, src_no, f"expected integer view ids and float scores for "
                                               f"view {ref}, got {src_text[:60]!r}") from None
        if ref in srcs:
            raise MVSFormatError(path, src_no, f"expected the source views of view {ref} to be "
                                               f"other views, got view {ref} itself among them")
        if min([ref] + srcs) < 0:
            raise MVSFormatError(path, ref_no if ref < 0 else src_no, f"expected view ids >= 0 "
                                 f"(files are named by id, {{id:08}}), got {min([ref] + srcs)}")
        if ref in first_line:
            raise MVSFormatError(path, ref_no, f"expected each view once as a reference, got view "
                                               f"{ref} again (first on line {first_line[ref]})")
        first_line[ref] = ref_no
        pairs.append((ref, srcs, scores))
    if len(rows) > 1 + 2 * num_views:
        extra_no, extra = rows[1 + 2 * num_views]
        raise MVSFormatError(path, extra_no, f"expected {num_views} views as the first line says, "
                                             f"found more: {extra[:40]!r}")
    return pairs


def write_pair(path: PathLike, pairs: Sequence[tuple[int, Sequence[int], Sequence[float]]]) -> None:
    """Write a ``pair.txt`` from ``[(ref, srcs, scores), ...]`` (``scores`` may be empty: zeros)."""
    out = [str(len(pairs))]
    for ref, srcs, scores in pairs:
        scores = list(scores) if len(scores) else [0.0] * len(srcs)
        if len(scores) != len(srcs):
            raise ValueError(f"write_pair({os.fspath(path)}): view {ref} has {len(srcs)} sources "
                             f"but {len(scores)} scores")
        out.append(str(int(ref)))
        out.append(" ".join([str(len(srcs))] + [f"{int(s)} {float(v)!r}" for s, v in zip(srcs, scores)]))
    with open(path, "w", encoding="ascii") as f:
        f.write("\n".join(out) + "\n")


# ----------------------------------------------------------------------------------------------
# Images and masks
# ----------------------------------------------------------------------------------------------

# Decode like PIL (which the official loaders use): no EXIF rotation.
_READ_COLOR = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
_READ_ANY = cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION


def _encoded(path: Path, what: str) -> np.ndarray:
    """The bytes of an image file (``uint8 [N]``), checked to be complete
    (:func:`ctmvs_jax.data.file_bytes.truncated_image`: a JPEG must hold its EOI marker, a PNG its
    IEND chunk); a truncated file would otherwise decode partly grey with only a warning."""
    raw = path.read_bytes()
    kind = file_bytes.truncated_image(raw)
    if kind:
        end = {"JPEG": "the EOI marker FF D9", "PNG": "the IEND chunk"}[kind]
        raise MVSFormatError(path, None, f"expected a complete {kind} {what} holding {end}; the "
                                         f"file ({len(raw)} bytes) is truncated")
    return np.frombuffer(raw, np.uint8)


def read_image(path: PathLike) -> np.ndarray:
    """Read an 8-bit image as float32 RGB ``[H, W, 3]`` in [0, 1] (``/255``, no normalisation).

    Raises MVSFormatError naming the file if it is truncated (see :func:`_encoded`) or OpenCV
    cannot decode it.
    """
    path = require_file(path, "image")
    img = cv2.imdecode(_encoded(path, "image"), _READ_COLOR)
    if img is None:
        raise MVSFormatError(path, None, "expected a PNG/JPEG image that OpenCV can decode")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img.astype(np.float32) / np.float32(255.0)  # as the official loaders: /255.


def check_image(path: PathLike, what: str = "image") -> tuple[int, int]:
    """Check that an image file is complete and decodes without error; ``(height, width)``.

    Stricter than :func:`read_image` (meant to check a data set before a long run): besides the
    end marker, the whole stream is decoded with PIL with ``LOAD_TRUNCATED_IMAGES`` off, which
    raises on corrupt data inside the stream (e.g. a bad Huffman code) where OpenCV only prints
    a libjpeg warning. Raises MVSFormatError naming the file.
    """
    path = require_file(path, what)
    data = _encoded(path, what)
    try:
        with Image.open(BytesIO(data.tobytes())) as im:
            im.load()
            width, height = im.size
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise MVSFormatError(path, None, f"expected a PNG/JPEG {what} that decodes without error "
                                         f"({err})") from None
    return height, width


def image_header_size(path: PathLike, what: str = "image") -> tuple[int, int]:
    """``(height, width)`` of a PNG / JPEG image from its header only (no decoding: fast enough
    for every view of a training set); the lighter twin of :func:`check_image`. Raises
    FileNotFoundError / MVSFormatError naming the file."""
    path = require_file(path, what)
    try:
        with Image.open(path) as im:
            width, height = im.size
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise MVSFormatError(path, None, f"expected a PNG/JPEG {what} ({err})") from None
    return height, width


def write_image(path: PathLike, image: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write ``[H, W, 3]`` RGB (float in [0, 1] or uint8) or ``[H, W]`` grey; format by suffix."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = np.clip(np.round(image.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if str(path).lower().endswith(
        (".jpg", ".jpeg")) else []
    if not cv2.imwrite(os.fspath(path), image, params):
        raise OSError(f"write_image: could not write {Path(path).resolve()}")


def read_mask(path: PathLike, threshold: int = MASK_THRESHOLD) -> np.ndarray:
    """Read a mask image as bool ``[H, W]``: ``value > threshold`` (10, as the official loaders).

    A colour image counts a pixel as valid if any colour channel passes the threshold (alpha
    is ignored). A 0/1 mask (no value above 1, as tools other than DTU's ``depth_visual``
    write binary masks) is read as ``value > 0``: the threshold would make it empty.
    """
    path = require_file(path, "mask image")
    img = cv2.imdecode(_encoded(path, "mask image"), _READ_ANY)
    if img is None:
        raise MVSFormatError(path, None, "expected a mask image (8-bit PNG) that OpenCV can decode")
    values = img[..., :3] if img.ndim == 3 else img
    if values.size and values.max() == 1:
        threshold = min(threshold, 0)
    mask = values > threshold
    return mask.any(axis=2) if mask.ndim == 3 else mask


def write_mask(path: PathLike, mask: np.ndarray) -> None:
    """Write a bool ``[H, W]`` mask as an 8-bit grey PNG (0 / 255)."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"write_mask({os.fspath(path)}): expected [H, W], got shape {mask.shape}")
    if not cv2.imwrite(os.fspath(path), mask.astype(np.uint8) * 255):
        raise OSError(f"write_mask: could not write {Path(path).resolve()}")


# ----------------------------------------------------------------------------------------------
# Scan / scene lists
# ----------------------------------------------------------------------------------------------

def read_list(path: PathLike) -> list[str]:
    """Read a scan or scene list: one name per line; blank lines and ``#`` comments ignored."""
    path = require_file(path, "list file")
    names = [line.strip() for line in file_bytes.read_lines(path)]
    names = [name for name in names if name and not name.startswith("#")]
    if not names:
        raise MVSFormatError(path, 1, "expected at least one scan/scene name, found none")
    return names


def write_list(path: PathLike, names: Sequence[str]) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(names) + "\n")


def packaged_list(dataset: str, split: str) -> Path:
    """Path of a list shipped with the package, e.g. ``packaged_list("dtu", "train")``.

    Shipped: ``dtu/{train,val,test}.txt`` (the official MVSNet DTU split: 79 / 18 / 22 scans) and
    ``tnt/{intermediate,advanced}.txt``.
    """
    path = Path(str(resources.files("ctmvs_jax.data") / "lists" / dataset / f"{split}.txt"))
    if not path.is_file():
        available = sorted(str(p.relative_to(path.parents[1])) for p in path.parents[1].glob("*/*.txt"))
        raise FileNotFoundError(f"no packaged list {dataset}/{split}.txt (expected {path}); "
                                f"available: {', '.join(available)}")
    return path


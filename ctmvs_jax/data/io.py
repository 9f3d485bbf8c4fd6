"""The file formats of the MVS data sets, read and written exactly as they ship.

- **PFM** (``.pfm``): ``PF`` (colour) or ``Pf`` (grey) header line, ``"W H"`` line, a scale line
  whose sign gives the byte order (negative = little-endian), then ``H * W * C`` float32 values
  stored bottom row first (the reader flips them so row 0 is the top of the image).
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
  as ``value > 10`` (the official threshold on the 8-bit grey value). A JPEG must hold its
  EOI marker and a PNG its IEND chunk (a truncated file is an error, not a partly grey image;
  data appended after the end, as phones write, is allowed); :func:`check_image` also decodes
  the whole stream strictly with PIL, which catches corrupt data inside it (OpenCV only prints
  libjpeg's warning and returns the image).
- **Scan lists**: one name per line (``#`` comment lines ignored).

All arrays are numpy; matrices and images are float32.
"""

from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import dataclass
from importlib import resources
from io import BytesIO
from pathlib import Path
from typing import Sequence, Union

import cv2
import numpy as np
from PIL import Image

from . import file_bytes
from .camera_values import ROTATION_TOLERANCE, intrinsic_problem, rotation_problem, sweep_problem

PathLike = Union[str, os.PathLike]

# The official DTU mask threshold: depth_visual pixels brighter than this are valid.
MASK_THRESHOLD = 10

__all__ = [
    "MVSFormatError", "Camera", "read_pfm", "write_pfm", "read_cam", "write_cam", "read_pair",
    "write_pair", "read_image", "write_image", "read_mask", "write_mask", "read_list",
    "write_list", "packaged_list", "require_file", "check_image", "pfm_shape", "MASK_THRESHOLD",
    "ROTATION_TOLERANCE",
]


class MVSFormatError(ValueError):
    """A malformed data file. The message names the file, the (1-based) line and what was expected."""

    def __init__(self, path: PathLike, line: int | None, message: str):
        where = f"{os.fspath(path)}:{line}" if line is not None else os.fspath(path)
        super().__init__(f"{where}: {message}")
        self.path = os.fspath(path)
        self.line = line


def require_file(path: PathLike, what: str = "file") -> Path:
    """Return ``path`` as a ``Path`` or raise ``FileNotFoundError`` with its full absolute path."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing {what}: expected {path.resolve()}")
    return path


# ----------------------------------------------------------------------------------------------
# PFM
# ----------------------------------------------------------------------------------------------

def _read_pfm_header(f, path: Path) -> tuple[int, int, int, float]:
    """Parse the three header lines of an open PFM file: ``(width, height, channels, scale)``.

    Checks that the file holds the ``width * height * channels`` float32 values the header
    claims before anything is allocated for them.
    """
    header = f.readline().rstrip(b"\r\n").strip()
    if header == b"PF":
        channels = 3
    elif header == b"Pf":
        channels = 1
    else:
        raise MVSFormatError(path, 1, f"expected PFM header 'PF' or 'Pf', got {header[:20]!r}")
    dims = f.readline().decode("ascii", errors="replace")
    match = re.match(r"^\s*(\d+)\s+(\d+)\s*$", dims)
    if not match:
        raise MVSFormatError(path, 2, f"expected '<width> <height>', got {dims.strip()!r}")
    width, height = int(match.group(1)), int(match.group(2))
    if width == 0 or height == 0:
        raise MVSFormatError(path, 2, f"expected a positive width and height, got {width}x{height}")
    scale_line = f.readline().decode("ascii", errors="replace").strip()
    try:
        scale = float(scale_line)
    except ValueError:
        raise MVSFormatError(path, 3, f"expected a float scale (negative = little-endian), "
                                      f"got {scale_line!r}") from None
    if scale == 0 or not np.isfinite(scale):
        raise MVSFormatError(path, 3, f"expected a finite non-zero scale (its sign gives the byte "
                                      f"order), got {scale_line!r}")
    count = width * height * channels
    available = (os.fstat(f.fileno()).st_size - f.tell()) // 4
    if count > available:
        raise MVSFormatError(path, 4, f"expected {count} float32 values ({width}x{height}x"
                                      f"{channels}, as line 2 says), found {available}")
    return width, height, channels, scale


def pfm_shape(path: PathLike) -> tuple[int, ...]:
    """Check a PFM's header against its size without reading the data: ``(H, W)`` or ``(H, W, 3)``."""
    path = require_file(path, "PFM file")
    with open(path, "rb") as f:
        width, height, channels, _ = _read_pfm_header(f, path)
    return (height, width, 3) if channels == 3 else (height, width)


def read_pfm(path: PathLike, contiguous: bool = True) -> tuple[np.ndarray, float]:
    """Read a PFM file.

    Args:
      contiguous: False may return a top-row-first *view* of the stored rows (no copy; only for
        native byte order) for callers that slice it down anyway.

    Returns:
      ``(data, scale)``: ``data`` float32 ``[H, W]`` (``Pf``) or ``[H, W, 3]`` (``PF``), top row
      first, in native byte order; ``scale`` the absolute value of the header scale.
    Raises:
      MVSFormatError naming the file and line for a bad header, or one that claims more values
      than the file holds (checked before allocating).
    """
    path = require_file(path, "PFM file")
    with open(path, "rb") as f:
        width, height, channels, scale = _read_pfm_header(f, path)
        endian = "<" if scale < 0 else ">"
        data = np.fromfile(f, dtype=endian + "f4", count=width * height * channels)
    data = data.reshape((height, width, channels) if channels == 3 else (height, width))[::-1]
    if not contiguous and data.dtype.isnative:
        return data, abs(scale)
    # One copy: to native byte order (if needed) and top-row-first contiguous memory.
    return np.ascontiguousarray(data, dtype=np.float32), abs(scale)


def write_pfm(path: PathLike, array: np.ndarray, scale: float = 1.0,
              little_endian: bool = True) -> None:
    """Write ``array`` (``[H, W]``, ``[H, W, 1]`` or ``[H, W, 3]``, cast to float32) as PFM.

    The rows are stored bottom first, as the format requires; ``little_endian`` picks the byte
    order (the scale's sign records it: negative = little-endian, what the official code writes).
    """
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[..., 0]
    if array.ndim == 2:
        header = b"Pf\n"
    elif array.ndim == 3 and array.shape[2] == 3:
        header = b"PF\n"
    else:
        raise ValueError(f"write_pfm({os.fspath(path)}): expected [H, W], [H, W, 1] or [H, W, 3], "
                         f"got shape {array.shape}")
    if scale <= 0:
        raise ValueError(f"write_pfm({os.fspath(path)}): expected a positive scale, got {scale}")
    data = np.flipud(array).astype(("<" if little_endian else ">") + "f4")
    signed = -scale if little_endian else scale
    with open(path, "wb") as f:
        f.write(header)
        f.write(f"{array.shape[1]} {array.shape[0]}\n".encode("ascii"))
        f.write(f"{signed:f}\n".encode("ascii"))
        f.write(np.ascontiguousarray(data).tobytes())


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
    data = np.fromfile(path, dtype=np.uint8)
    kind = file_bytes.truncated_image(data.tobytes())
    if kind:
        end = {"JPEG": "the EOI marker FF D9", "PNG": "the IEND chunk"}[kind]
        raise MVSFormatError(path, None, f"expected a complete {kind} {what} holding {end}; the "
                                         f"file ({len(data)} bytes) is truncated")
    return data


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

    A colour image counts a pixel as valid if any channel passes the threshold.
    """
    path = require_file(path, "mask image")
    img = cv2.imdecode(_encoded(path, "mask image"), _READ_ANY)
    if img is None:
        raise MVSFormatError(path, None, "expected a mask image (8-bit PNG) that OpenCV can decode")
    mask = img > threshold
    if mask.ndim == 3:
        mask = mask[..., :3].any(axis=2)
    return mask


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


"""PFM (portable float map) files: read and written exactly as the data sets ship them.

Layout: a header of three whitespace-separated fields after the magic, then the raster::

    PF | Pf            colour (3 channels) or grey (1 channel)
    <width> <height>
    <scale>            its sign gives the byte order: negative = little-endian
    H * W * C float32 values, bottom row first (the reader flips them: row 0 is the top)

Writers put each field on its own line (``Pf\\n640 512\\n-1.000000\\n``, also what the official
code and OpenCV write); the reader takes any whitespace between the fields, as OpenCV's and
Netpbm's readers do, so width and height on two lines, or dims and scale on one, read too, with
CRLF line ends. The raster starts after the one whitespace byte that ends the scale or at the
next line (whichever fits the file's size), and must be exactly ``W * H * C`` float32 values: a
short file (truncated) or a longer one (e.g. an extra blank line after the scale, which would
shift every value by a byte) is an :class:`~ctmvs_jax.data.errors.MVSFormatError` naming the
file, the line and the expectation.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .errors import MVSFormatError, PathLike, require_file

__all__ = ["read_pfm", "write_pfm", "pfm_shape"]

# The header is a few dozen bytes; this much always holds it (and the start of the raster).
_HEADER_BYTES = 256
_FIELD = re.compile(rb"\s*(\S+)")


class _Header(NamedTuple):
    width: int
    height: int
    channels: int
    scale: float
    offset: int  # first byte of the raster


def _fields(head: bytes) -> list[tuple[bytes, int, int]]:
    """The first four whitespace-separated fields of ``head``: ``(text, line, end)`` each."""
    out, pos = [], 0
    for _ in range(4):
        match = _FIELD.match(head, pos)
        if not match:
            break
        out.append((match.group(1), head.count(b"\n", 0, match.start(1)) + 1, match.end(1)))
        pos = match.end(1)
    return out


def _line_text(head: bytes, line: int) -> str:
    """Line ``line`` (1-based) of the header bytes, decoded for a message."""
    lines = head.split(b"\n")
    text = lines[line - 1] if line <= len(lines) else b""
    return text.strip().decode("ascii", errors="replace")[:40]


def _parse_header(head: bytes, size: int, path: Path, channels: int | None) -> _Header:
    """Parse the header from the file's first bytes ``head`` and check it against ``size``."""
    fields = _fields(head)
    magic = fields[0][0] if fields else b""
    if magic not in (b"PF", b"Pf"):
        raise MVSFormatError(path, 1, f"expected PFM header 'PF' or 'Pf', got {magic[:20]!r}")
    found_channels = 3 if magic == b"PF" else 1
    if channels is not None and found_channels != channels:
        want = "PF" if channels == 3 else "Pf"
        raise MVSFormatError(path, 1, f"expected a {channels}-channel PFM ({want}), got a "
                                      f"{found_channels}-channel one ({magic.decode()}); a depth "
                                      f"map is grey ('Pf')")
    if len(fields) < 3 or not all(re.fullmatch(rb"\d+", f[0]) for f in fields[1:3]):
        line = fields[1][1] if len(fields) > 1 else 2
        raise MVSFormatError(path, line, f"expected '<width> <height>', got "
                                         f"{_line_text(head, line)!r}")
    width, height = int(fields[1][0]), int(fields[2][0])
    if width == 0 or height == 0:
        raise MVSFormatError(path, fields[1][1], f"expected a positive width and height, got "
                                                 f"{width}x{height}")
    if len(fields) < 4:
        raise MVSFormatError(path, fields[2][1] + 1, "expected a float scale (negative = "
                                                     "little-endian), found the end of the file")
    text, line, end = fields[3]
    try:
        scale = float(text)
    except ValueError:
        raise MVSFormatError(path, line, f"expected a float scale (negative = little-endian), "
                                         f"got {_line_text(head, line)!r}") from None
    if scale == 0 or not np.isfinite(scale):
        raise MVSFormatError(path, line, f"expected a finite non-zero scale (its sign gives the "
                                         f"byte order), got {text.decode('ascii', 'replace')!r}")
    count = width * height * found_channels
    # The raster follows the one whitespace byte after the scale (OpenCV, Netpbm) or the end of
    # the scale's line (the official reader; CRLF, trailing blanks): whichever fits the size.
    offsets = [end + 1]
    newline = head.find(b"\n", end)
    if newline >= 0 and not head[end:newline].strip():
        offsets.append(newline + 1)
    offset = next((o for o in offsets if size - o == count * 4), offsets[-1])
    rest = size - offset
    if rest != count * 4:
        found = (f"found {max(rest, 0) // 4}" if rest < count * 4 else
                 f"found {rest} bytes, {rest - count * 4} more than {count * 4} (a blank line "
                 f"after the scale, or trailing data?)")
        raise MVSFormatError(path, line + 1, f"expected {count} float32 values ({width}x{height}x"
                                             f"{found_channels}, as line {fields[1][1]} says), "
                                             f"{found}")
    return _Header(width, height, found_channels, scale, offset)


def _read_header(path: Path, channels: int | None) -> _Header:
    with open(path, "rb") as f:
        head = f.read(_HEADER_BYTES)
    return _parse_header(head, os.path.getsize(path), path, channels)


def pfm_shape(path: PathLike, channels: int | None = None) -> tuple[int, ...]:
    """Check a PFM's header against its size without reading the data: ``(H, W)`` or ``(H, W, 3)``.

    ``channels`` (1 or 3) also requires that many channels (e.g. 1 for a depth map).
    """
    path = require_file(path, "PFM file")
    header = _read_header(path, channels)
    shape = (header.height, header.width)
    return shape + (3,) if header.channels == 3 else shape


def read_pfm(path: PathLike, contiguous: bool = True,
             channels: int | None = None) -> tuple[np.ndarray, float]:
    """Read a PFM file.

    Args:
      contiguous: False may return a top-row-first *view* of the stored rows (no copy; only for
        native byte order) for callers that slice it down anyway.
      channels: 1 or 3 requires that many channels (``Pf`` / ``PF``); None accepts both.

    Returns:
      ``(data, scale)``: ``data`` float32 ``[H, W]`` (``Pf``) or ``[H, W, 3]`` (``PF``), top row
      first, in native byte order; ``scale`` the absolute value of the header scale.
    Raises:
      MVSFormatError naming the file and line for a bad header, a channel count other than
      ``channels``, or a raster of another size than the header claims (checked before
      allocating).
    """
    path = require_file(path, "PFM file")
    header = _read_header(path, channels)
    endian = "<" if header.scale < 0 else ">"
    with open(path, "rb") as f:
        f.seek(header.offset)
        data = np.fromfile(f, dtype=endian + "f4",
                           count=header.width * header.height * header.channels)
    shape = (header.height, header.width) + ((3,) if header.channels == 3 else ())
    data = data.reshape(shape)[::-1]
    if not contiguous and data.dtype.isnative:
        return data, abs(header.scale)
    # One copy: to native byte order (if needed) and top-row-first contiguous memory.
    return np.ascontiguousarray(data, dtype=np.float32), abs(header.scale)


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

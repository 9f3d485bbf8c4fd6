"""Byte-level helpers of :mod:`ctmvs_jax.data.io` (pure functions, no file-format errors of their
own): the text of a data file whatever its byte-order mark, and where a JPEG or PNG stream ends.

- :func:`decode_text`: ``cam.txt`` / ``pair.txt`` / list files as other tools write them: UTF-8
  with or without a byte-order mark (Windows Notepad), or UTF-16 with its mark (Windows
  PowerShell 5's ``>`` and ``Out-File``). Any other bytes decode as UTF-8 with replacement
  characters, so a binary file still yields a message about its content.
- :func:`read_lines`: a text data file's lines so decoded, without their line ends (``\\n``,
  ``\\r\\n`` or ``\\r``).
- :func:`jpeg_end` / :func:`png_end`: the offset just past the end of the *first* image of a
  stream (the JPEG EOI marker, the PNG IEND chunk), found by walking the stream's segments /
  chunks, or None when the bytes stop before it (a truncated file). Bytes after the end are
  legal and ignored by every decoder: phones append data there (Google's motion photos an MP4
  video, Samsung its ``SEFT`` trailer), so "the file's last bytes are the end marker" is not the
  test of a complete file. The walk skips whole segments, so an EXIF thumbnail's own EOI inside
  an APP1 segment is not mistaken for the image's. :func:`truncated_image` applies them.
"""

from __future__ import annotations

import codecs
import os
import struct
from io import StringIO

__all__ = ["decode_text", "read_lines", "jpeg_end", "png_end", "truncated_image", "JPEG_SOI",
           "PNG_SIGNATURE"]

JPEG_SOI = b"\xff\xd8"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_EOI = b"\xff\xd9"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # the last chunk: length 0, type, CRC
_UTF16_BOMS = (codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)
# JPEG markers without a length field: TEM, RST0-7 (SOI / EOI are handled on their own).
_STANDALONE = frozenset([0x01, *range(0xD0, 0xD8)])


def decode_text(data: bytes) -> str:
    """The text of a data file's ``data``: UTF-16 where it starts with a UTF-16 byte-order mark,
    else UTF-8 without its optional byte-order mark (undecodable bytes replaced)."""
    if data.startswith(_UTF16_BOMS):
        return data.decode("utf-16", errors="replace")
    return data.decode("utf-8-sig", errors="replace")


def read_lines(path: str | os.PathLike) -> list[str]:
    """The lines of the text file at ``path`` (:func:`decode_text`), line ends removed."""
    with open(path, "rb") as f:
        text = decode_text(f.read())
    return [line.rstrip("\n") for line in StringIO(text, newline=None)]


def _next_marker(data: bytes, pos: int) -> int | None:
    """Offset of the next marker after entropy-coded data starting at ``pos`` (an ``FF`` not
    followed by a stuffed ``00`` or a restart marker), or None at the end of the data."""
    while True:
        pos = data.find(b"\xff", pos)
        if pos < 0 or pos + 1 >= len(data):
            return None
        following = data[pos + 1]
        if following == 0x00 or 0xD0 <= following <= 0xD7 or following == 0xFF:
            pos += 1 if following == 0xFF else 2
            continue
        return pos


def jpeg_end(data: bytes) -> int | None:
    """Offset just past the EOI marker of the first image in the JPEG stream ``data`` (which
    starts with SOI), or None if the data ends before it or its segments cannot be walked."""
    pos = len(JPEG_SOI)
    while pos + 1 < len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
        elif marker == 0xD9:  # EOI
            return pos + 2
        elif marker in _STANDALONE:
            pos += 2
        else:
            if pos + 4 > len(data):
                return None
            pos += 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
            if marker == 0xDA:  # SOS: entropy-coded data follows its header
                found = _next_marker(data, pos)
                if found is None:
                    return None
                pos = found
    return None


def png_end(data: bytes) -> int | None:
    """Offset just past the IEND chunk of the PNG stream ``data`` (which starts with the
    signature), or None if the data ends before it."""
    pos = len(PNG_SIGNATURE)
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        pos += 12 + length  # length, type, data, CRC
        if kind == b"IEND":
            return pos if pos <= len(data) else None
    return None


def truncated_image(data: bytes) -> str | None:
    """``"JPEG"`` / ``"PNG"`` when ``data`` is such a stream that stops before its end (neither
    :func:`jpeg_end` / :func:`png_end` find it nor is the end marker the file's last bytes,
    trailing NULs allowed after a JPEG), else None (complete, or another format)."""
    if data.startswith(JPEG_SOI):
        complete = jpeg_end(data) is not None or data.rstrip(b"\0").endswith(_JPEG_EOI)
        return None if complete else "JPEG"
    if data.startswith(PNG_SIGNATURE):
        return None if png_end(data) is not None or data.endswith(_PNG_IEND) else "PNG"
    return None

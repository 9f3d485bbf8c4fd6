"""Byte-level helpers: BOM-aware text decoding and where a JPEG / PNG stream ends."""

from io import BytesIO

import numpy as np
import pytest
from PIL import Image

from ctmvs_jax.data import file_bytes


def _encoded(fmt, **kwargs):
    rng = np.random.default_rng(3)
    buf = BytesIO()
    Image.fromarray(rng.integers(0, 256, (40, 56, 3), dtype=np.uint8)).save(buf, fmt, **kwargs)
    return buf.getvalue()


def test_decode_text_drops_byte_order_marks():
    assert file_bytes.decode_text("\ufeffextrinsic\n".encode("utf-8")) == "extrinsic\n"
    assert file_bytes.decode_text("extrinsic\n".encode("utf-16")) == "extrinsic\n"
    assert file_bytes.decode_text(b"plain\n") == "plain\n"
    assert file_bytes.decode_text(b"\xff\xfe") == ""  # an empty UTF-16 file


def test_read_lines_splits_every_line_end(tmp_path):
    (tmp_path / "t.txt").write_bytes(b"\xef\xbb\xbfa\r\nb\rc\n\nd")
    assert file_bytes.read_lines(tmp_path / "t.txt") == ["a", "b", "c", "", "d"]


@pytest.mark.parametrize("kwargs", [{}, {"progressive": True}])
def test_jpeg_end_is_found_past_thumbnails_and_before_trailers(kwargs):
    data = _encoded("JPEG", **kwargs)
    assert file_bytes.jpeg_end(data) == len(data)
    assert file_bytes.jpeg_end(data + b"\xff\xd8trailer") == len(data)
    # an APP1 segment holding a thumbnail (with its own EOI) right after SOI
    thumb = b"Exif\0\0" + _encoded("JPEG")
    app1 = b"\xff\xe1" + (len(thumb) + 2).to_bytes(2, "big") + thumb
    with_thumb = data[:2] + app1 + data[2:]
    assert file_bytes.jpeg_end(with_thumb) == len(with_thumb)
    cut = with_thumb[:len(app1) + len(data) // 2]  # cut after the thumbnail's EOI
    assert file_bytes.jpeg_end(cut) is None and file_bytes.truncated_image(cut) == "JPEG"


def test_png_end_and_truncated_image():
    data = _encoded("PNG")
    assert file_bytes.png_end(data + b"extra") == len(data)
    assert file_bytes.truncated_image(data + b"extra") is None
    assert file_bytes.truncated_image(data[:-5]) == "PNG"
    assert file_bytes.truncated_image(b"GIF89a...") is None  # not ours to judge

"""File formats: PFM, cam.txt, pair.txt, images, masks, lists -- round trips, the on-disk details
(flip, byte order, positional depth fields) and the error messages of malformed files."""

import struct

import cv2
import numpy as np
import pytest

from ctmvs_jax.data import io
from ctmvs_jax.data.io import Camera, MVSFormatError

# A cam file as DTU's MVSNet preprocessing ships them (trailing spaces included).
DTU_CAM = """extrinsic
0.970263 0.00747983 0.241939 -191.02 
-0.0147429 0.999493 0.0282234 3.28832 
-0.241605 -0.030951 0.969881 22.5401 
0.0 0.0 0.0 1.0 

intrinsic
361.54125 0.0 82.900625 
0.0 360.3975 66.383875 
0.0 0.0 1.0 

425.0 2.5
"""


def random_rotation(rng):
    """A random proper rotation ``[3, 3]`` (QR of a Gaussian matrix, signs fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def official_read_cam(text):
    """The official loaders' positional parse (lines 1-4, 7-9, 11)."""
    lines = [line.rstrip() for line in text.splitlines()]
    ext = np.array(" ".join(lines[1:5]).split(), np.float32).reshape(4, 4)
    intr = np.array(" ".join(lines[7:10]).split(), np.float32).reshape(3, 3)
    return ext, intr, float(lines[11].split()[0]), float(lines[11].split()[1])


# ---------------------------------------------------------------------------------------------- PFM

@pytest.mark.parametrize("little", [True, False])
@pytest.mark.parametrize("shape", [(5, 7), (4, 6, 3)])
def test_pfm_round_trip_both_byte_orders(tmp_path, little, shape):
    rng = np.random.default_rng(0)
    data = rng.normal(size=shape).astype(np.float32) * 100
    path = tmp_path / "x.pfm"
    io.write_pfm(path, data, scale=2.5, little_endian=little)
    back, scale = io.read_pfm(path)
    assert scale == 2.5
    assert back.dtype == np.float32 and back.dtype.isnative
    np.testing.assert_array_equal(back, data)
    raw = path.read_bytes()
    assert raw.startswith(b"PF\n" if len(shape) == 3 else b"Pf\n")
    header = raw.split(b"\n", 3)
    assert header[1] == f"{shape[1]} {shape[0]}".encode()
    assert float(header[2]) == (-2.5 if little else 2.5)
    view, _ = io.read_pfm(path, contiguous=False)  # no copy where the byte order allows
    np.testing.assert_array_equal(view, data)
    assert view.dtype.isnative


def test_pfm_rows_are_stored_bottom_first(tmp_path):
    data = np.arange(6, dtype=np.float32).reshape(2, 3)  # row 0 = [0, 1, 2]
    path = tmp_path / "x.pfm"
    io.write_pfm(path, data)
    payload = path.read_bytes().split(b"\n", 3)[3]
    first_stored_row = struct.unpack("<3f", payload[:12])
    assert first_stored_row == (3.0, 4.0, 5.0)  # the image's bottom row


def test_pfm_reads_a_hand_written_big_endian_file(tmp_path):
    path = tmp_path / "be.pfm"
    values = [1.0, 2.0, 3.0, 4.0]  # stored bottom row first: bottom = [1, 2], top = [3, 4]
    path.write_bytes(b"Pf\n2 2\n1.000000\n" + struct.pack(">4f", *values))
    data, scale = io.read_pfm(path)
    np.testing.assert_array_equal(data, [[3.0, 4.0], [1.0, 2.0]])
    assert scale == 1.0


def test_pfm_accepts_hxwx1_and_rejects_other_shapes(tmp_path):
    io.write_pfm(tmp_path / "a.pfm", np.ones((3, 4, 1), np.float32))
    assert io.read_pfm(tmp_path / "a.pfm")[0].shape == (3, 4)
    with pytest.raises(ValueError, match=r"\[H, W\], \[H, W, 1\] or \[H, W, 3\]"):
        io.write_pfm(tmp_path / "b.pfm", np.ones((3, 4, 2), np.float32))


@pytest.mark.parametrize("content, line, message", [
    (b"P6\n2 2\n-1\n", 1, "expected PFM header 'PF' or 'Pf'"),
    (b"Pf\n2 x\n-1\n", 2, "expected '<width> <height>'"),
    (b"Pf\n2 2\nabc\n", 3, "expected a float scale"),
    (b"Pf\n2 2\n-1\n" + b"\0" * 12, 4, "expected 4 float32 values"),
    (b"Pf\n0 2\n-1\n", 2, "expected a positive width and height"),
    (b"Pf\n2 2\nnan\n" + b"\0" * 16, 3, "expected a finite non-zero scale"),
    # a header claiming 35 PiB: refused from the file size, before anything is allocated
    (b"PF\n99999999 99999999\n-1\n" + b"\0" * 12, 4,
     r"expected 29999999400000003 float32 values \(99999999x99999999x3, as line 2 says\), found 3"),
])
def test_pfm_malformed_names_file_and_line(tmp_path, content, line, message):
    path = tmp_path / "bad.pfm"
    path.write_bytes(content)
    with pytest.raises(MVSFormatError, match=message) as err:
        io.read_pfm(path)
    assert f"{path}:{line}:" in str(err.value)
    assert err.value.line == line


@pytest.mark.parametrize("header", [
    b"Pf\r\n4 3\r\n-1.0\r\n",   # CRLF
    b"Pf\n 4  3 \n -1 \n",       # blanks around the fields
    b"Pf\n4\n3\n-1.0\n",         # width and height on two lines (OpenCV reads it)
    b"Pf\n4 3 -1.0\n",           # dims and scale on one line
    b"Pf 4 3 -1.0\n",             # the whole header on one line
])
def test_pfm_header_whitespace_variants_read_the_same_values(tmp_path, header):
    data = np.arange(12, dtype=np.float32).reshape(3, 4)
    path = tmp_path / "v.pfm"
    path.write_bytes(header + np.flipud(data).astype("<f4").tobytes())
    np.testing.assert_array_equal(io.read_pfm(path)[0], data)
    assert io.pfm_shape(path) == (3, 4)


@pytest.mark.parametrize("extra, where", [(b"\n", "header"), (b"\0\0\0\0", "data")])
def test_pfm_with_more_bytes_than_the_header_claims_is_an_error(tmp_path, extra, where):
    # an extra blank line after the scale would shift every value by a byte: refused, as is
    # trailing data (the official reader's reshape fails on it too)
    raster = np.flipud(np.arange(12, dtype=np.float32).reshape(3, 4)).astype("<f4").tobytes()
    path = tmp_path / "long.pfm"
    path.write_bytes(b"Pf\n4 3\n-1.0\n" + (extra + raster if where == "header" else raster + extra))
    with pytest.raises(MVSFormatError, match=rf"long.pfm:4: expected 12 float32 values .*found "
                                             rf"{48 + len(extra)} bytes, {len(extra)} more"):
        io.read_pfm(path)


def test_pfm_channels_requirement_names_the_file(tmp_path):
    io.write_pfm(tmp_path / "rgb.pfm", np.zeros((2, 3, 3), np.float32))
    with pytest.raises(MVSFormatError, match=r"rgb.pfm:1: expected a 1-channel PFM \(Pf\), got a "
                                             r"3-channel one"):
        io.read_pfm(tmp_path / "rgb.pfm", channels=1)
    with pytest.raises(MVSFormatError, match="expected a 1-channel PFM"):
        io.pfm_shape(tmp_path / "rgb.pfm", channels=1)
    assert io.read_pfm(tmp_path / "rgb.pfm", channels=3)[0].shape == (2, 3, 3)


def test_pfm_shape_reads_only_the_header(tmp_path):
    io.write_pfm(tmp_path / "a.pfm", np.zeros((3, 5), np.float32))
    io.write_pfm(tmp_path / "c.pfm", np.zeros((2, 4, 3), np.float32))
    assert io.pfm_shape(tmp_path / "a.pfm") == (3, 5)
    assert io.pfm_shape(tmp_path / "c.pfm") == (2, 4, 3)
    data = (tmp_path / "a.pfm").read_bytes()
    (tmp_path / "cut.pfm").write_bytes(data[:-1])
    with pytest.raises(MVSFormatError, match="cut.pfm:4: expected 15 float32 values"):
        io.pfm_shape(tmp_path / "cut.pfm")


def test_missing_file_names_the_full_path(tmp_path):
    with pytest.raises(FileNotFoundError) as err:
        io.read_pfm(tmp_path / "nope" / "depth.pfm")
    assert str((tmp_path / "nope" / "depth.pfm").resolve()) in str(err.value)


# ---------------------------------------------------------------------------------------------- cams

def test_read_cam_matches_the_official_positional_parse(tmp_path):
    path = tmp_path / "00000000_cam.txt"
    path.write_text(DTU_CAM)
    cam = io.read_cam(path)
    ext, intr, dmin, dint = official_read_cam(DTU_CAM)
    np.testing.assert_array_equal(cam.extrinsic, ext)
    np.testing.assert_array_equal(cam.intrinsic, intr)
    assert (cam.depth_min, cam.depth_interval, cam.num_depth, cam.depth_max) == (dmin, dint, None, None)
    assert cam.extrinsic.dtype == np.float32 and cam.intrinsic.dtype == np.float32


@pytest.mark.parametrize("encoding", ["utf-8-sig", "utf-16", "utf-16-be"])
def test_text_files_with_a_byte_order_mark_read_as_without(tmp_path, encoding):
    """Windows tools write a BOM (Notepad: UTF-8; PowerShell 5's ``>``: UTF-16)."""
    bom = {"utf-16-be": b"\xfe\xff"}.get(encoding, b"")
    for name, text in (("c.txt", DTU_CAM), ("pair.txt", "2\n0\n1 1 3.0\n1\n1 0 3.0\n"),
                       ("list.txt", "scan1\nscan2\n")):
        (tmp_path / name).write_bytes(bom + text.replace("\n", "\r\n").encode(encoding))
    assert io.read_cam(tmp_path / "c.txt").depth_fields == (425.0, 2.5)
    assert io.read_pair(tmp_path / "pair.txt") == [(0, [1], [3.0]), (1, [0], [3.0])]
    assert io.read_list(tmp_path / "list.txt") == ["scan1", "scan2"]


def test_read_cam_tolerates_crlf_and_missing_blank_lines(tmp_path):
    path = tmp_path / "c.txt"
    path.write_text(DTU_CAM.replace("\n\n", "\n").replace("\n", "\r\n"))
    cam = io.read_cam(path)
    assert cam.intrinsic[0, 0] == np.float32(361.54125) and cam.depth_interval == 2.5


@pytest.mark.parametrize("fields", [(425.0, 2.5), (425.0, 2.5, 192), (0.5, 0.01, 128, 1.77)])
def test_cam_round_trip_with_2_3_4_depth_fields(tmp_path, fields):
    rng = np.random.default_rng(1)
    ext = np.eye(4, dtype=np.float32)
    ext[:3, :3] = random_rotation(rng)
    ext[:3, 3] = rng.normal(size=3) * 50
    intr = np.array([[2892.33, 0, 823.205], [0, 2883.18, 619.071], [0, 0, 1]], np.float32)
    cam = Camera(ext, intr, fields[0], fields[1], *(fields[2:3] or [None]), *(fields[3:4] or [None]))
    path = tmp_path / "cam.txt"
    io.write_cam(path, cam)
    back = io.read_cam(path)
    np.testing.assert_array_equal(back.extrinsic, cam.extrinsic)
    np.testing.assert_array_equal(back.intrinsic, cam.intrinsic)
    assert back.depth_fields == tuple(float(f) for f in fields)
    assert len(path.read_text().strip().splitlines()[-1].split()) == len(fields)
    # The official positional parse reads our file identically.
    ext_o, intr_o, dmin_o, dint_o = official_read_cam(path.read_text())
    np.testing.assert_array_equal(ext_o, cam.extrinsic)
    np.testing.assert_array_equal(intr_o, cam.intrinsic)
    assert (dmin_o, dint_o) == fields[:2]


def test_read_cam_num_depth_written_as_float(tmp_path):
    path = tmp_path / "c.txt"
    path.write_text(DTU_CAM.replace("425.0 2.5", "425.0 2.5 192.000000 905.0"))
    cam = io.read_cam(path)
    assert cam.num_depth == 192 and isinstance(cam.num_depth, int) and cam.depth_max == 905.0


def test_read_cam_accepts_the_zero_depth_line_of_official_outputs_only_without_a_sweep(tmp_path):
    path = tmp_path / "c.txt"
    path.write_text(DTU_CAM.replace("425.0 2.5", "0.0 0.0 0.0 0.0"))
    assert io.read_cam(path, require_sweep=False).depth_fields == (0.0, 0.0, 0.0, 0.0)
    with pytest.raises(MVSFormatError, match=r"c.txt:12: expected DEPTH_INTERVAL \(2nd field\) > 0"):
        io.read_cam(path)  # an input cam must describe a sweep


def test_write_cam_refuses_depth_max_without_num_depth(tmp_path):
    cam = Camera(np.eye(4), np.eye(3), 1.0, 0.1, None, 2.0)
    with pytest.raises(ValueError, match="depth_max needs num_depth"):
        io.write_cam(tmp_path / "c.txt", cam)


@pytest.mark.parametrize("edit, line, message", [
    (lambda t: t.replace("extrinsic", "extrinsics"), 1, "expected the 'extrinsic' header"),
    (lambda t: t.replace("3.28832 ", ""), 3, "expected 4 numbers \\(row 1 of the 4x4 extrinsic\\)"),
    (lambda t: t.replace("0.0 0.0 0.0 1.0", "0.0 0.0 1.0 1.0"), 5, "last row to be '0 0 0 1'"),
    (lambda t: t.replace("intrinsic", "K"), 7, "expected the 'intrinsic' header"),
    (lambda t: t.replace("360.3975", "abc"), 9, "expected numbers \\(row 1 of the 3x3 intrinsic\\)"),
    (lambda t: t.replace("425.0 2.5", "425.0"), 12, "expected 2 or 3 or 4 numbers"),
    (lambda t: t.replace("425.0 2.5", "425 2.5 192 905 7"), 12, "expected 2 or 3 or 4 numbers"),
    (lambda t: t.replace("425.0 2.5", "425 2.5 19.5"), 12, "DEPTH_NUM \\(3rd field\\) to be a non-negative"),
    (lambda t: t.replace("\n425.0 2.5\n", ""), 11, "expected the depth line"),
    (lambda t: t + "extra\n", 13, "expected nothing after the depth line"),
])
def test_read_cam_malformed_names_file_line_and_expectation(tmp_path, edit, line, message):
    path = tmp_path / "bad_cam.txt"
    path.write_text(edit(DTU_CAM))
    with pytest.raises(MVSFormatError, match=message) as err:
        io.read_cam(path)
    assert str(err.value).startswith(f"{path}:{line}:")


@pytest.mark.parametrize("edit, line, message", [
    # the depth line (line 12)
    (lambda t: t.replace("425.0 2.5", "425.0 -2.5"), 12, r"expected DEPTH_INTERVAL \(2nd field\) > 0, got -2.5"),
    (lambda t: t.replace("425.0 2.5", "425.0 0"), 12, r"expected DEPTH_INTERVAL \(2nd field\) > 0, got 0"),
    (lambda t: t.replace("425.0 2.5", "nan 2.5"), 12, "expected finite numbers in the depth line"),
    (lambda t: t.replace("425.0 2.5", "425.0 inf"), 12, "expected finite numbers in the depth line"),
    (lambda t: t.replace("425.0 2.5", "425.0 2.5 192 400"), 12,
     r"expected DEPTH_MAX \(4th field\) > DEPTH_MIN \(1st field\), got 400 <= 425"),
    (lambda t: t.replace("425.0 2.5", "425.0 2.5 0 900"), 12, r"expected DEPTH_NUM \(3rd field\) >= 1"),
    # the extrinsic (lines 2-5)
    (lambda t: t.replace("-191.02", "nan"), 2, "expected finite numbers in row 0 of the extrinsic"),
    (lambda t: t.replace("0.999493", "nan"), 3, "expected finite numbers in row 1 of the extrinsic"),
    (lambda t: t.replace("0.970263", "1.970263"), 2,
     r"expected an orthonormal rotation R, max\|R\^T R - I\| <= 0.001, got .* lines 2-4"),
    (lambda t: t.replace("0.969881", "0.959881"), 2, "expected an orthonormal rotation"),  # 1e-2 off
    (lambda t: t.replace("-0.241605 -0.030951 0.969881", "0.241605 0.030951 -0.969881"), 2,
     r"expected a rotation R with det \+1, got a reflection"),
    # the intrinsic (lines 8-10)
    (lambda t: t.replace("361.54125 0.0 82.900625", "0 0 0").replace("0.0 360.3975 66.383875", "0 0 0")
     .replace("\n0.0 0.0 1.0 \n", "\n0 0 0 \n"), 8, r"expected a positive focal length fx = K\[0, 0\], got 0"),
    (lambda t: t.replace("360.3975", "-360.3975"), 9, r"expected a positive focal length fy = K\[1, 1\]"),
    (lambda t: t.replace("\n0.0 0.0 1.0 \n", "\n0.0 0.0 0.0 \n"), 8, "expected an invertible intrinsic K"),
    (lambda t: t.replace("82.900625", "inf"), 8, "expected finite numbers in row 0 of the intrinsic"),
])
def test_read_cam_bad_values_name_file_line_and_expectation(tmp_path, edit, line, message):
    path = tmp_path / "bad_cam.txt"
    text = edit(DTU_CAM)
    assert text != DTU_CAM
    path.write_text(text)
    with pytest.raises(MVSFormatError, match=message) as err:
        io.read_cam(path)
    assert str(err.value).startswith(f"{path}:{line}:")
    assert err.value.line == line


def test_read_cam_accepts_the_rounding_of_shipped_files(tmp_path):
    """6 significant digits leave |R^T R - I| ~ 1e-6, well inside the 1e-3 tolerance."""
    path = tmp_path / "c.txt"
    path.write_text(DTU_CAM.replace("0.969881", "0.969981"))  # 1e-4 off: still a rotation
    rot = io.read_cam(path).extrinsic[:3, :3].astype(np.float64)
    assert 1e-5 < np.abs(rot.T @ rot - np.eye(3)).max() < io.ROTATION_TOLERANCE


# ---------------------------------------------------------------------------------------------- pair

def test_pair_round_trip_and_official_parse(tmp_path):
    pairs = [(0, [10, 1, 9], [2346.41, 2036.53, 1243.89]), (1, [0, 2], [2036.53, 1.5]), (2, [], [])]
    path = tmp_path / "pair.txt"
    io.write_pair(path, pairs)
    back = io.read_pair(path)
    assert [(r, s) for r, s, _ in back] == [(r, s) for r, s, _ in pairs]
    for (_, _, a), (_, _, b) in zip(back, pairs):
        assert a == b
    lines = path.read_text().splitlines()
    assert lines[0] == "3" and lines[1] == "0"
    assert [int(x) for x in lines[2].split()[1::2]] == [10, 1, 9]  # the official src parse
    assert lines[6] == "0"


@pytest.mark.parametrize("text, line, message", [
    ("x\n", 1, "expected the number of views"),
    ("2\n0\n1 1 3.0\n", 4, "expected 2 views"),
    ("1\n0\n2 1 3.0\n", 3, "expected 2 \\(view, score\\) pairs for view 0"),
    ("1\nzero\n1 1 3.0\n", 2, "expected the reference view id"),
    ("1\n0\n1 a 3.0\n", 3, "expected integer view ids"),
    ("1\n0\n1 1 3.0\n5\n", 4, "found more"),
    ("2\n0\n1 1 3.0\n1\n2 0 3.0 1 2.0\n", 5, "expected the source views of view 1 to be other views"),
    ("2\n0\n1 1 3.0\n0\n1 1 3.0\n", 4, "expected each view once as a reference, got view 0 "
                                       "again \\(first on line 2\\)"),
    ("2\n0\n1 -1 3.0\n1\n1 0 3.0\n", 3, "expected view ids >= 0"),
])
def test_read_pair_malformed(tmp_path, text, line, message):
    path = tmp_path / "pair.txt"
    path.write_text(text)
    with pytest.raises(MVSFormatError, match=message) as err:
        io.read_pair(path)
    assert str(err.value).startswith(f"{path}:{line}:")


# ---------------------------------------------------------------------------------------------- images / masks

def test_png_image_round_trip_is_exact_and_rgb(tmp_path):
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (9, 11, 3), dtype=np.uint8)
    img[0, 0] = (255, 0, 0)
    io.write_image(tmp_path / "a.png", img)
    back = io.read_image(tmp_path / "a.png")
    assert back.dtype == np.float32 and back.shape == (9, 11, 3)
    np.testing.assert_array_equal(np.round(back * 255).astype(np.uint8), img)
    assert tuple(back[0, 0]) == (1.0, 0.0, 0.0)  # RGB order, not OpenCV's BGR
    # PIL (what the official loaders use) decodes the same values.
    from PIL import Image
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "a.png"), np.float32) / 255.0, back)


def test_jpeg_round_trip_is_close_and_grey_becomes_rgb(tmp_path):
    yy, xx = np.mgrid[0:32, 0:48]
    img = np.stack([xx / 47.0, yy / 31.0, 0.5 * np.ones_like(xx)], -1)
    io.write_image(tmp_path / "a.jpg", img)
    assert np.abs(io.read_image(tmp_path / "a.jpg") - img).mean() < 0.01
    cv2.imwrite(str(tmp_path / "g.png"), (xx * 5).astype(np.uint8))
    grey = io.read_image(tmp_path / "g.png")
    assert grey.shape == (32, 48, 3) and np.all(grey[..., 0] == grey[..., 2])


def test_mask_threshold_is_the_official_greater_than_10(tmp_path):
    values = np.array([[0, 10, 11, 255]], np.uint8)
    cv2.imwrite(str(tmp_path / "m.png"), values)
    np.testing.assert_array_equal(io.read_mask(tmp_path / "m.png"), [[False, False, True, True]])
    mask = np.array([[True, False], [False, True]])
    io.write_mask(tmp_path / "w.png", mask)
    np.testing.assert_array_equal(io.read_mask(tmp_path / "w.png"), mask)


def test_a_0_1_mask_is_read_as_binary_not_thresholded_empty(tmp_path):
    # binary masks written by other tools: value > 10 would make every one empty
    grey = np.array([[0, 1, 1, 0]], np.uint8)
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    np.testing.assert_array_equal(io.read_mask(tmp_path / "g.png"), [[False, True, True, False]])
    rgba = np.dstack([grey, grey, grey, np.full_like(grey, 255)])  # opaque alpha is not a value
    cv2.imwrite(str(tmp_path / "c.png"), rgba)
    np.testing.assert_array_equal(io.read_mask(tmp_path / "c.png"), [[False, True, True, False]])
    cv2.imwrite(str(tmp_path / "z.png"), np.zeros((1, 4), np.uint8))
    assert not io.read_mask(tmp_path / "z.png").any()


def test_unreadable_image_names_the_file(tmp_path):
    path = tmp_path / "broken.png"
    path.write_bytes(b"not a png")
    with pytest.raises(MVSFormatError, match="expected a PNG/JPEG image") as err:
        io.read_image(path)
    assert str(path) in str(err.value)


def _encoded_test_image(suffix):
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(suffix, img)
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_truncated_image_is_an_error_naming_the_file(tmp_path, suffix):
    data = _encoded_test_image(suffix)
    (tmp_path / f"whole{suffix}").write_bytes(data)
    assert io.read_image(tmp_path / f"whole{suffix}").shape == (48, 64, 3)
    assert io.check_image(tmp_path / f"whole{suffix}") == (48, 64)
    path = tmp_path / f"cut{suffix}"
    path.write_bytes(data[: len(data) * 2 // 3])  # OpenCV decodes a cut JPEG partly grey
    kind = "JPEG" if suffix == ".jpg" else "PNG"
    for read in (io.read_image, io.check_image):
        with pytest.raises(MVSFormatError, match=f"expected a complete {kind} image") as err:
            read(path)
        assert str(err.value).startswith(f"{path}: ")
    cv2.imwrite(str(tmp_path / f"mask{suffix}"), np.full((4, 4), 255, np.uint8))
    (tmp_path / f"mask_cut{suffix}").write_bytes((tmp_path / f"mask{suffix}").read_bytes()[:-10])
    with pytest.raises(MVSFormatError, match=f"mask_cut{suffix}: expected a complete {kind} mask"):
        io.read_mask(tmp_path / f"mask_cut{suffix}")


def test_jpeg_padded_with_nul_bytes_is_complete(tmp_path):
    (tmp_path / "pad.jpg").write_bytes(_encoded_test_image(".jpg") + b"\0" * 7)
    assert io.read_image(tmp_path / "pad.jpg").shape == (48, 64, 3)


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_image_with_data_after_its_end_is_complete(tmp_path, suffix):
    """Phones append data after the JPEG's EOI (motion photos: an MP4); decoders ignore it."""
    path = tmp_path / f"motion{suffix}"
    path.write_bytes(_encoded_test_image(suffix) + b"\x00\x00\x00\x18ftypmp42 video...")
    assert io.read_image(path).shape == (48, 64, 3)
    assert io.check_image(path) == (48, 64)


def test_check_image_catches_corrupt_data_inside_the_stream(tmp_path):
    """Bytes garbled mid-stream (end marker intact): OpenCV returns an image and only warns;
    check_image's strict decode refuses it."""
    data = bytearray(_encoded_test_image(".jpg"))
    middle = len(data) // 2
    data[middle:middle + 20] = bytes(0xFF if i % 2 else 0x00 for i in range(20))
    path = tmp_path / "garbled.jpg"
    path.write_bytes(bytes(data))
    with pytest.raises(MVSFormatError, match="expected a PNG/JPEG image that decodes without error"
                       ) as err:
        io.check_image(path)
    assert str(err.value).startswith(f"{path}: ")
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(MVSFormatError, match="empty.jpg: expected a PNG/JPEG image"):
        io.check_image(tmp_path / "empty.jpg")


# ---------------------------------------------------------------------------------------------- lists

def test_packaged_dtu_lists_are_the_official_split():
    train, val, test = (io.read_list(io.packaged_list("dtu", s)) for s in ("train", "val", "test"))
    assert (len(train), len(val), len(test)) == (79, 18, 22)
    assert not (set(train) & set(val)) and not (set(train) & set(test)) and not (set(val) & set(test))
    assert {"scan1", "scan4", "scan9", "scan114", "scan118"} <= set(test)
    assert {"scan3", "scan117"} <= set(val) and {"scan2", "scan128"} <= set(train)
    numbers = sorted(int(s[4:]) for s in train + val + test)
    assert len(numbers) == 119 and numbers[0] == 1 and numbers[-1] == 128


def test_packaged_tnt_lists_and_missing_list():
    assert io.read_list(io.packaged_list("tnt", "intermediate"))[:3] == ["Family", "Francis", "Horse"]
    assert io.read_list(io.packaged_list("tnt", "advanced"))[-1] == "Temple"
    with pytest.raises(FileNotFoundError, match="available: dtu/test.txt"):
        io.packaged_list("dtu", "nope")


def test_list_round_trip_and_empty_list(tmp_path):
    io.write_list(tmp_path / "l.txt", ["scan1", "scan2"])
    (tmp_path / "l.txt").write_text((tmp_path / "l.txt").read_text() + "\n\n")
    assert io.read_list(tmp_path / "l.txt") == ["scan1", "scan2"]
    (tmp_path / "e.txt").write_text("\n")
    with pytest.raises(MVSFormatError, match="at least one"):
        io.read_list(tmp_path / "e.txt")


def test_read_list_skips_comment_lines(tmp_path):
    (tmp_path / "l.txt").write_text("# DTU test scans\nscan1\n\n  # scan2 left out\nscan 3\n")
    assert io.read_list(tmp_path / "l.txt") == ["scan1", "scan 3"]
    (tmp_path / "c.txt").write_text("# nothing yet\n")
    with pytest.raises(MVSFormatError, match="at least one"):
        io.read_list(tmp_path / "c.txt")

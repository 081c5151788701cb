"""Tests for srh_jax.data.readers: files written byte by byte here, then read back."""

import struct
import zlib

import cv2
import numpy as np
import pytest

from srh_jax.data import readers

DATA = np.array([[1.5, 2.0, np.inf], [4.0, -5.25, 6.0]], np.float32)


def _pfm_bytes(array, header_sep=b"\n", big_endian=False):
  """A PFM file built from the format's definition: rows bottom-to-top."""
  magic = b"PF" if array.ndim == 3 else b"Pf"
  scale = b"1.0" if big_endian else b"-1.0"
  header = header_sep.join([magic, b"%d %d" % (array.shape[1], array.shape[0]), scale]) + b"\n"
  return header + np.flipud(array).astype(">f4" if big_endian else "<f4").tobytes()


@pytest.mark.parametrize("big_endian", [False, True])
@pytest.mark.parametrize("header_sep", [b"\n", b" "])
def test_read_pfm_one_channel(tmp_path, big_endian, header_sep):
  path = tmp_path / "d.pfm"
  path.write_bytes(_pfm_bytes(DATA, header_sep, big_endian))
  out = readers.read_pfm(path)
  assert out.dtype == np.float32 and out.shape == (2, 3)
  np.testing.assert_array_equal(out, DATA)  # inf kept, top row first


@pytest.mark.parametrize("big_endian", [False, True])
def test_read_pfm_three_channels_rgb_order(tmp_path, big_endian):
  rgb = np.stack([DATA, DATA * 10, DATA * 100], axis=-1)
  path = tmp_path / "c.pfm"
  path.write_bytes(_pfm_bytes(rgb, big_endian=big_endian))
  np.testing.assert_array_equal(readers.read_pfm(path), rgb)


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("channels", [1, 3])
def test_write_pfm_matches_format(tmp_path, little_endian, channels):
  array = DATA if channels == 1 else np.stack([DATA, DATA + 1, DATA + 2], axis=-1)
  path = tmp_path / "w.pfm"
  readers.write_pfm(path, array, little_endian=little_endian)
  raw = path.read_bytes()
  magic, size, scale, body = raw.split(b"\n", 3)
  assert magic == (b"Pf" if channels == 1 else b"PF")
  assert size.split() == [b"3", b"2"]
  assert (float(scale) < 0) == little_endian
  decoded = np.flipud(np.frombuffer(body, "<f4" if little_endian else ">f4").reshape(array.shape))
  np.testing.assert_array_equal(decoded, array)
  np.testing.assert_array_equal(readers.read_pfm(path), array)


def test_pfm_errors_name_the_file(tmp_path):
  missing = tmp_path / "missing.pfm"
  with pytest.raises(FileNotFoundError, match="missing.pfm"):
    readers.read_pfm(missing)
  truncated = tmp_path / "truncated.pfm"
  truncated.write_bytes(_pfm_bytes(DATA)[:-5])
  with pytest.raises(readers.FormatError,
                     match=r"truncated\.pfm: truncated PFM.*needs 36 bytes, the file has 31"):
    readers.read_pfm(truncated)
  png = tmp_path / "png.pfm"
  cv2.imwrite(str(tmp_path / "x.png"), np.zeros((4, 4), np.uint8))
  png.write_bytes((tmp_path / "x.png").read_bytes())
  with pytest.raises(readers.FormatError, match=r"png\.pfm: not a PFM file"):
    readers.read_pfm(png)
  bad = tmp_path / "bad.pfm"
  bad.write_bytes(b"Pf\nthree 2\n-1\n" + bytes(24))
  with pytest.raises(readers.FormatError, match="bad.pfm: bad PFM header"):
    readers.read_pfm(bad)


def test_kitti_round_trip_and_encoding(tmp_path):
  disparity = np.array([[0.0, 1.0, 2.5], [100.25, 7.0, 255.99]], np.float32)
  valid = np.array([[True, True, False], [True, True, True]])
  path = tmp_path / "000000_10.png"
  readers.write_kitti_disparity(path, disparity, valid)
  raw = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
  assert raw.dtype == np.uint16
  # Valid zero is stored as 1 so that it stays valid; invalid is 0; others are round(d * 256).
  np.testing.assert_array_equal(raw, [[1, 256, 0], [25664, 1792, 65533]])
  out, out_valid = readers.read_kitti_disparity(path)
  np.testing.assert_array_equal(out_valid, valid)
  np.testing.assert_allclose(out[valid], [1 / 256, 1.0, 100.25, 7.0, 65533 / 256])
  assert out[0, 2] == 0


def test_kitti_errors(tmp_path):
  with pytest.raises(ValueError, match=r"must lie in \[0, 65535 / 256\]"):
    readers.write_kitti_disparity(tmp_path / "x.png", np.full((2, 2), 300.0), np.ones((2, 2), bool))
  eight_bit = tmp_path / "eight.png"
  cv2.imwrite(str(eight_bit), np.full((4, 4), 7, np.uint8))
  with pytest.raises(readers.FormatError,
                     match="eight.png: a KITTI disparity map is a 1-channel 16-bit PNG"):
    readers.read_kitti_disparity(eight_bit)
  cut = tmp_path / "cut.png"
  cv2.imwrite(str(tmp_path / "full.png"), np.arange(64 * 64, dtype=np.uint16).reshape(64, 64))
  cut.write_bytes((tmp_path / "full.png").read_bytes()[:40])
  with pytest.raises(readers.FormatError, match="cut.png: not a readable image"):
    readers.read_kitti_disparity(cut)


def test_read_disparity_dispatch(tmp_path):
  (tmp_path / "d.pfm").write_bytes(_pfm_bytes(DATA))
  d, valid = readers.read_disparity(tmp_path / "d.pfm")
  np.testing.assert_array_equal(valid, np.isfinite(DATA))
  np.testing.assert_array_equal(d, np.where(np.isfinite(DATA), DATA, 0))

  (tmp_path / "d3.pfm").write_bytes(_pfm_bytes(np.stack([DATA] * 3, axis=-1)))
  d, _ = readers.read_disparity(tmp_path / "d3.pfm")
  assert d.shape == (2, 3)

  np.save(tmp_path / "d.npy", np.array([[1.0, np.nan], [np.inf, 3.0]]))
  d, valid = readers.read_disparity(tmp_path / "d.npy")
  assert d.dtype == np.float32
  np.testing.assert_array_equal(valid, [[True, False], [False, True]])
  np.testing.assert_array_equal(d, [[1.0, 0.0], [0.0, 3.0]])

  cv2.imwrite(str(tmp_path / "k.png"), np.array([[0, 512]], np.uint16))
  d, valid = readers.read_disparity(tmp_path / "k.png")
  np.testing.assert_array_equal(d, [[0.0, 2.0]])
  np.testing.assert_array_equal(valid, [[False, True]])

  with pytest.raises(readers.FormatError, match=r"d\.exr: unknown disparity format"):
    readers.read_disparity(tmp_path / "d.exr")


def test_read_image_grey_colour_jpeg(tmp_path):
  grey = np.arange(12, dtype=np.uint8).reshape(3, 4)
  cv2.imwrite(str(tmp_path / "grey.png"), grey)
  out = readers.read_image(tmp_path / "grey.png")
  assert out.shape == (3, 4, 3) and out.dtype == np.uint8
  for c in range(3):
    np.testing.assert_array_equal(out[..., c], grey)

  bgr = np.zeros((3, 4, 3), np.uint8)
  bgr[..., 2] = 200  # red in OpenCV's BGR order
  cv2.imwrite(str(tmp_path / "red.png"), bgr)
  np.testing.assert_array_equal(readers.read_image(tmp_path / "red.png")[0, 0], [200, 0, 0])

  bgra = np.concatenate([bgr, np.full((3, 4, 1), 255, np.uint8)], axis=-1)
  cv2.imwrite(str(tmp_path / "alpha.png"), bgra)
  np.testing.assert_array_equal(readers.read_image(tmp_path / "alpha.png")[0, 0], [200, 0, 0])

  cv2.imwrite(str(tmp_path / "img.jpg"), np.full((16, 16, 3), 128, np.uint8))
  jpeg = readers.read_image(tmp_path / "img.jpg")
  assert jpeg.shape == (16, 16, 3) and abs(int(jpeg[8, 8, 0]) - 128) <= 2


def test_read_image_errors(tmp_path):
  with pytest.raises(FileNotFoundError, match="nope.png"):
    readers.read_image(tmp_path / "nope.png")
  (tmp_path / "text.png").write_text("not an image")
  with pytest.raises(readers.FormatError, match="text.png: not a readable image"):
    readers.read_image(tmp_path / "text.png")
  cv2.imwrite(str(tmp_path / "deep.png"), np.zeros((2, 2), np.uint16))
  with pytest.raises(readers.FormatError, match="deep.png: expected an 8-bit image"):
    readers.read_image(tmp_path / "deep.png")


def test_read_calib(tmp_path):
  path = tmp_path / "calib.txt"
  path.write_text("cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]\n"
                  "cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]\n"
                  "doffs=131.111\nbaseline=193.001\nwidth=2964\nheight=1988\nndisp=280\n")
  calib = readers.read_calib(path)
  assert calib["focal_length"] == 3997.684
  assert calib["baseline"] == 193.001
  assert calib["doffs"] == 131.111
  assert calib["ndisp"] == 280
  assert calib["width"] == "2964"
  (tmp_path / "broken.txt").write_text("doffs=1\n")
  with pytest.raises(readers.FormatError,
                     match=r"broken.txt: missing calibration entries \['cam0', 'baseline'\]"):
    readers.read_calib(tmp_path / "broken.txt")


@pytest.mark.parametrize("big_endian", [False, True])
def test_read_pfm_crlf_header(tmp_path, big_endian):
  path = tmp_path / "crlf.pfm"
  path.write_bytes(_pfm_bytes(DATA, b"\r\n", big_endian).replace(b"0\n", b"0\r\n", 1))
  np.testing.assert_array_equal(readers.read_pfm(path), DATA)


@pytest.mark.parametrize("edit, match", [
    (lambda b: b.replace(b"-1.0\n", b"-1.0\n\n"), "1 more than a 3x2x1 float32 image needs"),
    (lambda b: b + b"\0\0\0\0", "4 more than"),
    (lambda b: b.replace(b"-1.0", b"nan"), "bad PFM header"),
    (lambda b: b.replace(b"-1.0", b"inf"), "bad PFM header"),
    (lambda b: b.replace(b"-1.0", b"1e400"), "scale -1 .little-endian. or 1"),
    (lambda b: b.replace(b"-1.0", b"-2.0"), "scale -1 .little-endian. or 1"),
    (lambda b: b.replace(b"-1.0", b"+1.0"), "bad PFM header"),
    (lambda b: b.replace(b"3 2", b"3 0"), "non-zero size"),
    (lambda b: b.replace(b"3 2", b"100000 100000"), "truncated PFM file"),
])
def test_read_pfm_rejects_edited_headers(tmp_path, edit, match):
  path = tmp_path / "edited.pfm"
  path.write_bytes(edit(_pfm_bytes(DATA)))
  with pytest.raises(readers.FormatError, match="edited.pfm: .*" + match):
    readers.read_pfm(path)


def _png_chunk(kind, body):
  return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def test_kitti_rejects_colour_and_alpha_16_bit(tmp_path):
  colour = np.zeros((4, 5, 3), np.uint16)
  colour[...] = (1000, 2000, 3000)  # B, G, R
  cv2.imwrite(str(tmp_path / "colour.png"), colour)
  with pytest.raises(readers.FormatError, match="colour.png: a KITTI disparity map is a 1-channel "
                     "16-bit PNG .colour type 0., this file is a 16-bit PNG of colour type 2"):
    readers.read_kitti_disparity(tmp_path / "colour.png")
  cv2.imwrite(str(tmp_path / "alpha.png"), np.zeros((4, 5, 4), np.uint16))
  with pytest.raises(readers.FormatError, match="alpha.png: .*colour type 6"):
    readers.read_disparity(tmp_path / "alpha.png")


def test_png_header_claiming_huge_size_is_refused(tmp_path):
  ihdr = struct.pack(">IIBBBBB", 100000, 100000, 8, 0, 0, 0, 0)
  data = (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) +
          _png_chunk(b"IDAT", zlib.compress(b"\0" * 64)) + _png_chunk(b"IEND", b""))
  (tmp_path / "huge.png").write_bytes(data)
  with pytest.raises(readers.FormatError, match="huge.png: the PNG header claims 100000x100000"):
    readers.read_image(tmp_path / "huge.png")
  (tmp_path / "crc.png").write_bytes(data[:29] + b"\0\0\0\0" + data[33:])
  with pytest.raises(readers.FormatError, match="crc.png: corrupt PNG header"):
    readers.read_mask(tmp_path / "crc.png")


def test_truncated_jpeg_is_an_error_and_trailing_bytes_are_ignored(tmp_path):
  image = np.random.default_rng(0).integers(0, 255, (32, 48, 3), np.uint8)
  ok, encoded = cv2.imencode(".jpg", image)
  data = encoded.tobytes()
  assert data.endswith(b"\xff\xd9")
  (tmp_path / "full.jpg").write_bytes(data)
  expected = readers.read_image(tmp_path / "full.jpg")
  (tmp_path / "extra.jpg").write_bytes(data + b"trailer")
  np.testing.assert_array_equal(readers.read_image(tmp_path / "extra.jpg"), expected)
  for cut in (2, 100, len(data) // 2, len(data) - 2):
    (tmp_path / "cut.jpg").write_bytes(data[:cut])
    with pytest.raises(readers.FormatError, match="cut.jpg: truncated"):
      readers.read_image(tmp_path / "cut.jpg")


def _npy(header, payload):
  header = header.encode()
  header += b" " * (-(len(header) + 11) % 64) + b"\n"
  return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + payload


@pytest.mark.parametrize("header, payload, match", [
    ("{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000), }", b"",
     r"says \(100000, 100000\) float32.*expected exactly 40000000000"),
    ("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 2), }", bytes(20),
     "holds 20 bytes of data; expected exactly 16"),
    ("{'descr': '<c8', 'fortran_order': False, 'shape': (1, 1), }", bytes(8),
     "dtype complex64; expected real numbers"),
    ("{'descr': '|O', 'fortran_order': False, 'shape': (1, 1), }", bytes(8), "dtype object"),
    ("{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': (1, 1), }", bytes(4),
     "expected real numbers"),
    ("{'descr': '<f4', 'fortran_order': False, 'shape': (1, 1), ", bytes(4), "not a readable"),
    ("{'descr': '<f4', 'fortran_order': False, 'shape': (-1, -4), }", bytes(16), "expected exa"),
])
def test_npy_header_checked_before_reading(tmp_path, header, payload, match):
  (tmp_path / "d.npy").write_bytes(_npy(header, payload))
  with pytest.raises(readers.FormatError, match="d.npy: .*" + match):
    readers.read_disparity(tmp_path / "d.npy")


def test_npy_fortran_order_and_big_endian(tmp_path):
  values = np.array([[1, 2, 3], [4, 5, 6]], np.float32)
  payload = values.T.astype(">f8").tobytes()  # column-major: the columns one after another
  (tmp_path / "f.npy").write_bytes(
      _npy("{'descr': '>f8', 'fortran_order': True, 'shape': (2, 3), }", payload))
  np.testing.assert_array_equal(readers.read_disparity(tmp_path / "f.npy")[0], values)


def test_read_mask_rejects_colour(tmp_path):
  cv2.imwrite(str(tmp_path / "colour.png"), np.full((3, 4, 3), (255, 0, 0), np.uint8))
  with pytest.raises(readers.FormatError, match=r"colour.png: expected a 1-channel 8-bit mask, this "
                     r"file decodes to uint8 with shape \(3, 4, 3\)"):
    readers.read_mask(tmp_path / "colour.png")
  cv2.imwrite(str(tmp_path / "grey.png"), np.array([[0, 255]], np.uint8))
  np.testing.assert_array_equal(readers.read_mask(tmp_path / "grey.png"), [[0, 255]])


_CALIB = "cam0=[700 0 300; 0 700 200; 0 0 1]\ndoffs=0\nbaseline=100\nndisp=64\n"


@pytest.mark.parametrize("text, match", [
    (_CALIB.replace("baseline=100", "baseline=nan"), r"baseline='nan'; expected a finite number "
     r"above 0"),
    (_CALIB.replace("baseline=100", "baseline=-5"), "baseline='-5'"),
    (_CALIB.replace("[700", "[0"), "cam0 focal length='0'"),
    (_CALIB.replace("[700 0 300; 0 700 200; 0 0 1]", "[100]"), r"cam0='\[100\]'; expected a 3x3"),
    (_CALIB + "baseline=200\n", ":5: baseline appears twice"),
    (_CALIB.replace("ndisp=64", "ndisp=6.4"), "ndisp='6.4'"),
    (_CALIB.replace("doffs=0", "doffs=inf"), "doffs='inf'; expected a finite number"),
])
def test_read_calib_rejects_bad_values(tmp_path, text, match):
  (tmp_path / "calib.txt").write_text(text)
  with pytest.raises(readers.FormatError, match="calib.txt.*" + match):
    readers.read_calib(tmp_path / "calib.txt")


def test_read_calib_crlf_and_binary(tmp_path):
  (tmp_path / "calib.txt").write_bytes(_CALIB.replace("\n", "\r\n").encode())
  calib = readers.read_calib(tmp_path / "calib.txt")
  assert (calib["focal_length"], calib["baseline"], calib["ndisp"]) == (700.0, 100.0, 64)
  (tmp_path / "binary.txt").write_bytes(b"cam0=\xff\xfe")
  with pytest.raises(readers.FormatError, match="binary.txt: not a text file .byte 5"):
    readers.read_calib(tmp_path / "binary.txt")

"""Tests for srh_jax.data.readers: files written byte by byte here, then read back."""

import errno
import os
import pathlib
import re
import struct
import tracemalloc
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


KITTI = np.array([[0, 256, 512, 0, 1000, 65535, 7], [3, 0, 0, 9, 12, 400, 1]], np.uint16)


def _kitti_png():
  return cv2.imencode(".png", KITTI)[1].tobytes()


def _with_ihdr_size(data, width, height):
  ihdr = b"IHDR" + struct.pack(">II", width, height) + data[24:29]
  return data[:12] + ihdr + struct.pack(">I", zlib.crc32(ihdr)) + data[33:]


@pytest.mark.parametrize("length", [0x7FFFFFF0, 0xFFFFFFFF])
def test_png_forged_chunk_length_is_refused_before_any_allocation(tmp_path, monkeypatch, length):
  data = _kitti_png()
  path = tmp_path / "forged.png"
  path.write_bytes(data[:33] + struct.pack(">I", length) + b"tEXtComment\0x" + data[33:])

  def no_decoding(*args):
    raise AssertionError("the decoder was reached")
  monkeypatch.setattr(readers.cv2, "imdecode", no_decoding)
  tracemalloc.start()
  try:
    with pytest.raises(readers.FormatError, match=rf"forged.png: .*the tEXt chunk at byte 33 "
                       rf"claims {length} bytes"):
      readers.read_kitti_disparity(path)
    peak = tracemalloc.get_traced_memory()[1]
  finally:
    tracemalloc.stop()
  assert peak < 4 << 20, peak


@pytest.mark.parametrize("kind", [b"acTL", b"fcTL", b"fdAT"], ids=bytes.decode)
def test_png_animation_chunks_are_refused(tmp_path, kind):
  # acTL: 2 frames, played forever; the others' fields do not matter, only their names.
  body = {b"acTL": struct.pack(">II", 2, 0), b"fcTL": bytes(26), b"fdAT": bytes(8)}[kind]
  data = _kitti_png()
  idat = data.index(b"IDAT") - 4
  (tmp_path / "anim.png").write_bytes(data[:idat] + _png_chunk(kind, body) + data[idat:])
  with pytest.raises(readers.FormatError, match=f"anim.png: an animated PNG .it has an "
                     f"{kind.decode()} chunk.; expected a single still image"):
    readers.read_kitti_disparity(tmp_path / "anim.png")


@pytest.mark.parametrize("width, height, found", [
    (7, 1, "more"), (7, 3, "only 30 bytes"), (6, 2, "more"), (8, 2, "only 30 bytes")])
def test_png_ihdr_is_checked_against_the_image_data(tmp_path, width, height, found):
  # A 16-bit grey row is a filter byte and 2 bytes a pixel: the 7x2 original inflates to 30.
  path = tmp_path / "edited.png"
  path.write_bytes(_with_ihdr_size(_kitti_png(), width, height))
  expected = height * (1 + 2 * width)
  with pytest.raises(readers.FormatError, match=rf"edited.png: the PNG header's {width}x{height} "
                     rf"16-bit colour type 0 image holds {expected} bytes of scanlines; its image "
                     rf"data inflates to {found}"):
    readers.read_kitti_disparity(path)


def test_png_ihdr_width_edit_on_a_binary_mask(tmp_path):
  mask = (np.arange(35).reshape(5, 7) % 3 == 0).astype(np.uint8)
  data = cv2.imencode(".png", mask)[1].tobytes()
  (tmp_path / "mask.png").write_bytes(data)
  np.testing.assert_array_equal(readers.read_mask(tmp_path / "mask.png"), mask)
  (tmp_path / "wide.png").write_bytes(_with_ihdr_size(data, 8, 5))
  with pytest.raises(readers.FormatError, match="wide.png: the PNG header's 8x5 8-bit colour type 0"
                     " image holds 45 bytes"):
    readers.read_mask(tmp_path / "wide.png")


def _adam7_png(image):
  """A non-filtered Adam7 PNG of an 8-bit grey image, built pass by pass from the standard."""
  passes = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2),
            (0, 1, 1, 2))
  raw = b"".join(b"\0" + row.tobytes() for x0, y0, dx, dy in passes
                 for row in image[y0::dy, x0::dx] if row.size)
  ihdr = struct.pack(">IIBBBBB", image.shape[1], image.shape[0], 8, 0, 0, 0, 1)
  return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) +
          _png_chunk(b"IDAT", zlib.compress(raw)) + _png_chunk(b"IEND", b"")), len(raw)


def test_png_interlaced_reads_exactly_and_is_counted_over_the_passes(tmp_path):
  image = np.arange(11 * 6, dtype=np.uint8).reshape(6, 11) * 3
  data, size = _adam7_png(image)
  # Passes of a 11x6 image: 2x1, 1x1, 3x1, 3x2, 6x1, 5x3, 11x3 pixels, each row a filter byte more.
  assert size == 3 + 2 + 4 + 8 + 7 + 18 + 36
  (tmp_path / "adam7.png").write_bytes(data)
  np.testing.assert_array_equal(readers.read_mask(tmp_path / "adam7.png"), image)
  (tmp_path / "short.png").write_bytes(_with_ihdr_size(_adam7_png(image[:5])[0], 11, 6))
  with pytest.raises(readers.FormatError, match="short.png: the PNG header's 11x6 8-bit colour "
                     "type 0 interlaced image holds 78 bytes of scanlines"):
    readers.read_mask(tmp_path / "short.png")


@pytest.mark.parametrize("edit, match", ids=["unknown critical", "no IEND", "checksum",
                                              "split IDAT", "second IHDR"], argvalues=[
    (lambda d, i: d[:i] + _png_chunk(b"ABCD", b"") + d[i:], "a ABCD chunk at byte 33, a critical "
     "chunk this reader does not know"),
    (lambda d, i: d[:d.rindex(b"IEND") - 4], "truncated PNG: it ends at byte .* before its IEND"),
    (lambda d, i: d[:i + 8] + bytes([d[i + 8] ^ 1]) + d[i + 9:], "the IDAT chunk at byte 33 fails "
     "its checksum"),
    (lambda d, i: d[:i] + _png_chunk(b"IDAT", b"") + _png_chunk(b"tEXt", b"a\0b") + d[i:],
     "IDAT chunks are not one run"),
    (lambda d, i: d[:i] + _png_chunk(b"IHDR", d[16:29]) + d[i:], "a IHDR chunk at byte 33"),
])
def test_png_structure_is_walked(tmp_path, edit, match):
  data = _kitti_png()
  (tmp_path / "s.png").write_bytes(edit(data, data.index(b"IDAT") - 4))
  with pytest.raises(readers.FormatError, match="s.png: .*" + match):
    readers.read_kitti_disparity(tmp_path / "s.png")


# The first float stored (the bottom row's first) has the bytes 0A 00 80 3F: its first byte is LF.
LF_FIRST = np.array([[1.0, 2.0, 3.0], [np.frombuffer(b"\n\x00\x80?", "<f4")[0], 5.0, 6.0]],
                    np.float32)


def _pfm_data(array):
  return np.flipud(array).astype("<f4").tobytes()


def test_pfm_crlf_header_one_byte_short_is_truncated(tmp_path):
  path = tmp_path / "short.pfm"
  path.write_bytes(b"Pf\r\n3 2\r\n-1.0\r\n" + _pfm_data(DATA)[:-1])
  with pytest.raises(readers.FormatError, match=r"short.pfm: truncated PFM file: a 3x2x1 float32 "
                     r"image needs 39 bytes, the file has 38"):
    readers.read_pfm(path)


def test_pfm_lone_cr_header(tmp_path):
  path = tmp_path / "cr.pfm"
  path.write_bytes(b"Pf\r3 2\r-1.0\r" + _pfm_data(LF_FIRST))
  np.testing.assert_array_equal(readers.read_pfm(path), LF_FIRST)  # CR, then data from its LF
  path.write_bytes(b"Pf\r3 2\r-1.0\r" + _pfm_data(LF_FIRST) + b"\0")
  with pytest.raises(readers.FormatError, match="cr.pfm: the PFM file has 37 bytes, 1 more than"):
    readers.read_pfm(path)
  # One line: CR LF is the only line end, so it ends the header.
  path.write_bytes(b"Pf 3 2 -1.0\r\n" + _pfm_data(LF_FIRST))
  np.testing.assert_array_equal(readers.read_pfm(path), LF_FIRST)
  path.write_bytes(b"Pf\n3 2\r\n-1.0\n" + _pfm_data(DATA))
  with pytest.raises(readers.FormatError, match="cr.pfm: bad PFM header .*mixed line ends"):
    readers.read_pfm(path)


def _jpeg(**params):
  image = cv2.resize(np.random.default_rng(3).integers(0, 256, (6, 8, 3), np.uint8), (64, 48))
  flags = {"progressive": cv2.IMWRITE_JPEG_PROGRESSIVE, "rst": cv2.IMWRITE_JPEG_RST_INTERVAL}
  encoded = cv2.imencode(".jpg", image, [v for k, n in params.items() for v in (flags[k], n)])[1]
  return encoded.tobytes()


def _sof_size(data, width, height):
  sof = next(i for i in range(2, len(data)) if data[i] == 0xFF and data[i + 1] in (0xC0, 0xC2))
  return data[:sof + 5] + struct.pack(">HH", height, width) + data[sof + 9:]


@pytest.mark.parametrize("params", [{}, {"progressive": 1}, {"rst": 2}])
def test_jpeg_frame_is_checked_against_its_scans(tmp_path, params):
  data = _jpeg(**params)
  (tmp_path / "ok.jpg").write_bytes(data)
  decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)  # BGR
  np.testing.assert_array_equal(readers.read_image(tmp_path / "ok.jpg"), decoded[..., ::-1])
  scan = data.rindex(b"\xff\xda")
  little = "truncated or corrupt JPEG: scan .* (holds too little data|has .* restart intervals)"
  for name, edited, match in (
      ("huge", _sof_size(data, 16384, 16384), little + ".*16384x16384"),
      ("taller", _sof_size(data, 64, 64), little),
      ("cut", data[:(scan + len(data)) // 2] + b"\xff\xd9", little),
      ("padded", data[:-2] + b"\x01\x02" + data[-2:], "corrupt JPEG: scan .* holds 2 bytes more "),
      ("shorter", _sof_size(data, 64, 32), "(truncated or )?corrupt JPEG: scan .*(more than|"
       "restart intervals)"),
      ("budget", _sof_size(data, 65535, 65535), "the JPEG header claims 65535x65535 pixels")):
    (tmp_path / f"{name}.jpg").write_bytes(edited)
    with pytest.raises(readers.FormatError, match=f"{name}.jpg: {match}"):
      readers.read_image(tmp_path / f"{name}.jpg")


@pytest.mark.parametrize("text, match", ids=[
    "Doffs", "doff", "no doffs", "ndisp 400 digits", "unknown", "width 0", "isint 2", "vmin 1_0",
    "cam1 nan"], argvalues=[
    (_CALIB.replace("doffs=", "Doffs="), r":2: unknown key 'Doffs' \(did you mean doffs\?\)"),
    (_CALIB.replace("doffs=", "doff="), r":2: unknown key 'doff' \(did you mean doffs\?\)"),
    (_CALIB.replace("doffs=0\n", ""), r": missing calibration entries \['doffs'\]"),
    (_CALIB.replace("ndisp=64", "ndisp=" + "9" * 400), r": ndisp='9{40}'\.\.\.; expected an "
     r"integer of at most 9 digits"),
    (_CALIB + "focal=700\n", r":5: unknown key 'focal'; expected cam0, cam1, doffs, baseline"),
    (_CALIB + "width=0\n", r": width='0'; expected an integer of at most 9 digits above 0"),
    (_CALIB + "isint=2\n", r": isint='2'; expected 0 or 1"),
    (_CALIB + "vmin=1_0\n", r": vmin='1_0'; expected a finite number"),
    (_CALIB + "cam1=[700 0 nan; 0 700 200; 0 0 1]\n", r": cam1 entry='nan'"),
])
def test_read_calib_keys_and_numbers(tmp_path, text, match):
  (tmp_path / "calib.txt").write_text(text)
  with pytest.raises(readers.FormatError, match=re.escape(str(tmp_path / "calib.txt")) + match):
    readers.read_calib(tmp_path / "calib.txt")


def test_read_calib_takes_every_dataset_key(tmp_path):
  (tmp_path / "calib.txt").write_text(
      "cam0=[1758.23 0 953.34; 0 1758.23 552.29; 0 0 1]\n"
      "cam1=[1758.23 0 953.34; 0 1758.23 552.29; 0 0 1]\ndoffs=0\nbaseline=111.53\n"
      "width=1920\nheight=1080\nndisp=290\nisint=0\nvmin=75\nvmax=262\ndyavg=0\ndymax=0\n")
  calib = readers.read_calib(tmp_path / "calib.txt")
  assert (calib["focal_length"], calib["baseline"], calib["doffs"], calib["ndisp"]) == (
      1758.23, 111.53, 0.0, 290)
  assert calib["vmax"] == "262"


@pytest.mark.parametrize("shape", ["(0, 1180591620717411303424)", "(True, 24)"])
def test_npy_shape_entries_are_checked(tmp_path, shape):
  (tmp_path / "d.npy").write_bytes(
      _npy(f"{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}", bytes(96)))
  with pytest.raises(readers.FormatError, match=r"d.npy: the .npy header's shape .*; expected "
                     r"integers of at most MAX_PIXELS"):
    readers.read_disparity(tmp_path / "d.npy")


def test_read_errors_name_the_file(tmp_path, monkeypatch):
  (tmp_path / "d.pfm").write_bytes(_pfm_bytes(DATA))
  (tmp_path / "calib.txt").write_text(_CALIB)
  cv2.imwrite(str(tmp_path / "i.png"), np.zeros((2, 2), np.uint8))

  def failing_open(*args, **kwargs):
    raise OSError(errno.EIO, "Input/output error")
  with monkeypatch.context() as patch:
    patch.setattr(readers, "open", failing_open, raising=False)
    for name, read in (("d.pfm", readers.read_pfm), ("calib.txt", readers.read_calib)):
      with pytest.raises(readers.FormatError, match=f"{name}: cannot be read .Input/output error"):
        read(tmp_path / name)

  def out_of_memory(*args):
    raise MemoryError()
  monkeypatch.setattr(readers.cv2, "imdecode", out_of_memory)
  with pytest.raises(readers.FormatError, match=r"i.png: cannot be read \(MemoryError"):
    readers.read_image(tmp_path / "i.png")


def test_readers_take_str_bytes_and_pathlike_paths(tmp_path):
  (tmp_path / "d.pfm").write_bytes(_pfm_bytes(DATA))
  (tmp_path / "k.png").write_bytes(_kitti_png())
  np.save(tmp_path / "d.npy", DATA)
  (tmp_path / "calib.txt").write_text(_CALIB)
  cv2.imwrite(str(tmp_path / "m.png"), np.array([[0, 255]], np.uint8))
  for path in (str, os.fsencode, pathlib.Path):
    np.testing.assert_array_equal(readers.read_pfm(path(str(tmp_path / "d.pfm"))), DATA)
    disparity, valid = readers.read_disparity(path(str(tmp_path / "k.png")))
    np.testing.assert_array_equal(disparity, KITTI / 256)
    np.testing.assert_array_equal(valid, KITTI > 0)
    disparity, valid = readers.read_disparity(path(str(tmp_path / "d.npy")))
    np.testing.assert_array_equal(disparity, np.where(np.isfinite(DATA), DATA, 0))
    assert readers.read_calib(path(str(tmp_path / "calib.txt")))["ndisp"] == 64
    np.testing.assert_array_equal(readers.read_mask(path(str(tmp_path / "m.png"))), [[0, 255]])
    np.testing.assert_array_equal(readers.read_image(path(str(tmp_path / "m.png")))[0],
                                  [[0, 0, 0], [255, 255, 255]])
  with pytest.raises(readers.FormatError, match=r"d\.exr: unknown disparity format '\.exr'"):
    readers.read_disparity(os.fsencode(str(tmp_path / "d.exr")))

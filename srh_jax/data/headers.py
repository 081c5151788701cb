"""The validation layer of the data readers: each format's header, checked before decoding.

`io` reads a file's bytes and hands them here first. Each function parses one format's header
strictly and checks what it claims against the file: the data's length (PFM, .npy, which hold
raw arrays), a pixel limit (PNG, JPEG, which are compressed), the structure (PNG's IHDR and its
checksum, JPEG's marker sequence up to EOI). Nothing is decoded or allocated for a file that
fails, and every failure is a `FormatError` naming the file and saying what was expected.

Example:
  channels, height, width, little_endian, offset = headers.pfm(path, data)
"""

import io
import math
import re
import tokenize
import zlib

import numpy as np

# Images with more pixels are refused from their header: OpenCV's own limit (2^30) raises
# cv2.error after it has begun, and a forged header should not make a reader allocate gigabytes.
MAX_PIXELS = 1 << 28

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SIGNATURE = b"\xff\xd8"

# One separator after each PFM header field: a space, tab or line end, CRLF counting as one.
# Stricter than "any whitespace" so that an extra blank line cannot shift the data by a byte.
_SEP = rb"(\r\n|[ \t\n\r])"
_PFM_HEADER = re.compile(rb"(PF|Pf)" + _SEP + rb"(\d{1,9})" + _SEP + rb"(\d{1,9})" + _SEP +
                         rb"(-?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)" + _SEP)
# JPEG start-of-frame markers (C4, C8 and CC are other segments) and markers without a length.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_JPEG_STANDALONE = frozenset(range(0xD0, 0xD8)) | {0x01}


class FormatError(ValueError):
  """A file exists but does not hold what its format promises."""


def _check_pixels(path, width, height, what):
  if width <= 0 or height <= 0 or width * height > MAX_PIXELS:
    raise FormatError(f"{path}: the {what} header claims {width}x{height} pixels; expected a "
                      f"positive size of at most MAX_PIXELS = {MAX_PIXELS}")


def pfm(path, data):
  """Checks a PFM file's header against its length.

  Args:
    path: file path, for messages.
    data: the file's bytes.

  Returns:
    (channels, height, width, little_endian, data_offset).

  Raises:
    FormatError: the header is not PFM, or the file is longer or shorter than the header says.
  """
  m = _PFM_HEADER.match(data[:256])
  if m is None:
    what = "bad PFM header" if data[:2] in (b"PF", b"Pf") else "not a PFM file, header"
    raise FormatError(f"{path}: {what} {data[:40]!r}; expected 'PF' or 'Pf', width, height and "
                      f"scale, each followed by one space or line end")
  magic, width, height, scale, end = m.group(1, 3, 5, 7, 8)
  width, height, scale = int(width), int(height), float(scale)
  if width == 0 or height == 0 or abs(scale) != 1:
    # Writers disagree on what a magnitude other than 1 means (OpenCV divides by it, most
    # readers ignore it), so it is refused rather than guessed.
    raise FormatError(f"{path}: bad PFM header {data[:m.end()]!r}; expected a non-zero size "
                      f"and scale -1 (little-endian) or 1 (big-endian)")
  channels = 3 if magic == b"PF" else 1
  payload = 4 * channels * width * height
  offset = len(data) - payload
  # A lone CR followed by data that begins with LF reads as CRLF; the length tells them apart.
  if offset == m.end() or (end == b"\r\n" and offset == m.end() - 1):
    return channels, height, width, scale < 0, offset
  if offset < m.end():
    raise FormatError(f"{path}: truncated PFM file: a {width}x{height}x{channels} float32 image "
                      f"needs {m.end() + payload} bytes, the file has {len(data)}")
  raise FormatError(f"{path}: the PFM file has {len(data)} bytes, {offset - m.end()} more than a "
                    f"{width}x{height}x{channels} float32 image needs (extra data or header lines)")


def png(path, data):
  """Checks a PNG's IHDR chunk (the first after the signature).

  Args:
    path: file path, for messages.
    data: the file's bytes, starting with PNG_SIGNATURE.

  Returns:
    (width, height, bit_depth, colour_type).
  """
  if len(data) < 33 or data[8:16] != b"\x00\x00\x00\x0dIHDR":
    raise FormatError(f"{path}: not a PNG file (expected an IHDR chunk after the signature)")
  if zlib.crc32(data[12:29]) != int.from_bytes(data[29:33], "big"):
    raise FormatError(f"{path}: corrupt PNG header (the IHDR checksum does not match)")
  width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
  _check_pixels(path, width, height, "PNG")
  return width, height, data[24], data[25]


def jpeg(path, data):
  """Walks a JPEG's markers up to EOI.

  libjpeg decodes a truncated file without an error (it fills the missing rows), so the
  structure is checked here: every segment complete, the scans followed by an EOI marker.

  Args:
    path: file path, for messages.
    data: the file's bytes, starting with JPEG_SIGNATURE.

  Returns:
    (width, height) from the frame header.
  """
  size, pos = None, 2
  while True:
    if pos + 2 > len(data) or data[pos] != 0xFF:
      raise FormatError(f"{path}: truncated or corrupt JPEG (expected a marker at byte {pos} "
                        f"of {len(data)}; a complete JPEG ends with the EOI marker FFD9)")
    marker = data[pos + 1]
    if marker == 0xD9:
      break
    if marker == 0xFF or marker in _JPEG_STANDALONE:  # fill byte or marker without a length
      pos += 1 if marker == 0xFF else 2
      continue
    length = int.from_bytes(data[pos + 2:pos + 4], "big")
    if length < 2 or pos + 2 + length > len(data):
      raise FormatError(f"{path}: truncated or corrupt JPEG (a segment at byte {pos} claims "
                        f"{length} bytes, the file has {len(data)})")
    if marker in _JPEG_SOF and length >= 7:
      size = (int.from_bytes(data[pos + 7:pos + 9], "big"),
              int.from_bytes(data[pos + 5:pos + 7], "big"))
    pos += 2 + length
    if marker == 0xDA:  # entropy-coded data runs to the next marker but RSTn and stuffed FF00
      while True:
        pos = data.find(b"\xff", pos)
        if pos < 0 or pos + 1 >= len(data):
          raise FormatError(f"{path}: truncated JPEG (the scan data has no end; a complete JPEG "
                            f"ends with the EOI marker FFD9)")
        if data[pos + 1] == 0 or data[pos + 1] in _JPEG_STANDALONE:
          pos += 2
        elif data[pos + 1] == 0xFF:
          pos += 1
        else:
          break
  if size is None:
    raise FormatError(f"{path}: not a JPEG image (no frame header before the EOI marker)")
  _check_pixels(path, *size, "JPEG")
  return size


def npy(path, data):
  """Checks an .npy header: a real numeric dtype and a shape the file's length holds.

  Args:
    path: file path, for messages.
    data: the file's bytes.

  Returns:
    (shape, fortran_order, dtype, data_offset).
  """
  stream = io.BytesIO(data)
  try:
    version = np.lib.format.read_magic(stream)
    read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                   (2, 0): np.lib.format.read_array_header_2_0}[version]
    shape, fortran_order, dtype = read_header(stream)
  # numpy parses the header with ast.literal_eval (and tokenize for Python 2 files) and
  # converts the descr without guarding, so hostile bytes raise any of these; an unsupported
  # version is the KeyError.
  except (ValueError, KeyError, IndexError, AttributeError, TypeError, SyntaxError, EOFError,
          MemoryError, RecursionError, tokenize.TokenError):
    raise FormatError(f"{path}: not a readable .npy file (expected numpy's format 1.0 or 2.0 "
                      f"header)") from None
  if dtype.kind not in "fiu" or dtype.fields is not None or dtype.subdtype is not None:
    raise FormatError(f"{path}: .npy dtype {dtype}; expected real numbers (float or integer)")
  offset = stream.tell()
  expected = math.prod(shape) * dtype.itemsize
  if min(shape, default=0) < 0 or len(data) - offset != expected:
    raise FormatError(f"{path}: the .npy header says {shape} {dtype}, the file holds "
                      f"{len(data) - offset} bytes of data; expected exactly {expected}")
  return shape, fortran_order, dtype, offset

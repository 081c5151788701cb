"""Mutation fuzzing of the data readers (`srh_jax.data.readers`).

Small valid files of every format the readers take (PFM in both byte orders and channel counts,
KITTI 16-bit PNG, colour PNG and JPEG images (baseline, and progressive with restart intervals),
a mask PNG, calib.txt, .npy) are mutated: cut short, padded, bit-flipped where the format can
notice (PNG is checksummed throughout; PFM and .npy headers are checked against the file's
length), written with CRLF or lone-CR line ends, and given hostile edits: forged sizes (PFM,
.npy shapes, a PNG's IHDR with its checksum fixed, a JPEG's frame header), a PNG chunk length
set at random, PNG animation and unknown critical chunks, a JPEG scan cut before its EOI marker
or padded, misspelt calib.txt keys, NaN scales, colour where grey is due, complex dtypes ... Each
mutated file must read to the same result as its original or raise `readers.FormatError` naming
the file; a file that no longer holds the original (a forged header) must raise.

Edits a reader cannot detect are left out: bit flips in PFM, .npy or JPEG pixel data and in
calib.txt values, the byte-order character of an .npy header, cuts of calib.txt, each of which
makes another valid file; a JPEG frame size changed within the same grid of MCUs (the scan
holds the same blocks, the decoder crops to the size); a PNG IHDR whose width and height both
change so that the scanlines' byte count stays the same.

Prints the counts: same result / clean named errors / other exceptions / silently wrong results.

Run:
  .venv/bin/python -m tests.fuzz_readers --cases=1343 --seed=0
"""

import dataclasses
import os
import re
import tempfile
import zlib

from absl import app
from absl import flags
import cv2
import numpy as np

from srh_jax.data import readers

_CASES = flags.DEFINE_integer("cases", 1343, "Number of mutated files.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the mutations.")

OUTCOMES = ("same", "named_error", "other_exception", "silently_wrong")

DISPARITY = np.array([[1.5, 2.0, np.inf, 0.25], [4.0, -5.25, 6.0, 7.5], [8.0, 9.0, 10.5, 11.0]],
                     np.float32)
_CALIB = ("cam0=[700 0 300; 0 700 200; 0 0 1]\ncam1=[700 0 310; 0 700 200; 0 0 1]\ndoffs=10\n"
          "baseline=100.5\nwidth=600\nheight=400\nndisp=64\n")
CALIB_FIELDS = ("focal_length", "baseline", "doffs", "ndisp")


@dataclasses.dataclass(frozen=True)
class Original:
  """A valid file: its name, bytes and reader, and what a flip may touch.

  flip_range: (start, stop) of the bytes where a bit flip must be noticed or ignored, or None.
  keep: byte offsets excluded from flips (a flip there makes another valid file).
  """
  name: str
  data: bytes
  read: object
  flip_range: tuple | None = None
  keep: tuple = ()


@dataclasses.dataclass(frozen=True)
class Case:
  """A mutated file; `expected` is the original's result, or None when it must raise."""
  name: str
  data: bytes
  read: object
  expected: object
  mutation: str


def _pfm(array, big_endian, sep=b"\n"):
  magic = b"PF" if array.ndim == 3 else b"Pf"
  header = sep.join([magic, b"%d %d" % (array.shape[1], array.shape[0]),
                     b"1.0" if big_endian else b"-1.0"]) + sep
  return header, np.flipud(array).astype(">f4" if big_endian else "<f4").tobytes()


def _png(array):
  return cv2.imencode(".png", array)[1].tobytes()


def _npy(array):
  header = np.lib.format.header_data_from_array_1_0(array)
  with tempfile.TemporaryFile() as f:
    np.lib.format.write_array_header_1_0(f, header)
    f.seek(0)
    head = f.read()
  return head, array.tobytes()


def _read_calib(path):
  calib = readers.read_calib(path)
  return tuple(calib[k] for k in CALIB_FIELDS)


def originals():
  """The valid files the corpus mutates, with their readers."""
  rng = np.random.default_rng(1234)
  colour = rng.integers(0, 256, (12, 16, 3), np.uint8)
  kitti = rng.integers(0, 65536, (5, 7), np.uint16)
  files = []
  for channels in (1, 3):
    array = DISPARITY if channels == 1 else np.stack([DISPARITY, DISPARITY + 1, -DISPARITY], -1)
    for big_endian in (False, True):
      head, body = _pfm(array, big_endian)
      files.append(Original(f"c{channels}_{'be' if big_endian else 'le'}.pfm", head + body,
                            readers.read_pfm, (0, len(head))))
  for name, read, array in (("kitti.png", readers.read_kitti_disparity, kitti),
                            ("colour.png", readers.read_image, colour),
                            ("mask.png", readers.read_mask, np.where(colour[..., 0] > 127, 255, 0)
                             .astype(np.uint8))):
    data = _png(array)
    files.append(Original(name, data, read, (8, len(data))))
  files.append(Original("colour.jpg", cv2.imencode(".jpg", colour)[1].tobytes(), readers.read_image))
  files.append(Original("progressive.jpg", cv2.imencode(".jpg", colour, [
      cv2.IMWRITE_JPEG_PROGRESSIVE, 1, cv2.IMWRITE_JPEG_RST_INTERVAL, 1])[1].tobytes(),
                        readers.read_image))
  head, body = _npy(DISPARITY)
  files.append(Original("disparity.npy", head + body, readers.read_disparity, (0, len(head)),
                        keep=(head.index(b"<f4"),)))
  files.append(Original("calib.txt", _CALIB.encode(), _read_calib))
  return files


def _chunk(kind, payload):
  return (len(payload).to_bytes(4, "big") + kind + payload +
          zlib.crc32(kind + payload).to_bytes(4, "big"))


def _png_with_ihdr(width, height, depth, colour_type, body=b""):
  ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([depth, colour_type, 0, 0, 0])
  return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", body) + _chunk(b"IEND", b"")


def _png_resized(data, width, height):
  """`data` with the IHDR's size replaced and its checksum fixed."""
  ihdr = b"IHDR" + width.to_bytes(4, "big") + height.to_bytes(4, "big") + data[24:29]
  return data[:12] + ihdr + zlib.crc32(ihdr).to_bytes(4, "big") + data[33:]


def _png_chunks(data):
  """Offsets of a PNG's chunks after the signature."""
  offsets, pos = [], 8
  while pos + 12 <= len(data):
    offsets.append(pos)
    pos += 12 + int.from_bytes(data[pos:pos + 4], "big")
  return offsets


def _jpeg_segment(data, markers):
  """Offset of a JPEG's first segment whose marker is in `markers`."""
  pos = 2
  while data[pos + 1] not in markers:
    pos += 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
  return pos


def _jpeg_last_scan(data):
  """Offset of the entropy-coded data of a JPEG's last scan."""
  sos = data.rindex(b"\xff\xda")
  return sos + 2 + int.from_bytes(data[sos + 2:sos + 4], "big")


def _jpeg_resized(data, width, height):
  sof = _jpeg_segment(data, (0xC0, 0xC2))
  return data[:sof + 5] + height.to_bytes(2, "big") + width.to_bytes(2, "big") + data[sof + 9:]


def _pfm_line_ends(f):
  """(header, body) of a PFM original, and its header with CR LF and with lone CR line ends."""
  head, body = f.data[:f.flip_range[1]], f.data[f.flip_range[1]:]
  return head, body, head.replace(b"\n", b"\r\n"), head.replace(b"\n", b"\r")


def _forged(files):
  """Hostile edits whose file no longer holds the original: each must raise."""
  by_name = {f.name: f for f in files}
  forged = []
  for f in files:
    if f.name.endswith(".pfm"):
      head = f.data[:f.flip_range[1]]
      body = f.data[len(head):]
      scale = b"1.0" if "_be" in f.name else b"-1.0"
      for bad in (b"nan", b"inf", b"-inf", b"1e400", b"-1e400", b"0", b"-0.0", b"+1.0", b"-2.0",
                  b"0.5"):
        forged.append((f, head.replace(scale, bad) + body, f"scale {bad.decode()}"))
      forged += [(f, head + b"\n" + body, "extra blank line"),
                 (f, head[:-1] + b"\r\n\n" + body, "CRLF plus blank line"),
                 (f, head + body + b"\0" * 4, "extra float"),
                 (f, head.replace(b"4 3", b"3 4") + body[:-4], "size edit, data cut"),
                 (f, head.replace(b"4 3", b"100000 100000") + body, "huge size"),
                 (f, head.replace(b"P", b"p", 1) + body, "magic case")]
      _, _, crlf, cr = _pfm_line_ends(f)
      lf_first = b"\n" + body[1:]  # data whose first byte is LF: a CR header's CR LF is no line end
      forged += [(f, crlf + body[:-1], "CRLF header, data one byte short"),
                 (f, cr + body + b"\0", "CR header, one byte more"),
                 (f, cr + lf_first + b"\0", "CR header, LF-first data, one byte more"),
                 (f, cr + lf_first[:-1], "CR header, LF-first data, one byte short"),
                 (f, head.replace(b"\n", b"\r\n", 1) + body, "mixed line ends")]
  colour16 = np.zeros((4, 5, 3), np.uint16)
  colour16[...] = (1000, 2000, 3000)
  kitti, mask, image = by_name["kitti.png"], by_name["mask.png"], by_name["colour.png"]
  forged += [(kitti, _png(colour16), "16-bit colour PNG"),
             (kitti, _png(np.zeros((4, 5), np.uint8)), "8-bit grey PNG"),
             (kitti, _png(np.zeros((4, 5, 4), np.uint16)), "16-bit colour + alpha PNG"),
             (kitti, by_name["colour.jpg"].data, "a JPEG"),
             (mask, _png(np.full((4, 5, 3), (255, 0, 0), np.uint8)), "colour mask"),
             (mask, _png(np.zeros((4, 5), np.uint16)), "16-bit mask"),
             (image, _png(np.zeros((4, 5), np.uint16)), "16-bit image")]
  for target in (kitti, mask, image):
    forged.append((target, _png_with_ihdr(100000, 100000, 8, 0, zlib.compress(b"\0" * 64)),
                   "IHDR claims 100000x100000"))
    forged.append((target, _png_with_ihdr(0, 10, 8, 0), "IHDR claims width 0"))
    data = target.data
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    for w, h in ((width, height - 1), (width, height + 1), (width - 1, height),
                 (width + 1, height)):
      forged.append((target, _png_resized(data, w, h), f"IHDR size {w}x{h}, checksum fixed"))
    idat = data.index(b"IDAT") - 4
    for length in (0x7FFFFFF0, 0xFFFFFFFF):
      forged.append((target, data[:33] + length.to_bytes(4, "big") + b"tEXt" + data[33:],
                     f"tEXt chunk claims {length} bytes"))
    for kind, body in ((b"acTL", (2).to_bytes(4, "big") + bytes(4)), (b"fcTL", bytes(26)),
                       (b"fdAT", bytes(8)), (b"ABCD", b"")):
      forged.append((target, data[:idat] + _chunk(kind, body) + data[idat:],
                     f"{kind.decode()} chunk before IDAT"))
    forged.append((target, data[:data.rindex(b"IEND") - 4], "IEND removed"))
  for jpeg in (by_name["colour.jpg"], by_name["progressive.jpg"]):
    data, scan = jpeg.data, _jpeg_last_scan(jpeg.data)
    forged += [(jpeg, _jpeg_resized(data, 16384, 16384), "SOF size 16384x16384"),
               (jpeg, _jpeg_resized(data, 65535, 65535), "SOF size 65535x65535"),
               (jpeg, _jpeg_resized(data, 16, 28), "SOF size 16x28"),
               (jpeg, _jpeg_resized(data, 17, 12), "SOF size 17x12"),
               (jpeg, data[:(scan + len(data)) // 2] + b"\xff\xd9", "scan cut at its middle"),
               (jpeg, data[:-3] + b"\xff\xd9", "scan's last byte cut"),
               (jpeg, data[:-2] + b"\x00" + data[-2:], "scan padded with one byte")]
  npy = by_name["disparity.npy"]
  for array, what in ((np.zeros((3, 4), np.complex64), "complex"),
                      (np.zeros((3, 4), bool), "bool"), (np.zeros((3, 4, 1), np.float32), "3-D"),
                      (np.zeros((3, 4), [("a", "<f4")]), "structured"),
                      (np.zeros((3, 4), "<U1"), "unicode")):
    forged.append((npy, b"".join(_npy(array)), f"{what} dtype"))
  head, body = _npy(DISPARITY)
  forged += [(npy, head.replace(b"(3, 4)", b"(100000, 100000)") + body, "huge shape"),
             (npy, head.replace(b"(3, 4)", b"(4, 4)") + body, "shape beyond the data"),
             (npy, head + body + b"\0" * 4, "extra element"),
             (npy, head.replace(b"'<f4'", b"'|O' ") + body, "object dtype"),
             (npy, head.replace(b"(3, 4)", b"(-3, -4)") + body, "negative shape")]
  for shape in ("(0, 2**70)", "(True, 12)", "(3, True, 4)", "(0, 1180591620717411303424)"):
    header = _npy_header(f"{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}")
    forged.append((npy, header + body, f"shape {shape}"))
  calib = by_name["calib.txt"]
  for old, new in (("baseline=100.5", "baseline=nan"), ("baseline=100.5", "baseline=-100.5"),
                   ("baseline=100.5", "baseline=0"), ("baseline=100.5", "baseline=inf"),
                   ("[700 0 300", "[0 0 300"), ("[700 0 300", "[nan 0 300"),
                   ("cam0=[700 0 300; 0 700 200; 0 0 1]", "cam0=[100]"),
                   ("cam0=[700 0 300; 0 700 200; 0 0 1]", "cam0=700"),
                   ("doffs=10", "doffs=nan"), ("ndisp=64", "ndisp=-1"), ("ndisp=64", "ndisp=6.4"),
                   ("ndisp=64", "ndisp=64\nndisp=128"), ("baseline=100.5\n", ""),
                   ("cam0=[700 0 300; 0 700 200; 0 0 1]\n", ""), ("doffs=10", "doffs=\xff"),
                   ("doffs=10\n", ""), ("ndisp=64", "ndisp=" + "9" * 400),
                   ("width=600", "width=" + "9" * 400),
                   ("baseline=100.5", "baseline=1" + "0" * 400),
                   ("width=600", "width=0"), ("height=400", "height=4e2"),
                   ("width=600", "width=6_00"), ("ndisp=64", "ndisp=\u0666\u0664"),
                   ("cam1=[700 0 310", "cam1=[700 0 nan"), ("ndisp=64", "focal=700"),
                   ("ndisp=64", "ndisp=64\nisint=2")):
    text = _CALIB.replace(old, new)
    forged.append((calib, text.encode("latin-1" if "\xff" in new else "utf-8"),
                   f"calib {new[:20]!r}"))
  for key in ("doffs", "baseline", "cam0"):
    for typo in (key.capitalize(), key[:-1], key.upper()):
      forged.append((calib, _CALIB.replace(key + "=", typo + "=").encode(), f"calib key {typo}"))
  return forged


def _npy_header(text):
  header = text.encode()
  header += b" " * (-(len(header) + 11) % 64) + b"\n"
  return b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header


def _random_mutation(f, rng):
  """One mutation of `f` that must be noticed or leave the result as it was."""
  kinds = ["truncate", "append"] if f.name != "calib.txt" else ["append", "crlf", "key"]
  if f.flip_range is not None:
    kinds += ["flip"] * 2
  if f.name.endswith(".pfm"):
    kinds += ["crlf", "cr", "crlf_cut"]
  if f.name.endswith(".png"):
    kinds += ["length", "ihdr"]
  if f.name.endswith(".jpg"):
    kinds += ["scan_cut", "scan_pad", "sof"]
  kind = kinds[rng.integers(len(kinds))]
  data = f.data
  if kind == "truncate":
    cut = int(rng.integers(len(data)))
    return data[:cut], f"truncated to {cut} of {len(data)} bytes"
  if kind == "append":
    extra = rng.integers(0, 256, int(rng.integers(1, 17)), np.uint8).tobytes()
    return data + extra, f"{len(extra)} bytes appended"
  if kind == "crlf":
    end = f.flip_range[1] if f.flip_range else len(data)
    return data[:end].replace(b"\n", b"\r\n") + data[end:], "CRLF line ends"
  if kind == "cr":
    head, body, _, cr = _pfm_line_ends(f)
    return cr + body, "lone-CR line ends"
  if kind == "crlf_cut":
    _, body, crlf, _ = _pfm_line_ends(f)
    cut = int(rng.integers(1, 5))
    return crlf + body[:-cut], f"CRLF header, data {cut} bytes short"
  if kind == "key":
    lines = data.decode().split("\n")
    i = int(rng.integers(len(lines) - 1))
    key, value = lines[i].split("=", 1)
    j = int(rng.integers(len(key) - 1))
    typo = [key.capitalize(), key.upper(), key[:-1], key + "s", key[:j] + key[j + 1] + key[j] +
            key[j + 2:]][rng.integers(5)]
    lines[i] = f"{typo}={value}"
    return "\n".join(lines).encode(), f"key {key} misspelt {typo}"
  if kind == "length":
    chunks = _png_chunks(data)
    pos, length = chunks[rng.integers(len(chunks))], int(rng.integers(0, 1 << 32))
    return (data[:pos] + length.to_bytes(4, "big") + data[pos + 4:],
            f"length of the chunk at byte {pos} set to {length}")
  if kind == "ihdr":  # one of the two changed: the scanlines' byte count changes with it
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    size = [width, height]
    size[rng.integers(2)] = int(rng.integers(1, 2 * max(size)))
    return _png_resized(data, *size), f"IHDR size {size[0]}x{size[1]}, checksum fixed"
  if kind == "scan_cut":
    cut = int(rng.integers(_jpeg_last_scan(data), len(data) - 2))
    return data[:cut] + b"\xff\xd9", f"scan cut at byte {cut} of {len(data)}, EOI kept"
  if kind == "scan_pad":
    extra = rng.integers(0, 255, int(rng.integers(1, 17)), np.uint8).tobytes()  # no FF: no marker
    return data[:-2] + extra + data[-2:], f"scan padded with {len(extra)} bytes before EOI"
  if kind == "sof":  # a different grid of 16x16 MCUs (the originals are 4:2:0): other blocks
    size = [int.from_bytes(data[p:p + 2], "big")
            for p in (_jpeg_segment(data, (0xC0, 0xC2)) + o for o in (7, 5))]
    axis = int(rng.integers(2))
    size[axis] = -(-size[axis] // 16) * 16 + int(rng.integers(1, 65))
    return _jpeg_resized(data, *size), f"SOF size {size[0]}x{size[1]}"
  start, stop = f.flip_range
  while True:
    pos = int(rng.integers(start, stop))
    if pos not in f.keep:
      break
  bit = int(rng.integers(8))
  flipped = bytearray(data)
  flipped[pos] ^= 1 << bit
  return bytes(flipped), f"bit {bit} of byte {pos} flipped"


def corpus(count, seed):
  """`count` mutated files: every forged edit once, then seeded random mutations.

  Args:
    count: number of cases (at least the number of forged edits).
    seed: seed of the random mutations.

  Returns:
    list of `Case`, `expected` read from the unmutated originals (in a temporary directory).
  """
  files = originals()
  expected = {}
  with tempfile.TemporaryDirectory() as tmp:
    for f in files:
      path = os.path.join(tmp, f.name)
      with open(path, "wb") as out:
        out.write(f.data)
      expected[f.name] = f.read(path)
  cases = [Case(f.name, data, f.read, None, what) for f, data, what in _forged(files)]
  rng = np.random.default_rng(seed)
  while len(cases) < count:
    f = files[len(cases) % len(files)]
    data, what = _random_mutation(f, rng)
    cases.append(Case(f.name, data, f.read, expected[f.name], what))
  return cases[:count]


def _equal(a, b):
  if isinstance(a, tuple):
    return isinstance(b, tuple) and len(a) == len(b) and all(map(_equal, a, b))
  if isinstance(a, np.ndarray):
    return (isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and
            np.array_equal(a, b, equal_nan=True))
  return a == b


def outcome(case, directory):
  """Writes `case` under `directory`, reads it, and returns (one of OUTCOMES, detail)."""
  path = os.path.join(directory, case.name)
  with open(path, "wb") as f:
    f.write(case.data)
  try:
    result = case.read(path)
  except readers.FormatError as e:
    if path in str(e):
      return "named_error", str(e)
    return "other_exception", f"FormatError without the path: {e}"
  except Exception as e:  # pylint: disable=broad-except  (counting them is the point)
    return "other_exception", f"{type(e).__name__}: {e}"
  if case.expected is not None and _equal(result, case.expected):
    return "same", ""
  return "silently_wrong", "read without an error" + (
      "" if case.expected is None else " to a different result")


def run(cases):
  """Returns {outcome: count} and the cases that were neither the same nor a named error."""
  counts = dict.fromkeys(OUTCOMES, 0)
  failures = []
  with tempfile.TemporaryDirectory() as tmp:
    for case in cases:
      result, detail = outcome(case, tmp)
      counts[result] += 1
      if result in ("other_exception", "silently_wrong"):
        failures.append((case.name, case.mutation, result, re.sub(re.escape(tmp), "", detail)))
  return counts, failures


def main(argv):
  del argv
  # libpng's and libjpeg's own complaints about the mutated files would drown the counts.
  cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
  cases = corpus(_CASES.value, _SEED.value)
  counts, failures = run(cases)
  print(f"{len(cases)} mutated files (seed {_SEED.value}) through the readers:")
  print(" / ".join(f"{counts[k]} {k.replace('_', ' ')}" for k in OUTCOMES))
  for failure in failures:
    print("  ", *failure)


if __name__ == "__main__":
  app.run(main)

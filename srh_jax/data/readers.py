"""Readers and writers for the file formats stereo datasets use.

Formats:
  * PFM: float32 images, 1 (`Pf`) or 3 (`PF`) channels, either byte order, rows stored
    bottom-to-top. Scene Flow, Middlebury and ETH3D store disparity in it; +inf marks pixels
    without ground truth.
  * KITTI disparity: uint16 PNG holding round(d * 256), 0 = no ground truth.
  * 8-bit PNG/JPEG images, grey or colour (other formats OpenCV reads are handed to it).
  * .npy disparities of real numbers; Middlebury / ETH3D calib.txt.

Every reader takes a str, bytes or os.PathLike path and raises `FileNotFoundError` for a
missing file and `FormatError` (a `ValueError`) naming the file and saying what was expected for
anything else: a read that fails, and whatever a hostile file makes numpy or OpenCV raise, are
wrapped in one too. The checks run before anything is decoded or allocated (`headers` holds them,
one function per format), so a truncated, padded, forged or wrong-format file is an error, never
a silently different array.

Example:
  disparity, valid = readers.read_disparity("FlyingThings3D/disparity/TRAIN/A/0000/left/0006.pfm")
"""

import difflib
import functools
import math
import os
import re

import cv2
import numpy as np

from srh_jax.data import headers

FormatError = headers.FormatError
MAX_PIXELS = headers.MAX_PIXELS


def _reader(read):
  """Makes `read(path)` take any path and name the file in whatever a hostile file raises."""
  @functools.wraps(read)
  def wrapped(path):
    path = os.fsdecode(path)
    try:
      return read(path)
    except (FormatError, FileNotFoundError):
      raise
    except (ValueError, TypeError, OverflowError, MemoryError, OSError, cv2.error) as e:
      raise FormatError(f"{path}: cannot be read ({type(e).__name__}: {e})") from e
  return wrapped


def _read_bytes(path):
  if not os.path.isfile(path):
    raise FileNotFoundError(f"No such file: {path}")
  try:
    with open(path, "rb") as f:
      return f.read()
  except FileNotFoundError:
    raise
  except OSError as e:
    raise FormatError(f"{path}: cannot be read ({e.strerror or e})") from e


@_reader
def read_pfm(path):
  """Reads a PFM image.

  Args:
    path: file path.

  Returns:
    float32 array (H, W) for a 1-channel file or (H, W, 3) in RGB order for a 3-channel one,
    top row first, values (inf included) as stored.
  """
  data = _read_bytes(path)
  channels, height, width, little_endian, offset = headers.pfm(path, data)
  image = np.frombuffer(data, "<f4" if little_endian else ">f4", offset=offset)
  image = np.flipud(image.reshape((height, width, channels)))
  return np.ascontiguousarray(image[..., 0] if channels == 1 else image, np.float32)


def write_pfm(path, array, *, little_endian=True):
  """Writes a PFM image.

  Args:
    path: file path (conventionally ending in .pfm).
    array: (H, W) or (H, W, 1) array for a 1-channel file, (H, W, 3) in RGB order for a 3-channel
      one; converted to float32; inf and nan are kept.
    little_endian: byte order of the data (OpenCV and most writers use little-endian).
  """
  path = os.fsdecode(path)
  array = np.asarray(array, np.float32)
  if array.ndim == 3 and array.shape[-1] == 1:
    array = array[..., 0]
  if not (array.ndim == 2 or (array.ndim == 3 and array.shape[-1] == 3)):
    raise ValueError(
        f"write_pfm({path}): expected an (H, W) or (H, W, 3) array, got shape {array.shape}")
  magic = b"PF" if array.ndim == 3 else b"Pf"
  height, width = array.shape[:2]
  with open(path, "wb") as f:
    f.write(b"%s\n%d %d\n%s\n" % (magic, width, height, b"-1.0" if little_endian else b"1.0"))
    f.write(np.flipud(array).astype("<f4" if little_endian else ">f4").tobytes())


def _decode_image(path):
  """Reads an image file after the checks its format allows.

  Args:
    path: file path.

  Returns:
    (array as OpenCV decodes it unchanged: (H, W) or (H, W, C) in BGR(A) order, the PNG header
    (width, height, bit_depth, colour_type) or None for other formats).
  """
  data = _read_bytes(path)
  png, size = None, None
  if data.startswith(headers.PNG_SIGNATURE):
    png = headers.png(path, data)
    size = png[:2]
  elif data.startswith(headers.JPEG_SIGNATURE):
    size = headers.jpeg(path, data)
  try:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
  except cv2.error as e:
    raise FormatError(f"{path}: OpenCV cannot decode this image ({e.err})") from None
  if image is None:
    raise FormatError(f"{path}: not a readable image (truncated or wrong format)")
  if size is not None and image.shape[1::-1] != size:
    raise FormatError(f"{path}: decoded {image.shape[1]}x{image.shape[0]}, the header says "
                      f"{size[0]}x{size[1]}")
  return image, png


@_reader
def read_kitti_disparity(path):
  """Reads a KITTI disparity PNG.

  Args:
    path: file path of a uint16 PNG holding round(d * 256), 0 for pixels without ground truth.

  Returns:
    (disparity float32 (H, W) with 0 where invalid, valid bool (H, W)).
  """
  raw, png = _decode_image(path)
  # From the header, not the decoded array: OpenCV can turn colour into grey on the way.
  if png is None or png[2:] != (16, 0):
    found = "not a PNG" if png is None else f"a {png[2]}-bit PNG of colour type {png[3]}"
    raise FormatError(f"{path}: a KITTI disparity map is a 1-channel 16-bit PNG (colour type "
                      f"0), this file is {found}")
  valid = raw > 0
  return raw.astype(np.float32) / 256.0, valid


def write_kitti_disparity(path, disparity, valid=None):
  """Writes a KITTI disparity PNG the way the KITTI devkit does.

  Args:
    path: file path ending in .png.
    disparity: (H, W) disparities in [0, 65535 / 256] (about 256 px).
    valid: optional bool (H, W); False pixels are stored as 0 (no ground truth). Defaults to
      the finite pixels.

  Raises:
    ValueError: a valid disparity is negative or too large for the 16-bit encoding.
  """
  path = os.fsdecode(path)
  disparity = np.asarray(disparity, np.float64)
  if disparity.ndim != 2:
    raise ValueError(
        f"write_kitti_disparity({path}): expected an (H, W) disparity, got {disparity.shape}")
  valid = np.isfinite(disparity) if valid is None else np.asarray(valid,
                                                                  bool) & np.isfinite(disparity)
  if valid.shape != disparity.shape:
    raise ValueError(
        f"write_kitti_disparity({path}): valid {valid.shape} != disparity {disparity.shape}")
  values = disparity[valid]
  if values.size and (values.min() < 0 or np.round(values.max() * 256) > 65535):
    raise ValueError(
        f"write_kitti_disparity({path}): valid disparities must lie in [0, 65535 / 256] to fit the "
        f"16-bit encoding, got [{values.min()}, {values.max()}]")
  # A valid pixel is never stored as 0, which would read back as "no ground truth".
  raw = np.zeros(disparity.shape, np.uint16)
  raw[valid] = np.maximum(np.round(values * 256), 1).astype(np.uint16)
  if not cv2.imwrite(path, raw):
    raise OSError(f"write_kitti_disparity: could not write {path}")


@_reader
def read_disparity(path):
  """Reads a disparity map in any of the supported formats, chosen by extension.

  Args:
    path: a .pfm (Scene Flow, Middlebury, ETH3D; non-finite = no ground truth), .png (KITTI
      16-bit encoding) or .npy ((H, W) array of real numbers; non-finite = no ground truth) file.

  Returns:
    (disparity float32 (H, W) with 0 where invalid, valid bool (H, W)).
  """
  ext = os.path.splitext(path)[1].lower()
  if ext == ".pfm":
    disparity = read_pfm(path)
    if disparity.ndim == 3:
      # Some writers store a disparity as three identical channels.
      disparity = disparity[..., 0]
  elif ext == ".png":
    return read_kitti_disparity(path)
  elif ext == ".npy":
    data = _read_bytes(path)
    shape, fortran_order, dtype, offset = headers.npy(path, data)
    if len(shape) != 2 or 0 in shape:
      raise FormatError(f"{path}: expected an (H, W) disparity array, got shape {shape}")
    disparity = np.frombuffer(data, dtype, offset=offset).reshape(
        shape, order="F" if fortran_order else "C").astype(np.float32)
  else:
    raise FormatError(f"{path}: unknown disparity format {ext!r}; expected .pfm, .png or .npy")
  valid = np.isfinite(disparity)
  return np.where(valid, disparity, 0).astype(np.float32), valid


@_reader
def read_image(path):
  """Reads an 8-bit PNG or JPEG image as RGB.

  Args:
    path: file path; grey, grey + alpha, colour and colour + alpha images are accepted.

  Returns:
    uint8 array (H, W, 3) in RGB order (grey images are repeated over the channels).
  """
  image, _ = _decode_image(path)
  if image.dtype != np.uint8:
    raise FormatError(f"{path}: expected an 8-bit image, got {image.dtype}")
  if image.ndim == 2:
    return np.repeat(image[..., None], 3, axis=-1)
  # OpenCV returns colour images in BGR(A) order.
  if image.shape[-1] == 3:
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
  if image.shape[-1] == 4:
    return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
  raise FormatError(f"{path}: unexpected channel count {image.shape[-1]}; expected 1, 3 or 4")


@_reader
def read_mask(path):
  """Reads an 8-bit single-channel mask PNG (e.g. Middlebury's mask0nocc.png).

  Args:
    path: file path.

  Returns:
    uint8 array (H, W) of the stored values.
  """
  mask, _ = _decode_image(path)
  if mask.dtype != np.uint8 or mask.ndim != 2:
    raise FormatError(f"{path}: expected a 1-channel 8-bit mask, this file decodes to "
                      f"{mask.dtype} with shape {mask.shape}")
  return mask


# calib.txt's keys (Middlebury 2014 and MiddEval3, ETH3D): what each value must be, as
# (integer, the value it must exceed or None). cam0, baseline and doffs are what depth needs.
_CALIB_REQUIRED = ("cam0", "baseline", "doffs")
_CALIB_KEYS = {"cam0": None, "cam1": None, "doffs": (False, None), "baseline": (False, 0),
               "width": (True, 0), "height": (True, 0), "ndisp": (True, -1), "isint": (True, -1),
               "vmin": (False, None), "vmax": (False, None), "dyavg": (False, None),
               "dymax": (False, None)}
_INTEGER = re.compile(r"\d{1,9}", re.ASCII)
_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?", re.ASCII)


def _calib_number(path, key, text, integer=False, minimum=None):
  """`text` as a finite number (an integer of at most 9 digits), above `minimum` when given."""
  value = None
  if (_INTEGER if integer else _NUMBER).fullmatch(text):
    value = int(text) if integer else float(text)
  if value is None or not math.isfinite(value) or (minimum is not None and value <= minimum):
    expected = "an integer of at most 9 digits" if integer else "a finite number"
    expected += "" if minimum is None else f" above {minimum}"
    shown = repr(text) if len(text) <= 40 else repr(text[:40]) + "..."
    raise FormatError(f"{path}: {key}={shown}; expected {expected}")
  return value


def _calib_matrix(path, key, text):
  """The nine entries of `[f 0 cx; 0 f cy; 0 0 1]`, the focal length finite and above 0."""
  entries = text[1:-1].replace(";", " ").split()
  if len(entries) != 9 or not (text.startswith("[") and text.endswith("]")):
    raise FormatError(f"{path}: {key}={text[:60]!r}; expected a 3x3 matrix "
                      f"[f 0 cx; 0 f cy; 0 0 1]")
  return ([_calib_number(path, f"{key} focal length", entries[0], minimum=0)] +
          [_calib_number(path, f"{key} entry", value) for value in entries[1:]])


@_reader
def read_calib(path):
  """Reads a Middlebury / ETH3D calib.txt.

  Args:
    path: file path of `key=value` lines, e.g. `cam0=[f 0 cx; 0 f cy; 0 0 1]`, `doffs=0`,
      `baseline=193.001` (mm), `ndisp=280`. cam0, baseline and doffs are required; the other
      keys the datasets write (cam1, width, height, ndisp, isint, vmin, vmax, dyavg, dymax) are
      checked when present; any other key, or one twice, is an error.

  Returns:
    dict with "focal_length" (px, from cam0; > 0), "baseline" (mm; > 0), "doffs" (px) as
    floats, "ndisp" as int (>= 0; 0 when absent), and every raw entry under its own key as a
    string.
  """
  try:
    text = _read_bytes(path).decode("utf-8")
  except UnicodeDecodeError as e:
    raise FormatError(f"{path}: not a text file (byte {e.start} is not UTF-8); expected "
                      f"key=value lines") from None
  raw = {}
  for line_number, line in enumerate(text.split("\n"), 1):
    line = line.strip()
    if not line:
      continue
    if "=" not in line:
      raise FormatError(f"{path}:{line_number}: expected key=value, got {line[:60]!r}")
    key, value = (part.strip() for part in line.split("=", 1))
    if key not in _CALIB_KEYS:
      near = difflib.get_close_matches(key.lower(), _CALIB_KEYS, n=1)
      raise FormatError(f"{path}:{line_number}: unknown key {key[:40]!r}"
                        f"{f' (did you mean {near[0]}?)' if near else ''}; expected "
                        f"{', '.join(_CALIB_KEYS)}")
    if key in raw:
      raise FormatError(f"{path}:{line_number}: {key} appears twice; expected one value per key")
    raw[key] = value
  missing = [k for k in _CALIB_REQUIRED if k not in raw]
  if missing:
    raise FormatError(f"{path}: missing calibration entries {missing}")
  numbers = {}
  for key, value in raw.items():
    if _CALIB_KEYS[key] is None:
      numbers[key] = _calib_matrix(path, key, value)
    else:
      numbers[key] = _calib_number(path, key, value, *_CALIB_KEYS[key])
  if numbers.get("isint", 0) > 1:
    raise FormatError(f"{path}: isint={raw['isint']!r}; expected 0 or 1")
  calib = {"focal_length": numbers["cam0"][0], "baseline": numbers["baseline"],
           "doffs": numbers["doffs"], "ndisp": numbers.get("ndisp", 0)}
  return {**raw, **calib}

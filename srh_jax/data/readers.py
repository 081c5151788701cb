"""Readers and writers for the file formats stereo datasets use.

Formats:
  * PFM: float32 images, 1 (`Pf`) or 3 (`PF`) channels, either byte order, rows stored
    bottom-to-top. Scene Flow, Middlebury and ETH3D store disparity in it; +inf marks pixels
    without ground truth.
  * KITTI disparity: uint16 PNG holding round(d * 256), 0 = no ground truth.
  * 8-bit PNG/JPEG images, grey or colour (other formats OpenCV reads are handed to it).
  * .npy disparities of real numbers; Middlebury / ETH3D calib.txt.

Every reader raises `FileNotFoundError` for a missing file and `FormatError` (a `ValueError`)
naming the file and saying what was expected for anything wrong with it. The checks run before
anything is decoded or allocated (`headers` holds them, one function per format), so a truncated,
padded, forged or wrong-format file is an error, never a silently different array.

Example:
  disparity, valid = io.read_disparity("FlyingThings3D/disparity/TRAIN/A/0000/left/0006.pfm")
"""

import math
import os

import cv2
import numpy as np

from srh_jax.data import headers

FormatError = headers.FormatError
MAX_PIXELS = headers.MAX_PIXELS


def _read_bytes(path):
  if not os.path.isfile(path):
    raise FileNotFoundError(f"No such file: {path}")
  with open(path, "rb") as f:
    return f.read()


def read_pfm(path):
  """Reads a PFM image.

  Args:
    path: file path.

  Returns:
    float32 array (H, W) for a 1-channel file or (H, W, 3) in RGB order for a 3-channel one,
    top row first, values (inf included) as stored.
  """
  path = os.fspath(path)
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
  path = os.fspath(path)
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


def read_kitti_disparity(path):
  """Reads a KITTI disparity PNG.

  Args:
    path: file path of a uint16 PNG holding round(d * 256), 0 for pixels without ground truth.

  Returns:
    (disparity float32 (H, W) with 0 where invalid, valid bool (H, W)).
  """
  path = os.fspath(path)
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
  path = os.fspath(path)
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


def read_disparity(path):
  """Reads a disparity map in any of the supported formats, chosen by extension.

  Args:
    path: a .pfm (Scene Flow, Middlebury, ETH3D; non-finite = no ground truth), .png (KITTI
      16-bit encoding) or .npy ((H, W) array of real numbers; non-finite = no ground truth) file.

  Returns:
    (disparity float32 (H, W) with 0 where invalid, valid bool (H, W)).
  """
  path = os.fspath(path)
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
    disparity = np.frombuffer(data, dtype, offset=offset).reshape(
        shape, order="F" if fortran_order else "C")
    if disparity.ndim != 2:
      raise FormatError(f"{path}: expected an (H, W) disparity array, got shape {disparity.shape}")
    disparity = disparity.astype(np.float32)
  else:
    raise FormatError(f"{path}: unknown disparity format {ext!r}; expected .pfm, .png or .npy")
  valid = np.isfinite(disparity)
  return np.where(valid, disparity, 0).astype(np.float32), valid


def read_image(path):
  """Reads an 8-bit PNG or JPEG image as RGB.

  Args:
    path: file path; grey, grey + alpha, colour and colour + alpha images are accepted.

  Returns:
    uint8 array (H, W, 3) in RGB order (grey images are repeated over the channels).
  """
  path = os.fspath(path)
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


def read_mask(path):
  """Reads an 8-bit single-channel mask PNG (e.g. Middlebury's mask0nocc.png).

  Args:
    path: file path.

  Returns:
    uint8 array (H, W) of the stored values.
  """
  path = os.fspath(path)
  mask, _ = _decode_image(path)
  if mask.dtype != np.uint8 or mask.ndim != 2:
    raise FormatError(f"{path}: expected a 1-channel 8-bit mask, this file decodes to "
                      f"{mask.dtype} with shape {mask.shape}")
  return mask


def _calib_number(path, key, text, kind=float, minimum=None):
  """`text` as a finite number of `kind`, above `minimum` when given, or a FormatError."""
  try:
    value = kind(text)
  except ValueError:
    value = None
  if value is None or not math.isfinite(value) or (minimum is not None and value <= minimum):
    expected = "a finite number" if minimum is None else f"a finite number above {minimum}"
    raise FormatError(f"{path}: {key}={text!r}; expected {expected}")
  return value


def read_calib(path):
  """Reads a Middlebury / ETH3D calib.txt.

  Args:
    path: file path of `key=value` lines, e.g. `cam0=[f 0 cx; 0 f cy; 0 0 1]`, `doffs=0`,
      `baseline=193.001` (mm), `ndisp=280`.

  Returns:
    dict with "focal_length" (px, from cam0; > 0), "baseline" (mm; > 0), "doffs" (px) as
    floats, "ndisp" as int (>= 0; 0 when absent), and every raw entry under its own key as a
    string.
  """
  path = os.fspath(path)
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
      raise FormatError(f"{path}:{line_number}: expected key=value, got {line!r}")
    key, value = (part.strip() for part in line.split("=", 1))
    if key in raw:
      raise FormatError(f"{path}:{line_number}: {key} appears twice; expected one value per key")
    raw[key] = value
  missing = [k for k in ("cam0", "baseline") if k not in raw]
  if missing:
    raise FormatError(f"{path}: missing calibration entries {missing}")
  cam0 = raw["cam0"].strip("[]").replace(";", " ").split()
  if len(cam0) != 9 or not raw["cam0"].startswith("["):
    raise FormatError(f"{path}: cam0={raw['cam0']!r}; expected a 3x3 matrix "
                      f"[f 0 cx; 0 f cy; 0 0 1]")
  for value in cam0[1:]:
    _calib_number(path, "cam0 entry", value)
  calib = {
      "focal_length": _calib_number(path, "cam0 focal length", cam0[0], minimum=0),
      "baseline": _calib_number(path, "baseline", raw["baseline"], minimum=0),
      "doffs": _calib_number(path, "doffs", raw.get("doffs", "0")),
      "ndisp": _calib_number(path, "ndisp", raw.get("ndisp", "0"), int, minimum=-1),
  }
  return {**raw, **calib}

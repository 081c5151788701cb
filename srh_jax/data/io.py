"""Readers and writers for the file formats stereo datasets use.

Formats (see DATA.md):
  * PFM: float32 images, 1 (`Pf`) or 3 (`PF`) channels, either byte order, rows stored
    bottom-to-top. Scene Flow, Middlebury and ETH3D store disparity in it; +inf marks pixels
    without ground truth.
  * KITTI disparity: uint16 PNG holding round(d * 256), 0 = no ground truth.
  * 8-bit PNG/JPEG images, grey or colour.

Every reader raises `FileNotFoundError` for a missing file and `FormatError` (a `ValueError`)
naming the file and what is wrong with it for a truncated or wrong-format one.

Example:
  disparity, valid = io.read_disparity("FlyingThings3D/disparity/TRAIN/A/0000/left/0006.pfm")
"""

import os

import cv2
import numpy as np

# The longest header PFM allows is three short lines; 256 bytes is ample.
_PFM_HEADER_BYTES = 256


class FormatError(ValueError):
  """A file exists but does not hold what its format promises."""


def _check_exists(path):
  if not os.path.isfile(path):
    raise FileNotFoundError(f"No such file: {path}")


def _parse_pfm_header(path):
  """Reads and checks a PFM header.

  Args:
    path: file path.

  Returns:
    (channels, height, width, little_endian, data_offset, standard_layout), the last True when
    the header has OpenCV's three-line layout.

  Raises:
    FormatError: the header is not PFM or the file is shorter than the header says.
  """
  with open(path, "rb") as f:
    head = f.read(_PFM_HEADER_BYTES)
  # The header is three whitespace-separated tokens after the magic; some writers put all four
  # on one line, so tokenise on whitespace rather than on lines.
  tokens = []
  pos = 0
  while len(tokens) < 4:
    while pos < len(head) and head[pos:pos + 1].isspace():
      pos += 1
    start = pos
    while pos < len(head) and not head[pos:pos + 1].isspace():
      pos += 1
    if start == pos:
      raise FormatError(f"{path}: not a PFM file (incomplete header {head[:40]!r})")
    tokens.append(head[start:pos])
  # Exactly one whitespace byte separates the header from the data.
  data_offset = pos + 1
  magic, width, height, scale = tokens
  if magic not in (b"PF", b"Pf"):
    raise FormatError(f"{path}: not a PFM file (starts with {head[:8]!r}, expected 'PF' or 'Pf')")
  try:
    width, height, scale = int(width), int(height), float(scale)
  except ValueError:
    raise FormatError(f"{path}: bad PFM header {b' '.join(tokens)!r}") from None
  if width <= 0 or height <= 0 or scale == 0:
    raise FormatError(
        f"{path}: bad PFM header {b' '.join(tokens)!r} (size and scale must be non-zero)")
  channels = 3 if magic == b"PF" else 1
  expected = data_offset + 4 * channels * width * height
  actual = os.path.getsize(path)
  if actual < expected:
    raise FormatError(
        f"{path}: truncated PFM file: a {width}x{height}x{channels} float32 image needs "
        f"{expected} bytes, the file has {actual}")
  standard_layout = head[:data_offset].count(b"\n") == 3 and head[2:3] == b"\n"
  return channels, height, width, scale < 0, data_offset, standard_layout


def read_pfm(path):
  """Reads a PFM image.

  Args:
    path: file path.

  Returns:
    float32 array (H, W) for a 1-channel file or (H, W, 3) in RGB order for a 3-channel one,
    top row first, values (inf included) as stored.
  """
  path = os.fspath(path)
  _check_exists(path)
  channels, height, width, little_endian, data_offset, standard_layout = _parse_pfm_header(path)
  image = cv2.imread(path, cv2.IMREAD_UNCHANGED) if standard_layout else None
  if image is None:
    # OpenCV rejects headers written on one line; the header has been checked above, so decode
    # the data directly.
    with open(path, "rb") as f:
      f.seek(data_offset)
      data = np.frombuffer(f.read(4 * channels * height * width), "<f4" if little_endian else ">f4")
    image = np.flipud(data.reshape((height, width, channels)))
    if channels == 1:
      image = image[..., 0]
  elif channels == 3:
    # OpenCV returns colour images in BGR order.
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
  if image.shape[:2] != (height, width):
    raise FormatError(
        f"{path}: decoded shape {image.shape} does not match the header {height}x{width}")
  return np.ascontiguousarray(image, dtype=np.float32)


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
  if little_endian:
    ok, encoded = cv2.imencode(".pfm",
                               cv2.cvtColor(array, cv2.COLOR_RGB2BGR) if array.ndim == 3 else array)
    if not ok:
      raise OSError(
          f"write_pfm: OpenCV could not encode an array of shape {array.shape} for {path}")
    with open(path, "wb") as f:
      f.write(encoded.tobytes())
    return
  # OpenCV writes only little-endian PFM.
  magic = b"PF" if array.ndim == 3 else b"Pf"
  height, width = array.shape[:2]
  with open(path, "wb") as f:
    f.write(b"%s\n%d %d\n1.0\n" % (magic, width, height))
    f.write(np.flipud(array).astype(">f4").tobytes())


def read_kitti_disparity(path):
  """Reads a KITTI disparity PNG.

  Args:
    path: file path of a uint16 PNG holding round(d * 256), 0 for pixels without ground truth.

  Returns:
    (disparity float32 (H, W) with 0 where invalid, valid bool (H, W)).
  """
  path = os.fspath(path)
  _check_exists(path)
  raw = cv2.imread(path, cv2.IMREAD_ANYDEPTH)
  if raw is None:
    raise FormatError(f"{path}: not a readable PNG (truncated or wrong format)")
  if raw.dtype != np.uint16 or raw.ndim != 2:
    raise FormatError(
        f"{path}: a KITTI disparity map is a 1-channel 16-bit PNG, this file decodes to "
        f"{raw.dtype} with shape {raw.shape}")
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
      16-bit encoding) or .npy ((H, W) array; non-finite = no ground truth) file.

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
    _check_exists(path)
    try:
      disparity = np.load(path)
    except ValueError as e:
      raise FormatError(f"{path}: not a readable .npy file ({e})") from None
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
  _check_exists(path)
  image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
  if image is None:
    raise FormatError(f"{path}: not a readable image (truncated or wrong format)")
  if image.dtype != np.uint8:
    raise FormatError(f"{path}: expected an 8-bit image, got {image.dtype}")
  if image.ndim == 2:
    return np.repeat(image[..., None], 3, axis=-1)
  # OpenCV returns colour images in BGR(A) order.
  if image.shape[-1] == 3:
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
  if image.shape[-1] == 4:
    return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
  raise FormatError(f"{path}: unexpected channel count {image.shape[-1]}")


def read_mask(path):
  """Reads an 8-bit single-channel mask PNG (e.g. Middlebury's mask0nocc.png).

  Args:
    path: file path.

  Returns:
    uint8 array (H, W) of the stored values.
  """
  path = os.fspath(path)
  _check_exists(path)
  mask = cv2.imread(path, cv2.IMREAD_UNCHANGED)
  if mask is None:
    raise FormatError(f"{path}: not a readable image (truncated or wrong format)")
  if mask.ndim == 3:
    mask = mask[..., 0]
  if mask.dtype != np.uint8:
    raise FormatError(f"{path}: expected an 8-bit mask, got {mask.dtype}")
  return mask


def read_calib(path):
  """Reads a Middlebury / ETH3D calib.txt.

  Args:
    path: file path of `key=value` lines, e.g. `cam0=[f 0 cx; 0 f cy; 0 0 1]`, `doffs=0`,
      `baseline=193.001` (mm), `ndisp=280`.

  Returns:
    dict with "focal_length" (px, from cam0), "baseline" (mm), "doffs" (px) as floats,
    "ndisp" as int (0 when absent), and every raw entry under its own key as a string.
  """
  path = os.fspath(path)
  _check_exists(path)
  raw = {}
  with open(path) as f:
    for line_number, line in enumerate(f, 1):
      line = line.strip()
      if not line:
        continue
      if "=" not in line:
        raise FormatError(f"{path}:{line_number}: expected key=value, got {line!r}")
      key, value = line.split("=", 1)
      raw[key.strip()] = value.strip()
  missing = [k for k in ("cam0", "baseline") if k not in raw]
  if missing:
    raise FormatError(f"{path}: missing calibration entries {missing}")
  try:
    cam0 = [float(v) for v in raw["cam0"].strip("[]").replace(";", " ").split()]
    calib = {
        "focal_length": cam0[0],
        "baseline": float(raw["baseline"]),
        "doffs": float(raw.get("doffs", 0.0)),
        "ndisp": int(raw.get("ndisp", 0)),
    }
  except (ValueError, IndexError):
    raise FormatError(
        f"{path}: cannot parse cam0={raw['cam0']!r} / baseline / doffs / ndisp") from None
  return {**raw, **calib}

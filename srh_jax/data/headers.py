"""The validation layer of the data readers: each format's structure, checked before decoding.

`readers` reads a file's bytes and hands them here first. Each function parses one format
strictly and checks what it claims against the file: the data's length (PFM, .npy, which hold
raw arrays); for the compressed formats a pixel limit, then the structure against the declared
image (PNG: every chunk's length and checksum, and the image data inflated, never past the
declared image's size, to exactly that size; JPEG: every marker segment, and every scan's
entropy-coded data walked through its Huffman codes to exactly the blocks the frame declares).
Nothing is decoded for a file that fails, a forged length costs no allocation, and every failure
is a `FormatError` naming the file and saying what was expected.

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

# One separator after each PFM header field: a space, tab or line end. The header's first line
# end (LF, CR LF or a lone CR) is its convention for all of them, so an extra blank line or a CR
# before the data cannot shift the data by a byte.
_SEP = rb"(\r\n|[ \t\n\r])"
_PFM_HEADER = re.compile(rb"(PF|Pf)" + _SEP + rb"(\d{1,9})" + _SEP + rb"(\d{1,9})" + _SEP +
                         rb"(-?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)" + _SEP)

# PNG colour types: the bit depths each allows and its samples per pixel.
_PNG_DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
_PNG_CRITICAL = frozenset((b"IHDR", b"PLTE", b"IDAT", b"IEND"))
_APNG_CHUNKS = frozenset((b"acTL", b"fcTL", b"fdAT"))
# Adam7's seven passes: (first column, first row, column step, row step).
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2),
          (0, 1, 1, 2))
# At most this much inflated PNG data is held at once while it is counted.
_INFLATE_STEP = 1 << 20

# JPEG start-of-frame markers (C4, C8 and CC are other segments), those whose scans are walked
# (Huffman coding, 8-bit samples), and markers without a length.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_JPEG_HUFFMAN_SOF = frozenset((0xC0, 0xC1, 0xC2))  # baseline, extended sequential, progressive
_JPEG_STANDALONE = frozenset(range(0xD0, 0xD8)) | {0x01}
_JPEG_RST = range(0xD0, 0xD8)
# A Huffman lookup entry for a code no table holds: the bit position runs past any scan's end.
_BAD_CODE = 1 << 40


class FormatError(ValueError):
  """A file exists but does not hold what its format promises."""


def _check_pixels(path, width, height, what):
  if width <= 0 or height <= 0 or width * height > MAX_PIXELS:
    raise FormatError(f"{path}: the {what} header claims {width}x{height} pixels; expected a "
                      f"positive size of at most MAX_PIXELS = {MAX_PIXELS}")


def pfm(path, data):
  """Checks a PFM file's header against its length.

  The header is `PF` or `Pf`, width, height and scale, each followed by one separator: a space,
  a tab or a line end. The first line end (LF, CR LF or CR) is the header's convention and every
  other must be the same; CR LF is one line end, except that in a CR header the CR after the
  scale ends the header and an LF after it is the first data byte. The data is then exactly
  width * height * channels float32s, so a file never has two readings.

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
  magic, width, height, scale = m.group(1, 3, 5, 7)
  separators = m.group(2, 4, 6, 8)
  width, height, scale = int(width), int(height), float(scale)
  if width == 0 or height == 0 or abs(scale) != 1:
    # Writers disagree on what a magnitude other than 1 means (OpenCV divides by it, most
    # readers ignore it), so it is refused rather than guessed.
    raise FormatError(f"{path}: bad PFM header {data[:m.end()]!r}; expected a non-zero size "
                      f"and scale -1 (little-endian) or 1 (big-endian)")
  offset = m.end()
  line_ends = [s for s in separators if s not in (b" ", b"\t")]
  if line_ends and line_ends[0] == b"\r" and separators[3] == b"\r\n":
    offset -= 1
    line_ends[-1] = b"\r"
  if len(set(line_ends)) > 1:
    raise FormatError(f"{path}: bad PFM header {data[:m.end()]!r}: mixed line ends; expected "
                      f"LF, CR LF or CR throughout")
  channels = 3 if magic == b"PF" else 1
  payload = 4 * channels * width * height
  if len(data) - offset == payload:
    return channels, height, width, scale < 0, offset
  if len(data) - offset < payload:
    raise FormatError(f"{path}: truncated PFM file: a {width}x{height}x{channels} float32 image "
                      f"needs {offset + payload} bytes, the file has {len(data)}")
  raise FormatError(f"{path}: the PFM file has {len(data)} bytes, "
                    f"{len(data) - offset - payload} more than a {width}x{height}x{channels} "
                    f"float32 image needs (extra data or header lines)")


def _ceil(a, b):
  return -(-a // b)


def _png_scanline_bytes(width, height, bits_per_pixel, interlaced):
  """Bytes a PNG's image data inflates to: per row of each pass, a filter byte and the pixels."""
  size = 0
  for x0, y0, dx, dy in _ADAM7 if interlaced else ((0, 0, 1, 1),):
    columns, rows = _ceil(width - x0, dx), _ceil(height - y0, dy)
    if columns > 0 and rows > 0:
      size += rows * (1 + (columns * bits_per_pixel + 7) // 8)
  return size


def png(path, data):
  """Walks a PNG's chunks and counts its image data against the IHDR.

  Every chunk's length must fit in the file and its checksum match; IHDR comes first and IEND
  ends the image (bytes after it are ignored, as decoders do); critical chunks other than IHDR,
  PLTE, IDAT and IEND, and the animation chunks acTL, fcTL and fdAT, are refused. The IDAT
  chunks, one run of them, are inflated in steps of at most 1 MiB that are counted and dropped,
  never past one byte more than the IHDR's image holds: rows * (1 + ceil(width * channels *
  bit_depth / 8)), summed over Adam7's seven passes for an interlaced image. The count must be
  exact: libpng crops or pads an image whose data and header disagree.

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
  depth, colour, compression, filtering, interlace = data[24:29]
  _check_pixels(path, width, height, "PNG")
  if (depth not in _PNG_DEPTHS.get(colour, ()) or compression != 0 or filtering != 0 or
      interlace > 1):
    raise FormatError(f"{path}: bad PNG header: bit depth {depth}, colour type {colour}, "
                      f"compression {compression}, filter {filtering}, interlace {interlace}; "
                      f"expected a depth and colour type PNG allows, 0, 0 and 0 or 1")
  expected = _png_scanline_bytes(width, height, depth * _PNG_CHANNELS[colour], interlace)
  described = (f"the PNG header's {width}x{height} {depth}-bit colour type {colour}"
               f"{' interlaced' if interlace else ''} image holds {expected} bytes of scanlines")
  view = memoryview(data)
  inflater, inflated, idat_runs, previous, pos = zlib.decompressobj(), 0, 0, b"IHDR", 33
  while True:
    if len(data) - pos < 12:
      raise FormatError(f"{path}: not a readable image (truncated PNG: it ends at byte "
                        f"{len(data)} before its IEND chunk)")
    length, kind = int.from_bytes(data[pos:pos + 4], "big"), data[pos + 4:pos + 8]
    if not kind.isalpha():
      raise FormatError(f"{path}: corrupt PNG: bytes {pos + 4}-{pos + 7} {kind!r} are not a "
                        f"chunk type (four letters)")
    name = kind.decode()
    if length > len(data) - pos - 12:
      raise FormatError(f"{path}: not a readable image (truncated or corrupt PNG: the {name} "
                        f"chunk at byte {pos} claims {length} bytes, {len(data) - pos - 12} "
                        f"follow)")
    end = pos + 8 + length
    if zlib.crc32(view[pos + 4:end]) != int.from_bytes(data[end:end + 4], "big"):
      raise FormatError(f"{path}: corrupt PNG: the {name} chunk at byte {pos} fails its "
                        f"checksum")
    if kind in _APNG_CHUNKS:
      raise FormatError(f"{path}: an animated PNG (it has an {name} chunk); expected a single "
                        f"still image")
    if kind[0] < 0x61 and kind not in _PNG_CRITICAL or kind == b"IHDR":
      raise FormatError(f"{path}: the PNG has a {name} chunk at byte {pos}, a critical chunk "
                        f"this reader does not know or a second IHDR; expected IHDR, then "
                        f"PLTE, IDAT and IEND as the only critical chunks")
    if kind == b"IDAT":
      idat_runs += previous != b"IDAT"
      if idat_runs > 1:
        raise FormatError(f"{path}: corrupt PNG: its IDAT chunks are not one run (another "
                          f"chunk at byte {pos} lies between them)")
      try:
        tail = view[pos + 8:end]
        while True:
          out = inflater.decompress(tail, min(expected + 1 - inflated, _INFLATE_STEP))
          inflated += len(out)
          if inflated > expected:
            raise FormatError(f"{path}: {described}; its image data inflates to more")
          tail = inflater.unconsumed_tail
          if inflater.eof or (not tail and len(out) < _INFLATE_STEP):
            break
      except zlib.error as e:
        raise FormatError(f"{path}: corrupt PNG image data (zlib: {e})") from None
    if kind == b"IEND":
      break
    previous, pos = kind, end + 4
  if not idat_runs:
    raise FormatError(f"{path}: the PNG has no IDAT chunk (no image data)")
  if not inflater.eof or inflater.unused_data or inflated != expected:
    found = (f"only {inflated} bytes" if inflated < expected else
             f"{inflated} bytes and {'an unfinished' if not inflater.eof else 'a padded'} "
             f"zlib stream")
    raise FormatError(f"{path}: {described}; its image data inflates to {found}")
  return width, height, depth, colour


def _huffman_lookup(path, table_class, counts, symbols):
  """A JPEG Huffman table as a list indexed by the next 16 bits of a scan.

  A DC entry is the bits a difference takes (its code and value). An AC entry is (bits of code
  and value, step of the coefficient index, run, size): step 0 ends the block (EOB, or in a
  progressive scan an EOB run of 2^run + the next run bits blocks), size 0 with run 15 is ZRL
  (16 zeros). Codes the table lacks give `_BAD_CODE` bits. Tables libjpeg refuses (more codes
  than their lengths hold, a DC value above 15) are refused.
  """
  lookup = [_BAD_CODE if table_class == 0 else (_BAD_CODE, 0, 0, 0)] * 65536
  code, index = 0, 0
  for length, count in enumerate(counts, 1):
    for symbol in symbols[index:index + count]:
      run, size = symbol >> 4, symbol & 15
      if table_class == 0:
        if symbol > 15:
          raise FormatError(f"{path}: corrupt JPEG Huffman table (DC value {symbol})")
        entry = length + symbol
      else:
        entry = (length + size, run + 1 if size else 16 if run == 15 else 0, run, size)
      start = code << (16 - length)
      lookup[start:start + (1 << (16 - length))] = [entry] * (1 << (16 - length))
      code += 1
    index += count
    if count and code >= 1 << length:
      raise FormatError(f"{path}: corrupt JPEG Huffman table (more codes than {length} bits "
                        f"hold)")
    code <<= 1
  return lookup


def _jpeg_huffman_tables(path, body, tables):
  """Adds a DHT segment's tables to {(class, id): lookup}."""
  pos = 0
  while pos < len(body):
    count = sum(body[pos + 1:pos + 17])
    table_class, table_id = body[pos] >> 4, body[pos] & 15
    if pos + 17 + count > len(body) or table_class > 1 or table_id > 3 or count > 256:
      raise FormatError(f"{path}: corrupt JPEG Huffman table segment")
    tables[table_class, table_id] = _huffman_lookup(path, table_class, body[pos + 1:pos + 17],
                                                    body[pos + 17:pos + 17 + count])
    pos += 17 + count


def _jpeg_frame(path, marker, body):
  """(width, height, {component id: (h, v)}, progressive) from a start-of-frame segment."""
  if marker not in _JPEG_HUFFMAN_SOF:
    raise FormatError(f"{path}: a JPEG of frame type SOF{marker - 0xC0} (lossless, "
                      f"hierarchical or arithmetic-coded); expected baseline, extended or "
                      f"progressive Huffman coding")
  count = body[5] if len(body) > 5 else 0
  if len(body) != 6 + 3 * count or body[0] != 8 or not 1 <= count <= 4:
    raise FormatError(f"{path}: bad JPEG frame header; expected 8-bit samples and 1 to 4 "
                      f"components")
  height, width = int.from_bytes(body[1:3], "big"), int.from_bytes(body[3:5], "big")
  _check_pixels(path, width, height, "JPEG")
  components = {}
  for i in range(6, len(body), 3):
    h, v = body[i + 1] >> 4, body[i + 1] & 15
    if body[i] in components or not (1 <= h <= 4 and 1 <= v <= 4):
      raise FormatError(f"{path}: bad JPEG frame header (component {body[i]})")
    components[body[i]] = (h, v)
  return width, height, components, marker == 0xC2


def _jpeg_scan_data(path, data, pos):
  """The entropy-coded data from `pos`: (its restart intervals' bytes unstuffed, each with the
  RST number that ends it or None for the last, the position of the marker after it)."""
  intervals, start = [], pos
  while True:
    pos = data.find(b"\xff", pos)
    after = pos + 1
    while 0 < after < len(data) and data[after] == 0xFF:  # fill bytes
      after += 1
    if pos < 0 or after >= len(data):
      raise FormatError(f"{path}: truncated JPEG (the scan data has no end; a complete JPEG "
                        f"ends with the EOI marker FFD9)")
    if data[after] == 0:  # a stuffed FF byte
      pos = after + 1
      continue
    rst = data[after] - 0xD0 if data[after] in _JPEG_RST else None
    intervals.append((re.sub(rb"\xff+\x00", b"\xff", data[start:pos]), rst))
    if rst is None:
      return intervals, pos
    pos = start = after + 1


def _walk_interval(kind, windows, p, nbits, mcus, tables, band, history, first):
  """Decodes one restart interval's Huffman codes (not the values) as libjpeg does.

  Args:
    kind: "sequential", or a progressive scan's "dc_first", "dc_refine", "ac_first" or
      "ac_refine".
    windows: the scan's bytes i to i + 2 at index i (zeros after the end), so that a lookup
      reads the 16 bits from bit p.
    p, nbits: the interval's first bit and the bit after its last.
    mcus: MCUs in the interval.
    tables: (DC lookup, AC lookup) of each block of an MCU.
    band: first and last coefficient of the scan's AC band.
    history: for AC scans, each block's nonzero coefficients so far as a bit mask (updated).
    first: index of the interval's first block (AC scans have one block an MCU).

  Returns:
    the bit position after the last MCU, above nbits when they do not fit (a code that runs
    past the interval reads the next one's bits, which changes nothing: it does not fit).
  """
  start, end = band
  if kind == "dc_refine":  # one bit a block
    return p + mcus * len(tables)
  if kind in ("sequential", "dc_first"):
    for _ in range(mcus):
      for dc, ac in tables:
        p += dc[(windows[p >> 3] >> (8 - (p & 7))) & 0xFFFF]
        if kind == "dc_first":
          continue
        k = 1
        while k < 64:
          bits, step, _, _ = ac[(windows[p >> 3] >> (8 - (p & 7))) & 0xFFFF]
          p += bits
          if not step:
            break
          k += step
        if k > 64:
          return _BAD_CODE
      if p > nbits:
        break
    return p
  ac, in_band = tables[0][1], ((2 << end) - 1) >> start << start
  eob_run, block, last = 0, first, first + mcus
  while block < last and p <= nbits:
    if eob_run:  # blocks inside an EOB run: a refinement's correction bits only
      n = min(eob_run, last - block)
      if kind == "ac_refine":
        p += sum((mask & in_band).bit_count() for mask in history[block:block + n])
      eob_run, block = eob_run - n, block + n
      continue
    mask, k = history[block], start
    while k <= end:
      bits, step, run, size = ac[(windows[p >> 3] >> (8 - (p & 7))) & 0xFFFF]
      p += bits
      if not step:  # an EOB run of 2^run + the next run bits blocks, this block its first
        eob_run = (1 << run) + ((windows[p >> 3] >> (24 - run - (p & 7))) & ((1 << run) - 1))
        p += run
        break
      if kind == "ac_first":
        if size:
          mask |= 1 << (k + run)
        k += step
        continue
      if size > 1:
        return _BAD_CODE
      # Refinement: pass the nonzero coefficients (a correction bit each) and `run` zero ones;
      # a new coefficient (size 1) takes the next zero one, ZRL skips it.
      zeros = ~mask & in_band >> k << k
      for _ in range(run):
        zeros &= zeros - 1
      target = (zeros & -zeros).bit_length() - 1 if zeros else end + 1
      p += (mask >> k & ((1 << (target - k)) - 1)).bit_count()
      if size and zeros:
        mask |= 1 << target
      k = target + 1
    if k > end + 1:
      return _BAD_CODE
    if eob_run:
      eob_run -= 1
      if kind == "ac_refine":  # a correction bit for each nonzero coefficient left in the band
        p += (mask >> k << k & in_band).bit_count()
    history[block] = mask
    block += 1
  return p


def _jpeg_scan(path, frame, tables, restart, header, intervals, number, progression, history):
  """Walks one scan's intervals through their Huffman codes: each must hold exactly its MCUs."""
  width, height, components, progressive = frame
  count = header[0] if header else 0
  if not 1 <= count <= 4 or len(header) != 4 + 2 * count:
    raise FormatError(f"{path}: bad JPEG scan header (scan {number})")
  selected = [(header[1 + 2 * i], header[2 + 2 * i]) for i in range(count)]
  ss, se, ah, al = header[-3], header[-2], header[-1] >> 4, header[-1] & 15
  ids = [c for c, _ in selected]
  if len(set(ids)) != count or not set(ids) <= components.keys():
    raise FormatError(f"{path}: bad JPEG scan header (scan {number} selects components {ids}, "
                      f"the frame has {sorted(components)})")
  if progressive:
    ok = (se == 0 if ss == 0 else count == 1 and ss <= se <= 63) and al <= 13 and (
        not ah or al == ah - 1)
  else:
    ok = (ss, se, ah, al) == (0, 63, 0, 0)
  for c in ids:
    # libjpeg's rules: a component's AC bands after its DC, each coefficient's bits in turn;
    # a sequential image scans a component once.
    bits = progression[c]
    ok = ok and (ss == 0 or bits[0] >= 0) and all(ah == max(bits[k], 0) for k in range(ss, se + 1))
    ok = ok and (progressive or bits[0] < 0)
    bits[ss:se + 1] = [al] * (se + 1 - ss)
  if not ok:
    raise FormatError(f"{path}: bad JPEG scan {number} (components {ids}, coefficients {ss}-{se}, "
                      f"bits {ah}-{al}): not a valid next scan of a "
                      f"{'progressive' if progressive else 'sequential'} frame")
  kind = ("sequential" if not progressive else ("dc_refine" if ah else "dc_first") if ss == 0
          else "ac_refine" if ah else "ac_first")
  hmax = max(h for h, _ in components.values())
  vmax = max(v for _, v in components.values())
  blocks = []
  for c, table_ids in selected:
    h, v = components[c]
    dc, ac = (0, table_ids >> 4), (1, table_ids & 15)
    for needed in ([dc] if kind in ("sequential", "dc_first") else []) + (
        [ac] if kind in ("sequential", "ac_first", "ac_refine") else []):
      if needed not in tables:
        raise FormatError(f"{path}: corrupt JPEG: scan {number} uses Huffman table "
                          f"{'DA'[needed[0]]}C{needed[1]}, which no DHT segment defines")
    blocks += [(tables.get(dc), tables.get(ac))] * (h * v if count > 1 else 1)
  if count > 1:
    mcus = _ceil(width, 8 * hmax) * _ceil(height, 8 * vmax)
  else:  # one block an MCU, over the component's own size
    h, v = components[ids[0]]
    mcus = _ceil(_ceil(width * h, hmax), 8) * _ceil(_ceil(height * v, vmax), 8)
  if kind.startswith("ac"):
    history = history.setdefault(ids[0], [0] * mcus)
  per_interval = restart or mcus
  wanted = _ceil(mcus, per_interval)
  if len(intervals) != wanted or [rst for _, rst in intervals] != [
      i % 8 for i in range(wanted - 1)] + [None]:
    raise FormatError(f"{path}: truncated or corrupt JPEG: scan {number} has {len(intervals)} "
                      f"restart intervals, the frame's {width}x{height} pixels need {wanted} "
                      f"(ended by RST0 to RST7 in turn)")
  raw = np.frombuffer(b"".join(interval for interval, _ in intervals) + b"\0\0\0", np.uint8)
  raw = raw.astype(np.uint32)
  windows = raw[:-2] << 16
  windows |= raw[1:-1] << 8
  windows |= raw[2:]
  windows, begin = memoryview(windows), 0
  for i, (interval, _) in enumerate(intervals):
    nbits = 8 * (begin + len(interval))
    try:
      p = _walk_interval(kind, windows, 8 * begin, nbits,
                         min(per_interval, mcus - i * per_interval), blocks, (ss, se), history,
                         i * per_interval)
    except IndexError:  # a bad code ran the position past the data
      p = _BAD_CODE
    if p > nbits:
      raise FormatError(f"{path}: truncated or corrupt JPEG: scan {number} holds too little "
                        f"data for the frame's {width}x{height} pixels (a cut scan, a forged "
                        f"frame size or a bad Huffman code)")
    if nbits - p >= 8:
      raise FormatError(f"{path}: corrupt JPEG: scan {number} holds {(nbits - p) // 8} bytes "
                        f"more than the frame's {width}x{height} pixels need (padded scan data "
                        f"or a forged frame size)")
    begin += len(interval)


def jpeg(path, data):
  """Walks a JPEG's markers up to EOI and each scan's entropy-coded data.

  libjpeg decodes a truncated or padded scan, or a frame larger than its scans, without an
  error (it fills the missing blocks with grey and warns on stderr), so the structure is checked
  here: every segment complete, the frame's pixels within MAX_PIXELS, Huffman coding of 8-bit
  samples (baseline, extended or progressive), the scans a valid sequence for the frame (every
  component scanned; once in a sequential image), and each scan's data decoded through its
  Huffman tables as libjpeg decodes it, without the coefficients' values (a progressive image's
  refinement scans with each block's nonzero coefficients so far), to exactly the blocks the
  frame declares in each restart interval: a code no table holds, data that runs out before the
  last block and a whole byte left after it are errors. Bytes after the EOI marker are ignored.
  The walk takes about a second per MB of a baseline file's scans on one core, a progressive
  file's about four times that.

  Args:
    path: file path, for messages.
    data: the file's bytes, starting with JPEG_SIGNATURE.

  Returns:
    (width, height) from the frame header.
  """
  frame, tables, restart, scans, progression, history, pos = None, {}, 0, 0, {}, {}, 2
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
    body = data[pos + 4:pos + 2 + length]
    pos += 2 + length
    if marker in _JPEG_SOF:
      if frame is not None:
        raise FormatError(f"{path}: a JPEG with two frame headers; expected one image")
      frame = _jpeg_frame(path, marker, body)
      progression = {c: [-1] * 64 for c in frame[2]}
    elif marker == 0xC4:
      _jpeg_huffman_tables(path, body, tables)
    elif marker == 0xDD:
      if len(body) != 2:
        raise FormatError(f"{path}: bad JPEG restart interval segment")
      restart = int.from_bytes(body, "big")
    elif marker == 0xDA:
      if frame is None:
        raise FormatError(f"{path}: corrupt JPEG (a scan before the frame header)")
      intervals, pos = _jpeg_scan_data(path, data, pos)
      scans += 1
      _jpeg_scan(path, frame, tables, restart, body, intervals, scans, progression, history)
  if frame is None:
    raise FormatError(f"{path}: not a JPEG image (no frame header before the EOI marker)")
  unscanned = [c for c, bits in progression.items() if bits[0] < 0]
  if unscanned:
    raise FormatError(f"{path}: truncated or corrupt JPEG: no scan holds component(s) "
                      f"{unscanned} of the frame")
  return frame[:2]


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
          MemoryError, RecursionError, OverflowError, tokenize.TokenError):
    raise FormatError(f"{path}: not a readable .npy file (expected numpy's format 1.0 or 2.0 "
                      f"header)") from None
  # numpy takes True for 1 and a Python int of any size, so each dimension is checked here.
  if any(type(n) is not int or n > MAX_PIXELS for n in shape):
    raise FormatError(f"{path}: the .npy header's shape {shape}; expected integers of at most "
                      f"MAX_PIXELS = {MAX_PIXELS}")
  if dtype.kind not in "fiu" or dtype.fields is not None or dtype.subdtype is not None:
    raise FormatError(f"{path}: .npy dtype {dtype}; expected real numbers (float or integer)")
  offset = stream.tell()
  expected = math.prod(shape) * dtype.itemsize
  if min(shape, default=0) < 0 or len(data) - offset != expected:
    raise FormatError(f"{path}: the .npy header says {shape} {dtype}, the file holds "
                      f"{len(data) - offset} bytes of data; expected exactly {expected}")
  return shape, fortran_order, dtype, offset

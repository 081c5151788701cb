"""Seeded mutation fuzzing of srh_jax.data.readers (the corpus: tests/fuzz_readers.py).

Every mutated file must read to its original's result or raise readers.FormatError naming the file.
"""

import cv2
import numpy as np
import pytest

from tests import fuzz_readers
from srh_jax.data import readers


@pytest.fixture(scope="module")
def files():
  return {f.name: f for f in fuzz_readers.originals()}


def _write(tmp_path, f):
  path = tmp_path / f.name
  path.write_bytes(f.data)
  return path


def test_originals_read_to_their_contents(tmp_path, files):
  """The oracle is the originals' reads, so check those against their sources first."""
  d = fuzz_readers.DISPARITY
  for order in ("le", "be"):
    np.testing.assert_array_equal(readers.read_pfm(_write(tmp_path, files[f"c1_{order}.pfm"])), d)
    np.testing.assert_array_equal(readers.read_pfm(_write(tmp_path, files[f"c3_{order}.pfm"])),
                                  np.stack([d, d + 1, -d], -1))
  disparity, valid = readers.read_disparity(_write(tmp_path, files["disparity.npy"]))
  np.testing.assert_array_equal(valid, np.isfinite(d))
  np.testing.assert_array_equal(disparity, np.where(np.isfinite(d), d, 0))
  calib = readers.read_calib(_write(tmp_path, files["calib.txt"]))
  assert [calib[k] for k in fuzz_readers.CALIB_FIELDS] == [700.0, 100.5, 10.0, 64]
  # Images: against OpenCV's decoding of the same bytes (a second decoder, no checks).
  def cv2_decode(name):
    return cv2.imdecode(np.frombuffer(files[name].data, np.uint8), cv2.IMREAD_UNCHANGED)
  raw = cv2_decode("kitti.png")
  disparity, valid = readers.read_kitti_disparity(_write(tmp_path, files["kitti.png"]))
  np.testing.assert_array_equal(disparity * 256, raw)
  np.testing.assert_array_equal(valid, raw > 0)
  np.testing.assert_array_equal(readers.read_mask(_write(tmp_path, files["mask.png"])),
                                cv2_decode("mask.png"))
  for name in ("colour.png", "colour.jpg", "progressive.jpg"):
    np.testing.assert_array_equal(readers.read_image(_write(tmp_path, files[name])),
                                  cv2_decode(name)[..., ::-1])


def test_mutated_files_read_the_same_or_raise_a_named_error():
  cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
  cases = fuzz_readers.corpus(600, seed=18)
  counts, failures = fuzz_readers.run(cases)
  assert not failures, failures[:20]
  assert counts["named_error"] > 100 and counts["same"] > 50, counts  # both kinds exercised
  mutations = {c.mutation.split()[0] for c in cases}
  assert {"truncated", "bit", "CRLF", "lone-CR", "CR", "scale", "IHDR", "length", "tEXt", "acTL",
          "ABCD", "SOF", "scan", "key", "shape"} <= mutations, mutations


def test_outcome_classifies(tmp_path):
  """The classifier itself: each kind of faulty reader lands in its own count."""
  def named(path):
    raise readers.FormatError(f"{path}: bad")

  def anonymous(path):
    raise readers.FormatError("bad")

  def other(path):
    raise KeyError(path)

  def reads_zeros(path):
    return np.zeros(2)

  ones, zeros = np.ones(2), np.zeros(2)
  expect = [(named, ones, "named_error"), (anonymous, ones, "other_exception"),
            (other, ones, "other_exception"), (reads_zeros, ones, "silently_wrong"),
            (reads_zeros, zeros, "same"), (reads_zeros, None, "silently_wrong")]
  for read, expected, result in expect:
    case = fuzz_readers.Case("f.bin", b"x", read, expected, "test")
    assert fuzz_readers.outcome(case, str(tmp_path))[0] == result, read.__name__

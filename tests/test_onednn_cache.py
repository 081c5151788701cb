"""The oneDNN library cache trusts only what this user built (srh_jax/ops/onednn.py).

The compiler command is replaced by one that writes a known file (no oneDNN compile here); the
symbol check loads a real shared library compiled from C without the handlers.
"""

import os
import shutil
import subprocess
import sys

import pytest

from srh_jax.ops import onednn

BUILT = b"\x7fELF built by the stub"


@pytest.fixture
def cache(tmp_path, monkeypatch):
  """A fresh $SRH_JAX_CACHE and a stub compiler; returns (folder, the paths built)."""
  folder = tmp_path / "cache"
  monkeypatch.setenv("SRH_JAX_CACHE", str(folder))
  builds = []

  def stub_command(out):
    return [sys.executable, "-c", f"open({str(out)!r}, 'wb').write({BUILT!r})"]

  monkeypatch.setattr(onednn, "_command", stub_command)
  original = onednn._build
  monkeypatch.setattr(onednn, "_build", lambda path: (builds.append(path), original(path)))
  return folder, builds


def test_built_library_is_recorded_and_reused(cache):
  folder, builds = cache
  path = onednn._verified_path()
  assert builds == [path] and path.read_bytes() == BUILT
  assert oct(os.stat(folder).st_mode & 0o777) == "0o700"
  assert path.with_suffix(".sha256").read_text().strip() == onednn.hashlib.sha256(BUILT).hexdigest()
  onednn._verified_path()
  assert len(builds) == 1  # intact: loaded as it is


@pytest.mark.parametrize("plant", ["no record", "tampered", "writable by others", "symlink"])
def test_planted_or_changed_library_is_built_again(cache, tmp_path, plant):
  folder, builds = cache
  path = onednn._verified_path()
  if plant == "no record":
    path.with_suffix(".sha256").unlink()
    path.write_bytes(b"planted")
  elif plant == "tampered":
    path.write_bytes(b"planted")
  elif plant == "writable by others":
    os.chmod(path, 0o666)
  else:
    (tmp_path / "elsewhere.so").write_bytes(BUILT)
    path.unlink()
    path.symlink_to(tmp_path / "elsewhere.so")
  onednn._verified_path()
  assert len(builds) == 2
  assert path.read_bytes() == BUILT and not path.is_symlink()


def test_a_cache_others_can_write_is_refused(cache):
  folder, builds = cache
  folder.mkdir(mode=0o700)
  os.chmod(folder, 0o777)
  with pytest.raises(OSError, match=f"the library cache {folder} .* no one else can write; it is "
                     f"drwxrwxrwx, owned by uid {os.getuid()}: `chmod 700 {folder}`"):
    onednn._verified_path()
  assert not builds


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
def test_a_library_without_the_symbols_is_an_oserror(tmp_path):
  source, library = tmp_path / "empty.c", tmp_path / "empty.so"
  source.write_text("int unrelated(void) { return 1; }\n")
  subprocess.run(["cc", "-shared", "-fPIC", str(source), "-o", str(library)], check=True)
  with pytest.raises(OSError, match=r"empty.so lacks the symbols \['SrhOnednnConvFwd', "):
    onednn._load(library)


@pytest.mark.parametrize("stderr,missing", [
    ("onednn_conv.cc:27:10: fatal error: oneapi/dnnl/dnnl.hpp: No such file or directory\n"
     " 27 | #include \"oneapi/dnnl/dnnl.hpp\"\ncompilation terminated.\n", "headers"),
    ("/usr/bin/ld: cannot find -ldnnl: No such file or directory\n"
     "collect2: error: ld returned 1 exit status\n", "library"),
])
def test_a_missing_onednn_is_one_line_naming_the_install_command(cache, monkeypatch, stderr,
                                                                 missing):
  # A compiler that fails as g++ does without libdnnl-dev.
  monkeypatch.setattr(onednn, "_command", lambda out: [
      sys.executable, "-c", f"import sys; sys.stderr.write({stderr!r}); sys.exit(1)"])
  with pytest.raises(OSError) as failed:
    onednn._verified_path()
  message = str(failed.value)
  assert "\n" not in message and f"oneDNN's {missing}" in message
  assert "apt-get install libdnnl-dev" in message and "ONEDNN_ROOT" in message

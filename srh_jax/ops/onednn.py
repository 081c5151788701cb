"""2-D convolutions through oneDNN on XLA:CPU: an XLA FFI library built on first use.

XLA:CPU runs convolutions in YNNPACK, which reaches 100-150 GFLOP/s on this model's small
1/4- to 1/16-scale maps on 2 cores. Over the SRH step's convolution shapes oneDNN (which
PyTorch uses) ran the float32 forwards 1.45x and forward plus gradients 2.0x as fast, and it
runs bfloat16 ones on the AMX units, which XLA:CPU does not reach
(benchmarks/results/conv_backends.md, docs/performance.md). `onednn_conv.cc` wraps
oneDNN's forward (also with an addend, its sum post-op), backward-data and backward-weights
convolutions as FFI handlers; `srh_jax.ops.conv.conv` calls them when the convolution
backend is "onednn", and `conv.conv_transpose` runs transposed convolutions as backward data.

Building needs a C++17 compiler (`$CXX`, default `c++`) and oneDNN's headers and library:
Debian/Ubuntu `apt-get install libdnnl-dev`, or `ONEDNN_ROOT` set to a prefix holding
include/ and lib/. The library is compiled once per source, jaxlib and compiler command into
`$SRH_JAX_CACHE` (default ~/.cache/srh_jax) and loaded from there afterwards. Loading a library
runs its code, so the cache is trusted only as far as it is private: the folder is created with
mode 0700 and must be owned by the user and writable by no one else (else the backend is
unavailable and says why), and a library is loaded only when it is the user's, writable by no one
else, and its SHA-256 equals the one recorded beside it (`.sha256`) when it was built; anything
else there is built again. A library without the expected symbols makes the backend unavailable
(the "auto" backend falls back to XLA's convolutions with a warning). Build it ahead of use (CI
and installs do; otherwise the first "auto" or "onednn" convolution traced builds it):

  python -m srh_jax.ops.onednn --build    # prints the library's path, or why it failed
"""

import argparse
import ctypes
import functools
import hashlib
import os
import pathlib
import stat
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

_SOURCE = pathlib.Path(__file__).with_name("onednn_conv.cc")
# FFI target name -> the handler's symbol in the library.
_TARGETS = {"srh_onednn_conv_fwd": "SrhOnednnConvFwd",
            "srh_onednn_conv_fwd_add": "SrhOnednnConvFwdAdd",
            "srh_onednn_conv_bwd_data": "SrhOnednnConvBwdData",
            "srh_onednn_conv_bwd_weights": "SrhOnednnConvBwdWeights"}


def _command(out):
  """The compiler command that builds the library into `out`."""
  root = os.environ.get("ONEDNN_ROOT")
  flags = [f"-I{jax.ffi.include_dir()}"]
  if root:
    flags += [f"-I{root}/include", f"-L{root}/lib", f"-Wl,-rpath,{root}/lib"]
  return [os.environ.get("CXX", "c++"), "-O2", "-std=c++17", "-shared", "-fPIC", "-w", *flags,
          str(_SOURCE), "-o", str(out), "-ldnnl"]


def _private_folder(folder):
  """Creates `folder` (mode 0700) if missing; raises OSError unless only the user can write it."""
  folder.mkdir(mode=0o700, parents=True, exist_ok=True)
  info = os.lstat(folder)
  if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid() or info.st_mode & 0o022:
    raise OSError(f"the library cache {folder} ($SRH_JAX_CACHE) must be a folder owned by you "
                  f"(uid {os.getuid()}) that no one else can write; it is "
                  f"{stat.filemode(info.st_mode)}, owned by uid {info.st_uid}: `chmod 700 "
                  f"{folder}`, or set $SRH_JAX_CACHE to another folder")


def _sha256(path):
  return hashlib.sha256(path.read_bytes()).hexdigest()


def _intact(path):
  """Whether `path` is a library this user built: a regular file of theirs that no one else
  can write, whose SHA-256 equals the one recorded when it was built."""
  digest = path.with_suffix(".sha256")
  try:
    info = os.lstat(path)
    recorded = digest.read_text().strip()
  except OSError:
    return False
  return (stat.S_ISREG(info.st_mode) and info.st_uid == os.getuid() and
          not info.st_mode & 0o022 and recorded == _sha256(path))


def _build_error(stderr):
  """One line on why the compiler failed, naming the command that fixes a missing oneDNN."""
  fix = ("`sudo apt-get install libdnnl-dev` (Debian/Ubuntu), or set ONEDNN_ROOT to a prefix "
         "with oneDNN's include/ and lib/")
  if "dnnl.hpp" in stderr and ("No such file" in stderr or "not found" in stderr):
    return f"oneDNN's headers (oneapi/dnnl/dnnl.hpp) are not installed: {fix}"
  if "-ldnnl" in stderr or "cannot find" in stderr:
    return f"oneDNN's library (libdnnl.so) is not installed: {fix}"
  errors = [line for line in stderr.splitlines() if "error" in line.lower()] or [""]
  return f"compiling {_SOURCE.name} failed ({errors[0].strip()[:300]}); {fix}"


def _build(path):
  """Compiles `onednn_conv.cc` into the shared library `path` and records its SHA-256 beside
  it (each written atomically)."""
  with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
    out = pathlib.Path(tmp) / path.name
    cmd = _command(out)
    try:
      result = subprocess.run(cmd, capture_output=True, text=True)
    except FileNotFoundError as e:
      raise OSError(f"no C++ compiler {cmd[0]!r} to build {_SOURCE.name} (set $CXX)") from e
    if result.returncode:
      raise OSError(_build_error(result.stderr))
    digest = pathlib.Path(tmp) / "digest"
    digest.write_text(_sha256(out) + "\n")
    os.replace(out, path)
    os.replace(digest, path.with_suffix(".sha256"))


def library_path():
  """Where the library of this source, jaxlib and compiler command is (or will be) built."""
  key = hashlib.sha256(_SOURCE.read_bytes())
  key.update(" ".join([jaxlib.__version__] + _command("")).encode())
  cache = pathlib.Path(os.environ.get("SRH_JAX_CACHE", pathlib.Path.home() / ".cache/srh_jax"))
  return cache / f"srh_onednn_conv_{key.hexdigest()[:16]}.so"


def _verified_path():
  """The library's path in the private cache, built (again) unless what is there is intact."""
  path = library_path()
  _private_folder(path.parent)
  if not _intact(path):
    _build(path)
  return path


def _load(path):
  """Loads the library at `path`; raises OSError when it cannot, or when a handler is missing."""
  try:
    library = ctypes.cdll.LoadLibrary(str(path))
  except OSError as e:
    raise OSError(f"loading {path} failed ({e}); delete it to build it again") from e
  missing = [s for s in (*_TARGETS.values(), "SrhOnednnSupportsBf16") if not hasattr(library, s)]
  if missing:
    raise OSError(f"{path} lacks the symbols {missing}; delete it to build it again")
  return library


@functools.cache
def _library():
  """Builds (once per source, jaxlib and compiler command) and loads the library, registers
  its FFI targets. Raises OSError when it cannot be built or loaded."""
  library = _load(_verified_path())
  for target, symbol in _TARGETS.items():
    jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(library, symbol)),
                                platform="cpu")
  return library


@functools.cache
def unavailable_reason():
  """None if the oneDNN convolutions can be used here, else why not (a message). Tried once
  per process."""
  try:
    _library()
  except OSError as e:
    return str(e)
  return None


@functools.cache
def _bfloat16():
  """Whether this CPU runs oneDNN's bfloat16 convolutions (AVX-512 or newer)."""
  return unavailable_reason() is None and bool(_library().SrhOnednnSupportsBf16())


def supports(x, kernel):
  """Whether `conv` takes these operands: 2-D kernels, both float32, or both bfloat16 on a
  CPU whose oneDNN has bfloat16 convolutions."""
  if kernel.ndim != 4 or x.dtype != kernel.dtype:
    return False
  return x.dtype == jnp.float32 or (x.dtype == jnp.bfloat16 and _bfloat16())


def _call(target, shape, dtype, operands, stride, padding, dilation, aliases=None):
  _library()
  geometry = {name: np.int64(value) for name, value in (
      ("stride_h", stride), ("stride_w", stride), ("pad_top", padding), ("pad_bottom", padding),
      ("pad_left", padding), ("pad_right", padding), ("dilation_h", dilation),
      ("dilation_w", dilation))}
  return jax.ffi.ffi_call(target, jax.ShapeDtypeStruct(shape, dtype), vmap_method="sequential",
                          input_output_aliases=aliases)(*operands, **geometry)


def conv(x, kernel, stride, padding, dilation, add=None):
  """`jax.lax.conv_general_dilated` with PyTorch's integer geometry, channels-last.

  x: (B, H, W, Cin); kernel: (KH, KW, Cin, Cout) of the same dtype -> (B, Ho, Wo, Cout).
  add: None, or an array of the output's shape and dtype (`jax.ffi.ffi_call` checks, as its
  buffer becomes the output's) that oneDNN adds as it writes the output (its sum post-op),
  saving XLA a pass over both.
  """
  out = (x.shape[0], *[(n + 2 * padding - dilation * (k - 1) - 1) // stride + 1
                       for n, k in zip(x.shape[1:3], kernel.shape[:2])], kernel.shape[-1])
  if add is None:
    return _call("srh_onednn_conv_fwd", out, x.dtype, (x, kernel), stride, padding, dilation)
  return _call("srh_onednn_conv_fwd_add", out, x.dtype, (x, kernel, add), stride, padding,
               dilation, aliases={2: 0})


def conv_backward_data(grad, kernel, x_shape, stride, padding, dilation):
  """The gradient of `conv` with respect to x: (B, Ho, Wo, Cout) -> x_shape."""
  return _call("srh_onednn_conv_bwd_data", tuple(x_shape), grad.dtype, (grad, kernel), stride,
               padding, dilation)


def conv_backward_weights(x, grad, kernel_shape, stride, padding, dilation):
  """The gradient of `conv` with respect to the kernel: -> kernel_shape."""
  return _call("srh_onednn_conv_bwd_weights", tuple(kernel_shape), x.dtype, (x, grad), stride,
               padding, dilation)


def main(argv=None):
  """`--build`: builds and loads the library, prints its path; exit status 1 and the reason
  when it cannot be built."""
  parser = argparse.ArgumentParser(prog="python -m srh_jax.ops.onednn",
                                   description="Builds the oneDNN convolution library.")
  parser.add_argument("--build", action="store_true", required=True,
                      help="build (if not cached) and load the library, print its path")
  parser.parse_args(argv)
  reason = unavailable_reason()
  if reason is not None:
    print(f"oneDNN convolutions unavailable: {reason}", file=sys.stderr)
    return 1
  print(library_path())
  return 0


if __name__ == "__main__":
  sys.exit(main())

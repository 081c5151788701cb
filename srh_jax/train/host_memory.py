"""Host memory of compiled programs on CPU: XLA's memory-optimised scheduler and heap trimming.

  step = jax.jit(step, compiler_options=host_memory.scheduler_options(platform))
  compiled = host_memory.compile_and_release_heap(step, *args)

XLA:CPU drops optimization barriers before scheduling, so its default scheduler may hoist a
backward pass's rematerialised forward and its operand transposes (which need only primal
values) into the forward pass, where they stay live; the memory-optimised scheduler does not
(a 256x512 training step: 1.23 -> 0.75 GiB of buffers; docs/performance.md).
"""

import ctypes
import sys

CPU_MEMORY_SCHEDULER = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}


def scheduler_options(platform):
  """The compiler options of a training step on `platform` ("cpu", "gpu", ...)."""
  return CPU_MEMORY_SCHEDULER if platform == "cpu" else None


def compile_and_release_heap(jitted, *args):
  """`jitted` compiled for `args` ahead of its first run, then `release_freed_heap()`."""
  compiled = jitted.lower(*args).compile()
  release_freed_heap()
  return compiled


def release_freed_heap():
  """Hands the heap that glibc's malloc keeps after frees back to the OS (malloc_trim).

  Compiling a 256x512 training step frees about half a GiB that glibc would keep resident;
  trimmed before the first run, the run's buffers do not add to the compile's peak. A no-op
  off Linux and without glibc.
  """
  if not sys.platform.startswith("linux"):
    return
  try:
    libc = ctypes.CDLL(None)
  except OSError:
    return
  if hasattr(libc, "malloc_trim"):  # glibc; musl has none
    libc.malloc_trim(0)

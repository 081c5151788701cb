"""Data parallelism over a `jax.sharding.Mesh`: batch split over the devices, state replicated.

With the batch sharded along the "data" axis and every parameter replicated, the jitted train step
is one SPMD program whose semantics are those of a single device on the global batch: XLA inserts
the all-reduces, so gradients and BatchNorm statistics span the global batch.

  sharding.initialize_distributed(config)   # several processes: before anything else of JAX
  mesh = sharding.make_mesh()
  batch = sharding.shard_batch(numpy_batch, mesh)

With several processes (one per host, or several on one machine) each process loads its own
B / process_count rows of every global batch and `shard_batch` assembles them into global arrays;
the few values the processes must agree on between steps (a stop signal, the input pipelines'
positions for a checkpoint) go through `max_over_processes` and `gather_bytes`.
"""

import jax
from jax.experimental import multihost_utils
import numpy as np

DATA_AXIS = "data"


def _check_distributed_config(config):
  """Raises ValueError, naming the config field, for multi-process settings that cannot work.

  Args:
    config: the training ConfigDict (distributed, coordinator_address, num_processes,
      process_id).
  """
  address, count, index = config.coordinator_address, config.num_processes, config.process_id
  if not config.distributed:
    given = [f"config.{k}" for k, unset in (("coordinator_address", address == ""),
                                          ("num_processes", count == -1),
                                          ("process_id", index == -1)) if not unset]
    if given:
      raise ValueError(f"{', '.join(given)} set but config.distributed is False; add "
                       "--config.distributed=True to train with several processes")
    return
  host, _, port = address.rpartition(":")
  if address and not (host and port.isdigit() and 0 < int(port) < 65536):
    raise ValueError(f"config.coordinator_address = {address!r} must be 'host:port' (e.g. "
                     "'127.0.0.1:12345'), or '' to detect it from the cluster's environment")
  if count != -1 and count < 1:
    raise ValueError(f"config.num_processes must be at least 1 (or -1 to detect it), got {count}")
  if index != -1 and not (0 <= index and (count == -1 or index < count)):
    raise ValueError(f"config.process_id = {index} is out of range: expected 0 .. "
                     f"{'num_processes - 1' if count == -1 else count - 1} (or -1 to detect it)")


def initialize_distributed(config):
  """Starts multi-process JAX with `jax.distributed.initialize`, given the config's fields.

  Must run before any other use of JAX in the process. The fields left unset ("" and -1) are
  detected by JAX from the environment (SLURM, Open MPI, Cloud TPU); elsewhere set all three.

  Args:
    config: the training ConfigDict; config.distributed False leaves single-process JAX alone.
  """
  _check_distributed_config(config)
  if not config.distributed:
    return
  given = {"coordinator_address": config.coordinator_address or None,
           "num_processes": None if config.num_processes == -1 else config.num_processes,
           "process_id": None if config.process_id == -1 else config.process_id}
  # Gloo is JAX 0.10's default for CPU collectives across processes; named so that an
  # environment or flag choosing none cannot leave a CPU run without them (GPUs and TPUs
  # ignore it).
  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  try:
    jax.distributed.initialize(**{k: v for k, v in given.items() if v is not None})
  except ValueError as e:  # JAX found no cluster to detect the unset fields from
    raise ValueError(
        f"config.distributed: {e}; outside SLURM, Open MPI or Cloud TPU set "
        "config.coordinator_address, config.num_processes and config.process_id") from e


def make_mesh(devices=None):
  """A 1-D mesh over `devices` (default: every device of every process) along "data"."""
  devices = jax.devices() if devices is None else list(devices)
  return jax.sharding.Mesh(np.asarray(devices), (DATA_AXIS,))


def replicated(mesh):
  """The sharding of the train state: a full copy on every device."""
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def batch_sharding(mesh):
  """The sharding of a batch: the leading (batch) axis split over the "data" axis."""
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(DATA_AXIS))


def local_batch_size(global_batch_size, mesh):
  """The batch each process loads, checking that the global batch splits over the devices.

  Args:
    global_batch_size: the config's `batch_size`.
    mesh: the data-parallel mesh.

  Returns:
    global_batch_size / number of processes.
  """
  if global_batch_size % mesh.size:
    raise ValueError(f"config.batch_size = {global_batch_size} is not divisible by the {mesh.size} "
                     "devices of the mesh; choose a multiple of the device count")
  return global_batch_size // jax.process_count()


def shard_batch(batch, mesh):
  """Places this process's share of the global batch on its devices.

  Args:
    batch: dict of numpy arrays with leading axis B / process_count.
    mesh: the data-parallel mesh.

  Returns:
    dict of global jax.Arrays with leading axis B, sharded along "data".
  """
  sharding = batch_sharding(mesh)
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
          for k, v in batch.items()}


def max_over_processes(value):
  """The largest of one int per process (every process calls it; one process: `value`)."""
  if jax.process_count() == 1:
    return int(value)
  return int(np.max(multihost_utils.process_allgather(np.int32(value))))


def gather_bytes(data):
  """Every process's `data` (bytes), in process order (every process calls it).

  Args:
    data: this process's bytes (any length).

  Returns:
    list of process_count bytes objects; entry i is process i's `data`.
  """
  if jax.process_count() == 1:
    return [bytes(data)]
  lengths = multihost_utils.process_allgather(np.int32(len(data)))
  # Allgather needs one shape on every process: each pads to the longest.
  padded = np.zeros(int(np.max(lengths)), np.uint8)
  padded[:len(data)] = np.frombuffer(data, np.uint8)
  rows = multihost_utils.process_allgather(padded)
  return [rows[i, :n].tobytes() for i, n in enumerate(lengths)]

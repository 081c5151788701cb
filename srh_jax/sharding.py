"""Data parallelism over a `jax.sharding.Mesh`: batch split over the devices, state replicated.

With the batch sharded along the "data" axis and every parameter replicated, the jitted train step
is one SPMD program whose semantics are those of a single device on the global batch: XLA inserts
the all-reduces, so gradients and BatchNorm statistics span the global batch.

  mesh = sharding.make_mesh()
  batch = sharding.shard_batch(numpy_batch, mesh)
"""

import jax
import numpy as np

DATA_AXIS = "data"


def initialize_distributed(enabled):
  """Starts multi-host JAX (`jax.distributed.initialize()`, configured from the environment).

  Args:
    enabled: the config's `distributed` field; False leaves single-process JAX alone.
  """
  if enabled:
    jax.distributed.initialize()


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

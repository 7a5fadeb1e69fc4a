"""Data-parallel training on a JAX device mesh.

A run trains on a one-axis mesh ('data') of `train.devices` devices (0 = every device JAX sees).
Batches are sharded along their leading (sequence) axis, so each device holds batch_size / n of
the padded sequences; parameters, optimiser state and the rest of the training state are
replicated, because the networks are small (the largest, lstm_mfn at the paper's sizes with frozen
backbones, is a few tens of MB). The step is one `jax.jit` over the global batch with these in/out
shardings: XLA's partitioner inserts the gradient all-reduce, and the loss and update are those of
the one-device step up to the order of float reductions. On one device every sharding is trivial
and the run is the one-device run.
"""

from __future__ import annotations

import contextlib
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from cforce.errors import ConfigError

AXIS = 'data'


def make_mesh(num_devices: int = 0) -> Mesh:
  """A ('data',) mesh over the first `num_devices` of `jax.devices()` (0 = all of them).

  Raises ConfigError when more devices are asked for than there are.
  """
  devices = jax.devices()
  n = int(num_devices) or len(devices)
  if not 1 <= n <= len(devices):
    raise ConfigError(f'train.devices: {num_devices} asked for, {len(devices)} '
                      f'{devices[0].platform} device(s) available')
  return Mesh(np.array(devices[:n]), (AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Leading axis split over the mesh's devices, the rest whole."""
  return NamedSharding(mesh, PartitionSpec(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
  """A full copy on every device of the mesh."""
  return NamedSharding(mesh, PartitionSpec())


def check_batch_size(batch_size: int, mesh: Mesh) -> None:
  """The global batch must split evenly: ConfigError naming both fields otherwise."""
  n = mesh.devices.size
  if batch_size % n:
    raise ConfigError(f'train.batch_size: {batch_size} sequences do not split over {n} devices '
                      f'(train.devices); use a multiple of {n}')


def shard_batch(batch: dict[str, Any], mesh: Mesh) -> dict[str, jax.Array]:
  """The global batch on the mesh, split along its leading axis, from this process's rows of it
  (`process_rows`; with one process, the whole batch)."""
  sharding = batch_sharding(mesh)
  return jax.tree_util.tree_map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)),
                                batch)


def replicate(tree: Any, mesh: Mesh) -> Any:
  """Places a pytree (the training state) on every device of the mesh. Leaves already there stay;
  values on one local device (bookkeeping scalars set between steps) go through the host, which in
  a multi-process job every process does with the same value.

  A leaf is kept only when its sharding is this very one, not merely equivalent: an array on the
  single device of a one-device mesh is laid out the same, but its type lacks the mesh that the
  jitted step's outputs carry, and the step would be traced and compiled once for each kind."""
  sharding = replicated(mesh)

  def put(x):
    if isinstance(x, jax.Array) and x.sharding == sharding:
      return x
    if isinstance(x, jax.Array) and x.is_fully_addressable and x.sharding.is_equivalent_to(sharding, x.ndim):
      return jax.device_put(x, sharding)  # same buffers, now typed with the mesh
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
      return x  # already global (another process's devices included): placed by a jitted step
    return jax.device_put(np.asarray(x), sharding)

  return jax.tree_util.tree_map(put, tree)


def agree(tree: Any) -> Any:
  """Process 0's values of a host pytree, on every process (with one process, the tree itself).

  What each process computes from the same data before the first step (input statistics, the
  linear path's ridge start) can differ in its last bits between processes, whose thread pools
  split float reductions differently; an array replicated over the mesh must hold one value.
  A collective: every process calls it at the same point."""
  if jax.process_count() == 1:
    return tree
  from jax.experimental import multihost_utils  # pylint: disable=g-import-not-at-top
  return multihost_utils.broadcast_one_to_all(jax.tree_util.tree_map(np.asarray, tree))


def describe(mesh: Mesh) -> dict[str, Any]:
  """What a run records about where it trained: device count and kind, processes."""
  d = mesh.devices.ravel()[0]
  return {'devices': int(mesh.devices.size), 'platform': d.platform, 'device_kind': d.device_kind,
          'processes': jax.process_count()}


# --------------------------------------------------------------------------------------------------
# Many processes (hosts): JAX's own distributed runtime.


JOIN_TIMEOUT_S = 300       # how long a process waits for the others to join the job
HEARTBEAT_TIMEOUT_S = 60   # how long the job waits on a silent process before it stops every process


def initialize(coordinator_address: str = '', num_processes: int = 0, process_id: int = -1,
               auto: bool = False, join_timeout_s: int = JOIN_TIMEOUT_S) -> bool:
  """Joins this process to a multi-process JAX job (`jax.distributed.initialize`); returns whether it did.

  With `coordinator_address` (host:port of process 0), `num_processes` and `process_id` the job is
  described explicitly; with `auto` JAX detects it from the cluster (SLURM, Open MPI, Cloud TPU).
  Neither: a single-process run, nothing to do. Must come before anything asks JAX for devices. CPU
  processes exchange data over gloo.

  A process says on stderr that it is waiting for the others; when they have not all joined within
  `join_timeout_s`, it stops with one line saying so (exit 2). Once running, a process that dies or
  hangs is noticed by the runtime's heartbeats within HEARTBEAT_TIMEOUT_S, and the runtime stops the
  others (natively, with its own message); the run resumes from its latest checkpoint when the same
  command is started again on every process.
  """
  if not (coordinator_address or auto):
    if num_processes > 1 or process_id >= 0:
      raise ConfigError('--num_processes / --process_id: need --coordinator_address (or --distributed_auto)')
    return False
  if coordinator_address and (num_processes < 1 or not 0 <= process_id < num_processes):
    raise ConfigError(f'--process_id {process_id} / --num_processes {num_processes}: need 0 <= id < number '
                      'of processes with --coordinator_address')
  jax.config.update('jax_cpu_collectives_implementation', 'gloo')
  kwargs = (dict(coordinator_address=coordinator_address, num_processes=int(num_processes),
                 process_id=int(process_id)) if coordinator_address else {})
  where = coordinator_address or 'the cluster environment'
  import sys  # pylint: disable=g-import-not-at-top
  who = f'process {process_id} of {num_processes}' if coordinator_address else 'this process'
  print(f'cforce: {who} joining the job at {where}; waiting up to {join_timeout_s} s for the others '
        '(--join_timeout)', file=sys.stderr, flush=True)
  # The runtime's own deadline ends the process natively with a stack dump; this timer says what
  # happened in one line and exits first.
  import os  # pylint: disable=g-import-not-at-top
  import threading  # pylint: disable=g-import-not-at-top

  def give_up():
    print(f'cforce: error: {where}: not every process of the job joined within {join_timeout_s} s ({who}); '
          'start the others with the same --coordinator_address and --num_processes, or raise --join_timeout',
          file=sys.stderr, flush=True)
    os._exit(2)  # pylint: disable=protected-access

  timer = threading.Timer(float(join_timeout_s), give_up)
  timer.daemon = True
  timer.start()
  try:
    jax.distributed.initialize(**kwargs, initialization_timeout=int(join_timeout_s) + 60,
                               heartbeat_timeout_seconds=HEARTBEAT_TIMEOUT_S)
  except (RuntimeError, ValueError) as e:
    raise ConfigError(f'{where}: could not start the distributed runtime ({str(e).splitlines()[0]})') from None
  finally:
    timer.cancel()
  return True


# The primary's turn may prepare a whole dataset, which takes as long as it takes; a process that dies
# meanwhile is caught by the coordination service's heartbeats, not by this timeout.
BARRIER_TIMEOUT_S = 24 * 3600


@contextlib.contextmanager
def primary_first(name: str):
  """Runs the body on process 0 first and on the others after it (one process alone: just runs it),
  for work whose first run writes files the others then read. `name` must be unique within the job:
  the coordination service's barriers are one-shot.

  The others wait at a barrier of the distributed runtime's coordination service, which is made for
  waits of any length, rather than in a device collective: there the first use also connects the
  processes' gloo pairs, and on a loaded machine, after a long turn of the primary, that connection
  was seen to time out.
  """
  if jax.process_count() == 1:
    yield
    return
  from orbax.checkpoint import multihost  # pylint: disable=g-import-not-at-top
  barrier = multihost.get_barrier_sync_fn()
  if not is_primary():
    barrier(key=name, timeout_ms=BARRIER_TIMEOUT_S * 1000)
  yield
  if is_primary():
    barrier(key=name, timeout_ms=BARRIER_TIMEOUT_S * 1000)


def is_primary() -> bool:
  """Process 0: the one that writes the run directory's logs, config and evaluation."""
  return jax.process_index() == 0


def process_rows(batch_size: int) -> tuple[int, int]:
  """(start, stop) of the global batch's rows this process feeds: its contiguous block, in the
  order of the mesh's devices (process 0's first)."""
  n = jax.process_count()
  if batch_size % n:
    raise ConfigError(f'train.batch_size: {batch_size} sequences do not split over {n} processes')
  per = batch_size // n
  return jax.process_index() * per, (jax.process_index() + 1) * per


def local_copy(tree: Any) -> Any:
  """NumPy copies of replicated arrays, from this process's own device (no communication)."""
  return jax.tree_util.tree_map(lambda x: np.asarray(x.addressable_data(0)) if isinstance(x, jax.Array) else x,
                                tree)

"""Running a sweep: chunks of ``jit(vmap(rollout))`` sharded over the local devices.

* A chunk is a block of the sweep grid of at most ``batch_size`` rollouts
  (``store.ChunkGrid``: consecutive rollouts, the chunk of the store).
  It is padded to the largest chunk's size, rounded up to a multiple of the
  local device count (repeating its last rollout), laid out on a 1-D ``Mesh``
  over ``jax.local_devices()`` with ``NamedSharding(mesh, P("batch"))``, run,
  and the padding dropped. Every chunk has the same padded shape, so the
  sweep compiles once.
* Before it runs, a chunk is claimed in the store (``store.claim``), so
  concurrent runs into one store split the chunks; a run waits at the end for
  the chunks that other live runs hold (and takes over those of runs that
  are gone).
* Under ``jax.distributed`` with P processes, chunk i belongs to process
  i % P; each process runs and commits its own chunks into the shared store.
  Processes exchange nothing but their run statistics at the end, so the
  result does not depend on P.
* While chunk i runs on the devices, chunk i - 1 is copied back and committed.

A rollout's numbers depend only on its inputs and on the shape of the batch
each device runs: XLA may vectorise another per-device shape differently and
round the last bit differently. Runs with the same per-device batch (e.g.
``asmc sweep --batch-per-device``) are bitwise identical.
"""

import dataclasses
import functools
import json
import os
import sys
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from tqdm import tqdm

from asmc_jax.engines import table as engine_table
from asmc_jax.engines.devices import BATCH_AXIS, local_mesh
from asmc_jax.engines.fused import engine as fused
from asmc_jax.plants import plant_params
from asmc_jax.engines.config import RolloutConfig
from asmc_jax.engines.xla import rollout
from asmc_jax.sweep.store import CLAIM_POLL_S, chunk_values, result_layout


@dataclasses.dataclass
class RunStats:
  """What one process ran.

  Attributes:
    rollouts: rollouts run (padding excluded).
    chunks: chunks run.
    skipped_chunks: chunks of this process found already committed.
    compile_s: compilation time [s].
    run_s: wall time from the first chunk's dispatch to the last commit [s].
    num_steps: control samples per rollout.
    devices: local devices used.
    processes: number of processes.
    started, finished: wall-clock times (``time.time()``) of the first
      dispatch after compilation and of the last commit; 0 if nothing ran.
  """

  rollouts: int = 0
  chunks: int = 0
  skipped_chunks: int = 0
  compile_s: float = 0.0
  run_s: float = 0.0
  num_steps: int = 0
  devices: int = 1
  processes: int = 1
  started: float = 0.0
  finished: float = 0.0


def initialize_distributed(coordinator: Optional[str] = None,
                           num_processes: Optional[int] = None,
                           process_id: Optional[int] = None) -> bool:
  """Starts ``jax.distributed`` from arguments or environment; call before any JAX work.

  Unset arguments come from ``ASMC_COORDINATOR``, ``ASMC_NUM_PROCESSES`` and
  ``ASMC_PROCESS_ID``. Nothing happens without a coordinator address.

  Returns:
    whether ``jax.distributed`` was initialised.
  """
  env = os.environ
  coordinator = coordinator or env.get("ASMC_COORDINATOR")
  if num_processes is None and env.get("ASMC_NUM_PROCESSES"):
    num_processes = int(env["ASMC_NUM_PROCESSES"])
  if process_id is None and env.get("ASMC_PROCESS_ID"):
    process_id = int(env["ASMC_PROCESS_ID"])
  if not coordinator:
    if num_processes not in (None, 1) or process_id not in (None, 0):
      raise ValueError("--num-processes and --process-id need --coordinator HOST:PORT")
    return False
  if num_processes is None or process_id is None:
    raise ValueError(f"coordinator={coordinator!r} needs --num-processes and --process-id")
  if num_processes < 1 or not 0 <= process_id < num_processes:
    raise ValueError(f"process_id={process_id} is not allowed with "
                     f"num_processes={num_processes}; it must be in [0, {num_processes})")
  jax.distributed.initialize(coordinator, num_processes, process_id)
  return True


@functools.lru_cache(maxsize=16)
def batched_rollout(config: RolloutConfig, mesh: Mesh):
  """``jit(vmap(rollout))`` over (plant, gains, fault), sharded on ``mesh``.

  Signature of the result: ``(plant, model, gains, fault, reference, q0, world, index)
  -> RolloutResult``; plant, gains, fault, world (a ``World``, or None: the ideal loop)
  and ``index`` (each rollout's flat index in the sweep, the key of its noise) carry
  the batch axis (sharded), model, reference and q0 ((n,) initial angles, or None:
  zeros) are shared (replicated). The plant and model are a ``Robot`` or a
  ``SerialChain``.
  """
  batch = NamedSharding(mesh, P(BATCH_AXIS))
  replicated = NamedSharding(mesh, P())

  def one(robot, model, gains, fault, reference, q0, world, index):
    if world is not None:
      world = world.replace(rollout=index)
    return rollout(plant_params(config.plant, robot), model, gains, fault, reference, config,
                   q0=q0, world=world)

  return jax.jit(jax.vmap(one, in_axes=(0, None, 0, 0, None, None, 0, 0)),
                 in_shardings=(batch, replicated, batch, batch, replicated, replicated,
                               batch, batch),
                 out_shardings=batch)


@functools.lru_cache(maxsize=16)
def fused_rollout(config: RolloutConfig, mesh: Mesh, backend: Optional[str] = None):
  """``batched_rollout``'s signature and metrics, each device's rows as one fused kernel.

  ``asmc_jax.engines.fused.engine.simulate_fused`` under ``shard_map`` (the kernel is not
  partitioned by XLA, so each device runs its own block of rollouts).
  ``backend`` as for ``simulate_fused`` (None: ``config.fused_backend``).
  """

  batch = P(BATCH_AXIS)

  def local(plant, model, gains, fault, reference, q0, world, index):
    del world, index  # the fused engine runs the ideal loop (the spec refuses a [world])
    rows = gains.alpha.shape[0]
    tile = lambda tree: jax.tree.map(lambda x: jnp.broadcast_to(x, (rows,) + x.shape), tree)
    return fused.simulate_fused(plant, tile(model), gains, fault, tile(reference), config,
                                q0=None if q0 is None else tile(q0), backend=backend,
                                validate=False, batch_bucket=0)  # chunks are padded already

  specs = (batch, P(), batch, batch, P(), P(), batch, batch)
  sharded = jax.shard_map(local, mesh=mesh, in_specs=specs, out_specs=batch, check_vma=False)
  return jax.jit(sharded, in_shardings=tuple(NamedSharding(mesh, s) for s in specs),
                 out_shardings=NamedSharding(mesh, batch))


RUNNERS = {"xla": batched_rollout, "fused": fused_rollout}  # per engine of engines.table


def padded_batch(batch_size: int, num_devices: int) -> int:
  return -(-batch_size // num_devices) * num_devices


def chunk_inputs(plan, index: int, batch_size: int, padded: int):
  """(start, stop, (plant, gains, fault, world, rows)) of chunk ``index``, padded to
  ``padded`` rows; ``rows`` (padded,) uint32 are the rollouts' flat indices (the noise's
  key); world is None for the ideal loop."""
  start, stop = plan.grid(batch_size).range(index)
  rows = np.arange(start, stop)
  rows = np.concatenate([rows, np.full(padded - len(rows), stop - 1)])
  return start, stop, (*plan.inputs(rows), plan.world_rows(rows), rows.astype(np.uint32))


def my_chunks(num_chunks: int, completed: np.ndarray, process: int, processes: int):
  """(chunks of this process still to run, number already committed)."""
  mine = [i for i in range(num_chunks) if i % processes == process]
  todo = [i for i in mine if not completed[i]]
  return todo, len(mine) - len(todo)


def run_chunks(plan, store, *, progress: bool = True, mesh: Optional[Mesh] = None,
               on_compiled: Optional[Callable[[], object]] = None) -> RunStats:
  """Runs this process's unfinished chunks of ``plan`` and commits them to ``store``.

  ``on_compiled`` is called once the first chunk is compiled and dispatched,
  before the progress bar opens (the CLI stops its "compiling" line there).
  """
  mesh = mesh or local_mesh()
  processes, process = jax.process_count(), jax.process_index()
  batch_size = store.batch_size
  grid = plan.grid(batch_size)
  chunks, skipped = my_chunks(grid.num_chunks, store.completed(), process, processes)
  stats = RunStats(skipped_chunks=skipped, num_steps=plan.num_steps, devices=mesh.size,
                   processes=processes)
  todo, others = list(chunks), []

  def next_chunk() -> Optional[int]:
    """The next chunk this process claims; chunks other writers hold go to ``others``."""
    while todo:
      index = todo.pop(0)
      if _claim_unfinished(store, index):
        return index
      if store.completed()[index]:
        stats.skipped_chunks += 1
      else:
        others.append(index)
    return None

  first = next_chunk()
  if first is None:
    first = _wait_for_others(store, others, stats, take_over=True)
    if first is None:
      return stats
  # A sweep smaller than one chunk runs at its own size, not padded up to batch_size.
  padded = padded_batch(grid.max_rollouts, mesh.size)
  batch = NamedSharding(mesh, P(BATCH_AXIS))
  replicated = NamedSharding(mesh, P())
  model = jax.device_put(plan.model, replicated)
  reference = jax.device_put(plan.reference, replicated)
  q0 = jax.device_put(plan.q0, replicated)
  layout = result_layout(plan)
  engine = engine_table.resolve(plan.spec.engine, plant=plan.config.plant,
                               record_every=plan.config.record_every, reference=plan.reference,
                               batch=padded, world=plan.world, fault=plan.example_fault)
  fn = RUNNERS[engine](plan.config, mesh)

  def launch(index):
    start, stop, inputs = chunk_inputs(plan, index, batch_size, padded)
    plant, gains, fault, world, rows = jax.device_put(inputs, batch)
    return index, stop - start, fn(plant, model, gains, fault, reference, q0, world, rows)

  # The first call compiles (or finds the executable in a cache) and returns
  # once its chunk is dispatched; later calls return at once.
  t0 = time.perf_counter()
  pending = launch(first)
  t_run = time.perf_counter()
  stats.compile_s = t_run - t0
  stats.started = time.time()
  if on_compiled is not None:
    on_compiled()

  total = sum(b - a for a, b in (grid.range(i) for i in chunks))
  bar = tqdm(total=total, unit=" rollouts", desc=plan.spec.name, file=sys.stderr,
             disable=not progress, dynamic_ncols=True, smoothing=0.3)

  def commit(done):
    index, count, result = done
    values = chunk_values(jax.device_get(result), layout)
    store.write_chunk(index, {k: v[:count] for k, v in values.items()})
    store.release(index)
    stats.rollouts += count
    stats.chunks += 1
    bar.update(count)
    steps_per_s = stats.rollouts * plan.num_steps / (time.perf_counter() - t_run)
    bar.set_postfix_str(f"{steps_per_s:.3g} robot-steps/s")

  try:
    while True:
      index = next_chunk()
      if index is None:
        break
      running = launch(index)  # runs on the devices while the previous chunk is committed
      commit(pending)
      pending = running
    commit(pending)
    pending = None
    # Chunks other writers hold: wait for their commits, or take them over.
    while others:
      index = _wait_for_others(store, others, stats, take_over=True)
      if index is None:
        break
      commit(launch(index))
  finally:
    bar.close()
    if pending is not None:
      store.release(pending[0])
  stats.run_s = time.perf_counter() - t_run
  stats.finished = time.time()
  return stats


def _claim_unfinished(store, index: int) -> bool:
  """Claims chunk ``index`` unless it is committed: a writer that committed it and
  released its claim after this run read the completed mask leaves a claimable chunk
  that must not run twice (its claim is released again)."""
  if not store.claim(index):
    return False
  if store.completed()[index]:
    store.release(index)
    return False
  return True


def _wait_for_others(store, others: list, stats: RunStats, take_over: bool = False
                     ) -> Optional[int]:
  """Waits until the chunks in ``others`` (held by other writers) are committed.

  Returns:
    with ``take_over``, a chunk of ``others`` whose writer is gone, now claimed
    by this process (removed from ``others``); else None once all are committed.
  """
  while others:
    completed = store.completed()
    for index in [i for i in others if completed[i]]:
      others.remove(index)
      stats.skipped_chunks += 1
    for index in list(others):
      if take_over and _claim_unfinished(store, index):
        others.remove(index)
        return index
    if others:
      time.sleep(CLAIM_POLL_S)
  return None


# How long a process waits for the others at the end of a sweep: at most the
# longest process's remaining work, so generous.
GATHER_TIMEOUT_S = 24 * 3600
_gather_calls = [0]


def _coordination_client():
  """jax.distributed's coordination-service client (as JAX's array serialisation uses it)."""
  from jax._src import distributed  # pylint: disable=import-outside-toplevel
  return distributed.global_state.client


def gather_stats(stats: RunStats) -> list[RunStats]:
  """Every process's ``RunStats``; returns once every process has finished.

  All processes must call it, in the same order. It goes through the
  coordination service's key-value store rather than a device collective,
  whose set-up times out when processes arrive far apart (CPU Gloo: 30 s).
  """
  if jax.process_count() == 1:
    return [stats]
  client = _coordination_client()
  _gather_calls[0] += 1
  prefix = f"asmc_jax/sweep/{_gather_calls[0]}/stats"
  client.key_value_set(f"{prefix}/{jax.process_index()}", json.dumps(dataclasses.asdict(stats)))
  return [RunStats(**json.loads(client.blocking_key_value_get(
      f"{prefix}/{i}", GATHER_TIMEOUT_S * 1000))) for i in range(jax.process_count())]

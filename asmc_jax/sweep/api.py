"""Running a sweep: a spec in, a labelled dataset (in memory or a zarr store) out.

``load_spec`` validates a spec (``asmc_jax.sweep.spec``), ``execute`` expands
it (``asmc_jax.sweep.plan``), runs it in sharded chunks
(``asmc_jax.sweep.run``) and commits each chunk to its store
(``asmc_jax.sweep.store``); ``run_sweep`` is the two in one call.
"""

import dataclasses
import pathlib
import warnings
from typing import Optional

import jax
import xarray as xr

from asmc_jax.sweep.plan import expand
from asmc_jax.sweep.run import gather_stats, run_chunks
from asmc_jax.sweep.size import check_disk, check_size
from asmc_jax.sweep.spec import SweepSpec, parse
from asmc_jax.sweep.store import MemoryStore, ZarrStore


def load_spec(spec_or_path, *, quick: bool = False, size: Optional[int] = None,
              batch_size: Optional[int] = None, gains: Optional[str] = None,
              engine: Optional[str] = None, allow_large: Optional[bool] = None,
              robot: Optional[str] = None) -> SweepSpec:
  """A validated ``SweepSpec`` from a TOML path, a dict or a ``SweepSpec``.

  Args:
    spec_or_path: the spec.
    quick: merge the spec's ``[quick]`` table (a CPU-minutes size).
    size: number of random phi samples, or of points per phi level range.
    batch_size: rollouts per chunk (replaces ``run.batch_size``).
    gains: a gains JSON file (``asmc_jax.io.gains`` format) replacing
      ``controllers.gains_file``.
    engine: ``"xla"``, ``"fused"`` or ``"auto"`` (``engines.table``; replaces
      ``run.engine``).
    allow_large: run beyond the size limits (replaces ``run.allow_large``;
      see ``asmc_jax.sweep.size``).
    robot: a shipped model name or an MJCF / URDF file (relative to the working
      directory) replacing the spec's ``robot`` (``asmc_jax.spec.robot``).

  Raises:
    ValueError: naming the bad key or value, or the size beyond its limit.
  """
  return parse(spec_or_path, quick=quick, size=size, batch_size=batch_size, gains_file=gains,
               engine=engine, allow_large=allow_large, robot=robot)


@dataclasses.dataclass
class SweepRun:
  """A finished run: the results and how long this run took.

  Attributes:
    dataset: the labelled results (``load_results``).
    stats: one ``asmc_jax.sweep.run.RunStats`` per process.
    out: the store's path, or None for an in-memory run.
  """

  dataset: xr.Dataset
  stats: list
  out: Optional[str]

  def throughput(self) -> dict:
    """Rollouts/s and robot-steps/s of this run (all processes together)."""
    rollouts = sum(s.rollouts for s in self.stats)
    ran = [s for s in self.stats if s.chunks]
    if len(ran) > 1:  # from the first process's start to the last one's finish
      run_s = max(s.finished for s in ran) - min(s.started for s in ran)
    else:
      run_s = ran[0].run_s if ran else 0.0
    num_steps = self.stats[0].num_steps
    return {
        "rollouts_run": rollouts,
        "chunks_run": sum(s.chunks for s in self.stats),
        "chunks_skipped": sum(s.skipped_chunks for s in self.stats),
        "compile_s": max(s.compile_s for s in self.stats),
        "run_s": run_s,
        "rollouts_per_s": rollouts / run_s if run_s > 0 else None,
        "robot_steps_per_s": rollouts * num_steps / run_s if run_s > 0 else None,
        "num_steps": num_steps,
        "devices_per_process": self.stats[0].devices,
        "processes": len(self.stats),
        "backend": jax.default_backend(),
        "device_kind": jax.local_devices()[0].device_kind,
    }


def execute(spec: SweepSpec, out=None, *, progress: bool = False,
            on_compiled=None, variables=None) -> SweepRun:
  """Runs ``spec`` (resuming the store at ``out`` if it holds this sweep).

  With ``out=None`` the results stay in memory. Under ``jax.distributed``
  every process calls this with the same spec and ``out`` (a shared folder).
  ``on_compiled()`` is called once the first chunk has compiled, before the
  progress bar opens. ``variables``: the rollout variables of the returned
  dataset (``load_results``; None: all), e.g. ``summary.SUMMARY_VARIABLES``.

  Raises:
    FileExistsError: ``out`` holds another sweep (another robot, spec or batch size).
    ValueError: with ``out=None``, the results would not fit the memory limit
      (``asmc_jax.sweep.size.check_size``); the results would not fit the free
      space at ``out`` (``check_disk``).
    StoreDamagedError: ``out`` is damaged beyond what a rerun rebuilds.
    StoreFullError: the disk filled during the sweep (the committed chunks are kept).
  """
  check_size(spec.spec, in_memory=out is None)
  if spec.spec["simulation"]["dtype"] == "float64" and not jax.config.jax_enable_x64:
    jax.config.update("jax_enable_x64", True)
  plan = expand(spec)
  if out is None:
    if jax.process_count() > 1:
      raise ValueError("out=None keeps results in one process; give a shared out "
                       "folder under jax.distributed")
    store = MemoryStore(plan, spec.batch_size)
  else:
    new_store = not pathlib.Path(out).exists()
    if new_store:
      check_disk(spec.spec, out)
    store = ZarrStore.open_or_create(out, plan, spec.batch_size)
    damaged = store.verify(repair=True, process=jax.process_index(),
                           processes=jax.process_count())
    for index, problem in sorted(damaged.items()):
      warnings.warn(f"{out}: committed chunk {index} is damaged ({problem}); redoing it")
    if not new_store:
      done = store.progress()
      check_disk(spec.spec, out, 1 - done["rollouts_committed"] / done["num_rollouts"],
                 new_store=False)
  stats = run_chunks(plan, store, progress=progress, on_compiled=on_compiled)
  all_stats = gather_stats(stats)  # also waits for every process's commits
  if out is not None and jax.process_index() == 0:
    store.remove_partial_files()
  return SweepRun(dataset=store.dataset(variables), stats=all_stats,
                  out=None if out is None else str(out))


def run_sweep(spec_or_path, out=None, quick: bool = False, *, size: Optional[int] = None,
              batch_size: Optional[int] = None, gains: Optional[str] = None,
              engine: Optional[str] = None, allow_large: Optional[bool] = None,
              robot: Optional[str] = None, progress: bool = False) -> xr.Dataset:
  """Runs a sweep and returns its labelled results.

  Args:
    spec_or_path: TOML path, dict or ``SweepSpec``.
    out: zarr folder to write (resumed if it holds the same sweep); None keeps
      the results in memory.
    quick, size, batch_size, gains, engine, allow_large, robot: as in ``load_spec``.
    progress: show a progress bar on stderr.

  Returns:
    the ``xarray.Dataset`` of ``load_results``.

  Note:
    a ``float64`` spec turns on ``jax_enable_x64``.
  """
  spec = load_spec(spec_or_path, quick=quick, size=size, batch_size=batch_size, gains=gains,
                   engine=engine, allow_large=allow_large, robot=robot)
  return execute(spec, out, progress=progress).dataset

"""Robustness sweeps: thousands of fault vectors x plant errors x controllers.

A sweep is a TOML spec (``asmc_jax.sweep_spec``) expanded into a grid of
closed-loop rollouts (``asmc_jax.sweep_plan``), run in sharded chunks of
``jit(vmap(rollout))`` (``asmc_jax.sweep_run``) and stored as a labelled
``xarray.Dataset`` in zarr, one atomic commit per chunk
(``asmc_jax.sweep_store``). The public entry points::

  ds = run_sweep("sweeps/monte_carlo.toml", out="results/mc.zarr", quick=True)
  ds = load_results("results/mc.zarr")
  summarize(ds)["controllers"]["asmc"]["share_within"]

Every rollout is ``asmc_jax.rollout.rollout``; the sweep only chooses its
inputs. Aggregates leave diverged rollouts out (they count as not within
tolerance), so no NaN reaches a summary.
"""

import dataclasses
import json
import warnings
from typing import Optional

import jax
import numpy as np
import xarray as xr

from asmc_jax import sweep_plan
from asmc_jax import sweep_run
from asmc_jax import sweep_spec
from asmc_jax import sweep_store
from asmc_jax.sweep_spec import SweepSpec, parse
from asmc_jax.sweep_store import load_results

__all__ = ("SweepRun", "SweepSpec", "execute", "format_summary", "load_results",
           "load_spec", "run_sweep", "summarize", "summary_json")


def load_spec(spec_or_path, *, quick: bool = False, size: Optional[int] = None,
              batch_size: Optional[int] = None, gains: Optional[str] = None,
              engine: Optional[str] = None, allow_large: Optional[bool] = None) -> SweepSpec:
  """A validated ``SweepSpec`` from a TOML path, a dict or a ``SweepSpec``.

  Args:
    spec_or_path: the spec.
    quick: merge the spec's ``[quick]`` table (a CPU-minutes size).
    size: number of random phi samples, or of points per phi level range.
    batch_size: rollouts per chunk (replaces ``run.batch_size``).
    gains: a gains JSON file (``asmc_jax.gains_io`` format) replacing
      ``controllers.gains_file``.
    engine: ``"xla"`` or ``"fused"`` (replaces ``run.engine``).
    allow_large: run beyond the size limits (replaces ``run.allow_large``;
      see ``asmc_jax.sweep_spec``).

  Raises:
    ValueError: naming the bad key or value, or the size beyond its limit.
  """
  return parse(spec_or_path, quick=quick, size=size, batch_size=batch_size, gains_file=gains,
               engine=engine, allow_large=allow_large)


@dataclasses.dataclass
class SweepRun:
  """A finished run: the results and how long this run took.

  Attributes:
    dataset: the labelled results (``load_results``).
    stats: one ``sweep_run.RunStats`` per process.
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
            on_compiled=None) -> SweepRun:
  """Runs ``spec`` (resuming the store at ``out`` if it holds this sweep).

  With ``out=None`` the results stay in memory. Under ``jax.distributed``
  every process calls this with the same spec and ``out`` (a shared folder).
  ``on_compiled()`` is called once the first chunk has compiled, before the
  progress bar opens.

  Raises:
    FileExistsError: ``out`` holds another sweep or another batch size.
    ValueError: with ``out=None``, the results would not fit the memory limit
      (``sweep_spec.check_size``).
  """
  sweep_spec.check_size(spec.spec, in_memory=out is None)
  if spec.spec["simulation"]["dtype"] == "float64" and not jax.config.jax_enable_x64:
    jax.config.update("jax_enable_x64", True)
  plan = sweep_plan.expand(spec)
  if out is None:
    if jax.process_count() > 1:
      raise ValueError("out=None keeps results in one process; give a shared out "
                       "folder under jax.distributed")
    store = sweep_store.MemoryStore(plan, spec.batch_size)
  else:
    store = sweep_store.ZarrStore.open_or_create(out, plan, spec.batch_size)
    damaged = store.verify(repair=True, process=jax.process_index(),
                           processes=jax.process_count())
    for index, problem in sorted(damaged.items()):
      warnings.warn(f"{out}: committed chunk {index} is damaged ({problem}); redoing it")
  stats = sweep_run.run_chunks(plan, store, progress=progress, on_compiled=on_compiled)
  all_stats = sweep_run.gather_stats(stats)  # also waits for every process's commits
  if out is not None and jax.process_index() == 0:
    store.remove_partial_files()
  return SweepRun(dataset=store.dataset(), stats=all_stats,
                  out=None if out is None else str(out))


def run_sweep(spec_or_path, out=None, quick: bool = False, *, size: Optional[int] = None,
              batch_size: Optional[int] = None, gains: Optional[str] = None,
              engine: Optional[str] = None, allow_large: Optional[bool] = None,
              progress: bool = False) -> xr.Dataset:
  """Runs a sweep and returns its labelled results.

  Args:
    spec_or_path: TOML path, dict or ``SweepSpec``.
    out: zarr folder to write (resumed if it holds the same sweep); None keeps
      the results in memory.
    quick, size, batch_size, gains, engine, allow_large: as in ``load_spec``.
    progress: show a progress bar on stderr.

  Returns:
    the ``xarray.Dataset`` of ``load_results``.

  Note:
    a ``float64`` spec turns on ``jax_enable_x64``.
  """
  spec = load_spec(spec_or_path, quick=quick, size=size, batch_size=batch_size, gains=gains,
                   engine=engine, allow_large=allow_large)
  return execute(spec, out, progress=progress).dataset


def _quantile(values: np.ndarray, q: float) -> Optional[float]:
  return float(np.quantile(values, q)) if values.size else None


def summarize(ds: xr.Dataset, tolerance: Optional[float] = None) -> dict:
  """Per-controller robustness of a sweep's results.

  A rollout is within tolerance when it did not diverge and max|e| after the
  transient is at most ``tolerance`` on every joint. Statistics of max|e|
  (its max over joints) use the completed rollouts that did not diverge.

  Args:
    ds: results (``load_results`` / ``run_sweep``).
    tolerance: [rad]; defaults to the spec's ``summary.tolerance``.

  Returns:
    ``{"tolerance", "rollouts", "completed", "controllers": {label: {
    "rollouts", "within", "share_within", "diverged", "mean_max_error",
    "median_max_error", "p95_max_error", "max_max_error"}}}``; statistics
    are None where no rollout is left.
  """
  tolerance = float(ds.attrs.get("tolerance", 0.005) if tolerance is None else tolerance)
  worst = ds["max_abs_error"].max("joint")
  controllers = {}
  for label in ds["controller"].values:
    sel = {"controller": label}
    done = ds["completed"].sel(sel).values.ravel()
    diverged = ds["diverged"].sel(sel).values.ravel() & done
    kept = done & ~diverged
    errors = worst.sel(sel).values.ravel()[kept]
    within = int(np.sum(errors <= tolerance))
    count = int(done.sum())
    controllers[str(label)] = {
        "rollouts": count,
        "within": within,
        "share_within": within / count if count else None,
        "diverged": int(diverged.sum()),
        "mean_max_error": float(errors.mean()) if errors.size else None,
        "median_max_error": _quantile(errors, 0.5),
        "p95_max_error": _quantile(errors, 0.95),
        "max_max_error": float(errors.max()) if errors.size else None,
    }
  return {"tolerance": tolerance, "rollouts": int(ds["completed"].size),
          "completed": int(ds["completed"].sum()), "controllers": controllers}


def _fmt(value, spec: str) -> str:
  return "-" if value is None else format(value, spec)


def format_summary(ds: xr.Dataset, summary: dict, throughput: Optional[dict] = None) -> str:
  """The summary as a few lines of text."""
  dims = " x ".join(f"{ds.sizes[d]} {d}" for d in ds["completed"].dims)
  lines = [f"sweep {ds.attrs['name']}: {summary['completed']}/{summary['rollouts']} rollouts "
           f"({dims}), {ds.attrs['num_steps']} steps of {ds.attrs['dt']} s, "
           f"{ds.attrs['dtype']}",
           f"{'controller':<12} {'rollouts':>8} {'within ' + format(summary['tolerance'], 'g'):>12}"
           f" {'median max|e|':>14} {'p95 max|e|':>11} {'diverged':>8}"]
  for label, row in summary["controllers"].items():
    share = None if row["share_within"] is None else 100 * row["share_within"]
    lines.append(f"{label:<12} {row['rollouts']:>8} {_fmt(share, '.1f') + '%':>12} "
                 f"{_fmt(row['median_max_error'], '.3g'):>14} "
                 f"{_fmt(row['p95_max_error'], '.3g'):>11} {row['diverged']:>8}")
  if throughput is not None:
    if throughput["rollouts_run"]:
      lines.append(
          f"ran {throughput['rollouts_run']} rollouts in {throughput['run_s']:.1f} s "
          f"(+{throughput['compile_s']:.1f} s compile) on {throughput['processes']} process(es)"
          f" x {throughput['devices_per_process']} {throughput['backend']} device(s): "
          f"{throughput['rollouts_per_s']:.3g} rollouts/s, "
          f"{throughput['robot_steps_per_s']:.3g} robot-steps/s")
    else:
      lines.append("nothing to run: every chunk was already committed")
  return "\n".join(lines)


def summary_json(run: SweepRun, summary: dict) -> str:
  """The ``--summary-json`` document."""
  ds = run.dataset
  doc = {
      "name": ds.attrs["name"],
      "spec_hash": ds.attrs["spec_hash"],
      "out": run.out,
      "dims": {d: int(ds.sizes[d]) for d in ds["completed"].dims},
      "num_steps": ds.attrs["num_steps"],
      "dt": ds.attrs["dt"],
      "dtype": ds.attrs["dtype"],
      "summary": summary,
      "throughput": run.throughput(),
      "versions": {"asmc_jax": ds.attrs["asmc_jax_version"], "jax": ds.attrs["jax_version"]},
      "spec": ds.attrs["spec"],
  }
  return json.dumps(doc, indent=2)

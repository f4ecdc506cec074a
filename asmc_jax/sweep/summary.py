"""Per-controller robustness of a sweep's results, as numbers, text and JSON.

Aggregates leave diverged rollouts out (they count as not within tolerance),
so no NaN reaches a summary. The default tolerance is the spec's
``summary.tolerance`` (the paper's +-0.005 rad band, ``paper.TRACKING_BAND``).
"""

import json
from typing import Optional

import numpy as np
import xarray as xr

from asmc_jax.model import paper
from asmc_jax.sweep.api import SweepRun
from asmc_jax.sweep.store import load_results


# Each per-rollout quantity of the summary: (the rollout variable it reduces, how).
_REDUCTIONS = {
    "worst": ("max_abs_error", lambda ds: ds["max_abs_error"].max("joint")),
    "chattering": ("tau_variation", lambda ds: ds["tau_variation"].sum("joint")),
    "steady": ("steady_tau_variation", lambda ds: ds["steady_tau_variation"].sum("joint")),
    "max_tau": ("max_abs_tau", lambda ds: ds["max_abs_tau"].max("joint")),
    "ratio": ("final_psi_hat", lambda ds: float(ds.attrs["dt"]) * np.maximum(
        ds["final_psi_hat"] / ds["gain_boundary"], ds["gain_alpha"]).max("joint")),
    "diverged": ("diverged", lambda ds: ds["diverged"]),
}
# The rollout variables ``summarize`` reads (``load_results(path, variables=...)``).
SUMMARY_VARIABLES = tuple(name for name, _ in _REDUCTIONS.values())


def per_rollout(ds: xr.Dataset) -> xr.Dataset:
  """The summary's per-rollout quantities of results ``ds``: ``worst`` (max over the
  joints of max|e|), ``chattering`` and ``steady`` (sum over the joints of TV(tau_c),
  whole horizon and t >= transient), ``max_tau``, the stability ``ratio`` dt max(psi_hat(T)
  / a, alpha) over the joints, ``diverged`` and ``completed``; no ``joint`` dim."""
  out = xr.Dataset({key: reduce(ds) for key, (_, reduce) in _REDUCTIONS.items()},
                   attrs=ds.attrs)
  out["completed"] = ds["completed"]
  return out


def per_rollout_of_store(path) -> xr.Dataset:
  """``per_rollout`` of the store at ``path``, read one variable at a time: at most one
  per-joint variable in memory (a tenth of the results), not all of them."""
  parts = {}
  for key, (name, reduce) in _REDUCTIONS.items():
    ds = load_results(path, variables=[name])
    parts[key] = reduce(ds)
  out = xr.Dataset(parts, attrs=ds.attrs)
  out["completed"] = ds["completed"]
  return out


def _quantile(values: np.ndarray, q: float) -> Optional[float]:
  return float(np.quantile(values, q)) if values.size else None


def _kept_stats(kept: np.ndarray, arrays) -> dict:
  """Chattering (whole horizon and t >= transient), max |tau| and stability-ratio
  statistics of the ``kept`` rollouts; ``arrays`` are laid out as ``completed``."""
  keys = ("mean_chattering", "median_chattering", "mean_steady_chattering",
          "median_steady_chattering", "mean_max_tau", "max_max_tau", "max_stability_ratio")
  if not kept.any():
    return dict.fromkeys(keys)
  chattering, steady, max_tau, ratio = (np.asarray(x.values).ravel()[kept] for x in arrays)
  values = (chattering.mean(), np.median(chattering), steady.mean(), np.median(steady),
            max_tau.mean(), max_tau.max(), ratio.max())
  return dict(zip(keys, map(float, values)))


def summarize(ds: xr.Dataset, tolerance: Optional[float] = None) -> dict:
  """Per-controller robustness of a sweep's results.

  A rollout is within tolerance when it did not diverge and max|e| after the
  transient is at most ``tolerance`` on every joint. Statistics of max|e|
  (its max over joints) use the completed rollouts that did not diverge.

  Args:
    ds: results (``load_results`` / ``run_sweep``), or their ``per_rollout``
      quantities (``per_rollout_of_store`` reads those of a large store).
    tolerance: [rad]; defaults to the spec's ``summary.tolerance``.

  Returns:
    ``{"tolerance", "rollouts", "completed", "controllers": {label: {
    "rollouts", "within", "share_within", "diverged", "mean_max_error",
    "median_max_error", "p95_max_error", "max_max_error", "mean_chattering",
    "median_chattering", "mean_steady_chattering", "median_steady_chattering",
    "mean_max_tau", "max_max_tau", "max_stability_ratio"}}}``: chattering is
    sum_j TV(tau_c,j) over the horizon (steady: over t >= transient, without the
    start-up transient), max_tau max_j max |tau_c,j|, the stability ratio
    dt max(psi_hat(T) / a, alpha) over rollouts and joints (the sampled loop's
    gain inside the boundary layer; unstable at 2); statistics are None where no
    rollout is left.
  """
  if tolerance is None:
    tolerance = ds.attrs.get("tolerance", paper.TRACKING_BAND)
  tolerance = float(tolerance)
  if "worst" not in ds:
    ds = per_rollout(ds)
  worst, chattering, steady, max_tau, ratio = (
      ds[key] for key in ("worst", "chattering", "steady", "max_tau", "ratio"))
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
        **_kept_stats(kept, [x.sel(sel).transpose(*ds["completed"].sel(sel).dims)
                             for x in (chattering, steady, max_tau, ratio)]),
    }
  return {"tolerance": tolerance, "rollouts": int(ds["completed"].size),
          "completed": int(ds["completed"].sum()), "controllers": controllers}


def _fmt(value, spec: str) -> str:
  return "-" if value is None else format(value, spec)


def format_summary(ds: xr.Dataset, summary: dict, throughput: Optional[dict] = None) -> str:
  """The summary as a few lines of text."""
  dims = " x ".join(f"{ds.sizes[d]} {d}" for d in ds["completed"].dims)
  robot = ds.attrs.get("robot", "irb120")
  lines = [f"sweep {ds.attrs['name']} ({robot}, {ds.sizes['joint']} joints): "
           f"{summary['completed']}/{summary['rollouts']} rollouts "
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
      "robot": ds.attrs.get("robot", "irb120"),
      "robot_sha256": ds.attrs.get("robot_sha256", ""),
      "num_joints": int(ds.sizes["joint"]),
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

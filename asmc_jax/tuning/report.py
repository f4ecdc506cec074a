"""Checks and reports of tuned gains: dt halved, the sampled-loop margin, the
paper's cases, and the record of a run (``report.json``, ``log.jsonl``).
"""

import dataclasses
import hashlib
import os
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.control import controllers
from asmc_jax.io import gains as gains_io
from asmc_jax.model import paper
from asmc_jax.engines.config import RolloutConfig
from asmc_jax.tuning.run import StepRecord, TuneResult, placements, setup
from asmc_jax.tuning.loss import LossAux, Terms, bounded_ratio, evaluate
from asmc_jax.spec import world as spec_world
from asmc_jax.tuning.scenarios import Scenarios, paper_scenarios, sample_scenarios
from asmc_jax.tuning.spec import (TuneSpec, paper_gains, resolve_engine, robot_record,
                                  spec_to_dict, world_ranges)


def half_dt_config(config: RolloutConfig) -> RolloutConfig:
  """``config`` with the control sample time (and plant step) halved."""
  return dataclasses.replace(config, dt=config.dt / 2)


def half_dt_check(gains: controllers.Gains, scenarios: Scenarios, model, reference,
                  normalizers, spec: TuneSpec, q0=None) -> dict[str, float]:
  """Performance of ``gains`` at dt and at dt / 2 on the same scenarios (from ``q0``,
  None: zeros).

  The performance is the loss without the stability penalty (which depends on
  dt by design). Each of its terms is a time integral or a dt-independent sum,
  so gains that do not lean on the sampling give nearly the same value.

  Returns:
    ``{"performance", "performance_half_dt", "relative_change", "ok",
    "loss", "loss_half_dt"}``.
  """
  loss, aux = evaluate(gains, scenarios, model, reference, normalizers, spec.rollout,
                       spec.loss, resolve_engine(spec), q0)
  loss_half, aux_half = evaluate(gains, scenarios, model, reference, normalizers,
                                 half_dt_config(spec.rollout), spec.loss, resolve_engine(spec), q0)
  base, half = float(aux.performance), float(aux_half.performance)
  change = abs(half - base) / max(abs(base), 1e-30)
  return dict(performance=base, performance_half_dt=half, relative_change=change,
              ok=bool(change <= spec.half_dt_tolerance), loss=float(loss),
              loss_half_dt=float(loss_half))


def discrete_time_report(gains: controllers.Gains, aux: LossAux, dt: float,
                         margin: float) -> dict[str, Any]:
  """How close ``gains`` sit to the sampled-loop limit dt psi / a = 2.

  Returns:
    per-joint max over the batch of dt psi_hat_max / a and dt alpha, the max
    ratio, and flags ``within_margin`` (<= margin, up to the gains' rounding:
    a bound set at the margin, dt psi_max / a = margin, is within it) and
    ``unstable_sampled`` (>= 2, the explicit-sampling limit). With a finite
    bound psi_max the ratio is that of the bound (``loss.bounded_ratio``), which
    psi_hat reaches on some plant, at some time.
  """
  ratio = np.asarray(bounded_ratio(gains, aux.stability_ratio, dt)).max(axis=0)
  rounding = 4 * np.finfo(np.asarray(gains.boundary).dtype).eps
  psi_max = np.maximum(np.asarray(aux.metrics.final_psi_hat).max(axis=0),
                       np.asarray(gains.psi0))
  return dict(
      psi_over_a_dt=(dt * psi_max / np.asarray(gains.boundary)).tolist(),
      alpha_dt=(dt * np.asarray(gains.alpha)).tolist(),
      max_ratio=float(ratio.max()), margin=margin,
      within_margin=bool(ratio.max() <= margin * (1 + rounding)),
      unstable_sampled=bool(ratio.max() >= 2.0))


def summarize(aux: LossAux, loss: float, band: float = paper.TRACKING_BAND) -> dict[str, Any]:
  """Batch statistics of one evaluation, as plain floats: ``in_band`` is the true share
  of rollouts with every joint's max |e| (t >= transient) within ``band`` (diverged ones
  out), ``p95_max_abs_error`` the 95th percentile over rollouts of max_j max |e_j|."""
  m = aux.metrics
  live = ~np.asarray(m.diverged)
  mean = lambda x: float(np.mean(np.asarray(x)[live])) if live.any() else float("nan")
  worst_joint = np.max(np.asarray(m.max_abs_error), axis=-1)
  return dict(
      in_band=float(np.mean(live & (worst_joint <= band))),
      p95_max_abs_error=float(np.percentile(np.where(live, worst_joint, np.inf), 95)),
      loss=float(loss), performance=float(aux.performance),
      ise=mean(aux.terms.ise), soft_max=mean(aux.terms.soft_max),
      effort=mean(aux.terms.effort),
      chattering=mean(aux.terms.chattering),
      max_abs_error=mean(np.max(np.asarray(m.max_abs_error), axis=-1)),
      worst_max_abs_error=float(np.max(np.asarray(m.max_abs_error)[live])) if live.any()
      else float("nan"),
      soft_max_error=mean(np.mean(np.asarray(m.soft_max_error), axis=-1)),
      max_abs_tau=mean(np.max(np.asarray(m.max_abs_tau), axis=-1)),
      diverged=int((~live).sum()),
      max_stability_ratio=float(np.max(np.asarray(aux.stability_ratio))))


def evaluate_paper_cases(gains: controllers.Gains, model, reference,
                         spec: TuneSpec, q0=None) -> dict[str, list[float]]:
  """max |e| per joint after the transient (1 s) in the paper's normal, case 1 and case 2
  (Sec. 4; plant = nominal x 1.1; ``paper.case_phi`` for another number of joints),
  from ``q0`` (None: zeros).

  Returns:
    ``{case: [n floats]}`` plus ``"<case>_diverged"`` flags.
  """
  config = dataclasses.replace(spec.rollout, horizon=spec.paper_horizon,
                               transient=paper.TRANSIENT, checkpoint_every=0)
  scenarios = paper_scenarios(model, spec_world.to_world(spec.world, model.mass.dtype))
  ones = jnp.ones(len(Terms._fields), model.mass.dtype)
  _, aux = evaluate(gains, scenarios, model, reference, ones, config, spec.loss, resolve_engine(spec),
                    q0)
  out = {}
  for i, case in enumerate(paper.CASES):
    out[case] = np.asarray(aux.metrics.max_abs_error[i]).tolist()
    out[f"{case}_diverged"] = bool(aux.metrics.diverged[i])
  return out


# --- The record of a run ---------------------------------------------------------------


def step_log_line(record: StepRecord, wall_s: float) -> dict[str, Any]:
  """One line of ``log.jsonl``: ``record`` (times as ``step_s``, ``val_s``) and the wall
  time since the start of the run ``wall_s`` [s]."""
  line = dict(record._asdict())
  line["step_s"], line["val_s"] = line.pop("step_time"), line.pop("val_time")
  line["wall_s"] = wall_s
  return line


class Comparison(NamedTuple):
  """Candidate gains side by side: each dict maps a candidate's name (``"paper"``,
  ``"initial"`` where the initial gains are not the paper's, ``"tuned"``) to its entry.

  Attributes:
    gains: the ``Gains``.
    validation: ``summarize`` of the held-out batch.
    discrete_time: ``discrete_time_report`` on that batch.
    half_dt: ``half_dt_check`` on that batch.
    paper_cases: ``evaluate_paper_cases``.
    warnings: what the checks found wrong with the tuned gains, one sentence each.
    stress: ``summarize`` of fresh scenarios with plant errors of
      ``spec.stress_parameter_error`` ({} when 0).
  """

  gains: dict[str, controllers.Gains]
  validation: dict[str, dict]
  discrete_time: dict[str, dict]
  half_dt: dict[str, dict]
  paper_cases: dict[str, dict]
  warnings: list[str]
  stress: dict[str, dict] = {}


def candidate_gains(spec: TuneSpec, result: TuneResult, dtype) -> dict[str, controllers.Gains]:
  """The paper's gains, the initial ones unless they are the paper's, the tuned ones."""
  published = paper_gains(spec.controller, num_joints=spec.robot.num_joints, dtype=dtype)
  initial, tuned = result.initial_gains, result.gains
  published, initial, tuned = controllers.same_structure(published, initial, tuned)
  candidates = {"paper": published}
  if not all(np.allclose(a, b) for a, b in zip(jax.tree.leaves(initial),
                                                jax.tree.leaves(published))):
    candidates["initial"] = initial
  candidates["tuned"] = tuned
  return candidates


def tuned_gains_warnings(spec: TuneSpec, discrete_time: dict, half_dt: dict) -> list[str]:
  """Warnings on the tuned gains: past the sampled-loop margin, or a performance that
  moves with dt halved by more than ``spec.half_dt_tolerance``."""
  warnings = []
  if not discrete_time["within_margin"]:
    warnings.append(f"tuned gains exceed the discrete-time margin: dt max(psi/a, alpha) = "
                    f"{discrete_time['max_ratio']:.4g} > {spec.loss.stability_margin} "
                    "(the sampled loop is unstable at 2)")
  if not half_dt["ok"]:
    warnings.append(f"the tuned performance changes by {half_dt['relative_change']:.1%} "
                    f"with dt halved (tolerance {spec.half_dt_tolerance:.0%}): the gains "
                    "may rely on the sampling")
  return warnings


def compare(spec: TuneSpec, result: TuneResult) -> Comparison:
  """The paper's, the initial and the tuned gains on ``result``'s held-out batch, with
  dt halved, and in the paper's cases."""
  model, reference, _, key, _, q0 = setup(spec)
  candidates = candidate_gains(spec, result, model.mass.dtype)
  validation, discrete, half_dt, cases, stress = {}, {}, {}, {}, {}
  stressed = stress_scenarios(spec, model, key)
  # Placed as the run placed its batches, on the run's engine, so the run's validation
  # program is reused.
  place_rows, place_shared = placements(spec.train_size, spec.validation_size)
  val = place_rows(result.val)
  stressed = None if stressed is None else place_rows(stressed)
  shared = place_shared((model, reference, result.normalizers, q0))

  def on(gains, scenarios):
    """(loss, aux) of ``gains`` on a placed validation-sized batch."""
    return evaluate(place_shared(gains), scenarios, *shared[:3], spec.rollout, spec.loss,
                    result.engine, shared[3])

  for name, gains in candidates.items():
    loss, aux = on(gains, val)
    validation[name] = summarize(aux, float(loss), spec.loss.band)
    discrete[name] = discrete_time_report(gains, aux, spec.rollout.dt,
                                          spec.loss.stability_margin)
    half_dt[name] = half_dt_check(place_shared(gains), val, *shared[:3], spec, shared[3])
    cases[name] = evaluate_paper_cases(gains, model, reference, spec, q0)
    if stressed is not None:
      loss, aux = on(gains, stressed)
      stress[name] = summarize(aux, float(loss), spec.loss.band)
  warnings = tuned_gains_warnings(spec, discrete["tuned"], half_dt["tuned"])
  return Comparison(candidates, validation, discrete, half_dt, cases, warnings, stress)


def stress_scenarios(spec: TuneSpec, model, key) -> Optional[Scenarios]:
  """``spec.validation_size`` scenarios as the training ones but with plant errors of
  ``spec.stress_parameter_error``, from a key neither batch used; None when it is 0."""
  if not spec.stress_parameter_error:
    return None
  scenarios = dataclasses.replace(spec.scenarios, parameter_error=spec.stress_parameter_error)
  return sample_scenarios(jax.random.fold_in(key, 1), model, scenarios, spec.validation_size,
                          spec_world.to_world(spec.world, model.mass.dtype),
                          world_ranges(spec))


def _sha256(path: str) -> Optional[str]:
  try:
    with open(path, "rb") as f:
      return hashlib.sha256(f.read()).hexdigest()
  except OSError:
    return None


def run_metadata(spec: TuneSpec, result: TuneResult, config_path: str,
                 quick: bool) -> dict[str, Any]:
  """What ``gains.json`` records of the run that tuned its gains (the robot: its name,
  number of joints and, for a model file, the file's sha256 and name; the config's name
  and sha256). No absolute path of the machine it ran on is kept: the files are named by
  their base names and identified by their contents."""
  robot = robot_record(spec.robot)
  history = result.history
  # The training loss at the kept gains: the loss of the step after the one that made them.
  best_train = next((r.loss for r in history if r.step == result.best_step + 1), None)
  return dict(
      config=os.path.basename(config_path), config_sha256=_sha256(config_path),
      quick=quick, robot=robot, world=spec.world,
      controller=spec.controller,
      tuned=list(spec.params.tune), shared=list(spec.params.shared),
      optimizer=spec.optimizer.name, engine=result.engine, seed=spec.seed,
      dtype=spec.dtype, train_size=spec.train_size, validation_size=spec.validation_size,
      initial_val_loss=result.initial_val_loss, best_val_loss=result.best_val_loss,
      best_train_loss=best_train,
      best_step=result.best_step, steps_run=len(history),
      rollouts_run=history[-1].rollouts if history else 0,
      horizon=spec.rollout.horizon, dt=spec.rollout.dt, switching=spec.rollout.switching,
      versions=versions(), spec=_json_ready(spec_to_dict(spec)))


def _json_ready(value):
  """``value`` with what strict JSON cannot hold (objects, non-finite floats) as strings."""
  if isinstance(value, dict):
    return {str(k): _json_ready(v) for k, v in value.items()}
  if isinstance(value, (list, tuple)):
    return [_json_ready(v) for v in value]
  if isinstance(value, float) and not np.isfinite(value):
    return str(value)
  if value is None or isinstance(value, (bool, int, float, str)):
    return value
  return str(value)


def versions() -> dict[str, str]:
  """The versions of asmc_jax, JAX, optax and cmaes (where installed)."""
  from importlib import metadata  # pylint: disable=import-outside-toplevel
  out = {}
  for name in ("asmc-jax", "jax", "jaxlib", "optax", "cmaes"):
    try:
      out[name] = metadata.version(name)
    except metadata.PackageNotFoundError:
      continue
  return out


def run_report(spec: TuneSpec, result: TuneResult, comparison: Comparison,
               metadata: dict, tuning_seconds: float, wall_seconds: float) -> dict[str, Any]:
  """``report.json``: the spec, the history, the timings and ``comparison``.

  Args:
    tuning_seconds: wall time of ``tune`` (compilation included) [s].
    wall_seconds: wall time of the whole run so far (start-up included) [s].
  """
  history = result.history
  step_times = [r.step_time for r in history]
  return dict(
      metadata=metadata,
      spec=spec_to_dict(spec),
      stop_reason=result.stop_reason,
      tuning_seconds=tuning_seconds,
      wall_seconds=wall_seconds,
      median_step_seconds=float(np.median(step_times[1:] or step_times or [float("nan")])),
      first_step_seconds=step_times[0] if step_times else None,
      median_validation_seconds=float(np.median([r.val_time for r in history]))
      if history else None,
      normalizers=np.asarray(result.normalizers).tolist(),
      history=[r._asdict() for r in history],
      gains={n: gains_io.gains_to_dict(g) for n, g in comparison.gains.items()},
      validation=comparison.validation, stress=comparison.stress, half_dt=comparison.half_dt,
      discrete_time=comparison.discrete_time, paper_cases=comparison.paper_cases,
      warnings=comparison.warnings)

"""The paper's case study (Sec. 4): three fault cases x two controllers in one batch.

normal (phi = 1), case 1 (phi = 0.9) and case 2 (phi = [0.5, 0.8, 0.8, 0.5,
0.5, 0.5]), each with SMC (eq. 25) and ASMC (eqs. 8, 11), track eq. (24) on a
plant whose masses, centroids and inertia tensors are 10% off the controller's
nominal model, from q(0) = q'(0) = 0 at a 1 ms step.
"""

from typing import Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax import controllers
from asmc_jax import paper
from asmc_jax import validation
from asmc_jax.faults import Fault
from asmc_jax.robot import INERTIAL_FIELDS, irb120, scale_parameters
from asmc_jax.rollout import RolloutConfig, RolloutResult, simulate
from asmc_jax.trajectory import paper_reference

CASES = paper.CASES
CONTROLLERS = ("SMC", "ASMC")
TRACKING_BAND = paper.TRACKING_BAND
MAX_PLANT_ERROR = 100.0  # a plant 101 x the nominal parameters


class CaseStudy(NamedTuple):
  """Result of ``run_case_study``.

  Attributes:
    labels: (case, controller) of each batch entry, in batch order.
    result: batched ``RolloutResult`` (leading axis len(labels)).
    table: one row per label: case, controller, max_abs_error, rms_error,
      max_abs_tau (lists of n floats), diverged.
    config: the rollout options used.
    plant_error: the relative parameter error of the plant.
  """

  labels: tuple[tuple[str, str], ...]
  result: RolloutResult
  table: list[dict]
  config: RolloutConfig
  plant_error: float


def paper_gains(dtype=None) -> dict[str, controllers.Gains]:
  """The paper's gains: alpha = 15, a = 0.2; SMC k = 30; ASMC delta = 300, psi_hat(0) = 0."""
  return {"SMC": controllers.smc_gains(dtype=dtype),
          "ASMC": controllers.asmc_gains(dtype=dtype)}


def check_inputs(config: RolloutConfig, gains: Optional[Mapping[str, controllers.Gains]],
                 plant_error) -> None:
  """The checks of ``run_case_study``, without running anything.

  Raises:
    ValueError: an empty max|e| window (transient >= horizon), a plant error
      outside (-1, ``MAX_PLANT_ERROR``], or gains of an unknown controller or
      out of range.
  """
  if not isinstance(config, RolloutConfig):
    raise ValueError(f"config={config!r} is not allowed; give an asmc_jax.RolloutConfig")
  validation.check_window(config)
  if not config.record_every:
    raise ValueError(f"config.record_every={config.record_every} is not allowed; the case "
                     "study plots time series, so it must be >= 1")
  if (isinstance(plant_error, bool) or not isinstance(plant_error, (int, float, np.floating))
      or not np.isfinite(plant_error) or not -1.0 < plant_error <= MAX_PLANT_ERROR):
    raise ValueError(f"plant_error={plant_error!r} is not allowed; it must be a finite number "
                     f"in (-1, {MAX_PLANT_ERROR}]")
  for name, g in (gains or {}).items():
    validation.check_choice("gains key", name, CONTROLLERS)
    validation.check_gains(g, paper.NUM_JOINTS)
    if name == "SMC" and np.any(np.asarray(g.delta) != 0):
      raise ValueError(f"gains['SMC'].delta={np.asarray(g.delta).tolist()} is not allowed; "
                       "SMC has delta = 0")


def run_case_study(config: RolloutConfig = RolloutConfig(),
                   gains: Optional[Mapping[str, controllers.Gains]] = None,
                   plant_error: float = paper.PLANT_ERROR,
                   error_fields=INERTIAL_FIELDS,
                   dtype=None) -> CaseStudy:
  """Runs the six closed loops of the case study in one batched call.

  Args:
    config: rollout options (1 ms, 4 s, RK4, sat switching by default).
    gains: gains per controller name ("SMC", "ASMC"); the paper's by default.
    plant_error: relative error of the plant parameters (0.1: "an error of
      10% in all parameters", as a factor 1.1).
    error_fields: which parameters carry the error (masses, centroids and
      inertia tensors by default; DH lengths stay nominal).
    dtype: floating dtype; JAX's default if None.

  Returns:
    the ``CaseStudy``.
  """
  check_inputs(config, gains, plant_error)
  model = irb120(dtype)
  dtype = model.mass.dtype
  plant = scale_parameters(model, 1.0 + plant_error, error_fields)
  gains = dict(paper_gains(dtype), **(gains or {}))
  labels = tuple((case, name) for name in CONTROLLERS for case in CASES)
  phi = jnp.asarray([paper.CASE_PHI[case] for case, _ in labels], dtype)
  stacked = jax.tree.map(lambda *g: jnp.stack([jnp.asarray(x, dtype) for x in g]),
                         *[gains[name] for _, name in labels])
  fault = Fault(phi=phi, onset=jnp.zeros(len(labels), dtype))
  result = simulate(plant, model, stacked, fault, paper_reference(dtype), config)
  result = jax.device_get(result)
  return CaseStudy(labels=labels, result=result, table=summary_table(labels, result),
                   config=config, plant_error=plant_error)


def summary_table(labels, result: RolloutResult) -> list[dict]:
  """Per-rollout rows of the summary: per-joint max |e| (t >= transient), RMS, max |tau|."""
  m = result.metrics
  rows = []
  for i, (case, name) in enumerate(labels):
    rows.append(dict(
        case=case, controller=name,
        max_abs_error=np.asarray(m.max_abs_error[i]).tolist(),
        rms_error=np.asarray(m.rms_error[i]).tolist(),
        max_abs_tau=np.asarray(m.max_abs_tau[i]).tolist(),
        diverged=bool(m.diverged[i])))
  return rows


def _row(table, case, controller):
  return next(r for r in table if r["case"] == case and r["controller"] == controller)


def check_claims(table: list[dict], band: float = TRACKING_BAND) -> list[dict]:
  """The paper's claims (Sec. 4), checked against a summary table.

  Returns:
    one dict per claim: ``claim`` (text), ``holds`` (bool), ``detail`` (numbers).
  """
  err = lambda case, c: np.asarray(_row(table, case, c)["max_abs_error"])
  fmt = lambda x: "[" + ", ".join(f"{v:.4f}" for v in x) + "]"
  claims = []
  normal = np.maximum(err("normal", "SMC"), err("normal", "ASMC"))
  claims.append(dict(
      claim=f"normal case: both controllers track (max |e| < {band} rad on all joints)",
      holds=bool((normal < band).all()), detail=f"worse of the two per joint {fmt(normal)}"))
  smc1, asmc1 = err("case1", "SMC"), err("case1", "ASMC")
  claims.append(dict(
      claim="case 1: ASMC's errors are below SMC's on every joint",
      holds=bool((asmc1 < smc1).all()),
      detail=f"SMC {fmt(smc1)}, ASMC {fmt(asmc1)}"))
  smc2, asmc2 = err("case2", "SMC"), err("case2", "ASMC")
  lost = [0, 3, 4, 5]
  claims.append(dict(
      claim=f"case 2: SMC loses tracking on joints 1, 4, 5, 6 (max |e| > 10x {band} rad)",
      holds=bool((smc2[lost] > 10 * band).all()), detail=f"SMC {fmt(smc2)}"))
  claims.append(dict(
      claim=f"case 2: ASMC stays within +-{band} rad on all joints",
      holds=bool((asmc2 < band).all()), detail=f"ASMC {fmt(asmc2)}"))
  return claims


def format_table(table: list[dict], transient: float) -> str:
  """The summary as a Markdown table (max |e| per joint in mrad)."""
  n = len(table[0]["max_abs_error"])
  head = (["case", "controller"] + [f"max\\|e{j + 1}\\| [mrad]" for j in range(n)]
          + ["RMS e [mrad]", "max \\|τ\\| [N m]"])
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  for r in table:
    cells = [r["case"], r["controller"]]
    cells += [f"{1e3 * v:.2f}" for v in r["max_abs_error"]]
    cells += [f"{1e3 * float(np.sqrt(np.mean(np.square(r['rms_error'])))):.2f}",
              f"{max(r['max_abs_tau']):.1f}"]
    if r["diverged"]:
      cells[1] += " (diverged)"
    lines.append("| " + " | ".join(cells) + " |")
  lines.append(f"\nmax |e| over t >= {transient:g} s; RMS over the same window, all joints; "
               "max |τ| over the horizon and all joints.")
  return "\n".join(lines)

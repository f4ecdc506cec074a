"""A tuning problem: its frozen dataclasses, their checks and the TOML reader.

``TuneSpec`` and its sections are static arguments of ``jit`` (a change
recompiles). ``load_spec`` reads ``tuning/*.toml`` through ``spec_from_dict``;
``check_spec`` refuses an inconsistent spec, naming the option.

The top-level ``robot`` key (``asmc_jax.spec.robot``: a shipped name or an
MJCF / URDF file relative to the config's folder; default ``"irb120"``) sets
the scenarios' plant, the controller's model, the reference and n, the
length of every per-joint list (``init``, ``scenarios.phi_list``,
``[reference]``).
"""

import dataclasses
import math
import os
from typing import Any, Mapping, Optional

import jax.numpy as jnp
import numpy as np

from asmc_jax import validation
from asmc_jax.control import controllers
from asmc_jax.control.controllers import paper_gains
from asmc_jax.io import gains as gains_io
from asmc_jax.model import paper
from asmc_jax.spec import schema, robot as spec_robot
from asmc_jax.model.robot import INERTIAL_FIELDS
from asmc_jax.engines.config import RolloutConfig
from asmc_jax.engines import table as engine_table
from asmc_jax.engines.fused import step as fused_step
from asmc_jax.model.world import World
from asmc_jax.spec import world as spec_world
from asmc_jax.spec.robot import RobotRef
from asmc_jax.model.trajectory import Sinusoid

ENGINES = engine_table.CHOICES
CONTROLLERS = ("asmc", "smc")
TUNABLE = {"asmc": ("alpha", "boundary", "delta", "psi0", "psi_max"),
           "smc": ("alpha", "boundary", "psi0")}
TRANSFORMS = ("log", "softplus")
RISKS = ("mean", "cvar", "quantile")
OPTIMIZERS = ("adam", "adamw", "sgd", "cmaes")
CONSTRAINTS = ("penalty", "augmented_lagrangian")
CHATTERING_WINDOWS = ("horizon", "transient")  # LossSpec.chattering_window
# Batch means with a budget (``LossSpec.chattering_budget``, ``effort_budget``), in
# the order of ``LossAux.violation``.
BUDGETED = ("chattering", "effort")
PHI_DISTRIBUTIONS = ("uniform", "list")
PAPER_PLANT_SCALE = paper.PLANT_SCALE
# Scenarios per batch above which a spec is refused unless ``allow_large``
# (``batch.allow_large = true``): each is a rollout per step, its reverse pass kept.
MAX_SCENARIOS = 10**6
# The loss's weighted per-rollout terms (``LossSpec`` fields), in the order of ``Terms``.
WEIGHTS = ("ise_weight", "soft_max_weight", "effort_weight", "chattering_weight",
           "max_error_weight", "band_weight", "saturation_weight")
# Terms whose scale is 1 whatever the start (a share, or seconds that may be 0 there).
UNSCALED = ("band", "saturation")


@dataclasses.dataclass(frozen=True)
class ParamSpec:
  """Which gains are tuned and how they are kept positive.

  Attributes:
    tune: names of tuned ``Gains`` fields (SMC: alpha, boundary, psi0; ASMC:
      also delta).
    shared: tuned fields with one value for all joints.
    transform: ``"log"`` (gain = exp(theta)) or ``"softplus"``.
  """

  tune: tuple[str, ...] = ("alpha", "boundary", "delta")
  shared: tuple[str, ...] = ()
  transform: str = "log"


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
  """The distribution of training and validation scenarios.

  Attributes:
    phi: ``"uniform"`` (phi ~ U[phi_low, phi_high]^n) or ``"list"`` (cycle
      through ``phi_list``; a batch of L x P rollouts pairs every phi with P
      plants).
    phi_low, phi_high: bounds of the uniform distribution, in [0, 1].
    phi_list: fault vectors for ``"list"``, each of length n.
    onset_low, onset_high: fault onset ~ ``U[onset_low, onset_high]`` [s].
    plant_scale: the plants are the nominal robot scaled by this (1.1 is the
      paper's "10 % error in all parameters") ...
    parameter_error: ... then given independent errors U[-e, e].
    fields: perturbed plant fields (``asmc_jax.model.parameters.perturbable_fields``).
  """

  phi: str = "uniform"
  phi_low: float = 0.5
  phi_high: float = 1.0
  phi_list: tuple[tuple[float, ...], ...] = ()
  onset_low: float = 0.0
  onset_high: float = 0.0
  plant_scale: float = 1.0
  parameter_error: float = 0.1
  fields: tuple[str, ...] = INERTIAL_FIELDS


@dataclasses.dataclass(frozen=True)
class LossSpec:
  """Per-rollout cost, the risk measure over the batch, and budgets (static: recompiles).

  Attributes:
    ise_weight: weight of sum_j int e_j^2 dt over the horizon.
    soft_max_weight: weight of the mean over joints of the smooth max |e_j|
      for t >= transient.
    effort_weight: weight of sum_j int tau_j^2 dt.
    chattering_weight: weight of the total variation of tau_c.
    chattering_window: where the chattering term and budget count TV(tau_c):
      ``"horizon"`` (``Metrics.tau_variation``, the start-up transient
      included) or ``"transient"`` (``Metrics.steady_tau_variation``, t >=
      ``rollout.transient``).
    max_error_weight: weight of max_j max |e_j| for t >= transient (the
      reported metric itself; its derivative is that of the sample attaining
      the max). With ``risk = "quantile"`` this makes the loss a quantile of
      max |e|.
    band_weight: weight of 1 - (the smooth indicator that every joint stays
      within ``band``): the batch mean of this term is 1 - a smooth share of
      scenarios in the band. The indicator is prod_j sigmoid((band - max|e_j|)
      / (band_temperature band)); not normalised (it is a share already).
    band: the tracking band [rad] (the paper's 0.005).
    band_temperature: width of the sigmoid, relative to ``band``.
    risk: ``"mean"``, ``"cvar"`` (mean of the worst ``cvar_fraction``) or
      ``"quantile"`` (the ``quantile``-quantile of the costs, linear
      interpolation; its derivative is that of the neighbouring order
      statistics; CVaR at the same level is its smooth upper bound).
    cvar_fraction: beta in (0, 1].
    quantile: level in (0, 1) of ``risk = "quantile"``.
    chattering_budget: a budget on the batch mean of sum_j TV(tau_c,j) [N m];
      0: none.
    effort_budget: a budget on the batch mean of sum_j int tau_j^2 dt
      [N^2 m^2 s]; 0: none.
    constraint: how budgets enter: ``"penalty"`` (rho / 2 relu(g)^2, with
      g = mean / budget - 1) or ``"augmented_lagrangian"`` (the
      Powell-Hestenes-Rockafellar term (relu(lambda + rho g)^2 - lambda^2) /
      (2 rho), lambda <- relu(lambda + rho g) after every gradient step).
      Validation and CMA-ES use the penalty (lambda = 0) as a fixed merit
      function.
    constraint_weight: rho.
    stability_margin: allowed dt max(psi / a, alpha) (with a finite bound
      ``Gains.psi_max``, of psi_max itself: ``loss.bounded_ratio``).
    stability_weight: weight of the squared hinge past the margin.
    divergence_penalty: cost added to a diverged rollout (no gradient; it
      keeps truncated accumulators from looking cheap).
    trust_ratio: a rollout whose largest dt max(psi / a, alpha) exceeds this
      contributes to the gradient only through its stability penalty, taken
      with the trajectory held fixed: the derivative through a loop this close
      to the sampling limit grows geometrically with the horizon (measured on
      the IRB 120 over 2 s: |grad| ~1e3 below 1.25, 1e9 to inf above 1.5).
    outlier_factor: a rollout whose gradient row, measured as
      |gains * d cost_b / d gains| (the derivative in log-gain units, over
      every gain), exceeds this many times the median of the batch's rows
      (those not dropped already) is treated like one past ``trust_ratio``;
      0: off. Near the sampled
      limit a few rollouts' rows can be 1e5-1e6 times the median (the bounded
      law at dt psi_max / a = 1.8 on 32 scenarios of 4 s: 2 of 32), and after
      clipping the step follows them alone.
    saturation_weight: weight of the mean over joints of the time the drive spends
      at its torque limit (``Metrics.time_saturated``) [s]; not normalised. Only a
      ``[world]`` with a torque limit saturates. The time is piecewise constant in
      the gains (its derivative is 0), so this term steers ``optimizer.name =
      "cmaes"`` only, and a gradient method refuses it.
    normalizers: the seven terms' scales, in the order of ``WEIGHTS`` (ise,
      soft_max, effort, chattering, max_error, band, saturation; each weighted term is
      divided by its scale); empty (the default): the batch means of the raw
      terms at the initial gains on the first training batch
      (``normalizers_for``). The objective then depends on the start: a run
      warm-started from another's gains, given that run's ``normalizers`` (in
      its ``report.json``), minimises the same loss.
  """

  ise_weight: float = 1.0
  soft_max_weight: float = 0.0
  effort_weight: float = 0.0
  chattering_weight: float = 0.0
  chattering_window: str = "horizon"
  max_error_weight: float = 0.0
  band_weight: float = 0.0
  saturation_weight: float = 0.0
  band: float = paper.TRACKING_BAND
  band_temperature: float = 0.1
  risk: str = "mean"
  cvar_fraction: float = 0.25
  quantile: float = 0.95
  chattering_budget: float = 0.0
  effort_budget: float = 0.0
  constraint: str = "penalty"
  constraint_weight: float = 10.0
  stability_margin: float = 0.5
  stability_weight: float = 100.0
  divergence_penalty: float = 10.0
  trust_ratio: float = 1.0
  outlier_factor: float = 0.0
  normalizers: tuple[float, ...] = ()

  @property
  def budgets(self) -> tuple[float, ...]:
    """The budgets in the order of ``BUDGETED`` (0: none)."""
    return (self.chattering_budget, self.effort_budget)


@dataclasses.dataclass(frozen=True)
class OptimizerSpec:
  """The optimiser (optax, or CMA-ES), clipping and stopping rules.

  Attributes:
    name: ``"adam"``, ``"adamw"``, ``"sgd"`` (gradient steps through the
      rollouts) or ``"cmaes"`` (the gradient-free baseline: CMA-ES over the
      same theta and the same loss, one generation per step,
      ``asmc_jax.tuning.cma_es``).
    learning_rate: step size in theta (log-gains: relative change per step).
    steps: maximum number of optimisation steps (CMA-ES: generations).
    clip_norm: ``optax.clip_by_global_norm`` threshold.
    patience: stop after this many validations without improvement; 0 never.
    min_improvement: relative decrease of the validation loss that counts.
    eval_every: validate every this many steps.
    max_rejections: stop after this many consecutive non-finite steps.
    resample: draw a fresh training batch every step (else one fixed batch).
    max_seconds: stop once this much wall time has passed since the first
      step started (0: no limit); for comparisons at equal device time.
    population: CMA-ES candidates per generation (0: 4 + floor(3 ln d) for
      d tuned parameters).
    sigma: CMA-ES initial step size, in theta units (log-gains: ~relative).
  """

  name: str = "adam"
  learning_rate: float = 0.05
  steps: int = 100
  clip_norm: float = 1.0
  patience: int = 20
  min_improvement: float = 1e-4
  eval_every: int = 1
  max_rejections: int = 10
  resample: bool = False
  max_seconds: float = 0.0
  population: int = 0
  sigma: float = 0.3


@dataclasses.dataclass(frozen=True)
class TuneSpec:
  """A whole tuning problem; ``load_spec`` reads it from TOML.

  Attributes:
    controller: ``"asmc"`` or ``"smc"``.
    robot: the robot (``asmc_jax.spec.robot.RobotRef``; the irb120 by default).
    init: initial gains (the paper's on the robot's n joints unless the config
      gives others).
    reference: the desired trajectory, (n,) float64 leaves; None: eq. (24) on the
      irb120, else the robot's ``range_reference`` (``spec_from_dict`` fills it in).
    rollout: static rollout options (``record_every`` is forced to 0).
    params, scenarios, loss, optimizer: see their classes.
    train_size, validation_size: batch sizes.
    seed: PRNG seed of the scenarios.
    dtype: ``"float32"`` or ``"float64"``.
    paper_horizon: horizon of the paper-case evaluation [s].
    half_dt_tolerance: allowed relative change of the validation loss with dt halved.
    stress_parameter_error: the tuned gains are also evaluated on
      ``validation_size`` fresh scenarios whose plants carry U[-e, e] errors with
      this e (outside the training range when larger than
      ``scenarios.parameter_error``); 0 skips it.
    allow_large: allow batches above ``MAX_SCENARIOS``.
    engine: ``"xla"`` (reverse mode through ``rollout``; any plant),
      ``"fused"`` (the fused engine's adjoint: one thread per rollout on a GPU;
      pure-JAX plant) or ``"auto"`` (fused on a GPU for batches of at least
      ``engines.table.AUTO_FUSED_MIN_BATCH``, else XLA: ``resolve_engine``).
    world: the training world, a normalised ``[world]`` table (``spec.world``: torque
      limits, sensing, delays), the same for training, validation and the paper's
      cases but for its ``ranges``: numeric keys each training and validation scenario
      draws from U[low, high] (the paper's cases take the table's values); None: the
      paper's ideal loop. The fused engine runs the ideal loop only.
  """

  controller: str = "asmc"
  robot: RobotRef = RobotRef()
  init: Optional[controllers.Gains] = dataclasses.field(default=None, compare=False)
  reference: Optional[Sinusoid] = dataclasses.field(default=None, compare=False)
  rollout: RolloutConfig = RolloutConfig(horizon=2.0, record_every=0)
  params: ParamSpec = ParamSpec()
  scenarios: ScenarioSpec = ScenarioSpec()
  loss: LossSpec = LossSpec()
  optimizer: OptimizerSpec = OptimizerSpec()
  train_size: int = 16
  validation_size: int = 16
  seed: int = 0
  dtype: str = "float32"
  paper_horizon: float = 4.0
  half_dt_tolerance: float = 0.05
  stress_parameter_error: float = 0.0
  allow_large: bool = False
  engine: str = "xla"
  world: Optional[dict] = None


def world_ranges(spec: TuneSpec) -> dict:
  """The world's keys each scenario draws (name -> [low, high]); {} if none."""
  return {} if spec.world is None else spec.world.get("ranges", {})


def resolve_engine(spec: TuneSpec) -> str:
  """``"xla"`` or ``"fused"``: ``spec.engine``, with ``"auto"`` decided for the
  training batch on this process's default backend (``engines.table.resolve``)."""
  any_sinusoid = Sinusoid(*(jnp.zeros(1),) * len(Sinusoid._fields))
  return engine_table.resolve(spec.engine, plant=spec.rollout.plant,
                              record_every=spec.rollout.record_every,
                              reference=any_sinusoid, batch=spec.train_size,
                              world=None if spec.world is None else World())


def check_positive_start(gains: controllers.Gains, params: ParamSpec) -> None:
  """Every tuned gain starts > 0, as the log / softplus reparameterisation needs."""
  for name in params.tune:
    if getattr(gains, name) is None:
      raise ValueError(f"cannot tune {name}: it has no initial value (None: psi_hat "
                       f"unbounded); set init.{name} in the config")
    value = np.asarray(getattr(gains, name))
    if np.any(value <= 0):
      raise ValueError(f"cannot tune {name}: its initial value {value.tolist()} is not > 0 "
                       f"(the {params.transform} reparameterisation needs a positive "
                       f"start); set init.{name} > 0 in the config")


def check_spec(spec: TuneSpec) -> None:
  """Raises ``ValueError`` naming the first inconsistent option of ``spec``."""
  if not isinstance(spec.robot, RobotRef):
    raise ValueError(f"robot={spec.robot!r} is not allowed; give an asmc_jax.spec.robot."
                     "RobotRef (spec_robot.resolve('robot', name_or_path))")
  n = spec.robot.num_joints
  note = spec_robot.joints_note(spec.robot)
  schema.check_field_types("", spec)
  for section in ("params", "scenarios", "loss", "optimizer"):
    schema.check_field_types(section, getattr(spec, section))
  for i, phi in enumerate(spec.scenarios.phi_list):
    if not isinstance(phi, (tuple, list)) or not all(map(schema.is_number, phi)):
      schema.fail(f"scenarios.phi_list[{i}]", phi, f"it must be a list of {n} numbers{note}")
  if not isinstance(spec.rollout, RolloutConfig):
    raise ValueError(f"rollout={spec.rollout!r} is not allowed; give a RolloutConfig")
  validation.check_window(spec.rollout, "rollout.")
  for name in ("train_size", "validation_size"):
    size = getattr(spec, name)
    if isinstance(size, int) and size > MAX_SCENARIOS and not spec.allow_large:
      raise ValueError(f"{name} (batch.{name.split('_')[0]})={size} is not allowed; at most "
                       f"{MAX_SCENARIOS} scenarios per "
                       "batch (each is a rollout per step); set batch.allow_large = true "
                       "to run it anyway")
  validation.check_choice("controller", spec.controller, CONTROLLERS)
  p = spec.params
  schema.names("params.tune", p.tune, TUNABLE[spec.controller])
  if not p.tune:
    raise ValueError("params.tune is empty; name at least one of "
                     f"{TUNABLE[spec.controller]}")
  for name in schema.names("params.shared", p.shared):
    if name not in p.tune:
      raise ValueError(f"params.shared entry {name!r} is not tuned; tuned: {p.tune}")
  validation.check_choice("params.transform", p.transform, TRANSFORMS)
  s = spec.scenarios
  validation.check_choice("scenarios.phi", s.phi, PHI_DISTRIBUTIONS)
  validation.check_in_range("scenarios.phi_low", s.phi_low, 0.0, 1.0)
  validation.check_in_range("scenarios.phi_high", s.phi_high, 0.0, 1.0)
  if s.phi_low > s.phi_high:
    raise ValueError(f"scenarios.phi_low={s.phi_low} exceeds phi_high={s.phi_high}")
  if s.phi == "list":
    if not s.phi_list:
      raise ValueError("scenarios.phi='list' needs a non-empty scenarios.phi_list")
    for i, phi in enumerate(s.phi_list):
      if len(phi) != n:
        raise ValueError(f"scenarios.phi_list[{i}] has {len(phi)} entries; expected {n}"
                         f"{note}")
      validation.check_in_range(f"scenarios.phi_list[{i}]", phi, 0.0, 1.0)
  validation.check_finite_scalar("scenarios.onset_low", s.onset_low)
  validation.check_finite_scalar("scenarios.onset_high", s.onset_high)
  if not 0.0 <= s.onset_low <= s.onset_high:
    raise ValueError(f"scenarios onset range [{s.onset_low}, {s.onset_high}] is not "
                     "allowed; it must satisfy 0 <= onset_low <= onset_high")
  validation.check_positive_scalar("scenarios.plant_scale", s.plant_scale)
  validation.check_in_range("scenarios.parameter_error", s.parameter_error, 0.0, 0.9)
  schema.names("scenarios.fields", s.fields, spec_robot.perturbable_fields(spec.robot))
  l = spec.loss
  validation.check_choice("loss.risk", l.risk, RISKS)
  if not 0.0 < l.cvar_fraction <= 1.0:
    raise ValueError(f"loss.cvar_fraction={l.cvar_fraction} is not allowed; it must be in (0, 1]")
  if not 0.0 < l.quantile < 1.0:
    raise ValueError(f"loss.quantile={l.quantile} is not allowed; it must be in (0, 1)")
  for name in WEIGHTS + ("stability_weight", "divergence_penalty", "chattering_budget",
                         "effort_budget"):
    value = getattr(l, name)
    validation.check_finite_scalar(f"loss.{name}", value)
    if value < 0:
      raise ValueError(f"loss.{name}={value} is not allowed; it must be >= 0")
  if sum(getattr(l, name) for name in WEIGHTS) <= 0:
    raise ValueError(f"loss weights are all zero; give one of {', '.join(WEIGHTS)} > 0")
  validation.check_positive_scalar("loss.band", l.band)
  validation.check_positive_scalar("loss.band_temperature", l.band_temperature)
  validation.check_choice("loss.constraint", l.constraint, CONSTRAINTS)
  validation.check_choice("loss.chattering_window", l.chattering_window, CHATTERING_WINDOWS)
  validation.check_positive_scalar("loss.constraint_weight", l.constraint_weight)
  validation.check_positive_scalar("loss.stability_margin", l.stability_margin)
  validation.check_positive_scalar("loss.trust_ratio", l.trust_ratio)
  validation.check_finite_scalar("loss.outlier_factor", l.outlier_factor)
  if l.outlier_factor != 0 and l.outlier_factor <= 1:
    raise ValueError(f"loss.outlier_factor={l.outlier_factor} is not allowed; it must be > 1 "
                     "(a multiple of the median row), or 0 (off)")
  if l.normalizers and (len(l.normalizers) != len(WEIGHTS) or not all(
      schema.is_number(x) and math.isfinite(x) and x > 0 for x in l.normalizers)):
    schema.fail("loss.normalizers", list(l.normalizers),
                f"it must be empty or {len(WEIGHTS)} finite numbers > 0, the scales of "
                f"{', '.join(w.removesuffix('_weight') for w in WEIGHTS)} (a report.json's "
                "normalizers)")
  o = spec.optimizer
  validation.check_choice("optimizer.name", o.name, OPTIMIZERS)
  if l.saturation_weight > 0 and o.name != "cmaes":
    raise ValueError(f"loss.saturation_weight={l.saturation_weight} is not allowed with "
                     f"optimizer.name={o.name!r}: the time saturated is piecewise constant in "
                     "the gains (its gradient is 0); use optimizer.name = 'cmaes', or "
                     "loss.effort_budget for a gradient method")
  validation.check_positive_scalar("optimizer.learning_rate", o.learning_rate)
  validation.check_int("optimizer.steps", o.steps, minimum=0)
  validation.check_positive_scalar("optimizer.clip_norm", o.clip_norm)
  validation.check_int("optimizer.patience", o.patience, minimum=0)
  validation.check_finite_scalar("optimizer.min_improvement", o.min_improvement)
  validation.check_int("optimizer.eval_every", o.eval_every, minimum=1)
  validation.check_int("optimizer.max_rejections", o.max_rejections, minimum=1)
  validation.check_finite_scalar("optimizer.max_seconds", o.max_seconds)
  if o.max_seconds < 0:
    raise ValueError(f"optimizer.max_seconds={o.max_seconds} is not allowed; it must be >= 0 "
                     "(0: no limit)")
  validation.check_int("optimizer.population", o.population, minimum=0)
  if o.population == 1:
    raise ValueError("optimizer.population=1 is not allowed; CMA-ES needs at least 2 "
                     "candidates per generation (0: the default 4 + floor(3 ln d))")
  validation.check_positive_scalar("optimizer.sigma", o.sigma)
  validation.check_int("train_size", spec.train_size, minimum=1)
  validation.check_int("validation_size", spec.validation_size, minimum=1)
  validation.check_int("seed", spec.seed, minimum=0)
  engine_table.check(spec.engine, plant=spec.rollout.plant, record_every=0,
                     world=None if spec.world is None else World(),
                     names={"plant": "rollout.plant", "world": "[world]"})
  spec_robot.check_plant("rollout.plant", spec.rollout.plant, spec.robot)
  validation.check_choice("dtype", spec.dtype, ("float32", "float64"))
  validation.check_float32_steps(
      spec.rollout.num_steps, spec.dtype,
      f"rollout.horizon={spec.rollout.horizon} with rollout.dt={spec.rollout.dt}")
  validation.check_positive_scalar("paper_horizon", spec.paper_horizon)
  if spec.paper_horizon <= paper.TRANSIENT:
    raise ValueError(f"paper_horizon={spec.paper_horizon} is not allowed; the paper cases "
                     f"report max |e| for t >= {paper.TRANSIENT:g} s, so it must exceed "
                     f"{paper.TRANSIENT:g}")
  validation.check_positive_scalar("half_dt_tolerance", spec.half_dt_tolerance)
  validation.check_in_range("stress_parameter_error", spec.stress_parameter_error, 0.0, 0.9)
  if spec.rollout.record_every:
    raise ValueError("rollout.record_every must be 0 for tuning (metrics only)")
  init = spec.init if spec.init is not None else paper_gains(spec.controller, num_joints=n)
  for field in getattr(init, "_fields", ()):
    if getattr(init, field) is not None and np.shape(getattr(init, field))[-1:] != (n,):
      raise ValueError(f"init.{field} has shape {np.shape(getattr(init, field))}; expected "
                       f"({n},){note}")
  validation.check_gains(init, n)
  if spec.reference is not None:
    for field in spec.reference._fields:
      value = np.asarray(getattr(spec.reference, field))
      if value.shape != (n,) or not np.all(np.isfinite(value)):
        raise ValueError(f"reference.{field}={value.tolist()} is not allowed; it must be {n} "
                         f"finite numbers{note}")
  if spec.controller == "smc" and np.any(np.asarray(init.delta) != 0):
    raise ValueError("init.delta must be 0 for controller 'smc'")
  if "psi0" in p.tune and "psi_max" in p.tune:
    raise ValueError("params.tune=" + repr(list(p.tune)) + " is not allowed: tune psi0 or "
                     "psi_max, not both (the bound must stay >= psi_hat(0))")
  check_positive_start(init, p)
  check_memory(spec)


# Reverse-mode memory per rollout of one tuning step, from XLA's compiled temporaries of
# value_and_grad through the XLA engine (float32, CPU; benchmarks/results/
# tuning_memory*.md): 15.8 kB per rollout-sample kept for the reverse pass, and about
# 0.6 kB per checkpoint (one carry) with rollout.checkpoint_every = K. float64 doubles both.
XLA_BYTES_PER_SAMPLE = 16_000
XLA_BYTES_PER_CHECKPOINT = 600


def estimate_memory(spec: TuneSpec) -> int:
  """Bytes one gradient step over ``spec.train_size`` scenarios holds for its reverse
  pass: for the XLA engine an estimate from measured per-sample costs (see
  ``XLA_BYTES_PER_SAMPLE``) scaled by n / 6 for a robot of n joints (the costs were
  measured on 6); for the fused engine its adjoint's checkpoints and replayed
  segment, (T / K + K) samples of ``fused.step.num_state_rows`` rows."""
  steps = spec.rollout.num_steps
  scale = 2 if spec.dtype == "float64" else 1
  every = spec.rollout.checkpoint_every
  n = spec.robot.num_joints
  engine = resolve_engine(spec)
  if engine == "fused":
    every = every or math.isqrt(steps - 1) + 1
    rows = fused_step.num_state_rows(n, jnp.dtype(spec.dtype))
    itemsize = jnp.dtype(spec.dtype).itemsize
    return spec.train_size * (math.ceil(steps / every) + every) * rows * itemsize
  if every:
    per_rollout = (every * XLA_BYTES_PER_SAMPLE
                   + math.ceil(steps / every) * XLA_BYTES_PER_CHECKPOINT) * scale
  else:
    per_rollout = steps * XLA_BYTES_PER_SAMPLE * scale
  if n != paper.NUM_JOINTS:
    per_rollout = -(-per_rollout * n // paper.NUM_JOINTS)
  return spec.train_size * per_rollout


def check_memory(spec: TuneSpec) -> None:
  """Refuses a spec whose gradient step would need more than half this host's memory
  (``validation.memory_limit``), unless ``allow_large``."""
  need, limit = estimate_memory(spec), validation.memory_limit()
  if need > limit and not spec.allow_large:
    engine = resolve_engine(spec)
    hint = ("set rollout.checkpoint_every (e.g. ceil(sqrt(steps))) to keep O(sqrt(steps)) "
            "samples per rollout, " if not spec.rollout.checkpoint_every and engine == "xla"
            else "")
    raise ValueError(
        f"batch.train={spec.train_size} x {spec.rollout.num_steps} samples needs about "
        f"{need / 2**30:.3g} GiB for its reverse pass (engine={engine!r}, "
        f"rollout.checkpoint_every={spec.rollout.checkpoint_every}); the limit is "
        f"{limit / 2**30:.3g} GiB (half this host's memory): {hint}shrink batch.train or "
        "the horizon, or set batch.allow_large = true to run it anyway")


# --- TOML ------------------------------------------------------------------------

_SECTIONS = ("rollout", "init", "reference", "params", "scenarios", "loss", "optimizer",
             "batch", "evaluation", "world", "quick")
_TOP = ("controller", "dtype", "seed", "engine", "robot")
_ROLLOUT_KEYS = ("dt", "horizon", "integrator", "plant_substeps", "switching",
                 "plant", "transient", "position_limit", "velocity_limit",
                 "checkpoint_every", "backward_form", "fused_backend")


def _section(config: Mapping, name: str, allowed) -> dict:
  """The table ``[name]`` of ``config`` ({} if absent), its keys in ``allowed``."""
  table = schema.table(name, config.get(name, {}))
  schema.check_keys(name, table, allowed)
  return table


def _init_file(value, controller: str, num_joints: int, robot_name: str,
               base_dir: Optional[str]) -> controllers.Gains:
  """``init.file``: the ``controller``'s gains of a gains file (relative to the spec's
  folder) or shipped set, e.g. the ``starting_gains.json`` of ``asmc paper --gains auto``."""
  if not isinstance(value, str) or not value:
    schema.fail("init.file", value, "it must be the path of a gains file or a shipped set's "
                f"name {tuple(gains_io.SHIPPED)}")
  path = value
  if value not in gains_io.SHIPPED and not os.path.isabs(value):
    path = os.path.join(base_dir or os.getcwd(), value)
  if value not in gains_io.SHIPPED and not os.path.isfile(path):
    schema.fail("init.file", value, f"there is no such file ({path}) nor shipped set "
                f"{tuple(gains_io.SHIPPED)}")
  try:
    loaded = gains_io.load_gains(path, num_joints=num_joints, robot=robot_name)
  except ValueError as err:
    raise ValueError(f"init.file={value!r}: {err}") from None
  if controller not in loaded:
    schema.fail("init.file", value, f"it holds no {controller!r} gains (it has "
                f"{sorted(loaded)})")
  return loaded[controller]


def _fields_of(cls) -> tuple[str, ...]:
  return tuple(f.name for f in dataclasses.fields(cls))


def spec_from_dict(config: Mapping, quick: bool = False,
                   steps: Optional[int] = None, base_dir: Optional[str] = None,
                   robot: Optional[str] = None,
                   overrides: Optional[Mapping] = None) -> TuneSpec:
  """A ``TuneSpec`` from a parsed TOML document (see ``tuning/*.toml``).

  Args:
    config: the document; top-level keys ``controller``, ``dtype``, ``seed``,
      ``engine``, ``robot``; sections ``rollout``, ``init``, ``reference``,
      ``params``, ``scenarios``, ``loss``, ``optimizer``, ``batch``,
      ``evaluation`` and ``quick`` (same sections, merged over the others when
      ``quick``).
    quick: apply the ``[quick]`` overrides.
    steps: override ``optimizer.steps``.
    base_dir: the folder a relative ``robot`` path is relative to (the
      config's; default the working directory).
    robot: a shipped name or model file (relative to the working directory)
      replacing ``robot``.
    overrides: a document merged over ``config`` after ``[quick]``; one with an
      ``init.file`` replaces the config's whole ``[init]`` (``asmc tune
      --set``; ``schema.parse_assignment``).

  Raises:
    ValueError: unknown keys or values out of range.
  """
  schema.check_keys("", config, _TOP + _SECTIONS)
  config, extra = dict(config), overrides
  overrides = config.pop("quick", {})
  if quick:
    schema.check_keys("quick", schema.table("quick", overrides), _SECTIONS[:-1] + _TOP)
    config = schema.merge(config, overrides)
  if extra:
    schema.check_keys("--set", extra, _SECTIONS[:-1] + _TOP)
    if "file" in schema.table("init", extra.get("init", {})):  # a new start, whole
      config.pop("init", None)
    config = schema.merge(config, extra)
  controller = config.get("controller", "asmc")
  validation.check_choice("controller", controller, CONTROLLERS)
  if robot is not None:
    robot_ref = spec_robot.resolve("robot", robot)
  else:
    robot_ref = spec_robot.resolve("robot", config.get("robot", spec_robot.DEFAULT), base_dir)
  n = robot_ref.num_joints
  dtype = config.get("dtype", "float32")
  validation.check_choice("dtype", dtype, ("float32", "float64"))
  rollout_kw = _section(config, "rollout", _ROLLOUT_KEYS)
  try:
    rollout_cfg = RolloutConfig(**{"horizon": 2.0, **rollout_kw, "record_every": 0})
  except ValueError as err:  # RolloutConfig names its own fields; the spec's are rollout.*
    raise ValueError(f"rollout.{err}") from None
  init_kw = _section(config, "init", controllers.Gains._fields + ("file",))
  base = paper_gains(controller, num_joints=n)
  if "file" in init_kw:
    base = _init_file(init_kw.pop("file"), controller, n, robot_ref.name, base_dir)
  init = controllers.Gains(**{
      f: jnp.asarray(np.asarray(spec_robot.per_joint(f"init.{f}", init_kw[f], robot_ref), float))
      if f in init_kw else getattr(base, f)
      for f in controllers.Gains._fields})
  reference_entry = spec_robot.reference_table(
      "reference", _section(config, "reference", spec_robot.REFERENCE_KEYS), robot_ref)
  reference = None if reference_entry is None else Sinusoid(
      **{k: np.asarray(v, np.float64) for k, v in reference_entry.items()})
  params_kw = _section(config, "params", _fields_of(ParamSpec))
  for key in ("tune", "shared"):
    if key in params_kw:
      params_kw[key] = schema.names(f"params.{key}", params_kw[key])
  if "tune" not in params_kw and controller == "smc":
    params_kw["tune"] = TUNABLE["smc"]
  scen_kw = _section(config, "scenarios", _fields_of(ScenarioSpec))
  if "phi_list" in scen_kw:
    phi_list = scen_kw["phi_list"]
    if not isinstance(phi_list, list) or not all(isinstance(p, list) for p in phi_list):
      schema.fail("scenarios.phi_list", phi_list,
                  f"it must be a list of lists of {n} numbers{spec_robot.joints_note(robot_ref)}")
    scen_kw["phi_list"] = tuple(tuple(phi) for phi in phi_list)
  if "fields" in scen_kw:
    scen_kw["fields"] = schema.names("scenarios.fields", scen_kw["fields"])
  loss_kw = _section(config, "loss", _fields_of(LossSpec))
  if isinstance(loss_kw.get("normalizers"), list):
    loss_kw["normalizers"] = tuple(loss_kw["normalizers"])
  opt_kw = _section(config, "optimizer", _fields_of(OptimizerSpec))
  if steps is not None:
    opt_kw["steps"] = steps
  batch_kw = _section(config, "batch", ("train", "validation", "allow_large"))
  eval_kw = _section(config, "evaluation", ("paper_horizon", "half_dt_tolerance",
                                            "stress_parameter_error"))
  world = None
  if "world" in config:
    table = dict(schema.table("world", config["world"]))
    drawn = table.pop("ranges", None)
    world = spec_world.normalise("world", table, robot_ref, rollout_cfg.num_steps)
    if drawn is not None:  # a world without ranges keeps its form (and its runs' hashes)
      world["ranges"] = spec_world.ranges("world.ranges", drawn)
  try:
    spec = TuneSpec(
        controller=controller, robot=robot_ref, init=init, reference=reference,
        rollout=rollout_cfg,
        params=ParamSpec(**params_kw), scenarios=ScenarioSpec(**scen_kw),
        loss=LossSpec(**loss_kw), optimizer=OptimizerSpec(**opt_kw),
        train_size=batch_kw.get("train", 16),
        validation_size=batch_kw.get("validation", 16),
        seed=config.get("seed", 0), dtype=dtype, engine=config.get("engine", "xla"),
        allow_large=batch_kw.get("allow_large", False), world=world, **eval_kw)
  except TypeError as err:
    raise ValueError(str(err)) from None
  check_spec(spec)
  return spec


def robot_record(ref: RobotRef) -> dict[str, Any]:
  """What a run's record keeps of its robot: name, number of joints, the cut and, for a
  model file, its sha256 and base name; no absolute path of the machine it ran on."""
  out = dict(name=ref.name, num_joints=ref.num_joints)
  if ref.sha256:
    out["sha256"] = ref.sha256
  if not ref.shipped and ref.path:
    out["path"] = os.path.basename(ref.path)
  if ref.cut:
    out["cut"] = {name: list(value) if isinstance(value, tuple) else value
                  for name, value in ref.cut}
  return out


def spec_to_dict(spec: TuneSpec) -> dict[str, Any]:
  """``spec`` as plain JSON-ready values (the report's record of the run; the robot as
  ``robot_record``, without the machine's paths)."""
  out = {}
  for field in dataclasses.fields(spec):
    value = getattr(spec, field.name)
    if field.name == "robot":
      value = robot_record(value)
    elif field.name in ("init", "reference"):
      value = None if value is None else {
          f: np.asarray(getattr(value, f)).tolist() for f in value._fields}
    elif dataclasses.is_dataclass(value):
      value = dataclasses.asdict(value)
    out[field.name] = value
  return out


def load_spec(path, quick: bool = False, steps: Optional[int] = None,
              robot: Optional[str] = None, overrides: Optional[Mapping] = None) -> TuneSpec:
  """Reads a tuning config (TOML); see ``spec_from_dict`` (a relative ``robot`` path is
  relative to the config's folder, a ``robot`` override to the working directory)."""
  config, _ = schema.load_toml(path)
  return spec_from_dict(config, quick=quick, steps=steps,
                        base_dir=os.path.dirname(os.path.abspath(path)), robot=robot,
                        overrides=overrides)

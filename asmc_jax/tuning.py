"""Gain tuning by gradient descent through the batched rollout (optax).

The tuner minimises a risk measure of per-rollout costs over a batch of
scenarios (a PDT fault, eq. (2), and a perturbed plant each):

  cost_b = w_ise I_b / I_0 + w_max S_b / S_0 + w_effort E_b / E_0
           + w_chatter V_b / V_0 + stability penalty_b + divergence penalty_b
  loss   = mean_b cost_b   or   CVaR_beta = mean of the worst ceil(beta B) costs

with the tracking terms I = sum_j int e_j^2 dt (whole horizon) and S = the
mean over joints of a smooth max |e_j| for t >= transient
(``metrics.soft_max_error``), the effort E = sum_j int tau_j^2 dt and the
chattering V = sum_j sum_k |tau_j[k] - tau_j[k-1]| (total variation of tau_c).
I_0, S_0, E_0, V_0 are the batch means for the initial gains, so the weights
are relative and the initial mean cost is the sum of the weights.

Tunable gains (``Gains`` fields alpha, boundary a, delta, and psi0: k of
eq. (25) for SMC, psi_hat(0) of eq. (8) for ASMC) are optimised as
unconstrained parameters theta with gain = exp(theta) or softplus(theta), per
joint or one value shared by all joints.

Discrete-time limit: the controller is sampled every dt with the torque held,
so inside the boundary layer s[k+1] ~ (1 - dt psi / a) s[k]: the sampled loop
is unstable once psi / a dt > 2, long before the continuous one. A tuner that
pushed psi / a up would "win" on integration artefacts. The stability penalty

  w_stab sum_j relu(r_j - margin)^2 / margin^2,   r_j = dt max(psi_hat_j(T) / a_j, alpha_j)

(psi_hat is non-decreasing, so its final value is its maximum) keeps the gains
below ``margin`` (0.5 by default), ``half_dt_check`` re-evaluates tuned gains
with dt halved, and ``discrete_time_report`` flags gains past the margin.
Near the limit the derivative through the rollout itself explodes, so the
gradient is assembled per rollout: one with r above ``trust_ratio`` (1 by
default) or with a non-finite gradient contributes only its penalty's
derivative at a fixed trajectory (``_batch_loss_and_grad``).

Everything heavy is one of two jitted functions of the gains,
``loss_and_grad`` and ``evaluate``; both call the one ``rollout`` under
``vmap``. The optimiser step (chain rule through the reparameterisation,
clipping, Adam, the finite guard) is a third, small jitted function.
"""

import dataclasses
import functools
import math
import time
import tomllib
from typing import Any, Callable, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import NamedSharding, PartitionSpec

from asmc_jax import controllers
from asmc_jax.devices import BATCH_AXIS, local_mesh
from asmc_jax import validation
from asmc_jax.faults import PAPER_CASES, Fault
from asmc_jax.metrics import Metrics
from asmc_jax.robot import INERTIAL_FIELDS, PERTURBABLE_FIELDS, Robot
from asmc_jax.robot import irb120, random_parameter_errors, scale_parameters
from asmc_jax.plants import plant_params
from asmc_jax.rollout import RolloutConfig, rollout, simulate
from asmc_jax.trajectory import paper_reference

ENGINES = ("xla", "fused")
CONTROLLERS = ("asmc", "smc")
TUNABLE = {"asmc": ("alpha", "boundary", "delta", "psi0"),
           "smc": ("alpha", "boundary", "psi0")}
TRANSFORMS = ("log", "softplus")
RISKS = ("mean", "cvar")
OPTIMIZERS = ("adam", "adamw", "sgd")
PHI_DISTRIBUTIONS = ("uniform", "list")
PAPER_PLANT_SCALE = 1.1
# Scenarios per batch above which a spec is refused unless ``allow_large``
# (``batch.allow_large = true``): each is a rollout per step, its reverse pass kept.
MAX_SCENARIOS = 10**6


# --- Specification -------------------------------------------------------------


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
    onset_low, onset_high: fault onset ~ U[onset_low, onset_high] [s].
    plant_scale: the plants are the nominal robot scaled by this (1.1 is the
      paper's "10 % error in all parameters") ...
    parameter_error: ... then given independent errors U[-e, e].
    fields: perturbed ``Robot`` fields.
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
  """Per-rollout cost and the risk measure over the batch (static: recompiles).

  Attributes:
    ise_weight: weight of sum_j int e_j^2 dt over the horizon.
    soft_max_weight: weight of the mean over joints of the smooth max |e_j|
      for t >= transient.
    effort_weight: weight of sum_j int tau_j^2 dt.
    chattering_weight: weight of the total variation of tau_c.
    risk: ``"mean"`` or ``"cvar"`` (mean of the worst ``cvar_fraction``).
    cvar_fraction: beta in (0, 1].
    stability_margin: allowed dt max(psi / a, alpha).
    stability_weight: weight of the squared hinge past the margin.
    divergence_penalty: cost added to a diverged rollout (no gradient; it
      keeps truncated accumulators from looking cheap).
    trust_ratio: a rollout whose largest dt max(psi / a, alpha) exceeds this
      contributes to the gradient only through its stability penalty, taken
      with the trajectory held fixed: the derivative through a loop this close
      to the sampling limit grows geometrically with the horizon (measured on
      the IRB 120 over 2 s: |grad| ~1e3 below 1.25, 1e9 to inf above 1.5).
  """

  ise_weight: float = 1.0
  soft_max_weight: float = 0.0
  effort_weight: float = 0.0
  chattering_weight: float = 0.0
  risk: str = "mean"
  cvar_fraction: float = 0.25
  stability_margin: float = 0.5
  stability_weight: float = 100.0
  divergence_penalty: float = 10.0
  trust_ratio: float = 1.0


@dataclasses.dataclass(frozen=True)
class OptimizerSpec:
  """optax optimiser, clipping and stopping rules.

  Attributes:
    name: ``"adam"``, ``"adamw"`` or ``"sgd"``.
    learning_rate: step size in theta (log-gains: relative change per step).
    steps: maximum number of optimisation steps.
    clip_norm: ``optax.clip_by_global_norm`` threshold.
    patience: stop after this many validations without improvement; 0 never.
    min_improvement: relative decrease of the validation loss that counts.
    eval_every: validate every this many steps.
    max_rejections: stop after this many consecutive non-finite steps.
    resample: draw a fresh training batch every step (else one fixed batch).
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


@dataclasses.dataclass(frozen=True)
class TuneSpec:
  """A whole tuning problem; ``load_spec`` reads it from TOML.

  Attributes:
    controller: ``"asmc"`` or ``"smc"``.
    init: initial gains (the paper's unless the config gives others).
    rollout: static rollout options (``record_every`` is forced to 0).
    params, scenarios, loss, optimizer: see their classes.
    train_size, validation_size: batch sizes.
    seed: PRNG seed of the scenarios.
    dtype: ``"float32"`` or ``"float64"``.
    paper_horizon: horizon of the paper-case evaluation [s].
    half_dt_tolerance: allowed relative change of the validation loss with dt halved.
    allow_large: allow batches above ``MAX_SCENARIOS``.
    engine: ``"xla"`` (reverse mode through ``rollout``; any plant) or
      ``"fused"`` (the fused engine's adjoint: one thread per rollout on a GPU;
      pure-JAX plant).
  """

  controller: str = "asmc"
  init: Optional[controllers.Gains] = dataclasses.field(default=None, compare=False)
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
  allow_large: bool = False
  engine: str = "xla"


def paper_gains(controller: str, dtype=None) -> controllers.Gains:
  """The paper's gains (Sec. 4) of ``"asmc"`` or ``"smc"``.

  The leaves are strongly typed ``dtype`` arrays (JAX's default float if None),
  as ``evaluate`` and ``loss_and_grad`` should get them: a weakly typed gain
  would compile them a second time.
  """
  validation.check_choice("controller", controller, CONTROLLERS)
  gains = controllers.asmc_gains() if controller == "asmc" else controllers.smc_gains()
  dtype = dtype or jnp.zeros(()).dtype
  return jax.tree.map(lambda x: jnp.asarray(x, dtype), gains)


def _type_name(default) -> str:
  if isinstance(default, bool):
    return "true or false"
  if isinstance(default, int):
    return "an integer"
  if isinstance(default, float):
    return "a number"
  if isinstance(default, str):
    return "a string"
  return "a list"


def _has_type(value, default) -> bool:
  """``value`` has the type of the dataclass default ``default`` (ints count as numbers)."""
  if isinstance(default, bool):
    return isinstance(value, bool)
  if isinstance(value, bool):
    return False
  if isinstance(default, int):
    return isinstance(value, (int, np.integer))
  if isinstance(default, float):
    return isinstance(value, (int, float, np.integer, np.floating))
  if isinstance(default, str):
    return isinstance(value, str)
  if isinstance(default, tuple):
    return isinstance(value, (tuple, list))
  return True


def _check_types(section: str, obj) -> None:
  """Each field of the dataclass ``obj`` has the type of its default."""
  for field in dataclasses.fields(obj):
    default = field.default
    if default is dataclasses.MISSING or default is None or dataclasses.is_dataclass(default):
      continue
    value = getattr(obj, field.name)
    if not _has_type(value, default):
      label = f"{section}.{field.name}" if section else field.name
      raise ValueError(f"{label}={value!r} is not allowed; it must be {_type_name(default)}")


def _check_strings(label: str, values) -> None:
  if not all(isinstance(v, str) for v in values):
    raise ValueError(f"{label}={list(values)!r} is not allowed; it must be a list of names")


def check_spec(spec: TuneSpec) -> None:
  """Raises ``ValueError`` naming the first inconsistent option of ``spec``."""
  _check_types("", spec)
  for section in ("params", "scenarios", "loss", "optimizer"):
    _check_types(section, getattr(spec, section))
  _check_strings("params.tune", spec.params.tune)
  _check_strings("params.shared", spec.params.shared)
  _check_strings("scenarios.fields", spec.scenarios.fields)
  for i, phi in enumerate(spec.scenarios.phi_list):
    if (not isinstance(phi, (tuple, list))
        or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in phi)):
      raise ValueError(f"scenarios.phi_list[{i}]={phi!r} is not allowed; it must be a list "
                       "of 6 numbers")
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
  for name in p.tune:
    validation.check_choice(f"params.tune entry for {spec.controller}", name,
                            TUNABLE[spec.controller])
  if not p.tune:
    raise ValueError("params.tune is empty; name at least one of "
                     f"{TUNABLE[spec.controller]}")
  for name in p.shared:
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
      if len(phi) != 6:
        raise ValueError(f"scenarios.phi_list[{i}] has {len(phi)} entries; expected 6")
      validation.check_in_range(f"scenarios.phi_list[{i}]", phi, 0.0, 1.0)
  validation.check_finite_scalar("scenarios.onset_low", s.onset_low)
  validation.check_finite_scalar("scenarios.onset_high", s.onset_high)
  if not 0.0 <= s.onset_low <= s.onset_high:
    raise ValueError(f"scenarios onset range [{s.onset_low}, {s.onset_high}] is not "
                     "allowed; it must satisfy 0 <= onset_low <= onset_high")
  validation.check_positive_scalar("scenarios.plant_scale", s.plant_scale)
  validation.check_in_range("scenarios.parameter_error", s.parameter_error, 0.0, 0.9)
  for name in s.fields:
    validation.check_choice("scenarios.fields entry", name, PERTURBABLE_FIELDS)
  l = spec.loss
  validation.check_choice("loss.risk", l.risk, RISKS)
  if not 0.0 < l.cvar_fraction <= 1.0:
    raise ValueError(f"loss.cvar_fraction={l.cvar_fraction} is not allowed; it must be in (0, 1]")
  for name in ("ise_weight", "soft_max_weight", "effort_weight", "chattering_weight",
               "stability_weight", "divergence_penalty"):
    value = getattr(l, name)
    validation.check_finite_scalar(f"loss.{name}", value)
    if value < 0:
      raise ValueError(f"loss.{name}={value} is not allowed; it must be >= 0")
  if l.ise_weight + l.soft_max_weight + l.effort_weight + l.chattering_weight <= 0:
    raise ValueError("loss weights are all zero; give ise_weight, soft_max_weight, "
                     "effort_weight or chattering_weight > 0")
  validation.check_positive_scalar("loss.stability_margin", l.stability_margin)
  validation.check_positive_scalar("loss.trust_ratio", l.trust_ratio)
  if l.soft_max_weight > 0 and spec.rollout.horizon <= spec.rollout.transient:
    raise ValueError(f"loss.soft_max_weight > 0 uses t >= transient={spec.rollout.transient} "
                     f"s, but horizon={spec.rollout.horizon} s leaves no samples; "
                     "lengthen the horizon, shorten rollout.transient or use ise_weight")
  o = spec.optimizer
  validation.check_choice("optimizer.name", o.name, OPTIMIZERS)
  validation.check_positive_scalar("optimizer.learning_rate", o.learning_rate)
  validation.check_int("optimizer.steps", o.steps, minimum=0)
  validation.check_positive_scalar("optimizer.clip_norm", o.clip_norm)
  validation.check_int("optimizer.patience", o.patience, minimum=0)
  validation.check_finite_scalar("optimizer.min_improvement", o.min_improvement)
  validation.check_int("optimizer.eval_every", o.eval_every, minimum=1)
  validation.check_int("optimizer.max_rejections", o.max_rejections, minimum=1)
  validation.check_int("train_size", spec.train_size, minimum=1)
  validation.check_int("validation_size", spec.validation_size, minimum=1)
  validation.check_int("seed", spec.seed, minimum=0)
  validation.check_choice("engine", spec.engine, ENGINES)
  if spec.engine == "fused" and spec.rollout.plant != "jax":
    raise ValueError(f"engine='fused' needs rollout.plant='jax', got {spec.rollout.plant!r}")
  validation.check_choice("dtype", spec.dtype, ("float32", "float64"))
  validation.check_positive_scalar("paper_horizon", spec.paper_horizon)
  if spec.paper_horizon <= 1.0:
    raise ValueError(f"paper_horizon={spec.paper_horizon} is not allowed; the paper cases "
                     "report max |e| for t >= 1 s, so it must exceed 1")
  validation.check_positive_scalar("half_dt_tolerance", spec.half_dt_tolerance)
  if spec.rollout.record_every:
    raise ValueError("rollout.record_every must be 0 for tuning (metrics only)")
  init = spec.init if spec.init is not None else paper_gains(spec.controller)
  validation.check_gains(init, 6)
  if spec.controller == "smc" and np.any(np.asarray(init.delta) != 0):
    raise ValueError("init.delta must be 0 for controller 'smc'")
  _check_positive_start(init, p)


# --- TOML ------------------------------------------------------------------------

_SECTIONS = ("rollout", "init", "params", "scenarios", "loss", "optimizer",
             "batch", "evaluation", "quick")
_TOP = ("controller", "dtype", "seed", "engine")
_ROLLOUT_KEYS = ("dt", "horizon", "integrator", "plant_substeps", "switching",
                 "plant", "transient", "position_limit", "velocity_limit",
                 "checkpoint_every")


def _merge(base: dict, override: Mapping) -> dict:
  out = dict(base)
  for key, value in override.items():
    if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
      out[key] = _merge(out[key], value)
    else:
      out[key] = value
  return out


def _take(table: Mapping, section: str, allowed) -> dict:
  if not isinstance(table, Mapping):
    raise ValueError(f"[{section}] must be a table")
  unknown = [k for k in table if k not in allowed]
  if unknown:
    raise ValueError(f"[{section}]: unknown key(s) {unknown}; allowed: {tuple(allowed)}")
  return dict(table)


def _fields_of(cls) -> tuple[str, ...]:
  return tuple(f.name for f in dataclasses.fields(cls))


def _gain_values(name: str, value, dtype) -> jax.Array:
  is_number = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool)
  if not (is_number(value) or (isinstance(value, list) and all(map(is_number, value)))):
    raise ValueError(f"init.{name}={value!r} is not allowed; it must be a number or a list "
                     "of 6 numbers")
  values = np.asarray(value, dtype=float)
  if values.ndim == 0:
    values = np.full(6, float(values))
  if values.shape != (6,):
    raise ValueError(f"init.{name} must be a number or a list of 6 numbers; got {value!r}")
  return jnp.asarray(values, dtype)


def spec_from_dict(config: Mapping, quick: bool = False,
                   steps: Optional[int] = None) -> TuneSpec:
  """A ``TuneSpec`` from a parsed TOML document (see ``tuning/*.toml``).

  Args:
    config: the document; sections ``rollout``, ``init``, ``params``,
      ``scenarios``, ``loss``, ``optimizer``, ``batch``, ``evaluation`` and
      ``quick`` (same sections, merged over the others when ``quick``).
    quick: apply the ``[quick]`` overrides.
    steps: override ``optimizer.steps``.

  Raises:
    ValueError: unknown keys or values out of range.
  """
  unknown = [k for k in config if k not in _SECTIONS + _TOP]
  if unknown:
    raise ValueError(f"unknown key(s) {unknown}; allowed: {_TOP + _SECTIONS}")
  config = dict(config)
  overrides = config.pop("quick", {})
  if quick:
    _take(overrides, "quick", _SECTIONS[:-1] + _TOP)
    config = _merge(config, overrides)
  controller = config.get("controller", "asmc")
  validation.check_choice("controller", controller, CONTROLLERS)
  dtype = config.get("dtype", "float32")
  validation.check_choice("dtype", dtype, ("float32", "float64"))
  rollout_kw = _take(config.get("rollout", {}), "rollout", _ROLLOUT_KEYS)
  rollout_cfg = RolloutConfig(**{"horizon": 2.0, **rollout_kw, "record_every": 0})
  init_kw = _take(config.get("init", {}), "init", controllers.Gains._fields)
  base = paper_gains(controller)
  init = controllers.Gains(**{
      f: _gain_values(f, init_kw[f], None) if f in init_kw else getattr(base, f)
      for f in controllers.Gains._fields})
  params_kw = _take(config.get("params", {}), "params", _fields_of(ParamSpec))
  for key in ("tune", "shared"):
    if key in params_kw and not isinstance(params_kw[key], list):
      raise ValueError(f"params.{key}={params_kw[key]!r} is not allowed; it must be a list of "
                       "gain names")
  params_kw = {k: tuple(v) if k != "transform" else v for k, v in params_kw.items()}
  if "tune" not in params_kw and controller == "smc":
    params_kw["tune"] = ("alpha", "boundary", "psi0")
  scen_kw = _take(config.get("scenarios", {}), "scenarios", _fields_of(ScenarioSpec))
  if "phi_list" in scen_kw:
    phi_list = scen_kw["phi_list"]
    if not isinstance(phi_list, list) or not all(isinstance(p, list) for p in phi_list):
      raise ValueError(f"scenarios.phi_list={phi_list!r} is not allowed; it must be a list of "
                       "lists of 6 numbers")
    scen_kw["phi_list"] = tuple(tuple(phi) for phi in phi_list)
  if "fields" in scen_kw:
    if not isinstance(scen_kw["fields"], list):
      raise ValueError(f"scenarios.fields={scen_kw['fields']!r} is not allowed; it must be a "
                       "list of field names")
    scen_kw["fields"] = tuple(scen_kw["fields"])
  loss_kw = _take(config.get("loss", {}), "loss", _fields_of(LossSpec))
  opt_kw = _take(config.get("optimizer", {}), "optimizer", _fields_of(OptimizerSpec))
  if steps is not None:
    opt_kw["steps"] = steps
  batch_kw = _take(config.get("batch", {}), "batch", ("train", "validation", "allow_large"))
  eval_kw = _take(config.get("evaluation", {}), "evaluation",
                  ("paper_horizon", "half_dt_tolerance"))
  try:
    spec = TuneSpec(
        controller=controller, init=init, rollout=rollout_cfg,
        params=ParamSpec(**params_kw), scenarios=ScenarioSpec(**scen_kw),
        loss=LossSpec(**loss_kw), optimizer=OptimizerSpec(**opt_kw),
        train_size=batch_kw.get("train", 16),
        validation_size=batch_kw.get("validation", 16),
        seed=config.get("seed", 0), dtype=dtype, engine=config.get("engine", "xla"),
        allow_large=batch_kw.get("allow_large", False), **eval_kw)
  except TypeError as err:
    raise ValueError(str(err)) from None
  check_spec(spec)
  return spec


def spec_to_dict(spec: TuneSpec) -> dict[str, Any]:
  """``spec`` as plain JSON-ready values (the report's record of the run)."""
  out = {}
  for field in dataclasses.fields(spec):
    value = getattr(spec, field.name)
    if field.name == "init":
      value = None if value is None else {
          f: np.asarray(getattr(value, f)).tolist() for f in controllers.Gains._fields}
    elif dataclasses.is_dataclass(value):
      value = dataclasses.asdict(value)
    out[field.name] = value
  return out


def load_spec(path, quick: bool = False, steps: Optional[int] = None) -> TuneSpec:
  """Reads a tuning config (TOML); see ``spec_from_dict``."""
  with open(path, "rb") as f:
    try:
      config = tomllib.load(f)
    except tomllib.TOMLDecodeError as err:
      raise ValueError(f"{path} is not valid TOML: {err}") from None
  return spec_from_dict(config, quick=quick, steps=steps)


# --- Scenarios ---------------------------------------------------------------------


class Scenarios(NamedTuple):
  """A batch of B closed-loop scenarios.

  Attributes:
    plant: ``Robot`` with a leading axis B on every leaf.
    fault: ``Fault`` with phi (B, n) and onset (B,).
  """

  plant: Robot
  fault: Fault


def sample_scenarios(key: jax.Array, nominal: Robot, spec: ScenarioSpec,
                     num: int) -> Scenarios:
  """``num`` scenarios drawn from ``spec``; dtype that of ``nominal``."""
  dtype = nominal.mass.dtype
  n = nominal.num_joints
  key_phi, key_onset, key_plant = jax.random.split(key, 3)
  if spec.phi == "uniform":
    phi = jax.random.uniform(key_phi, (num, n), dtype, spec.phi_low, spec.phi_high)
  else:
    table = jnp.asarray(spec.phi_list, dtype)
    phi = table[jnp.arange(num) % table.shape[0]]
  onset = jax.random.uniform(key_onset, (num,), dtype, spec.onset_low, spec.onset_high)
  base = scale_parameters(nominal, spec.plant_scale, spec.fields)
  plant = random_parameter_errors(key_plant, base, spec.parameter_error, num, spec.fields)
  return Scenarios(plant=plant, fault=Fault(phi, onset))


def paper_scenarios(nominal: Robot) -> Scenarios:
  """The paper's three cases (normal, case 1, case 2; Sec. 4) on its plant, nominal x 1.1."""
  dtype = nominal.mass.dtype
  plant = scale_parameters(nominal, PAPER_PLANT_SCALE)
  plant = jax.tree.map(lambda x: jnp.broadcast_to(x, (3,) + x.shape), plant)
  phi = jnp.asarray([PAPER_CASES[c] for c in ("normal", "case1", "case2")], dtype)
  return Scenarios(plant=plant, fault=Fault(phi, jnp.zeros(3, dtype)))


# --- Loss ----------------------------------------------------------------------------


class Terms(NamedTuple):
  """Raw per-rollout cost terms, each (B,) (before normalisation).

  Attributes:
    ise: sum_j int e_j^2 dt [rad^2 s].
    soft_max: mean_j of the smooth max |e_j| for t >= transient [rad].
    effort: sum_j int tau_j^2 dt [N^2 m^2 s].
    chattering: sum_j total variation of tau_c,j [N m].
  """

  ise: jax.Array
  soft_max: jax.Array
  effort: jax.Array
  chattering: jax.Array


class LossAux(NamedTuple):
  """Diagnostics of one loss evaluation.

  Attributes:
    costs: (B,) per-rollout costs.
    performance: () the risk of the costs without the stability penalty (the
      part of the loss that measures the closed loop, not the gains).
    terms: raw ``Terms``.
    stability_ratio: (B, n) dt max(psi_hat(T) / a, alpha).
    stability_penalty: (B,).
    metrics: the rollouts' ``Metrics`` (leading axis B).
    dropped: (B,) rollouts whose trajectory derivative was left out of the
      gradient: past ``trust_ratio``, or a finite cost with a non-finite
      gradient (``loss_and_grad``; all False from ``evaluate``).
  """

  costs: jax.Array
  performance: jax.Array
  terms: Terms
  stability_ratio: jax.Array
  stability_penalty: jax.Array
  metrics: Metrics
  dropped: jax.Array


def cost_terms(metrics: Metrics) -> Terms:
  """The raw tracking, effort and chattering terms of each rollout."""
  return Terms(ise=jnp.sum(metrics.ise, axis=-1),
               soft_max=jnp.mean(metrics.soft_max_error, axis=-1),
               effort=jnp.sum(metrics.tau_sq_integral, axis=-1),
               chattering=jnp.sum(metrics.tau_variation, axis=-1))


def stability_ratio(gains: controllers.Gains, metrics: Metrics, dt: float) -> jax.Array:
  """dt max(psi_hat_max / a, alpha): (B, n); the sampled loop needs it below 2."""
  psi_max = jnp.maximum(metrics.final_psi_hat, gains.psi0)
  return dt * jnp.maximum(psi_max / gains.boundary, gains.alpha)


def _direct_stability_ratio(gains: controllers.Gains, metrics: Metrics, dt: float):
  """``stability_ratio`` in value; in derivative, the gains' direct effect only.

  psi_hat(T) = psi_hat(0) + delta int |s| dt (eq. 11) enters with the
  integral held constant, so no derivative goes through the trajectory.
  """
  active = gains.delta > 0
  safe_delta = jnp.where(active, gains.delta, 1.0)
  surface_integral = jax.lax.stop_gradient(
      jnp.where(active, (metrics.final_psi_hat - gains.psi0) / safe_delta, 0.0))
  psi_max = jnp.maximum(gains.psi0 + gains.delta * surface_integral, gains.psi0)
  return dt * jnp.maximum(psi_max / gains.boundary, gains.alpha)


def stability_penalty(ratio: jax.Array, loss: LossSpec) -> jax.Array:
  """weight x sum_j (relu(ratio_j - margin) / margin)^2 over the last axis."""
  excess = jax.nn.relu(ratio - loss.stability_margin) / loss.stability_margin
  return loss.stability_weight * jnp.sum(excess**2, axis=-1)


def risk_measure(costs: jax.Array, risk: str, fraction: float) -> jax.Array:
  """Mean of ``costs`` (B,), or CVaR: the mean of the worst ceil(fraction B)."""
  if risk == "mean":
    return jnp.mean(costs)
  worst = max(1, math.ceil(fraction * costs.shape[0]))
  return jnp.mean(jax.lax.top_k(costs, worst)[0])


class RolloutCost(NamedTuple):
  """One rollout's share of the loss: ``cost = performance + penalty``."""

  cost: jax.Array
  performance: jax.Array
  penalty: jax.Array
  ratio: jax.Array
  metrics: Metrics


def rollout_cost(gains: controllers.Gains, plant, fault: Fault, model: Robot, reference,
                 normalizers: jax.Array, config: RolloutConfig,
                 loss: LossSpec) -> tuple[jax.Array, RolloutCost]:
  """One rollout's cost: weighted normalised terms + divergence + stability penalty.

  A diverged rollout adds ``divergence_penalty`` x (1 + the share of the
  horizon lost), with no gradient. Returns (cost, its parts).
  """
  metrics = rollout(plant_params(config.plant, plant), model, gains, fault, reference,
                    config).metrics
  return metrics_cost(gains, metrics, normalizers, config, loss)


def metrics_cost(gains: controllers.Gains, metrics: Metrics, normalizers: jax.Array,
                 config: RolloutConfig, loss: LossSpec) -> tuple[jax.Array, RolloutCost]:
  """``rollout_cost`` from one rollout's metrics (whichever engine ran it)."""
  terms = cost_terms(metrics)
  weights = (loss.ise_weight, loss.soft_max_weight, loss.effort_weight,
             loss.chattering_weight)
  cost = sum(w * term / norm for w, term, norm in zip(weights, terms, normalizers) if w)
  lost = (config.horizon - jnp.minimum(metrics.divergence_time, config.horizon)) / config.horizon
  diverged = jnp.where(metrics.diverged, loss.divergence_penalty * (1.0 + lost), 0.0)
  performance = cost + jax.lax.stop_gradient(diverged)
  ratio = stability_ratio(gains, metrics, config.dt)
  penalty = stability_penalty(ratio, loss)
  total = performance + penalty
  return total, RolloutCost(total, performance, penalty, ratio, metrics)


def _loss_from_parts(parts: RolloutCost, loss: LossSpec, dropped=None) -> tuple[jax.Array,
                                                                               LossAux]:
  value = risk_measure(parts.cost, loss.risk, loss.cvar_fraction)
  performance = risk_measure(parts.performance, loss.risk, loss.cvar_fraction)
  dropped = jnp.zeros(parts.cost.shape, bool) if dropped is None else dropped
  return value, LossAux(parts.cost, performance, cost_terms(parts.metrics), parts.ratio,
                        parts.penalty, parts.metrics, dropped)


def batch_loss(gains: controllers.Gains, scenarios: Scenarios, model: Robot,
               reference, normalizers: jax.Array, config: RolloutConfig,
               loss: LossSpec, engine: str = "xla") -> tuple[jax.Array, LossAux]:
  """The risk of the per-rollout costs for ``gains`` (see the module docstring).

  Args:
    gains: (n,) leaves, shared by the batch.
    scenarios: the batch.
    model: the controller's (nominal) model.
    reference: desired trajectory.
    normalizers: (4,) I_0, S_0, E_0, V_0 (ones for raw terms).
    config: static rollout options.
    loss: static loss options.
    engine: ``"xla"`` or ``"fused"`` (static; see ``rollout.simulate``).

  Returns:
    () loss and diagnostics.
  """
  if engine == "fused":
    tiled = _tile(gains, scenarios.fault.onset.shape[0])
    _, parts = _fused_costs(tiled, scenarios, model, reference, normalizers, config, loss)
    return _loss_from_parts(parts, loss)
  one = lambda plant, fault: rollout_cost(gains, plant, fault, model, reference, normalizers,
                                          config, loss)[1]
  return _loss_from_parts(jax.vmap(one)(scenarios.plant, scenarios.fault), loss)


def _tile(gains: controllers.Gains, batch: int) -> controllers.Gains:
  return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), gains)


def _fused_costs(tiled, scenarios, model, reference, normalizers, config, loss):
  """(costs (B,), parts) of ``metrics_cost`` with per-rollout gains, on the fused engine."""
  metrics = simulate(scenarios.plant, model, tiled, scenarios.fault, reference, config,
                     engine="fused").metrics
  return jax.vmap(lambda g, m: metrics_cost(g, m, normalizers, config, loss))(tiled, metrics)


def _per_rollout_value_and_grad(gains, scenarios, model, reference, normalizers, config,
                                loss, engine):
  """((costs, parts), d cost_b / d gains per rollout b): (B,) and (B, n) leaves.

  ``"xla"``: ``vmap`` of ``value_and_grad`` through ``rollout``. ``"fused"``:
  one reverse pass of the fused engine's adjoint, with every rollout given its
  own copy of the gains, so d (sum_b cost_b) / d gains_b is rollout b's
  gradient.
  """
  if engine == "xla":
    def one(g, plant, fault):
      return rollout_cost(g, plant, fault, model, reference, normalizers, config, loss)
    return jax.vmap(jax.value_and_grad(one, has_aux=True), in_axes=(None, 0, 0))(
        gains, scenarios.plant, scenarios.fault)

  def total(tiled):
    costs, parts = _fused_costs(tiled, scenarios, model, reference, normalizers, config, loss)
    return jnp.sum(costs), (costs, parts)

  (_, (costs, parts)), per_rollout = jax.value_and_grad(total, has_aux=True)(
      _tile(gains, scenarios.fault.onset.shape[0]))
  return (costs, parts), per_rollout


def _all_finite_per_row(tree) -> jax.Array:
  leaves = [jnp.isfinite(x).reshape(x.shape[0], -1).all(axis=1) for x in jax.tree.leaves(tree)]
  return functools.reduce(jnp.logical_and, leaves)


def _batch_loss_and_grad(gains: controllers.Gains, scenarios: Scenarios, model: Robot,
                         reference, normalizers: jax.Array, config: RolloutConfig,
                         loss: LossSpec, engine: str = "xla"):
  """``batch_loss`` and its gradient, assembled from per-rollout gradients.

  d loss / d gains = sum_b (d risk / d c_b) (d c_b / d gains). A rollout past
  ``loss.trust_ratio``, or whose cost is finite but whose gradient is not, is
  "dropped" (``aux.dropped``): its d c_b / d gains is replaced by the
  derivative of its stability penalty with the trajectory held fixed, which
  still pushes its gains back from the limit. With nothing dropped this is
  ``grad(batch_loss)``.
  """
  (costs, parts), per_rollout = _per_rollout_value_and_grad(
      gains, scenarios, model, reference, normalizers, config, loss, engine)
  weights = jax.grad(lambda c: risk_measure(c, loss.risk, loss.cvar_fraction))(costs)
  untrusted = jnp.max(parts.ratio, axis=-1) > loss.trust_ratio
  dropped = jnp.isfinite(costs) & (untrusted | ~_all_finite_per_row(per_rollout))
  metrics = jax.lax.stop_gradient(parts.metrics)
  direct = jax.vmap(jax.grad(lambda g, m: stability_penalty(
      _direct_stability_ratio(g, m, config.dt), loss)), in_axes=(None, 0))(gains, metrics)
  mask = lambda x: dropped.reshape((-1,) + (1,) * (x.ndim - 1))
  grad = jax.tree.map(
      lambda g, d: jnp.tensordot(weights, jnp.where(mask(g), d, g), axes=1),
      per_rollout, direct)
  return _loss_from_parts(parts, loss, dropped), grad


evaluate = jax.jit(batch_loss, static_argnames=("config", "loss", "engine"))
evaluate.__doc__ = """``batch_loss``, jit-compiled (forward only).

Pass gains of the model's dtype, strongly typed (``paper_gains``, or
``jnp.asarray(x, dtype)``): weakly typed leaves compile a second program."""

loss_and_grad = jax.jit(_batch_loss_and_grad, static_argnames=("config", "loss", "engine"))
loss_and_grad.__doc__ = ("((loss, aux), d loss / d gains) of ``batch_loss``, "
                         "jit-compiled; gradients for every ``Gains`` field. Rollouts "
                         "past ``loss.trust_ratio`` or with a non-finite gradient count "
                         "only through their stability penalty (``aux.dropped``; see "
                         "``_batch_loss_and_grad``).")


def normalizers_for(aux: LossAux) -> jax.Array:
  """(4,) I_0, S_0, E_0, V_0: batch means of the raw terms, floored away from zero."""
  means = jnp.stack([jnp.mean(t) for t in aux.terms])
  return jnp.maximum(means, jnp.finfo(means.dtype).tiny ** 0.5)


# --- Parameters --------------------------------------------------------------------

Params = dict  # field name -> (n,) or (1,) unconstrained array


def _forward(transform: str, theta):
  return jnp.exp(theta) if transform == "log" else jax.nn.softplus(theta)


def _inverse(transform: str, gain):
  return jnp.log(gain) if transform == "log" else gain + jnp.log(-jnp.expm1(-gain))


def _check_positive_start(gains: controllers.Gains, spec: ParamSpec) -> None:
  for name in spec.tune:
    value = np.asarray(getattr(gains, name))
    if np.any(value <= 0):
      raise ValueError(f"cannot tune {name}: its initial value {value.tolist()} is not > 0 "
                       f"(the {spec.transform} reparameterisation needs a positive "
                       f"start); set init.{name} > 0 in the config")


def init_params(gains: controllers.Gains, spec: ParamSpec) -> Params:
  """Unconstrained parameters reproducing ``gains`` (shared fields: their mean).

  Raises:
    ValueError: a tuned gain is not > 0 (log / softplus need a positive start).
  """
  _check_positive_start(gains, spec)
  params = {}
  for name in spec.tune:
    value = jnp.asarray(getattr(gains, name))
    if name in spec.shared:
      value = jnp.mean(value, keepdims=True)
    params[name] = _inverse(spec.transform, value)
  return params


def gains_from_params(params: Params, base: controllers.Gains,
                      spec: ParamSpec) -> controllers.Gains:
  """``base`` with the tuned fields replaced by transform(theta), broadcast to (n,)."""
  n = base.alpha.shape[-1]
  updates = {name: jnp.broadcast_to(_forward(spec.transform, theta), (n,))
             for name, theta in params.items()}
  return base._replace(**updates)


# --- Optimiser ---------------------------------------------------------------------


def make_optimizer(spec: OptimizerSpec) -> optax.GradientTransformation:
  """Global-norm clipping followed by Adam / AdamW / SGD."""
  inner = {"adam": optax.adam, "adamw": optax.adamw, "sgd": optax.sgd}[spec.name]
  return optax.chain(optax.clip_by_global_norm(spec.clip_norm), inner(spec.learning_rate))


def _all_finite(tree) -> jax.Array:
  leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
  return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def guarded_update(optimizer: optax.GradientTransformation, params: Params, opt_state,
                   loss: jax.Array, grads: Params):
  """One optimiser update, kept only if the loss, gradients and result are finite.

  A rejected step returns ``params`` and ``opt_state`` unchanged (the whole
  state is selected with ``jnp.where``), so a NaN never reaches Adam's moments.

  Returns:
    (params, opt_state, accepted (), grad_norm ()).
  """
  updates, new_state = optimizer.update(grads, opt_state, params)
  new_params = optax.apply_updates(params, updates)
  ok = jnp.isfinite(loss) & _all_finite(grads) & _all_finite(new_params)
  keep = lambda new, old: jnp.where(ok, new, old)
  return (jax.tree.map(keep, new_params, params), jax.tree.map(keep, new_state, opt_state),
          ok, optax.tree_utils.tree_norm(grads))


def make_step(optimizer: optax.GradientTransformation, base: controllers.Gains,
              spec: ParamSpec) -> Callable:
  """The jitted update ``(params, opt_state, loss, gains_grad) -> (params, opt_state, ok, |g|)``.

  ``gains_grad`` is d loss / d gains from ``loss_and_grad``; the chain rule
  through ``gains_from_params`` happens here.
  """
  @jax.jit
  def step(params, opt_state, loss, gains_grad):
    _, pullback = jax.vjp(lambda p: gains_from_params(p, base, spec), params)
    grads, = pullback(gains_grad)
    return guarded_update(optimizer, params, opt_state, loss, grads)
  return step


# --- Training loop -------------------------------------------------------------------


class StepRecord(NamedTuple):
  """One optimisation step.

  ``loss`` is the training loss at the parameters before the step, with its
  batch-mean ``stability_penalty`` and the batch's ``max_stability_ratio``
  (dt max(psi / a, alpha)); ``val_loss`` is the validation loss after the step
  (None when not validated or rejected). ``step_time`` is the wall time of the
  gradient and update [s], ``val_time`` that of the validation. ``dropped``
  counts training rollouts whose trajectory derivative was left out of the
  gradient (past ``loss.trust_ratio``, or not finite).
  """

  step: int
  loss: float
  val_loss: Optional[float]
  accepted: bool
  grad_norm: float
  step_time: float
  val_time: float
  stability_penalty: float
  max_stability_ratio: float
  dropped: int = 0


@dataclasses.dataclass
class TuneResult:
  """What ``tune`` found.

  Attributes:
    gains: the tuned gains (those with the best validation loss).
    initial_gains: the starting gains.
    params: unconstrained parameters of ``gains``.
    history: one ``StepRecord`` per step.
    best_val_loss, initial_val_loss: validation losses.
    best_step: step of ``gains`` (0: the initial gains were never beaten).
    normalizers: (4,) I_0, S_0, E_0, V_0.
    stop_reason: why the loop ended.
    train, val: the scenario batches (the last training batch if resampled).
  """

  gains: controllers.Gains
  initial_gains: controllers.Gains
  params: Params
  history: list
  best_val_loss: float
  initial_val_loss: float
  best_step: int
  normalizers: jax.Array
  stop_reason: str
  train: Scenarios
  val: Scenarios


def setup(spec: TuneSpec):
  """(model, reference, initial gains, train key, validation scenarios) for ``spec``."""
  dtype = jnp.dtype(spec.dtype)
  if dtype == jnp.float64 and not jax.config.jax_enable_x64:
    raise ValueError("dtype='float64' needs jax_enable_x64 (asmc tune sets it)")
  model = irb120(dtype)
  reference = paper_reference(dtype)
  init = spec.init if spec.init is not None else paper_gains(spec.controller)
  init = jax.tree.map(lambda x: jnp.asarray(x, dtype), init)
  key_train, key_val = jax.random.split(jax.random.key(spec.seed))
  val = sample_scenarios(key_val, model, spec.scenarios, spec.validation_size)
  return model, reference, init, key_train, val


def device_shardings(*batch_sizes: int) -> Optional[tuple[NamedSharding, NamedSharding]]:
  """(rows, replicated) shardings over this process's devices, or None.

  None with one device or when a batch size does not divide evenly. With
  scenarios placed by ``rows`` and everything else by ``replicated``,
  ``loss_and_grad`` and ``evaluate`` run each device's rollouts there (XLA's
  partitioner follows the input shardings); the loss is the same up to the
  order of the final reductions.
  """
  mesh = local_mesh()
  if mesh.size < 2 or any(size % mesh.size for size in batch_sizes):
    return None
  return NamedSharding(mesh, PartitionSpec(BATCH_AXIS)), NamedSharding(mesh, PartitionSpec())


def tune(spec: TuneSpec, on_step: Optional[Callable[[StepRecord], None]] = None,
         train: Optional[Scenarios] = None, val: Optional[Scenarios] = None) -> TuneResult:
  """Runs the optimisation described by ``spec``.

  Args:
    spec: the problem (``load_spec`` reads one from TOML).
    on_step: called after every step with its ``StepRecord`` (progress).
    train, val: scenario batches replacing the sampled ones.

  Returns:
    the tuned gains and the history.
  """
  check_spec(spec)
  model, reference, init, key, sampled_val = setup(spec)
  val = sampled_val if val is None else val
  fixed_train = train
  if train is None:
    key, sub = jax.random.split(key)
    train = sample_scenarios(sub, model, spec.scenarios, spec.train_size)
  shardings = device_shardings(train.fault.onset.shape[0], val.fault.onset.shape[0])
  if shardings is None:
    place_rows = place_shared = lambda tree: tree
  else:  # committed from the start, so no step sees new input shardings (a recompile)
    place_rows = lambda tree: jax.device_put(tree, shardings[0])
    place_shared = lambda tree: jax.device_put(tree, shardings[1])
  train, val = place_rows(train), place_rows(val)
  model, reference, init = place_shared((model, reference, init))
  config, loss_spec, opt_spec, engine = spec.rollout, spec.loss, spec.optimizer, spec.engine
  dtype = model.mass.dtype

  params = init_params(init, spec.params)
  optimizer = make_optimizer(opt_spec)
  opt_state = optimizer.init(params)
  update = make_step(optimizer, init, spec.params)

  ones = place_shared(jnp.ones(len(Terms._fields), dtype))
  (_, aux0), _ = loss_and_grad(init, train, model, reference, ones, config, loss_spec,
                                engine)
  normalizers = place_shared(normalizers_for(aux0))

  def validate(gains):
    return float(evaluate(gains, val, model, reference, normalizers, config, loss_spec,
                          engine)[0])

  initial_val = validate(init)
  best = dict(val=initial_val, params=params, step=0)
  history, stale, rejections, stop = [], 0, 0, "max steps"
  for i in range(opt_spec.steps):
    start = time.perf_counter()
    if opt_spec.resample and fixed_train is None and i:
      key, sub = jax.random.split(key)
      train = place_rows(sample_scenarios(sub, model, spec.scenarios, spec.train_size))
    gains = gains_from_params(params, init, spec.params)
    (loss, aux), grad = loss_and_grad(gains, train, model, reference, normalizers, config,
                                      loss_spec, engine)
    params, opt_state, ok, grad_norm = update(params, opt_state, loss, grad)
    ok = bool(ok)
    step_time = time.perf_counter() - start
    val_loss = None
    if ok and (i + 1) % opt_spec.eval_every == 0:
      val_loss = validate(gains_from_params(params, init, spec.params))
    record = StepRecord(step=i + 1, loss=float(loss), val_loss=val_loss, accepted=ok,
                        grad_norm=float(grad_norm), step_time=step_time,
                        val_time=time.perf_counter() - start - step_time,
                        stability_penalty=float(jnp.mean(aux.stability_penalty)),
                        max_stability_ratio=float(jnp.max(aux.stability_ratio)),
                        dropped=int(jnp.sum(aux.dropped)))
    history.append(record)
    if on_step is not None:
      on_step(record)
    rejections = 0 if ok else rejections + 1
    if rejections >= opt_spec.max_rejections:
      stop = f"{rejections} consecutive non-finite steps"
      break
    if val_loss is not None and np.isfinite(val_loss):
      if val_loss < best["val"] * (1.0 - opt_spec.min_improvement):
        best, stale = dict(val=val_loss, params=params, step=i + 1), 0
      else:
        stale += 1
        if opt_spec.patience and stale >= opt_spec.patience:
          stop = f"no validation improvement in {stale} evaluations"
          break
  gains = gains_from_params(best["params"], init, spec.params)
  # Back to one device: later single-case work (paper cases, checks) is not replicated.
  local = lambda tree: jax.tree.map(jnp.asarray, jax.device_get(tree))
  return TuneResult(gains=local(gains), initial_gains=local(init),
                    params=local(best["params"]), history=history,
                    best_val_loss=best["val"], initial_val_loss=initial_val,
                    best_step=best["step"], normalizers=local(normalizers), stop_reason=stop,
                    train=train, val=val)


# --- Checks and evaluation ------------------------------------------------------------


def half_dt_config(config: RolloutConfig) -> RolloutConfig:
  """``config`` with the control sample time (and plant step) halved."""
  return dataclasses.replace(config, dt=config.dt / 2)


def half_dt_check(gains: controllers.Gains, scenarios: Scenarios, model: Robot, reference,
                  normalizers, spec: TuneSpec) -> dict[str, float]:
  """Performance of ``gains`` at dt and at dt / 2 on the same scenarios.

  The performance is the loss without the stability penalty (which depends on
  dt by design). Each of its terms is a time integral or a dt-independent sum,
  so gains that do not lean on the sampling give nearly the same value.

  Returns:
    ``{"performance", "performance_half_dt", "relative_change", "ok",
    "loss", "loss_half_dt"}``.
  """
  loss, aux = evaluate(gains, scenarios, model, reference, normalizers, spec.rollout,
                       spec.loss, spec.engine)
  loss_half, aux_half = evaluate(gains, scenarios, model, reference, normalizers,
                                 half_dt_config(spec.rollout), spec.loss, spec.engine)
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
    ratio, and flags ``within_margin`` (<= margin) and ``unstable_sampled``
    (>= 2, the explicit-sampling limit).
  """
  ratio = np.asarray(aux.stability_ratio).max(axis=0)
  psi_max = np.maximum(np.asarray(aux.metrics.final_psi_hat).max(axis=0),
                       np.asarray(gains.psi0))
  return dict(
      psi_over_a_dt=(dt * psi_max / np.asarray(gains.boundary)).tolist(),
      alpha_dt=(dt * np.asarray(gains.alpha)).tolist(),
      max_ratio=float(ratio.max()), margin=margin,
      within_margin=bool(ratio.max() <= margin),
      unstable_sampled=bool(ratio.max() >= 2.0))


def summarize(aux: LossAux, loss: float) -> dict[str, Any]:
  """Batch statistics of one evaluation, as plain floats."""
  m = aux.metrics
  live = ~np.asarray(m.diverged)
  mean = lambda x: float(np.mean(np.asarray(x)[live])) if live.any() else float("nan")
  return dict(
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


def evaluate_paper_cases(gains: controllers.Gains, model: Robot, reference,
                         spec: TuneSpec) -> dict[str, list[float]]:
  """max |e| per joint for t >= 1 s in the paper's normal, case 1, case 2 (plant = nominal x 1.1).

  Returns:
    ``{case: [6 floats]}`` plus ``"<case>_diverged"`` flags.
  """
  config = dataclasses.replace(spec.rollout, horizon=spec.paper_horizon, transient=1.0,
                               checkpoint_every=0)
  scenarios = paper_scenarios(model)
  ones = jnp.ones(len(Terms._fields), model.mass.dtype)
  _, aux = evaluate(gains, scenarios, model, reference, ones, config, spec.loss, spec.engine)
  out = {}
  for i, case in enumerate(("normal", "case1", "case2")):
    out[case] = np.asarray(aux.metrics.max_abs_error[i]).tolist()
    out[f"{case}_diverged"] = bool(aux.metrics.diverged[i])
  return out

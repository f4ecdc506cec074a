"""Sweep specifications: a TOML file of the axes to vary, validated and expanded.

A spec names the axes of a robustness sweep; every combination of them is one
closed-loop rollout (``asmc_jax.engines.xla.rollout``). Tables and keys (defaults
in brackets; ``LEVELS`` is a list of numbers or ``{start, stop, num}``, an
inclusive ``linspace``):

```toml
name = "monte_carlo"            # [file stem]
description = "..."             # [""]
robot = "panda"                 # ["irb120"] a shipped model (irb120, ur5e, panda) or
                                # an MJCF / URDF file, relative to the spec's folder;
                                # it sets n, the number of joints (asmc_jax.spec.robot)

[reference]                     # optional: q_d = offset + amplitude sin(omega t + phase),
amplitude = 1.0                 # a number or n numbers each; [eq. (24) for the irb120,
offset = [0.0, 0.5, 0.0, -1.5, 0.0, 1.5, 0.0]  # else centred in the joint ranges]
                                # q(0) = q_d(0)

[simulation]                    # static options of every rollout
horizon = 4.0                   # [4.0] s
dt = 0.001                      # [0.001] s
transient = 1.0                 # [1.0] s, start of the max|e| and RMS window
dtype = "float64"               # ["float64"] or "float32"
switching = "sat"               # ["sat"], "sign", "tanh"
integrator = "rk4"              # ["rk4"], "semi_implicit_euler"
plant_substeps = 1              # [1]
plant = "jax"                   # ["jax"], "mjx"
position_limit = 1000.0         # [1e3] rad, divergence bound
velocity_limit = 10000.0        # [1e4] rad/s, divergence bound

[world]                         # optional: the loop's non-idealities, keys as in
torque_limit = 150.0            # asmc_jax.spec.world (limits, encoder, noise, q'
noise_std = 1e-5                # estimate, delays); [the paper's ideal loop]
velocity = "difference"
measurement_delay = 1
[world.axes]                    # optional: a dim "world_<key>" per key, replacing the
noise_std = [0.0, 1e-5, 1e-4]   # table's value: LEVELS (one value for every joint) of
torque_limit = [inf, 150.0]     # a numeric key (torque_limit, rate_limit, drive_lag,
measurement_delay = [0, 1, 2]   # encoder_counts, noise_std, velocity_cutoff), distinct
                                # whole numbers of a delay, or names of velocity; the
                                # last three set the compiled program (one per value,
                                # each chunk holds one: their dims come first)

[fault]                         # optional: the fault's type (asmc_jax.model.faults) on
types = ["pdt", "lock"]         # the joints the phi dims degrade (phi_i < 1); [["pdt"]],
                                # dim "fault_type" when more than one, of:
#   pdt:          Phi = diag(phi) from onset (the paper's)
#   ramp:         Phi from I to diag(phi) over ``ramp`` s after onset
#   intermittent: Phi in force for the first ``duty`` of every ``period`` s
#   lock:         joints with phi_i < 1 stuck at their last torque before onset
#   loss:         joints with phi_i < 1 give no torque (phi_i = 0)
#   bias:         Phi = I, a torque (1 - phi_i) bias added after onset
ramp = 0.5                      # [0.5] s
period = 0.5                    # [0.5] s
duty = 0.5                      # [0.5] in (0, 1]
bias = [5.0, 5.0, 2.0, 0.5, 0.5, 0.1]  # N m, a number or n numbers; needed by "bias"
                                # (no default: what a wrist takes, a shoulder shrugs off)

[controllers]                   # dim "controller"
names = ["smc", "asmc", "smc_hard"]  # [["smc", "asmc"]]; a label other than
                                # "smc"/"asmc" needs a table with its kind
gains_file = "gains.json"       # optional (asmc_jax.io.gains format), relative
                                # to the spec's folder; its "smc"/"asmc" entries
                                # replace the paper's gains of those labels
[controllers.asmc]              # optional overrides, scalars or n numbers:
delta = 300.0                   #   asmc: alpha, boundary, psi0, delta, psi_max
                                #   (the bound on psi_hat, >= psi0; none by default)
[controllers.smc_hard]          #   smc: alpha, boundary, k (= psi0)
kind = "smc"
k = 60.0

[phi]                           # torque degradation, eq. (2)
mode = "random"                 # one of:
#   random:  samples, low [0], high [1], seed [0]       dim "sample"
#   pairs:   levels, joints [1..n]; others healthy      dims "pair", "phi_i", "phi_j"
#   uniform: levels, the same phi on every joint        dim "phi_level"
#   grid:    values = [LEVELS per joint] (n entries)   dims "phi_1" ... "phi_n"
#   cases:   labels (names of paper.CASE_PHI), values [n-vectors, optional; default
#            paper.case_phi(label, n)]                  dim "case"

[onset]
values = [0.0]                  # [[0.0]] s; dim "onset" when more than one

[parameter_error]               # the plant's error w.r.t. the controller's model
mode = "random"                 # ["none"], "scale" (x (1 + level)), "random" (U[-level, level])
levels = [0.1]                  # dim "param_error" when more than one
fields = ["mass", "com", "inertia"]   # also "dh_d", "dh_a" (irb120) or
                                # "translation", "tool_translation" (a model file)
seed = 0                        # random: [0]
draws = "sample"                # random: ["sample"] with random phi (one plant per
                                # phi sample), else an int [1]; dim "draw" when > 1

[output]
series = false                  # [false] store time series too
series_every = 10               # [10] samples between stored points

[run]
batch_size = 1024               # [1024] rollouts per chunk (not part of the result)
allow_large = false             # [false] run beyond the size limits (asmc_jax.sweep.size)
engine = "xla"                  # ["xla"] jit(vmap(rollout)); "fused": asmc_jax.engines.fused.engine,
                                # one GPU thread per rollout (on CPU the same step as
                                # vector code); plant "jax" and no series only; "auto":
                                # fused where it runs on a GPU (asmc_jax.engines.table);
                                # the same results to rounding (not part of the result)

[summary]
tolerance = 0.005               # [0.005] rad, the max|e| bound of the summary

[quick]                         # tables merged over the above by --quick
```

Gains are the paper's (Sec. 4) on each of the n joints, then the gains file's
(its n must be the robot's), then the inline keys.

The normalised spec (every default filled in, ``[quick]`` and ``--size``
applied, gains resolved to numbers) is what identifies a sweep: its hash
(``SweepSpec.hash``, without ``[run]``, ``description``, ``robot.path`` and
``robot.name``) guards an output store, and its TOML text (``SweepSpec.toml()``)
reproduces the sweep exactly. A robot other than the irb120 normalises to
``robot = {name, num_joints, sha256[, path]}`` (the sha256 of the model file: the
same file moved or renamed is the same sweep, a changed one another) and brings
the resolved ``[reference]``; the irb120 without a ``[reference]`` leaves both
out, as specs did before robots (their hashes and stores stay valid).

Random draws depend only on (seed, index), so a sweep of N samples is the
first N samples of any larger one with the same seed.

Sizes are estimated from the spec before anything is allocated and a spec
beyond the limits of ``asmc_jax.sweep.size`` is refused unless
``run.allow_large = true`` (``asmc sweep --allow-large``). Whatever the
override: at most ``MAX_LEVEL_POINTS`` points per level range,
``validation.MAX_NUM_STEPS`` samples per rollout, dt >= ``validation.MIN_DT``,
and scale levels in (-1, ``MAX_SCALE_LEVEL``].

Every check's message names the key and the bad value (``asmc_jax.spec.schema``).
"""

import dataclasses
import functools
import hashlib
import json
import math
import os
import pathlib
from typing import Optional

import numpy as np

from asmc_jax.control import controllers
from asmc_jax.model import faults as faults_lib
from asmc_jax.model import paper
from asmc_jax.spec import schema
from asmc_jax.spec import robot as spec_robot
from asmc_jax import validation
from asmc_jax.control.integrators import INTEGRATORS
from asmc_jax.engines import table as engine_table
from asmc_jax.io import gains as gains_io
from asmc_jax.plants import PLANTS
from asmc_jax.model.robot import INERTIAL_FIELDS, PERTURBABLE_FIELDS
from asmc_jax.model.world import World
from asmc_jax.spec.robot import RobotRef
from asmc_jax.sweep.size import check_size
from asmc_jax.spec import world as spec_world
from asmc_jax.spec.toml import to_toml

FORMAT = "asmc-jax-sweep/1"

CONTROLLER_KINDS = ("smc", "asmc")
PHI_MODES = ("random", "pairs", "uniform", "grid", "cases")
ERROR_MODES = ("none", "scale", "random")
DTYPES = ("float32", "float64")
ERROR_FIELDS = PERTURBABLE_FIELDS  # the irb120's; a model file's: spec_robot.perturbable_fields
DEFAULT_ERROR_FIELDS = INERTIAL_FIELDS

TOP_KEYS = ("format", "name", "description", "robot", "reference", "simulation", "world",
            "controllers", "phi", "fault", "onset", "parameter_error", "output", "run",
            "summary", "quick")

SIMULATION_DEFAULTS = {
    "horizon": paper.HORIZON, "dt": paper.DT, "transient": paper.TRANSIENT,
    "dtype": "float64", "switching": "sat", "integrator": "rk4", "plant_substeps": 1,
    "plant": "jax", "position_limit": 1e3, "velocity_limit": 1e4,
}
GAIN_KEYS = {"smc": ("kind", "alpha", "boundary", "k", "psi0", "delta"),
             "asmc": ("kind", "alpha", "boundary", "psi0", "delta", "psi_max")}
PHI_KEYS = {"random": ("samples", "low", "high", "seed"),
            "pairs": ("levels", "joints"),
            "uniform": ("levels",),
            "grid": ("values",),
            "cases": ("labels", "values")}
ERROR_KEYS = {"none": (), "scale": ("levels", "fields"),
              "random": ("levels", "fields", "seed", "draws")}
FAULT_DEFAULTS = {"types": ["pdt"], "ramp": 0.5, "period": 0.5, "duty": 0.5, "bias": None}
# World keys a sweep axis varies: numeric ones, batched in one program, and the static
# ones that set the loop's structure (a program per value).
WORLD_AXES = spec_world.CHECKS
STATIC_WORLD_AXES = spec_world.STATIC
OUTPUT_DEFAULTS = {"series": False, "series_every": 10}
RUN_DEFAULTS = {"batch_size": 1024, "engine": "xla", "allow_large": False}
ENGINES = engine_table.CHOICES
SUMMARY_DEFAULTS = {"tolerance": paper.TRACKING_BAND}

MAX_LEVEL_POINTS = 10**6
MAX_SCALE_LEVEL = 100.0  # a plant 101 x the nominal parameters

# Keys of a normalised spec that do not change what a sweep computes (and of its robot,
# the model file's path and name: ``identity``).
IDENTITY_EXCLUDED = ("run", "description")
# Streams of jax.random, folded into each seed so that equal seeds of
# different axes draw independent numbers.
PHI_STREAM = 1
PLANT_STREAM = 2


# ---------------------------------------------------------------- checks


def _levels(key: str, value, low=-math.inf, high=math.inf, low_open=False) -> list[float]:
  """A list of numbers, or ``{start, stop, num}``: ``num`` points from start to stop."""
  if isinstance(value, dict):
    schema.check_keys(key, value, ("start", "stop", "num"))
    for name in ("start", "stop", "num"):
      if name not in value:
        raise ValueError(f"{key} needs {name!r}: a range is {{start, stop, num}}")
    start = schema.number(f"{key}.start", value["start"], low, high, low_open)
    stop = schema.number(f"{key}.stop", value["stop"], low, high, low_open)
    num = schema.integer(f"{key}.num", value["num"], 1)
    if num > MAX_LEVEL_POINTS:
      schema.fail(f"{key}.num", num, f"it must be at most {MAX_LEVEL_POINTS} points per range")
    return [float(x) for x in np.linspace(start, stop, num)]
  if not isinstance(value, list) or not value:
    schema.fail(key, value, "it must be a non-empty list of numbers or {start, stop, num}")
  levels = [schema.number(f"{key}[{i}]", v, low, high, low_open) for i, v in enumerate(value)]
  if len(set(levels)) != len(levels):
    schema.fail(key, value, "the levels must be distinct")
  return levels


def _nonnegative(key: str, value) -> float:
  return schema.number(key, value, 0.0)


def _in_unit(key: str, value) -> float:
  return schema.number(key, value, 0.0, 1.0)


# ---------------------------------------------------------------- tables


def _simulation(table: dict) -> dict:
  schema.check_keys("simulation", table, SIMULATION_DEFAULTS)
  s = {**SIMULATION_DEFAULTS, **table}
  out = {
      "horizon": schema.positive("simulation.horizon", s["horizon"]),
      "dt": schema.positive("simulation.dt", s["dt"]),
      "transient": schema.number("simulation.transient", s["transient"], 0.0),
      "dtype": schema.choice("simulation.dtype", s["dtype"], DTYPES),
      "switching": schema.choice("simulation.switching", s["switching"],
                                 tuple(controllers.SWITCHING)),
      "integrator": schema.choice("simulation.integrator", s["integrator"], tuple(INTEGRATORS)),
      "plant_substeps": schema.integer("simulation.plant_substeps", s["plant_substeps"], 1),
      "plant": schema.choice("simulation.plant", s["plant"], PLANTS),
      "position_limit": schema.positive("simulation.position_limit", s["position_limit"]),
      "velocity_limit": schema.positive("simulation.velocity_limit", s["velocity_limit"]),
  }
  if out["dt"] > out["horizon"]:
    schema.fail("simulation.dt", out["dt"],
                f"it must not exceed simulation.horizon={out['horizon']}")
  if out["dt"] < validation.MIN_DT:
    schema.fail("simulation.dt", out["dt"], f"it must be >= {validation.MIN_DT} s")
  steps = out["horizon"] / out["dt"]
  if not math.isfinite(steps) or steps > validation.MAX_NUM_STEPS:
    schema.fail("simulation.horizon", out["horizon"],
                f"with simulation.dt={out['dt']} it gives {steps:.3g} samples per rollout; "
                f"at most {validation.MAX_NUM_STEPS} are allowed")
  num_steps = int(round(steps))
  last_sample = (num_steps - 1) * out["dt"]
  if not out["transient"] <= last_sample:
    schema.fail("simulation.transient", out["transient"],
                f"it must be at most the last sample time {last_sample:g} s of "
                f"simulation.horizon={out['horizon']} (the max|e| window starts at the "
                "transient)")
  validation.check_float32_steps(
      num_steps, out["dtype"], f"simulation.horizon={out['horizon']} with simulation.dt={out['dt']}")
  return out


def _gains_file(path: str, robot: RobotRef) -> dict[str, dict[str, list[float]]]:
  """The gains of a gains file (``asmc_jax.io.gains``) as lists, by controller; its
  number of joints must be the robot's."""
  # pylint: disable=import-outside-toplevel
  import jax
  from asmc_jax.io.gains import load_gains
  with jax.enable_x64(True):  # the file's numbers exactly, whatever the session's dtype
    by_controller = load_gains(path, dtype=np.float64, num_joints=robot.num_joints,
                               robot=robot.name)
  return {label: {f: [float(x) for x in np.asarray(getattr(g, f))] for f in g._fields
                  if getattr(g, f) is not None}
          for label, g in by_controller.items()}


def _controller(label: str, table: dict, from_file: dict, robot: RobotRef) -> dict:
  key = f"controllers.{label}"
  table = schema.table(key, table)
  kind = table.get("kind", label)
  if kind not in CONTROLLER_KINDS:
    if "kind" in table:
      schema.fail(f"{key}.kind", kind, f"choose one of {CONTROLLER_KINDS}")
    raise ValueError(f"controller {label!r} needs {key}.kind, one of {CONTROLLER_KINDS} "
                     "(only the labels 'smc' and 'asmc' imply their kind)")
  schema.check_keys(key, table, GAIN_KEYS[kind])
  gains = {k: [v] * robot.num_joints for k, v in controllers.PAPER_GAINS[kind].items()}
  gains.update(from_file.get(label, {}))
  if kind == "smc" and "k" in table and "psi0" in table:
    raise ValueError(f"{key}: give k or psi0 (the same gain of eq. (25)), not both")
  checks = {"alpha": schema.positive, "boundary": schema.positive, "psi0": _nonnegative,
            "k": _nonnegative, "delta": _nonnegative, "psi_max": schema.positive}
  for name, value in table.items():
    if name != "kind":
      gains["psi0" if name == "k" else name] = spec_robot.per_joint(f"{key}.{name}", value,
                                                                    robot, checks[name])
  if kind == "smc" and any(gains["delta"]):
    schema.fail(f"{key}.delta", gains["delta"], "SMC has delta = 0 (use kind = 'asmc' to adapt)")
  if "psi_max" in gains and any(c < p for c, p in zip(gains["psi_max"], gains["psi0"])):
    schema.fail(f"{key}.psi_max", gains["psi_max"],
                f"the bound on psi_hat must be >= psi0={gains['psi0']}")
  return {"kind": kind, **gains}


def _controllers(table: dict, base_dir: Optional[str], gains_override: Optional[str],
                 robot: RobotRef) -> dict:
  names = table.get("names", list(CONTROLLER_KINDS))
  if (not isinstance(names, list) or not names
      or not all(isinstance(n, str) and n for n in names)):
    schema.fail("controllers.names", names, "it must be a non-empty list of labels")
  if len(set(names)) != len(names) or {"names", "gains_file"} & set(names):
    schema.fail("controllers.names", names,
                "labels must be distinct and not 'names' or 'gains_file'")
  for name in table:
    if name not in ("names", "gains_file") and name not in names:
      raise ValueError(f"unknown key 'controllers.{name}'; allowed: 'names', 'gains_file' "
                       f"and a table per label in controllers.names {tuple(names)}")
  gains_file = gains_override
  if gains_file is None and table.get("gains_file") is not None:
    gains_file = schema.string("controllers.gains_file", table["gains_file"])
    if base_dir is not None and not os.path.isabs(gains_file):
      gains_file = os.path.join(base_dir, gains_file)
  from_file = {}
  if gains_file is not None:
    if os.path.basename(gains_file) in gains_io.SHIPPED and not os.path.isfile(gains_file):
      gains_file = gains_io.gains_path(os.path.basename(gains_file))
    if not os.path.isfile(gains_file):
      raise FileNotFoundError(f"gains file {gains_file!r} does not exist (nor is it a "
                              f"shipped set: {', '.join(gains_io.SHIPPED)})")
    from_file = _gains_file(gains_file, robot)
  out = {"names": list(names)}
  for label in names:
    out[label] = _controller(label, table.get(label, {}), from_file, robot)
  return out


def _check_gains_fit(controllers: dict, dtype: str) -> None:
  """Every finite gain representable in the sweep's dtype (1e300 is no float32 gain)."""
  largest = float(np.finfo(dtype).max)
  for label in controllers["names"]:
    for field, values in controllers[label].items():
      if field != "kind" and any(math.isfinite(v) and abs(v) > largest for v in values):
        schema.fail(f"controllers.{label}.{field}", values,
                    f"simulation.dtype = {dtype!r} holds numbers up to {largest:.4g}")


def _phi(table: dict, size: Optional[int], robot: RobotRef) -> dict:
  n = robot.num_joints
  note = spec_robot.joints_note(robot)
  mode = schema.choice("phi.mode", table.get("mode"), PHI_MODES)
  schema.check_keys("phi", table, ("mode",) + PHI_KEYS[mode], f" with phi.mode = {mode!r}")
  table = dict(table)
  if size is not None:
    table = _apply_size(mode, table, size)
  if mode == "random":
    if "samples" not in table:
      raise ValueError("phi.samples is required for phi.mode = 'random'")
    low = _in_unit("phi.low", table.get("low", 0.0))
    high = _in_unit("phi.high", table.get("high", 1.0))
    if low > high:
      schema.fail("phi.low", low, f"it must not exceed phi.high={high}")
    return {"mode": mode, "samples": schema.integer("phi.samples", table["samples"], 1),
            "low": low, "high": high, "seed": schema.integer("phi.seed", table.get("seed", 0), 0)}
  if mode == "pairs":
    if "levels" not in table:
      raise ValueError("phi.levels is required for phi.mode = 'pairs'")
    joints = table.get("joints", list(range(1, n + 1)))
    if (not isinstance(joints, list) or len(joints) < 2 or len(set(joints)) != len(joints)
        or not all(isinstance(j, int) and not isinstance(j, bool) and 1 <= j <= n
                   for j in joints)):
      schema.fail("phi.joints", joints,
                  f"it must list at least 2 distinct joints in 1..{n}{note}")
    return {"mode": mode, "levels": _levels("phi.levels", table["levels"], 0.0, 1.0),
            "joints": sorted(joints)}
  if mode == "uniform":
    if "levels" not in table:
      raise ValueError("phi.levels is required for phi.mode = 'uniform'")
    return {"mode": mode, "levels": _levels("phi.levels", table["levels"], 0.0, 1.0)}
  if mode == "grid":
    values = table.get("values")
    if not isinstance(values, list) or len(values) != n:
      schema.fail("phi.values", values,
                  f"grid needs a list of {n} level lists, one per joint{note}")
    return {"mode": mode, "values": [_levels(f"phi.values[{i}]", v, 0.0, 1.0)
                                     for i, v in enumerate(values)]}
  labels = table.get("labels")
  if (not isinstance(labels, list) or not labels
      or not all(isinstance(x, str) for x in labels) or len(set(labels)) != len(labels)):
    schema.fail("phi.labels", labels, "it must be a non-empty list of distinct case names")
  if "values" in table:
    values = table["values"]
    if not isinstance(values, list) or len(values) != len(labels):
      schema.fail("phi.values", values, f"it must hold one {n}-vector per label")
    vectors = [spec_robot.vector(f"phi.values[{i}]", v, robot, _in_unit)
               for i, v in enumerate(values)]
  else:
    for label in labels:
      schema.choice("phi.labels", label, paper.CASES)
    vectors = [list(paper.case_phi(label, n)) for label in labels]
  return {"mode": mode, "labels": list(labels), "values": vectors}


def _apply_size(mode: str, table: dict, size: int) -> dict:
  """``--size``: the number of random samples, or of points of each level range."""
  schema.integer("size", size, 1)
  if mode == "random":
    return {**table, "samples": size}
  if mode == "cases":
    raise ValueError("size does not apply to phi.mode = 'cases'")
  def resize(key, levels):
    if not isinstance(levels, dict):
      raise ValueError(f"size needs {key} as a range {{start, stop, num}}, not a list")
    return {**levels, "num": size}
  if mode == "grid":
    values = table.get("values")
    if not isinstance(values, list):
      return table
    if not any(isinstance(v, dict) for v in values):
      raise ValueError("size needs at least one of phi.values as a range {start, stop, num}")
    return {**table, "values": [{**v, "num": size} if isinstance(v, dict) else v
                                for v in values]}
  return {**table, "levels": resize("phi.levels", table.get("levels"))}


def _world_axes(table, num_steps: int) -> dict:
  """``[world.axes]``: key -> distinct levels, each checked as the ``[world]`` key."""
  table = schema.table("world.axes", table)
  schema.check_keys("world.axes", table, tuple(WORLD_AXES) + STATIC_WORLD_AXES)
  axes = {}
  for name, value in table.items():
    key = f"world.axes.{name}"
    if isinstance(value, dict) and name in WORLD_AXES:
      value = _levels(key, value, 0.0)
    if not isinstance(value, list) or not value:
      schema.fail(key, value, "it must be a non-empty list" + (
          "" if name in STATIC_WORLD_AXES else " of numbers or {start, stop, num}"))
    if name in STATIC_WORLD_AXES:
      levels = [spec_world.static_value(f"{key}[{i}]", name, v, num_steps)
                for i, v in enumerate(value)]
    else:
      levels = [WORLD_AXES[name](f"{key}[{i}]", v) for i, v in enumerate(value)]
    if len(set(levels)) != len(levels):
      schema.fail(key, value, "the levels must be distinct")
    axes[name] = levels
  return axes


def _world(raw, robot: RobotRef, num_steps: int) -> Optional[dict]:
  """The normalised ``[world]`` (``spec.world.normalise``) with its ``axes`` if given;
  None without the table."""
  if raw is None:
    return None
  table = dict(schema.table("world", raw))
  axes = table.pop("axes", None)
  world = spec_world.normalise("world", table, robot, num_steps)
  if axes is not None:  # a world without axes keeps its form (and its stores)
    world["axes"] = _world_axes(axes, num_steps)
  return world


def _fault(table: dict, robot: RobotRef) -> dict:
  """``[fault]``: the types and their parameters; ``bias`` per joint (0 unless "bias")."""
  schema.check_keys("fault", table, FAULT_DEFAULTS)
  t = {**FAULT_DEFAULTS, **table}
  types = list(schema.names("fault.types", t["types"], faults_lib.TYPES))
  if not types or len(set(types)) != len(types):
    schema.fail("fault.types", t["types"], f"it must be a non-empty list of distinct types "
                f"from {faults_lib.TYPES}")
  if "bias" in types and t["bias"] is None:
    raise ValueError('fault.types has "bias": it needs fault.bias, the bias torque in N m '
                     "(a number or one per joint; it is added in full where phi_i = 0)")
  bias = 0.0 if t["bias"] is None else t["bias"]
  return {"types": types,
          "ramp": schema.positive("fault.ramp", t["ramp"]),
          "period": schema.positive("fault.period", t["period"]),
          "duty": schema.number("fault.duty", t["duty"], 0.0, 1.0, low_open=True),
          "bias": spec_robot.per_joint("fault.bias", bias, robot)}


def _onset(table: dict, horizon: float) -> dict:
  schema.check_keys("onset", table, ("values",))
  values = _levels("onset.values", table.get("values", [0.0]), 0.0)
  for i, v in enumerate(values):
    if v >= horizon:
      schema.fail(f"onset.values[{i}]", v, f"it must be below simulation.horizon={horizon}")
  return {"values": values}


def _fields(key: str, value, robot: RobotRef) -> list[str]:
  allowed = spec_robot.perturbable_fields(robot)
  if (not isinstance(value, list) or not value or len(set(value)) != len(value)
      or not all(v in allowed for v in value)):
    schema.fail(key, value, f"it must be a list of distinct fields from {allowed}"
                + ("" if robot.is_default else f" (the fields of {robot.describe()})"))
  return list(value)


def _parameter_error(table: dict, phi: dict, robot: RobotRef) -> dict:
  mode = schema.choice("parameter_error.mode", table.get("mode", "none"), ERROR_MODES)
  schema.check_keys("parameter_error", table, ("mode",) + ERROR_KEYS[mode],
                    f" with parameter_error.mode = {mode!r}")
  if mode == "none":
    return {"mode": mode}
  if "levels" not in table:
    raise ValueError(f"parameter_error.levels is required for parameter_error.mode = {mode!r}")
  fields = _fields("parameter_error.fields", table.get("fields", list(DEFAULT_ERROR_FIELDS)),
                   robot)
  if mode == "scale":
    # A factor 1 + level must keep masses positive.
    return {"mode": mode, "fields": fields,
            "levels": _levels("parameter_error.levels", table["levels"], -1.0,
                              MAX_SCALE_LEVEL, low_open=True)}
  levels = _levels("parameter_error.levels", table["levels"], 0.0, 1.0)
  if any(level >= 1.0 for level in levels):
    schema.fail("parameter_error.levels", levels, "random errors must be below 1 (100%)")
  draws = table.get("draws", "sample" if phi["mode"] == "random" else 1)
  if draws == "sample":
    if phi["mode"] != "random":
      schema.fail("parameter_error.draws", draws,
                  "'sample' pairs one plant with each phi sample and needs phi.mode = 'random'")
  else:
    draws = schema.integer("parameter_error.draws", draws, 1)
  return {"mode": mode, "fields": fields, "levels": levels, "draws": draws,
          "seed": schema.integer("parameter_error.seed", table.get("seed", 0), 0)}


def _output(table: dict) -> dict:
  schema.check_keys("output", table, OUTPUT_DEFAULTS)
  t = {**OUTPUT_DEFAULTS, **table}
  return {"series": schema.boolean("output.series", t["series"]),
          "series_every": schema.integer("output.series_every", t["series_every"], 1)}


def _run(table: dict) -> dict:
  schema.check_keys("run", table, RUN_DEFAULTS)
  t = {**RUN_DEFAULTS, **table}
  return {"batch_size": schema.integer("run.batch_size", t["batch_size"], 1),
          "engine": schema.choice("run.engine", t["engine"], ENGINES),
          "allow_large": schema.boolean("run.allow_large", t["allow_large"])}


# An engine's requirements (``engines.table.Unmet``) in this spec's terms.
_SPEC_TERMS = {"plant": lambda m: f"simulation.plant={m.needs}, got {m.got}",
               "record_every": lambda m: "output.series = false (it computes metrics only)",
               "world": lambda m: "no [world] table (it runs the ideal loop)",
               "fault": lambda m: 'fault.types = ["pdt"] (the paper\'s fault alone)'}


def _check_engine(run: dict, simulation: dict, output: dict, world, fault) -> None:
  if run["engine"] == "auto":  # falls back to the XLA engine wherever the fused one does not run
    return
  beyond_pdt = fault is not None and fault["types"] != ["pdt"]
  missing = engine_table.unmet(run["engine"], plant=simulation["plant"],
                               record_every=int(output["series"]),
                               world=None if world is None else World(),
                               fault=faults_lib.Fault(np.ones(1), 0.0, ramp=0.0)
                               if beyond_pdt else None)
  if missing:
    schema.fail("run.engine", run["engine"],
                "it needs " + "; ".join(_SPEC_TERMS[m.option](m) for m in missing))


def _summary(table: dict) -> dict:
  schema.check_keys("summary", table, SUMMARY_DEFAULTS)
  t = {**SUMMARY_DEFAULTS, **table}
  return {"tolerance": schema.positive("summary.tolerance", t["tolerance"])}


def _other_mode(old: dict, new: dict) -> bool:
  """A ``[quick]`` table with another ``mode`` replaces the spec's table instead of merging."""
  return new.get("mode", old.get("mode")) != old.get("mode")


def normalise(raw: dict, *, name: Optional[str] = None, base_dir: Optional[str] = None,
              quick: bool = False, size: Optional[int] = None,
              gains_file: Optional[str] = None, batch_size: Optional[int] = None,
              engine: Optional[str] = None, allow_large: Optional[bool] = None,
              robot: Optional[str] = None) -> dict:
  """The validated spec with every default filled in.

  Args:
    raw: the parsed TOML.
    name: default for ``name`` (the file stem).
    base_dir: folder that a relative ``robot`` and ``controllers.gains_file`` are
      relative to.
    quick: merge the ``[quick]`` table over the spec.
    size: number of random phi samples, or of points per phi level range.
    gains_file: a gains JSON file that replaces ``controllers.gains_file``.
    batch_size: replaces ``run.batch_size``.
    engine: replaces ``run.engine``.
    allow_large: replaces ``run.allow_large`` (run beyond the size limits).
    robot: a shipped name or a model file (relative to the working directory)
      replacing ``robot``.

  Returns:
    a dict of plain Python values (see the module docstring).

  Raises:
    ValueError: a key or value is not allowed, or the sweep is beyond the size
      limits (``check_size``); the message names it.
  """
  raw = schema.table("spec", raw)
  schema.check_keys("", raw, TOP_KEYS)
  if "format" in raw and raw["format"] != FORMAT:
    schema.fail("format", raw["format"], f"this version reads {FORMAT!r}")
  if quick:
    if "quick" not in raw:
      raise ValueError("the spec has no [quick] table, so --quick does not apply; "
                       "use --size, or add a [quick] table")
    quick_table = schema.table("quick", raw["quick"])
    schema.check_keys("quick", quick_table, [k for k in TOP_KEYS if k not in ("quick", "format")])
    raw = schema.merge(raw, quick_table, replaces=_other_mode)
  for key in ("reference", "simulation", "controllers", "phi", "onset", "parameter_error",
              "output", "run", "summary"):
    schema.table(key, raw.get(key, {}))
  if "phi" not in raw:
    raise ValueError("the spec needs a [phi] table with a mode, one of " + str(PHI_MODES))
  spec_name = raw.get("name", name)
  if not isinstance(spec_name, str) or not spec_name:
    schema.fail("name", spec_name, "it must be a non-empty string")
  if robot is not None:
    robot_ref = spec_robot.resolve("robot", robot)
  else:
    robot_ref = spec_robot.resolve("robot", raw.get("robot", spec_robot.DEFAULT), base_dir)
  simulation = _simulation(raw.get("simulation", {}))
  phi = _phi(raw["phi"], size, robot_ref)
  run = _run(raw.get("run", {}))
  if batch_size is not None:
    run["batch_size"] = schema.integer("batch_size", batch_size, 1)
  if engine is not None:
    run["engine"] = schema.choice("engine", engine, ENGINES)
  if allow_large is not None:
    if not isinstance(allow_large, bool):
      schema.fail("allow_large", allow_large, "it must be True or False")
    run["allow_large"] = allow_large
  output = _output(raw.get("output", {}))
  num_steps = int(round(simulation["horizon"] / simulation["dt"]))
  world = _world(raw.get("world"), robot_ref, num_steps)
  fault = (None if "fault" not in raw
           else _fault(schema.table("fault", raw["fault"]), robot_ref))
  _check_engine(run, simulation, output, world, fault)
  description = schema.string("description", raw.get("description", ""))
  if robot is not None:  # the spec's words may name its own robot: say which one ran
    own = raw.get("robot", spec_robot.DEFAULT)
    own = own.get("name", own) if isinstance(own, dict) else own
    if str(own) != robot_ref.name:
      description = (f"{description} [run on {robot_ref.describe()} (robot= replacing "
                     f"the spec's {str(own)!r})]").lstrip()
  spec = {
      "format": FORMAT,
      "name": spec_name,
      "description": description,
  }
  # The irb120 with the paper's reference keeps the form of specs before robots.
  robot_entry = spec_robot.canonical(robot_ref)
  if robot_entry is not None:
    spec["robot"] = robot_entry
  reference = spec_robot.reference_table("reference", raw.get("reference", {}), robot_ref)
  if reference is not None:
    spec["reference"] = reference
  if world is not None:  # specs without a [world] keep their form (and their stores)
    spec["world"] = world
  if fault is not None:  # and so do those without a [fault]
    spec["fault"] = fault
  spec |= {
      "simulation": simulation,
      "controllers": _controllers(raw.get("controllers", {}), base_dir, gains_file, robot_ref),
      "phi": phi,
      "onset": _onset(raw.get("onset", {}), simulation["horizon"]),
      "parameter_error": _parameter_error(raw.get("parameter_error", {}), phi, robot_ref),
      "output": output,
      "run": run,
      "summary": _summary(raw.get("summary", {})),
  }
  _check_gains_fit(spec["controllers"], simulation["dtype"])
  check_size(spec)
  return spec


# ---------------------------------------------------------------- spec


@dataclasses.dataclass(frozen=True)
class SweepSpec:
  """A validated sweep: the normalised spec and the text it came from.

  Attributes:
    spec: the normalised spec (``normalise``).
    source: the TOML text as written by the user ("" if built from a dict).
  """

  spec: dict
  source: str = ""

  @property
  def name(self) -> str:
    return self.spec["name"]

  @property
  def batch_size(self) -> int:
    return self.spec["run"]["batch_size"]

  @property
  def engine(self) -> str:
    return self.spec["run"]["engine"]

  @functools.cached_property
  def robot(self) -> RobotRef:
    """The sweep's robot (``asmc_jax.spec.robot``)."""
    return spec_robot.of_spec(self.spec.get("robot"))

  @property
  def num_joints(self) -> int:
    return num_joints(self.spec)

  @functools.cached_property
  def hash(self) -> str:
    """sha256 of ``identity(spec)``: the normalised spec without what has no effect on
    the results (``run``, ``description``, the model file's path and name)."""
    content = identity(self.spec)
    text = json.dumps(content, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()

  def toml(self) -> str:
    return to_toml(self.spec)

  def seeds(self) -> dict[str, int]:
    seeds = {}
    if self.spec["phi"]["mode"] == "random":
      seeds["phi"] = self.spec["phi"]["seed"]
    if self.spec["parameter_error"]["mode"] == "random":
      seeds["parameter_error"] = self.spec["parameter_error"]["seed"]
    return seeds


def identity(spec: dict) -> dict:
  """What identifies a normalised spec's sweep: all but ``IDENTITY_EXCLUDED``, and of
  the robot its model file's content (sha256) and n, not the file's path or name."""
  content = {k: v for k, v in spec.items() if k not in IDENTITY_EXCLUDED}
  if "robot" in content:
    content["robot"] = {k: v for k, v in content["robot"].items() if k not in ("path", "name")}
  return content


def num_joints(spec: dict) -> int:
  """n of a normalised spec (the irb120's 6 when it names no robot)."""
  return spec.get("robot", {}).get("num_joints", paper.NUM_JOINTS)


def parse(source, **overrides) -> SweepSpec:
  """A ``SweepSpec`` from a TOML file path, a dict, or a ``SweepSpec``.

  Args:
    source: path of a TOML spec (``str`` or ``os.PathLike``), a dict shaped
      like the parsed TOML, or a ``SweepSpec`` (re-normalised with the
      overrides).
    **overrides: ``quick``, ``size``, ``gains_file``, ``batch_size``,
      ``engine``, ``allow_large``, ``robot`` as in ``normalise``.

  Raises:
    ValueError: the spec is invalid; FileNotFoundError: no such file.
  """
  if isinstance(source, SweepSpec):
    return SweepSpec(normalise(source.spec, **overrides), source.source)
  if isinstance(source, dict):
    return SweepSpec(normalise(source, **overrides), "")
  if isinstance(source, (str, os.PathLike)):
    path = pathlib.Path(source)
    if not path.is_file():
      raise FileNotFoundError(f"sweep spec {str(path)!r} does not exist")
    raw, text = schema.load_toml(path)
    return SweepSpec(normalise(raw, name=path.stem, base_dir=str(path.parent.resolve()),
                               **overrides), text)
  raise ValueError(f"sweep spec {source!r} is not allowed; give a TOML path, a dict or a "
                   "SweepSpec")


def differences(a: dict, b: dict, prefix: str = "") -> list[str]:
  """Dotted keys whose values differ between two normalised specs."""
  keys = []
  for key in sorted(set(a) | set(b)):
    path = f"{prefix}{key}"
    va, vb = a.get(key), b.get(key)
    if isinstance(va, dict) and isinstance(vb, dict):
      keys += differences(va, vb, path + ".")
    elif va != vb:
      keys.append(path)
  return keys

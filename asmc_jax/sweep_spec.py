"""Sweep specifications: a TOML file of the axes to vary, validated and expanded.

A spec names the axes of a robustness sweep; every combination of them is one
closed-loop rollout (``asmc_jax.rollout.rollout``). Tables and keys (defaults
in brackets; ``LEVELS`` is a list of numbers or ``{start, stop, num}``, an
inclusive ``linspace``)::

  name = "monte_carlo"            # [file stem]
  description = "..."             # [""]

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

  [controllers]                   # dim "controller"
  names = ["smc", "asmc", "smc_hard"]  # [["smc", "asmc"]]; a label other than
                                  # "smc"/"asmc" needs a table with its kind
  gains_file = "gains.json"       # optional (asmc_jax.gains_io format), relative
                                  # to the spec's folder; its "smc"/"asmc" entries
                                  # replace the paper's gains of those labels
  [controllers.asmc]              # optional overrides, scalars or 6 numbers:
  delta = 300.0                   #   asmc: alpha, boundary, psi0, delta
  [controllers.smc_hard]          #   smc: alpha, boundary, k (= psi0)
  kind = "smc"
  k = 60.0

  [phi]                           # torque degradation, eq. (2)
  mode = "random"                 # one of:
  #   random:  samples, low [0], high [1], seed [0]       dim "sample"
  #   pairs:   levels, joints [1..6]; others healthy      dims "pair", "phi_i", "phi_j"
  #   uniform: levels, the same phi on every joint        dim "phi_level"
  #   grid:    values = [LEVELS per joint] (6 entries)   dims "phi_1" ... "phi_6"
  #   cases:   labels (names of PAPER_CASES), values [6-vectors, optional]  dim "case"

  [onset]
  values = [0.0]                  # [[0.0]] s; dim "onset" when more than one

  [parameter_error]               # the plant's error w.r.t. the controller's model
  mode = "random"                 # ["none"], "scale" (x (1 + level)), "random" (U[-level, level])
  levels = [0.1]                  # dim "param_error" when more than one
  fields = ["mass", "com", "inertia"]
  seed = 0                        # random: [0]
  draws = "sample"                # random: ["sample"] with random phi (one plant per
                                  # phi sample), else an int [1]; dim "draw" when > 1

  [output]
  series = false                  # [false] store time series too
  series_every = 10               # [10] samples between stored points

  [run]
  batch_size = 1024               # [1024] rollouts per chunk (not part of the result)
  allow_large = false             # [false] run beyond the size limits below
  engine = "xla"                  # ["xla"] jit(vmap(rollout)); "fused": asmc_jax.fused,
                                  # one GPU thread per rollout (on CPU the same step as
                                  # vector code); plant "jax" and no series only; the same
                                  # results to rounding (not part of the result)

  [summary]
  tolerance = 0.005               # [0.005] rad, the max|e| bound of the summary

  [quick]                         # tables merged over the above by --quick

Gains are the paper's (Sec. 4), then the gains file's, then the inline keys.

The normalised spec (every default filled in, ``[quick]`` and ``--size``
applied, gains resolved to numbers) is what identifies a sweep: its hash
(``SweepSpec.hash``, without ``[run]`` and ``description``) guards an output
store, and its TOML text (``SweepSpec.toml()``) reproduces the sweep exactly.

Random draws depend only on (seed, index), so a sweep of N samples is the
first N samples of any larger one with the same seed.

Sizes are estimated from the spec before anything is allocated (``estimate``)
and a spec beyond these limits is refused unless ``run.allow_large = true``
(``asmc sweep --allow-large``): more than ``MAX_ROLLOUTS`` rollouts, more than
``MAX_CHUNKS`` chunks, or input tables plus one chunk's results (plus the whole
result when it is kept in memory) above ``memory_limit()``, half the host's
physical memory. Whatever the override: at most ``MAX_LEVEL_POINTS`` points
per level range, ``validation.MAX_NUM_STEPS`` samples per rollout, dt >=
``validation.MIN_DT``, and scale levels in (-1, ``MAX_SCALE_LEVEL``].
"""

import copy
import dataclasses
import functools
import hashlib
import json
import math
import numbers
import os
import pathlib
import tomllib
from typing import Any, Optional

import numpy as np

from asmc_jax import controllers
from asmc_jax import validation
from asmc_jax.faults import PAPER_CASES
from asmc_jax.integrators import INTEGRATORS
from asmc_jax.plants import BACKENDS
from asmc_jax.robot import INERTIAL_FIELDS, PERTURBABLE_FIELDS

FORMAT = "asmc-jax-sweep/1"
NUM_JOINTS = 6

CONTROLLER_KINDS = ("smc", "asmc")
PHI_MODES = ("random", "pairs", "uniform", "grid", "cases")
ERROR_MODES = ("none", "scale", "random")
DTYPES = ("float32", "float64")
ERROR_FIELDS = PERTURBABLE_FIELDS
DEFAULT_ERROR_FIELDS = INERTIAL_FIELDS

TOP_KEYS = ("format", "name", "description", "simulation", "controllers", "phi",
            "onset", "parameter_error", "output", "run", "summary", "quick")
SIMULATION_DEFAULTS = {
    "horizon": 4.0, "dt": 1e-3, "transient": 1.0, "dtype": "float64",
    "switching": "sat", "integrator": "rk4", "plant_substeps": 1, "plant": "jax",
    "position_limit": 1e3, "velocity_limit": 1e4,
}
GAIN_KEYS = {"smc": ("kind", "alpha", "boundary", "k", "psi0", "delta"),
             "asmc": ("kind", "alpha", "boundary", "psi0", "delta")}
PHI_KEYS = {"random": ("samples", "low", "high", "seed"),
            "pairs": ("levels", "joints"),
            "uniform": ("levels",),
            "grid": ("values",),
            "cases": ("labels", "values")}
ERROR_KEYS = {"none": (), "scale": ("levels", "fields"),
              "random": ("levels", "fields", "seed", "draws")}
OUTPUT_DEFAULTS = {"series": False, "series_every": 10}
RUN_DEFAULTS = {"batch_size": 1024, "engine": "xla", "allow_large": False}
ENGINES = ("xla", "fused")
SUMMARY_DEFAULTS = {"tolerance": 0.005}

# Size limits (see the module docstring).
MAX_ROLLOUTS = 10**9
MAX_CHUNKS = 10**6
MAX_LEVEL_POINTS = 10**6
MAX_SCALE_LEVEL = 100.0  # a plant 101 x the nominal parameters
# Values per rollout of the plant table (mass 6, com 18, inertia 54, dh_d 6, dh_a 6)
# and of the metrics (9 per-joint fields, 2 scalars); time series: 8 fields per joint.
PLANT_VALUES = 90
METRIC_VALUES = 9 * NUM_JOINTS + 2
SERIES_VALUES = 8 * NUM_JOINTS

# Keys of a normalised spec that do not change what a sweep computes.
IDENTITY_EXCLUDED = ("run", "description")
# Streams of jax.random, folded into each seed so that equal seeds of
# different axes draw independent numbers.
PHI_STREAM = 1
PLANT_STREAM = 2


# ---------------------------------------------------------------- checks


def _fail(key: str, value, allowed: str):
  raise ValueError(f"{key}={value!r} is not allowed; {allowed}")


def _is_number(value) -> bool:
  return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _check_table(key: str, value) -> dict:
  if not isinstance(value, dict):
    _fail(key, value, "it must be a table")
  return value


def _check_keys(key: str, table: dict, allowed, context: str = "") -> None:
  for name in table:
    if name not in allowed:
      where = f"in [{key}]" if key else "at the top level"
      raise ValueError(f"unknown key '{key + '.' if key else ''}{name}'{context}; "
                       f"allowed {where}: {tuple(allowed)}")


def _number(key: str, value, low=-math.inf, high=math.inf, low_open=False) -> float:
  if not _is_number(value) or not math.isfinite(value):
    _fail(key, value, "it must be a finite number")
  if value < low or value > high or (low_open and value == low):
    bracket = "(" if low_open else "["
    _fail(key, value, f"it must lie in {bracket}{low}, {high}]")
  return float(value)


def _positive(key: str, value) -> float:
  if not _is_number(value) or not math.isfinite(value) or value <= 0:
    _fail(key, value, "it must be a finite number > 0")
  return float(value)


def _integer(key: str, value, minimum: int) -> int:
  if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
    _fail(key, value, f"it must be an integer >= {minimum}")
  return int(value)


def _choice(key: str, value, allowed) -> Any:
  if value not in allowed:
    _fail(key, value, f"choose one of {tuple(allowed)}")
  return value


def _string(key: str, value) -> str:
  if not isinstance(value, str):
    _fail(key, value, "it must be a string")
  return value


def _levels(key: str, value, low=-math.inf, high=math.inf, low_open=False) -> list[float]:
  """A list of numbers, or ``{start, stop, num}``: ``num`` points from start to stop."""
  if isinstance(value, dict):
    _check_keys(key, value, ("start", "stop", "num"))
    for name in ("start", "stop", "num"):
      if name not in value:
        raise ValueError(f"{key} needs {name!r}: a range is {{start, stop, num}}")
    start = _number(f"{key}.start", value["start"], low, high, low_open)
    stop = _number(f"{key}.stop", value["stop"], low, high, low_open)
    num = _integer(f"{key}.num", value["num"], 1)
    if num > MAX_LEVEL_POINTS:
      _fail(f"{key}.num", num, f"it must be at most {MAX_LEVEL_POINTS} points per range")
    return [float(x) for x in np.linspace(start, stop, num)]
  if not isinstance(value, list) or not value:
    _fail(key, value, "it must be a non-empty list of numbers or {start, stop, num}")
  levels = [_number(f"{key}[{i}]", v, low, high, low_open) for i, v in enumerate(value)]
  if len(set(levels)) != len(levels):
    _fail(key, value, "the levels must be distinct")
  return levels


def _per_joint(key: str, value, check) -> list[float]:
  """A scalar (broadcast to every joint) or a list of one value per joint."""
  if isinstance(value, list):
    if len(value) != NUM_JOINTS:
      _fail(key, value, f"it must be a number or a list of {NUM_JOINTS} numbers")
    return [check(f"{key}[{i}]", v) for i, v in enumerate(value)]
  return [check(key, value)] * NUM_JOINTS


def _nonnegative(key: str, value) -> float:
  return _number(key, value, 0.0)


def _in_unit(key: str, value) -> float:
  return _number(key, value, 0.0, 1.0)


# ---------------------------------------------------------------- tables


def _simulation(table: dict) -> dict:
  _check_keys("simulation", table, SIMULATION_DEFAULTS)
  s = {**SIMULATION_DEFAULTS, **table}
  out = {
      "horizon": _positive("simulation.horizon", s["horizon"]),
      "dt": _positive("simulation.dt", s["dt"]),
      "transient": _number("simulation.transient", s["transient"], 0.0),
      "dtype": _choice("simulation.dtype", s["dtype"], DTYPES),
      "switching": _choice("simulation.switching", s["switching"],
                           tuple(controllers.SWITCHING)),
      "integrator": _choice("simulation.integrator", s["integrator"], tuple(INTEGRATORS)),
      "plant_substeps": _integer("simulation.plant_substeps", s["plant_substeps"], 1),
      "plant": _choice("simulation.plant", s["plant"], BACKENDS),
      "position_limit": _positive("simulation.position_limit", s["position_limit"]),
      "velocity_limit": _positive("simulation.velocity_limit", s["velocity_limit"]),
  }
  if out["dt"] > out["horizon"]:
    _fail("simulation.dt", out["dt"], f"it must not exceed simulation.horizon={out['horizon']}")
  if out["dt"] < validation.MIN_DT:
    _fail("simulation.dt", out["dt"], f"it must be >= {validation.MIN_DT} s")
  steps = out["horizon"] / out["dt"]
  if not math.isfinite(steps) or steps > validation.MAX_NUM_STEPS:
    _fail("simulation.horizon", out["horizon"],
          f"with simulation.dt={out['dt']} it gives {steps:.3g} samples per rollout; at most "
          f"{validation.MAX_NUM_STEPS} are allowed")
  if out["transient"] >= out["horizon"]:
    _fail("simulation.transient", out["transient"],
          f"it must be below simulation.horizon={out['horizon']} (the max|e| window "
          "starts at the transient)")
  return out


def paper_gains(kind: str) -> dict[str, list[float]]:
  """The paper's gains (Sec. 4) as lists: alpha = 15, a = 0.2, k = 30 (SMC), delta = 300 (ASMC)."""
  c = controllers
  if kind == "smc":
    values = {"alpha": c.PAPER_ALPHA, "boundary": c.PAPER_BOUNDARY, "psi0": c.PAPER_K,
              "delta": 0.0}
  else:
    values = {"alpha": c.PAPER_ALPHA, "boundary": c.PAPER_BOUNDARY, "psi0": 0.0,
              "delta": c.PAPER_DELTA}
  return {k: [v] * NUM_JOINTS for k, v in values.items()}


def _gains_file(path: str) -> dict[str, dict[str, list[float]]]:
  """The gains of a gains file (``asmc_jax.gains_io``) as lists, by controller."""
  # pylint: disable=import-outside-toplevel
  import jax
  from asmc_jax.gains_io import load_gains
  with jax.enable_x64(True):  # the file's numbers exactly, whatever the session's dtype
    by_controller = load_gains(path, dtype=np.float64)
  return {label: {f: [float(x) for x in np.broadcast_to(np.asarray(getattr(g, f)), (NUM_JOINTS,))]
                  for f in g._fields}
          for label, g in by_controller.items()}


def _controller(label: str, table: dict, from_file: dict) -> dict:
  key = f"controllers.{label}"
  table = _check_table(key, table)
  kind = table.get("kind", label)
  if kind not in CONTROLLER_KINDS:
    if "kind" in table:
      _fail(f"{key}.kind", kind, f"choose one of {CONTROLLER_KINDS}")
    raise ValueError(f"controller {label!r} needs {key}.kind, one of {CONTROLLER_KINDS} "
                     "(only the labels 'smc' and 'asmc' imply their kind)")
  _check_keys(key, table, GAIN_KEYS[kind])
  gains = paper_gains(kind)
  gains.update(from_file.get(label, {}))
  if kind == "smc" and "k" in table and "psi0" in table:
    raise ValueError(f"{key}: give k or psi0 (the same gain of eq. (25)), not both")
  checks = {"alpha": _positive, "boundary": _positive, "psi0": _nonnegative,
            "k": _nonnegative, "delta": _nonnegative}
  for name, value in table.items():
    if name != "kind":
      gains["psi0" if name == "k" else name] = _per_joint(f"{key}.{name}", value, checks[name])
  if kind == "smc" and any(gains["delta"]):
    _fail(f"{key}.delta", gains["delta"], "SMC has delta = 0 (use kind = 'asmc' to adapt)")
  return {"kind": kind, **gains}


def _controllers(table: dict, base_dir: Optional[str], gains_override: Optional[str]) -> dict:
  names = table.get("names", list(CONTROLLER_KINDS))
  if (not isinstance(names, list) or not names
      or not all(isinstance(n, str) and n for n in names)):
    _fail("controllers.names", names, "it must be a non-empty list of labels")
  if len(set(names)) != len(names) or {"names", "gains_file"} & set(names):
    _fail("controllers.names", names, "labels must be distinct and not 'names' or 'gains_file'")
  for name in table:
    if name not in ("names", "gains_file") and name not in names:
      raise ValueError(f"unknown key 'controllers.{name}'; allowed: 'names', 'gains_file' "
                       f"and a table per label in controllers.names {tuple(names)}")
  gains_file = gains_override
  if gains_file is None and table.get("gains_file") is not None:
    gains_file = _string("controllers.gains_file", table["gains_file"])
    if base_dir is not None and not os.path.isabs(gains_file):
      gains_file = os.path.join(base_dir, gains_file)
  from_file = {}
  if gains_file is not None:
    if not os.path.isfile(gains_file):
      raise FileNotFoundError(f"gains file {gains_file!r} does not exist")
    from_file = _gains_file(gains_file)
  out = {"names": list(names)}
  for label in names:
    out[label] = _controller(label, table.get(label, {}), from_file)
  return out


def _phi(table: dict, size: Optional[int]) -> dict:
  mode = _choice("phi.mode", table.get("mode"), PHI_MODES)
  _check_keys("phi", table, ("mode",) + PHI_KEYS[mode], f" with phi.mode = {mode!r}")
  table = dict(table)
  if size is not None:
    table = _apply_size(mode, table, size)
  if mode == "random":
    if "samples" not in table:
      raise ValueError("phi.samples is required for phi.mode = 'random'")
    low = _in_unit("phi.low", table.get("low", 0.0))
    high = _in_unit("phi.high", table.get("high", 1.0))
    if low > high:
      _fail("phi.low", low, f"it must not exceed phi.high={high}")
    return {"mode": mode, "samples": _integer("phi.samples", table["samples"], 1),
            "low": low, "high": high, "seed": _integer("phi.seed", table.get("seed", 0), 0)}
  if mode == "pairs":
    if "levels" not in table:
      raise ValueError("phi.levels is required for phi.mode = 'pairs'")
    joints = table.get("joints", list(range(1, NUM_JOINTS + 1)))
    if (not isinstance(joints, list) or len(joints) < 2 or len(set(joints)) != len(joints)
        or not all(isinstance(j, int) and not isinstance(j, bool) and 1 <= j <= NUM_JOINTS
                   for j in joints)):
      _fail("phi.joints", joints, f"it must list at least 2 distinct joints in 1..{NUM_JOINTS}")
    return {"mode": mode, "levels": _levels("phi.levels", table["levels"], 0.0, 1.0),
            "joints": sorted(joints)}
  if mode == "uniform":
    if "levels" not in table:
      raise ValueError("phi.levels is required for phi.mode = 'uniform'")
    return {"mode": mode, "levels": _levels("phi.levels", table["levels"], 0.0, 1.0)}
  if mode == "grid":
    values = table.get("values")
    if not isinstance(values, list) or len(values) != NUM_JOINTS:
      _fail("phi.values", values, f"grid needs a list of {NUM_JOINTS} level lists, one per joint")
    return {"mode": mode, "values": [_levels(f"phi.values[{i}]", v, 0.0, 1.0)
                                     for i, v in enumerate(values)]}
  labels = table.get("labels")
  if (not isinstance(labels, list) or not labels
      or not all(isinstance(x, str) for x in labels) or len(set(labels)) != len(labels)):
    _fail("phi.labels", labels, "it must be a non-empty list of distinct case names")
  if "values" in table:
    values = table["values"]
    if not isinstance(values, list) or len(values) != len(labels):
      _fail("phi.values", values, f"it must hold one {NUM_JOINTS}-vector per label")
    vectors = []
    for i, v in enumerate(values):
      if not isinstance(v, list) or len(v) != NUM_JOINTS:
        _fail(f"phi.values[{i}]", v, f"it must be a list of {NUM_JOINTS} numbers")
      vectors.append([_in_unit(f"phi.values[{i}][{j}]", x) for j, x in enumerate(v)])
  else:
    for label in labels:
      _choice("phi.labels", label, tuple(PAPER_CASES))
    vectors = [list(PAPER_CASES[label]) for label in labels]
  return {"mode": mode, "labels": list(labels), "values": vectors}


def _apply_size(mode: str, table: dict, size: int) -> dict:
  """``--size``: the number of random samples, or of points of each level range."""
  _integer("size", size, 1)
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


def _onset(table: dict, horizon: float) -> dict:
  _check_keys("onset", table, ("values",))
  values = _levels("onset.values", table.get("values", [0.0]), 0.0)
  for i, v in enumerate(values):
    if v >= horizon:
      _fail(f"onset.values[{i}]", v, f"it must be below simulation.horizon={horizon}")
  return {"values": values}


def _fields(key: str, value) -> list[str]:
  if (not isinstance(value, list) or not value or len(set(value)) != len(value)
      or not all(v in ERROR_FIELDS for v in value)):
    _fail(key, value, f"it must be a list of distinct fields from {ERROR_FIELDS}")
  return list(value)


def _parameter_error(table: dict, phi: dict) -> dict:
  mode = _choice("parameter_error.mode", table.get("mode", "none"), ERROR_MODES)
  _check_keys("parameter_error", table, ("mode",) + ERROR_KEYS[mode],
              f" with parameter_error.mode = {mode!r}")
  if mode == "none":
    return {"mode": mode}
  if "levels" not in table:
    raise ValueError(f"parameter_error.levels is required for parameter_error.mode = {mode!r}")
  fields = _fields("parameter_error.fields", table.get("fields", list(DEFAULT_ERROR_FIELDS)))
  if mode == "scale":
    # A factor 1 + level must keep masses positive.
    return {"mode": mode, "fields": fields,
            "levels": _levels("parameter_error.levels", table["levels"], -1.0,
                              MAX_SCALE_LEVEL, low_open=True)}
  levels = _levels("parameter_error.levels", table["levels"], 0.0, 1.0)
  if any(level >= 1.0 for level in levels):
    _fail("parameter_error.levels", levels, "random errors must be below 1 (100%)")
  draws = table.get("draws", "sample" if phi["mode"] == "random" else 1)
  if draws == "sample":
    if phi["mode"] != "random":
      _fail("parameter_error.draws", draws,
            "'sample' pairs one plant with each phi sample and needs phi.mode = 'random'")
  else:
    draws = _integer("parameter_error.draws", draws, 1)
  return {"mode": mode, "fields": fields, "levels": levels, "draws": draws,
          "seed": _integer("parameter_error.seed", table.get("seed", 0), 0)}


def _output(table: dict) -> dict:
  _check_keys("output", table, OUTPUT_DEFAULTS)
  t = {**OUTPUT_DEFAULTS, **table}
  if not isinstance(t["series"], bool):
    _fail("output.series", t["series"], "it must be true or false")
  return {"series": t["series"],
          "series_every": _integer("output.series_every", t["series_every"], 1)}


def _run(table: dict) -> dict:
  _check_keys("run", table, RUN_DEFAULTS)
  t = {**RUN_DEFAULTS, **table}
  if not isinstance(t["allow_large"], bool):
    _fail("run.allow_large", t["allow_large"], "it must be true or false")
  return {"batch_size": _integer("run.batch_size", t["batch_size"], 1),
          "engine": _choice("run.engine", t["engine"], ENGINES),
          "allow_large": t["allow_large"]}


def _check_engine(run: dict, simulation: dict, output: dict) -> None:
  if run["engine"] != "fused":
    return
  if simulation["plant"] != "jax":
    _fail("run.engine", "fused", f"it needs simulation.plant='jax', got {simulation['plant']!r}")
  if output["series"]:
    _fail("run.engine", "fused", "it computes metrics only; set output.series = false")


def _summary(table: dict) -> dict:
  _check_keys("summary", table, SUMMARY_DEFAULTS)
  t = {**SUMMARY_DEFAULTS, **table}
  return {"tolerance": _positive("summary.tolerance", t["tolerance"])}


def _phi_count(phi: dict) -> int:
  mode = phi["mode"]
  if mode == "random":
    return phi["samples"]
  if mode == "pairs":
    return math.comb(len(phi["joints"]), 2) * len(phi["levels"]) ** 2
  if mode == "uniform":
    return len(phi["levels"])
  if mode == "grid":
    return math.prod(len(v) for v in phi["values"])
  return len(phi["labels"])


def memory_limit() -> int:
  """Half the host's physical memory [bytes] (the size limit of a sweep's arrays)."""
  try:
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2
  except (ValueError, OSError, AttributeError):
    return 8 * 2**30


def estimate(spec: dict) -> dict:
  """Sizes of a normalised spec's sweep, from the spec alone (nothing allocated).

  Returns:
    ``rollouts``, ``chunks``, ``steps`` (rollouts x samples), ``input_bytes``
    (the phi and plant tables), ``chunk_bytes`` (one chunk's results),
    ``result_bytes`` (the whole result, uncompressed).
  """
  itemsize = 4 if spec["simulation"]["dtype"] == "float32" else 8
  phi = _phi_count(spec["phi"])
  error = spec["parameter_error"]
  plants = 1
  if error["mode"] != "none":
    plants = len(error["levels"])
    if error["mode"] == "random":
      plants *= phi if error["draws"] == "sample" else error["draws"]
  draws = error["draws"] if error["mode"] == "random" and error["draws"] != "sample" else 1
  levels = len(error["levels"]) if error["mode"] != "none" else 1
  rollouts = (len(spec["controllers"]["names"]) * len(spec["onset"]["values"]) * levels
              * draws * phi)
  sim = spec["simulation"]
  num_steps = int(round(sim["horizon"] / sim["dt"]))
  per_rollout = METRIC_VALUES
  if spec["output"]["series"]:
    per_rollout += SERIES_VALUES * (num_steps // spec["output"]["series_every"])
  batch = min(spec["run"]["batch_size"], rollouts)
  return {"rollouts": rollouts,
          "chunks": -(-rollouts // spec["run"]["batch_size"]),
          "steps": rollouts * num_steps,
          "input_bytes": (phi * NUM_JOINTS + plants * PLANT_VALUES) * itemsize,
          "chunk_bytes": batch * per_rollout * itemsize,
          "result_bytes": rollouts * per_rollout * itemsize}


def _gib(num_bytes: int) -> str:
  return f"{num_bytes / 2**30:.3g} GiB"


def check_size(spec: dict, in_memory: bool = False) -> dict:
  """``estimate(spec)``, refusing a sweep beyond the limits unless ``run.allow_large``.

  Args:
    spec: a normalised spec.
    in_memory: the results are kept in memory (``run_sweep(out=None)``).

  Raises:
    ValueError: naming the size, the limit and the override.
  """
  sizes = estimate(spec)
  if spec["run"]["allow_large"]:
    return sizes
  override = "set run.allow_large = true (asmc sweep --allow-large) to run it anyway"
  if sizes["rollouts"] > MAX_ROLLOUTS:
    raise ValueError(f"the sweep has {sizes['rollouts']:.3g} rollouts; at most "
                     f"{MAX_ROLLOUTS:.0e} are allowed; shrink phi, onset, parameter_error "
                     f"or controllers, or {override}")
  if sizes["chunks"] > MAX_CHUNKS:
    raise ValueError(f"run.batch_size={spec['run']['batch_size']} gives {sizes['chunks']} "
                     f"chunks; at most {MAX_CHUNKS} are allowed; raise run.batch_size, or "
                     f"{override}")
  memory = sizes["input_bytes"] + sizes["chunk_bytes"]
  if in_memory:
    memory += sizes["result_bytes"]
  if memory > memory_limit():
    raise ValueError(f"the sweep needs about {_gib(memory)} of host memory (inputs "
                     f"{_gib(sizes['input_bytes'])}, one chunk {_gib(sizes['chunk_bytes'])}"
                     f"{', results ' + _gib(sizes['result_bytes']) if in_memory else ''}); "
                     f"the limit is {_gib(memory_limit())} (half this host's memory); "
                     f"shrink the sweep or run.batch_size, or {override}")
  return sizes


def _merge(base: dict, override: dict) -> dict:
  """``override`` merged into ``base`` table by table; a table with another mode replaces."""
  out = copy.deepcopy(base)
  for key, value in override.items():
    old = out.get(key)
    if (isinstance(value, dict) and isinstance(old, dict)
        and value.get("mode", old.get("mode")) == old.get("mode")):
      out[key] = _merge(old, value)
    else:
      out[key] = copy.deepcopy(value)
  return out


def normalise(raw: dict, *, name: Optional[str] = None, base_dir: Optional[str] = None,
              quick: bool = False, size: Optional[int] = None,
              gains_file: Optional[str] = None, batch_size: Optional[int] = None,
              engine: Optional[str] = None, allow_large: Optional[bool] = None) -> dict:
  """The validated spec with every default filled in.

  Args:
    raw: the parsed TOML.
    name: default for ``name`` (the file stem).
    base_dir: folder that a relative ``controllers.gains_file`` is relative to.
    quick: merge the ``[quick]`` table over the spec.
    size: number of random phi samples, or of points per phi level range.
    gains_file: a gains JSON file that replaces ``controllers.gains_file``.
    batch_size: replaces ``run.batch_size``.
    engine: replaces ``run.engine``.
    allow_large: replaces ``run.allow_large`` (run beyond the size limits).

  Returns:
    a dict of plain Python values (see the module docstring).

  Raises:
    ValueError: a key or value is not allowed, or the sweep is beyond the size
      limits (``check_size``); the message names it.
  """
  raw = _check_table("spec", raw)
  _check_keys("", raw, TOP_KEYS)
  if "format" in raw and raw["format"] != FORMAT:
    _fail("format", raw["format"], f"this version reads {FORMAT!r}")
  if quick:
    if "quick" not in raw:
      raise ValueError("the spec has no [quick] table, so --quick does not apply; "
                       "use --size, or add a [quick] table")
    quick_table = _check_table("quick", raw["quick"])
    _check_keys("quick", quick_table, [k for k in TOP_KEYS if k not in ("quick", "format")])
    raw = _merge(raw, quick_table)
  for key in ("simulation", "controllers", "phi", "onset", "parameter_error", "output",
              "run", "summary"):
    _check_table(key, raw.get(key, {}))
  if "phi" not in raw:
    raise ValueError("the spec needs a [phi] table with a mode, one of " + str(PHI_MODES))
  spec_name = raw.get("name", name)
  if not isinstance(spec_name, str) or not spec_name:
    _fail("name", spec_name, "it must be a non-empty string")
  simulation = _simulation(raw.get("simulation", {}))
  phi = _phi(raw["phi"], size)
  run = _run(raw.get("run", {}))
  if batch_size is not None:
    run["batch_size"] = _integer("batch_size", batch_size, 1)
  if engine is not None:
    run["engine"] = _choice("engine", engine, ENGINES)
  if allow_large is not None:
    if not isinstance(allow_large, bool):
      _fail("allow_large", allow_large, "it must be True or False")
    run["allow_large"] = allow_large
  output = _output(raw.get("output", {}))
  _check_engine(run, simulation, output)
  spec = {
      "format": FORMAT,
      "name": spec_name,
      "description": _string("description", raw.get("description", "")),
      "simulation": simulation,
      "controllers": _controllers(raw.get("controllers", {}), base_dir, gains_file),
      "phi": phi,
      "onset": _onset(raw.get("onset", {}), simulation["horizon"]),
      "parameter_error": _parameter_error(raw.get("parameter_error", {}), phi),
      "output": output,
      "run": run,
      "summary": _summary(raw.get("summary", {})),
  }
  check_size(spec)
  return spec


# ---------------------------------------------------------------- TOML out


def _toml_value(value) -> str:
  if isinstance(value, bool):
    return "true" if value else "false"
  if isinstance(value, (int, float)):
    return repr(float(value)) if isinstance(value, float) else str(value)
  if isinstance(value, str):
    return json.dumps(value)
  if isinstance(value, list):
    return "[" + ", ".join(_toml_value(v) for v in value) + "]"
  raise TypeError(f"cannot write {value!r} as TOML")


def to_toml(spec: dict) -> str:
  """TOML text of a normalised spec (nested dicts become tables)."""
  lines = []

  def emit(table: dict, prefix: str):
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in table.items() if isinstance(v, dict)}
    if prefix and (scalars or not tables):
      lines.append(f"\n[{prefix}]")
    for key, value in scalars.items():
      lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
    for key, value in tables.items():
      emit(value, f"{prefix}.{_toml_key(key)}" if prefix else _toml_key(key))

  emit(spec, "")
  return "\n".join(lines).lstrip("\n") + "\n"


def _toml_key(key: str) -> str:
  bare = key.replace("_", "").replace("-", "").isalnum() and key.isascii()
  return key if bare else json.dumps(key)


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
  def hash(self) -> str:
    """sha256 of the normalised spec without ``run`` and ``description`` (no effect on results)."""
    content = {k: v for k, v in self.spec.items() if k not in IDENTITY_EXCLUDED}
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


def parse(source, **overrides) -> SweepSpec:
  """A ``SweepSpec`` from a TOML file path, a dict, or a ``SweepSpec``.

  Args:
    source: path of a TOML spec (``str`` or ``os.PathLike``), a dict shaped
      like the parsed TOML, or a ``SweepSpec`` (re-normalised with the
      overrides).
    **overrides: ``quick``, ``size``, ``gains_file``, ``batch_size``,
      ``engine``, ``allow_large`` as in ``normalise``.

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
    text = path.read_text()
    try:
      raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
      raise ValueError(f"{path}: not valid TOML: {err}") from None
    return SweepSpec(normalise(raw, name=path.stem, base_dir=str(path.parent.resolve()),
                               **overrides), text)
  raise ValueError(f"sweep spec {source!r} is not allowed; give a TOML path, a dict or a SweepSpec")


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

"""The ``[world]`` table that sweep and tuning specs share: the loop's non-idealities.

```toml
[world]                         # optional: the loop's non-idealities (asmc_jax.World);
torque_limit = 150.0            #   a number or n numbers each; [inf] N m
rate_limit = inf                #   [inf] N m/s
drive_lag = 0.0                 #   [0] s, the drive's time constant
encoder_counts = 0              #   [0: exact angles] counts per revolution
noise_std = 1e-5                #   [0] rad, Gaussian noise on each reading
velocity = "difference"         #   ["exact"], "difference", "filtered"
velocity_cutoff = inf           #   [inf] Hz, the "filtered" differentiator's cutoff
measurement_delay = 1           #   [0] control periods
command_delay = 0               #   [0] control periods
seed = 0                        #   [0] the noise's key (with the rollout and the step)
```

``normalise`` fills in every key (per-joint values as n numbers), so that the table
is part of a spec's identity; a spec without the table is the ideal loop and keeps
the form it had before worlds existed. ``to_world`` makes the ``World``.

A tuning spec may also randomise the world per scenario (``ranges``):

```toml
[world.ranges]                  # optional: each scenario draws U[low, high], one value
noise_std = [0.0, 2e-5]         #   for every joint, replacing the table's value
torque_limit = [120.0, 200.0]   #   (the numeric keys of ``CHECKS``)
```
"""

import math
from typing import Optional

import numpy as np

from asmc_jax.model.world import PER_JOINT, VELOCITY_ESTIMATES, World
from asmc_jax.spec import robot as spec_robot
from asmc_jax.spec import schema

DEFAULTS = {"torque_limit": math.inf, "rate_limit": math.inf, "drive_lag": 0.0,
            "encoder_counts": 0, "noise_std": 0.0, "velocity": "exact",
            "velocity_cutoff": math.inf, "measurement_delay": 0, "command_delay": 0,
            "seed": 0}


def _limit(key: str, value) -> float:
  """A number > 0; inf (no limit) allowed."""
  if not schema.is_number(value) or math.isnan(value) or value <= 0:
    schema.fail(key, value, "it must be a number > 0 (inf: no limit)")
  return float(value)


def _nonnegative(key: str, value) -> float:
  return schema.number(key, value, 0.0)


def _whole(key: str, value) -> float:
  if (not schema.is_number(value) or not math.isfinite(value) or value < 0
      or value != round(value)):
    schema.fail(key, value, "it must be a whole number >= 0")
  return float(value)


CHECKS = {"torque_limit": _limit, "rate_limit": _limit, "drive_lag": _nonnegative,
          "encoder_counts": _whole, "noise_std": _nonnegative, "velocity_cutoff": _limit}
# The keys that set the loop's structure (static fields of ``World``: a program each).
STATIC = ("velocity", "measurement_delay", "command_delay")


def static_value(key: str, name: str, value, num_steps: int):
  """A value of the static key ``name``: a velocity estimate, or a delay (whole control
  periods) shorter than the horizon's ``num_steps``."""
  if name == "velocity":
    return schema.choice(key, value, VELOCITY_ESTIMATES)
  periods = schema.integer(key, value, 0)
  if periods >= num_steps:
    schema.fail(key, periods, f"a delay must be shorter than the horizon's {num_steps} "
                "control periods")
  return periods


def normalise(key: str, table, robot: spec_robot.RobotRef, num_steps: int) -> dict:
  """The table ``key`` with every default filled in, checked; delays shorter than the
  horizon's ``num_steps`` control periods."""
  table = schema.table(key, table)
  schema.check_keys(key, table, DEFAULTS)
  t = {**DEFAULTS, **table}
  out = {name: spec_robot.per_joint(f"{key}.{name}", t[name], robot, check)
         for name, check in CHECKS.items()}
  for name in STATIC:
    out[name] = static_value(f"{key}.{name}", name, t[name], num_steps)
  out["seed"] = schema.integer(f"{key}.seed", t["seed"], 0)
  return out


def ranges(key: str, table) -> dict:
  """``[world.ranges]``: numeric key -> [low, high], low <= high, each a value the key
  allows (a ``ranges`` key that sets the loop's structure is refused)."""
  table = schema.table(key, table)
  for name, value in table.items():
    if name in DEFAULTS and name not in CHECKS:
      schema.fail(f"{key}.{name}", value, f"only a numeric key ({', '.join(CHECKS)}) is "
                  f"drawn per scenario; {name} sets the loop's structure (its program)")
  schema.check_keys(key, table, CHECKS)
  out = {}
  for name, value in table.items():
    if not isinstance(value, list) or len(value) != 2:
      schema.fail(f"{key}.{name}", value, "it must be [low, high]")
    low, high = (CHECKS[name](f"{key}.{name}[{i}]", v) for i, v in enumerate(value))
    if not (math.isfinite(low) and math.isfinite(high)) or low > high:
      schema.fail(f"{key}.{name}", value, "it must be [low, high], finite, low <= high")
    out[name] = [low, high]
  return out


def to_world(table: Optional[dict], dtype) -> Optional[World]:
  """The ``World`` of a normalised table ((n,) leaves of ``dtype``); None for None."""
  if table is None:
    return None
  numbers = {name: np.asarray(table[name], dtype) for name in PER_JOINT}
  return World(**numbers, seed=np.uint32(table["seed"]), velocity=table["velocity"],
               measurement_delay=table["measurement_delay"],
               command_delay=table["command_delay"])

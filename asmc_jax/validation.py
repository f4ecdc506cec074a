"""Checks at the API boundary: a bad value raises ``ValueError`` naming it.

These run on concrete values before anything is traced; under a JAX trace
(where values are unknown) only shapes are checked.
"""

import numbers

import jax
import numpy as np


def _is_traced(x) -> bool:
  return isinstance(x, jax.core.Tracer)


def _concrete_leaves(tree):
  return [np.asarray(x) for x in jax.tree.leaves(tree) if not _is_traced(x)]


def check_positive_scalar(name: str, value) -> None:
  if (not isinstance(value, numbers.Real) or isinstance(value, bool)
      or not np.isfinite(value) or value <= 0):
    raise ValueError(f"{name}={value!r} is not allowed; it must be a finite number > 0")


def check_finite_scalar(name: str, value) -> None:
  if not isinstance(value, numbers.Real) or not np.isfinite(value):
    raise ValueError(f"{name}={value!r} is not allowed; it must be a finite number")


def check_int(name: str, value, minimum: int) -> None:
  if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
    raise ValueError(f"{name}={value!r} is not allowed; it must be an integer >= {minimum}")


def check_choice(name: str, value, allowed) -> None:
  if value not in allowed:
    raise ValueError(f"{name}={value!r} is not allowed; choose one of {tuple(allowed)}")


def _first_bad(values: np.ndarray, bad: np.ndarray):
  index = tuple(int(i) for i in np.argwhere(bad)[0])
  return index, values[index]


def check_finite(name: str, tree) -> None:
  """Every leaf of ``tree`` is finite."""
  leaves, _ = jax.tree.flatten_with_path(tree)
  for path, leaf in leaves:
    if _is_traced(leaf):
      continue
    values = np.asarray(leaf)
    bad = ~np.isfinite(values)
    if bad.any():
      label = name + jax.tree_util.keystr(path)
      index, value = _first_bad(values, bad)
      raise ValueError(f"{label}{list(index)}={value} is not finite; "
                       "parameters must be finite numbers")


def check_last_axis(name: str, value, n: int) -> None:
  shape = np.shape(value)
  if len(shape) == 0 or shape[-1] != n:
    raise ValueError(f"{name} has shape {shape}; expected (..., {n})")


def check_in_range(name: str, value, low: float, high: float) -> None:
  if _is_traced(value):
    return
  values = np.asarray(value)
  bad = ~((values >= low) & (values <= high))
  if bad.any():
    index, v = _first_bad(values, bad)
    raise ValueError(f"{name}{list(index)}={v} is outside the allowed range [{low}, {high}]")


def check_positive(name: str, value) -> None:
  if _is_traced(value):
    return
  values = np.asarray(value)
  bad = ~(values > 0)
  if bad.any():
    index, v = _first_bad(values, bad)
    raise ValueError(f"{name}{list(index)}={v} is not allowed; it must be > 0")


def check_nonnegative(name: str, value) -> None:
  if _is_traced(value):
    return
  values = np.asarray(value)
  bad = ~(values >= 0)
  if bad.any():
    index, v = _first_bad(values, bad)
    raise ValueError(f"{name}{list(index)}={v} is not allowed; it must be >= 0")


def check_robot(name: str, robot) -> None:
  """Finite parameters, positive masses and per-joint shapes."""
  n = np.shape(robot.dh_d)[-1]
  for field in ("dh_d", "dh_a", "dh_alpha", "theta_offset", "mass"):
    check_last_axis(f"{name}.{field}", getattr(robot, field), n)
  if np.shape(robot.com)[-2:] != (n, 3):
    raise ValueError(f"{name}.com has shape {np.shape(robot.com)}; expected (..., {n}, 3)")
  if np.shape(robot.inertia)[-3:] != (n, 3, 3):
    raise ValueError(
        f"{name}.inertia has shape {np.shape(robot.inertia)}; expected (..., {n}, 3, 3)")
  check_finite(name, robot)
  check_positive(f"{name}.mass", robot.mass)


def check_gains(gains, n: int) -> None:
  """alpha, a > 0; psi0, delta >= 0; finite; last axis n."""
  for field in gains._fields:
    check_last_axis(f"gains.{field}", getattr(gains, field), n)
  check_finite("gains", gains)
  check_positive("gains.alpha", gains.alpha)
  check_positive("gains.boundary", gains.boundary)
  check_nonnegative("gains.psi0", gains.psi0)
  check_nonnegative("gains.delta", gains.delta)


def check_fault(fault, n: int) -> None:
  """phi in [0, 1] with last axis n; finite onset."""
  check_last_axis("fault.phi", fault.phi, n)
  check_in_range("fault.phi", fault.phi, 0.0, 1.0)
  check_finite("fault.onset", fault.onset)


def check_state(name: str, value, n: int) -> None:
  check_last_axis(name, value, n)
  check_finite(name, value)


def check_rollout_inputs(plant, model, gains, fault, q0, qd0) -> None:
  """The checks of ``simulate`` (and ``simulate_fused``) at the API boundary."""
  n = np.shape(model.dh_d)[-1]
  check_robot("model", model)
  check_robot("plant", plant)
  check_gains(gains, n)
  check_fault(fault, n)
  check_state("q0", q0, n)
  check_state("qd0", qd0, n)

"""Scalar checks with the one message shape of the project, without JAX.

``name=value is not allowed; <what is>``: the library's input checks
(``asmc_jax.validation``) and the spec files' (``asmc_jax.spec.schema``) both raise
through these, so a bad ``dt`` reads the same from Python, a spec file and the CLI.
"""

import math
import numbers


def fail(name: str, value, allowed: str):
  """Raises the one error of every check: ``name=value is not allowed; allowed``."""
  raise ValueError(f"{name}={value!r} is not allowed; {allowed}")


def is_number(value) -> bool:
  """A real number, not a bool."""
  return isinstance(value, numbers.Real) and not isinstance(value, bool)


def is_finite(value) -> bool:
  """A finite real number (an integer too large for a float is not)."""
  try:
    return isinstance(value, numbers.Real) and math.isfinite(value)
  except OverflowError:
    return False


def check_positive_scalar(name: str, value) -> None:
  if not is_number(value) or not is_finite(value) or value <= 0:
    fail(name, value, "it must be a finite number > 0")


def check_finite_scalar(name: str, value) -> None:
  if not is_finite(value):
    fail(name, value, "it must be a finite number")


def check_int(name: str, value, minimum: int) -> None:
  if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
    fail(name, value, f"it must be an integer >= {minimum}")


def check_choice(name: str, value, allowed) -> None:
  try:
    known = not isinstance(value, (list, dict)) and value in allowed
  except TypeError:  # an unhashable value against a set or dict of choices
    known = False
  if not known:
    fail(name, value, f"choose one of {tuple(allowed)}")

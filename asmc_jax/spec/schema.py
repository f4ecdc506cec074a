"""Checks for spec files (sweeps, tuning, gains): one message shape, one set of rules.

Every check raises ``ValueError("<key>=<value> is not allowed; <what is>")``,
names the key with its section (``simulation.dt``, ``loss.cvar_fraction``),
and returns the value in its canonical Python type. ``load_toml`` and
``merge`` are the spec files' reader and their ``[quick]`` overlay.

Sweep specs normalise to plain dicts (their canonical form is the store's
identity, hashed and written back as TOML); tuning specs are frozen
dataclasses (static arguments of ``jit``), checked field by field by
``check_field_types``. Both go through the checks below.
"""

import copy
import dataclasses
import json
import math
import numbers
import os
import tomllib
from typing import Any, Callable, Mapping

from asmc_jax import checks
from asmc_jax.model import paper


fail = checks.fail
is_number = checks.is_number


def table(key: str, value) -> dict:
  """``value`` is a TOML table (a mapping)."""
  if not isinstance(value, Mapping):
    fail(key, value, "it must be a table")
  return dict(value)


def check_keys(key: str, table_: Mapping, allowed, context: str = "") -> None:
  """Every key of ``table_`` is in ``allowed``; ``key`` is the table's own ('' at the top)."""
  for name in table_:
    if name not in allowed:
      where = f"in [{key}]" if key else "at the top level"
      raise ValueError(f"unknown key '{key + '.' if key else ''}{name}'{context}; "
                       f"allowed {where}: {tuple(allowed)}")


def number(key: str, value, low=-math.inf, high=math.inf, low_open=False) -> float:
  """A finite number in [low, high] ((low, high] if ``low_open``)."""
  if not is_number(value) or not checks.is_finite(value):
    fail(key, value, "it must be a finite number")
  if value < low or value > high or (low_open and value == low):
    bracket = "(" if low_open else "["
    fail(key, value, f"it must lie in {bracket}{low}, {high}]")
  return float(value)


def positive(key: str, value) -> float:
  """A finite number > 0 (``checks.check_positive_scalar``)."""
  checks.check_positive_scalar(key, value)
  return float(value)


def integer(key: str, value, minimum: int) -> int:
  """An integer >= ``minimum``, not a bool (``checks.check_int``)."""
  checks.check_int(key, value, minimum)
  return int(value)


def choice(key: str, value, allowed) -> Any:
  """One of ``allowed`` (``checks.check_choice``)."""
  checks.check_choice(key, value, allowed)
  return value


def string(key: str, value) -> str:
  if not isinstance(value, str):
    fail(key, value, "it must be a string")
  return value


def boolean(key: str, value) -> bool:
  """true or false (not 1, not "yes")."""
  if not isinstance(value, bool):
    fail(key, value, "it must be true or false")
  return value


def names(key: str, value, allowed=None) -> tuple[str, ...]:
  """A list of strings, each in ``allowed`` if given."""
  if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
    fail(key, value, "it must be a list of names")
  if allowed is not None:
    for i, v in enumerate(value):
      choice(f"{key}[{i}]", v, allowed)
  return tuple(value)


def per_joint(key: str, value, check: Callable = number,
              num_joints: int = paper.NUM_JOINTS, note: str = "") -> list:
  """A scalar (broadcast to every joint) or a list of one value per joint, each
  passed through ``check(key, value)``; ``note`` ends the message of a wrong length
  (e.g. which robot has ``num_joints`` joints)."""
  if isinstance(value, (list, tuple)):
    if len(value) != num_joints:
      fail(key, value, f"it must be a number or a list of {num_joints} numbers{note}")
    return [check(f"{key}[{i}]", v) for i, v in enumerate(value)]
  return [check(key, value)] * num_joints


def merge(base: Mapping, override: Mapping, replaces: Callable = lambda old, new: False) -> dict:
  """``override`` merged into ``base`` table by table (deep copies).

  ``replaces(old, new)`` says when a table of ``override`` replaces the
  table of ``base`` instead of merging into it (e.g. another ``mode``).
  """
  out = copy.deepcopy(dict(base))
  for key, value in override.items():
    old = out.get(key)
    if isinstance(value, Mapping) and isinstance(old, Mapping) and not replaces(old, value):
      out[key] = merge(old, value, replaces)
    else:
      out[key] = copy.deepcopy(value)
  return out


def parse_assignment(text: str) -> dict:
  """``"section.key=value"`` as the nested table TOML gives it (``{"section": {"key":
  value}}``); a value that is not a TOML value is taken as a string.

  Raises:
    ValueError: no ``=``, or a key that is not a TOML key.
  """
  key, sep, value = text.partition("=")
  if not sep or not key.strip():
    raise ValueError(f"--set {text!r} is not allowed; write SECTION.KEY=VALUE "
                     "(e.g. batch.train=32 or optimizer.name=cmaes)")
  for candidate in (value.strip(), json.dumps(value.strip())):
    try:
      return tomllib.loads(f"{key.strip()} = {candidate}")
    except tomllib.TOMLDecodeError:
      continue
  raise ValueError(f"--set {text!r} is not allowed: {key.strip()!r} is not a TOML key")


def load_toml(path) -> tuple[dict, str]:
  """The parsed document and the text of the TOML file ``path``.

  Raises:
    FileNotFoundError: no such file; ValueError: not valid TOML (the message
      names the file and the position).
  """
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"spec {path!r} does not exist")
  with open(path, "rb") as f:
    text = f.read().decode()
  try:
    return tomllib.loads(text), text
  except tomllib.TOMLDecodeError as err:
    raise ValueError(f"{path}: not valid TOML: {err}") from None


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
    return isinstance(value, numbers.Integral)
  if isinstance(default, float):
    return isinstance(value, numbers.Real)
  if isinstance(default, str):
    return isinstance(value, str)
  if isinstance(default, tuple):
    return isinstance(value, (tuple, list))
  return True


def check_field_types(section: str, obj) -> None:
  """Each field of the dataclass ``obj`` has the type of its default (fields
  without a scalar or tuple default are left to the caller)."""
  for field in dataclasses.fields(obj):
    default = field.default
    if default is dataclasses.MISSING or default is None or dataclasses.is_dataclass(default):
      continue
    value = getattr(obj, field.name)
    if not _has_type(value, default):
      label = f"{section}.{field.name}" if section else field.name
      fail(label, value, f"it must be {_type_name(default)}")

"""TOML text of a normalised sweep spec: what a store keeps to reproduce its sweep.

Writes the values a normalised spec holds (bools, ints, floats, strings, lists
of them, nested tables); floats keep their ``repr``, so reading the text back
(``tomllib``) gives the same spec.
"""

import json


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

"""Gains on disk: a small JSON file holding ``Gains`` per controller.

Format ``asmc-jax-gains/1``:

```json
{
  "format": "asmc-jax-gains/1",
  "asmc": {"alpha": [n floats], "boundary": [...], "psi0": [...], "delta": [...]},
  "smc": {"alpha": [...], "boundary": [...], "psi0": [...], "delta": [...]},
  "metadata": {...}
}
```

n is the robot's number of joints (6 for the paper's IRB 120), the same in
every list of the file. Either controller key may be left out; ``metadata`` is
free-form JSON (``asmc tune`` records its run there, ``metadata.robot`` the
robot's name and n). For SMC
``psi0`` is the switching gain k of eq. (25) and ``delta`` is 0; for ASMC
``psi0`` is psi_hat(0) of eq. (8) and ``delta`` the adaptation speeds of
eq. (11). ``alpha`` and ``boundary`` must be > 0, ``psi0`` and ``delta`` >= 0.
ASMC gains may also hold ``psi_max`` (``Gains.psi_max``: the bound of the
projected adaptive law, > 0 and >= psi0); a file without it is the paper's
unbounded law. Every number must be finite in the dtype it is loaded as.
"""

import collections
import json
import math
import os
import pathlib
import re
from typing import Any, Mapping, Optional

import jax.numpy as jnp
import numpy as np

from asmc_jax.control import controllers
from asmc_jax.model import paper
from asmc_jax.control.controllers import Gains

FORMAT = "asmc-jax-gains/1"
GAINS_DIR = pathlib.Path(__file__).resolve().parent.parent / "data" / "gains"
# Named gain sets shipped in the package (``load_gains("irb120-realistic")``).
SHIPPED = {"irb120-realistic": "irb120-realistic.json"}
CONTROLLERS = ("asmc", "smc")
NUM_JOINTS = paper.NUM_JOINTS  # the paper's robot; a file holds any n >= 1
_POSITIVE = ("alpha", "boundary")
_NONNEGATIVE = ("psi0", "delta")
REQUIRED = controllers.REQUIRED_GAINS
OPTIONAL = controllers.OPTIONAL_GAINS
_NUMBER = r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?"
_NUMBER_LIST = re.compile(rf"\[\s*({_NUMBER}(?:,\s*{_NUMBER})*)\s*\]")  # one line each


def _check_values(where: str, values, num_joints: Optional[int]) -> list[float]:
  """A list of finite numbers: ``num_joints`` of them, or (None) any number >= 1."""
  if (not isinstance(values, (list, tuple)) or not values
      or (num_joints is not None and len(values) != num_joints)):
    length = len(values) if isinstance(values, (list, tuple)) else type(values).__name__
    expected = "a non-empty list of" if num_joints is None else f"a list of {num_joints}"
    raise ValueError(f"{where} must be {expected} numbers (one per joint); got {length!r}")
  out = []
  for i, v in enumerate(values):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
      raise ValueError(f"{where}[{i}]={v!r} is not a finite number")
    try:
      value = float(v)
    except OverflowError:  # an integer of hundreds of digits
      raise ValueError(f"{where}[{i}]={_short(v)} is not allowed; it is beyond the range of "
                       "a float64") from None
    if not math.isfinite(value):
      raise ValueError(f"{where}[{i}]={v!r} is not a finite number")
    out.append(value)
  return out


def _short(value) -> str:
  text = repr(value)
  return text if len(text) <= 40 else f"{text[:20]}...({len(text)} digits)"


def _check_dtype_range(controller: str, values: dict[str, list[float]], dtype) -> None:
  """Every gain representable (finite) in ``dtype``: 1e300 is no float32 gain."""
  largest = float(np.finfo(dtype).max)
  for field, column in values.items():
    for i, v in enumerate(column):
      if abs(v) > largest:
        raise ValueError(f"{controller}.{field}[{i}]={v:g} is not allowed in "
                         f"{np.dtype(dtype).name}; its largest number is {largest:.4g}")


def _check_gains_dict(controller: str, entry,
                      num_joints: Optional[int] = None) -> dict[str, list[float]]:
  """The checked lists of one controller's gains, all of one length n (``num_joints``
  if given, else the length most of its lists have)."""
  if not isinstance(entry, Mapping):
    raise ValueError(f"gains[{controller!r}] must be an object with keys {REQUIRED}")
  missing = [f for f in REQUIRED if f not in entry]
  nulls = [f for f in REQUIRED if f in entry and entry[f] is None]
  if nulls:
    raise ValueError(f"{controller}.{nulls[0]}=null is not allowed; it must be a list of "
                     "numbers (one per joint)")
  unknown = [k for k in entry if k not in REQUIRED + OPTIONAL]
  if missing or unknown:
    raise ValueError(f"gains[{controller!r}]: missing keys {missing}, unknown keys "
                     f"{unknown}; expected {REQUIRED}, optionally {OPTIONAL}")
  fields = [f for f in REQUIRED + OPTIONAL if entry.get(f) is not None]
  if num_joints is None:  # the length most fields have: the odd one out is named
    lengths = [len(entry[f]) for f in fields if isinstance(entry[f], (list, tuple))]
    num_joints = collections.Counter(lengths).most_common(1)[0][0] if lengths else None
  values = {f: _check_values(f"{controller}.{f}", entry[f], num_joints) for f in fields}
  for field in _POSITIVE:
    for i, v in enumerate(values[field]):
      if v <= 0:
        raise ValueError(f"{controller}.{field}[{i}]={v} is not allowed; it must be > 0")
  for field in _NONNEGATIVE:
    for i, v in enumerate(values[field]):
      if v < 0:
        raise ValueError(f"{controller}.{field}[{i}]={v} is not allowed; it must be >= 0")
  if controller == "smc" and any(values["delta"]):
    raise ValueError(f"smc.delta={values['delta']} is not allowed; SMC has delta = 0 "
                     "(use the 'asmc' key for adaptive gains)")
  if "psi_max" in values:
    for i, (cap, start) in enumerate(zip(values["psi_max"], values["psi0"])):
      if cap <= 0:
        raise ValueError(f"{controller}.psi_max[{i}]={cap} is not allowed; it must be > 0 "
                         "(a bound of 0 switches the adaptive term off; leave psi_max out "
                         "for the paper's unbounded law)")
      if cap < start:
        raise ValueError(f"{controller}.psi_max[{i}]={cap} is not allowed; it must be >= "
                         f"{controller}.psi0[{i}]={start}")
  return values


def gains_to_dict(gains: Gains) -> dict[str, list[float]]:
  """The (n,) leaves of ``gains`` as lists of Python floats (n joints of any robot).

  Each value is the shortest decimal that reads back as the same number in
  the leaf's dtype (0.2, not 0.20000000298023224, for float32).
  """
  return {f: [float(str(v)) for v in np.asarray(getattr(gains, f)).reshape(-1)]
          for f in Gains._fields if getattr(gains, f) is not None}


def save_gains(path, gains_by_controller: Mapping[str, Gains],
               metadata: Optional[Mapping[str, Any]] = None) -> None:
  """Writes ``{"asmc": Gains, "smc": Gains}`` (either optional) as JSON.

  Args:
    path: file to write (its folder must exist).
    gains_by_controller: gains keyed by ``"asmc"`` and/or ``"smc"``; each leaf (n,),
      the same n for both.
    metadata: JSON-serialisable extra information (how the gains were made).

  Raises:
    ValueError: unknown controller key, wrong lengths or out-of-range gains.
  """
  if not gains_by_controller:
    raise ValueError(f"no gains to save; give at least one of {CONTROLLERS}")
  document: dict[str, Any] = {"format": FORMAT}
  n = None
  for controller, gains in gains_by_controller.items():
    if controller not in CONTROLLERS:
      raise ValueError(f"controller {controller!r} is not allowed; choose from {CONTROLLERS}")
    document[controller] = _check_gains_dict(controller, gains_to_dict(gains), n)
    n = len(document[controller]["alpha"])
  document["metadata"] = dict(metadata or {})
  text = json.dumps(document, indent=2, allow_nan=False)
  text = _NUMBER_LIST.sub(lambda m: "[" + re.sub(r",\s*", ", ", m.group(1)) + "]", text)
  with open(os.fspath(path), "w", encoding="utf-8") as f:
    f.write(text + "\n")


def gains_path(path_or_name) -> str:
  """The file of a shipped gain set's name (``SHIPPED``), else ``path_or_name`` itself."""
  if isinstance(path_or_name, str) and path_or_name in SHIPPED:
    return str(GAINS_DIR / SHIPPED[path_or_name])
  return os.fspath(path_or_name)


def load_gains(path, dtype=None, num_joints: Optional[int] = None,
               robot: Optional[str] = None) -> dict[str, Gains]:
  """Reads a gains file written by ``save_gains`` (or by hand), or a shipped set by name.

  Args:
    path: a JSON file in the ``asmc-jax-gains/1`` format, or the name of a shipped set
      (``SHIPPED``: ``"irb120-realistic"``, tuned in ``model.world.realistic``'s world).
    dtype: dtype of the returned leaves; JAX's default float if None.
    num_joints: the n the gains must have (the robot's); None takes the file's.
    robot: the robot's name, for the message of a wrong n.

  Returns:
    ``{"asmc": Gains, "smc": Gains}`` with the keys present in the file; each
    leaf is (n,), the same n for both.

  Raises:
    FileNotFoundError: no such file.
    ValueError: not JSON, unknown format, no controller, lists of different
      lengths or not of ``num_joints``, a null or a number beyond float64 or
      beyond ``dtype``, alpha or boundary <= 0, psi0 or delta < 0, SMC with
      delta != 0, psi_max <= 0 or < psi0.
  """
  path = gains_path(path)
  with open(path, encoding="utf-8") as f:
    try:
      document = json.load(f)
    except json.JSONDecodeError as err:
      raise ValueError(f"{path} is not valid JSON: {err}") from None
  if not isinstance(document, Mapping):
    raise ValueError(f"{path}: expected a JSON object at the top level")
  if document.get("format") != FORMAT:
    raise ValueError(f"{path}: format={document.get('format')!r} is not supported; "
                     f"expected {FORMAT!r}")
  unknown = [k for k in document if k not in CONTROLLERS + ("format", "metadata")]
  if unknown:
    raise ValueError(f"{path}: unknown keys {unknown}; allowed: "
                     f"{('format',) + CONTROLLERS + ('metadata',)}")
  present = [c for c in CONTROLLERS if c in document]
  if not present:
    raise ValueError(f"{path}: no gains; expected at least one of the keys {CONTROLLERS}")
  values = {c: _check_gains_dict(c, document[c]) for c in present}
  lengths = {c: len(v["alpha"]) for c, v in values.items()}
  if len(set(lengths.values())) > 1:
    raise ValueError(f"{path}: the controllers' gains have different numbers of joints "
                     f"{lengths}; a gains file is for one robot")
  n = next(iter(lengths.values()))
  if num_joints is not None and n != num_joints:
    what = f"robot {robot!r}" if robot else "the robot"
    metadata = document.get("metadata")
    made_for = metadata.get("robot") if isinstance(metadata, Mapping) else None
    origin = (f" (tuned on robot {made_for['name']!r})"
              if isinstance(made_for, Mapping) and "name" in made_for else "")
    raise ValueError(f"{path} holds gains for {n} joints{origin}; {what} has {num_joints} "
                     "joints: give a gains file of this robot")
  dtype = jnp.zeros((), dtype).dtype  # None: JAX's default float
  for c, v in values.items():
    _check_dtype_range(c, v, dtype)
  return {c: Gains(**{f: jnp.asarray(x, dtype) for f, x in v.items()})
          for c, v in values.items()}


def load_metadata(path) -> dict[str, Any]:
  """The ``metadata`` object of a gains file or shipped set ({} if absent)."""
  with open(gains_path(path), encoding="utf-8") as f:
    document = json.load(f)
  return dict(document.get("metadata") or {})

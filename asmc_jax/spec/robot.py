"""The robot of a spec file: the ``robot`` key of sweeps and tuning, and what depends on it.

A sweep or tuning spec may name its robot at the top level:

```toml
robot = "panda"              # a shipped model (asmc_jax.io.loaders.SHIPPED), or
robot = "models/arm.urdf"    # an MJCF / URDF file, relative to the spec's folder
robot = { path = "models/arm_with_hand.xml", tip = "hand", lock = ["wrist=0.3"] }
```

A table names a shipped model (``name``) or a file (``path``) and how to cut it, as
``asmc paper --base/--tip/--lock/--tool`` do (``loaders.load_robot``): ``base`` and
``tip`` bodies, ``lock`` (a list of ``"JOINT"`` or ``"JOINT=RAD"``), ``tool`` (a site
or body). The cut is part of the sweep's identity (its hash).

The default is ``"irb120"``, the paper's DH ``Robot``. ``resolve`` turns the
value into a ``RobotRef``: the robot's name, its number of joints n, and for a
model file its absolute path and the sha256 of the file's bytes (files it
includes, such as meshes, are not hashed: the dynamics read only the
inertials of the main file). ``canonical`` is the entry a normalised sweep
spec keeps (its identity is the file's content: the same file moved or renamed
is the same sweep, a changed one another); ``resolve`` reads that entry back,
refusing a file whose sha256 no longer matches.

Defaults that depend on the robot (the paper is silent on other arms):

* the reference: the paper's eq. (24) for the IRB 120, else
  ``trajectory.range_reference(joint_range)``, centred in each joint's range,
  with q(0) = q_d(0) (``trajectory.start``); an optional ``[reference]``
  table of a spec sets ``amplitude``, ``omega``, ``phase``, ``offset`` (a
  number or n numbers each; ``reference_table``);
* the fault cases: ``paper.case_phi(case, n)``;
* the gains: the paper's values (Sec. 4) on each of the n joints.

Sweeps run a ``SerialChain`` on either plant (``mjx_plant.put_robot`` takes a
chain); tuning runs it on the pure-JAX plant only (``check_plant``): its MJX
path is untested.
"""

import dataclasses
import functools
import hashlib
import os
from typing import Mapping, Optional

import numpy as np

from asmc_jax.model import paper
from asmc_jax.spec import schema

DEFAULT = "irb120"
REFERENCE_KEYS = ("amplitude", "omega", "phase", "offset")
CUT_KEYS = ("base", "tip", "lock", "tool")
_CANONICAL_KEYS = ("name", "num_joints", "sha256", "path") + CUT_KEYS


@dataclasses.dataclass(frozen=True)
class RobotRef:
  """Which robot a spec runs, without its arrays (hashable: a static option).

  Attributes:
    name: ``"irb120"``, a shipped name, or the model's name in its file.
    path: absolute path of the model file ("" for the IRB 120).
    sha256: hex digest of the file's bytes ("" for the IRB 120).
    num_joints: n.
    shipped: a model shipped with asmc-jax (``loaders.SHIPPED``).
    cut: ``(key, value)`` pairs of ``CUT_KEYS`` given (``lock``: a tuple of
      ``"JOINT[=RAD]"``), the ``load_robot`` options that cut the file.
  """

  name: str = DEFAULT
  path: str = ""
  sha256: str = ""
  num_joints: int = paper.NUM_JOINTS
  shipped: bool = True
  cut: tuple = ()

  @property
  def is_default(self) -> bool:
    """The paper's IRB 120 (its DH ``Robot``)."""
    return self.name == DEFAULT and not self.path

  @property
  def is_chain(self) -> bool:
    """Loaded from a model file as a ``SerialChain`` (else the DH ``Robot``)."""
    return not self.is_default

  def describe(self) -> str:
    """``robot 'panda' (7 joints)``, for error messages."""
    cut = "".join(f", {k} {list(v) if k == 'lock' else v!r}" for k, v in self.cut)
    return f"robot {self.name!r} ({self.num_joints} joints{cut})"

  def load_options(self) -> dict:
    """The ``loaders.load_robot`` keywords of ``cut``."""
    from asmc_jax.io import loaders  # pylint: disable=import-outside-toplevel
    options = dict(self.cut)
    if "lock" in options:
      options["lock"] = loaders.parse_locks(options["lock"], "robot.lock")
    return options


def _sha256(path: str) -> str:
  with open(path, "rb") as f:
    return hashlib.sha256(f.read()).hexdigest()


@functools.lru_cache(maxsize=32)
def _read(path: str, sha256: str, cut: tuple = ()):
  """The ``LoadedRobot`` of a model file, leaves as float64 numpy arrays (cached by content)."""
  # pylint: disable=import-outside-toplevel
  import jax
  import jax.numpy as jnp
  from asmc_jax.io import loaders
  del sha256  # part of the cache key only
  with jax.enable_x64(True):  # the file's numbers in float64, whatever the session's dtype
    loaded = loaders.load_robot(path, dtype=jnp.float64, **RobotRef(cut=cut).load_options())
    robot = jax.tree.map(np.asarray, loaded.robot)
  return loaded._replace(robot=robot)


def _from_file(key: str, path: str, name: Optional[str] = None, cut: tuple = ()) -> RobotRef:
  if not os.path.isfile(path):
    raise ValueError(f"{key}={path!r} is not allowed; no such model file")
  sha = _sha256(path)
  try:
    loaded = _read(path, sha, cut)
  except ImportError as err:
    raise ValueError(f"{key}={path!r}: {err}") from None
  except ValueError as err:
    raise ValueError(f"{key}={path!r} cannot be loaded: {err}") from None
  return RobotRef(name=name or loaded.name, path=path, sha256=sha,
                  num_joints=len(loaded.joint_names), shipped=name is not None, cut=cut)


def _shipped(key: str, name: str, cut: tuple = ()) -> RobotRef:
  from asmc_jax.io import loaders  # pylint: disable=import-outside-toplevel
  if name == DEFAULT:
    if cut:
      schema.fail(key, name, f"{', '.join(k for k, _ in cut)} cut a model file; irb120 is the "
                  "paper's DH robot")
    return RobotRef()
  return _from_file(key, str(loaders.model_path(name)), name=name, cut=cut)


def _cut(key: str, table: Mapping) -> tuple:
  """The ``RobotRef.cut`` of a robot table's ``CUT_KEYS``."""
  out = []
  for name in CUT_KEYS:
    if name not in table:
      continue
    value = table[name]
    if name == "lock":
      if (not isinstance(value, list) or not value
          or not all(isinstance(v, str) and v for v in value)):
        schema.fail(f"{key}.lock", value, 'it must be a list of "JOINT" or "JOINT=RAD" strings')
      from asmc_jax.io import loaders  # pylint: disable=import-outside-toplevel
      loaders.parse_locks(value, f"{key}.lock")
      out.append((name, tuple(value)))
    else:
      out.append((name, schema.string(f"{key}.{name}", value)))
  return tuple(out)


def _shipped_names() -> tuple[str, ...]:
  from asmc_jax.io import loaders  # pylint: disable=import-outside-toplevel
  return tuple(loaders.SHIPPED)


def resolve(key: str, value, base_dir: Optional[str] = None) -> RobotRef:
  """The ``RobotRef`` of a spec's ``robot`` value.

  Args:
    key: the key, for messages (``"robot"``, ``"--robot"``).
    value: a shipped name, a path to an MJCF / URDF file (relative to
      ``base_dir``, else to the working directory), or a ``canonical`` table.
    base_dir: folder of the spec file.

  Raises:
    ValueError: naming the value: not a shipped name nor a file (with the
      path looked at), a file MuJoCo or the loader refuses, or a canonical
      entry whose file has changed.
  """
  if isinstance(value, Mapping):
    return _from_canonical(key, value, base_dir)
  if not isinstance(value, str) or not value:
    schema.fail(key, value, f"it must be a shipped model {_shipped_names()} or the path of "
                "an MJCF / URDF file")
  if value in _shipped_names():
    return _shipped(key, value)
  path = value if os.path.isabs(value) else os.path.join(base_dir or os.getcwd(), value)
  path = os.path.normpath(path)
  if not os.path.isfile(path):
    where = "the spec's folder" if base_dir else "the working directory"
    schema.fail(key, value, f"it is neither a shipped model {_shipped_names()} nor a file "
                f"(looked for {path}, relative paths are relative to {where})")
  return _from_file(key, path)


def canonical(ref: RobotRef) -> Optional[dict]:
  """The entry of a normalised spec: None for the IRB 120 (the default, left out);
  name, n and sha256 for a shipped file; also the path for another file."""
  if ref.is_default:
    return None
  out = {"name": ref.name, "num_joints": ref.num_joints, "sha256": ref.sha256}
  if not ref.shipped:
    out["path"] = ref.path
  for name, value in ref.cut:
    out[name] = list(value) if name == "lock" else value
  return out


def _from_table(key: str, table: Mapping, base_dir: Optional[str]) -> RobotRef:
  """A robot table as a user writes it: ``name`` (shipped) or ``path``, and the cut."""
  if ("name" in table) == ("path" in table):
    raise ValueError(f"{key} needs one of 'name' (a shipped model {_shipped_names()}) or "
                     f"'path' (an MJCF / URDF file), with {list(CUT_KEYS)} optional; got "
                     f"{sorted(table)}")
  cut = _cut(key, table)
  if "name" in table:
    return _shipped(key, schema.choice(f"{key}.name", table["name"], _shipped_names()), cut)
  value = schema.string(f"{key}.path", table["path"])
  path = os.path.normpath(value if os.path.isabs(value)
                          else os.path.join(base_dir or os.getcwd(), value))
  return _from_file(key, path, cut=cut)


def _from_canonical(key: str, table: Mapping, base_dir: Optional[str] = None) -> RobotRef:
  schema.check_keys(key, table, _CANONICAL_KEYS)
  if "sha256" not in table and "num_joints" not in table:
    return _from_table(key, table, base_dir)
  for name in ("name", "num_joints", "sha256"):
    if name not in table:
      raise ValueError(f"{key} needs {name!r}: a robot table is {{name, num_joints, sha256"
                       "[, path]}, as a normalised spec writes it; or give a name or path")
  cut = _cut(key, table)
  if "path" in table:
    ref = _from_file(key, schema.string(f"{key}.path", table["path"]), cut=cut)
    ref = dataclasses.replace(ref, name=schema.string(f"{key}.name", table["name"]))
  else:
    name = schema.choice(f"{key}.name", table["name"], _shipped_names())
    ref = _shipped(key, name, cut)
  if ref.sha256 != table["sha256"]:
    raise ValueError(f"{key}: the model file {ref.path} has changed since the spec was "
                     f"written (sha256 {ref.sha256[:12]}, the spec's {str(table['sha256'])[:12]})")
  if ref.num_joints != table["num_joints"]:
    schema.fail(f"{key}.num_joints", table["num_joints"],
                f"the file {ref.path} has {ref.num_joints} joints")
  return ref


def of_spec(entry) -> RobotRef:
  """The ``RobotRef`` of a normalised spec's ``robot`` entry (None: the IRB 120)."""
  return RobotRef() if entry is None else resolve("robot", entry)


def load(ref: RobotRef, dtype=None):
  """The ``LoadedRobot`` of ``ref``, its leaves of ``dtype`` (JAX's default float)."""
  # pylint: disable=import-outside-toplevel
  import jax
  import jax.numpy as jnp
  from asmc_jax.io import loaders
  if ref.is_default:
    return loaders.load_robot(DEFAULT, dtype=dtype)
  loaded = _read(ref.path, ref.sha256, ref.cut)
  dtype = dtype or jnp.zeros(()).dtype
  return loaded._replace(robot=jax.tree.map(lambda x: jnp.asarray(x, dtype), loaded.robot))


def perturbable_fields(ref: RobotRef) -> tuple[str, ...]:
  """The plant fields a parameter error may scale (``asmc_jax.model.parameters.perturbable_fields``)."""
  # pylint: disable=import-outside-toplevel
  from asmc_jax.model import chain, robot
  return chain.PERTURBABLE_FIELDS if ref.is_chain else robot.PERTURBABLE_FIELDS


def check_plant(key: str, plant: str, ref: RobotRef) -> None:
  """Tuning specs run the MJX plant on a DH ``Robot`` only."""
  if plant == "mjx" and ref.is_chain:
    schema.fail(key, plant, f"tuning runs the MJX plant on the IRB 120's DH model only; "
                f"{ref.describe()} is a serial chain from a model file, so use 'jax' "
                "(sweeps take either plant)")


def joints_note(ref: RobotRef) -> str:
  """`` (robot 'panda' has 7 joints)``: the end of a per-joint check's message."""
  return f" (robot {ref.name!r} has {ref.num_joints} joints)"


def per_joint(key: str, value, ref: RobotRef, check=schema.number) -> list:
  """``schema.per_joint`` for ``ref``'s n joints, the message naming the robot."""
  return schema.per_joint(key, value, check, ref.num_joints, joints_note(ref))


def vector(key: str, value, ref: RobotRef, check=schema.number) -> list:
  """A list of exactly n values (a phi vector), the message naming n and the robot."""
  n = ref.num_joints
  if not isinstance(value, (list, tuple)) or len(value) != n:
    schema.fail(key, value, f"it must be a list of {n} numbers{joints_note(ref)}")
  return [check(f"{key}[{i}]", v) for i, v in enumerate(value)]


def default_reference(ref: RobotRef):
  """The default reference of ``ref`` as float64 numpy ``Sinusoid`` leaves: eq. (24)
  for the IRB 120, else ``range_reference`` of the joint ranges."""
  # pylint: disable=import-outside-toplevel
  import jax
  from asmc_jax.model import trajectory
  with jax.enable_x64(True):
    if ref.is_default:
      reference = trajectory.paper_reference(np.float64)
    else:
      reference = trajectory.range_reference(
          _read(ref.path, ref.sha256, ref.cut).joint_range, dtype=np.float64)
    return jax.tree.map(np.asarray, reference)


def reference_table(key: str, table, ref: RobotRef) -> Optional[dict]:
  """The normalised ``[reference]``: n numbers per ``Sinusoid`` field, or None for the
  paper's eq. (24) on the IRB 120 (no table given).

  The fields the table leaves out take the robot's default (``default_reference``).
  """
  table = schema.table(key, table)
  schema.check_keys(key, table, REFERENCE_KEYS)
  if not table and ref.is_default:
    return None
  default = default_reference(ref)
  out = {}
  for name in REFERENCE_KEYS:
    if name in table:
      out[name] = per_joint(f"{key}.{name}", table[name], ref)
    else:
      out[name] = [float(x) for x in getattr(default, name)]
  return out


def reference(entry: Optional[Mapping], dtype=None):
  """The ``Sinusoid`` of a normalised reference entry (None: the paper's eq. (24))."""
  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp
  from asmc_jax.model import trajectory
  if entry is None:
    return trajectory.paper_reference(dtype)
  dtype = dtype or jnp.zeros(()).dtype
  return trajectory.Sinusoid(**{k: jnp.asarray(entry[k], dtype) for k in REFERENCE_KEYS})


def start(entry: Optional[Mapping], sinusoid):
  """q0 of a rollout of the reference: None (the rollout's zero start, the paper's
  q(0) = q_d(0) = 0) for eq. (24), else q_d(0) (``trajectory.start``)."""
  from asmc_jax.model import trajectory  # pylint: disable=import-outside-toplevel
  return None if entry is None else trajectory.start(sinusoid)


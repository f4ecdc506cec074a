"""Robots from model files: MJCF and URDF through MuJoCo's parser, as ``SerialChain``s.

``from_mjcf(path_or_xml)`` and ``from_urdf(path)`` read a fixed-base serial
arm of revolute (hinge) joints; ``load_robot`` also takes the names of the
shipped models (``SHIPPED``: ``"irb120"``, ``"ur5e"``, ``"panda"``) and returns
the joint names and ranges beside the chain. Both formats are parsed and
compiled by MuJoCo (``mujoco.MjSpec``; URDF through MuJoCo's URDF import), so
``fullinertia``, ``diaginertia`` + ``quat``, URDF ``rpy`` origins and the like
mean exactly what MuJoCo makes of them; nothing here reads XML.

How a file maps onto the chain (``asmc_jax.model.chain``):

* every body with a joint is one link; its joint must be a single hinge. The
  joint frame J_i sits at the hinge's anchor, its z axis along the hinge axis
  (turned from the body frame by the shortest rotation), and q_i is MuJoCo's
  ``qpos`` of the hinge (Pinocchio's q of the same file): the body has its
  pose in the file at q_i = ``ref`` (qpos0, 0 unless the joint sets ``ref``),
  and the returned ranges are in the same coordinate;
* bodies without a joint are welded: between the world and the first link
  they only place it; below a link their mass joins that link's inertia (as
  MuJoCo's ``fusestatic`` would);
* the tool frame is the site or body named by ``tool=``, else the first site
  or body of the last link (or welded to it) named as tools and flanges are
  (``TOOL_NAMES``: ``tool``, ``tool0``, ``flange``, ``tcp``, ``ee_link``,
  ``end_effector``, ``attachment_site``, ``pinch_site``), else the one
  joint-less body welded below the last link (a flange such as the Panda's
  ``panda_link8``), else the last joint frame; ``notes`` say which;
* ``tip=`` cuts the chain at a body: every joint off the path from the world to
  it (a gripper's fingers, of any kind, another branch of a tree) is welded at
  the file's pose, so what hangs below the tip is its payload; ``base=`` starts it
  at a body: every joint not strictly below it (a floating base, a torso, a rail)
  is welded at the file's pose; ``lock=`` freezes hinges of the chain, at the
  file's pose or at a given angle;
* gravity is the file's (MJCF ``<option gravity>``; 9.81 for URDF, MuJoCo's
  default; 0 where the file disables gravity), and must point along -z of the
  world.

Refused, with an error naming the element (and, for a joint that is not a
hinge or a tree, the ``tip=`` that would cut it off): free, ball and slide
joints, more than one joint in a body, a tree (two links below one), equality constraints
(closed chains), tendons, and a body whose inertia MuJoCo would take from mesh
geoms (meshes are dropped: give the body an ``<inertial>``). A joint's armature
(rotor inertia) is read into ``SerialChain.armature``. Ignored, and
listed in ``LoadedRobot.notes``: joint damping, friction loss,
springs, gravity compensation, actuators and joint limits (the ranges are
returned for the reference, never enforced), geoms (the inertias come from
the bodies' inertials as MuJoCo compiled them). MuJoCo's compiler warnings
are gathered into the notes instead of printed; a URDF's joint speed limits
are returned (``LoadedRobot.velocity_limit``) for the case study's check of
its reference.

MuJoCo is the optional dependency ``asmc-jax[mujoco]``.
"""

import collections
import contextlib
import math
import os
import pathlib
import re
from typing import NamedTuple, Optional, Union
from xml.etree import ElementTree

import numpy as np

from asmc_jax.model import chain as chain_lib
from asmc_jax.model import robot as robot_lib

MODELS_DIR = pathlib.Path(__file__).parents[1] / "data" / "robots"
SHIPPED = {"irb120": None, "ur5e": "ur5e.xml", "panda": "panda.urdf"}


class LoadedRobot(NamedTuple):
  """A robot read by ``load_robot``.

  Attributes:
    robot: the ``SerialChain`` (or, for ``"irb120"``, the DH ``Robot``).
    name: the model's name.
    joint_names: n names.
    joint_range: (n, 2) [rad] lower and upper limits; +-inf where unlimited.
    notes: what the file holds that the chain ignores, the choices made (tool
      frame, welded bodies, cuts, locks) and MuJoCo's compiler warnings.
    velocity_limit: (n,) [rad/s] the file's joint speed limits (URDF
      ``<limit velocity>``); inf where it has none; None: not read.
  """

  robot: object
  name: str
  joint_names: tuple[str, ...]
  joint_range: np.ndarray
  notes: tuple[str, ...]
  velocity_limit: Optional[np.ndarray] = None


def _mujoco():
  try:
    import mujoco  # pylint: disable=import-outside-toplevel
  except ImportError as err:
    raise ImportError("reading MJCF or URDF needs MuJoCo: pip install 'asmc-jax[mujoco]'") \
        from err
  return mujoco


# --- Rigid transforms (rotation, translation) in float64 ------------------------


def _quat_to_mat(q) -> np.ndarray:
  w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
  return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                   [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                   [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


_FLIP_X = np.diag([1.0, -1.0, -1.0])  # Rx(pi)


def _z_to(axis) -> np.ndarray:
  """A rotation taking z onto the unit ``axis``: the shortest one for a_z >= 0.

  For a_z < 0 it is Rx(pi) times the shortest rotation onto Rx(pi) a (whose
  z is positive), so no division by 1 + a_z near 0 occurs.
  """
  a = np.asarray(axis, float) / np.linalg.norm(axis)
  if np.array_equal(a, [0.0, 0.0, 1.0]):
    return np.eye(3)
  if a[2] < 0.0:
    return _FLIP_X @ _z_to(_FLIP_X @ a)
  v = np.cross([0.0, 0.0, 1.0], a)
  skew = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
  return np.eye(3) + skew + skew @ skew / (1.0 + a[2])


def _rot_z(angle: float) -> np.ndarray:
  if angle == 0.0:
    return np.eye(3)
  c, s = np.cos(angle), np.sin(angle)
  return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _Frame(NamedTuple):
  rot: np.ndarray
  pos: np.ndarray

  def __matmul__(self, other: "_Frame") -> "_Frame":
    return _Frame(self.rot @ other.rot, self.pos + self.rot @ other.pos)

  def inverse(self) -> "_Frame":
    return _Frame(self.rot.T, -self.rot.T @ self.pos)


_IDENTITY = _Frame(np.eye(3), np.zeros(3))


def _body_frame(model, b: int) -> _Frame:
  return _Frame(_quat_to_mat(model.body_quat[b]), np.array(model.body_pos[b], float))


def _body_inertia(model, b: int, frame: _Frame):
  """(mass, centroid, central inertia) of body b, expressed in ``frame`` (which places b)."""
  principal = _quat_to_mat(model.body_iquat[b])
  rot = frame.rot @ principal
  return (float(model.body_mass[b]), frame.pos + frame.rot @ model.body_ipos[b],
          rot @ np.diag(model.body_inertia[b]) @ rot.T)


def _combine(parts):
  """Mass, centroid and central inertia of rigidly joined parts [(m, c, I), ...]."""
  mass = sum(m for m, _, _ in parts)
  if mass <= 0:
    return 0.0, np.zeros(3), np.zeros((3, 3))
  com = sum(m * c for m, c, _ in parts) / mass
  inertia = np.zeros((3, 3))
  for m, c, i in parts:
    r = c - com
    inertia += i + m * (r @ r * np.eye(3) - np.outer(r, r))
  return mass, com, inertia


# --- The chain from a compiled MjModel --------------------------------------------


_JOINT_TYPES = {0: "free", 1: "ball", 2: "slide", 3: "hinge"}


def _name(mujoco, model, kind, i: int) -> str:
  """The name of object ``i`` of ``kind`` (``#i`` if it has none); a name whose bytes
  are not UTF-8 is kept, its odd bytes written as ``\\xNN``."""
  try:
    return mujoco.mj_id2name(model, kind, i) or f"#{i}"
  except UnicodeDecodeError:
    addresses = {mujoco.mjtObj.mjOBJ_MODEL: [0], mujoco.mjtObj.mjOBJ_BODY: model.name_bodyadr,
                 mujoco.mjtObj.mjOBJ_JOINT: model.name_jntadr,
                 mujoco.mjtObj.mjOBJ_SITE: model.name_siteadr}
    start = int(addresses[kind][i])
    raw = bytes(model.names[start:]).split(b"\0", 1)[0]
    return raw.decode("utf-8", errors="backslashreplace") or f"#{i}"


def _check_finite(what: str, **values) -> None:
  """Refuses a quantity of the file that is not finite (MuJoCo compiles inf and NaN)."""
  for name, value in values.items():
    if not np.all(np.isfinite(value)):
      raise ValueError(f"{what} has {name} {np.asarray(value).tolist()}, which is not "
                       "allowed; every mass, inertia, centroid and origin must be finite")


def _chain_bodies(mujoco, model) -> list[int]:
  """The bodies with a joint, base to tip; errors for what a serial revolute chain is not."""
  body_name = lambda b: _name(mujoco, model, mujoco.mjtObj.mjOBJ_BODY, b)
  for j in range(model.njnt):
    kind = _JOINT_TYPES.get(int(model.jnt_type[j]), str(model.jnt_type[j]))
    if kind != "hinge":
      what = "a floating base" if kind == "free" else f"a {kind} joint"
      above = body_name(int(model.body_parentid[int(model.jnt_bodyid[j])]))
      moved = body_name(int(model.jnt_bodyid[j]))
      way = (f"fix it with base= (asmc paper --base), e.g. base={moved!r}" if kind == "free"
             else f"cut the chain above it with tip= (asmc paper --tip), e.g. tip={above!r}")
      raise ValueError(f"joint {_name(mujoco, model, mujoco.mjtObj.mjOBJ_JOINT, j)!r} of body "
                       f"{moved!r} is {what}; only hinge (revolute) joints in a fixed-base "
                       f"serial chain are supported: {way}")
  for b in range(model.nbody):
    if model.body_jntnum[b] > 1:
      raise ValueError(f"body {body_name(b)!r} has {int(model.body_jntnum[b])} joints; a "
                       "serial chain needs one hinge per body")
  if model.neq:
    raise ValueError(f"the model has {model.neq} equality constraint(s) (a closed chain); only "
                     "open serial chains are supported")
  if model.ntendon:
    raise ValueError(f"the model has {model.ntendon} tendon(s); tendons are not supported")
  moving = [b for b in range(1, model.nbody) if model.body_jntnum[b] == 1]
  if not moving:
    raise ValueError("the model has no joint; a serial chain needs at least one hinge")

  def moving_parent(b: int) -> int:
    p = int(model.body_parentid[b])
    while p and model.body_jntnum[p] == 0:
      p = int(model.body_parentid[p])
    return p

  order, children = [], {}
  for b in moving:
    children.setdefault(moving_parent(b), []).append(b)
  parent = 0
  while parent in children:
    below = children[parent]
    if len(below) > 1:
      names = ", ".join(repr(body_name(b)) for b in below)
      raise ValueError(f"bodies {names} both hang below {body_name(parent)!r}: the model is a "
                       "tree, not a serial chain; keep one branch with tip= (asmc paper "
                       "--tip) naming a body of it")
    parent = below[0]
    order.append(parent)
  if len(order) != len(moving):
    raise ValueError("the jointed bodies do not form one chain from the world")
  return order


def _placement_in(model, b: int, ancestor: int) -> _Frame:
  """Body b's frame in ``ancestor``'s (at qpos0), through the bodies between them.

  ``ancestor`` must be b or above it, with no joint in between.
  """
  frame = _IDENTITY
  while b != ancestor:
    frame = _body_frame(model, b) @ frame
    b = int(model.body_parentid[b])
  return frame


def _first_link_at_or_above(model, b: int) -> int:
  """The first body with a joint at or above b (0, the world, if none)."""
  while b and model.body_jntnum[b] == 0:
    b = int(model.body_parentid[b])
  return b


def _welded_below(model, link: int) -> list[int]:
  """Joint-less bodies welded to ``link`` (not below another jointed body)."""
  out = []
  for b in range(1, model.nbody):
    if model.body_jntnum[b]:
      continue
    p = int(model.body_parentid[b])
    while p and model.body_jntnum[p] == 0:
      p = int(model.body_parentid[p])
    if p == link:
      out.append(b)
  return out


def _on_last_link(mujoco, model, body: int, last: int, what: str) -> int:
  if _first_link_at_or_above(model, body) != last:
    raise ValueError(f"{what} is on body {_name(mujoco, model, mujoco.mjtObj.mjOBJ_BODY, body)!r}, "
                     "which does not move with the last link "
                     f"{_name(mujoco, model, mujoco.mjtObj.mjOBJ_BODY, last)!r}; the tool must "
                     "be on the last link or a body welded to it")
  return body


# Sites or bodies that mark a tool or flange, in the order they are looked for: ours, ROS
# (ros-industrial's tool0 / flange, ee_link, end_effector, tcp), MuJoCo Menagerie's sites.
_DEFAULT_MODEL_NAME = "MuJoCo Model"  # MjSpec.modelname of a file that names none
TOOL_NAMES = ("tool", "tool0", "flange", "tcp", "ee_link", "end_effector",
              "attachment_site", "pinch_site")


def _tool_frame(mujoco, model, last: int, tool: Optional[str]) -> tuple[_Frame, str]:
  """(the tool frame in the last link's body frame, which frame it is, in words)."""
  names = [tool] if tool else list(TOOL_NAMES)
  for name in names:
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
    if site >= 0:
      frame = _Frame(_quat_to_mat(model.site_quat[site]), np.array(model.site_pos[site], float))
      body = _on_last_link(mujoco, model, int(model.site_bodyid[site]), last, f"site {name!r}")
      return _placement_in(model, body, last) @ frame, f"site {name!r}"
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if body >= 0 and (tool or _first_link_at_or_above(model, body) == last):
      return (_placement_in(model, _on_last_link(mujoco, model, body, last, f"body {name!r}"),
                            last), f"body {name!r}")
  if tool:
    raise ValueError(f"tool={tool!r} names no site or body of the model")
  welded = _welded_below(model, last)
  leaves = [b for b in welded if not any(int(model.body_parentid[c]) == b for c in welded)]
  if len(leaves) == 1:
    return (_placement_in(model, leaves[0], last),
            f"body {_name(mujoco, model, mujoco.mjtObj.mjOBJ_BODY, leaves[0])!r}, the one body "
            "welded below the last link")
  return _IDENTITY, "the last joint's frame (no tool site or body found)"


def _joint_anchor(model, b: int) -> _Frame:
  """J in body b's frame: at the hinge anchor, z on its axis (fixed to the body)."""
  j = int(model.body_jntadr[b])
  return _Frame(_z_to(model.jnt_axis[j]), np.array(model.jnt_pos[j], float))


def _joint_ref(model, b: int) -> float:
  """The hinge's qpos at which body b has its pose in the file (MuJoCo's ref, qpos0)."""
  j = int(model.body_jntadr[b])
  return float(model.qpos0[model.jnt_qposadr[j]])


def _notes(mujoco, model) -> tuple[str, ...]:
  notes = []
  if np.any(np.asarray(model.dof_armature) != 0):
    notes.append(f"joint armature {np.asarray(model.dof_armature).tolist()} kg m^2 (rotor "
                 "inertia) is in M(q), on its diagonal")
  for label, values in (("damping", model.dof_damping),
                        ("friction loss", model.dof_frictionloss),
                        ("stiffness", model.jnt_stiffness)):
    if np.any(np.asarray(values) != 0):
      notes.append(f"joint {label} {np.asarray(values).tolist()} is ignored")
  if np.any(np.asarray(model.body_gravcomp) != 0):
    notes.append(f"gravity compensation (body gravcomp) {np.asarray(model.body_gravcomp).tolist()} "
                 "is ignored")
  if model.nu:
    notes.append(f"{model.nu} actuator(s) ignored: torques are applied directly")
  if np.any(model.jnt_limited):
    notes.append("joint ranges are read for the reference only, never enforced")
  return tuple(notes)


def _from_model(mujoco, model, tool: Optional[str], gravity: Optional[float],
                dtype) -> tuple[chain_lib.SerialChain, tuple[str, ...], np.ndarray, list]:
  g = np.asarray(model.opt.gravity, float)
  if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY:
    g = np.zeros(3)
  if gravity is None:
    if g[0] != 0.0 or g[1] != 0.0 or g[2] > 0.0:
      raise ValueError(f"gravity {g.tolist()} is not allowed; it must point along -z of the "
                       "world; turn the model so that it does, or, from Python, pass "
                       "gravity= (its magnitude) to load_robot / from_mjcf / from_urdf")
    gravity = -g[2]
  links = _chain_bodies(mujoco, model)
  anchors = [_joint_anchor(model, b) for b in links]
  rotation, translation, mass, com, inertia = [], [], [], [], []
  notes = []
  parent, parent_anchor = 0, _IDENTITY
  for b, anchor in zip(links, anchors):
    # MuJoCo turns the body about the hinge by qpos - ref; for q_i = qpos, J_i at q_i = 0
    # is the body-fixed anchor frame of the file pose turned back by ref.
    placement = parent_anchor.inverse() @ _placement_in(model, b, parent) @ anchor
    placement = placement @ _Frame(_rot_z(-_joint_ref(model, b)), np.zeros(3))
    body_name = _name(mujoco, model, mujoco.mjtObj.mjOBJ_BODY, b)
    _check_finite(f"body {body_name!r}", **{"origin (position in its parent)": placement.pos,
                                            "orientation in its parent": placement.rot})
    rotation.append(placement.rot)
    translation.append(placement.pos)
    to_joint = anchor.inverse()
    parts = [_body_inertia(model, w, to_joint @ _placement_in(model, w, b))
             for w in [b] + _welded_below(model, b)]
    for w in _welded_below(model, b):
      if float(model.body_mass[w]) > 0:
        notes.append(f"body {_name(mujoco, model, mujoco.mjtObj.mjOBJ_BODY, w)!r} "
                     f"({float(model.body_mass[w]):.4g} kg) is welded into link "
                     f"{_name(mujoco, model, mujoco.mjtObj.mjOBJ_BODY, b)!r}")
    with np.errstate(invalid="ignore", over="ignore"):
      m, c, i = _combine(parts)
    _check_finite(f"body {body_name!r} (with its welded bodies)", mass=m, centroid=c,
                  inertia=i)
    if m <= 0:
      raise ValueError(f"body {body_name!r} (with its welded bodies) has mass {m}; every "
                       "link needs a mass > 0")
    mass.append(m)
    com.append(c)
    inertia.append(0.5 * (i + i.T))
    parent, parent_anchor = b, anchor
  tool_in_link, tool_label = _tool_frame(mujoco, model, parent, tool)
  tool_frame = parent_anchor.inverse() @ tool_in_link
  notes.append(f"tool frame: {tool_label}")
  _check_finite("the tool frame", position=tool_frame.pos, orientation=tool_frame.rot)
  joints = [int(model.body_jntadr[b]) for b in links]
  armature = np.array([model.dof_armature[model.jnt_dofadr[j]] for j in joints], float)
  armature = armature if np.any(armature != 0) else None
  result = chain_lib.chain(np.stack(rotation), np.stack(translation), np.array(mass),
                           np.stack(com), np.stack(inertia), gravity, tool_frame.rot,
                           tool_frame.pos, armature=armature, dtype=dtype)
  names = tuple(_name(mujoco, model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joints)
  ranges = np.array([model.jnt_range[j] if model.jnt_limited[j] else (-np.inf, np.inf)
                     for j in joints], float)
  return result, names, ranges, notes


def _check_no_mesh_inertia(mujoco, spec) -> None:
  """Refuses a body whose compiled inertia would come from the mesh geoms dropped here."""
  mode = spec.compiler.inertiafromgeom
  for geom in spec.geoms:
    if geom.type != mujoco.mjtGeom.mjGEOM_MESH or geom.mass == 0 or geom.density == 0:
      continue
    body = geom.parent
    if mode == mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_TRUE or (
        mode == mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_AUTO and not body.explicitinertial):
      raise ValueError(f"body {body.name or '#' + str(body.id)!r} takes its inertia from mesh "
                       f"geom {geom.name or geom.meshname!r}, and meshes are not loaded; give the "
                       "body an <inertial> (and compiler inertiafromgeom other than \"true\")")


# Attributes that hold names or words, never numbers (a joint may be named "nan").
_WORD_ATTRIBUTES = {"name", "model", "class", "childclass", "joint", "joint1", "joint2", "link",
                    "parent", "child", "body", "body1", "body2", "site", "material", "mesh",
                    "file", "filename", "meshdir", "texturedir", "assetdir", "type", "target",
                    "texture", "hfield", "tendon", "actuator", "prefix", "key"}
_ATTRIBUTE = re.compile(r'([\w:.-]+)\s*=\s*(?:"([^"]*)"|\'([^\']*)\')')


def _check_numbers_finite(text: str, where: str) -> None:
  """Refuses an attribute of numbers holding inf or NaN: MuJoCo compiles both, reading a
  NaN as "not given" (a NaN centroid becomes 0) and an inf as itself."""
  for match in _ATTRIBUTE.finditer(text):
    attribute, value = match.group(1), match.group(2) if match.group(2) is not None else match.group(3)
    if attribute.split(":")[-1] in _WORD_ATTRIBUTES:
      continue
    try:
      numbers = [float(token) for token in value.split()]
    except ValueError:
      continue
    if numbers and not all(math.isfinite(x) for x in numbers):
      line = text.count("\n", 0, match.start()) + 1
      raise ValueError(f"{where}, line {line}: {attribute}=\"{value}\" is not allowed; every "
                       "number of a model file must be finite")


def _check_joint_ranges(spec) -> None:
  """Refuses a joint range with lower > upper (MuJoCo would read it as no limit)."""
  for joint in spec.joints:
    lower, upper = (float(x) for x in joint.range)
    if lower > upper:
      raise ValueError(f"joint {joint.name or '#' + str(joint.id)!r} has the range "
                       f"lower={lower:g} > upper={upper:g}, which is not allowed; the lower "
                       "limit must not exceed the upper")


def _joint_names(spec) -> list[str]:
  return [j.name for j in spec.joints if j.name]


def _ancestors(body) -> list:
  """``body`` and the bodies above it, up to the world (excluded)."""
  out = []
  while body is not None and body.name != "world":
    out.append(body)
    body = body.parent
  return out


def _cut_at_tip(spec, tip: str) -> list[str]:
  """Welds every joint not on the path from the world to body ``tip`` at the file's pose
  (the bodies below the tip become its payload, other branches are fixed where they
  are); returns the welded joints' names."""
  body = spec.body(tip)
  if body is None:
    names = [b.name for b in spec.bodies if b.name and b.name != "world"]
    raise ValueError(f"tip={tip!r} names no body of the model; bodies: {names}")
  path = _ancestors(body)  # spec elements compare by what they wrap, not by identity
  welded = [j for j in spec.joints if not any(j.parent == b for b in path)]
  names = [j.name or f"#{i}" for i, j in enumerate(welded)]
  for joint in welded:
    spec.delete(joint)
  return names


def _cut_at_base(spec, base: str, tip: Optional[str]) -> list[str]:
  """Welds every joint that is not strictly below body ``base`` at the file's pose (the
  base and what holds it are fixed: a torso, a mount, another arm); returns their names."""
  body = spec.body(base)
  if body is None:
    names = [b.name for b in spec.bodies if b.name and b.name != "world"]
    raise ValueError(f"base={base!r} names no body of the model; bodies: {names}")
  if tip is not None and spec.body(tip) is not None and not any(
      b == body for b in _ancestors(spec.body(tip))[1:]):
    below = [b.name for b in spec.bodies if b.name and any(a == body for a in _ancestors(b)[1:])]
    raise ValueError(f"tip={tip!r} is not below base={base!r}; bodies below the base: {below}")
  welded = [j for j in spec.joints if not any(b == body for b in _ancestors(j.parent)[1:])]
  names = [j.name or f"#{i}" for i, j in enumerate(welded)]
  for joint in welded:
    spec.delete(joint)
  return names


def parse_locks(items, key: str = "--lock") -> Optional[dict]:
  """``NAME[=RAD]`` strings (``--lock``, a spec's ``robot.lock``) as {name: angle or
  None (the file's pose)}; None for none."""
  if not items:
    return None
  locks = {}
  for item in items:
    name, _, angle = str(item).partition("=")
    try:
      locks[name] = float(angle) if angle else None
    except ValueError:
      raise ValueError(f"{key} {item}: the angle {angle!r} is not a number (JOINT=RAD)") \
          from None
  return locks


def _lock_joints(mujoco, spec, lock) -> list[str]:
  """Freezes the hinges named in ``lock`` (names, or a mapping name -> angle [rad]; None:
  the file's reference pose, qpos0): each body is welded to its parent at that angle."""
  items = lock.items() if isinstance(lock, dict) else [(name, None) for name in lock]
  notes = []
  for name, angle in items:
    joint = spec.joint(name)
    if joint is None:
      raise ValueError(f"lock names joint {name!r}, which the model does not have; joints: "
                       f"{_joint_names(spec)}")
    if joint.type != mujoco.mjtJoint.mjJNT_HINGE:
      raise ValueError(f"lock names joint {name!r}, which is not a hinge; give tip= to weld "
                       "the joints below a body instead")
    body = joint.parent
    if angle is not None:
      angle = float(angle)
      lower, upper = (float(x) for x in joint.range)
      if not math.isfinite(angle) or (lower < upper and not lower <= angle <= upper):
        raise ValueError(f"lock={name!r} at {angle} rad is not allowed; the joint's range is "
                         f"[{lower:g}, {upper:g}]")
      model = spec.compile()
      data = mujoco.MjData(model)
      j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
      data.qpos[:] = model.qpos0
      data.qpos[model.jnt_qposadr[j]] = angle
      mujoco.mj_kinematics(model, data)
      b = int(model.jnt_bodyid[j])
      p = int(model.body_parentid[b])
      rot_p = data.xmat[p].reshape(3, 3)
      pos = rot_p.T @ (data.xpos[b] - data.xpos[p])
      quat = np.zeros(4)
      mujoco.mju_negQuat(quat, data.xquat[p])
      rel = np.zeros(4)
      mujoco.mju_mulQuat(rel, quat, data.xquat[b])
      body.pos, body.quat = pos, rel
      body.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
    spec.delete(joint)
    notes.append(f"joint {name!r} locked at "
                 + ("the file's pose" if angle is None else f"{angle:g} rad"))
  return notes


def _drop_dependents(mujoco, spec, removed: set) -> list[str]:
  """Deletes what acts only on the welded or locked joints ``removed`` (a gripper's
  tendon, its equality constraint, actuators and sensors on them) and the keyframes, whose
  qpos no longer fits; returns a note per kind. A tendon or constraint that also acts on
  a joint of the chain stays, and the chain's checks refuse it."""
  if not removed:
    return []
  dropped = collections.defaultdict(list)
  tendons = set()
  for tendon in list(spec.tendons):
    path = list(tendon.path)  # a deleted joint's wrap targets None
    wrapped = [None if w.target is None else w.target.name for w in path
               if w.type == mujoco.mjtWrap.mjWRAP_JOINT]
    name = tendon.name or f"#{tendon.id}"
    if len(wrapped) == len(path) and set(wrapped) <= removed | {None}:
      tendons.add(tendon.name)
      dropped["tendon"].append(name)
      spec.delete(tendon)
    elif set(wrapped) & (removed | {None}):
      kept = sorted(w for w in wrapped if w is not None and w not in removed)
      raise ValueError(f"tendon {name!r} couples the chain's joints {kept} with welded or "
                       "locked ones; tendons are not supported: cut or lock so that it acts "
                       "on welded joints only, or remove it from the file")
  gone = removed | tendons
  for equality in list(spec.equalities):
    names = {equality.name1, equality.name2} - {""}
    if equality.type not in (mujoco.mjtEq.mjEQ_JOINT, mujoco.mjtEq.mjEQ_TENDON):
      continue
    if names <= gone:
      dropped["equality constraint"].append(equality.name or "=".join(sorted(names)))
      spec.delete(equality)
    elif names & gone:
      raise ValueError(f"equality constraint {equality.name or '='.join(sorted(names))!r} "
                       f"couples {sorted(names - gone)} of the chain with welded or locked "
                       "joints; equality constraints (closed chains) are not supported")
  for actuator in list(spec.actuators):
    if actuator.target in gone:
      dropped["actuator"].append(actuator.name or actuator.target)
      spec.delete(actuator)
  for sensor in list(spec.sensors):
    if sensor.objname in gone:
      dropped["sensor"].append(sensor.name or sensor.objname)
      spec.delete(sensor)
  for key in list(spec.keys):
    dropped["keyframe"].append(key.name or f"#{key.id}")
    spec.delete(key)
  return [f"{kind}s {names} dropped (they acted on welded joints only)" if kind != "keyframe"
          else f"keyframes {names} dropped (their qpos holds the welded joints)"
          for kind, names in dropped.items()]


@contextlib.contextmanager
def _mujoco_warnings(mujoco, into: list):
  """Collects MuJoCo's warnings (printed to stderr by default) into ``into``."""
  previous = mujoco.get_mju_user_warning()
  mujoco.set_mju_user_warning(into.append)
  try:
    yield into
  finally:
    mujoco.set_mju_user_warning(previous)


def _compile(source: Union[str, os.PathLike], is_path: bool, tip: Optional[str] = None,
             lock=None, base: Optional[str] = None):
  mujoco = _mujoco()
  warned = []
  with _mujoco_warnings(mujoco, warned):
    mujoco, model, name, cut = _compile_quietly(mujoco, source, is_path, tip, lock, base)
  return mujoco, model, name, cut + tuple(f"MuJoCo: {w.strip()}" for w in warned)


def _compile_quietly(mujoco, source, is_path: bool, tip, lock, base):
  where = source if is_path else "the model"
  text = (pathlib.Path(source).read_bytes().decode("utf-8", errors="replace") if is_path
          else source)
  _check_numbers_finite(text, str(where))
  try:
    spec = mujoco.MjSpec.from_file(str(source)) if is_path else mujoco.MjSpec.from_string(source)
  except ValueError as err:
    raise ValueError(f"MuJoCo cannot read {where}: {err}") from None
  _check_no_mesh_inertia(mujoco, spec)
  _check_joint_ranges(spec)
  spec.compiler.fusestatic = False
  spec.compiler.discardvisual = True
  for geom in list(spec.geoms):
    if geom.type == mujoco.mjtGeom.mjGEOM_MESH:
      spec.delete(geom)
  for mesh in list(spec.meshes):
    spec.delete(mesh)
  cut = []
  joints_before = set(_joint_names(spec))
  if base is not None:
    welded = _cut_at_base(spec, base, tip)
    if welded:
      cut.append(f"based at body {base!r}: joints {welded} welded at the file's pose")
  if tip is not None:
    welded = _cut_at_tip(spec, tip)
    if welded:
      cut.append(f"cut at body {tip!r}: joints {welded} welded at the file's pose")
  if lock:
    cut.extend(_lock_joints(mujoco, spec, lock))
  cut.extend(_drop_dependents(mujoco, spec, joints_before - set(_joint_names(spec))))
  try:
    model = spec.compile()
  except ValueError as err:
    raise ValueError(f"MuJoCo cannot compile {where}: {err}") from None
  return mujoco, model, spec.modelname, tuple(cut)


def _is_path(source) -> bool:
  return isinstance(source, os.PathLike) or (isinstance(source, str)
                                             and not source.lstrip().startswith("<"))


def _load(source, tool, gravity, dtype, tip=None, lock=None, base=None):
  if _is_path(source) and not pathlib.Path(source).is_file():
    raise ValueError(f"model file {str(source)!r} does not exist")
  mujoco, model, model_name, cut = _compile(source, _is_path(source), tip, lock, base)
  chain, names, ranges, notes = _from_model(mujoco, model, tool, gravity, dtype)
  notes = cut + tuple(notes) + _notes(mujoco, model)
  return chain, names, ranges, notes, model_name


def from_mjcf(source: Union[str, os.PathLike], tool: Optional[str] = None,
              gravity: Optional[float] = None, dtype=None, tip: Optional[str] = None,
              lock=None, base: Optional[str] = None) -> chain_lib.SerialChain:
  """The ``SerialChain`` of an MJCF model: a path or the XML text itself.

  Args:
    source: path to an ``.xml`` file, or MJCF text (starting with ``<``).
    tool: site or body that is the tool frame (default: ``TOOL_NAMES``, see the module
      doc).
    gravity: magnitude along -z [m/s^2]; default the file's.
    dtype: the chain's floating dtype (JAX's default float).
    tip: a body where the chain ends: every joint off the path from the world to it is
      welded at the file's pose (a gripper below it becomes its payload; joints of any
      kind there are allowed).
    lock: hinges of the chain to freeze, names (at the file's pose) or a mapping name
      -> angle [rad] (within the joint's range).
    base: a body where the chain starts: every joint not strictly below it (its own,
      those above it and on other branches) is welded at the file's pose.
  """
  return _load(source, tool, gravity, dtype, tip, lock, base)[0]


def from_urdf(path: Union[str, os.PathLike], tool: Optional[str] = None,
              gravity: Optional[float] = None, dtype=None, tip: Optional[str] = None,
              lock=None, base: Optional[str] = None) -> chain_lib.SerialChain:
  """The ``SerialChain`` of a URDF file (MuJoCo's URDF import; meshes are dropped);
  arguments as for ``from_mjcf``."""
  return _load(path, tool, gravity, dtype, tip, lock, base)[0]


def model_path(name: str) -> pathlib.Path:
  """The file of a shipped model (``"ur5e"``, ``"panda"``)."""
  if name not in SHIPPED or SHIPPED[name] is None:
    files = [k for k, v in SHIPPED.items() if v]
    raise ValueError(f"robot {name!r} is not a shipped model file; choose one of {files}")
  return MODELS_DIR / SHIPPED[name]


def load_robot(source: Union[str, os.PathLike], tool: Optional[str] = None,
               gravity: Optional[float] = None, dtype=None, tip: Optional[str] = None,
               lock=None, base: Optional[str] = None) -> LoadedRobot:
  """A robot by shipped name (``SHIPPED``) or from an MJCF / URDF file.

  ``"irb120"`` is the paper's DH ``Robot`` (``asmc_jax.irb120``, no ranges:
  its reference is the paper's eq. (24)); other names and files give a
  ``SerialChain``, named by the model's own name (MJCF ``<mujoco model>``, URDF
  ``<robot name>``; else the file's stem). ``tool``, ``tip``, ``lock``, ``base``: as
  for ``from_mjcf``; ``notes`` say which tool frame was taken, which bodies were welded
  into a link, what was cut or locked and what the file holds that is ignored.
  """
  if isinstance(source, str) and source in SHIPPED:
    if SHIPPED[source] is None:
      if tip is not None or lock or base is not None:
        raise ValueError("base=, tip= and lock= cut a model file; irb120 is the paper's DH "
                         "robot")
      names = tuple(f"joint{i + 1}" for i in range(6))
      unlimited = np.full((6, 2), [-np.inf, np.inf])
      return LoadedRobot(robot_lib.irb120(dtype), "irb120", names, unlimited, (),
                         np.full(6, np.inf))
    source = model_path(source)
  elif isinstance(source, str) and not _is_path(source):
    raise ValueError("load_robot takes a shipped name or a file path; pass MJCF text to "
                     "from_mjcf")
  elif not pathlib.Path(source).is_file():
    raise ValueError(f"robot={str(source)!r} is neither a file nor a shipped model; "
                     f"choose a path or one of {list(SHIPPED)}")
  chain, names, ranges, notes, model_name = _load(source, tool, gravity, dtype, tip, lock,
                                                  base)
  if model_name in ("", _DEFAULT_MODEL_NAME):
    model_name = pathlib.Path(source).stem
  unlimited = [n for n, r in zip(names, ranges) if not np.all(np.isfinite(r))]
  if unlimited:
    notes += (f"joints {unlimited} have no range (unlimited)",)
  return LoadedRobot(chain, model_name, names, ranges, notes,
                     _urdf_velocity_limits(source, names))


def _urdf_velocity_limits(source, names) -> np.ndarray:
  """(n,) the ``<limit velocity>`` of each named joint of a URDF file; inf elsewhere
  (MJCF has no joint speed limit)."""
  limits = np.full(len(names), np.inf)
  if pathlib.Path(source).suffix.lower() != ".urdf":
    return limits
  try:
    root = ElementTree.parse(source).getroot()
  except (ElementTree.ParseError, OSError):
    return limits
  by_name = {}
  for joint in root.iter("joint"):
    limit = joint.find("limit")
    try:
      velocity = float(limit.get("velocity")) if limit is not None else math.inf
    except (TypeError, ValueError):
      continue
    if math.isfinite(velocity) and velocity > 0:
      by_name[joint.get("name")] = velocity
  for i, name in enumerate(names):
    limits[i] = by_name.get(name, np.inf)
  return limits


"""MuJoCo's description of a robot: body placements, principal inertias, MJCF.

MuJoCo places each body in its parent by a position and a quaternion and
stores a link's inertia as a centroid, an orientation of the principal axes
(``iquat``) and the principal moments (``diaginertia``). This module maps a
``Robot`` (the DH table and link inertias of Table 1, eq. (23)) or a
``SerialChain`` (``asmc_jax.model.chain``) onto that representation:

* ``body_placements``: body ``i`` is the joint frame of ``asmc_jax.dynamics``
  (for a ``Robot``, B_i: DH frame ``i-1`` turned by ``theta_offset_i``; for a
  chain, J_i), so its hinge turns about the local ``z`` axis at the body origin;
* ``principal_inertias``: centroid, principal axes and moments of each link in
  its joint frame, by an eigendecomposition with a proper rotation (det = +1);
* ``tool_placement``: the tool (flange) frame in the last body (a ``Robot``'s
  last DH frame, a chain's tool frame), written as the site ``tool``;
* ``to_mjcf`` / ``save_mjcf``: an MJCF document of a concrete parameter set
  (nominal or perturbed) that MuJoCo compiles and its viewer opens;
  ``asmc_jax.io.loaders.from_mjcf`` reads it back as the same chain.

``body_placements`` and ``principal_inertias`` are written with ``jax.numpy``
so that ``asmc_jax.plants.mjx`` traces, batches and differentiates the same
maps; ``to_mjcf`` evaluates them on concrete values.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax import dynamics
from asmc_jax import validation
from asmc_jax.model.chain import SerialChain

# Gap between principal moments, relative to the largest, below which two
# moments count as repeated and the principal axes in their plane as undefined.
_REPEATED_MOMENT_RTOL = 100.0

_LINK_RADIUS = 0.03
_JOINT_RADIUS = 0.04
_SITE_SIZE = 0.01


class BodyPlacement(NamedTuple):
  """Placement of body i in its parent at q = 0 (MuJoCo ``body pos quat``).

  pos: (n, 3) origin of B_i in B_{i-1} (the world for i = 0) [m].
  quat: (n, 4) unit quaternion (w, x, y, z) of B_i in B_{i-1}.
  (For a ``SerialChain``, J_i in J_{i-1}.)
  """

  pos: jax.Array
  quat: jax.Array


class PrincipalInertia(NamedTuple):
  """Link inertias as MuJoCo stores them (``inertial pos quat diaginertia``).

  pos: (n, 3) centroid in B_i (a chain's J_i) [m].
  quat: (n, 4) unit quaternion (w, x, y, z) of the principal axes in B_i.
  diag: (n, 3) principal moments about the centroid [kg m^2].
  mass: (n,) link masses [kg].
  """

  pos: jax.Array
  quat: jax.Array
  diag: jax.Array
  mass: jax.Array


def _quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
  """Hamilton product of (..., 4) quaternions (w, x, y, z)."""
  aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
  bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
  return jnp.stack([aw * bw - ax * bx - ay * by - az * bz,
                    aw * bx + ax * bw + ay * bz - az * by,
                    aw * by - ax * bz + ay * bw + az * bx,
                    aw * bz + ax * by - ay * bx + az * bw], -1)


def body_placements(robot) -> BodyPlacement:
  """Where each body sits in its parent at q = 0 (``dynamics.joint_transforms``).

  For a ``Robot``: B_i = B_{i-1} Tz(d_{i-1}) Tx(a_{i-1}) Rx(alpha_{i-1})
  Rz(theta_offset_i), with d, a, alpha of the (absent) link before the first
  taken as zero. For a ``SerialChain``: J_i in J_{i-1}, (rotation_i, translation_i).

  Args:
    robot: parameters (unbatched ``Robot`` or ``SerialChain``).

  Returns:
    the ``BodyPlacement`` of the n bodies.
  """
  if isinstance(robot, SerialChain):
    return BodyPlacement(pos=robot.translation, quat=quat_from_matrix(robot.rotation))
  parent = lambda x: jnp.concatenate([jnp.zeros_like(x[:1]), x[:-1]])
  a, d, alpha = parent(robot.dh_a), parent(robot.dh_d), parent(robot.dh_alpha)
  pos = jnp.stack([a, jnp.zeros_like(a), d], -1)
  zero = jnp.zeros_like(alpha)
  half_alpha, half_theta = 0.5 * alpha, 0.5 * robot.theta_offset
  rot_x = jnp.stack([jnp.cos(half_alpha), jnp.sin(half_alpha), zero, zero], -1)
  rot_z = jnp.stack([jnp.cos(half_theta), zero, zero, jnp.sin(half_theta)], -1)
  return BodyPlacement(pos=pos, quat=_quat_mul(rot_x, rot_z))


def tool_placement(robot) -> tuple[jax.Array, jax.Array]:
  """The tool (flange) frame in the last body: MuJoCo ``site pos quat``.

  For a ``Robot``: the last DH frame, Tz(d_n) Tx(a_n) Rx(alpha_n) from B_n.
  For a ``SerialChain``: (tool_rotation, tool_translation) in J_n.

  Args:
    robot: parameters (unbatched ``Robot`` or ``SerialChain``).

  Returns:
    pos: (3,) origin of the tool frame in the last body [m].
    quat: (4,) its unit quaternion (w, x, y, z).
  """
  if isinstance(robot, SerialChain):
    return robot.tool_translation, quat_from_matrix(robot.tool_rotation)
  a, d, alpha = robot.dh_a[-1], robot.dh_d[-1], robot.dh_alpha[-1]
  zero = jnp.zeros_like(alpha)
  return (jnp.stack([a, jnp.zeros_like(a), d]),
          jnp.stack([jnp.cos(0.5 * alpha), jnp.sin(0.5 * alpha), zero, zero]))


def quat_from_matrix(rotation: jax.Array) -> jax.Array:
  """Unit quaternions (w, x, y, z) of (..., 3, 3) proper rotation matrices: (..., 4).

  Shepperd's method: of the four equivalent formulas, the one dividing by the
  largest of (1 + trace, 1 + 2 R_kk - trace) is used, so no small divisor occurs.
  """
  r = lambda i, j: rotation[..., i, j]
  trace = r(0, 0) + r(1, 1) + r(2, 2)
  candidates = jnp.stack([
      jnp.stack([1.0 + trace, r(2, 1) - r(1, 2), r(0, 2) - r(2, 0), r(1, 0) - r(0, 1)], -1),
      jnp.stack([r(2, 1) - r(1, 2), 1.0 + 2.0 * r(0, 0) - trace, r(1, 0) + r(0, 1), r(0, 2) + r(2, 0)], -1),
      jnp.stack([r(0, 2) - r(2, 0), r(1, 0) + r(0, 1), 1.0 + 2.0 * r(1, 1) - trace, r(2, 1) + r(1, 2)], -1),
      jnp.stack([r(1, 0) - r(0, 1), r(0, 2) + r(2, 0), r(2, 1) + r(1, 2), 1.0 + 2.0 * r(2, 2) - trace], -1),
  ], -2)
  pivots = jnp.diagonal(candidates, axis1=-2, axis2=-1)  # sum to 4: the largest is >= 1
  pick = jax.nn.one_hot(jnp.argmax(pivots, -1), 4, dtype=rotation.dtype)
  q = jnp.einsum("...k,...kj->...j", pick, candidates)
  return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def _transpose(x: jax.Array) -> jax.Array:
  return jnp.swapaxes(x, -1, -2)


@jax.custom_jvp
def _eigh(a: jax.Array):
  return jnp.linalg.eigh(a)


@_eigh.defjvp
def _eigh_jvp(primals, tangents):
  """The eigh derivative with the rotation inside a repeated-moment plane set to 0.

  JAX's rule divides by w_j - w_i and gives inf * 0 = nan when two moments are
  equal (IRB 120 link 6). The principal axes in such a plane are arbitrary, so
  their derivative is taken as zero; the tensor's derivative is then exact for
  every perturbation that keeps the moments repeated (e.g. scaling a link).
  """
  (a,), (da,) = primals, tangents
  w, v = _eigh(a)
  vdv = _transpose(v) @ (0.5 * (da + _transpose(da))) @ v
  gap = w[..., None, :] - w[..., :, None]
  scale = jnp.max(jnp.abs(w), -1)[..., None, None]
  distinct = jnp.abs(gap) > _REPEATED_MOMENT_RTOL * jnp.finfo(a.dtype).eps * scale
  inv_gap = jnp.where(distinct, 1.0 / jnp.where(distinct, gap, 1.0), 0.0)
  return (w, v), (jnp.diagonal(vdv, axis1=-2, axis2=-1), v @ (inv_gap * vdv))


def principal_axes(inertia: jax.Array, eigh=_eigh) -> tuple[jax.Array, jax.Array]:
  """Principal moments and axes of (..., 3, 3) symmetric inertia tensors.

  Args:
    inertia: (..., 3, 3) symmetric tensors.
    eigh: the symmetric eigensolver; the default differentiates at repeated
      moments (see ``_eigh_jvp``).

  Returns:
    diag: (..., 3) principal moments, ascending.
    quat: (..., 4) unit quaternion of the rotation R (det R = +1) whose columns
      are the principal axes, so that ``inertia = R diag(diag) R^T``.
  """
  w, v = eigh(0.5 * (inertia + _transpose(inertia)))
  sign = jnp.where(jnp.linalg.det(v) < 0, -1.0, 1.0).astype(v.dtype)
  v = v.at[..., 2].multiply(sign[..., None])
  return w, quat_from_matrix(v)


def principal_inertias(robot, eigh=_eigh) -> PrincipalInertia:
  """Link masses, centroids and principal inertias in the body frames (B_i, or J_i).

  Args:
    robot: parameters (unbatched ``Robot`` or ``SerialChain``).
    eigh: as in ``principal_axes``.

  Returns:
    the ``PrincipalInertia`` of the n links.
  """
  if isinstance(robot, SerialChain):
    mass, com, inertia = robot.mass, robot.com, robot.inertia
  else:
    mass, com, inertia = dynamics.body_inertias(robot)
  diag, quat = principal_axes(inertia, eigh)
  return PrincipalInertia(pos=com, quat=quat, diag=diag, mass=mass)


def _shortest_float64(x) -> np.ndarray:
  """``x`` in float64, each value the shortest decimal that reads back as it.

  A float32 0.29 becomes 0.29, not 0.28999999165534973.
  """
  x = np.asarray(x)
  return np.array([float(str(v)) for v in x.ravel()], np.float64).reshape(x.shape)


def _fmt(values) -> str:
  return " ".join(repr(float(x)) for x in np.ravel(values))


def _link_geom(end: np.ndarray, name: str) -> str:
  """A massless, collision-free capsule from the body origin to ``end``."""
  common = f'name="{name}" contype="0" conaffinity="0" group="1" mass="0"'
  if np.linalg.norm(end) < _LINK_RADIUS:
    return f'<geom {common} type="sphere" size="{_JOINT_RADIUS}" rgba="0.9 0.5 0.1 1"/>'
  return (f'<geom {common} type="capsule" size="{_LINK_RADIUS}" '
          f'fromto="0 0 0 {_fmt(end)}" rgba="0.85 0.85 0.85 1"/>')


def num_joints_unbatched(fn_name: str, robot) -> int:
  """n of an unbatched ``Robot`` or ``SerialChain``; a ``ValueError`` for a batch."""
  if robot.mass.ndim != 1:
    raise ValueError(f"{fn_name} needs an unbatched Robot or SerialChain (mass of shape (n,)), "
                     f"got mass of shape {robot.mass.shape}; use jax.vmap for a batch")
  return robot.mass.shape[0]


def _site(name: str, pos, quat) -> str:
  return (f'<site name="{name}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" size="{_SITE_SIZE}" '
          'group="1"/>')


def to_mjcf(robot, name: str = "robot", actuators: bool = True) -> str:
  """An MJCF document of ``robot`` with its concrete parameter values.

  Bodies nest along the chain (a ``Robot``'s DH frames B_i or a
  ``SerialChain``'s joint frames J_i), one hinge (no limit or damping; a chain's
  armature) per body about its local z; the inertias come from
  ``<inertial>`` only (``inertiafromgeom="false"``); the geoms are massless
  visual capsules from each joint to the next with collisions off, and the
  constraint and contact stages are disabled. The last body holds the site
  ``tool`` at the tool frame (``tool_placement``), so that
  ``asmc_jax.io.loaders.from_mjcf`` reads the document back as ``robot``'s chain.
  Gravity is ``robot.gravity`` along -z, the time step 1 ms with MuJoCo's RK4.

  Args:
    robot: an unbatched ``Robot`` or ``SerialChain`` with concrete values.
    name: model name.
    actuators: add one ``motor`` per joint (gear 1, unbounded), so that the
      viewer can apply torques; the MJX plant applies torques through
      ``qfrc_applied`` instead and needs none.

  Returns:
    the MJCF text.
  """
  n = num_joints_unbatched("to_mjcf", robot)
  validation.check_robot("robot", robot)
  robot = jax.tree.map(_shortest_float64, robot)
  with (jax.ensure_compile_time_eval(), jax.enable_x64(True),
        jax.default_device(jax.devices("cpu")[0])):
    robot64 = jax.tree.map(jnp.asarray, robot)
    place = jax.tree.map(np.asarray, body_placements(robot64))
    tool_pos, tool_quat = jax.tree.map(np.asarray, tool_placement(robot64))
    # Concrete values: the plain solver, as a custom_jvp one would still be
    # traced by an enclosing vmap.
    inertial = jax.tree.map(np.asarray, principal_inertias(robot64, jnp.linalg.eigh))
  ends = np.concatenate([place.pos[1:], tool_pos[None]])  # the next joint (or tool) in body i
  armature = getattr(robot, "armature", None)
  armature = np.zeros(n) if armature is None else np.asarray(armature, float)
  lines = [
      f'<mujoco model="{name}">',
      '  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>',
      f'  <option gravity="0 0 {-float(robot.gravity)!r}" timestep="0.001" integrator="RK4">',
      '    <flag constraint="disable" contact="disable"/>',
      '  </option>',
      '  <visual><global offwidth="1280" offheight="960"/></visual>',
      '  <worldbody>',
      '    <light name="top" pos="0 0 2.5" dir="0 0 -1" directional="true"/>',
      '    <geom name="base" type="cylinder" size="0.08 0.05" pos="0 0 -0.05" '
      'contype="0" conaffinity="0" group="1" mass="0" rgba="0.3 0.3 0.3 1"/>',
  ]
  indent = "    "
  for i in range(n):
    lines += [
        f'{indent}<body name="link{i + 1}" pos="{_fmt(place.pos[i])}" '
        f'quat="{_fmt(place.quat[i])}">',
        f'{indent}  <joint name="joint{i + 1}" type="hinge" axis="0 0 1" '
        f'pos="0 0 0" limited="false" damping="0" armature="{float(armature[i])!r}"/>',
        f'{indent}  <inertial pos="{_fmt(inertial.pos[i])}" '
        f'quat="{_fmt(inertial.quat[i])}" mass="{float(inertial.mass[i])!r}" '
        f'diaginertia="{_fmt(inertial.diag[i])}"/>',
        f'{indent}  {_link_geom(ends[i], f"link{i + 1}_geom")}',
    ]
    if i == n - 1:
      lines.append(f"{indent}  {_site('tool', tool_pos, tool_quat)}")
    indent += "  "
  for _ in range(n):
    indent = indent[:-2]
    lines.append(f"{indent}</body>")
  lines.append("  </worldbody>")
  if actuators:
    lines.append("  <actuator>")
    lines += [f'    <motor name="motor{i + 1}" joint="joint{i + 1}" gear="1"/>'
              for i in range(n)]
    lines.append("  </actuator>")
  lines.append("</mujoco>")
  return "\n".join(lines) + "\n"


def save_mjcf(robot, path, name: str = "robot", actuators: bool = True) -> None:
  """Writes ``to_mjcf(robot)`` to ``path``.

  View it with ``python -m mujoco.viewer --mjcf=PATH`` (or, with MuJoCo 4,
  ``mujoco-studio PATH``); the motors' sliders apply joint torques.
  """
  with open(path, "w", encoding="utf-8") as f:
    f.write(to_mjcf(robot, name=name, actuators=actuators))


def to_mjmodel(robot, actuators: bool = True):
  """The ``mujoco.MjModel`` compiled by MuJoCo from ``to_mjcf(robot)``."""
  import mujoco  # pylint: disable=import-outside-toplevel
  return mujoco.MjModel.from_xml_string(to_mjcf(robot, actuators=actuators))


"""Rigid-body dynamics of a serial arm, eq. (1): M(q) q'' + C(q, q') q' + g(q) = tau.

Recursive algorithms, written for one robot and one state; ``vmap`` batches
them. The recursions run in *joint frames*: body frame ``B_i`` is DH frame
``i-1`` turned by ``Rz(q_i + theta_offset_i)``, so every joint turns about the
local ``z`` axis and the DH frame ``i`` is ``B_i Tz(d_i) Tx(a_i) Rx(alpha_i)``.

* ``inverse_dynamics``: recursive Newton-Euler (RNEA).
* ``mass_matrix``: composite rigid body algorithm (CRBA), equal to eq. (20).
* ``gravity_vector``, ``bias_forces``: RNEA with q'' = 0 (and q' = 0), eq. (22).
* ``coriolis_matrix``: the Christoffel form of eq. (21), by differentiating the
  CRBA mass matrix; off the hot path, for analysis and tests.
* ``forward_dynamics``: M^{-1}(tau - C q' - g), eq. (3), by CRBA, RNEA and an
  unrolled Cholesky solve.

The recursions are straight-line code on scalars: a 3-vector is a tuple of
three scalars and each joint rotation is applied as its two elementary turns,
Rz(theta) and the parent's twist Rx(alpha), using the structural zeros of a DH
chain (joint axes along z, link offsets (a, 0, d)). Under ``vmap`` every scalar
becomes one batch-wide elementwise operation, which XLA fuses into a few large
kernels, instead of many tiny 3 x 3 matrix products.
"""

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from asmc_jax.linalg import solve_spd
from asmc_jax.robot import Robot


def _rot_x_rot_z(alpha: jax.Array, theta: jax.Array) -> jax.Array:
  """Rx(alpha) @ Rz(theta) for arrays of angles: (...,) -> (..., 3, 3)."""
  ca, sa = jnp.cos(alpha), jnp.sin(alpha)
  ct, st = jnp.cos(theta), jnp.sin(theta)
  zero = jnp.zeros_like(ct * ca)
  rows = [
      [ct, -st, zero],
      [ca * st, ca * ct, -sa],
      [sa * st, sa * ct, ca],
  ]
  rows = [[jnp.broadcast_to(x, zero.shape) for x in row] for row in rows]
  return jnp.stack([jnp.stack(row, -1) for row in rows], -2)


def _parent_dh(x: jax.Array) -> jax.Array:
  """Shifts a per-link DH column so that entry i holds link i-1's (0 for i=0)."""
  return jnp.concatenate([jnp.zeros_like(x[:1]), x[:-1]])


def joint_transforms(robot: Robot, q: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Placement of each body frame B_i in its parent B_{i-1} (the base for i=0).

  Args:
    robot: parameters.
    q: (n,) joint angles [rad].

  Returns:
    rotation: (n, 3, 3) parent_R_child.
    position: (n, 3) child origin in parent coordinates [m].
  """
  theta = q + robot.theta_offset
  rotation = _rot_x_rot_z(_parent_dh(robot.dh_alpha), theta)
  a, d = _parent_dh(robot.dh_a), _parent_dh(robot.dh_d)
  position = jnp.stack([a, jnp.zeros_like(a), d], -1)
  return rotation, position


def body_inertias(robot: Robot) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Link masses, centroids and central inertias expressed in body frames B_i.

  Returns:
    mass: (n,) [kg].
    com: (n, 3) centroid in B_i [m].
    inertia: (n, 3, 3) inertia about the centroid, B_i axes [kg m^2].
  """
  rot = _rot_x_rot_z(robot.dh_alpha, jnp.zeros_like(robot.dh_alpha))
  offset = jnp.stack([robot.dh_a, jnp.zeros_like(robot.dh_a), robot.dh_d], -1)
  com = jnp.einsum("nij,nj->ni", rot, robot.com) + offset
  inertia = jnp.einsum("nij,njk,nlk->nil", rot, robot.inertia, rot)
  return robot.mass, com, inertia


# --- Scalar 3-vector algebra ------------------------------------------------


def _add(u, v):
  return (u[0] + v[0], u[1] + v[1], u[2] + v[2])


def _scale(s, v):
  return (s * v[0], s * v[1], s * v[2])


def _cross(u, v):
  return (u[1] * v[2] - u[2] * v[1],
          u[2] * v[0] - u[0] * v[2],
          u[0] * v[1] - u[1] * v[0])


def _mat_vec(m, v):
  """m @ v for m: 3 x 3 nested tuples of scalars."""
  return tuple(m[k][0] * v[0] + m[k][1] * v[1] + m[k][2] * v[2] for k in range(3))


def _stack(scalars) -> jax.Array:
  """(n,) array of n scalars, built by selects rather than a concatenation.

  XLA's CPU code generator handles a concatenation of large fused expressions
  badly (it re-emits the shared recursion for every entry, which made one
  RNEA call hundreds of times slower); a chain of selects on an index keeps the
  recursion in one fused loop.
  """
  return jnp.stack(scalars)
  scalars = list(scalars)
  index = jnp.arange(len(scalars))
  out = jnp.broadcast_to(scalars[-1], index.shape)
  for i in reversed(range(len(scalars) - 1)):
    out = jnp.where(index == i, scalars[i], out)
  return out


def _unpack(x):
  """Nested tuples of scalars from an array's leading axes, e.g. (3,) -> 3-tuple."""
  if x.ndim == 0:
    return x
  return tuple(_unpack(x[k]) for k in range(x.shape[0]))


class _Joint(NamedTuple):
  """B_i in B_{i-1}: rotation Rx(alpha_{i-1}) Rz(theta_i), origin (a_{i-1}, 0, d_{i-1}).

  The twist and offset fields are None for the first joint (no parent link).
  """

  cos: jax.Array
  sin: jax.Array
  cos_twist: Optional[jax.Array]
  sin_twist: Optional[jax.Array]
  a: Optional[jax.Array]
  d: Optional[jax.Array]


def _joints(robot: Robot, q: jax.Array) -> list[_Joint]:
  """The n joint placements of ``joint_transforms`` as scalars."""
  theta = q + robot.theta_offset
  cos, sin = jnp.cos(theta), jnp.sin(theta)
  cos_twist, sin_twist = jnp.cos(robot.dh_alpha), jnp.sin(robot.dh_alpha)
  joints = [_Joint(cos[0], sin[0], None, None, None, None)]
  for i in range(1, q.shape[-1]):
    joints.append(_Joint(cos[i], sin[i], cos_twist[i - 1], sin_twist[i - 1],
                         robot.dh_a[i - 1], robot.dh_d[i - 1]))
  return joints


def _to_child(j: _Joint, v):
  """R^T v: a parent-frame vector in the child frame."""
  x, y, z = v
  if j.cos_twist is not None:
    y, z = j.cos_twist * y + j.sin_twist * z, j.cos_twist * z - j.sin_twist * y
  return (j.cos * x + j.sin * y, j.cos * y - j.sin * x, z)


def _to_parent(j: _Joint, v):
  """R v: a child-frame vector in the parent frame."""
  x, y, z = v
  x, y = j.cos * x - j.sin * y, j.sin * x + j.cos * y
  if j.cos_twist is not None:
    y, z = j.cos_twist * y - j.sin_twist * z, j.sin_twist * y + j.cos_twist * z
  return (x, y, z)


def _cross_offset(v, j: _Joint):
  """v x p for the joint's origin p = (a, 0, d)."""
  return (v[1] * j.d, v[2] * j.a - v[0] * j.d, -v[1] * j.a)


def _offset_cross(j: _Joint, v):
  """p x v for the joint's origin p = (a, 0, d)."""
  return (-j.d * v[1], j.d * v[0] - j.a * v[2], j.a * v[1])


# --- Recursive Newton-Euler ---------------------------------------------------


def _rnea(robot: Robot, joints: list[_Joint], qd, qdd) -> list[jax.Array]:
  """Joint torques of eq. (1) as n scalars; ``qdd`` None means q'' = 0."""
  with jax.named_scope("rnea"):
    mass, com, inertia = body_inertias(robot)
    n = len(joints)
    zero = jnp.zeros_like(joints[0].cos)
    accel = (zero, zero, robot.gravity + zero)
    omega = (zero, zero, qd[0])
    omega_dot = (zero, zero, zero if qdd is None else qdd[0])
    forces, moments = [], []
    for i in range(n):
      j = joints[i]
      if i:
        accel = _to_child(j, _add(_add(accel, _cross_offset(omega_dot, j)),
                                  _cross(omega, _cross_offset(omega, j))))
        omega_in = _to_child(j, omega)
        omega = (omega_in[0], omega_in[1], omega_in[2] + qd[i])
        rotated = _to_child(j, omega_dot)
        omega_dot = (rotated[0] + omega_in[1] * qd[i],
                     rotated[1] - omega_in[0] * qd[i],
                     rotated[2] if qdd is None else rotated[2] + qdd[i])
      c = _unpack(com[i])
      inertia_i = _unpack(inertia[i])
      accel_com = _add(_add(accel, _cross(omega_dot, c)),
                       _cross(omega, _cross(omega, c)))
      force = _scale(mass[i], accel_com)
      moment = _add(_add(_mat_vec(inertia_i, omega_dot),
                         _cross(omega, _mat_vec(inertia_i, omega))),
                    _cross(c, force))
      forces.append(force)
      moments.append(moment)
    tau = [None] * n
    force, moment = forces[-1], moments[-1]
    tau[-1] = moment[2]
    for i in reversed(range(n - 1)):
      j = joints[i + 1]
      child_force = _to_parent(j, force)
      moment = _add(_add(moments[i], _to_parent(j, moment)),
                    _offset_cross(j, child_force))
      force = _add(forces[i], child_force)
      tau[i] = moment[2]
    return tau


def inverse_dynamics(robot: Robot, q: jax.Array, qd: jax.Array,
                     qdd: jax.Array) -> jax.Array:
  """Joint torques for a motion, eq. (1), by recursive Newton-Euler.

  Args:
    robot: parameters.
    q, qd, qdd: (n,) joint angles, rates and accelerations.

  Returns:
    tau: (n,) M(q) qdd + C(q, qd) qd + g(q) [N m].
  """
  return _stack(_rnea(robot, _joints(robot, q), qd, qdd))


# --- Composite rigid body algorithm -------------------------------------------
# A symmetric 3 x 3 matrix is the 6-tuple (xx, yy, zz, xy, xz, yz).


def _sym_add(a, b):
  return tuple(x + y for x, y in zip(a, b))


def _sym_skew_sq(p):
  """[p]^T [p] = |p|^2 I - p p^T."""
  x, y, z = p
  sq = x * x + y * y + z * z
  return (sq - x * x, sq - y * y, sq - z * z, -x * y, -x * z, -y * z)


def _sym_turn(c, s, a_, b_, aa, bb, ab):
  """Entries of R S R^T in the plane of a 2-D rotation (c, s).

  ``aa, bb, ab`` are the in-plane entries; ``a_, b_`` the two off-plane
  couplings. Returns (aa', bb', ab', a_', b_').
  """
  cc, ss, cs = c * c, s * s, c * s
  return (cc * aa - 2.0 * cs * ab + ss * bb,
          ss * aa + 2.0 * cs * ab + cc * bb,
          cs * (aa - bb) + (cc - ss) * ab,
          c * a_ - s * b_,
          s * a_ + c * b_)


def _sym_to_parent(j: _Joint, m):
  """R S R^T for the joint rotation R = Rx(alpha) Rz(theta)."""
  xx, yy, zz, xy, xz, yz = m
  xx, yy, xy, xz, yz = _sym_turn(j.cos, j.sin, xz, yz, xx, yy, xy)
  if j.cos_twist is not None:
    yy, zz, yz, xy, xz = _sym_turn(j.cos_twist, j.sin_twist, xy, xz, yy, zz, yz)
  return (xx, yy, zz, xy, xz, yz)


def _crba(robot: Robot, joints: list[_Joint]) -> list[list[jax.Array]]:
  """M(q) of eq. (20) as an n x n nested list of scalars (symmetric)."""
  with jax.named_scope("crba"):
    mass, com, inertia = body_inertias(robot)
    n = len(joints)
    # Composite inertia of bodies i..n in B_i: mass, first moment, inertia about origin.
    comp_m, comp_h, comp_i = [None] * n, [None] * n, [None] * n
    first = [_scale(mass[i], _unpack(com[i])) for i in range(n)]
    about_origin = []
    for i in range(n):
      full = _unpack(inertia[i])
      central = (full[0][0], full[1][1], full[2][2], full[0][1], full[0][2], full[1][2])
      about_origin.append(_sym_add(central, tuple(
          mass[i] * x for x in _sym_skew_sq(_unpack(com[i])))))
    comp_m[-1], comp_h[-1], comp_i[-1] = mass[-1], first[-1], about_origin[-1]
    for i in reversed(range(n - 1)):
      j = joints[i + 1]
      m_c = comp_m[i + 1]
      h = _to_parent(j, comp_h[i + 1])
      dot = j.a * h[0] + j.d * h[2]
      # m_c [p]^T[p] + (2 p.h I - h p^T - p h^T) for p = (a, 0, d).
      shift = (m_c * (j.d * j.d) + 2.0 * j.d * h[2],
               m_c * (j.a * j.a + j.d * j.d) + 2.0 * dot,
               m_c * (j.a * j.a) + 2.0 * j.a * h[0],
               -j.a * h[1],
               -m_c * (j.a * j.d) - (h[0] * j.d + j.a * h[2]),
               -h[1] * j.d)
      comp_m[i] = mass[i] + m_c
      comp_h[i] = _add(_add(first[i], h), (m_c * j.a, jnp.zeros_like(m_c), m_c * j.d))
      comp_i[i] = _sym_add(_sym_add(about_origin[i], _sym_to_parent(j, comp_i[i + 1])),
                           shift)
    entries = [[None] * n for _ in range(n)]
    for i in range(n):
      _, _, zz, _, xz, yz = comp_i[i]
      moment = (xz, yz, zz)
      force = (-comp_h[i][1], comp_h[i][0], jnp.zeros_like(zz))
      entries[i][i] = zz
      for k in reversed(range(i)):
        j = joints[k + 1]
        force = _to_parent(j, force)
        moment = _add(_to_parent(j, moment), _offset_cross(j, force))
        entries[i][k] = entries[k][i] = moment[2]
    return entries


def mass_matrix(robot: Robot, q: jax.Array) -> jax.Array:
  """Generalised inertia matrix M(q), eq. (20), by the composite rigid body algorithm.

  Args:
    robot: parameters.
    q: (n,) joint angles.

  Returns:
    M: (n, n) symmetric positive definite [kg m^2].
  """
  entries = _crba(robot, _joints(robot, q))
  return jnp.reshape(_stack([x for row in entries for x in row]), (len(entries),) * 2)


def bias_forces(robot: Robot, q: jax.Array, qd: jax.Array) -> jax.Array:
  """C(q, qd) qd + g(q), eqs. (21)-(22): (n,) [N m]."""
  return _stack(_rnea(robot, _joints(robot, q), qd, None))


def gravity_vector(robot: Robot, q: jax.Array) -> jax.Array:
  """g(q) = (dP/dq)^T, eq. (22): (n,) [N m]."""
  return bias_forces(robot, q, jnp.zeros_like(q))


def coriolis_matrix(robot: Robot, q: jax.Array, qd: jax.Array) -> jax.Array:
  """Coriolis/centrifugal matrix in the Christoffel form of eq. (21).

  C_ij = 1/2 sum_k (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) qd_k, so that
  M' - 2C is skew-symmetric and C qd equals ``bias_forces - gravity_vector``.

  Args:
    robot: parameters.
    q, qd: (n,) joint angles and rates.

  Returns:
    C: (n, n).
  """
  dm = jax.jacfwd(mass_matrix, argnums=1)(robot, q)  # dm[i, j, k] = dM_ij/dq_k
  return 0.5 * (jnp.einsum("ijk,k->ij", dm, qd) + jnp.einsum("ikj,k->ij", dm, qd)
                - jnp.einsum("jki,k->ij", dm, qd))


def forward_dynamics(robot: Robot, q: jax.Array, qd: jax.Array,
                     tau: jax.Array) -> jax.Array:
  """Joint accelerations under applied torques, eq. (3).

  Args:
    robot: parameters.
    q, qd: (n,) joint angles and rates.
    tau: (n,) applied (actuator) torques.

  Returns:
    qdd: (n,) M^{-1} (tau - C qd - g).
  """
  with jax.named_scope("forward_dynamics"):
    joints = _joints(robot, q)
    bias = _rnea(robot, joints, qd, None)
    rhs = [tau[i] - bias[i] for i in range(len(joints))]
    return _stack(solve_spd(_crba(robot, joints), rhs))


def link_frames(robot: Robot, q: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Forward kinematics of the DH frames 0..n in the base frame.

  Args:
    robot: parameters.
    q: (n,) joint angles.

  Returns:
    rotation: (n + 1, 3, 3) base_R_frame; entry 0 is the base.
    position: (n + 1, 3) frame origins [m]; entry n is the flange (tool).
  """
  theta = q + robot.theta_offset
  rz = _rot_x_rot_z(jnp.zeros_like(theta), theta)
  fixed = _rot_x_rot_z(robot.dh_alpha, jnp.zeros_like(theta))
  offset = jnp.stack([robot.dh_a, jnp.zeros_like(robot.dh_a), robot.dh_d], -1)
  rot = jnp.eye(3, dtype=q.dtype)
  pos = jnp.zeros(3, q.dtype)
  rotations, positions = [rot], [pos]
  for i in range(q.shape[-1]):
    rot_joint = rot @ rz[i]
    pos = pos + rot_joint @ offset[i]
    rot = rot_joint @ fixed[i]
    rotations.append(rot)
    positions.append(pos)
  return jnp.stack(rotations), jnp.stack(positions)


def tool_position(robot: Robot, q: jax.Array) -> jax.Array:
  """Origin of the last DH frame (the flange) in the base frame: (3,) [m]."""
  return link_frames(robot, q)[1][-1]


def kinetic_energy(robot: Robot, q: jax.Array, qd: jax.Array) -> jax.Array:
  """1/2 qd^T M(q) qd: () [J]."""
  return 0.5 * qd @ mass_matrix(robot, q) @ qd


def potential_energy(robot: Robot, q: jax.Array) -> jax.Array:
  """Gravitational potential energy P(q) of eq. (22), zero at the base height: () [J]."""
  rotations, positions = link_frames(robot, q)
  com_world = positions[1:] + jnp.einsum("nij,nj->ni", rotations[1:], robot.com)
  return robot.gravity * jnp.sum(robot.mass * com_world[:, 2])

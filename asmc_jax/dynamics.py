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
"""

import jax
import jax.numpy as jnp

from asmc_jax.linalg import cholesky_solve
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


def _cross_z(v: jax.Array, s: jax.Array) -> jax.Array:
  """v x (0, 0, s)."""
  return jnp.stack([v[1] * s, -v[0] * s, jnp.zeros_like(s)])


def inverse_dynamics(robot: Robot, q: jax.Array, qd: jax.Array,
                     qdd: jax.Array) -> jax.Array:
  """Joint torques for a motion, eq. (1), by recursive Newton-Euler.

  Args:
    robot: parameters.
    q, qd, qdd: (n,) joint angles, rates and accelerations.

  Returns:
    tau: (n,) M(q) qdd + C(q, qd) qd + g(q) [N m].
  """
  with jax.named_scope("rnea"):
    rotation, position = joint_transforms(robot, q)
    mass, com, inertia = body_inertias(robot)
    n = q.shape[-1]
    zero = jnp.zeros(3, q.dtype)
    omega, omega_dot = zero, zero
    accel = jnp.zeros(3, q.dtype).at[2].set(robot.gravity)
    forces, moments = [], []
    for i in range(n):
      rt = rotation[i].T
      p = position[i]
      accel = rt @ (accel + jnp.cross(omega_dot, p)
                    + jnp.cross(omega, jnp.cross(omega, p)))
      omega_in = rt @ omega
      omega = omega_in.at[2].add(qd[i])
      omega_dot = (rt @ omega_dot).at[2].add(qdd[i]) + _cross_z(omega_in, qd[i])
      c = com[i]
      accel_com = accel + jnp.cross(omega_dot, c) + jnp.cross(omega, jnp.cross(omega, c))
      force = mass[i] * accel_com
      moment = (inertia[i] @ omega_dot + jnp.cross(omega, inertia[i] @ omega)
                + jnp.cross(c, force))
      forces.append(force)
      moments.append(moment)
    tau = [None] * n
    force, moment = forces[-1], moments[-1]
    tau[-1] = moment[2]
    for i in reversed(range(n - 1)):
      child_force = rotation[i + 1] @ force
      moment = (moments[i] + rotation[i + 1] @ moment
                + jnp.cross(position[i + 1], child_force))
      force = forces[i] + child_force
      tau[i] = moment[2]
    return jnp.stack(tau)


def _skew_sq(p: jax.Array) -> jax.Array:
  """[p]^T [p] = |p|^2 I - p p^T for p: (3,)."""
  return jnp.dot(p, p) * jnp.eye(3, dtype=p.dtype) - jnp.outer(p, p)


def mass_matrix(robot: Robot, q: jax.Array) -> jax.Array:
  """Generalised inertia matrix M(q), eq. (20), by the composite rigid body algorithm.

  Args:
    robot: parameters.
    q: (n,) joint angles.

  Returns:
    M: (n, n) symmetric positive definite [kg m^2].
  """
  with jax.named_scope("crba"):
    rotation, position = joint_transforms(robot, q)
    mass, com, inertia = body_inertias(robot)
    n = q.shape[-1]
    # Composite inertia of bodies i..n in B_i: mass, first moment, inertia about origin.
    first = mass[:, None] * com
    about_origin = inertia + mass[:, None, None] * jax.vmap(_skew_sq)(com)
    comp_m = [None] * n
    comp_h = [None] * n
    comp_i = [None] * n
    comp_m[-1], comp_h[-1], comp_i[-1] = mass[-1], first[-1], about_origin[-1]
    for i in reversed(range(n - 1)):
      r, p = rotation[i + 1], position[i + 1]
      m_c = comp_m[i + 1]
      h_r = r @ comp_h[i + 1]
      cross_term = 2.0 * jnp.dot(p, h_r) * jnp.eye(3, dtype=q.dtype) - jnp.outer(h_r, p) - jnp.outer(p, h_r)
      comp_m[i] = mass[i] + m_c
      comp_h[i] = first[i] + h_r + m_c * p
      comp_i[i] = about_origin[i] + r @ comp_i[i + 1] @ r.T + m_c * _skew_sq(p) + cross_term
    entries = [[None] * n for _ in range(n)]
    for i in range(n):
      moment = comp_i[i][:, 2]
      force = jnp.stack([-comp_h[i][1], comp_h[i][0], jnp.zeros_like(comp_h[i][0])])
      entries[i][i] = moment[2]
      for j in reversed(range(i)):
        force = rotation[j + 1] @ force
        moment = rotation[j + 1] @ moment + jnp.cross(position[j + 1], force)
        entries[i][j] = entries[j][i] = moment[2]
    return jnp.stack([jnp.stack(row) for row in entries])


def bias_forces(robot: Robot, q: jax.Array, qd: jax.Array) -> jax.Array:
  """C(q, qd) qd + g(q), eqs. (21)-(22): (n,) [N m]."""
  return inverse_dynamics(robot, q, qd, jnp.zeros_like(qd))


def gravity_vector(robot: Robot, q: jax.Array) -> jax.Array:
  """g(q) = (dP/dq)^T, eq. (22): (n,) [N m]."""
  zero = jnp.zeros_like(q)
  return inverse_dynamics(robot, q, zero, zero)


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
    return cholesky_solve(mass_matrix(robot, q), tau - bias_forces(robot, q, qd))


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

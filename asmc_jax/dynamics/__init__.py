"""Rigid-body dynamics of a serial arm, eq. (1): M(q) q'' + C(q, q') q' + g(q) = tau.

Recursive algorithms for one robot and one state as (n,) arrays; ``vmap``
batches them. They run in *joint frames*: body frame ``B_i`` is DH frame
``i-1`` turned by ``Rz(q_i + theta_offset_i)``, so every joint turns about
the local ``z`` axis. Every function takes a ``Robot`` (standard DH), a
``SerialChain`` (any revolute chain, ``asmc_jax.model.chain``) or what
``prepare(robot)`` computed from it once (an ``Arm``: the joint-frame link
inertias and DH twists, as MJX's ``put_model``; or a ``ChainArm``); the
rollout prepares its robots once, outside the scan.

* ``inverse_dynamics``: recursive Newton-Euler (RNEA).
* ``mass_matrix``: composite rigid body algorithm (CRBA), equal to eq. (20).
* ``gravity_vector``, ``bias_forces``: RNEA with q'' = 0 (and q' = 0), eq. (22).
* ``coriolis_matrix``: the Christoffel form of eq. (21), by differentiating the
  CRBA mass matrix; off the hot path, for analysis and tests.
* ``forward_dynamics``: M^{-1}(tau - C q' - g), eq. (3), by CRBA, RNEA and an
  unrolled Cholesky solve.
* kinematics (``joint_transforms``, ``link_frames``, ``tool_position``) and
  energies.

The same recursions on per-joint scalars, the form one GPU thread of the fused
engine runs, are ``asmc_jax.dynamics.recursions`` (tests hold the two equal to
1e-10); see the README's architecture section for why there are two forms.
"""

from typing import Union

import jax
import jax.numpy as jnp

from asmc_jax.model.chain import SerialChain
from asmc_jax.dynamics.arm import (Arm, ChainArm, armature_of, as_arm, body_inertias, placements,
                                   prepare)
from asmc_jax.dynamics.kinematics import link_frames, tool_position, twist_rot_z
from asmc_jax.dynamics.linalg import cholesky_solve
from asmc_jax.model.robot import Robot

__all__ = ["Arm", "ChainArm", "prepare", "body_inertias", "inverse_dynamics", "mass_matrix",
           "bias_forces", "gravity_vector", "coriolis_matrix", "forward_dynamics",
           "joint_transforms", "link_frames", "tool_position", "kinetic_energy",
           "potential_energy"]

RobotLike = Union[Robot, SerialChain, Arm, ChainArm]


def joint_transforms(robot: RobotLike, q: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Placement of each body frame B_i in its parent B_{i-1} (the base for i=0).

  Args:
    robot: parameters (a ``Robot``, a ``SerialChain`` or their ``prepare``d form).
    q: (n,) joint angles [rad].

  Returns:
    rotation: (n, 3, 3) parent_R_child.
    position: (n, 3) child origin in parent coordinates [m].
  """
  arm = as_arm(robot)
  if isinstance(arm, ChainArm):
    return arm.rotation @ twist_rot_z(jnp.ones_like(q), jnp.zeros_like(q), q), arm.translation
  rotation = twist_rot_z(arm.cos_twist, arm.sin_twist, q + arm.theta_offset)
  position = jnp.stack([arm.a, jnp.zeros_like(arm.a), arm.d], -1)
  return rotation, position


def _cross_z(v: jax.Array, s: jax.Array) -> jax.Array:
  """v x (0, 0, s)."""
  return jnp.stack([v[1] * s, -v[0] * s, jnp.zeros_like(s)])


def inverse_dynamics(robot: RobotLike, q: jax.Array, qd: jax.Array,
                     qdd: jax.Array) -> jax.Array:
  """Joint torques for a motion, eq. (1), by recursive Newton-Euler.

  Args:
    robot: parameters (a ``Robot`` or its ``prepare``d ``Arm``).
    q, qd, qdd: (n,) joint angles, rates and accelerations.

  Returns:
    tau: (n,) M(q) qdd + C(q, qd) qd + g(q) [N m]; a chain's armature is in M.
  """
  with jax.named_scope("rnea"):
    arm = as_arm(robot)
    rotation, position = joint_transforms(arm, q)
    mass, com, inertia = arm.mass, arm.com, arm.inertia
    n = q.shape[-1]
    zero = jnp.zeros(3, q.dtype)
    omega, omega_dot = zero, zero
    accel = jnp.zeros(3, q.dtype).at[2].set(arm.gravity)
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
    armature = armature_of(arm)
    tau = jnp.stack(tau)
    return tau if armature is None else tau + armature * qdd


def _skew_sq(p: jax.Array) -> jax.Array:
  """[p]^T [p] = |p|^2 I - p p^T for p: (3,)."""
  return jnp.dot(p, p) * jnp.eye(3, dtype=p.dtype) - jnp.outer(p, p)


def mass_matrix(robot: RobotLike, q: jax.Array) -> jax.Array:
  """Generalised inertia matrix M(q), eq. (20), by the composite rigid body algorithm.

  Args:
    robot: parameters (a ``Robot`` or its ``Arm``).
    q: (n,) joint angles.

  Returns:
    M: (n, n) symmetric positive definite [kg m^2].
  """
  with jax.named_scope("crba"):
    arm = as_arm(robot)
    rotation, position = joint_transforms(arm, q)
    mass, com, inertia = arm.mass, arm.com, arm.inertia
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
      cross_term = (2.0 * jnp.dot(p, h_r) * jnp.eye(3, dtype=q.dtype) - jnp.outer(h_r, p)
                    - jnp.outer(p, h_r))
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
    mass_matrix_ = jnp.stack([jnp.stack(row) for row in entries])
    armature = armature_of(arm)
    return mass_matrix_ if armature is None else mass_matrix_ + jnp.diag(armature)


def bias_forces(robot: RobotLike, q: jax.Array, qd: jax.Array) -> jax.Array:
  """C(q, qd) qd + g(q), eqs. (21)-(22): (n,) [N m]."""
  return inverse_dynamics(robot, q, qd, jnp.zeros_like(qd))


def gravity_vector(robot: RobotLike, q: jax.Array) -> jax.Array:
  """g(q) = (dP/dq)^T, eq. (22): (n,) [N m]."""
  zero = jnp.zeros_like(q)
  return inverse_dynamics(robot, q, zero, zero)


def coriolis_matrix(robot: RobotLike, q: jax.Array, qd: jax.Array) -> jax.Array:
  """Coriolis/centrifugal matrix in the Christoffel form of eq. (21).

  C_ij = 1/2 sum_k (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) qd_k, so that
  M' - 2C is skew-symmetric and C qd equals ``bias_forces - gravity_vector``.

  Args:
    robot: parameters.
    q, qd: (n,) joint angles and rates.

  Returns:
    C: (n, n).
  """
  dm = jax.jacfwd(mass_matrix, argnums=1)(as_arm(robot), q)  # dm[i, j, k] = dM_ij/dq_k
  return 0.5 * (jnp.einsum("ijk,k->ij", dm, qd) + jnp.einsum("ikj,k->ij", dm, qd)
                - jnp.einsum("jki,k->ij", dm, qd))


def forward_dynamics(robot: RobotLike, q: jax.Array, qd: jax.Array,
                     tau: jax.Array) -> jax.Array:
  """Joint accelerations under applied torques, eq. (3).

  Args:
    robot: parameters (a ``Robot`` or its ``Arm``).
    q, qd: (n,) joint angles and rates.
    tau: (n,) applied (actuator) torques.

  Returns:
    qdd: (n,) M^{-1} (tau - C qd - g).
  """
  with jax.named_scope("forward_dynamics"):
    arm = as_arm(robot)
    return cholesky_solve(mass_matrix(arm, q), tau - bias_forces(arm, q, qd))


def kinetic_energy(robot: RobotLike, q: jax.Array, qd: jax.Array) -> jax.Array:
  """1/2 qd^T M(q) qd: () [J]."""
  return 0.5 * qd @ mass_matrix(robot, q) @ qd


def potential_energy(robot: RobotLike, q: jax.Array) -> jax.Array:
  """Gravitational potential energy P(q) of eq. (22), zero at the base height: () [J]."""
  arm = as_arm(robot)
  rotation, position = joint_transforms(arm, q)
  rot, pos, height = jnp.eye(3, dtype=q.dtype), jnp.zeros(3, q.dtype), []
  for i in range(q.shape[-1]):
    pos = pos + rot @ position[i]
    rot = rot @ rotation[i]
    height.append(pos[2] + rot[2] @ arm.com[i])
  return arm.gravity * jnp.sum(arm.mass * jnp.stack(height))

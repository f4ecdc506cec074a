"""Rigid-body dynamics of a serial arm, eq. (1): M(q) q'' + C(q, q') q' + g(q) = tau.

The recursions are written once, on per-joint scalars
(``asmc_jax.dynamics.recursions``), and run on what ``prepare(robot)``
computed once per robot (``asmc_jax.dynamics.arm``). This module wraps them
for one robot and one state as (n,) arrays; ``vmap`` batches them. Every
function takes a ``Robot`` or its prepared ``Arm`` (prepare once when the
same robot is evaluated many times, as the rollout does).

* ``inverse_dynamics``: recursive Newton-Euler (RNEA).
* ``mass_matrix``: composite rigid body algorithm (CRBA), equal to eq. (20).
* ``gravity_vector``, ``bias_forces``: RNEA with q'' = 0 (and q' = 0), eq. (22).
* ``coriolis_matrix``: the Christoffel form of eq. (21), by differentiating the
  CRBA mass matrix; off the hot path, for analysis and tests.
* ``forward_dynamics``: M^{-1}(tau - C q' - g), eq. (3), by CRBA, RNEA and an
  unrolled Cholesky solve.
* kinematics (``joint_transforms``, ``link_frames``, ``tool_position``) and
  energies, as array code on a ``Robot``.
"""

from typing import Union

import jax
import jax.numpy as jnp

from asmc_jax.dynamics import recursions
from asmc_jax.dynamics.arm import Arm, as_arm, body_inertias, placements, prepare
from asmc_jax.dynamics.kinematics import joint_transforms, link_frames, tool_position
from asmc_jax.robot import Robot

__all__ = ["Arm", "prepare", "body_inertias", "inverse_dynamics", "mass_matrix",
           "bias_forces", "gravity_vector", "coriolis_matrix", "forward_dynamics",
           "joint_transforms", "link_frames", "tool_position", "kinetic_energy",
           "potential_energy"]

RobotLike = Union[Robot, Arm]


def _entries(x: jax.Array) -> list:
  return [x[i] for i in range(x.shape[-1])]


def inverse_dynamics(robot: RobotLike, q: jax.Array, qd: jax.Array,
                     qdd: jax.Array) -> jax.Array:
  """Joint torques for a motion, eq. (1), by recursive Newton-Euler.

  Args:
    robot: parameters (a ``Robot`` or its ``prepare``d ``Arm``).
    q, qd, qdd: (n,) joint angles, rates and accelerations.

  Returns:
    tau: (n,) M(q) qdd + C(q, qd) qd + g(q) [N m].
  """
  with jax.named_scope("rnea"):
    arm = as_arm(robot)
    joints = placements(arm, _entries(q))
    return jnp.stack(recursions.rnea(arm, joints, _entries(qd), _entries(qdd)))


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
    entries = recursions.crba(arm, placements(arm, _entries(q)))
    return jnp.stack([jnp.stack(row) for row in entries])


def bias_forces(robot: RobotLike, q: jax.Array, qd: jax.Array) -> jax.Array:
  """C(q, qd) qd + g(q), eqs. (21)-(22): (n,) [N m]."""
  arm = as_arm(robot)
  return jnp.stack(recursions.rnea(arm, placements(arm, _entries(q)), _entries(qd), None))


def gravity_vector(robot: RobotLike, q: jax.Array) -> jax.Array:
  """g(q) = (dP/dq)^T, eq. (22): (n,) [N m]."""
  return bias_forces(robot, q, jnp.zeros_like(q))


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
    qdd = recursions.forward_dynamics(as_arm(robot), _entries(q), _entries(qd), _entries(tau))
    return jnp.stack(qdd)


def kinetic_energy(robot: RobotLike, q: jax.Array, qd: jax.Array) -> jax.Array:
  """1/2 qd^T M(q) qd: () [J]."""
  return 0.5 * qd @ mass_matrix(robot, q) @ qd


def potential_energy(robot: Robot, q: jax.Array) -> jax.Array:
  """Gravitational potential energy P(q) of eq. (22), zero at the base height: () [J]."""
  rotations, positions = link_frames(robot, q)
  com_world = positions[1:] + jnp.einsum("nij,nj->ni", rotations[1:], robot.com)
  return robot.gravity * jnp.sum(robot.mass * com_world[:, 2])

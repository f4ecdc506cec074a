"""Kinematics of the standard-DH chain (Table 1) as array code (forward kinematics;
the joint placements of the recursions are ``dynamics.joint_transforms``).

Body frame ``B_i`` is DH frame ``i-1`` turned by ``Rz(q_i + theta_offset_i)``,
so every joint turns about the local ``z`` axis and DH frame ``i`` is
``B_i Tz(d_i) Tx(a_i) Rx(alpha_i)``.
"""

import jax
import jax.numpy as jnp

from asmc_jax.robot import Robot


def rot_x_rot_z(alpha: jax.Array, theta: jax.Array) -> jax.Array:
  """Rx(alpha) @ Rz(theta) for arrays of angles: (...,) -> (..., 3, 3)."""
  return twist_rot_z(jnp.cos(alpha), jnp.sin(alpha), theta)


def twist_rot_z(ca: jax.Array, sa: jax.Array, theta: jax.Array) -> jax.Array:
  """Rx(alpha) @ Rz(theta) from (cos alpha, sin alpha): (...,) -> (..., 3, 3)."""
  ct, st = jnp.cos(theta), jnp.sin(theta)
  zero = jnp.zeros_like(ct * ca)
  rows = [
      [ct, -st, zero],
      [ca * st, ca * ct, -sa],
      [sa * st, sa * ct, ca],
  ]
  rows = [[jnp.broadcast_to(x, zero.shape) for x in row] for row in rows]
  return jnp.stack([jnp.stack(row, -1) for row in rows], -2)


def parent_dh(x: jax.Array) -> jax.Array:
  """Shifts a per-link DH column so that entry i holds link i-1's (0 for i=0)."""
  return jnp.concatenate([jnp.zeros_like(x[:1]), x[:-1]])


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
  rz = rot_x_rot_z(jnp.zeros_like(theta), theta)
  fixed = rot_x_rot_z(robot.dh_alpha, jnp.zeros_like(theta))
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

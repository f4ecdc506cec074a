"""Kinematics of the standard-DH chain (Table 1) and of a ``SerialChain`` as array code
(forward kinematics; the joint placements of the recursions are
``dynamics.joint_transforms``).

Body frame ``B_i`` is DH frame ``i-1`` turned by ``Rz(q_i + theta_offset_i)``,
so every joint turns about the local ``z`` axis and DH frame ``i`` is
``B_i Tz(d_i) Tx(a_i) Rx(alpha_i)``.
"""

import jax
import jax.numpy as jnp

from asmc_jax.model.robot import Robot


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


def _chain_frames(chain, q: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Base, joint frames J_2..J_n and the tool of a ``SerialChain`` in the base frame."""
  rz = twist_rot_z(jnp.ones_like(q), jnp.zeros_like(q), q)
  rot, pos = jnp.eye(3, dtype=q.dtype), jnp.zeros(3, q.dtype)
  rotations, positions = [rot], [pos]
  n = q.shape[-1]
  for i in range(n):
    pos = pos + rot @ chain.translation[i]
    rot = rot @ chain.rotation[i] @ rz[i]
    if i:
      rotations.append(rot)
      positions.append(pos)
  rotations.append(rot @ chain.tool_rotation)
  positions.append(pos + rot @ chain.tool_translation)
  return jnp.stack(rotations), jnp.stack(positions)


def link_frames(robot, q: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Forward kinematics of n + 1 frames along the arm, in the base frame.

  For a ``Robot``: the DH frames 0..n. For a ``SerialChain``: the base, the
  joint frames J_2..J_n and the tool frame. Either way entry 0 is the base,
  entries 1..n-1 have their origins on joints 2..n, and entry n is the
  flange (tool).

  Args:
    robot: parameters (a ``Robot`` or a ``SerialChain``).
    q: (n,) joint angles.

  Returns:
    rotation: (n + 1, 3, 3) base_R_frame; entry 0 is the base.
    position: (n + 1, 3) frame origins [m]; entry n is the flange (tool).
  """
  if not isinstance(robot, Robot):
    return _chain_frames(robot, q)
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


def tool_position(robot, q: jax.Array) -> jax.Array:
  """Origin of the flange (the last DH frame, or a chain's tool frame) in the base: (3,) [m]."""
  return link_frames(robot, q)[1][-1]

"""The ``SerialChain`` of a standard-DH ``Robot``: the conversion between the two models."""

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.dynamics.arm import body_inertias
from asmc_jax.dynamics.kinematics import parent_dh
from asmc_jax.model.chain import SerialChain


def _rot_x(angle):
  c, s = jnp.cos(angle), jnp.sin(angle)
  one, zero = jnp.ones_like(c), jnp.zeros_like(c)
  return jnp.stack([jnp.stack([one, zero, zero], -1), jnp.stack([zero, c, -s], -1),
                    jnp.stack([zero, s, c], -1)], -2)


def _rot_z(angle):
  c, s = jnp.cos(angle), jnp.sin(angle)
  one, zero = jnp.ones_like(c), jnp.zeros_like(c)
  return jnp.stack([jnp.stack([c, -s, zero], -1), jnp.stack([s, c, zero], -1),
                    jnp.stack([zero, zero, one], -1)], -2)


def from_dh(robot) -> SerialChain:
  """The ``SerialChain`` of a standard-DH ``Robot`` (unbatched; ``vmap`` it for a batch).

  J_i is the DH body frame B_i of ``asmc_jax.dynamics`` (DH frame i-1 turned by
  Rz(theta_offset_i)): rotation_i = Rx(alpha_{i-1}) Rz(theta_offset_i),
  translation_i = (a_{i-1}, 0, d_{i-1}) (zero for i = 0), the inertias moved
  into J_i, and the tool frame the last DH frame, Tz(d_n) Tx(a_n) Rx(alpha_n).
  """
  twist = parent_dh(robot.dh_alpha)
  rotation = _rot_x(twist) @ _rot_z(robot.theta_offset)
  a, d = parent_dh(robot.dh_a), parent_dh(robot.dh_d)
  translation = jnp.stack([a, jnp.zeros_like(a), d], -1)
  mass, com, inertia = body_inertias(robot)
  tool_translation = jnp.stack([robot.dh_a[-1], jnp.zeros_like(robot.dh_a[-1]),
                                robot.dh_d[-1]])
  return SerialChain(rotation=rotation, translation=translation, mass=mass, com=com,
                     inertia=inertia, gravity=robot.gravity,
                     tool_rotation=_rot_x(robot.dh_alpha[-1]),
                     tool_translation=tool_translation)


def as_chain(robot) -> SerialChain:
  """``robot`` if it is a ``SerialChain``, else ``from_dh(robot)`` (batched or not)."""
  if isinstance(robot, SerialChain):
    return robot
  batch_ndim = np.ndim(robot.dh_d) - 1
  fn = from_dh
  for _ in range(batch_ndim):
    fn = jax.vmap(fn)
  return fn(robot)

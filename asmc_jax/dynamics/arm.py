"""``prepare(robot)``: what the recursions need that depends on the robot only.

As MJX's ``put_model`` does for a MuJoCo model, ``prepare`` computes once
per robot (not once per call of the dynamics) the joint-frame constants of
every link: the parent's DH twist as (cos, sin), its offsets (a, d), and the
link's mass, centroid and central inertia expressed in its joint frame B_i
(``body_inertias``). The result, an ``Arm``, is a pytree: batch it with
``vmap`` like a ``Robot``, or flatten it into the fused engine's per-rollout
columns.

``placements(arm, q)`` adds the joint angles: B_i in B_{i-1} is
Rx(alpha_{i-1}) Rz(q_i + theta_offset_i) with origin (a_{i-1}, 0, d_{i-1}).
The first joint has no parent link: its twist and offset are structural
zeros (``None``), so its rotations are one plane turn.
"""

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from asmc_jax.dynamics.kinematics import parent_dh, rot_x_rot_z
from asmc_jax.dynamics.vectors import sym_turn
from asmc_jax.robot import Robot


class Arm(NamedTuple):
  """A robot prepared for the recursions (``prepare``); n links.

  Leaves are arrays (``prepare``: per-link fields (n,), ``com`` (n, 3),
  ``inertia`` (n, 3, 3)) or nested tuples of scalars of the same layout (the
  fused engine's columns); the recursions read them by index only.

  Attributes:
    theta_offset: per joint, added to q_i [rad].
    cos_twist, sin_twist: per joint, cos and sin of the parent link's DH
      twist alpha_{i-1} (entry 0 unused).
    a, d: per joint, the parent link's DH length a_{i-1} and offset d_{i-1}
      [m] (entry 0 unused).
    mass: per link [kg].
    com: per link, the centroid in the joint frame B_i [m].
    inertia: per link, the inertia about the centroid in B_i axes [kg m^2].
    gravity: magnitude along -z of the base [m/s^2].
  """

  theta_offset: jax.Array
  cos_twist: jax.Array
  sin_twist: jax.Array
  a: jax.Array
  d: jax.Array
  mass: jax.Array
  com: jax.Array
  inertia: jax.Array
  gravity: jax.Array


def body_inertias(robot: Robot) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Link masses, centroids and central inertias expressed in body frames B_i.

  Returns:
    mass: (n,) [kg].
    com: (n, 3) centroid in B_i [m].
    inertia: (n, 3, 3) inertia about the centroid, B_i axes [kg m^2].
  """
  rot = rot_x_rot_z(robot.dh_alpha, jnp.zeros_like(robot.dh_alpha))
  offset = jnp.stack([robot.dh_a, jnp.zeros_like(robot.dh_a), robot.dh_d], -1)
  com = jnp.einsum("nij,nj->ni", rot, robot.com) + offset
  inertia = jnp.einsum("nij,njk,nlk->nil", rot, robot.inertia, rot)
  return robot.mass, com, inertia


def prepare(robot: Robot) -> Arm:
  """The ``Arm`` of one (unbatched) ``robot``; ``vmap`` it for a batch."""
  twist = parent_dh(robot.dh_alpha)
  mass, com, inertia = body_inertias(robot)
  return Arm(theta_offset=robot.theta_offset, cos_twist=jnp.cos(twist),
             sin_twist=jnp.sin(twist), a=parent_dh(robot.dh_a), d=parent_dh(robot.dh_d),
             mass=mass, com=com, inertia=inertia, gravity=robot.gravity)


def as_arm(robot) -> Arm:
  """``robot`` if it is an ``Arm``, else ``prepare(robot)``."""
  return robot if isinstance(robot, Arm) else prepare(robot)


class Placement(NamedTuple):
  """B_i in B_{i-1}: rotation Rx(alpha_{i-1}) Rz(theta_i), origin (a_{i-1}, 0, d_{i-1}).

  Twist and offset are None for the first joint (no parent link).
  """

  cos: jax.Array
  sin: jax.Array
  cos_twist: Optional[jax.Array]
  sin_twist: Optional[jax.Array]
  a: Optional[jax.Array]
  d: Optional[jax.Array]


def placements(arm: Arm, q) -> list[Placement]:
  """Every joint's ``Placement`` at the angles ``q`` (n scalars)."""
  out = []
  for i, qi in enumerate(q):
    theta = qi + arm.theta_offset[i]
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    if i == 0:
      out.append(Placement(cos, sin, None, None, None, None))
    else:
      out.append(Placement(cos, sin, arm.cos_twist[i], arm.sin_twist[i], arm.a[i], arm.d[i]))
  return out


def to_child(j: Placement, v):
  """R^T v."""
  x, y, z = v
  if j.cos_twist is not None:
    y, z = j.cos_twist * y + j.sin_twist * z, j.cos_twist * z - j.sin_twist * y
  return (j.cos * x + j.sin * y, j.cos * y - j.sin * x, z)


def to_parent(j: Placement, v):
  """R v."""
  x, y, z = v
  x, y = j.cos * x - j.sin * y, j.sin * x + j.cos * y
  if j.cos_twist is not None:
    y, z = j.cos_twist * y - j.sin_twist * z, j.sin_twist * y + j.cos_twist * z
  return (x, y, z)


def cross_offset(v, j: Placement):
  """v x p for p = (a, 0, d)."""
  return (v[1] * j.d, v[2] * j.a - v[0] * j.d, -v[1] * j.a)


def offset_cross(j: Placement, v):
  """p x v for p = (a, 0, d)."""
  return (-j.d * v[1], j.d * v[0] - j.a * v[2], j.a * v[1])


def sym_to_parent(j: Placement, m):
  """R S R^T for R = Rx(alpha) Rz(theta) and a symmetric 6-tuple S."""
  xx, yy, zz, xy, xz, yz = m
  xx, yy, xy, xz, yz = sym_turn(j.cos, j.sin, xz, yz, xx, yy, xy)
  if j.cos_twist is not None:
    yy, zz, yz, xy, xz = sym_turn(j.cos_twist, j.sin_twist, xy, xz, yy, zz, yz)
  return (xx, yy, zz, xy, xz, yz)

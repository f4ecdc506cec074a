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
from asmc_jax.model.chain import SerialChain
from asmc_jax.dynamics.vectors import sym_turn
from asmc_jax.model.robot import Robot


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


def prepare(robot):
  """The ``Arm`` of one (unbatched) ``Robot``, or the ``ChainArm`` of a ``SerialChain``.

  ``vmap`` it for a batch.
  """
  if isinstance(robot, SerialChain):
    return ChainArm(rotation=robot.rotation, translation=robot.translation, mass=robot.mass,
                    com=robot.com, inertia=robot.inertia, gravity=robot.gravity,
                    armature=robot.armature)
  twist = parent_dh(robot.dh_alpha)
  mass, com, inertia = body_inertias(robot)
  return Arm(theta_offset=robot.theta_offset, cos_twist=jnp.cos(twist),
             sin_twist=jnp.sin(twist), a=parent_dh(robot.dh_a), d=parent_dh(robot.dh_d),
             mass=mass, com=com, inertia=inertia, gravity=robot.gravity)


def as_arm(robot):
  """``robot`` if it is an ``Arm`` or a ``ChainArm``, else ``prepare(robot)``."""
  return robot if isinstance(robot, (Arm, ChainArm)) else prepare(robot)


class Placement(NamedTuple):
  """B_i in B_{i-1}: rotation Rx(alpha_{i-1}) Rz(theta_i), origin (a_{i-1}, 0, d_{i-1}).

  Twist and offset are None for the first joint (no parent link): its
  rotation is one plane turn about the base z. The methods are the joint
  transforms the recursions use, with the DH structural zeros written out.
  """

  cos: jax.Array
  sin: jax.Array
  cos_twist: Optional[jax.Array]
  sin_twist: Optional[jax.Array]
  a: Optional[jax.Array]
  d: Optional[jax.Array]

  def to_child(self, v):
    """R^T v."""
    x, y, z = v
    if self.cos_twist is not None:
      y, z = self.cos_twist * y + self.sin_twist * z, self.cos_twist * z - self.sin_twist * y
    return (self.cos * x + self.sin * y, self.cos * y - self.sin * x, z)

  def to_parent(self, v):
    """R v."""
    x, y, z = v
    x, y = self.cos * x - self.sin * y, self.sin * x + self.cos * y
    if self.cos_twist is not None:
      y, z = self.cos_twist * y - self.sin_twist * z, self.sin_twist * y + self.cos_twist * z
    return (x, y, z)

  def gravity_in_child(self, gravity):
    """The base's upward acceleration (0, 0, g) in B_1 (first joint only): unchanged."""
    zero = jnp.zeros_like(self.cos)
    return (zero, zero, gravity + zero)

  def cross_offset(self, v):
    """v x p for p = (a, 0, d)."""
    return (v[1] * self.d, v[2] * self.a - v[0] * self.d, -v[1] * self.a)

  def offset_cross(self, v):
    """p x v for p = (a, 0, d)."""
    return (-self.d * v[1], self.d * v[0] - self.a * v[2], self.a * v[1])

  def scaled_offset(self, m):
    """m p."""
    return (m * self.a, jnp.zeros_like(m), m * self.d)

  def inertia_shift(self, m, h):
    """m [p]^T[p] + 2 (p.h) I - h p^T - p h^T as a symmetric 6-tuple, p = (a, 0, d)."""
    a, d = self.a, self.d
    dot = a * h[0] + d * h[2]
    return (m * (d * d) + 2.0 * d * h[2], m * (a * a + d * d) + 2.0 * dot,
            m * (a * a) + 2.0 * a * h[0], -a * h[1], -m * (a * d) - (h[0] * d + a * h[2]),
            -h[1] * d)

  def sym_to_parent(self, m):
    """R S R^T for R = Rx(alpha) Rz(theta) and a symmetric 6-tuple S."""
    xx, yy, zz, xy, xz, yz = m
    xx, yy, xy, xz, yz = sym_turn(self.cos, self.sin, xz, yz, xx, yy, xy)
    if self.cos_twist is not None:
      yy, zz, yz, xy, xz = sym_turn(self.cos_twist, self.sin_twist, xy, xz, yy, zz, yz)
    return (xx, yy, zz, xy, xz, yz)


def _dh_placements(arm: Arm, q) -> list[Placement]:
  out = []
  for i, qi in enumerate(q):
    theta = qi + arm.theta_offset[i]
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    if i == 0:
      out.append(Placement(cos, sin, None, None, None, None))
    else:
      out.append(Placement(cos, sin, arm.cos_twist[i], arm.sin_twist[i], arm.a[i], arm.d[i]))
  return out


class ChainArm(NamedTuple):
  """A ``SerialChain`` prepared for the recursions: the fields they read.

  Leaves are arrays (per link: ``rotation`` (n, 3, 3), ``translation`` and
  ``com`` (n, 3), ``inertia`` (n, 3, 3), ``mass`` and ``armature`` (n,)) or nested
  tuples of scalars of the same layout (the fused engine's columns). See
  ``asmc_jax.model.chain.SerialChain`` for the frames.
  """

  rotation: jax.Array
  translation: jax.Array
  mass: jax.Array
  com: jax.Array
  inertia: jax.Array
  gravity: jax.Array
  armature: jax.Array


def armature_of(arm):
  """The (n,) armature of a prepared arm (a ``ChainArm``'s), or None (none: a chain
  without armature, a DH ``Arm``)."""
  return getattr(arm, "armature", None)


def _mul(a, b):
  """a b, where either factor may be a Python constant (0, 1, -1 fold away) and None is 0."""
  if a is None or b is None:
    return None
  for const, other in ((a, b), (b, a)):
    if isinstance(const, float):
      if const == 0.0:
        return None
      if const == 1.0:
        return other
      if const == -1.0:
        return -other
  return a * b


def _sum(*terms):
  """The sum of the terms that are not None (None if there are none)."""
  terms = [t for t in terms if t is not None]
  if not terms:
    return None
  total = terms[0]
  for t in terms[1:]:
    total = total + t
  return total


def _dot(coeffs, v):
  return _sum(*(_mul(c, x) for c, x in zip(coeffs, v)))


class ChainPlacement(NamedTuple):
  """J_i in J_{i-1}: rotation R0 Rz(q_i) for a fixed R0 (``R0[row][col]``), origin p.

  The same joint transforms as ``Placement``. Entries of R0 and p are
  scalars, or Python constants where the fused engine found them fixed across
  its batch (``asmc_jax.engines.fused.step.chain_structure``): 0 and +-1 fold away at
  trace time, as the DH ``Placement``'s structural zeros do.
  """

  cos: jax.Array
  sin: jax.Array
  fixed: tuple
  p: tuple

  def _vector(self, v):
    zero = jnp.zeros_like(self.cos)
    return tuple(zero if x is None else x + zero if isinstance(x, float) else x for x in v)

  def to_child(self, v):
    """R^T v = Rz^T (R0^T v)."""
    r = self.fixed
    x, y, z = self._vector([_dot((r[0][k], r[1][k], r[2][k]), v) for k in range(3)])
    return (self.cos * x + self.sin * y, self.cos * y - self.sin * x, z)

  def to_parent(self, v):
    """R v = R0 (Rz v)."""
    x, y, z = v
    turned = (self.cos * x - self.sin * y, self.sin * x + self.cos * y, z)
    return self._vector([_dot(row, turned) for row in self.fixed])

  def gravity_in_child(self, gravity):
    """The base's upward acceleration (0, 0, g) in J_1 (first joint only)."""
    return self.to_child((None, None, gravity))

  def cross_offset(self, v):
    """v x p."""
    p = self.p
    return self._vector([_sum(_mul(v[1], p[2]), _mul(-v[2], p[1])),
                         _sum(_mul(v[2], p[0]), _mul(-v[0], p[2])),
                         _sum(_mul(v[0], p[1]), _mul(-v[1], p[0]))])

  def offset_cross(self, v):
    """p x v."""
    p = self.p
    return self._vector([_sum(_mul(p[1], v[2]), _mul(p[2], -v[1])),
                         _sum(_mul(p[2], v[0]), _mul(p[0], -v[2])),
                         _sum(_mul(p[0], v[1]), _mul(p[1], -v[0]))])

  def scaled_offset(self, m):
    """m p."""
    return self._vector([_mul(m, x) for x in self.p])

  def inertia_shift(self, m, h):
    """m [p]^T[p] + 2 (p.h) I - h p^T - p h^T as a symmetric 6-tuple."""
    x, y, z = self.p
    sq = lambda u, w: _sum(_mul(u, u), _mul(w, w))
    diag = lambda u, w, hu, hw: _sum(_mul(m, sq(u, w)), _mul(2.0, _mul(hu, u)),
                                     _mul(2.0, _mul(hw, w)))
    off = lambda u, w, hu, hw: _sum(_mul(-m, _mul(u, w)), _mul(-hu, w), _mul(-hw, u))
    return self._vector([diag(y, z, h[1], h[2]), diag(x, z, h[0], h[2]),
                         diag(x, y, h[0], h[1]), off(x, y, h[0], h[1]),
                         off(x, z, h[0], h[2]), off(y, z, h[1], h[2])])

  def sym_to_parent(self, m):
    """R S R^T for R = R0 Rz(theta) and a symmetric 6-tuple S."""
    xx, yy, zz, xy, xz, yz = m
    xx, yy, xy, xz, yz = sym_turn(self.cos, self.sin, xz, yz, xx, yy, xy)
    full = ((xx, xy, xz), (xy, yy, yz), (xz, yz, zz))
    r = self.fixed
    rs = [[_dot(full[k], r[row]) for k in range(3)] for row in range(3)]  # rows of R0 S
    entry = lambda i, j: _dot(r[j], rs[i])
    return self._vector([entry(0, 0), entry(1, 1), entry(2, 2), entry(0, 1), entry(0, 2),
                         entry(1, 2)])


def _chain_placements(arm: ChainArm, q) -> list[ChainPlacement]:
  out = []
  for i, qi in enumerate(q):
    fixed = tuple(tuple(arm.rotation[i][r][c] for c in range(3)) for r in range(3))
    p = tuple(arm.translation[i][k] for k in range(3))
    out.append(ChainPlacement(jnp.cos(qi), jnp.sin(qi), fixed, p))
  return out


def placements(arm, q) -> list:
  """Every joint's placement (``Placement`` or ``ChainPlacement``) at the angles ``q`` (n scalars)."""
  if isinstance(arm, ChainArm):
    return _chain_placements(arm, q)
  return _dh_placements(arm, q)

"""Per-joint vectors and 3-vector algebra on scalars, for the recursions.

A "scalar" here is a 0-d array or an array of one shape shared by every
entry (one value per rollout in the fused engine), so the same code runs
under ``vmap`` and inside a GPU kernel. 3-vectors are 3-tuples of scalars;
symmetric 3 x 3 matrices are 6-tuples (xx, yy, zz, xy, xz, yz).
"""

import jax


@jax.tree_util.register_pytree_node_class
class JointVector(tuple):
  """A tuple of n per-joint scalars with elementwise +, -, * and /.

  Lets the array-generic integrators of ``asmc_jax.control.integrators`` run on
  per-joint scalars unchanged.
  """

  def _map(self, other, op):
    if isinstance(other, JointVector):
      return JointVector(op(a, b) for a, b in zip(self, other))
    return JointVector(op(a, other) for a in self)

  def __add__(self, other):
    return self._map(other, lambda a, b: a + b)

  __radd__ = __add__

  def __sub__(self, other):
    return self._map(other, lambda a, b: a - b)

  def __rsub__(self, other):
    return self._map(other, lambda a, b: b - a)

  def __mul__(self, other):
    return self._map(other, lambda a, b: a * b)

  __rmul__ = __mul__

  def __truediv__(self, other):
    return self._map(other, lambda a, b: a / b)

  def __neg__(self):
    return JointVector(-a for a in self)

  def tree_flatten(self):
    return tuple(self), None

  @classmethod
  def tree_unflatten(cls, _, children):
    return cls(children)


def add(u, v):
  return (u[0] + v[0], u[1] + v[1], u[2] + v[2])


def scale(s, v):
  return (s * v[0], s * v[1], s * v[2])


def cross(u, v):
  return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def mat_vec(m, v):
  """m v for a 3 x 3 ``m`` indexed ``m[row][column]``."""
  return tuple(m[k][0] * v[0] + m[k][1] * v[1] + m[k][2] * v[2] for k in range(3))


def sym_turn(c, s, a_, b_, aa, bb, ab):
  """A plane rotation (c, s) of a symmetric matrix: in-plane aa, bb, ab; couplings a_, b_."""
  cc, ss, cs = c * c, s * s, c * s
  return (cc * aa - 2.0 * cs * ab + ss * bb, ss * aa + 2.0 * cs * ab + cc * bb,
          cs * (aa - bb) + (cc - ss) * ab, c * a_ - s * b_, s * a_ + c * b_)

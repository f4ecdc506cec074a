"""Robot parameters: a pytree of the standard DH table and the link inertias.

The parameter set is a ``NamedTuple`` of arrays, so ``jit``, ``vmap`` and
``grad`` accept it and any field can be batched with an ``in_axes`` pytree.

Conventions (paper, Sec. 4, Table 1 and eq. (23)):
  * standard Denavit-Hartenberg: frame ``i`` is frame ``i-1`` moved by
    ``Rz(q_i + theta_offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``;
  * link ``i`` is rigidly attached to frame ``i``; its centroid ``com[i]`` and
    its inertia tensor about the centroid ``inertia[i]`` are expressed in axes
    parallel to frame ``i``;
  * gravity acts along ``-z`` of the base frame.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.model import paper

NUM_JOINTS = paper.NUM_JOINTS
GRAVITY = paper.GRAVITY

# Fields scaled by a "parameter error" unless the caller names others.
INERTIAL_FIELDS = ("mass", "com", "inertia")
KINEMATIC_FIELDS = ("dh_d", "dh_a")
PERTURBABLE_FIELDS = INERTIAL_FIELDS + KINEMATIC_FIELDS


class Robot(NamedTuple):
  """Rigid-body parameters of a serial robot with revolute joints.

  Attributes:
    dh_d: (n,) DH offsets along z_{i-1} [m].
    dh_a: (n,) DH lengths along x_i [m].
    dh_alpha: (n,) DH twists about x_i [rad].
    theta_offset: (n,) constant added to q_i to give the DH angle [rad].
    mass: (n,) link masses [kg].
    com: (n, 3) link centroids in link frames [m].
    inertia: (n, 3, 3) inertia tensors about the centroid, link axes [kg m^2].
    gravity: () magnitude of gravity along -z of the base [m/s^2].
  """

  dh_d: jax.Array
  dh_a: jax.Array
  dh_alpha: jax.Array
  theta_offset: jax.Array
  mass: jax.Array
  com: jax.Array
  inertia: jax.Array
  gravity: jax.Array

  @property
  def num_joints(self) -> int:
    return self.dh_d.shape[-1]


# Dimensions of each field of one (unbatched) robot; a batch adds a leading axis.
UNBATCHED_NDIM = Robot(dh_d=1, dh_a=1, dh_alpha=1, theta_offset=1, mass=1, com=2, inertia=3,
                       gravity=0)


def irb120(dtype=None) -> Robot:
  """The nominal ABB IRB 120 of the paper: Table 1 and eq. (23), g = 9.807.

  The base mass m_0 = 8.659 kg plays no role in fixed-base dynamics and is
  not stored.

  Args:
    dtype: floating dtype of the leaves; defaults to JAX's default float.

  Returns:
    the nominal ``Robot``.
  """
  inertia = np.zeros((NUM_JOINTS, 3, 3))
  inertia[0] = np.diag([19.699, 14.484, 19.952]) * 1e-3
  inertia[1] = np.diag([35.942, 83.522, 57.569]) * 1e-3
  inertia[2] = np.array([[17.562, 0.0, -1.993],
                         [0.0, 23.140, 0.0],
                         [-1.993, 0.0, 11.589]]) * 1e-3
  inertia[3] = np.diag([7.247, 3.919, 5.551]) * 1e-3
  inertia[4] = np.diag([1.120, 1.227, 0.559]) * 1e-3
  inertia[5] = np.diag([2.347, 2.347, 4.123]) * 1e-6
  half_pi = np.pi / 2
  params = dict(
      dh_d=[0.29, 0.0, 0.0, 0.302, 0.0, 0.072],
      dh_a=[0.0, 0.27, 0.07, 0.0, 0.0, 0.0],
      dh_alpha=[-half_pi, 0.0, -half_pi, half_pi, -half_pi, 0.0],
      theta_offset=[0.0, -half_pi, 0.0, 0.0, 0.0, 0.0],
      mass=[4.248, 5.412, 4.077, 1.832, 0.755, 0.019],
      com=np.array([[0.0, 54.0, 0.0],
                    [-169.0, 0.0, 0.0],
                    [-12.0, 0.0, 23.0],
                    [0.0, -7.0, 0.0],
                    [0.0, 0.0, 0.0],
                    [0.0, 0.0, -7.0]]) * 1e-3,
      inertia=inertia,
      gravity=GRAVITY,
  )
  dtype = dtype or jnp.zeros(()).dtype
  return Robot(**{k: jnp.asarray(v, dtype=dtype) for k, v in params.items()})


def astype(robot: Robot, dtype) -> Robot:
  """Casts every leaf of ``robot`` to ``dtype``."""
  return jax.tree.map(lambda x: jnp.asarray(x, dtype), robot)

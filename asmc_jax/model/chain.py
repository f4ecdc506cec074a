"""A general serial chain of revolute joints: the robot model of any arm.

Standard DH (``asmc_jax.model.robot.Robot``, Table 1 of the paper) cannot express
every arm: joint axes off the DH z, offsets in all three directions, a fixed
tool frame. A ``SerialChain`` can. Each joint i has a frame J_i whose z axis
is the joint axis; at q_i = 0, J_i sits in J_{i-1} (the base for i = 0) at a
fixed rotation and translation, and the joint turns J_i about its own z:

  J_{i-1}_T_{J_i}(q_i) = (rotation_i, translation_i) Rz(q_i).

Link i (the body moved by joint i) has its mass, centroid and central
inertia expressed in J_i; gravity acts along -z of the base; the tool (flange)
is a fixed frame in J_n. This is Pinocchio's ``Model`` for a chain of
revolute joints (``jointPlacements``, ``inertias``) and MuJoCo's bodies with
one hinge each, once every joint axis is turned onto z.

``asmc_jax.dynamics.dh.from_dh(robot)`` gives the chain of a DH ``Robot`` (same dynamics: tests
hold them equal to 1e-12); ``asmc_jax.io.loaders`` builds one from MJCF or URDF.
Every function of ``asmc_jax.dynamics`` and every engine takes a ``Robot`` or
a ``SerialChain``.
"""

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.model import paper


class SerialChain(NamedTuple):
  """Rigid-body parameters of a serial chain of n revolute joints.

  Attributes:
    rotation: (n, 3, 3) J_{i-1}_R_{J_i} at q_i = 0 (J_{-1} is the base).
    translation: (n, 3) origin of J_i in J_{i-1} [m].
    mass: (n,) link masses [kg].
    com: (n, 3) link centroids in J_i [m].
    inertia: (n, 3, 3) inertia tensors about the centroid, J_i axes [kg m^2].
    gravity: () magnitude of gravity along -z of the base [m/s^2].
    tool_rotation: (3, 3) J_n_R_tool.
    tool_translation: (3,) origin of the tool frame in J_n [m].
    armature: (n,) rotor inertia reflected at each joint (MuJoCo's ``armature``),
      added to M(q)'s diagonal [kg m^2]; None (a file without armature, a DH robot's
      chain): none, and no engine computes with it.
  """

  rotation: jax.Array
  translation: jax.Array
  mass: jax.Array
  com: jax.Array
  inertia: jax.Array
  gravity: jax.Array
  tool_rotation: jax.Array
  tool_translation: jax.Array
  armature: Optional[jax.Array] = None

  @property
  def num_joints(self) -> int:
    return self.mass.shape[-1]


# Dimensions of each field of one (unbatched) chain; a batch adds a leading axis.
UNBATCHED_NDIM = SerialChain(rotation=3, translation=2, mass=1, com=2, inertia=3, gravity=0,
                             tool_rotation=2, tool_translation=1, armature=1)

# Fields a parameter error may scale (``asmc_jax.model.parameters.scale_parameters``).
# The rotors' armature is not among them: the plant keeps the file's (the paper's error
# is on the links' parameters).
INERTIAL_FIELDS = ("mass", "com", "inertia")
KINEMATIC_FIELDS = ("translation", "tool_translation")
PERTURBABLE_FIELDS = INERTIAL_FIELDS + KINEMATIC_FIELDS


def chain(rotation, translation, mass, com, inertia, gravity=paper.GRAVITY,
          tool_rotation=None, tool_translation=None, armature=None,
          dtype=None) -> SerialChain:
  """A ``SerialChain`` from array-likes, cast to ``dtype`` (JAX's default float).

  The tool frame defaults to J_n itself; no armature (None) to none.
  """
  dtype = dtype or jnp.zeros(()).dtype
  tool_rotation = np.eye(3) if tool_rotation is None else tool_rotation
  tool_translation = np.zeros(3) if tool_translation is None else tool_translation
  fields = dict(rotation=rotation, translation=translation, mass=mass, com=com,
                inertia=inertia, gravity=gravity, tool_rotation=tool_rotation,
                tool_translation=tool_translation, armature=armature)
  return SerialChain(**{k: None if v is None else jnp.asarray(v, dtype)
                        for k, v in fields.items()})

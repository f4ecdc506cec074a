"""Export of a ``Robot`` or a ``SerialChain`` to Pinocchio (``pin``), the independent
reference of the tests.

Pinocchio is optional: it is imported only when this function is called.
"""

import numpy as np

from asmc_jax.model.chain import SerialChain


def _from_chain(pin, chain: SerialChain):
  """Joint i placed at (rotation_i, translation_i) in joint i-1, link i's inertia in J_i."""
  arr = lambda x: np.asarray(x, dtype=float)
  model = pin.Model()
  model.gravity.linear = np.array([0.0, 0.0, -float(chain.gravity)])
  parent = 0
  for i in range(chain.num_joints):
    placement = pin.SE3(arr(chain.rotation[i]), arr(chain.translation[i]))
    joint = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint{i + 1}")
    inertia = pin.Inertia(float(chain.mass[i]), arr(chain.com[i]), arr(chain.inertia[i]))
    model.appendBodyToJoint(joint, inertia, pin.SE3.Identity())
    parent = joint
  tool = pin.SE3(arr(chain.tool_rotation), arr(chain.tool_translation))
  model.addFrame(pin.Frame("tool", parent, 0, tool, pin.FrameType.OP_FRAME))
  if chain.armature is not None:
    model.armature = arr(chain.armature)
  return model


def to_pinocchio(robot):
  """Builds a ``pinocchio.Model`` of ``robot`` (unbatched), gravity along -z.

  For a ``Robot``: joint i sits at DH frame i-1 turned by theta_offset_i and
  rotates about its local z axis; link i's inertia is placed at DH frame i,
  i.e. at Tz(d_i) Tx(a_i) Rx(alpha_i) from the joint; frame ``link{i}`` is
  DH frame i. For a ``SerialChain``: joint i (``pin.JointModelRZ``) is placed
  at (rotation_i, translation_i) in joint i-1 and carries link i's inertia as
  given in J_i. Either way the frame ``tool`` is the flange (tool) frame.
  """
  import pinocchio as pin  # pylint: disable=import-outside-toplevel

  if isinstance(robot, SerialChain):
    return _from_chain(pin, robot)
  arr = lambda x: np.asarray(x, dtype=float)
  model = pin.Model()
  model.gravity.linear = np.array([0.0, 0.0, -float(robot.gravity)])
  parent = 0
  previous = pin.SE3.Identity()
  link = previous
  for i in range(robot.num_joints):
    placement = previous * pin.SE3(pin.utils.rotate("z", float(robot.theta_offset[i])),
                                   np.zeros(3))
    joint = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint{i + 1}")
    link = pin.SE3(pin.utils.rotate("x", float(robot.dh_alpha[i])),
                   np.array([float(robot.dh_a[i]), 0.0, float(robot.dh_d[i])]))
    inertia = pin.Inertia(float(robot.mass[i]), arr(robot.com[i]), arr(robot.inertia[i]))
    model.appendBodyToJoint(joint, link.act(inertia), pin.SE3.Identity())
    model.addFrame(pin.Frame(f"link{i + 1}", joint, 0, link, pin.FrameType.OP_FRAME))
    previous = link
    parent = joint
  model.addFrame(pin.Frame("tool", parent, 0, link, pin.FrameType.OP_FRAME))
  return model

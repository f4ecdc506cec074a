"""Export of a ``Robot`` to Pinocchio (``pin``), the independent reference of the tests.

Pinocchio is optional: it is imported only when this function is called.
"""

import numpy as np

from asmc_jax.robot import Robot


def to_pinocchio(robot: Robot):
  """Builds a ``pinocchio.Model`` of ``robot`` (unbatched), gravity along -z.

  Joint i sits at DH frame i-1 turned by theta_offset_i and rotates about its
  local z axis; link i's inertia is placed at DH frame i, i.e. at
  Tz(d_i) Tx(a_i) Rx(alpha_i) from the joint.
  """
  import pinocchio as pin  # pylint: disable=import-outside-toplevel

  arr = lambda x: np.asarray(x, dtype=float)
  model = pin.Model()
  model.gravity.linear = np.array([0.0, 0.0, -float(robot.gravity)])
  parent = 0
  previous = pin.SE3.Identity()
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
  return model

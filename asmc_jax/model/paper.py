"""The paper's constants, in one place: its case study (Sec. 4) and its gains.

Plain Python numbers (no JAX), so that specs, the CLI and the docs can read
them without starting JAX. The robot itself (Table 1, eq. (23)) is
``asmc_jax.model.robot.irb120``.
"""

import math

NUM_JOINTS = 6
GRAVITY = 9.807  # m/s^2, eq. (22)

# Sec. 4: a 1 ms control and plant step over 4 s, claims judged after 1 s.
DT = 1e-3
HORIZON = 4.0
TRANSIENT = 1.0

# The plant's inertial parameters (masses, centroids, inertia tensors) are 10 %
# above the controller's nominal model.
PLANT_ERROR = 0.1
PLANT_SCALE = 1.0 + PLANT_ERROR

# Gains of Sec. 4: A = alpha I, boundary layer a of eq. (27), K = k I of
# eq. (25) (SMC), delta of eq. (11) (ASMC, psi_hat(0) = 0).
ALPHA = 15.0
BOUNDARY = 0.2
K = 30.0
DELTA = 300.0

# Eq. (24): q_d = amplitude sin(pi t), per joint.
REFERENCE_AMPLITUDE = (2.0, 1.5, 1.0, 2.5, 2.0, 3.0)
REFERENCE_OMEGA = math.pi
# Another arm's reference (``trajectory.range_reference``; the paper is silent):
# about the middle of each joint's range, with an amplitude of this share of
# the half-range, at most the largest amplitude of eq. (24).
RANGE_FRACTION = 0.5
MAX_AMPLITUDE = max(REFERENCE_AMPLITUDE)
# The range an unlimited joint is given for that reference [rad]: one turn, so its
# amplitude is RANGE_FRACTION * pi = 1.57 rad (peak speed 4.93 rad/s at
# REFERENCE_OMEGA), not MAX_AMPLITUDE.
UNLIMITED_RANGE = (-math.pi, math.pi)

# The fault cases of Sec. 4, phi of eq. (2), in the paper's order.
CASE_PHI = {
    "normal": (1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
    "case1": (0.9, 0.9, 0.9, 0.9, 0.9, 0.9),
    "case2": (0.5, 0.8, 0.8, 0.5, 0.5, 0.5),
}
CASES = tuple(CASE_PHI)


def case_phi(case: str, num_joints: int = NUM_JOINTS) -> tuple[float, ...]:
  """phi of a fault case for an arm of ``num_joints`` joints.

  Six joints: the paper's ``CASE_PHI``. Other arms (the paper is silent):
  normal and case 1 are uniform (1 and 0.9); case 2 keeps the paper's
  pattern by joint role, 20 % loss on joints 2 and 3 (shoulder and elbow) and
  50 % on joint 1 and every joint from 4 on (the wrist).
  """
  if case not in CASE_PHI:
    raise ValueError(f"case={case!r} is not allowed; choose one of {CASES}")
  if num_joints == NUM_JOINTS:
    return CASE_PHI[case]
  if case != "case2":
    return (CASE_PHI[case][0],) * num_joints
  return tuple(0.8 if i in (1, 2) else 0.5 for i in range(num_joints))
# The paper's figures of each case: responses, errors, SMC torques, ASMC torques.
CASE_FIGURES = {"normal": (2, 3, None, None), "case1": (4, 5, 6, 7), "case2": (8, 9, 10, 11)}
CASE_TITLES = {
    "normal": "normal case (no fault)",
    "case1": "case 1: 10% torque loss in all actuators",
    "case2": "case 2: 50% loss in actuators 1, 4, 5, 6 and 20% in 2, 3",
}


def case_title(case: str, num_joints: int = NUM_JOINTS) -> str:
  """``CASE_TITLES[case]``, its actuators those of ``case_phi(case, num_joints)``."""
  if case not in CASE_TITLES:
    raise ValueError(f"case={case!r} is not allowed; choose one of {CASES}")
  if num_joints == NUM_JOINTS or case != "case2":
    return CASE_TITLES[case]
  phi = case_phi(case, num_joints)
  parts = []
  for loss, value in (("50%", 0.5), ("20%", 0.8)):
    joints = ", ".join(str(i + 1) for i, p in enumerate(phi) if p == value)
    if joints:
      parts.append(f"{loss} {'in' if parts else 'loss in actuators'} {joints}")
  return "case 2: " + " and ".join(parts)

# The paper's claim for ASMC in case 2: every joint's error stays within
# +-0.005 rad (after the transient).
TRACKING_BAND = 0.005

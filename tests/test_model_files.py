"""The robot model files shipped in ``asmc_jax/models``: UR5e (MJCF) and Panda (URDF).

Two kinds of check, in float64 at a few random states:

* MuJoCo C and Pinocchio, each parsing the SAME file, agree on the mass matrix
  (``mj_mulM`` columns vs ``pin.crba``) and the bias forces (``qfrc_bias`` vs
  ``pin.rnea(q, v, 0)``): both parsers read the frames and inertials alike.
* The file holds the published parameters: the models parsed from it match models
  assembled here, independently of the file, from the published numbers (UR5e: the
  standard-DH ``asmc_jax.Robot`` and ``asmc_jax.dynamics``; Panda: a Pinocchio
  model built from Franka's modified-DH table and Gaz et al. 2019, Tables VIII/IX).
  A wrong centre of mass, mass, tensor or joint placement in a file fails these.

The sources of the numbers are cited in the files' header comments.
"""

import pathlib

import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax
from asmc_jax import dynamics
from asmc_jax.dynamics import kinematics
from asmc_jax.model.robot import Robot
from helpers import mujoco_mass_and_bias

mujoco = pytest.importorskip("mujoco")
pin = pytest.importorskip("pinocchio")

MODELS = pathlib.Path(asmc_jax.__file__).parent / "data" / "robots"
UR5E = MODELS / "ur5e.xml"
PANDA = MODELS / "panda.urdf"
GRAVITY = np.array([0.0, 0.0, -9.81])  # both files; MuJoCo's URDF default, Pinocchio's default
NUM_STATES = 5
TOL = dict(rtol=1e-10, atol=1e-10)
HALF_PI = np.pi / 2

UR5E_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")


def _tensor(ixx, ixy, ixz, iyy, iyz, izz):
  return [[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]]


def ur5e_robot() -> Robot:
  """UR5e from Universal Robots' DH page; tensors of ur_description (centroidal, DH axes)."""
  return Robot(
      dh_d=jnp.array([0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]),
      dh_a=jnp.array([0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]),
      dh_alpha=jnp.array([HALF_PI, 0.0, 0.0, HALF_PI, -HALF_PI, 0.0]),
      theta_offset=jnp.zeros(6),
      mass=jnp.array([3.761, 8.058, 2.846, 1.37, 1.3, 0.365]),
      com=jnp.array([[0.0, -0.02561, 0.00193], [0.2125, 0.0, 0.11336], [0.15, 0.0, 0.0265],
                     [0.0, -0.0018, 0.01634], [0.0, 0.0018, 0.01634], [0.0, 0.0, -0.001159]]),
      inertia=jnp.array([
          _tensor(0.00700210, 0.00000073, -0.00001053, 0.00648091, 0.00049994, 0.00657286),
          _tensor(0.01505885, -0.00005400, 0.00000563, 0.33388086, -0.00000181, 0.33247207),
          _tensor(0.00399632, -0.00001365, 0.00137272, 0.07879254, -0.00000660, 0.07848510),
          _tensor(0.00165491, -0.00000282, -0.00000438, 0.00135962, 0.00010157, 0.00126279),
          _tensor(0.00135617, -0.00000274, 0.00000444, 0.00127827, -0.00005048, 0.00096614),
          _tensor(0.00018694, 0.00000006, -0.00000017, 0.00018908, -0.00000092, 0.00025756),
      ]),
      gravity=jnp.array(9.81),
  )


# Panda: Franka's modified (Craig) DH table; the 8th row is the fixed flange.
PANDA_MDH_A = [0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088, 0.0]
PANDA_MDH_D = [0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0, 0.107]
PANDA_MDH_ALPHA = [0.0, -HALF_PI, HALF_PI, HALF_PI, -HALF_PI, HALF_PI, HALF_PI, 0.0]
# Gaz et al. 2019, supplementary Tables VIII and IX (feasible parameters p^); c1z "don't care" = 0.
PANDA_MASS = [4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 7.35522e-01]
PANDA_COM = [(3.875e-03, 2.081e-03, 0.0), (-3.141e-03, -2.872e-02, 3.495e-03),
             (2.7518e-02, 3.9252e-02, -6.6502e-02), (-5.317e-02, 1.04419e-01, 2.7454e-02),
             (-1.1953e-02, 4.1065e-02, -3.8437e-02), (6.0149e-02, -1.4117e-02, -1.0517e-02),
             (1.0517e-02, -4.252e-03, 6.1597e-02)]
PANDA_INERTIA = [  # ixx, ixy, ixz, iyy, iyz, izz about the centre of mass, link axes
    (7.0337e-01, -1.3900e-04, 6.7720e-03, 7.0661e-01, 1.9169e-02, 9.1170e-03),
    (7.9620e-03, -3.9250e-03, 1.0254e-02, 2.8110e-02, 7.0400e-04, 2.5995e-02),
    (3.7242e-02, -4.7610e-03, -1.1396e-02, 3.6155e-02, -1.2805e-02, 1.0830e-02),
    (2.5853e-02, 7.7960e-03, -1.3320e-03, 1.9552e-02, 8.6410e-03, 2.8323e-02),
    (3.5549e-02, -2.1170e-03, -4.0370e-03, 2.9474e-02, 2.2900e-04, 8.6270e-03),
    (1.9640e-03, 1.0900e-04, -1.1580e-03, 4.3540e-03, 3.4100e-04, 5.4330e-03),
    (1.2516e-02, -4.2800e-04, -1.1960e-03, 1.0027e-02, -7.4100e-04, 4.8150e-03),
]
PANDA_LOWER = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
PANDA_UPPER = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]


def _mdh(a, alpha, d):
  """Craig's link transform Rx(alpha) Tx(a) (then Rz(q) Tz(d), d applied here)."""
  return (pin.SE3(pin.utils.rotate("x", alpha), np.zeros(3))
          * pin.SE3(np.eye(3), np.array([a, 0.0, d])))


def panda_reference():
  """A Pinocchio model of the Panda assembled from the published tables, not the file."""
  model = pin.Model()
  model.gravity.linear = GRAVITY
  parent = 0
  for i in range(7):
    joint = model.addJoint(parent, pin.JointModelRZ(),
                           _mdh(PANDA_MDH_A[i], PANDA_MDH_ALPHA[i], PANDA_MDH_D[i]), f"j{i + 1}")
    inertia = np.array(_tensor(*PANDA_INERTIA[i]))
    model.appendBodyToJoint(joint, pin.Inertia(PANDA_MASS[i], np.array(PANDA_COM[i]), inertia),
                            pin.SE3.Identity())
    parent = joint
  model.addFrame(pin.Frame("flange", parent, 0,
                           _mdh(PANDA_MDH_A[7], PANDA_MDH_ALPHA[7], PANDA_MDH_D[7]),
                           pin.FrameType.OP_FRAME))
  return model


def _states(n, seed):
  rng = np.random.default_rng(seed)
  return [(rng.uniform(-np.pi, np.pi, n), rng.uniform(-2.0, 2.0, n)) for _ in range(NUM_STATES)]


def _mujoco_model(path):
  return mujoco.MjModel.from_xml_path(str(path))


def _pinocchio_model(path):
  model = pin.buildModelFromMJCF(str(path)) if path.suffix == ".xml" else (
      pin.buildModelFromUrdf(str(path)))
  model.gravity.linear = GRAVITY
  return model


def _mujoco_dynamics(model, data, q, v):
  """Dense M (columns of mj_mulM, any MuJoCo version) and qfrc_bias at (q, v)."""
  return mujoco_mass_and_bias(mujoco, model, data, q, v)


def _pinocchio_dynamics(model, data, q, v):
  mass = pin.crba(model, data, q)
  mass = np.triu(mass) + np.triu(mass, 1).T  # crba fills the upper triangle
  return mass, pin.rnea(model, data, q, v, np.zeros(model.nv)).copy()


FILES = [pytest.param(UR5E, 6, id="ur5e"), pytest.param(PANDA, 7, id="panda")]


@pytest.mark.parametrize("path, num_joints", FILES)
def test_file_loads_with_revolute_joints(path, num_joints):
  mj = _mujoco_model(path)
  assert (mj.nq, mj.nv, mj.njnt) == (num_joints,) * 3
  np.testing.assert_array_equal(mj.jnt_type, mujoco.mjtJoint.mjJNT_HINGE)
  np.testing.assert_array_equal(mj.dof_damping, 0.0)
  np.testing.assert_array_equal(mj.dof_armature, 0.0)
  np.testing.assert_array_equal(mj.dof_frictionloss, 0.0)
  np.testing.assert_allclose(mj.opt.gravity, GRAVITY, rtol=0, atol=0)
  assert mj.jnt_limited.all()
  model = _pinocchio_model(path)
  assert (model.nq, model.nv) == (num_joints, num_joints)
  assert all(j.shortname() == "JointModelRZ" for j in model.joints[1:])


def test_ur5e_names_ranges_and_tool_site():
  mj = _mujoco_model(UR5E)
  assert tuple(mj.joint(i).name for i in range(mj.njnt)) == UR5E_JOINTS
  np.testing.assert_array_equal(mj.jnt_range, [[-2 * np.pi, 2 * np.pi]] * 6)
  assert mj.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT  # ranges never act
  assert mj.site("tool").bodyid[0] == mj.nbody - 1
  np.testing.assert_array_equal(mj.geom_contype, 0)
  np.testing.assert_array_equal(mj.body_mass[1:], ur5e_robot().mass)  # geoms add no mass


def test_panda_names_limits_and_flange():
  mj = _mujoco_model(PANDA)
  assert tuple(mj.joint(i).name for i in range(mj.njnt)) == tuple(
      f"panda_joint{i}" for i in range(1, 8))
  np.testing.assert_array_equal(mj.jnt_range, np.stack([PANDA_LOWER, PANDA_UPPER], -1))
  model = _pinocchio_model(PANDA)
  assert model.existFrame("panda_link8")
  frame = model.frames[model.getFrameId("panda_link8")]
  assert frame.parentJoint == 7
  np.testing.assert_allclose(frame.placement.translation, [0.0, 0.0, 0.107], rtol=0, atol=1e-15)
  np.testing.assert_allclose(frame.placement.rotation, np.eye(3), rtol=0, atol=1e-15)


@pytest.mark.parametrize("path, num_joints", FILES)
def test_mujoco_and_pinocchio_agree_on_the_same_file(path, num_joints):
  mj = _mujoco_model(path)
  mj_data = mujoco.MjData(mj)
  model = _pinocchio_model(path)
  data = model.createData()
  for q, v in _states(num_joints, seed=num_joints):
    mass_mj, bias_mj = _mujoco_dynamics(mj, mj_data, q, v)
    mass_pin, bias_pin = _pinocchio_dynamics(model, data, q, v)
    np.testing.assert_allclose(mass_mj, mass_pin, **TOL)
    np.testing.assert_allclose(bias_mj, bias_pin, **TOL)


def test_ur5e_file_matches_published_dh_robot():
  robot = ur5e_robot()
  mj = _mujoco_model(UR5E)
  mj_data = mujoco.MjData(mj)
  model = _pinocchio_model(UR5E)
  data = model.createData()
  for q, v in _states(6, seed=11):
    mass = np.asarray(dynamics.mass_matrix(robot, jnp.asarray(q)))
    bias = np.asarray(dynamics.bias_forces(robot, jnp.asarray(q), jnp.asarray(v)))
    assert mass.dtype == np.float64
    for mass_file, bias_file in (_mujoco_dynamics(mj, mj_data, q, v),
                                 _pinocchio_dynamics(model, data, q, v)):
      np.testing.assert_allclose(mass_file, mass, **TOL)
      np.testing.assert_allclose(bias_file, bias, **TOL)
    rotation, position = kinematics.link_frames(robot, jnp.asarray(q))
    np.testing.assert_allclose(mj_data.site("tool").xpos, position[-1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(mj_data.site("tool").xmat.reshape(3, 3), rotation[-1],
                               rtol=0, atol=1e-12)


def test_panda_file_matches_published_parameters():
  reference = panda_reference()
  reference_data = reference.createData()
  mj = _mujoco_model(PANDA)
  mj_data = mujoco.MjData(mj)
  model = _pinocchio_model(PANDA)
  data = model.createData()
  flange = model.getFrameId("panda_link8")
  for q, v in _states(7, seed=17):
    mass, bias = _pinocchio_dynamics(reference, reference_data, q, v)
    for mass_file, bias_file in (_mujoco_dynamics(mj, mj_data, q, v),
                                 _pinocchio_dynamics(model, data, q, v)):
      np.testing.assert_allclose(mass_file, mass, **TOL)
      np.testing.assert_allclose(bias_file, bias, **TOL)
    pin.framesForwardKinematics(model, data, q)
    pin.framesForwardKinematics(reference, reference_data, q)
    expected = reference_data.oMf[reference.getFrameId("flange")]
    np.testing.assert_allclose(data.oMf[flange].homogeneous, expected.homogeneous,
                               rtol=0, atol=1e-12)


def test_panda_dynamic_coefficients_of_the_paper():
  """A few coefficients pi(p^) of Table III of Gaz et al.'s supplement, from the file.

  They check the frame convention (centroid in link frame i; tensor about the
  centroid, link axes) against the authors' own numbers, to their 4 decimals.
  """
  model = _pinocchio_model(PANDA)
  mass = {i: model.inertias[i].mass for i in range(1, 8)}
  com = {i: model.inertias[i].lever for i in range(1, 8)}
  # inertia about the link-frame origin, link axes: J = I_c + m (|c|^2 E - c c^T)
  link = {i: model.inertias[i].inertia + mass[i] * (com[i] @ com[i] * np.eye(3)
                                                    - np.outer(com[i], com[i]))
          for i in range(1, 8)}
  x, y, z = 0, 1, 2
  s57 = mass[5] + mass[6] + mass[7]
  coefficients = {
      "J7zz": (link[7][z, z], 0.0049),
      "J7xx - J7yy": (link[7][x, x] - link[7][y, y], 0.0024),
      "J4xy + 0.0317 m5..7 + 0.0825 c5z m5": (
          link[4][x, y] + 0.0825 * 0.384 * s57 + 0.0825 * com[5][z] * mass[5], 0.1388),
      "c3x m3 + 0.0825 m4..7": (com[3][x] * mass[3] + 0.0825 * (mass[4] + s57), 0.6842),
      "0.384 m5..7 + c4y m4 + c5z m5": (
          0.384 * s57 + com[4][y] * mass[4] + com[5][z] * mass[5], 1.7207),
      "c4x m4 - 0.0825 m5..7": (com[4][x] * mass[4] - 0.0825 * s57, -0.4901),
      "0.088 m7 + c6x m6": (0.088 * mass[7] + com[6][x] * mass[6], 0.1650),
      "c6y m6 - c7z m7": (com[6][y] * mass[6] - com[7][z] * mass[7], -0.0688),
      "c7x m7": (com[7][x] * mass[7], 0.0077),
      "c7y m7": (com[7][y] * mass[7], -0.0031),
  }
  for name, (value, table) in coefficients.items():
    assert abs(value - table) <= 5e-5 + 1e-6, (name, value, table)

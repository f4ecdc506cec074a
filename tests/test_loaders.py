"""``asmc_jax.io.loaders``: chains from MJCF / URDF against MuJoCo C and Pinocchio (float64).

For each model, the chain the loader reads from a file must have the dynamics
that MuJoCo (``mujoco.MjModel``) and Pinocchio (``pin.buildModelFrom*``)
compute from the SAME file: M(q) (columns of ``mj_mulM``, ``pin.crba``),
C(q, q') q' + g(q) (``qfrc_bias``, ``pin.rnea(q, v, 0)``) and the inverse
dynamics (``mj_inverse``, ``pin.rnea``), at random states with q the file's
joint coordinate (MuJoCo's ``qpos``). The models: the shipped UR5e (MJCF) and
Panda (URDF), the IRB 120 written by ``asmc_jax.to_mjcf`` (also equal to the DH
``irb120()``), and a synthetic MJCF with what DH cannot express (joint axes
off z, one within 1e-8 of -z; joint anchors off the body origin; a ``ref``;
``fullinertia`` and ``diaginertia`` + ``quat`` inertials; welded bodies with
mass; body orientations; a tool site). Then the loader's errors and notes.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax import dynamics
from asmc_jax.io import loaders
from asmc_jax.io import mjcf
from asmc_jax.io.pinocchio import to_pinocchio
from helpers import mujoco_mass_and_bias

mujoco = pytest.importorskip("mujoco")
pin = pytest.importorskip("pinocchio")

NUM_STATES = 5
# M [kg m^2], C q' + g and torques [N m], against MuJoCo C and Pinocchio; observed <= ~3e-14.
TOL = dict(rtol=1e-10, atol=1e-10)
# The IRB 120 read back from its MJCF against the DH robot; observed <= ~1e-14.
DH_TOL = dict(rtol=0, atol=1e-12)
# Frame positions [m] and rotations; observed <= ~1e-15.
FRAME_ATOL = 1e-12

SYNTHETIC = """
<mujoco model="synthetic">
  <compiler angle="radian" autolimits="true"/>
  <option gravity="0 0 -9.5"/>
  <worldbody>
    <body name="mount" pos="0.1 -0.05 0.2" quat="0.9 0.1 0.2 0.3">
      <inertial pos="0 0 0" mass="3" diaginertia="0.1 0.1 0.1"/>
      <body name="l1" pos="0 0 0.1" euler="0.1 0.2 0.3">
        <joint name="j1" axis="0 1 0" pos="0.02 0.01 -0.03" range="-1 1"/>
        <inertial pos="0.05 0.01 0.1" mass="2" fullinertia="0.03 0.04 0.05 0.001 -0.002 0.003"/>
        <geom type="capsule" fromto="0 0 0 0.1 0.05 0.2" size="0.02" mass="0"/>
        <body name="spacer" pos="0.1 0.05 0.2" quat="0.8 0.3 -0.2 0.1">
          <inertial pos="0.01 0.02 0.03" quat="0.5 0.5 0.5 0.5" mass="0.7"
                    diaginertia="0.01 0.02 0.025"/>
          <body name="l2" pos="0 0.1 0.05">
            <joint name="j2" axis="1 1 0" ref="0.4" pos="0.01 0 0" range="-0.5 1.5"
                   armature="0.05"/>
            <inertial pos="0.1 0 0.02" quat="0.7 0.1 0.6 -0.2" mass="1.5"
                      diaginertia="0.02 0.025 0.03"/>
            <body name="l3" pos="0.3 0 0" axisangle="0 0 1 0.5">
              <joint name="j3" axis="-0.3 0.2 0.9" pos="0 0.02 0"/>
              <inertial pos="0.02 0.03 0.1" mass="0.9"
                        fullinertia="0.004 0.005 0.003 0.0002 0.0001 -0.0003"/>
              <body name="l4" pos="0.05 0 0.2" quat="0.6 0 0.8 0">
                <joint name="j4" axis="1e-8 0 -1" ref="-0.3" armature="0.012"/>
                <inertial pos="0 0.01 0.05" quat="0.9 0 0 0.4" mass="0.5"
                          diaginertia="0.001 0.002 0.0025"/>
                <body name="tip" pos="0.01 0 0.08" euler="0.3 0 0">
                  <inertial pos="0 0 0.02" mass="0.2" diaginertia="0.0002 0.0002 0.0001"/>
                  <site name="tool" pos="0.01 0.02 0.05" quat="0.9 0.2 0.3 0.1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
SYNTHETIC_JOINTS = ("j1", "j2", "j3", "j4")


def _states(n, seed):
  rng = np.random.default_rng(seed)
  return (rng.uniform(-np.pi, np.pi, (NUM_STATES, n)), rng.uniform(-2.0, 2.0, (NUM_STATES, n)),
          rng.uniform(-3.0, 3.0, (NUM_STATES, n)))


@jax.jit
def _batched(chain, q, qd, qdd):
  def one(q, qd, qdd):
    rotation, position = dynamics.link_frames(chain, q)
    return (dynamics.mass_matrix(chain, q), dynamics.bias_forces(chain, q, qd),
            dynamics.inverse_dynamics(chain, q, qd, qdd), rotation[-1], position[-1])
  return jax.vmap(one)(q, qd, qdd)


def _ours(chain, q, qd, qdd):
  """M, C q' + g, tau and the tool frame of ``asmc_jax.dynamics`` at a batch of states."""
  return jax.tree.map(np.asarray, _batched(chain, q, qd, qdd))


def _mujoco_c(model, q, qd, qdd, site="tool"):
  """The same from MuJoCo C; constraints off, since the chain never enforces limits."""
  model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
  data = mujoco.MjData(model)
  out = {"mass": [], "bias": [], "tau": [], "tool_rot": [], "tool_pos": []}
  for qi, vi, ai in zip(q, qd, qdd):
    mass, bias = mujoco_mass_and_bias(mujoco, model, data, qi, vi)
    out["mass"].append(mass)
    out["bias"].append(bias)
    if site is not None:
      out["tool_rot"].append(data.site(site).xmat.reshape(3, 3).copy())
      out["tool_pos"].append(data.site(site).xpos.copy())
    data.qacc[:] = ai
    mujoco.mj_inverse(model, data)
    out["tau"].append(data.qfrc_inverse.copy())
  return {k: np.array(v) for k, v in out.items()}


def _pinocchio(model, q, qd, qdd, gravity):
  model.gravity.linear = np.array([0.0, 0.0, -gravity])
  data = model.createData()
  out = {"mass": [], "bias": [], "tau": []}
  for qi, vi, ai in zip(q, qd, qdd):
    upper = np.triu(pin.crba(model, data, qi))  # pin fills the upper triangle only
    out["mass"].append(upper + np.triu(upper, 1).T)
    out["bias"].append(pin.rnea(model, data, qi, vi, np.zeros_like(qi)).copy())
    out["tau"].append(pin.rnea(model, data, qi, vi, ai).copy())
  return {k: np.array(v) for k, v in out.items()}


def _assert_dynamics(ours, reference, tol=TOL):
  mass, bias, tau = ours[:3]
  np.testing.assert_allclose(mass, reference["mass"], err_msg="M", **tol)
  np.testing.assert_allclose(bias, reference["bias"], err_msg="C qd + g", **tol)
  np.testing.assert_allclose(tau, reference["tau"], err_msg="inverse dynamics", **tol)


@pytest.fixture(scope="module")
def irb120_file(tmp_path_factory):
  path = tmp_path_factory.mktemp("irb120") / "irb120.xml"
  mjcf.save_mjcf(aj.irb120(), path)
  return path


def _file(name, irb120_file):
  return irb120_file if name == "irb120" else loaders.model_path(name)


@pytest.mark.parametrize("name", ["ur5e", "panda", "irb120"])
def test_chain_equals_mujoco_c_and_pinocchio_of_the_same_file(name, irb120_file):
  path = _file(name, irb120_file)
  chain = aj.from_mjcf(path) if path.suffix == ".xml" else aj.from_urdf(path)
  n = chain.num_joints
  q, qd, qdd = _states(n, seed=n)
  ours = _ours(chain, q, qd, qdd)
  site = None if name == "panda" else "tool"
  from_c = _mujoco_c(mujoco.MjModel.from_xml_path(str(path)), q, qd, qdd, site)
  _assert_dynamics(ours, from_c)
  if site:
    np.testing.assert_allclose(ours[3], from_c["tool_rot"], rtol=0, atol=FRAME_ATOL)
    np.testing.assert_allclose(ours[4], from_c["tool_pos"], rtol=0, atol=FRAME_ATOL)
  build = pin.buildModelFromMJCF if path.suffix == ".xml" else pin.buildModelFromUrdf
  _assert_dynamics(ours, _pinocchio(build(str(path)), q, qd, qdd, float(chain.gravity)))


def test_irb120_from_its_mjcf_equals_the_dh_robot(irb120_file):
  robot = aj.irb120()
  chain = aj.from_mjcf(irb120_file)
  q, qd, qdd = _states(6, seed=3)
  ours = _ours(chain, q, qd, qdd)
  dh = jax.vmap(lambda q, qd, qdd: (dynamics.mass_matrix(robot, q),
                                    dynamics.bias_forces(robot, q, qd),
                                    dynamics.inverse_dynamics(robot, q, qd, qdd),
                                    dynamics.tool_position(robot, q)))(q, qd, qdd)
  _assert_dynamics(ours, dict(mass=dh[0], bias=dh[1], tau=dh[2]), DH_TOL)
  np.testing.assert_allclose(ours[4], dh[3], rtol=0, atol=FRAME_ATOL)
  reference = aj.from_dh(robot)
  for field in ("tool_rotation", "tool_translation", "rotation", "translation", "mass", "com",
                "inertia"):
    np.testing.assert_allclose(getattr(chain, field), getattr(reference, field), rtol=0,
                               atol=1e-14, err_msg=field)
  # The tool frame is the distal frame that a chain's parameter error scales centroids about.
  scaled = aj.scale_parameters(chain, 1.1)
  scaled_dh = aj.scale_parameters(robot, 1.1)
  np.testing.assert_allclose(dynamics.mass_matrix(scaled, jnp.asarray(q[0])),
                             dynamics.mass_matrix(scaled_dh, jnp.asarray(q[0])), **DH_TOL)


def test_synthetic_mjcf_equals_mujoco_c():
  """SYNTHETIC's joints 2 and 4 have an armature: it is in M and in the torques."""
  loaded = aj.from_mjcf(SYNTHETIC)
  np.testing.assert_allclose(loaded.armature, [0.0, 0.05, 0.0, 0.012], rtol=0, atol=0)
  model = mujoco.MjModel.from_xml_string(SYNTHETIC)
  assert model.nv == loaded.num_joints == 4
  q, qd, qdd = _states(4, seed=4)
  ours = _ours(loaded, q, qd, qdd)
  from_c = _mujoco_c(model, q, qd, qdd)
  _assert_dynamics(ours, from_c)
  np.testing.assert_allclose(ours[3], from_c["tool_rot"], rtol=0, atol=FRAME_ATOL)
  np.testing.assert_allclose(ours[4], from_c["tool_pos"], rtol=0, atol=FRAME_ATOL)
  np.testing.assert_allclose(loaded.gravity, 9.5, rtol=0, atol=0)
  # At q = ref (MuJoCo's qpos0) every body has its pose in the file.
  data = mujoco.MjData(model)
  mujoco.mj_kinematics(model, data)
  np.testing.assert_allclose(dynamics.tool_position(loaded, jnp.asarray(model.qpos0)),
                             data.site("tool").xpos, rtol=0, atol=FRAME_ATOL)


def test_synthetic_chain_through_pinocchio_and_back_through_mjcf():
  """``to_pinocchio`` and ``to_mjcf`` of a chain DH cannot express keep its dynamics."""
  loaded = aj.from_mjcf(SYNTHETIC)
  q, qd, qdd = _states(4, seed=5)
  ours = _ours(loaded, q, qd, qdd)
  _assert_dynamics(ours, _pinocchio(to_pinocchio(loaded), q, qd, qdd, float(loaded.gravity)))
  written = mjcf.to_mjcf(loaded)
  from_c = _mujoco_c(mujoco.MjModel.from_xml_string(written), q, qd, qdd)
  _assert_dynamics(ours, from_c)
  np.testing.assert_allclose(ours[4], from_c["tool_pos"], rtol=0, atol=FRAME_ATOL)
  again = aj.from_mjcf(written)
  for field, value in again._asdict().items():
    np.testing.assert_allclose(value, getattr(loaded, field), rtol=0, atol=1e-14, err_msg=field)
  model = to_pinocchio(loaded)
  data = model.createData()
  pin.framesForwardKinematics(model, data, q[0])
  np.testing.assert_allclose(data.oMf[model.getFrameId("tool")].translation, ours[4][0],
                             rtol=0, atol=FRAME_ATOL)


def test_load_robot_of_a_file_gives_joint_names_and_ranges(tmp_path):
  path = tmp_path / "synthetic.xml"
  path.write_text(SYNTHETIC)
  loaded = aj.load_robot(path)
  assert loaded.name == "synthetic" and loaded.joint_names == SYNTHETIC_JOINTS
  # Ranges in the chain's coordinate, MuJoCo's qpos (j2's ref does not shift them).
  np.testing.assert_array_equal(loaded.joint_range, [[-1.0, 1.0], [-0.5, 1.5],
                                                     [-np.inf, np.inf], [-np.inf, np.inf]])
  assert loaded.notes == ("body 'spacer' (0.7 kg) is welded into link 'l1'",
                          "body 'tip' (0.2 kg) is welded into link 'l4'",
                          "tool frame: site 'tool'",
                          "joint armature [0.0, 0.05, 0.0, 0.012] kg m^2 (rotor inertia) is "
                          "in M(q), on its diagonal",
                          "joint ranges are read for the reference only, never enforced",
                          "joints ['j3', 'j4'] have no range (unlimited)")


@pytest.mark.parametrize("name, num_joints", [("ur5e", 6), ("panda", 7)])
def test_shipped_models_load_with_their_joint_names_and_ranges(name, num_joints):
  loaded = aj.load_robot(name)
  model = mujoco.MjModel.from_xml_path(str(loaders.model_path(name)))
  assert loaded.robot.num_joints == num_joints
  assert loaded.joint_names == tuple(model.joint(i).name for i in range(num_joints))
  np.testing.assert_array_equal(loaded.joint_range, model.jnt_range)
  assert "joint ranges are read for the reference only, never enforced" in loaded.notes
  if name == "ur5e":
    assert loaded.joint_names[0] == "shoulder_pan" and loaded.name == "ur5e"
    np.testing.assert_array_equal(loaded.joint_range, [[-2 * np.pi, 2 * np.pi]] * 6)
  else:
    assert loaded.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    np.testing.assert_array_equal(loaded.joint_range[3], [-3.0718, -0.0698])
    # The tool is the flange panda_link8, 0.107 m along J_7's z.
    np.testing.assert_allclose(loaded.robot.tool_translation, [0.0, 0.0, 0.107], atol=1e-15)
  irb = aj.load_robot("irb120")
  assert isinstance(irb.robot, aj.Robot) and irb.joint_range.shape == (6, 2)


def _arm(joint2='<joint name="j2" axis="0 1 0"/>', extra="", option="", body2_extra="",
         joint1='<joint name="j1" axis="0 0 1"/>'):
  """A small two-link MJCF with replaceable pieces, for the error cases."""
  return f"""
<mujoco>
  {option}
  <worldbody>
    <body name="b1">
      {joint1}
      <inertial pos="0 0 0.1" mass="1" diaginertia="0.01 0.01 0.01"/>
      <body name="b2" pos="0 0 0.2">
        {joint2}
        <inertial pos="0.1 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
        {body2_extra}
      </body>
    </body>
  </worldbody>
  {extra}
</mujoco>"""


_BODY = '<inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>'

ERRORS = {
    "free joint": (_arm(joint1='<freejoint name="j1"/>'),
                   r"joint 'j1' of body 'b1' is a floating base"),
    "ball joint": (_arm('<joint name="j2" type="ball"/>'), r"joint 'j2' .* is a ball joint"),
    "slide joint": (_arm('<joint name="j2" type="slide"/>'), r"joint 'j2' .* is a slide joint"),
    "two joints": (_arm('<joint name="j2" axis="0 1 0"/><joint name="j3" axis="1 0 0"/>'),
                   r"body 'b2' has 2 joints"),
    "tree": (_arm(body2_extra=f'<body name="b3"><joint/>{_BODY}</body>'
                              f'<body name="b4"><joint/>{_BODY}</body>'),
             r"bodies 'b3', 'b4' both hang below 'b2': the model is a tree"),
    "equality": (_arm(extra='<equality><joint joint1="j1" joint2="j2"/></equality>'),
                 r"1 equality constraint\(s\) \(a closed chain\)"),
    "tendon": (_arm(extra='<tendon><fixed name="t"><joint joint="j1" coef="1"/></fixed></tendon>'),
               r"1 tendon\(s\); tendons are not supported"),
    "tilted gravity": (_arm(option='<option gravity="1 0 -9.81"/>'),
                       r"gravity \[1.0, 0.0, -9.81\] is not allowed; .* turn the model .* pass "
                       r"gravity= \(its magnitude\) to load_robot"),
    "tool off the last link": (
        _arm().replace('<body name="b2"', '<site name="tool"/><body name="b2"'),
        r"site 'tool' is on body 'b1', which does not move with the last link 'b2'"),
    "mesh inertia": (
        _arm(body2_extra='<body name="b3"><joint/><geom type="mesh" mesh="m"/></body>',
             extra='<asset><mesh name="m" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>'),
        r"body 'b3' takes its inertia from mesh geom 'm'"),
}


@pytest.mark.parametrize("case", sorted(ERRORS))
def test_unsupported_models_raise_a_clear_error(case):
  xml, match = ERRORS[case]
  with pytest.raises(ValueError, match=match):
    aj.from_mjcf(xml)


def test_missing_files_and_bad_names_raise_a_clear_error(tmp_path):
  missing = tmp_path / "missing.xml"
  with pytest.raises(ValueError, match=r"model file '.*missing.xml' does not exist"):
    aj.from_mjcf(missing)
  with pytest.raises(ValueError, match=r"model file '.*missing.urdf' does not exist"):
    aj.from_urdf(tmp_path / "missing.urdf")
  with pytest.raises(ValueError, match=r"is neither a file nor a shipped model"):
    aj.load_robot(str(missing))
  with pytest.raises(ValueError, match=r"tool='nothing' names no site or body"):
    aj.from_mjcf(_arm(), tool="nothing")


def test_notes_list_what_the_chain_ignores(tmp_path):
  path = tmp_path / "damped.xml"
  path.write_text(_arm('<joint name="j2" axis="0 1 0" damping="0.5" armature="0.01"/>'))
  notes = aj.load_robot(path).notes
  assert "joint damping [0.0, 0.5] is ignored" in notes
  assert ("joint armature [0.0, 0.01] kg m^2 (rotor inertia) is in M(q), on its diagonal"
          in notes)
  np.testing.assert_allclose(aj.load_robot(path).robot.armature, [0.0, 0.01])
  path.write_text(_arm())
  assert aj.load_robot(path).notes[0] == (
      "tool frame: the last joint's frame (no tool site or body found)")
  assert aj.load_robot(path).notes[1:] == (
      tuple(n for n in aj.load_robot(path).notes if n.startswith("joints [")))


def test_gravity_from_the_file_or_the_argument():
  assert float(aj.from_mjcf(_arm()).gravity) == 9.81
  assert float(aj.from_mjcf(_arm(), gravity=3.0).gravity) == 3.0
  disabled = _arm(option='<option><flag gravity="disable"/></option>')
  assert float(aj.from_mjcf(disabled).gravity) == 0.0

"""Robot files with grippers and locked joints: the chain cut at a tip body, hinges locked
at an angle, tool-frame conventions, model names, and what the notes report.

The dynamics of a cut or locked chain are checked against MuJoCo C on the *original*
file: freezing a joint removes its degree of freedom, so M(q) of the cut chain is the
block of the full model's M at the frozen joints' positions, and its bias forces are the
full model's rows with the frozen joints at rest (float64).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax.cli.main import main
from helpers import mujoco_mass_and_bias

ATOL = 1e-10

GRIPPER_ARM = """
<mujoco model="gripper_arm">
  <worldbody>
    <body name="l1" pos="0 0 0.1">
      <joint name="j1" axis="0 0 1" range="-3 3"/>
      <inertial pos="0 0 0.1" mass="2" diaginertia="0.02 0.02 0.01"/>
      <body name="l2" pos="0 0 0.2">
        <joint name="j2" axis="0 1 0" range="-2 2"/>
        <inertial pos="0.15 0 0" mass="1.5" diaginertia="0.01 0.02 0.02"/>
        <body name="l3" pos="0.3 0 0" quat="0.9 0.1 0.2 0.3">
          <joint name="j3" axis="1 0 0" range="-2 2" ref="0.2"/>
          <inertial pos="0.05 0.01 0" mass="0.8" diaginertia="0.004 0.005 0.006"/>
          <site name="attachment_site" pos="0.1 0 0.02" quat="0.7 0.7 0 0"/>
          <body name="hand" pos="0.12 0 0">
            <inertial pos="0.03 0 0" mass="0.6" diaginertia="0.002 0.002 0.002"/>
            <body name="left_finger" pos="0.05 0.02 0">
              <joint name="finger_left" type="slide" axis="0 1 0" range="0 0.04"/>
              <inertial pos="0.01 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
            </body>
            <body name="right_finger" pos="0.05 -0.02 0">
              <joint name="finger_right" type="slide" axis="0 -1 0" range="0 0.04"/>
              <inertial pos="0.01 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(name="arm_file")
def _arm_file(tmp_path):
  path = tmp_path / "arm.xml"
  path.write_text(GRIPPER_ARM)
  return path


def _states(num, n, seed=0):
  keys = jax.random.split(jax.random.key(seed), 2)
  q = np.asarray(jax.random.uniform(keys[0], (num, n), jnp.float64, -1.0, 1.0))
  qd = np.asarray(jax.random.uniform(keys[1], (num, n), jnp.float64, -2.0, 2.0))
  return q, qd


def _check_against_full_model(chain, kept, frozen, path, kept_qpos=None):
  """M and C q' + g of ``chain`` equal the full file's at the dofs ``kept`` (at the
  positions ``kept_qpos`` of qpos, default the same indices), the others at ``frozen``
  (qpos) and at rest."""
  model = mujoco.MjModel.from_xml_path(str(path))
  data = mujoco.MjData(model)
  q, qd = _states(4, len(kept))
  for qi, vi in zip(q, qd):
    full_q, full_v = np.array(frozen, float), np.zeros(model.nv)
    full_q[kept if kept_qpos is None else kept_qpos], full_v[kept] = qi, vi
    mass, bias = mujoco_mass_and_bias(mujoco, model, data, full_q, full_v)
    np.testing.assert_allclose(np.asarray(aj.mass_matrix(chain, jnp.asarray(qi))),
                               mass[np.ix_(kept, kept)], rtol=0, atol=ATOL)
    np.testing.assert_allclose(np.asarray(aj.bias_forces(chain, jnp.asarray(qi),
                                                         jnp.asarray(vi))),
                               bias[kept], rtol=0, atol=ATOL)


def test_a_gripper_arm_is_refused_with_the_way_on(arm_file):
  with pytest.raises(ValueError, match=r"joint 'finger_left' of body 'left_finger' is a slide "
                     r"joint; .* cut the chain above it with tip= \(asmc paper --tip\), "
                     r"e.g. tip='hand'"):
    aj.load_robot(arm_file)


def test_the_chain_cut_at_a_tip_carries_the_gripper_as_payload(arm_file):
  loaded = aj.load_robot(arm_file, tip="hand", dtype=jnp.float64)
  assert loaded.joint_names == ("j1", "j2", "j3") and loaded.name == "gripper_arm"
  assert ("cut at body 'hand': joints ['finger_left', 'finger_right'] welded at the file's "
          "pose") in loaded.notes
  assert "body 'hand' (0.6 kg) is welded into link 'l3'" in loaded.notes
  assert "body 'left_finger' (0.05 kg) is welded into link 'l3'" in loaded.notes
  assert "tool frame: site 'attachment_site'" in loaded.notes
  model = mujoco.MjModel.from_xml_path(str(arm_file))
  _check_against_full_model(loaded.robot, [0, 1, 2], model.qpos0, arm_file)


COUPLED_GRIPPER = GRIPPER_ARM.replace("</worldbody>", """</worldbody>
  <tendon><fixed name="split"><joint joint="finger_left" coef="0.5"/>
    <joint joint="finger_right" coef="0.5"/></fixed></tendon>
  <equality><joint joint1="finger_left" joint2="finger_right"/></equality>
  <actuator><motor name="m1" joint="j1"/><general name="grip" tendon="split"/></actuator>
  <sensor><jointpos name="finger_pos" joint="finger_left"/></sensor>
  <keyframe><key name="home" qpos="0 0.3 0.2 0.01 0.01"/></keyframe>""")


def test_a_cut_drops_what_acts_on_the_welded_joints_only(tmp_path):
  path = tmp_path / "coupled.xml"  # Menagerie's panda.xml couples its fingers so
  path.write_text(COUPLED_GRIPPER)
  loaded = aj.load_robot(path, tip="hand", dtype=jnp.float64)
  assert loaded.joint_names == ("j1", "j2", "j3")
  for note in ("tendons ['split'] dropped", "equality constraints ['finger_left=finger_right'] "
               "dropped", "actuators ['grip'] dropped", "sensors ['finger_pos'] dropped",
               "keyframes ['home'] dropped (their qpos holds the welded joints)",
               "1 actuator(s) ignored"):
    assert any(n.startswith(note) for n in loaded.notes), (note, loaded.notes)
  model = mujoco.MjModel.from_xml_path(str(path))
  _check_against_full_model(loaded.robot, [0, 1, 2], model.qpos0, path)
  on_the_chain = COUPLED_GRIPPER.replace('<joint joint="finger_right" coef="0.5"/>',
                                         '<joint joint="j3" coef="0.5"/>')
  path.write_text(on_the_chain)
  with pytest.raises(ValueError, match=r"tendon 'split' couples the chain's joints \['j3'\] "
                     "with welded or locked ones; tendons are not supported"):
    aj.load_robot(path, tip="hand")


def test_a_locked_joint_is_frozen_at_its_angle(arm_file):
  loaded = aj.load_robot(arm_file, tip="hand", lock={"j2": 0.7}, dtype=jnp.float64)
  assert loaded.joint_names == ("j1", "j3")
  assert "joint 'j2' locked at 0.7 rad" in loaded.notes
  model = mujoco.MjModel.from_xml_path(str(arm_file))
  frozen = np.array(model.qpos0)
  frozen[1] = 0.7
  _check_against_full_model(loaded.robot, [0, 2], frozen, arm_file)
  at_pose = aj.load_robot(arm_file, tip="hand", lock=["j2"], dtype=jnp.float64)
  assert "joint 'j2' locked at the file's pose" in at_pose.notes
  _check_against_full_model(at_pose.robot, [0, 2], model.qpos0, arm_file)


MOBILE_ARM = GRIPPER_ARM.replace(
    '<body name="l1" pos="0 0 0.1">',
    '<body name="cart" pos="0.3 0.1 0"><freejoint name="float"/>'
    '<inertial pos="0 0 0" mass="20" diaginertia="1 1 1"/>'
    '<body name="torso" pos="0 0 0.4"><joint name="waist" axis="0 0 1" range="-1 1"/>'
    '<inertial pos="0 0 0.1" mass="5" diaginertia="0.1 0.1 0.05"/>'
    '<body name="mount" pos="0.1 0 0.2" quat="0.96 0 0.28 0">'
    '<body name="l1" pos="0 0 0.1">').replace("</worldbody>", "</body></body></body></worldbody>")


def test_a_chain_based_at_a_body_welds_what_holds_it(tmp_path):
  path = tmp_path / "mobile.xml"
  path.write_text(MOBILE_ARM)
  with pytest.raises(ValueError, match=r"joint 'float' of body 'cart' is a floating base; .* "
                                       r"fix it with base= \(asmc paper --base\), e.g. "
                                       r"base='cart'"):
    aj.load_robot(path, tip="hand")
  loaded = aj.load_robot(path, base="mount", tip="hand", dtype=jnp.float64)
  assert loaded.joint_names == ("j1", "j2", "j3")
  assert ("based at body 'mount': joints ['float', 'waist'] welded at the file's pose"
          in loaded.notes)
  model = mujoco.MjModel.from_xml_path(str(path))
  # dofs: float 0-5, waist 6, j1-j3 7-9, fingers 10-11; qpos: float 0-6, waist 7, j 8-10.
  # The welded base at rest: the arm's rows of M and C q' + g are the chain's.
  _check_against_full_model(loaded.robot, [7, 8, 9], model.qpos0, path, kept_qpos=[8, 9, 10])
  with pytest.raises(ValueError, match=r"tip='torso' is not below base='mount'; bodies below "
                                       r"the base: \['l1', "):
    aj.load_robot(path, base="mount", tip="torso")
  with pytest.raises(ValueError, match=r"base='deck' names no body of the model"):
    aj.load_robot(path, base="deck", tip="hand")
  from asmc_jax.cli import paper as cli_paper  # pylint: disable=import-outside-toplevel
  from asmc_jax.cli.main import build_parser  # pylint: disable=import-outside-toplevel
  args = build_parser().parse_args(["paper", "--robot", str(path), "--base", "mount", "--tip",
                                    "hand", "--out", str(tmp_path / "out")])
  assert cli_paper._load_robot(args).joint_names == ("j1", "j2", "j3")  # pylint: disable=protected-access


@pytest.mark.parametrize("options, fragment", [
    (dict(tip="palm"), "tip='palm' names no body of the model; bodies: ['l1', 'l2', 'l3', "
                       "'hand', 'left_finger', 'right_finger']"),
    (dict(tip="hand", lock=["j9"]), "lock names joint 'j9', which the model does not have; "
                                    "joints: ['j1', 'j2', 'j3']"),
    (dict(tip="hand", lock={"j2": 2.5}), "lock='j2' at 2.5 rad is not allowed; the joint's "
                                         "range is [-2, 2]"),
    (dict(tip="hand", tool="nothing"), "tool='nothing' names no site or body"),
])
def test_bad_cuts_are_refused_naming_the_candidates(arm_file, options, fragment):
  with pytest.raises(ValueError) as info:
    aj.load_robot(arm_file, **options)
  assert fragment in str(info.value), str(info.value)


@pytest.mark.parametrize("convention", ["tool0", "flange", "ee_link", "attachment_site"])
def test_tool_frames_of_ros_and_menagerie_conventions_are_found(tmp_path, convention):
  xml = GRIPPER_ARM.replace('name="attachment_site"', f'name="{convention}"')
  path = tmp_path / "arm.xml"
  path.write_text(xml)
  loaded = aj.load_robot(path, tip="hand", dtype=jnp.float64)
  assert f"tool frame: site '{convention}'" in loaded.notes
  model = mujoco.MjModel.from_xml_path(str(path))
  data = mujoco.MjData(model)
  q = np.array([0.3, -0.4, 0.5])
  data.qpos[:3] = q
  mujoco.mj_kinematics(model, data)
  np.testing.assert_allclose(np.asarray(aj.tool_position(loaded.robot, jnp.asarray(q))),
                             data.site(convention).xpos, rtol=0, atol=1e-12)


def test_a_file_without_a_model_name_is_named_by_its_stem(tmp_path):
  path = tmp_path / "my_arm.xml"
  path.write_text(GRIPPER_ARM.replace(' model="gripper_arm"', ""))
  assert aj.load_robot(path, tip="hand").name == "my_arm"


def test_cli_paper_cuts_and_locks_and_reports_it(arm_file, tmp_path, capsys):
  out = tmp_path / "out"
  code = main(["paper", "--robot", str(arm_file), "--tip", "hand", "--lock", "j9", "--out",
               str(out), "--no-figures"])
  err = capsys.readouterr().err
  assert code == 2 and "joint 'j9'" in err and "Traceback" not in err and not out.exists()
  code = main(["paper", "--robot", "irb120", "--tip", "hand", "--out", str(out),
               "--no-figures"])
  assert code == 2 and "irb120 is the paper's DH robot" in capsys.readouterr().err


SPEEDY_URDF = """<robot name="speedy">
  <link name="base"/>
  <link name="l1"><inertial><origin xyz="0 0 0.1"/><mass value="2"/>
    <inertia ixx="0.02" iyy="0.02" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="l2"><inertial><origin xyz="0.1 0 0"/><mass value="1"/>
    <inertia ixx="0.01" iyy="0.02" izz="0.02" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="spin" type="continuous"><parent link="base"/><child link="l1"/>
    <axis xyz="0 0 1"/><limit effort="10" velocity="1.0"/></joint>
  <joint name="pinned" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 1 0"/>
    <limit lower="0.5" upper="0.5" effort="10" velocity="9.0"/></joint>
</robot>
"""


def test_unlimited_joints_speed_limits_and_mujoco_warnings_go_to_the_notes(tmp_path, capfd):
  path = tmp_path / "speedy.urdf"
  path.write_text(SPEEDY_URDF)
  loaded = aj.load_robot(path)
  # MuJoCo's own warning about the equal limits is a note, not a line on stderr.
  assert "MuJoCo: joint 'pinned' has equal lower and upper limits, limit ignored" in loaded.notes
  assert "WARNING" not in capfd.readouterr().err
  assert "joints ['spin', 'pinned'] have no range (unlimited)" in loaded.notes
  np.testing.assert_array_equal(loaded.velocity_limit, [1.0, 9.0])
  assert loaded.name == "speedy"
  # The reference gives an unlimited joint one turn, [-pi, pi]: amplitude pi/2 at pi rad/s.
  from asmc_jax.studies import paper_case  # pylint: disable=import-outside-toplevel
  arm = paper_case.resolve_robot(loaded)
  assert any("take" in n and "[-3.142, 3.142]" in n for n in arm.notes), arm.notes
  reference = paper_case.reference_for(arm.joint_range)
  np.testing.assert_allclose(reference.amplitude, [np.pi / 2, np.pi / 2])
  with pytest.warns(UserWarning, match=r"'spin' 4.93 > 1;"):
    notes = paper_case.speed_notes(reference, arm.joint_names, arm.velocity_limit)
  assert len(notes) == 1 and "'pinned'" not in notes[0]  # 4.93 rad/s is within its 9 rad/s
  assert paper_case.speed_notes(reference, arm.joint_names, None) == ()


def test_a_spec_robot_table_cuts_and_locks_and_is_part_of_the_sweeps_identity(arm_file,
                                                                              tmp_path):
  import copy  # pylint: disable=import-outside-toplevel
  from asmc_jax import sweep  # pylint: disable=import-outside-toplevel
  from test_sweep import TINY  # pylint: disable=import-outside-toplevel
  spec = copy.deepcopy(TINY)
  spec["robot"] = {"path": str(arm_file), "tip": "hand", "lock": ["j2=0.5"]}
  locked = sweep.load_spec(spec)
  assert locked.robot.num_joints == 2
  assert locked.robot.describe() == "robot 'gripper_arm' (2 joints, tip 'hand', lock ['j2=0.5'])"
  assert locked.spec["robot"]["tip"] == "hand" and locked.spec["robot"]["lock"] == ["j2=0.5"]
  (tmp_path / "normalised.toml").write_text(locked.toml())  # the normalised spec reads back
  again = sweep.load_spec(str(tmp_path / "normalised.toml"))
  assert again.hash == locked.hash and again.robot == locked.robot
  spec["robot"] = {"path": str(arm_file), "tip": "hand"}
  assert sweep.load_spec(spec).hash != locked.hash and sweep.load_spec(spec).robot.num_joints == 3
  for bad, fragment in [({"path": str(arm_file), "lock": "j2"}, "robot.lock='j2'"),
                        ({"name": "irb120", "tip": "hand"}, "cut a model file"),
                        ({"tip": "hand"}, "needs one of 'name'"),
                        ({"path": str(arm_file), "tip": "palm"}, "tip='palm' names no body")]:
    spec["robot"] = bad
    with pytest.raises(ValueError, match=fragment):
      sweep.load_spec(spec)

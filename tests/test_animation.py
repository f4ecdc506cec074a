"""Animations: frame sampling, GIF writing, stick figures, MuJoCo offscreen rendering."""

import ctypes.util
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from PIL import Image

import asmc_jax as aj
from asmc_jax.viz import animation

NUM_SAMPLES = 21
RECORD_DT = 0.05  # [s] between recorded samples


def _series(num=NUM_SAMPLES, offset=0.0):
  """A recorded Series of the reference q_d(t) tracked with a constant ``offset`` error."""
  t = np.arange(num) * RECORD_DT
  q_d = np.stack([np.asarray(aj.paper_reference().at(ti)[0]) for ti in t])
  q = q_d - offset
  zeros = np.zeros_like(q)
  return aj.Series(t=t, q=q, qd=zeros, q_desired=q_d, error=q_d - q, surface=zeros,
                   tau_c=zeros, tau_a=zeros, psi_hat=zeros)


def _frames(path):
  with Image.open(path) as image:
    frames = []
    for k in range(image.n_frames):
      image.seek(k)
      frames.append(np.asarray(image.convert("RGB")))
  return frames


def test_frame_indices_follow_the_frame_rate():
  t = np.arange(0, 4.0, 0.01)
  idx = animation.frame_indices(t, fps=10)
  np.testing.assert_allclose(t[idx], np.arange(0, 4.0, 0.1), atol=1e-9)
  fast = animation.frame_indices(t, fps=10, speed=2.0)
  np.testing.assert_allclose(t[fast], np.arange(0, 4.0, 0.2), atol=1e-9)


def test_frame_indices_rejects_bad_fps():
  with pytest.raises(ValueError, match="fps"):
    animation.frame_indices(np.arange(3.0), fps=0)


def test_write_gif_round_trip(tmp_path):
  frames = [np.full((12, 16, 3), 40 * k, np.uint8) for k in range(4)]
  path = animation.write_gif(frames, tmp_path / "a.gif", fps=10)
  back = _frames(path)
  assert len(back) == 4 and back[0].shape == (12, 16, 3)
  assert [int(f.mean()) for f in back] == [0, 40, 80, 120]


def test_write_gif_rejects_no_frames(tmp_path):
  with pytest.raises(ValueError, match="frame"):
    animation.write_gif([], tmp_path / "a.gif", fps=10)


def test_stick_figure_panels_differ_when_tracking_differs(tmp_path):
  series = {"exact": _series(), "off": _series(offset=0.5)}
  path = animation.animate_stick_figure(series, aj.irb120(), tmp_path / "s.gif", fps=10,
                                        size=(120, 100), captions=False)
  frames = _frames(path)
  expected = len(animation.frame_indices(series["exact"].t, 10))
  assert len(frames) == expected
  assert frames[0].shape == (100, 240, 3)
  left, right = frames[-1][:, :120].astype(int), frames[-1][:, 120:].astype(int)
  assert np.abs(left - right).sum() > 0


def _chain_series(robot, num=NUM_SAMPLES, offset=0.0):
  """A Series of a chain's range reference tracked with a constant ``offset`` error."""
  reference = aj.range_reference(robot.joint_range)
  t = np.arange(num) * RECORD_DT
  q_d = np.stack([np.asarray(reference.at(ti)[0]) for ti in t])
  q, zeros = q_d - offset, np.zeros_like(q_d)
  return aj.Series(t=t, q=q, qd=zeros, q_desired=q_d, error=q_d - q, surface=zeros,
                   tau_c=zeros, tau_a=zeros, psi_hat=zeros)


def test_stick_figure_draws_a_seven_joint_chain(tmp_path):
  panda = aj.load_robot("panda")
  series = {"exact": _chain_series(panda), "off": _chain_series(panda, offset=0.5)}
  path = animation.animate_stick_figure(series, panda.robot, tmp_path / "p.gif", fps=10,
                                        size=(120, 100), captions=False)
  frames = _frames(path)
  assert len(frames) == len(animation.frame_indices(series["exact"].t, 10))
  left, right = frames[-1][:, :120].astype(int), frames[-1][:, 120:].astype(int)
  assert np.abs(left - right).sum() > 0


def test_scene_bodies_are_the_mjcf_of_a_dh_robot_and_the_link_frames_of_a_chain():
  """``scene_mjcf`` against ``mjcf.to_mjcf`` (DH) and ``dynamics.link_frames`` (chains)."""
  import mujoco  # pylint: disable=import-outside-toplevel
  from asmc_jax import dynamics
  from asmc_jax.io import mjcf  # pylint: disable=import-outside-toplevel

  def kinematics(xml, q):
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    return data

  rng = np.random.default_rng(0)
  irb = aj.irb120()
  q = rng.uniform(-3, 3, 6)
  ours, theirs = kinematics(animation.scene_mjcf(irb), q), kinematics(mjcf.to_mjcf(irb), q)
  np.testing.assert_allclose(ours.xpos, theirs.xpos, atol=1e-12)
  np.testing.assert_allclose(ours.xmat, theirs.xmat, atol=1e-12)
  np.testing.assert_allclose(ours.geom_xpos[1:], theirs.geom_xpos[1:], atol=1e-12)  # links
  assert animation.reach(irb) == pytest.approx(0.29 + 0.27 + 0.07 + 0.302 + 0.072)
  for name in ("panda", "ur5e"):
    arm = aj.load_robot(name).robot
    q = rng.uniform(-2, 2, arm.num_joints)
    data = kinematics(animation.scene_mjcf(arm), q)
    rotation, position = (np.asarray(x) for x in dynamics.link_frames(arm, q))
    np.testing.assert_allclose(data.xpos[2:], position[1:-1], atol=1e-12)  # joints 2..n
    np.testing.assert_allclose(data.xmat[2:].reshape(-1, 3, 3), rotation[1:-1], atol=1e-12)
    assert np.linalg.norm(position, axis=-1).max() <= animation.reach(arm)


def test_rejects_a_batched_series(tmp_path):
  s = _series()
  batched = aj.Series(*(np.stack([x, x]) for x in s))
  with pytest.raises(ValueError, match="one rollout"):
    animation.animate_stick_figure({"a": batched}, aj.irb120(), tmp_path / "x.gif")


def test_rejects_an_unknown_backend(tmp_path):
  with pytest.raises(ValueError, match="backend"):
    animation.animate_side_by_side({"a": _series()}, aj.irb120(), tmp_path / "x.gif",
                                   backend="povray")


_RENDER_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    import asmc_jax as aj
    from asmc_jax.viz import animation
    robot = aj.load_robot(sys.argv[2]).robot
    n = robot.num_joints
    t = np.arange(3) * 0.1
    q_d = np.tile(np.array([0.0, 0.3, 0.2, -1.5, 0.5, 1.0, 0.0][:n]), (3, 1))
    def series(q):
      z = np.zeros_like(q)
      return aj.Series(t=t, q=q, qd=z, q_desired=q_d, error=q_d - q, surface=z,
                       tau_c=z, tau_a=z, psi_hat=z)
    bent = q_d + np.array([1.0, -0.5] + [0.0] * (n - 2))
    path = animation.render_side_by_side({"on": series(q_d), "off": series(bent)},
                                         robot, sys.argv[1], fps=10, size=(96, 64),
                                         captions=False)
""")


# CI (.ci/run) sets ASMC_REQUIRE_EGL=1: there a missing libEGL fails instead of skipping.
REQUIRE_EGL = os.environ.get("ASMC_REQUIRE_EGL") == "1"
NO_EGL = "no libEGL (Debian: apt-get install libegl1 libgl1-mesa-dri)"


@pytest.mark.parametrize("robot", ["irb120", "panda"])
def test_mujoco_renders_offscreen_with_egl(tmp_path, robot):
  """MuJoCo's renderer draws the scene of a DH robot and of a chain (EGL: no GPU needed)."""
  if ctypes.util.find_library("EGL") is None:
    if REQUIRE_EGL:
      pytest.fail(f"{NO_EGL}, and ASMC_REQUIRE_EGL=1 asks for the rendering test")
    pytest.skip(NO_EGL)
  path = tmp_path / "m.gif"
  env = dict(os.environ, MUJOCO_GL="egl")
  run = subprocess.run([sys.executable, "-c", _RENDER_SCRIPT, str(path), robot], env=env,
                       capture_output=True, text=True, timeout=300, check=False)
  assert run.returncode == 0, run.stderr[-2000:]
  frames = _frames(path)
  assert frames[0].shape == (64, 192, 3)  # Pillow merges the identical frames
  left, right = frames[0][:, :96].astype(int), frames[0][:, 96:].astype(int)
  assert left.std() > 5  # not a blank image
  assert np.abs(left - right).mean() > 1  # the bent robot is drawn elsewhere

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
from asmc_jax import animation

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
    from asmc_jax import animation
    t = np.arange(3) * 0.1
    q_d = np.tile(np.array([0.0, 0.3, 0.2, 0.0, 0.5, 0.0]), (3, 1))
    def series(q):
      z = np.zeros_like(q)
      return aj.Series(t=t, q=q, qd=z, q_desired=q_d, error=q_d - q, surface=z,
                       tau_c=z, tau_a=z, psi_hat=z)
    bent = q_d + np.array([1.0, -0.5, 0.0, 0.0, 0.0, 0.0])
    path = animation.render_side_by_side({"on": series(q_d), "off": series(bent)},
                                         aj.irb120(), sys.argv[1], fps=10, size=(96, 64),
                                         captions=False)
""")


# CI (.ci/run) sets ASMC_REQUIRE_EGL=1: there a missing libEGL fails instead of skipping.
REQUIRE_EGL = os.environ.get("ASMC_REQUIRE_EGL") == "1"
NO_EGL = "no libEGL (Debian: apt-get install libegl1 libgl1-mesa-dri)"


def test_mujoco_renders_offscreen_with_egl(tmp_path):
  """MuJoCo's renderer draws the MJCF (EGL from Mesa works without a GPU)."""
  if ctypes.util.find_library("EGL") is None:
    if REQUIRE_EGL:
      pytest.fail(f"{NO_EGL}, and ASMC_REQUIRE_EGL=1 asks for the rendering test")
    pytest.skip(NO_EGL)
  path = tmp_path / "m.gif"
  env = dict(os.environ, MUJOCO_GL="egl")
  run = subprocess.run([sys.executable, "-c", _RENDER_SCRIPT, str(path)], env=env,
                       capture_output=True, text=True, timeout=300, check=False)
  assert run.returncode == 0, run.stderr[-2000:]
  frames = _frames(path)
  assert frames[0].shape == (64, 192, 3)  # Pillow merges the identical frames
  left, right = frames[0][:, :96].astype(int), frames[0][:, 96:].astype(int)
  assert left.std() > 5  # not a blank image
  assert np.abs(left - right).mean() > 1  # the bent robot is drawn elsewhere

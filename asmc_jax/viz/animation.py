"""Animations of rollouts: the robot following its reference, controllers side by side.

Two renderers share one pipeline (pick the recorded samples at the frame
rate, draw one panel per controller, label it, join the panels, write a GIF):

* ``render_side_by_side``: MuJoCo's offscreen renderer (``mujoco.Renderer``)
  on a visual model of the arm (``scene_mjcf``: one body per joint frame,
  capsules between the joints, a tool on the flange). It needs an OpenGL
  context, chosen by the environment variable ``MUJOCO_GL`` when mujoco is
  first imported: ``egl`` (Mesa's libEGL renders on a CPU too, with
  llvmpipe) or ``osmesa``.
* ``animate_stick_figure``: matplotlib 3-D stick figures through the frame
  origins of ``dynamics.link_frames`` (base, joints 2..n, tool); no OpenGL
  needed.

Either takes a DH ``Robot`` or a ``SerialChain`` (a DH robot is drawn as
``dynamics.dh.as_chain`` of it, the same frames); the camera and the axes scale
with the arm's reach, the sum of its link lengths (``reach``).

``animate_side_by_side`` tries MuJoCo first and falls back to matplotlib.
Each panel shows the controlled robot, its reference q_d as a translucent
ghost and the recent path of the tool point, with the time and the largest
joint error |e| at that instant.
"""

import os
from typing import Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax import dynamics
from asmc_jax import validation
from asmc_jax.dynamics import dh

BACKENDS = ("mujoco", "matplotlib")
GHOST_RGBA = (0.25, 0.55, 1.0, 0.35)
TRAIL_RGBA = (0.85, 0.1, 0.1, 1.0)
TOOL_RGBA = (0.9, 0.45, 0.1, 1.0)
REFERENCE_TRAIL_RGBA = (0.25, 0.55, 1.0, 0.6)
LINK_RGBA = (0.85, 0.85, 0.85, 1.0)
JOINT_RGBA = (0.9, 0.5, 0.1, 1.0)
LINK_RADIUS = 0.03  # [m], as ``mjcf.to_mjcf`` draws the links
JOINT_RADIUS = 0.04
# The free camera of the IRB 120 (reach 1.0 m), per metre of reach.
CAMERA = dict(lookat=(0.0, 0.0, 0.3), distance=1.65, azimuth=135.0, elevation=-18.0)


def frame_indices(t, fps: float, speed: float = 1.0) -> np.ndarray:
  """(F,) indices of the samples of ``t`` nearest to the frame times.

  Args:
    t: (T,) sample times of a series [s], increasing.
    fps: frames per second of the animation.
    speed: simulated seconds per second of animation.

  Returns:
    one index per frame, frames at 0, speed/fps, 2 speed/fps, ... up to t[-1].
  """
  validation.check_positive_scalar("fps", fps)
  validation.check_positive_scalar("speed", speed)
  t = np.asarray(t, float)
  frame_times = np.arange(t[0], t[-1] + 1e-9, speed / fps)
  return np.clip(np.searchsorted(t, frame_times - 1e-9), 0, t.size - 1)


def write_gif(frames: Sequence[np.ndarray], path, fps: float, colors: int = 128) -> str:
  """Writes (H, W, 3) uint8 frames as a looping GIF with Pillow.

  Each frame gets its own palette of ``colors`` colours, no dithering (smaller
  files for flat renderings).

  Returns:
    ``path``.
  """
  from PIL import Image  # pylint: disable=import-outside-toplevel

  if not frames:
    raise ValueError("write_gif needs at least one frame")
  images = [Image.fromarray(np.asarray(f, np.uint8)).quantize(
      colors=colors, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
            for f in frames]
  directory = os.path.dirname(os.fspath(path))
  if directory:
    os.makedirs(directory, exist_ok=True)
  images[0].save(path, save_all=True, append_images=images[1:],
                 duration=int(round(1000 / fps)), loop=0, optimize=True)
  return os.fspath(path)


def _caption(frame: np.ndarray, lines: Sequence[str]) -> np.ndarray:
  """``frame`` with ``lines`` of text in its top-left corner."""
  from PIL import Image, ImageDraw, ImageFont  # pylint: disable=import-outside-toplevel

  image = Image.fromarray(frame)
  draw = ImageDraw.Draw(image)
  try:
    font = ImageFont.load_default(size=max(11, frame.shape[0] // 18))
  except TypeError:  # Pillow without FreeType sizes
    font = ImageFont.load_default()
  y = 4
  for line in lines:
    draw.text((6, y), line, fill=(20, 20, 20), font=font)
    y += int(font.size * 1.25) if hasattr(font, "size") else 14
  return np.asarray(image)


def _labels(name: str, t: float, error: np.ndarray) -> list[str]:
  return [name, f"t = {t:4.2f} s   max|e| = {np.max(np.abs(error)):.3f} rad"]


def _numpy_series(series) -> dict:
  return {k: np.asarray(v) for k, v in series._asdict().items()}


def _check_series(series_by_controller: Mapping[str, object]) -> None:
  if not series_by_controller:
    raise ValueError("series_by_controller is empty; give at least one controller's Series")
  for name, series in series_by_controller.items():
    if series is None or np.ndim(series.q) != 2:
      raise ValueError(f"series {name!r} must be one rollout's Series with (T, n) leaves; "
                       f"got q of shape {None if series is None else np.shape(series.q)}")


@jax.jit
def _tool_positions(robot, q: jax.Array) -> jax.Array:
  return jax.vmap(lambda qi: dynamics.tool_position(robot, qi))(q)


def reach(robot) -> float:
  """The sum of the link lengths [m]: no frame origin is farther from the base.

  The lengths of the translations between successive joint frames and to
  the tool (for a DH robot, its d and a), about 1.0 m for the IRB 120.
  """
  arm = dh.as_chain(robot)
  lengths = np.linalg.norm(np.concatenate([np.asarray(arm.translation, float),
                                           np.asarray(arm.tool_translation, float)[None]]),
                           axis=-1)
  return float(np.sum(lengths))


def _fmt(values) -> str:
  return " ".join(repr(float(x)) for x in np.ravel(values))


def _quat(rotation) -> np.ndarray:
  """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
  r = np.asarray(rotation, float)
  trace = np.trace(r)
  if trace > 0:
    w = np.sqrt(1.0 + trace) / 2
    q = [w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w),
         (r[1, 0] - r[0, 1]) / (4 * w)]
  else:
    i = int(np.argmax(np.diag(r)))
    j, k = (i + 1) % 3, (i + 2) % 3
    v = np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k]) / 2
    q = np.zeros(4)
    q[0] = (r[k, j] - r[j, k]) / (4 * v)
    q[1 + i], q[1 + j], q[1 + k] = v, (r[j, i] + r[i, j]) / (4 * v), (r[k, i] + r[i, k]) / (4 * v)
  q = np.asarray(q, float)
  return q / np.linalg.norm(q)


def _segment(name: str, end: np.ndarray) -> str:
  """A massless visual capsule from the body origin to ``end`` (a sphere if short)."""
  common = f'name="{name}" contype="0" conaffinity="0" group="1" mass="0"'
  if np.linalg.norm(end) < LINK_RADIUS:
    return (f'<geom {common} type="sphere" size="{JOINT_RADIUS}" '
            f'rgba="{_fmt(JOINT_RGBA)}"/>')
  return (f'<geom {common} type="capsule" size="{LINK_RADIUS}" fromto="0 0 0 {_fmt(end)}" '
          f'rgba="{_fmt(LINK_RGBA)}"/>')


def scene_mjcf(robot, name: str = "robot") -> str:
  """A visual MJCF of the arm for ``mj_kinematics`` and the renderer (no dynamics).

  Body i is the joint frame J_i of ``dynamics.dh.as_chain(robot)`` with a hinge
  about its z; a capsule runs from the base to joint 1 and from each joint
  to the next (the last to the tool frame). The bodies carry placeholder
  inertias (1 kg, 0.01 kg m^2), as nothing is simulated. For a DH ``Robot``
  the bodies and capsules are those of ``mjcf.to_mjcf``.

  Args:
    robot: an unbatched ``Robot`` or ``SerialChain`` with concrete values.
  """
  arm = jax.tree.map(lambda x: np.asarray(x, float), dh.as_chain(robot))
  if arm.mass.ndim != 1:
    raise ValueError(f"scene_mjcf needs one arm; got mass of shape {arm.mass.shape}")
  n = arm.mass.shape[0]
  ends = list(arm.translation[1:]) + [arm.tool_translation]
  lines = [
      f'<mujoco model="{name}">',
      '  <compiler angle="radian" inertiafromgeom="false"/>',
      '  <visual><global offwidth="1280" offheight="960"/></visual>',
      '  <worldbody>',
      '    <light name="top" pos="0 0 2.5" dir="0 0 -1" directional="true"/>',
      '    <geom name="base" type="cylinder" size="0.08 0.05" pos="0 0 -0.05" '
      'contype="0" conaffinity="0" group="1" mass="0" rgba="0.3 0.3 0.3 1"/>',
  ]
  if np.linalg.norm(arm.translation[0]) >= LINK_RADIUS:  # the base up to joint 1
    lines.append(f"    {_segment('link0_geom', arm.translation[0])}")
  indent = "    "
  for i in range(n):
    lines += [
        f'{indent}<body name="link{i + 1}" pos="{_fmt(arm.translation[i])}" '
        f'quat="{_fmt(_quat(arm.rotation[i]))}">',
        f'{indent}  <joint name="joint{i + 1}" type="hinge" axis="0 0 1" limited="false"/>',
        f'{indent}  <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>',
        f'{indent}  {_segment(f"link{i + 1}_geom", ends[i])}',
    ]
    indent += "  "
  for _ in range(n):
    indent = indent[:-2]
    lines.append(f"{indent}</body>")
  lines += ["  </worldbody>", "</mujoco>"]
  return "\n".join(lines) + "\n"


def _mujoco_context_error() -> str:
  gl = os.environ.get("MUJOCO_GL", "")
  return (f"MuJoCo could not open an offscreen OpenGL context (MUJOCO_GL={gl!r}); set "
          "MUJOCO_GL=egl (packages libegl1 libgl1-mesa-dri) or MUJOCO_GL=osmesa "
          "(libosmesa6) before mujoco is first imported, or use animate_stick_figure")


def _scene_model(robot):
  """``scene_mjcf(robot)`` with a floor, a sky, a key light and a tool on the flange.

  The tool (a stub along z of the tool frame and a fin along its x) shows the
  wrist's roll joints, which turn the axisymmetric link capsules invisibly.
  """
  import mujoco  # pylint: disable=import-outside-toplevel

  spec = mujoco.MjSpec.from_string(scene_mjcf(robot))
  size = 1.5 * max(reach(robot), 1.0)
  spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                   builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, rgb1=[1.0, 1.0, 1.0],
                   rgb2=[0.78, 0.84, 0.9], width=256, height=256)
  spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D,
                   builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, rgb1=[0.82, 0.84, 0.86],
                   rgb2=[0.72, 0.74, 0.77], width=256, height=256)
  floor = spec.add_material(name="floor", texrepeat=[6, 6])
  floor.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
  spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE,
                          size=[size, size, 0.05], pos=[0.0, 0.0, -0.1], material="floor",
                          contype=0, conaffinity=0)
  spec.worldbody.add_light(name="key", pos=[1.0, -1.0, 2.5], dir=[-0.4, 0.4, -1.0],
                           type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                           diffuse=[0.5, 0.5, 0.5])
  arm = dh.as_chain(robot)
  origin = np.asarray(arm.tool_translation, float)
  rot = np.asarray(arm.tool_rotation, float)
  in_last = lambda p: (origin + rot @ np.asarray(p, float)).tolist()  # tool -> J_n
  last = spec.body(f"link{robot.num_joints}")
  last.add_geom(name="tool_stub", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.015, 0.0, 0.0],
                fromto=in_last([0.0, 0.0, 0.0]) + in_last([0.0, 0.0, 0.06]),
                rgba=list(TOOL_RGBA), contype=0, conaffinity=0, group=1)
  last.add_geom(name="tool_fin", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.035, 0.006, 0.012],
                pos=in_last([0.035, 0.0, 0.05]), quat=_quat(rot).tolist(),
                rgba=list(TOOL_RGBA), contype=0, conaffinity=0, group=1)
  model = spec.compile()
  model.vis.headlight.ambient[:] = 0.45
  model.vis.headlight.diffuse[:] = 0.5
  return model


def _add_sphere(scene, mujoco, pos, radius: float, rgba) -> None:
  if scene.ngeom >= scene.maxgeom:
    return
  mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE,
                      np.array([radius, 0.0, 0.0]), np.asarray(pos, float),
                      np.eye(3).ravel(), np.asarray(rgba, np.float32))
  scene.ngeom += 1


def render_side_by_side(series_by_controller: Mapping[str, object], robot, path,
                        fps: float = 12.0, size=(320, 240), speed: float = 1.0,
                        trail_seconds: float = 0.5, camera: Optional[dict] = None,
                        colors: int = 128, captions: bool = True) -> str:
  """A GIF of MuJoCo renderings, one panel per controller, left to right.

  Args:
    series_by_controller: name -> ``Series`` of one rollout (leaves (T, n)),
      all on the same time grid.
    robot: the parameters drawn (the nominal model, a ``Robot`` or a
      ``SerialChain``; its scene from ``scene_mjcf``).
    path: output file (``.gif``).
    fps: frames per second; speed: simulated seconds per animation second.
    size: (width, height) of each panel [pixels].
    trail_seconds: length of the tool-point trails [s]; 0 for none.
    camera: free-camera settings (``lookat``, ``distance``, ``azimuth``,
      ``elevation``) overriding the defaults (``CAMERA``, its lookat and
      distance times the arm's ``reach``).
    colors: palette size per GIF frame.
    captions: write the controller's name, the time and max |e| on each panel.

  Returns:
    ``path``.

  Raises:
    RuntimeError: if no offscreen OpenGL context can be made (see module doc).
  """
  import mujoco  # pylint: disable=import-outside-toplevel

  _check_series(series_by_controller)
  width, height = (int(v) for v in size)
  validation.check_int("width", width, minimum=16)
  validation.check_int("height", height, minimum=16)
  model = _scene_model(robot)
  try:
    renderer = mujoco.Renderer(model, height=height, width=width)
  except Exception as err:  # the GL backends raise several unrelated types
    raise RuntimeError(_mujoco_context_error()) from err
  cam = mujoco.MjvCamera()
  scale = reach(robot)
  settings = dict(CAMERA, lookat=tuple(scale * np.asarray(CAMERA["lookat"])),
                  distance=scale * CAMERA["distance"])
  settings.update(camera or {})
  cam.lookat[:] = settings["lookat"]
  cam.distance, cam.azimuth, cam.elevation = (
      settings["distance"], settings["azimuth"], settings["elevation"])
  option, perturb = mujoco.MjvOption(), mujoco.MjvPerturb()
  data, ghost = mujoco.MjData(model), mujoco.MjData(model)

  series = {name: _numpy_series(s) for name, s in series_by_controller.items()}
  first = next(iter(series.values()))
  frames_at = frame_indices(first["t"], fps, speed)
  step = float(np.median(np.diff(first["t"]))) if first["t"].size > 1 else 1.0
  trail_len = int(round(trail_seconds / step)) if trail_seconds > 0 else 0
  tools = {name: (np.asarray(_tool_positions(robot, jnp.asarray(s["q"]))),
                  np.asarray(_tool_positions(robot, jnp.asarray(s["q_desired"]))))
           for name, s in series.items()}

  frames = []
  try:
    for k in frames_at:
      panels = []
      for name, s in series.items():
        data.qpos[:] = s["q"][k]
        ghost.qpos[:] = s["q_desired"][k]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_kinematics(model, ghost)
        renderer.update_scene(data, camera=cam, scene_option=option)
        scene = renderer.scene
        start = scene.ngeom
        mujoco.mjv_addGeoms(model, ghost, option, perturb, mujoco.mjtCatBit.mjCAT_DYNAMIC,
                            scene)
        for g in range(start, scene.ngeom):
          scene.geoms[g].rgba[:] = GHOST_RGBA
        actual, desired = tools[name]
        for i in range(max(0, k - trail_len), k + 1, 2):
          _add_sphere(scene, mujoco, desired[i], 0.006, REFERENCE_TRAIL_RGBA)
          _add_sphere(scene, mujoco, actual[i], 0.008, TRAIL_RGBA)
        image = renderer.render().copy()
        if captions:
          image = _caption(image, _labels(name, float(s["t"][k]), s["error"][k]))
        panels.append(image)
      frames.append(np.concatenate(panels, axis=1))
  finally:
    renderer.close()
  return write_gif(frames, path, fps, colors)


def animate_stick_figure(series_by_controller: Mapping[str, object], robot, path,
                         fps: float = 12.0, size=(320, 240), speed: float = 1.0,
                         trail_seconds: float = 0.5, colors: int = 128,
                         captions: bool = True) -> str:
  """A GIF of matplotlib 3-D stick figures, one panel per controller.

  The robot is the polyline through the frame origins of ``link_frames``
  (base, joints 2..n, tool), its reference the same in translucent blue; the
  axes span the arm's ``reach``. Arguments as in ``render_side_by_side``.

  Returns:
    ``path``.
  """
  from matplotlib.backends.backend_agg import FigureCanvasAgg  # pylint: disable=import-outside-toplevel
  from matplotlib.figure import Figure  # pylint: disable=import-outside-toplevel

  _check_series(series_by_controller)
  series = {name: _numpy_series(s) for name, s in series_by_controller.items()}
  first = next(iter(series.values()))
  frames_at = frame_indices(first["t"], fps, speed)
  step = float(np.median(np.diff(first["t"]))) if first["t"].size > 1 else 1.0
  trail_len = int(round(trail_seconds / step)) if trail_seconds > 0 else 0
  origins = jax.jit(jax.vmap(lambda q: dynamics.link_frames(robot, q)[1]))
  points = {name: (np.asarray(origins(jnp.asarray(s["q"]))),
                   np.asarray(origins(jnp.asarray(s["q_desired"]))))
            for name, s in series.items()}
  extent = reach(robot)

  dpi = 80
  width, height = size
  fig = Figure(figsize=(width * len(series) / dpi, height / dpi), dpi=dpi)
  canvas = FigureCanvasAgg(fig)
  artists = []
  for i, name in enumerate(series):
    ax = fig.add_subplot(1, len(series), i + 1, projection="3d")
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_zlim(-0.1, extent)
    ax.set_box_aspect((1, 1, (extent + 0.1) / (2 * extent)), zoom=1.25)
    ax.view_init(elev=22, azim=-45)
    ax.set_xticklabels([])
    ax.set_yticklabels([])
    ax.set_zticklabels([])
    ref_line, = ax.plot([], [], [], "-o", color=GHOST_RGBA[:3], alpha=0.45, lw=3, ms=3)
    line, = ax.plot([], [], [], "-o", color="0.25", lw=3, ms=4, mfc="tab:orange")
    trail, = ax.plot([], [], [], "-", color=TRAIL_RGBA[:3], lw=1.2)
    text = ax.text2D(0.02, 0.98, "", transform=ax.transAxes, va="top", fontsize=8)
    artists.append((name, ref_line, line, trail, text))
  fig.subplots_adjust(0, 0, 1, 1, 0.02, 0)

  frames = []
  for k in frames_at:
    for name, ref_line, line, trail, text in artists:
      actual, desired = points[name]
      ref_line.set_data_3d(*desired[k].T)
      line.set_data_3d(*actual[k].T)
      trail.set_data_3d(*actual[max(0, k - trail_len):k + 1, -1].T)
      s = series[name]
      if captions:
        text.set_text("\n".join(_labels(name, float(s["t"][k]), s["error"][k])))
    canvas.draw()
    frames.append(np.asarray(canvas.buffer_rgba())[..., :3].copy())
  return write_gif(frames, path, fps, colors)


def animate_side_by_side(series_by_controller: Mapping[str, object], robot, path,
                         backend: str = "auto", **kwargs) -> tuple[str, str]:
  """``render_side_by_side`` if MuJoCo can render here, else ``animate_stick_figure``.

  Args:
    backend: ``"auto"``, ``"mujoco"`` or ``"matplotlib"``.
    kwargs: passed on (fps, size, speed, trail_seconds, colors, captions; camera
      for MuJoCo).

  Returns:
    (path, the backend that drew it).
  """
  validation.check_choice("backend", backend, ("auto",) + BACKENDS)
  if backend in ("auto", "mujoco"):
    try:
      return render_side_by_side(series_by_controller, robot, path, **kwargs), "mujoco"
    except RuntimeError:
      if backend == "mujoco":
        raise
  kwargs.pop("camera", None)
  return animate_stick_figure(series_by_controller, robot, path, **kwargs), "matplotlib"

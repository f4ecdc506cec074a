"""The MJX plant: MuJoCo's multibody engine (MJX) as the "virtual robot".

The paper's plant is an independent multibody model (Simscape Multibody) with
parameter errors. Here it is MuJoCo MJX, a second implementation of eq. (1)
that shares no code with ``asmc_jax.dynamics``:

* ``put_robot(robot)`` gives an ``mjx.Model`` of a ``Robot`` or a
  ``SerialChain`` (any number of joints). One template model per number of
  joints and dtype is compiled by MuJoCo from ``asmc_jax.io.mjcf`` and cached:
  a chain of bodies, each with one hinge about its local z at its origin,
  which is what both a DH ``Robot`` and a ``SerialChain`` are once their
  joint frames are the bodies. The fields that carry the parameters
  (``PARAMETER_FIELDS``) are then recomputed with ``jax.numpy`` from the
  robot, so ``put_robot`` traces, ``vmap``s over a batched robot and
  differentiates. Fields MuJoCo derives from the inertias for the constraint
  solver only (``body_invweight0``, ``dof_invweight0``, ``dof_M0``,
  ``stat.meaninertia``) keep the template's values: the constraint and contact
  stages are disabled, so nothing reads them.
* ``put_robots(robots)`` batches the parameter fields only and returns the
  ``in_axes`` pytree to ``vmap`` with (``batched_in_axes``): a batch over
  perturbed parameters vmaps over the model fields that carry them.
* ``forward_dynamics(model, q, qd, tau)``: q'' from ``mjx.forward`` with the
  torque in ``qfrc_applied``; no contact, no constraint row, so no solver runs
  (MJX returns ``qacc_smooth``) and gradients pass straight through. This is the
  plant backend ``"mjx"`` of ``asmc_jax.plants``.
* ``mass_matrix``, ``bias_forces``, ``inverse_dynamics``: M(q), C(q, q') q' +
  g(q) and tau = M q'' + C q' + g from MJX, for a controller model computed by
  MuJoCo and for tests.

Precision: the model's floats take the robot's dtype and every result is
returned in the dtype of ``q``. (With 64-bit JAX enabled, a few constants that
MJX creates internally are float64, so a float32 model is partly evaluated in
float64 there.)

Integration: the rollout integrates the MJX plant with its own integrator
(``asmc_jax.control.integrators``, RK4 by default) around ``forward_dynamics``, exactly
as it integrates the pure-JAX plant, so the two plants differ only in how
eq. (1) is evaluated.

Cost: the MJX plant is the independent check, not the fast path. On CPU a
closed-loop step with it is about two orders of magnitude slower than with
the pure-JAX plant, and it compiles several times longer
(``benchmarks/mjx_vs_jax.py`` measures both on any device).
"""

import contextlib
import functools
import io
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

# Without the optional warp-lang, importing MJX prints two notices to stdout.
with contextlib.redirect_stdout(io.StringIO()):
  from mujoco import mjx  # pylint: disable=g-import-not-at-top

from asmc_jax.io import mjcf
from asmc_jax.model.robot import Robot

# mjx.Model fields that put_robot recomputes from a robot (opt.gravity besides).
PARAMETER_FIELDS = ("body_pos", "body_quat", "body_ipos", "body_iquat",
                    "body_mass", "body_inertia", "body_subtreemass")


def _placeholder_robot(num_joints: int) -> Robot:
  """A robot of the given size whose values only fix the model's structure.

  The template serves a ``SerialChain`` of as many joints too: its bodies,
  hinges (local z, at the body origin) and sites are the same; only
  ``PARAMETER_FIELDS`` differ, and ``put_robot`` replaces them.
  """
  n = num_joints
  full = lambda v: np.full(n, v)
  return Robot(dh_d=full(0.1), dh_a=full(0.1), dh_alpha=full(0.5),
               theta_offset=full(0.0), mass=full(1.0), com=np.full((n, 3), 0.01),
               inertia=np.tile(np.diag([2.0, 3.0, 4.0]) * 1e-3, (n, 1, 1)),
               gravity=np.asarray(9.807))


def _cast_floats(tree, dtype):
  def cast(x):
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
      return x.astype(dtype)
    return x
  return jax.tree.map(cast, tree)


@functools.lru_cache(maxsize=None)
def template_model(num_joints: int, dtype_name: str) -> mjx.Model:
  """The cached ``mjx.Model`` of an n-joint chain, floats in ``dtype_name``."""
  with jax.ensure_compile_time_eval():
    mj_model = mjcf.to_mjmodel(_placeholder_robot(num_joints), actuators=False)
    return _cast_floats(mjx.put_model(mj_model, impl="jax"), jnp.dtype(dtype_name))


@functools.lru_cache(maxsize=None)
def _template_data(num_joints: int, dtype_name: str) -> mjx.Data:
  with jax.ensure_compile_time_eval():
    data = mjx.make_data(template_model(num_joints, dtype_name), impl="jax")
    return _cast_floats(data, jnp.dtype(dtype_name))


def _parameter_fields(robot) -> tuple[dict, jax.Array]:
  """The values of ``PARAMETER_FIELDS`` and the gravity vector for ``robot``.

  ``robot`` is an unbatched ``Robot`` or ``SerialChain``.

  Row 0 of every body field is MuJoCo's world body.
  """
  place = mjcf.body_placements(robot)
  inertial = mjcf.principal_inertias(robot)
  dtype = robot.mass.dtype
  zero3 = jnp.zeros((1, 3), dtype)
  identity = jnp.array([[1.0, 0.0, 0.0, 0.0]], dtype)
  world = lambda first, x: jnp.concatenate([first, x])
  mass = inertial.mass
  subtree = jnp.cumsum(mass[::-1])[::-1]  # a chain: body i carries bodies i..n
  fields = dict(
      body_pos=world(zero3, place.pos),
      body_quat=world(identity, place.quat),
      body_ipos=world(zero3, inertial.pos),
      body_iquat=world(identity, inertial.quat),
      body_mass=world(jnp.zeros(1, dtype), mass),
      body_inertia=world(zero3, inertial.diag),
      body_subtreemass=world(subtree[:1], subtree),
  )
  gravity = jnp.stack([jnp.zeros_like(robot.gravity), jnp.zeros_like(robot.gravity),
                       -robot.gravity])
  return fields, gravity


def _replace_parameters(model: mjx.Model, fields: dict, gravity) -> mjx.Model:
  return model.replace(opt=model.opt.replace(gravity=gravity), **fields)


def put_robot(robot) -> mjx.Model:
  """The ``mjx.Model`` of an unbatched ``robot``; traceable, so ``vmap`` batches it.

  Args:
    robot: a ``Robot`` or a ``SerialChain`` (concrete or traced), unbatched:
      ``mass`` of shape (n,).

  Returns:
    the cached template model with ``PARAMETER_FIELDS`` and ``opt.gravity``
    computed from ``robot``.
  """
  if robot.mass.ndim != 1:
    raise ValueError(
        f"put_robot needs an unbatched Robot or SerialChain (mass of shape (n,)), got shape "
        f"{robot.mass.shape}; use put_robots or jax.vmap(put_robot) for a batch")
  model = template_model(robot.num_joints, jnp.dtype(robot.mass.dtype).name)
  return _replace_parameters(model, *_parameter_fields(robot))


def batched_in_axes(model: mjx.Model, axis: Optional[int] = 0) -> mjx.Model:
  """The ``in_axes`` pytree that maps ``axis`` over the parameter fields only."""
  axes = jax.tree.map(lambda _: None, model)
  axes = axes.replace(opt=axes.opt.replace(gravity=axis),
                      **{name: axis for name in PARAMETER_FIELDS})
  return axes


def put_robots(robots) -> tuple[mjx.Model, mjx.Model]:
  """One ``mjx.Model`` for a batch of robots, batched in its parameter fields only.

  Args:
    robots: a ``Robot`` or a ``SerialChain`` with a leading batch axis B on
      every leaf.

  Returns:
    model: the template with ``PARAMETER_FIELDS`` of shape (B, nbody, ...) and
      ``opt.gravity`` of shape (B, 3); every other field unbatched.
    in_axes: ``batched_in_axes(model)``, for ``jax.vmap(..., in_axes=(in_axes, ...))``.
  """
  if robots.mass.ndim != 2:
    raise ValueError(
        f"put_robots needs a batched Robot or SerialChain (mass of shape (B, n)), got shape "
        f"{robots.mass.shape}")
  model = template_model(robots.mass.shape[-1], jnp.dtype(robots.mass.dtype).name)
  model = _replace_parameters(model, *jax.vmap(_parameter_fields)(robots))
  return model, batched_in_axes(model)


def _data(model: mjx.Model, q: jax.Array, **fields) -> mjx.Data:
  """Zero ``mjx.Data`` of a ``put_robot`` model with qpos = q and ``fields`` set."""
  data = _template_data(model.nq, jnp.dtype(q.dtype).name)
  return data.replace(qpos=q, **fields)


def forward_dynamics(model: mjx.Model, q: jax.Array, qd: jax.Array,
                     tau: jax.Array) -> jax.Array:
  """Joint accelerations under applied torques, eq. (3), by ``mjx.forward``.

  Args:
    model: from ``put_robot``.
    q, qd: (n,) joint angles and rates.
    tau: (n,) applied (actuator) torques, put in ``qfrc_applied``.

  Returns:
    qdd: (n,) M^{-1} (tau - C qd - g).
  """
  with jax.named_scope("mjx_forward_dynamics"):
    data = mjx.forward(model, _data(model, q, qvel=qd, qfrc_applied=tau))
    return data.qacc.astype(q.dtype)


def mass_matrix(model: mjx.Model, q: jax.Array) -> jax.Array:
  """M(q), eq. (20), by MJX's composite rigid body algorithm: (n, n)."""
  with jax.named_scope("mjx_mass_matrix"):
    data = _data(model, q)
    data = mjx.crb(model, mjx.com_pos(model, mjx.kinematics(model, data)))
    return mjx.full_m(model, data).astype(q.dtype)


def bias_forces(model: mjx.Model, q: jax.Array, qd: jax.Array) -> jax.Array:
  """C(q, qd) qd + g(q), eqs. (21)-(22), MJX's ``qfrc_bias``: (n,)."""
  with jax.named_scope("mjx_bias_forces"):
    data = _data(model, q, qvel=qd)
    data = mjx.com_pos(model, mjx.kinematics(model, data))
    return mjx.rne(model, mjx.com_vel(model, data)).qfrc_bias.astype(q.dtype)


def inverse_dynamics(model: mjx.Model, q: jax.Array, qd: jax.Array,
                     qdd: jax.Array) -> jax.Array:
  """tau = M(q) qdd + C(q, qd) qd + g(q), eq. (1), by ``mjx.inverse``: (n,)."""
  with jax.named_scope("mjx_inverse_dynamics"):
    data = mjx.inverse(model, _data(model, q, qvel=qd, qacc=qdd))
    return data.qfrc_inverse.astype(q.dtype)

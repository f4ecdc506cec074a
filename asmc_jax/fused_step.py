"""The closed loop of ``rollout`` as straight-line code on per-joint scalars.

The fused engine (``asmc_jax.fused``) runs this step, one rollout per GPU
thread or as XLA vector code on (B,) arrays. Every per-joint quantity is a
scalar (or an array of one shape, one entry per rollout): the dynamics are
the recursive Newton-Euler algorithm (``_rnea``), the composite rigid body
algorithm (``_crba``, eq. (20)) and an unrolled Cholesky solve, as in
``asmc_jax.dynamics``; the control law is ``controllers.sliding_mode_law``,
the fault ``faults.actuator_torque``, the integrators those of
``asmc_jax.integrators`` and the metrics ``metrics.update``.

A rollout's inputs are named scalar columns (``columns``): the plant's and
the model's per-link constants (computed once per robot, as ``_arm_rows``),
gains, reference, fault and initial state.
"""

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax import controllers
from asmc_jax import faults as faults_lib
from asmc_jax import integrators
from asmc_jax import linalg
from asmc_jax import metrics as metrics_lib
from asmc_jax.dynamics import body_inertias
from asmc_jax.integrators import INTEGRATORS
from asmc_jax.robot import Robot
from asmc_jax.rollout import RolloutConfig
from asmc_jax.trajectory import Sinusoid

# --- Per-joint vectors ---------------------------------------------------------


@jax.tree_util.register_pytree_node_class
class JointVector(tuple):
  """A tuple of n per-joint scalars with elementwise +, -, * and /.

  Lets the array-generic integrators of ``asmc_jax.integrators`` run on
  per-joint scalars unchanged.
  """

  def _map(self, other, op):
    if isinstance(other, JointVector):
      return JointVector(op(a, b) for a, b in zip(self, other))
    return JointVector(op(a, other) for a in self)

  def __add__(self, other):
    return self._map(other, lambda a, b: a + b)

  __radd__ = __add__

  def __sub__(self, other):
    return self._map(other, lambda a, b: a - b)

  def __rsub__(self, other):
    return self._map(other, lambda a, b: b - a)

  def __mul__(self, other):
    return self._map(other, lambda a, b: a * b)

  __rmul__ = __mul__

  def __truediv__(self, other):
    return self._map(other, lambda a, b: a / b)

  def __neg__(self):
    return JointVector(-a for a in self)

  def tree_flatten(self):
    return tuple(self), None

  @classmethod
  def tree_unflatten(cls, _, children):
    return cls(children)


# --- Scalar 3-vector algebra -----------------------------------------------------


def _add(u, v):
  return (u[0] + v[0], u[1] + v[1], u[2] + v[2])


def _scale(s, v):
  return (s * v[0], s * v[1], s * v[2])


def _cross(u, v):
  return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def _mat_vec(m, v):
  return tuple(m[k][0] * v[0] + m[k][1] * v[1] + m[k][2] * v[2] for k in range(3))


class _Joint(NamedTuple):
  """B_i in B_{i-1}: rotation Rx(alpha_{i-1}) Rz(theta_i), origin (a_{i-1}, 0, d_{i-1}).

  Twist and offset are None for the first joint (no parent link).
  """

  cos: jax.Array
  sin: jax.Array
  cos_twist: Optional[jax.Array]
  sin_twist: Optional[jax.Array]
  a: Optional[jax.Array]
  d: Optional[jax.Array]


class _Body(NamedTuple):
  """Link inertia in its joint frame B_i: mass, centroid (3-tuple), 3 x 3 inertia about it."""

  mass: jax.Array
  com: tuple
  inertia: tuple


class _Arm(NamedTuple):
  """Per-link constants of one robot as scalars (see ``_TABLE``)."""

  theta_offset: tuple
  cos_twist: tuple
  sin_twist: tuple
  a: tuple
  d: tuple
  bodies: tuple
  gravity: jax.Array


def _joints(arm: _Arm, q) -> list[_Joint]:
  joints = []
  for i, qi in enumerate(q):
    theta = qi + arm.theta_offset[i]
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    if i == 0:
      joints.append(_Joint(cos, sin, None, None, None, None))
    else:
      joints.append(_Joint(cos, sin, arm.cos_twist[i], arm.sin_twist[i], arm.a[i], arm.d[i]))
  return joints


def _to_child(j: _Joint, v):
  """R^T v."""
  x, y, z = v
  if j.cos_twist is not None:
    y, z = j.cos_twist * y + j.sin_twist * z, j.cos_twist * z - j.sin_twist * y
  return (j.cos * x + j.sin * y, j.cos * y - j.sin * x, z)


def _to_parent(j: _Joint, v):
  """R v."""
  x, y, z = v
  x, y = j.cos * x - j.sin * y, j.sin * x + j.cos * y
  if j.cos_twist is not None:
    y, z = j.cos_twist * y - j.sin_twist * z, j.sin_twist * y + j.cos_twist * z
  return (x, y, z)


def _cross_offset(v, j: _Joint):
  """v x p for p = (a, 0, d)."""
  return (v[1] * j.d, v[2] * j.a - v[0] * j.d, -v[1] * j.a)


def _offset_cross(j: _Joint, v):
  """p x v for p = (a, 0, d)."""
  return (-j.d * v[1], j.d * v[0] - j.a * v[2], j.a * v[1])


def _rnea(arm: _Arm, joints, qd, qdd) -> list:
  """tau of eq. (1) by recursive Newton-Euler, as n scalars; ``qdd`` None is q'' = 0."""
  n = len(joints)
  zero = jnp.zeros_like(joints[0].cos)
  accel = (zero, zero, arm.gravity + zero)
  omega = (zero, zero, qd[0])
  omega_dot = (zero, zero, zero if qdd is None else qdd[0])
  forces, moments = [], []
  for i in range(n):
    j = joints[i]
    if i:
      accel = _to_child(j, _add(_add(accel, _cross_offset(omega_dot, j)),
                                _cross(omega, _cross_offset(omega, j))))
      omega_in = _to_child(j, omega)
      omega = (omega_in[0], omega_in[1], omega_in[2] + qd[i])
      turned = _to_child(j, omega_dot)
      omega_dot = (turned[0] + omega_in[1] * qd[i], turned[1] - omega_in[0] * qd[i],
                   turned[2] if qdd is None else turned[2] + qdd[i])
    body = arm.bodies[i]
    accel_com = _add(_add(accel, _cross(omega_dot, body.com)),
                     _cross(omega, _cross(omega, body.com)))
    force = _scale(body.mass, accel_com)
    moment = _add(_add(_mat_vec(body.inertia, omega_dot),
                       _cross(omega, _mat_vec(body.inertia, omega))),
                  _cross(body.com, force))
    forces.append(force)
    moments.append(moment)
  tau = [None] * n
  force, moment = forces[-1], moments[-1]
  tau[-1] = moment[2]
  for i in reversed(range(n - 1)):
    j = joints[i + 1]
    child_force = _to_parent(j, force)
    moment = _add(_add(moments[i], _to_parent(j, moment)), _offset_cross(j, child_force))
    force = _add(forces[i], child_force)
    tau[i] = moment[2]
  return tau


# Symmetric 3 x 3 matrices are 6-tuples (xx, yy, zz, xy, xz, yz).


def _sym_turn(c, s, a_, b_, aa, bb, ab):
  """A plane rotation (c, s) of a symmetric matrix: in-plane aa, bb, ab; couplings a_, b_."""
  cc, ss, cs = c * c, s * s, c * s
  return (cc * aa - 2.0 * cs * ab + ss * bb, ss * aa + 2.0 * cs * ab + cc * bb,
          cs * (aa - bb) + (cc - ss) * ab, c * a_ - s * b_, s * a_ + c * b_)


def _sym_to_parent(j: _Joint, m):
  """R S R^T for R = Rx(alpha) Rz(theta)."""
  xx, yy, zz, xy, xz, yz = m
  xx, yy, xy, xz, yz = _sym_turn(j.cos, j.sin, xz, yz, xx, yy, xy)
  if j.cos_twist is not None:
    yy, zz, yz, xy, xz = _sym_turn(j.cos_twist, j.sin_twist, xy, xz, yy, zz, yz)
  return (xx, yy, zz, xy, xz, yz)


def _crba(arm: _Arm, joints) -> list:
  """M(q) of eq. (20) by the composite rigid body algorithm: n x n nested list."""
  n = len(joints)
  comp_m, comp_h, comp_i = [None] * n, [None] * n, [None] * n
  first, about_origin = [], []
  for body in arm.bodies:
    first.append(_scale(body.mass, body.com))
    x, y, z = body.com
    sq = x * x + y * y + z * z
    skew_sq = (sq - x * x, sq - y * y, sq - z * z, -x * y, -x * z, -y * z)
    inertia = body.inertia
    central = (inertia[0][0], inertia[1][1], inertia[2][2], inertia[0][1], inertia[0][2],
               inertia[1][2])
    about_origin.append(tuple(c + body.mass * s for c, s in zip(central, skew_sq)))
  comp_m[-1], comp_h[-1], comp_i[-1] = arm.bodies[-1].mass, first[-1], about_origin[-1]
  for i in reversed(range(n - 1)):
    j = joints[i + 1]
    m_c = comp_m[i + 1]
    h = _to_parent(j, comp_h[i + 1])
    dot = j.a * h[0] + j.d * h[2]
    # m_c [p]^T[p] + 2 (p.h) I - h p^T - p h^T for p = (a, 0, d).
    shift = (m_c * (j.d * j.d) + 2.0 * j.d * h[2], m_c * (j.a * j.a + j.d * j.d) + 2.0 * dot,
             m_c * (j.a * j.a) + 2.0 * j.a * h[0], -j.a * h[1],
             -m_c * (j.a * j.d) - (h[0] * j.d + j.a * h[2]), -h[1] * j.d)
    comp_m[i] = arm.bodies[i].mass + m_c
    comp_h[i] = _add(_add(first[i], h), (m_c * j.a, jnp.zeros_like(m_c), m_c * j.d))
    turned = _sym_to_parent(j, comp_i[i + 1])
    comp_i[i] = tuple(a + b + c for a, b, c in zip(about_origin[i], turned, shift))
  entries = [[None] * n for _ in range(n)]
  for i in range(n):
    _, _, zz, _, xz, yz = comp_i[i]
    moment = (xz, yz, zz)
    force = (-comp_h[i][1], comp_h[i][0], jnp.zeros_like(zz))
    entries[i][i] = zz
    for k in reversed(range(i)):
      j = joints[k + 1]
      force = _to_parent(j, force)
      moment = _add(_to_parent(j, moment), _offset_cross(j, force))
      entries[i][k] = entries[k][i] = moment[2]
  return entries


def _forward_dynamics(arm: _Arm, q, qd, tau) -> JointVector:
  """q'' = M^{-1}(tau - C q' - g), eq. (3)."""
  joints = _joints(arm, q)
  bias = _rnea(arm, joints, qd, None)
  rhs = [t - b for t, b in zip(tau, bias)]
  return JointVector(linalg.cholesky_solve_entries(_crba(arm, joints), rhs))


# --- Parameter table: one column per rollout ---------------------------------


def _arm_rows(robot: Robot) -> dict:
  """The per-link constants of ``_Arm`` for one unbatched robot, by name."""
  mass, com, inertia = body_inertias(robot)
  n = robot.num_joints
  rows = {"gravity": robot.gravity}
  for i in range(n):
    parent = max(i - 1, 0)
    rows[f"theta_offset{i}"] = robot.theta_offset[i]
    rows[f"cos_twist{i}"] = jnp.cos(robot.dh_alpha[parent])
    rows[f"sin_twist{i}"] = jnp.sin(robot.dh_alpha[parent])
    rows[f"a{i}"] = robot.dh_a[parent]
    rows[f"d{i}"] = robot.dh_d[parent]
    rows[f"mass{i}"] = mass[i]
    for k in range(3):
      rows[f"com{i}_{k}"] = com[i, k]
      for l in range(3):
        rows[f"inertia{i}_{k}{l}"] = inertia[i, k, l]
  return rows


def _arm(get, prefix: str, n: int) -> _Arm:
  row = lambda name: get(f"{prefix}.{name}")
  bodies = tuple(
      _Body(row(f"mass{i}"), tuple(row(f"com{i}_{k}") for k in range(3)),
            tuple(tuple(row(f"inertia{i}_{k}{l}") for l in range(3)) for k in range(3)))
      for i in range(n))
  per_link = lambda name: tuple(row(f"{name}{i}") for i in range(n))
  return _Arm(per_link("theta_offset"), per_link("cos_twist"), per_link("sin_twist"),
              per_link("a"), per_link("d"), bodies, row("gravity"))



def columns(plant, model, gains, fault, reference, q0, qd0) -> dict:
  """All per-rollout inputs as named scalars (unbatched)."""
  out = {}
  for prefix, robot in (("plant", plant), ("model", model)):
    out.update({f"{prefix}.{k}": v for k, v in _arm_rows(robot).items()})
  for name, value in list(gains._asdict().items()) + list(reference._asdict().items()):
    for i in range(value.shape[-1]):
      out[f"{name}{i}"] = value[i]
  for i in range(fault.phi.shape[-1]):
    out[f"phi{i}"] = fault.phi[i]
    out[f"q0{i}"] = q0[i]
    out[f"qd0{i}"] = qd0[i]
  out["onset"] = fault.onset
  return out


# --- One control sample on per-joint scalars ----------------------------------


STAGE_FORMS = {"loop": integrators.looped_rk4, "unrolled": integrators.unrolled_rk4}


def _metric_layout(n: int, dtype):
  """(name, per_joint, initial value) of every ``Accumulator`` field."""
  with jax.ensure_compile_time_eval():
    acc = metrics_lib.init(n, dtype)
  return [(name, np.ndim(value) == 1, np.asarray(value).reshape(-1)[0])
          for name, value in acc._asdict().items()]


def step_fn(config: RolloutConfig, n: int, dtype, stage_form: str = "loop",
            differentiable: bool = False):
  """The scan body of ``rollout`` on per-joint scalars: ``(step, init)``.

  ``step(k, carry, get) -> carry`` is control sample k: the control law
  (``controllers.sliding_mode_law``, eqs. (6), (8), (11), (25)) with the
  controller's inverse dynamics by ``_rnea``, the fault (eq. (2)), the plant's
  integrator on ``_forward_dynamics``, the divergence check and freeze and
  ``metrics.update``, as ``rollout``'s step does on arrays. ``get(name)``
  reads one input column (see ``columns``) and ``init(get)`` is the carry at
  k = 0. Every value is a scalar or an array of one shape (one per rollout).

  ``differentiable`` swaps ``looped_rk4`` for ``looped_rk4_adjoint`` (same
  values; a reverse mode that Pallas' Triton lowering takes).
  """
  dt = jnp.asarray(config.dt, dtype)
  layout = _metric_layout(n, dtype)
  rk4 = STAGE_FORMS[stage_form]
  if differentiable and stage_form == "loop":
    rk4 = integrators.looped_rk4_adjoint
  integrate = dict(INTEGRATORS, rk4=rk4)[config.integrator]
  h = config.dt / config.plant_substeps

  def plant_step(plant, q, qd, tau_a):
    substep = lambda _, s: integrate(_forward_dynamics, plant, s[0], s[1], tau_a, h)
    if config.plant_substeps == 1:
      return substep(0, (q, qd))
    return jax.lax.fori_loop(0, config.plant_substeps, substep, (q, qd))

  def step(k, carry, get):
    q, qd, psi_hat, acc = carry
    plant, model = _arm(get, "plant", n), _arm(get, "model", n)
    t = k.astype(dtype) * dt
    laws = []
    for i in range(n):
      gains = controllers.Gains(*(get(f"{f}{i}") for f in controllers.Gains._fields))
      desired = Sinusoid(*(get(f"{f}{i}") for f in Sinusoid._fields)).at(t)
      laws.append(controllers.sliding_mode_law(gains, psi_hat[i], q[i], qd[i], desired, dt,
                                               config.switching))
    tau = _rnea(model, _joints(model, q), qd, [law.accel for law in laws])  # eqs. (8) / (25)
    fault = lambda i: faults_lib.Fault(get(f"phi{i}"), get("onset"))
    tau_a = JointVector(faults_lib.actuator_torque(fault(i), t, tau[i]) for i in range(n))
    q_next, qd_next = plant_step(plant, JointVector(q), JointVector(qd), tau_a)
    ok = None
    for i in range(n):
      ok_i = (jnp.isfinite(q_next[i]) & jnp.isfinite(qd_next[i]) & jnp.isfinite(tau[i])
              & (jnp.abs(q_next[i]) <= config.position_limit)
              & (jnp.abs(qd_next[i]) <= config.velocity_limit))
      ok = ok_i if ok is None else ok & ok_i
    shared = {name: acc[name] for name, per_joint, _ in layout if not per_joint}
    diverged = shared["diverged"] | ~ok
    new_acc = {}
    for i in range(n):
      joint_acc = metrics_lib.Accumulator(**{
          name: acc[name][i] if per_joint else acc[name] for name, per_joint, _ in layout})
      updated = metrics_lib.update(joint_acc, t, laws[i].error, tau[i], dt, config.transient,
                                   k == 0, ~ok)
      for name, per_joint, _ in layout:
        if per_joint:
          new_acc.setdefault(name, []).append(getattr(updated, name))
        elif i == 0:
          new_acc[name] = getattr(updated, name)
    new_acc = {name: tuple(v) if isinstance(v, list) else v for name, v in new_acc.items()}
    keep = lambda old, new: tuple(jnp.where(diverged, o, v) for o, v in zip(old, new))
    psi_next = [law.psi_hat_next for law in laws]
    return (keep(q, q_next), keep(qd, qd_next), keep(psi_hat, psi_next), new_acc)

  def init(get):
    like = get("onset")
    acc = {}
    for name, per_joint, value in layout:
      full = jnp.full(like.shape, value, jnp.asarray(value).dtype)
      acc[name] = tuple(full for _ in range(n)) if per_joint else full
    q0 = tuple(get(f"q0{i}") for i in range(n))
    qd0 = tuple(get(f"qd0{i}") for i in range(n))
    return q0, qd0, tuple(get(f"psi0{i}") for i in range(n)), acc

  return step, init


# --- The carry as rows of one dtype (checkpoints and the adjoint) ---------------


def carry_to_rows(carry, dtype) -> tuple:
  """The carry as a flat tuple of values of ``dtype`` (``diverged`` as 0 / 1)."""
  q, qd, psi_hat, acc = carry
  rows = list(q) + list(qd) + list(psi_hat)
  for value in acc.values():
    values = value if isinstance(value, tuple) else (value,)
    rows.extend(jnp.asarray(v).astype(dtype) for v in values)
  return tuple(rows)


def carry_from_rows(rows, n: int, dtype):
  """Inverse of ``carry_to_rows``."""
  rows = list(rows)
  take = lambda count: [rows.pop(0) for _ in range(count)]
  q, qd, psi_hat = tuple(take(n)), tuple(take(n)), tuple(take(n))
  acc = {}
  for name, per_joint, value in _metric_layout(n, dtype):
    if per_joint:
      acc[name] = tuple(take(n))
    else:
      (row,) = take(1)
      acc[name] = row > 0.5 if np.asarray(value).dtype == bool else row
  return q, qd, psi_hat, acc


def num_state_rows(n: int, dtype) -> int:
  return 3 * n + sum(n if per_joint else 1 for _, per_joint, _ in _metric_layout(n, dtype))


def metric_fields(n: int, dtype) -> list:
  """(name, per_joint) of every ``Metrics`` field."""
  metrics = jax.eval_shape(
      lambda: metrics_lib.finalize(metrics_lib.init(n, dtype), jnp.zeros(n, dtype)))
  return [(name, np.ndim(value) == 1) for name, value in metrics._asdict().items()]


def outputs(carry, n: int, dtype) -> list:
  """Rows written by the kernel: every ``Metrics`` field, per joint or shared."""
  _, _, psi_hat, acc = carry
  per_joint = [metrics_lib.finalize(
      metrics_lib.Accumulator(**{k: (v[i] if isinstance(v, tuple) else v)
                                 for k, v in acc.items()}), psi_hat[i]) for i in range(n)]
  rows = []
  for name, joint_field in metric_fields(n, dtype):
    values = [getattr(m, name) for m in per_joint]
    rows.extend(values if joint_field else values[:1])
  return [jnp.asarray(r).astype(dtype) for r in rows]

"""The closed loop of ``rollout`` as straight-line code on per-joint scalars.

The fused engine (``asmc_jax.engines.fused.engine``) runs this step, one rollout per GPU
thread or as XLA vector code on (B,) arrays. Every per-joint quantity is a
scalar (or an array of one shape, one entry per rollout): the dynamics are
``asmc_jax.dynamics.recursions`` (RNEA, CRBA of eq. (20) and an unrolled
Cholesky solve: the per-joint scalar form of the array API of
``asmc_jax.dynamics``) on the ``prepare``d robot; the control law is ``controllers.sliding_mode_law``,
the fault ``faults.actuator_torque``, the integrators those of
``asmc_jax.control.integrators`` and the metrics ``metrics.update``.

A rollout's inputs are named scalar columns (``columns``): the plant's and
the model's ``dynamics.Arm`` (computed once per robot, ``_arm_rows``),
gains, reference, fault and initial state.
"""

from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.control import controllers
from asmc_jax import dynamics
from asmc_jax.model import faults as faults_lib
from asmc_jax.control import integrators
from asmc_jax.control import metrics as metrics_lib
from asmc_jax.model.chain import SerialChain
from asmc_jax.dynamics.recursions import forward_dynamics, forward_dynamics_adjoint, rnea
from asmc_jax.dynamics.vectors import JointVector
from asmc_jax.control.integrators import INTEGRATORS
from asmc_jax.engines.config import RolloutConfig
from asmc_jax.model.trajectory import Sinusoid

# --- Parameter table: one column per rollout ---------------------------------

# Per-link shape of each field of a prepared robot (``dynamics.prepare``).
LINK_SHAPES = {
    dynamics.Arm: {"theta_offset": (), "cos_twist": (), "sin_twist": (), "a": (), "d": (),
                   "mass": (), "com": (3,), "inertia": (3, 3)},
    dynamics.ChainArm: {"rotation": (3, 3), "translation": (3,), "mass": (), "com": (3,),
                        "inertia": (3, 3), "armature": ()},
}
# Entries within this of 0 or +-1 across a batch count as those constants.
STRUCTURE_ATOL = 1e-12


class ChainStructure(NamedTuple):
  """The fixed entries of a batch of chains' joint placements and armatures (hashable,
  static).

  ``rotation[i][r][c]`` and ``translation[i][k]`` are a constant (0.0, 1.0,
  -1.0) where every chain of the batch has that value, else None (a column);
  ``armature[i]`` is 0.0 where every chain has none.
  The kernel folds the constants away at trace time, so a chain read from a
  file pays only for the entries its geometry needs (the generalisation of
  the DH form's structural zeros).
  """

  rotation: tuple
  translation: tuple
  armature: tuple


def _constant(values: np.ndarray, candidates) -> Optional[float]:
  for c in candidates:
    if np.all(np.abs(values - c) <= STRUCTURE_ATOL):
      return c
  return None


def chain_structure(*chains) -> Optional[ChainStructure]:
  """The ``ChainStructure`` shared by ``chains`` (batched or not). Traced chains fix no
  rotation or translation entry, and an armature only where none of them has one (None is
  static)."""
  n = chains[0].num_joints
  leaves = [x for c in chains for x in (c.rotation, c.translation, c.armature)]
  if any(isinstance(x, jax.core.Tracer) for x in leaves):
    absent = all(c.armature is None for c in chains)
    return ChainStructure(rotation=(((None,) * 3,) * 3,) * n, translation=((None,) * 3,) * n,
                          armature=((0.0 if absent else None),) * n)
  armature = np.concatenate([np.zeros((1, c.num_joints)) if c.armature is None else
                             np.asarray(c.armature, np.float64).reshape(-1, c.num_joints)
                             for c in chains])
  rotation = np.concatenate([np.asarray(c.rotation, np.float64).reshape(-1, c.num_joints, 3, 3)
                             for c in chains])
  translation = np.concatenate([np.asarray(c.translation, np.float64).reshape(
      -1, c.num_joints, 3) for c in chains])
  n = rotation.shape[1]
  return ChainStructure(
      rotation=tuple(tuple(tuple(_constant(rotation[:, i, r, k], (0.0, 1.0, -1.0))
                                 for k in range(3)) for r in range(3)) for i in range(n)),
      translation=tuple(tuple(_constant(translation[:, i, k], (0.0,)) for k in range(3))
                        for i in range(n)),
      armature=tuple(_constant(armature[:, i], (0.0,)) for i in range(n)))


def arm_type(robot) -> type:
  """The prepared form (``dynamics.Arm`` or ``dynamics.ChainArm``) of ``robot``'s type."""
  return dynamics.ChainArm if isinstance(robot, SerialChain) else dynamics.Arm


def _entries(shape):
  return [()] if not shape else [(k,) + rest for k in range(shape[0]) for rest in _entries(shape[1:])]


def _column(name: str, i: int, index: tuple) -> str:
  return f"{name}{i}" + ("_" + "".join(map(str, index)) if index else "")


def _fixed(structure, name: str, i: int, index: tuple):
  """The constant of entry (name, i, index) in ``structure``, or None (a column)."""
  if not isinstance(structure, ChainStructure) or name not in ChainStructure._fields:
    return None
  value = getattr(structure, name)[i]
  for k in index:
    value = value[k]
  return value


def _arm_rows(robot, structure=None) -> dict:
  """The prepared form of one unbatched robot (``dynamics.prepare``) as named scalars,
  less the entries that ``structure`` fixes."""
  arm = dynamics.prepare(robot)
  rows = {"gravity": arm.gravity}
  for name, shape in LINK_SHAPES[type(arm)].items():
    value = getattr(arm, name)
    if value is None:  # no armature: 0 where the structure leaves a column
      value = jnp.zeros((robot.num_joints,) + shape, arm.mass.dtype)
    for i in range(robot.num_joints):
      for index in _entries(shape):
        if _fixed(structure, name, i, index) is None:
          rows[_column(name, i, index)] = value[(i,) + index]
  return rows


def _nested(read, shape, index=()):
  if len(index) == len(shape):
    return read(index)
  return tuple(_nested(read, shape, index + (k,)) for k in range(shape[len(index)]))


def _arm(get, prefix: str, n: int, kind=dynamics.Arm):
  """The prepared robot read back from the columns, as nested tuples of scalars.

  ``kind``: ``dynamics.Arm``, ``dynamics.ChainArm``, or a ``ChainStructure``
  (a ``ChainArm`` whose fixed entries are Python constants).
  """
  arm_kind = dynamics.ChainArm if isinstance(kind, ChainStructure) else kind
  row = lambda name: get(f"{prefix}.{name}")

  def read(name, i, index):
    fixed = _fixed(kind, name, i, index)
    return row(_column(name, i, index)) if fixed is None else fixed

  fields = {name: tuple(_nested(lambda index, i=i, name=name: read(name, i, index), shape)
                        for i in range(n))
            for name, shape in LINK_SHAPES[arm_kind].items()}
  return arm_kind(gravity=row("gravity"), **fields)


def columns(plant, model, gains, fault, reference, q0, qd0, structure=None) -> dict:
  """All per-rollout inputs as named scalars (unbatched); ``structure`` as for ``_arm``."""
  out = {}
  for prefix, robot in (("plant", plant), ("model", model)):
    out.update({f"{prefix}.{k}": v for k, v in _arm_rows(robot, structure).items()})
  for name, value in list(gains._asdict().items()) + list(reference._asdict().items()):
    if value is None:  # an optional gain left out (``Gains.psi_max``)
      continue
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
  """(name, per_joint, initial value) of every ``Accumulator`` field the fused loop
  carries: all but ``metrics.WORLD_METRICS`` (it runs the ideal loop, where they stay 0)."""
  with jax.ensure_compile_time_eval():
    acc = metrics_lib.init(n, dtype)
  return [(name, np.ndim(value) == 1, np.asarray(value).reshape(-1)[0])
          for name, value in acc._asdict().items() if name not in metrics_lib.WORLD_METRICS]


def _accumulator(fields: dict) -> metrics_lib.Accumulator:
  """An ``Accumulator`` of one joint from the carried ``fields``, the world's at 0."""
  zero = jnp.zeros_like(fields["iae"])
  return metrics_lib.Accumulator(**fields,
                                 **{name: zero for name in metrics_lib.WORLD_METRICS})


def gain_fields(gains: controllers.Gains) -> tuple[str, ...]:
  """The ``Gains`` fields given (not None): the gain columns of ``columns``."""
  return tuple(f for f, v in gains._asdict().items() if v is not None)


PAPER_GAIN_FIELDS = controllers.REQUIRED_GAINS


class StepParts(NamedTuple):
  """One control sample in parts; ``step_fn``'s step is, with c = control(k, carry, get),
  ``finish(k, carry, c, integrate(k, carry, actuate(k, c[0], get), get), get)``.

  ``control(k, carry, get) -> (tau_c, e, psi_hat_next)``, three (n,)-tuples: the
  control law (``controllers.sliding_mode_law``, eqs. (6), (8), (11), (25)) with
  the controller's inverse dynamics by ``rnea``. ``actuate(k, tau_c, get) ->
  tau_a``: the fault (eq. (2)). ``integrate(k, carry, tau_a, get) -> (q_next,
  qd_next)``: the plant's integrator on ``plant_dynamics``. ``finish(k, carry,
  controlled, (q_next, qd_next), get) -> carry``: the divergence check and
  freeze and ``metrics.update``. ``init(get)`` is the carry at k = 0;
  ``plant_arm(get)`` the plant as ``forward_dynamics`` takes it;
  ``plant_dynamics(arm, q, qd, tau_a) -> qdd`` the plant's dynamics the
  integrator steps (``forward_dynamics``, or ``forward_dynamics_adjoint``).
  """

  control: Callable
  actuate: Callable
  integrate: Callable
  finish: Callable
  init: Callable
  plant_arm: Callable
  plant_dynamics: Callable


def step_fn(config: RolloutConfig, n: int, dtype, stage_form: str = "loop",
            differentiable: bool = False, kind: type = dynamics.Arm,
            gains_given: tuple[str, ...] = PAPER_GAIN_FIELDS, dynamics_adjoint: bool = False):
  """The scan body of ``rollout`` on per-joint scalars: ``(step, init)``.

  ``step(k, carry, get) -> carry`` is control sample k, ``step_parts``' four
  parts in turn (``StepParts``), as ``rollout``'s step does on arrays.
  """
  parts = step_parts(config, n, dtype, stage_form, differentiable, kind, gains_given,
                     dynamics_adjoint)

  def step(k, carry, get):
    controlled = parts.control(k, carry, get)
    tau_a = parts.actuate(k, controlled[0], get)
    return parts.finish(k, carry, controlled, parts.integrate(k, carry, tau_a, get), get)

  return step, parts.init


def step_parts(config: RolloutConfig, n: int, dtype, stage_form: str = "loop",
               differentiable: bool = False, kind: type = dynamics.Arm,
               gains_given: tuple[str, ...] = PAPER_GAIN_FIELDS,
               dynamics_adjoint: bool = False) -> StepParts:
  """The parts of ``step_fn``'s step on per-joint scalars (``StepParts``).

  ``get(name)`` reads one input column (see ``columns``). Every value is a
  scalar or an array of one shape (one per rollout). ``differentiable`` swaps
  ``looped_rk4`` for ``looped_rk4_adjoint`` (same values; a reverse mode that
  Pallas' Triton lowering takes); ``dynamics_adjoint`` swaps the plant's
  ``forward_dynamics`` for ``forward_dynamics_adjoint`` (same values;
  derivatives through the RNEA). ``kind`` is the robots' prepared form
  (``arm_type``: ``dynamics.Arm`` for a DH ``Robot``, ``dynamics.ChainArm``
  for a ``SerialChain``) or a ``ChainStructure``. ``gains_given`` names the
  gain columns (``gain_fields``).
  """
  dt = jnp.asarray(config.dt, dtype)
  layout = _metric_layout(n, dtype)
  rk4 = STAGE_FORMS[stage_form]
  if differentiable and stage_form == "loop":
    rk4 = integrators.looped_rk4_adjoint
  integrator = dict(INTEGRATORS, rk4=rk4)[config.integrator]
  plant_dynamics = forward_dynamics_adjoint if dynamics_adjoint else forward_dynamics
  h = config.dt / config.plant_substeps

  def plant_step(plant, q, qd, tau_a):
    substep = lambda _, s: integrator(plant_dynamics, plant, s[0], s[1], tau_a, h)
    if config.plant_substeps == 1:
      return substep(0, (q, qd))
    return jax.lax.fori_loop(0, config.plant_substeps, substep, (q, qd))

  def control(k, carry, get):
    q, qd, psi_hat, _ = carry
    model = _arm(get, "model", n, kind)
    t = k.astype(dtype) * dt
    laws = []
    for i in range(n):
      gains = controllers.Gains(**{f: get(f"{f}{i}") for f in gains_given})
      desired = Sinusoid(*(get(f"{f}{i}") for f in Sinusoid._fields)).at(t)
      laws.append(controllers.sliding_mode_law(gains, psi_hat[i], q[i], qd[i], desired, dt,
                                               config.switching))
    tau = rnea(model, dynamics.placements(model, q), qd, [law.accel for law in laws])  # eqs. (8) / (25)
    return (tuple(tau[i] for i in range(n)), tuple(law.error for law in laws),
            tuple(law.psi_hat_next for law in laws))

  def actuate(k, tau, get):
    t = k.astype(dtype) * dt
    fault = lambda i: faults_lib.Fault(get(f"phi{i}"), get("onset"))
    return JointVector(faults_lib.actuator_torque(fault(i), t, tau[i]) for i in range(n))

  def plant_arm(get):
    return _arm(get, "plant", n, kind)

  def integrate(k, carry, tau_a, get):
    del k
    q, qd, _, _ = carry
    return plant_step(plant_arm(get), JointVector(q), JointVector(qd), JointVector(tau_a))

  def finish(k, carry, controlled, integrated, get):
    del get
    q, qd, psi_hat, acc = carry
    tau, error, psi_next = controlled
    q_next, qd_next = integrated
    t = k.astype(dtype) * dt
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
      joint_acc = _accumulator({
          name: acc[name][i] if per_joint else acc[name] for name, per_joint, _ in layout})
      updated = metrics_lib.update(joint_acc, t, error[i], tau[i], dt, config.transient,
                                   k == 0, ~ok)
      for name, per_joint, _ in layout:
        if per_joint:
          new_acc.setdefault(name, []).append(getattr(updated, name))
        elif i == 0:
          new_acc[name] = getattr(updated, name)
    new_acc = {name: tuple(v) if isinstance(v, list) else v for name, v in new_acc.items()}
    keep = lambda old, new: tuple(jnp.where(diverged, o, v) for o, v in zip(old, new))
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

  return StepParts(control, actuate, integrate, finish, init, plant_arm, plant_dynamics)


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
  """(name, per_joint) of every ``Metrics`` field the kernel writes (all but
  ``metrics.WORLD_METRICS``)."""
  metrics = jax.eval_shape(
      lambda: metrics_lib.finalize(metrics_lib.init(n, dtype), jnp.zeros(n, dtype)))
  return [(name, np.ndim(value) == 1) for name, value in metrics._asdict().items()
          if name not in metrics_lib.WORLD_METRICS]


def outputs(carry, n: int, dtype) -> list:
  """Rows written by the kernel: every ``Metrics`` field, per joint or shared."""
  _, _, psi_hat, acc = carry
  per_joint = [metrics_lib.finalize(
      _accumulator({k: (v[i] if isinstance(v, tuple) else v) for k, v in acc.items()}),
      psi_hat[i]) for i in range(n)]
  rows = []
  for name, joint_field in metric_fields(n, dtype):
    values = [getattr(m, name) for m in per_joint]
    rows.extend(values if joint_field else values[:1])
  return [jnp.asarray(r).astype(dtype) for r in rows]

"""The fused engine's side of the closed loop: inputs as per-rollout columns.

The fused engine (``asmc_jax.fused``) runs ``closed_loop.control_sample``
(the step the XLA engine scans too), one rollout per GPU thread or as XLA
vector code on (B,) arrays. Here: the columns a rollout's inputs become
(``columns``: the plant's and the model's ``dynamics.Arm``, computed once
per robot by ``_arm_rows``; gains, reference, fault and initial state), the
step reading them (``step_fn``), and the state as rows of one dtype for the
checkpoints and the adjoint.
"""

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax import closed_loop
from asmc_jax import controllers
from asmc_jax import dynamics
from asmc_jax import faults as faults_lib
from asmc_jax import integrators
from asmc_jax import metrics as metrics_lib
from asmc_jax.dynamics.recursions import forward_dynamics
from asmc_jax.robot import Robot
from asmc_jax.rollout import RolloutConfig
from asmc_jax.trajectory import Sinusoid

# --- Parameter table: one column per rollout ---------------------------------

PER_LINK = ("theta_offset", "cos_twist", "sin_twist", "a", "d", "mass")


def _arm_rows(robot: Robot) -> dict:
  """The ``Arm`` of one unbatched robot (``dynamics.prepare``) as named scalars."""
  arm = dynamics.prepare(robot)
  rows = {"gravity": arm.gravity}
  for i in range(robot.num_joints):
    for name in PER_LINK:
      rows[f"{name}{i}"] = getattr(arm, name)[i]
    for k in range(3):
      rows[f"com{i}_{k}"] = arm.com[i, k]
      for l in range(3):
        rows[f"inertia{i}_{k}{l}"] = arm.inertia[i, k, l]
  return rows


def _arm(get, prefix: str, n: int) -> dynamics.Arm:
  """The ``Arm`` read back from the columns, as nested tuples of scalars."""
  row = lambda name: get(f"{prefix}.{name}")
  per_link = {name: tuple(row(f"{name}{i}") for i in range(n)) for name in PER_LINK}
  com = tuple(tuple(row(f"com{i}_{k}") for k in range(3)) for i in range(n))
  inertia = tuple(tuple(tuple(row(f"inertia{i}_{k}{l}") for l in range(3)) for k in range(3))
                  for i in range(n))
  return dynamics.Arm(com=com, inertia=inertia, gravity=row("gravity"), **per_link)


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


def step_fn(config: RolloutConfig, n: int, dtype, stage_form: str = "loop",
            differentiable: bool = False):
  """``closed_loop.control_sample`` on the columns: ``(step, init)``.

  ``step(k, state, get) -> state`` is control sample k with every input read
  from the columns (``get(name)``, see ``columns``): the plant's and the
  model's ``Arm``, gains, the ``Sinusoid`` reference, the fault. ``init(get)``
  is the ``closed_loop.LoopState`` at k = 0. Every value is a scalar or an
  array of one shape (one per rollout).

  ``differentiable`` swaps ``looped_rk4`` for ``looped_rk4_adjoint`` (same
  values; a reverse mode that Pallas' Triton lowering takes).
  """
  dt = jnp.asarray(config.dt, dtype)
  rk4 = STAGE_FORMS[stage_form]
  if differentiable and stage_form == "loop":
    rk4 = integrators.looped_rk4_adjoint
  plant_step = closed_loop.plant_step(config, forward_dynamics, rk4)

  def step(k, state, get):
    plant, model = _arm(get, "plant", n), _arm(get, "model", n)
    t = k.astype(dtype) * dt
    gains = [controllers.Gains(*(get(f"{f}{i}") for f in controllers.Gains._fields))
             for i in range(n)]
    desired = [Sinusoid(*(get(f"{f}{i}") for f in Sinusoid._fields)).at(t) for i in range(n)]
    fault = [faults_lib.Fault(get(f"phi{i}"), get("onset")) for i in range(n)]
    state, _ = closed_loop.control_sample(
        config, state, k, t, dt, model=model, gains=gains, desired=desired, fault=fault,
        plant=lambda q, qd, tau_a: plant_step(plant, q, qd, tau_a))
    return state

  def init(get):
    return closed_loop.init_state([get(f"q0{i}") for i in range(n)],
                                  [get(f"qd0{i}") for i in range(n)],
                                  [get(f"psi0{i}") for i in range(n)], dtype)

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


def carry_from_rows(rows, n: int, dtype) -> closed_loop.LoopState:
  """Inverse of ``carry_to_rows``."""
  rows = list(rows)
  take = lambda count: [rows.pop(0) for _ in range(count)]
  q, qd, psi_hat = tuple(take(n)), tuple(take(n)), tuple(take(n))
  acc = {}
  for name, per_joint, value in closed_loop.metric_layout(n, dtype):
    if per_joint:
      acc[name] = tuple(take(n))
    else:
      (row,) = take(1)
      acc[name] = row > 0.5 if np.asarray(value).dtype == bool else row
  return closed_loop.LoopState(q, qd, psi_hat, acc)


def num_state_rows(n: int, dtype) -> int:
  return 3 * n + sum(n if per_joint else 1
                     for _, per_joint, _ in closed_loop.metric_layout(n, dtype))


def metric_fields(n: int, dtype) -> list:
  """(name, per_joint) of every ``Metrics`` field."""
  metrics = jax.eval_shape(
      lambda: metrics_lib.finalize(metrics_lib.init(n, dtype), jnp.zeros(n, dtype)))
  return [(name, np.ndim(value) == 1) for name, value in metrics._asdict().items()]


def outputs(carry, n: int, dtype) -> list:
  """Rows written by the kernel: every ``Metrics`` field, per joint or shared."""
  per_joint = [metrics_lib.finalize(closed_loop.joint_metrics(carry, i), carry.psi_hat[i])
               for i in range(n)]
  rows = []
  for name, joint_field in metric_fields(n, dtype):
    values = [getattr(m, name) for m in per_joint]
    rows.extend(values if joint_field else values[:1])
  return [jnp.asarray(r).astype(dtype) for r in rows]

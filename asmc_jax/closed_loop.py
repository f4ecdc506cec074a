"""One control sample of the closed loop, written once for every engine.

Sample k (t_k = k dt), on per-joint scalars (each a 0-d array, or an array
of one shape shared by all: one entry per rollout in the fused engine):

  1. the control law (``controllers.sliding_mode_law``, eqs. (6), (8), (11),
     (25)) and the controller model's inverse dynamics (``dynamics.recursions.rnea``)
     give tau_c from (q_k, q'_k) and q_d(t_k);
  2. the fault gives tau_a = Phi(t_k) tau_c, eq. (2), held over the sample;
  3. the plant integrates eq. (1) from t_k to t_k + dt (``plant_step``:
     ``config.integrator`` in ``config.plant_substeps`` equal sub-steps);
  4. a rollout whose new state is not finite or leaves the position and
     velocity limits is frozen from then on (``diverged``), and
     ``metrics.update`` adds the sample.

``rollout`` (the XLA engine) feeds it unstacked (n,) arrays and scans it;
the fused engine feeds it per-rollout columns inside one kernel. Both keep
the ``LoopState`` between samples.
"""

from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax import controllers
from asmc_jax import faults as faults_lib
from asmc_jax import metrics as metrics_lib
from asmc_jax.dynamics import placements
from asmc_jax.dynamics.recursions import rnea
from asmc_jax.dynamics.vectors import JointVector
from asmc_jax.integrators import INTEGRATORS, looped_rk4


class LoopState(NamedTuple):
  """The closed loop between samples.

  Attributes:
    q, qd: n joint angles and rates.
    psi_hat: n adaptive gains, eq. (11).
    metrics: ``metrics.Accumulator`` fields by name: per-joint fields as n
      scalars, the others (``diverged``, ``divergence_time``) as one.
  """

  q: tuple
  qd: tuple
  psi_hat: tuple
  metrics: dict


class Sample(NamedTuple):
  """What sample k computed, n scalars each (recorded by ``rollout``)."""

  error: tuple
  surface: tuple
  tau_c: tuple
  tau_a: tuple


def metric_layout(n: int, dtype) -> list:
  """(name, per_joint, initial value) of every ``metrics.Accumulator`` field."""
  with jax.ensure_compile_time_eval():
    acc = metrics_lib.init(n, dtype)
  return [(name, np.ndim(value) == 1, np.asarray(value).reshape(-1)[0])
          for name, value in acc._asdict().items()]


def init_state(q0: Sequence, qd0: Sequence, psi0: Sequence, dtype) -> LoopState:
  """The state at k = 0 (psi_hat(0) = psi0); metrics shaped like ``q0[0]``."""
  n = len(q0)
  shape = jnp.shape(q0[0])
  acc = {}
  for name, per_joint, value in metric_layout(n, dtype):
    full = jnp.full(shape, value, jnp.asarray(value).dtype)
    acc[name] = tuple(full for _ in range(n)) if per_joint else full
  return LoopState(tuple(q0), tuple(qd0), tuple(psi0), acc)


def joint_metrics(state: LoopState, i: int) -> metrics_lib.Accumulator:
  """Joint i's ``Accumulator`` (shared fields as they are)."""
  return metrics_lib.Accumulator(**{
      name: value[i] if isinstance(value, tuple) else value
      for name, value in state.metrics.items()})


def stacked_metrics(state: LoopState) -> metrics_lib.Accumulator:
  """The ``Accumulator`` with per-joint fields stacked on a last axis of size n."""
  return metrics_lib.Accumulator(**{
      name: jnp.stack(value, -1) if isinstance(value, tuple) else value
      for name, value in state.metrics.items()})


def plant_step(config, dynamics: Callable, rk4: Callable = looped_rk4) -> Callable:
  """``(params, q, qd, tau_a) -> (q, qd)`` over one sample, on ``JointVector``s.

  ``dynamics(params, q, qd, tau) -> qdd`` on ``JointVector``s;
  ``config.integrator`` integrates it in ``config.plant_substeps`` sub-steps
  (``rk4`` is the form of RK4 to use: the stage loop by default).
  """
  integrate = dict(INTEGRATORS, rk4=rk4)[config.integrator]
  h = config.dt / config.plant_substeps

  def step(params, q, qd, tau_a):
    substep = lambda _, s: integrate(dynamics, params, s[0], s[1], tau_a, h)
    if config.plant_substeps == 1:
      return substep(0, (q, qd))
    return jax.lax.fori_loop(0, config.plant_substeps, substep, (q, qd))

  return step


def control_sample(config, state: LoopState, k, t, dt, *, model, gains: Sequence,
                   desired: Sequence, fault: Sequence, plant: Callable
                   ) -> tuple[LoopState, Sample]:
  """Sample k of the closed loop: ``(state at k, Sample)`` -> state at k + 1.

  Args:
    config: the ``RolloutConfig`` (switching, limits, transient).
    state: the ``LoopState`` at sample k.
    k: the sample index; t: t_k = k dt; dt: the sample time (arrays).
    model: the controller's ``dynamics.Arm``.
    gains: n ``controllers.Gains`` of scalars, one per joint.
    desired: n (q_d, q'_d, q''_d) at t_k, one per joint.
    fault: n ``faults.Fault`` of scalars, one per joint.
    plant: ``(q, qd, tau_a) -> (q, qd)`` on ``JointVector``s over one sample
      (``plant_step`` with the plant's parameters bound).
  """
  q, qd, psi_hat = state.q, state.qd, state.psi_hat
  n = len(q)
  laws = [controllers.sliding_mode_law(gains[i], psi_hat[i], q[i], qd[i], desired[i], dt,
                                       config.switching) for i in range(n)]
  tau = rnea(model, placements(model, q), qd, [law.accel for law in laws])  # eqs. (8) / (25)
  tau_a = JointVector(faults_lib.actuator_torque(fault[i], t, tau[i]) for i in range(n))
  q_next, qd_next = plant(JointVector(q), JointVector(qd), tau_a)
  ok = None
  for i in range(n):
    ok_i = (jnp.isfinite(q_next[i]) & jnp.isfinite(qd_next[i]) & jnp.isfinite(tau[i])
            & (jnp.abs(q_next[i]) <= config.position_limit)
            & (jnp.abs(qd_next[i]) <= config.velocity_limit))
    ok = ok_i if ok is None else ok & ok_i
  diverged = state.metrics["diverged"] | ~ok
  acc = {}
  for i in range(n):
    updated = metrics_lib.update(joint_metrics(state, i), t, laws[i].error, tau[i], dt,
                                 config.transient, k == 0, ~ok)
    for name, value in updated._asdict().items():
      if isinstance(state.metrics[name], tuple):
        acc.setdefault(name, []).append(value)
      elif i == 0:
        acc[name] = value
  acc = {name: tuple(v) if isinstance(v, list) else v for name, v in acc.items()}
  keep = lambda old, new: tuple(jnp.where(diverged, o, v) for o, v in zip(old, new))
  next_state = LoopState(keep(q, q_next), keep(qd, qd_next),
                         keep(psi_hat, [law.psi_hat_next for law in laws]), acc)
  sample = Sample(tuple(law.error for law in laws), tuple(law.surface for law in laws),
                  tuple(tau), tuple(tau_a))
  return next_state, sample

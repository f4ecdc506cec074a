"""One-step integrators of the plant q'' = fd(params, q, q', tau) under a held torque.

The torque is held constant over the step (zero-order hold of the controller
output). Each integrator has the signature
``(dynamics, params, q, qd, tau, dt) -> (q_next, qd_next)``.
"""

from typing import Callable

import jax
import jax.numpy as jnp

Dynamics = Callable[..., jax.Array]


def unrolled_rk4(dynamics: Dynamics, params, q, qd, tau, dt):
  """Classical fourth-order Runge-Kutta on the state (q, q'), stages written out.

  Works on any arithmetic type (arrays or per-joint tuples); traces the
  dynamics four times.
  """
  with jax.named_scope("rk4"):
    half = 0.5 * dt
    a1 = dynamics(params, q, qd, tau)
    q2, v2 = q + half * qd, qd + half * a1
    a2 = dynamics(params, q2, v2, tau)
    q3, v3 = q + half * v2, qd + half * a2
    a3 = dynamics(params, q3, v3, tau)
    q4, v4 = q + dt * v3, qd + dt * a3
    a4 = dynamics(params, q4, v4, tau)
    q_next = q + dt / 6.0 * (qd + 2.0 * v2 + 2.0 * v3 + v4)
    qd_next = qd + dt / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return q_next, qd_next


def rk4(dynamics: Dynamics, params, q, qd, tau, dt):
  """Classical fourth-order Runge-Kutta on the state (q, q').

  The four stages run as a ``lax.scan`` over the stage offsets (0, dt/2,
  dt/2, dt), so the dynamics are traced and compiled once rather than four
  times (the plant is most of a rollout's program: this cuts its compile
  time about threefold). Stage s evaluates the dynamics at
  (q + c_s v_{s-1}, q' + c_s a_{s-1}): the same arithmetic as
  ``unrolled_rk4``, equal up to how the compiler fuses multiply-adds (a few
  ulp at a single step; a whole rollout's metrics came out bitwise equal).
  """
  with jax.named_scope("rk4"):
    h = jnp.asarray(dt, jnp.result_type(q))
    offsets = jnp.stack([jnp.zeros_like(h), 0.5 * h, 0.5 * h, h])

    def stage(carry, offset):
      v_prev, a_prev = carry
      v = qd + offset * a_prev
      a = dynamics(params, q + offset * v_prev, v, tau)
      return (v, a), (v, a)

    _, (v, a) = jax.lax.scan(stage, (qd, jnp.zeros_like(qd)), offsets)
    q_next = q + dt / 6.0 * (v[0] + 2.0 * v[1] + 2.0 * v[2] + v[3])
    qd_next = qd + dt / 6.0 * (a[0] + 2.0 * a[1] + 2.0 * a[2] + a[3])
    return q_next, qd_next


def looped_rk4(dynamics: Dynamics, params, q, qd, tau, dt):
  """Classical fourth-order Runge-Kutta with the stages as a ``fori_loop``.

  For per-joint tuples inside a GPU kernel (``asmc_jax.fused``), where
  ``rk4``'s stacked stage outputs are not available: stage s (0..3) takes
  the offset c_s = (0, dt/2, dt/2, dt) and weight w_s = (1, 2, 2, 1) from
  its index and adds w_s v_s, w_s a_s to running sums, in the order
  ``unrolled_rk4`` adds them. Traces the dynamics once.
  """
  with jax.named_scope("rk4"):
    half = 0.5 * dt

    def stage(s, carry):
      v_prev, a_prev, v_sum, a_sum = carry
      early, late = jnp.minimum(s, 1), jnp.maximum(s - 2, 0)  # (0, 1, 1, 1), (0, 0, 0, 1)
      offset = half * (early + late)
      weight = 1.0 + (early - late)
      v = qd + offset * a_prev
      a = dynamics(params, q + offset * v_prev, v, tau)
      return v, a, v_sum + weight * v, a_sum + weight * a

    zero = 0.0 * qd
    _, _, v_sum, a_sum = jax.lax.fori_loop(0, 4, stage, (qd, zero, zero, zero))
    return q + dt / 6.0 * v_sum, qd + dt / 6.0 * a_sum


def semi_implicit_euler(dynamics: Dynamics, params, q, qd, tau, dt):
  """Semi-implicit (symplectic) Euler: q' first, then q with the new q'."""
  with jax.named_scope("semi_implicit_euler"):
    qd_next = qd + dt * dynamics(params, q, qd, tau)
    return q + dt * qd_next, qd_next


INTEGRATORS: dict[str, Callable] = {
    "rk4": rk4,
    "semi_implicit_euler": semi_implicit_euler,
}

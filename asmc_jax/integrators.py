"""One-step integrators of the plant q'' = fd(params, q, q', tau) under a held torque.

The torque is held constant over the step (zero-order hold of the controller
output). Each integrator has the signature
``(dynamics, params, q, qd, tau, dt) -> (q_next, qd_next)``.
"""

from typing import Callable

import jax

Dynamics = Callable[..., jax.Array]


def rk4(dynamics: Dynamics, params, q, qd, tau, dt):
  """Classical fourth-order Runge-Kutta on the state (q, q')."""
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


def semi_implicit_euler(dynamics: Dynamics, params, q, qd, tau, dt):
  """Semi-implicit (symplectic) Euler: q' first, then q with the new q'."""
  with jax.named_scope("semi_implicit_euler"):
    qd_next = qd + dt * dynamics(params, q, qd, tau)
    return q + dt * qd_next, qd_next


INTEGRATORS: dict[str, Callable] = {
    "rk4": rk4,
    "semi_implicit_euler": semi_implicit_euler,
}

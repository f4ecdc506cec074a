"""One-step integrators of the plant q'' = fd(params, q, q', tau) under a held torque.

The torque is held constant over the step (zero-order hold of the controller
output). Each integrator has the signature
``(dynamics, params, q, qd, tau, dt) -> (q_next, qd_next)``.
"""

import functools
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


def _stage_coefficients(s, half):
  """Offset c_s = (0, h/2, h/2, h) and weight w_s = (1, 2, 2, 1) of RK4 stage ``s``.

  Integer min/max rather than selects or a table: Pallas' Triton lowering
  takes these on a loop index.
  """
  early, late = jnp.minimum(s, 1), jnp.maximum(s - 2, 0)  # (0, 1, 1, 1), (0, 0, 0, 1)
  return half * (early + late), 1.0 + (early - late)


def looped_rk4(dynamics: Dynamics, params, q, qd, tau, dt):
  """Classical fourth-order Runge-Kutta with the stages as a ``fori_loop``.

  For per-joint tuples inside a GPU kernel (``asmc_jax.engines.fused.engine``), where
  ``rk4``'s stacked stage outputs are not available: stage s (0..3) takes
  the offset c_s = (0, dt/2, dt/2, dt) and weight w_s = (1, 2, 2, 1) from
  its index and adds w_s v_s, w_s a_s to running sums, in the order
  ``unrolled_rk4`` adds them. Traces the dynamics once.
  """
  with jax.named_scope("rk4"):
    half = 0.5 * dt

    def stage(s, carry):
      v_prev, a_prev, v_sum, a_sum = carry
      offset, weight = _stage_coefficients(s, half)
      v = qd + offset * a_prev
      a = dynamics(params, q + offset * v_prev, v, tau)
      return v, a, v_sum + weight * v, a_sum + weight * a

    zero = 0.0 * qd
    _, _, v_sum, a_sum = jax.lax.fori_loop(0, 4, stage, (qd, zero, zero, zero))
    return q + dt / 6.0 * v_sum, qd + dt / 6.0 * a_sum


def _select(pred, a, b):
  return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


def _pick(slots, s):
  """slots[s] for a traced stage index, as a chain of selects."""
  out = slots[0]
  for j in range(1, len(slots)):
    out = _select(s == j, slots[j], out)
  return out


def _tree_add(a, b):
  return jax.tree.map(lambda x, y: x + y, a, b)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 5))
def looped_rk4_adjoint(dynamics: Dynamics, params, q, qd, tau, dt):
  """``looped_rk4`` whose reverse mode is a loop over the stages in reverse.

  JAX's own transpose of the stage loop stacks each stage's residuals (a scan
  with outputs), which Pallas' Triton lowering rejects. Here the forward pass
  keeps the four stage inputs (x_s, v_s) in the loop carry, and the backward
  pass runs the stages from 3 to 0, each one VJP of ``dynamics`` at
  (x_s, v_s): the dynamics' VJP is traced once, as the forward is. The
  primal is ``looped_rk4`` itself, so values are bitwise those of
  ``looped_rk4``. ``dt`` must be a Python number.
  """
  return looped_rk4(dynamics, params, q, qd, tau, dt)


def _looped_rk4_adjoint_fwd(dynamics, params, q, qd, tau, dt):
  half = 0.5 * dt

  def stage(s, carry):
    v_prev, a_prev, v_sum, a_sum, xs, vs = carry
    offset, weight = _stage_coefficients(s, half)
    v = qd + offset * a_prev
    x = q + offset * v_prev
    a = dynamics(params, x, v, tau)
    xs = tuple(_select(s == j, x, xs[j]) for j in range(4))
    vs = tuple(_select(s == j, v, vs[j]) for j in range(4))
    return v, a, v_sum + weight * v, a_sum + weight * a, xs, vs

  zero = 0.0 * qd
  _, _, v_sum, a_sum, xs, vs = jax.lax.fori_loop(
      0, 4, stage, (qd, zero, zero, zero, (q,) * 4, (qd,) * 4))
  out = (q + dt / 6.0 * v_sum, qd + dt / 6.0 * a_sum)
  return out, (params, tau, xs, vs)


def looped_rk4_stages(dynamics: Dynamics, params, q, qd, tau, dt):
  """``looped_rk4``'s (q_next, qd_next) and its four stage inputs (xs, vs), 4-tuples,
  stage s evaluating the dynamics at (xs[s], vs[s]) (what its adjoint needs)."""
  out, (_, _, xs, vs) = _looped_rk4_adjoint_fwd(dynamics, params, q, qd, tau, dt)
  return out, (xs, vs)


def looped_rk4_adjoint_stage(s, dt, dynamics_vjp, x_s, v_s, cotangent, carry):
  """Stage s of ``looped_rk4``'s adjoint, run for s = 3, 2, 1, 0.

  ``dynamics_vjp(x_s, v_s, ct_a) -> (d_params, d_x, d_v, d_tau)`` is the VJP of
  the dynamics at stage s's inputs; ``cotangent`` = (ct_q_next, ct_qd_next);
  ``carry`` = (ct_a, ct_v, ct_q, ct_qd, ct_tau, ct_params): the cotangents of
  a_s and v_s passed down from stage s + 1 (zero before stage 3) and the sums
  of the inputs' cotangents (ct_q_next, ct_qd_next and zeros before stage 3).
  """
  carry_a, carry_v, ct_q, ct_qd, ct_tau, ct_params = carry
  ct_q_next, ct_qd_next = cotangent
  offset, weight = _stage_coefficients(s, 0.5 * dt)
  sixth = dt / 6.0
  d_params, d_x, d_v, d_tau = dynamics_vjp(x_s, v_s, weight * sixth * ct_qd_next + carry_a)
  ct_v = weight * sixth * ct_q_next + carry_v + d_v
  # x_s = q + c_s v_{s-1} and v_s = qd + c_s a_{s-1}.
  return (offset * ct_v, offset * d_x, ct_q + d_x, ct_qd + ct_v, ct_tau + d_tau,
          _tree_add(ct_params, d_params))


def looped_rk4_adjoint_stages(dt, dynamics_vjp, xs, vs, cotangent, ct_tau, ct_params):
  """``looped_rk4``'s adjoint: ``looped_rk4_adjoint_stage`` for s = 3 to 0, a ``fori_loop``.

  ``xs``, ``vs``: the four stage inputs (``looped_rk4_stages``); ``cotangent`` =
  (ct_q_next, ct_qd_next); ``ct_tau``, ``ct_params``: the sums the stages add their
  cotangents to (zeros for the step's own). Returns the last stage's carry,
  (ct_a, ct_v, ct_q, ct_qd, ct_tau, ct_params), of which the last four are the
  cotangents of q, qd, tau and the parameters.
  """
  ct_q_next, ct_qd_next = cotangent

  def stage(r, carry):
    s = 3 - r
    return looped_rk4_adjoint_stage(s, dt, dynamics_vjp, _pick(xs, s), _pick(vs, s),
                                    cotangent, carry)

  zero = 0.0 * ct_q_next
  return jax.lax.fori_loop(0, 4, stage, (zero, zero, ct_q_next, ct_qd_next, ct_tau, ct_params))


def _looped_rk4_adjoint_bwd(dynamics, dt, residuals, cotangent):
  params, tau, xs, vs = residuals

  def dynamics_vjp(x, v, ct_a):
    return jax.vjp(dynamics, params, x, v, tau)[1](ct_a)

  zeros = lambda tree: jax.tree.map(jnp.zeros_like, tree)
  _, _, ct_q, ct_qd, ct_tau, ct_params = looped_rk4_adjoint_stages(
      dt, dynamics_vjp, xs, vs, cotangent, zeros(tau), zeros(params))
  return ct_params, ct_q, ct_qd, ct_tau


looped_rk4_adjoint.defvjp(_looped_rk4_adjoint_fwd, _looped_rk4_adjoint_bwd)


def semi_implicit_euler(dynamics: Dynamics, params, q, qd, tau, dt):
  """Semi-implicit (symplectic) Euler: q' first, then q with the new q'."""
  with jax.named_scope("semi_implicit_euler"):
    qd_next = qd + dt * dynamics(params, q, qd, tau)
    return q + dt * qd_next, qd_next


INTEGRATORS: dict[str, Callable] = {
    "rk4": rk4,
    "semi_implicit_euler": semi_implicit_euler,
}

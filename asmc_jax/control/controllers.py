"""Sliding mode controllers: conventional SMC, eq. (25), and adaptive SMC, eqs. (6), (8), (11).

Both controllers share the sliding manifold s = A e + e', eq. (6), with
e = q_d - q, and both are one pass of recursive Newton-Euler on the
controller's (nominal) model:

  ASMC, eq. (8) with Phi_hat = I (the controller does not know the fault), so
  B_hat^{-1} = M_hat and f_hat = -M_hat^{-1}(C_hat q' + g_hat):

    tau_c = M_hat (q''_d + A e' + Psi_hat sw(s)) + C_hat q' + g_hat,
    psi_hat' = delta |s|                                        eq. (11)

  SMC, eq. (25), with A e' in place of the paper's misprinted A q':

    tau_c = M_hat (q''_d + A e' + K sw(s)) + C_hat q' + g_hat.

SMC is therefore ASMC with delta = 0 and psi_hat(0) = k: one gain set
(``Gains``) and one ``step`` serve both, and a batch may mix them. The
switching function sw is sign, eq. (9), saturation sat(s/a), eq. (27), or
tanh(s/a), a smooth choice for gradients.

The adaptive gains are integrated by forward Euler at the control sample:
psi_hat[k+1] = psi_hat[k] + dt delta |s[k]|, optionally projected onto
psi_hat <= psi_max (``Gains.psi_max``).
"""

from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from asmc_jax import dynamics
from asmc_jax.model import paper

PAPER_ALPHA = paper.ALPHA
PAPER_BOUNDARY = paper.BOUNDARY
PAPER_K = paper.K
PAPER_DELTA = paper.DELTA


class Gains(NamedTuple):
  """Gains of the sliding mode controllers; every leaf is (n,).

  Attributes:
    alpha: slopes of the sliding surfaces, A = diag(alpha), eq. (6) [1/s].
    boundary: boundary-layer widths a of sat(s/a), eq. (27) [rad/s].
    psi0: switching gain at t = 0: K of eq. (25) for SMC, psi_hat(0) of
      eq. (8) for ASMC [rad/s^2].
    delta: adaptation speeds of eq. (11); 0 gives the conventional SMC
      [rad/s^2 per rad/s, per s].
    psi_max: optional upper bound of psi_hat (a projection of eq. (11), not
      in the paper): psi_hat[k+1] = min(psi_hat[k] + dt delta |s[k]|,
      psi_max). ``None`` (the default) is the paper's unbounded law. A bound
      above the true Psi of eq. (11) keeps the Lyapunov argument of eqs.
      (12)-(19); a bound below 2 a / dt keeps the sampled loop inside the
      boundary layer stable [rad/s^2].
  """

  alpha: jax.Array
  boundary: jax.Array
  psi0: jax.Array
  delta: jax.Array
  psi_max: Optional[jax.Array] = None


# Every gain set has these; the optional ones (psi_max) default to None.
REQUIRED_GAINS = tuple(f for f in Gains._fields if f not in Gains._field_defaults)
OPTIONAL_GAINS = tuple(Gains._field_defaults)


class ControllerState(NamedTuple):
  """psi_hat: (n,) adaptive switching gains of eq. (8)."""

  psi_hat: jax.Array


class ControlOutput(NamedTuple):
  """What one controller step computed, all (n,).

  Attributes:
    tau: control torque tau_c.
    error: tracking error e = q_d - q.
    error_rate: e' = q'_d - q'.
    surface: sliding variable s, eq. (6).
  """

  tau: jax.Array
  error: jax.Array
  error_rate: jax.Array
  surface: jax.Array


def _full(value, num_joints: int, dtype) -> jax.Array:
  return jnp.broadcast_to(jnp.asarray(value, dtype), (num_joints,))


def smc_gains(alpha=PAPER_ALPHA, k=PAPER_K, boundary=PAPER_BOUNDARY,
              num_joints: int = 6, dtype=None) -> Gains:
  """Conventional SMC, eq. (25); defaults are the paper's (alpha=15, k=30, a=0.2)."""
  return Gains(alpha=_full(alpha, num_joints, dtype),
               boundary=_full(boundary, num_joints, dtype),
               psi0=_full(k, num_joints, dtype),
               delta=_full(0.0, num_joints, dtype))


def asmc_gains(alpha=PAPER_ALPHA, delta=PAPER_DELTA, boundary=PAPER_BOUNDARY,
               psi0=0.0, num_joints: int = 6, dtype=None, psi_max=None) -> Gains:
  """Adaptive SMC, eqs. (8), (11); defaults are the paper's (alpha=15, delta=300, a=0.2,
  psi_hat(0)=0, no bound on psi_hat)."""
  return Gains(alpha=_full(alpha, num_joints, dtype),
               boundary=_full(boundary, num_joints, dtype),
               psi0=_full(psi0, num_joints, dtype),
               delta=_full(delta, num_joints, dtype),
               psi_max=None if psi_max is None else _full(psi_max, num_joints, dtype))


# The paper's gains (Sec. 4) per controller kind, the same on every joint: the one
# source of the sweep specs', the tuner's and the case study's defaults.
PAPER_GAINS = {
    "smc": {"alpha": PAPER_ALPHA, "boundary": PAPER_BOUNDARY, "psi0": PAPER_K, "delta": 0.0},
    "asmc": {"alpha": PAPER_ALPHA, "boundary": PAPER_BOUNDARY, "psi0": 0.0,
             "delta": PAPER_DELTA},
}


def paper_gains(kind: str, num_joints: int = 6, dtype=None) -> Gains:
  """The paper's gains (Sec. 4) of ``"smc"`` (eq. 25: alpha = 15, a = 0.2, k = 30) or
  ``"asmc"`` (eqs. 8, 11: delta = 300, psi_hat(0) = 0, unbounded) on ``num_joints`` joints.

  The leaves are strongly typed ``dtype`` arrays (JAX's default float if None), as jitted
  losses should get them: a weakly typed gain would compile them a second time.
  """
  if kind not in PAPER_GAINS:
    raise ValueError(f"kind={kind!r} is not allowed; choose one of {list(PAPER_GAINS)}")
  dtype = dtype or jnp.zeros(()).dtype
  return Gains(**{k: _full(v, num_joints, dtype) for k, v in PAPER_GAINS[kind].items()})


def with_psi_max(gains: Gains) -> Gains:
  """``gains`` with ``psi_max`` given: +inf (the same unbounded law) where it is None.

  Gains of one pytree structure can be stacked or compared leaf by leaf.
  """
  if gains.psi_max is not None:
    return gains
  return gains._replace(psi_max=jnp.full_like(gains.psi0, jnp.inf))


def same_structure(*gains: Gains) -> list[Gains]:
  """``gains`` as one pytree structure, for stacking: all with ``psi_max``
  (``with_psi_max``) if any has it, else as given."""
  if any(g.psi_max is not None for g in gains):
    return [with_psi_max(g) for g in gains]
  return list(gains)


def sign_switch(s: jax.Array, boundary: jax.Array) -> jax.Array:
  """sgn(s), eq. (9); ``boundary`` is unused."""
  del boundary
  return jnp.sign(s)


def sat_switch(s: jax.Array, boundary: jax.Array) -> jax.Array:
  """sat(s / a), eq. (27)."""
  return jnp.clip(s / boundary, -1.0, 1.0)


def tanh_switch(s: jax.Array, boundary: jax.Array) -> jax.Array:
  """tanh(s / a): a smooth saturation, differentiable everywhere."""
  return jnp.tanh(s / boundary)


SWITCHING: dict[str, Callable[[jax.Array, jax.Array], jax.Array]] = {
    "sign": sign_switch,
    "sat": sat_switch,
    "tanh": tanh_switch,
}


def init(gains: Gains) -> ControllerState:
  """Controller state at t = 0: psi_hat(0) = gains.psi0."""
  return ControllerState(psi_hat=gains.psi0)


def step(gains: Gains, state: ControllerState, model, q: jax.Array,
         qd: jax.Array, desired: tuple[jax.Array, jax.Array, jax.Array],
         dt, switching: str = "sat",
         inverse_dynamics: Callable = dynamics.inverse_dynamics
         ) -> tuple[ControlOutput, ControllerState]:
  """One control sample of SMC / ASMC.

  Args:
    gains: controller gains.
    state: adaptive gains psi_hat at this sample.
    model: the controller's model of the robot (M_hat, C_hat, g_hat), as
      ``inverse_dynamics`` takes it (a ``Robot`` or ``dynamics.Arm`` for the
      default).
    q, qd: (n,) measured joint angles and rates.
    desired: (q_d, q'_d, q''_d), each (n,).
    dt: () sample time [s], used to integrate eq. (11).
    switching: ``"sign"``, ``"sat"`` or ``"tanh"`` (static).
    inverse_dynamics: ``(model, q, qd, qdd) -> tau`` of the controller's
      model; ``dynamics.inverse_dynamics`` (RNEA) by default, e.g. an MJX
      model's inverse dynamics otherwise.

  Returns:
    the control output at this sample and the state at the next one.
  """
  with jax.named_scope("sliding_mode_control"):
    law = sliding_mode_law(gains, state.psi_hat, q, qd, desired, dt, switching)
    tau = inverse_dynamics(model, q, qd, law.accel)  # eqs. (8) / (25)
    return (ControlOutput(tau, law.error, law.error_rate, law.surface),
            ControllerState(law.psi_hat_next))


class SlidingModeLaw(NamedTuple):
  """The elementwise part of one control sample; leaves shaped like ``q``.

  Attributes:
    error, error_rate: e = q_d - q and e' = q'_d - q'.
    surface: s = A e + e', eq. (6).
    accel: the commanded acceleration q''_d + A e' + psi_hat sw(s), which
      the controller's inverse dynamics turn into tau_c, eqs. (8) / (25).
    psi_hat_next: psi_hat at the next sample, eq. (11) by forward Euler.
  """

  error: jax.Array
  error_rate: jax.Array
  surface: jax.Array
  accel: jax.Array
  psi_hat_next: jax.Array


def sliding_mode_law(gains: Gains, psi_hat, q, qd, desired, dt,
                     switching: str = "sat") -> SlidingModeLaw:
  """Eqs. (6), (8), (11), (25) without the inverse dynamics, elementwise.

  Shared by ``step`` ((n,) arrays) and the fused engine (one joint's scalars
  at a time), so the control law is written once.
  """
  q_des, qd_des, qdd_des = desired
  error = q_des - q
  error_rate = qd_des - qd
  surface = gains.alpha * error + error_rate  # eq. (6)
  switch = SWITCHING[switching](surface, gains.boundary)
  accel = qdd_des + gains.alpha * error_rate + psi_hat * switch
  psi_hat_next = psi_hat + dt * gains.delta * jnp.abs(surface)  # eq. (11)
  if gains.psi_max is not None:
    psi_hat_next = jnp.minimum(psi_hat_next, gains.psi_max)
  return SlidingModeLaw(error, error_rate, surface, accel, psi_hat_next)

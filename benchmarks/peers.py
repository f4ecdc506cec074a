"""The rollouts a user would otherwise write: MJX for everything, or a Pinocchio loop.

Both run the paper's closed loop (ASMC, eqs. (6), (8), (11), (27); PDT fault,
eq. (2); RK4 plant at the control period with the torque held) so that their
robot-steps per second compare with ``asmc_jax.engines.xla``:

* ``mjx_rollout``: the controller's model M_hat, C_hat q' + g_hat comes from
  MJX too (``controllers.step`` with ``inverse_dynamics=mjx_plant.inverse_dynamics``),
  and the plant is RK4 around
  ``mjx_plant.forward_dynamics``; ``lax.scan`` over time, ``vmap`` over the
  batch, as in the MJX tutorials. ``mjx_tuning_rollout`` is the same loop
  keeping the sums of a tuning loss, for ``jax.grad`` through it.
* ``pinocchio_loop``: a serial Python loop with Pinocchio (``pin.crba`` and
  ``pin.nonLinearEffects`` for the controller, ``pin.aba`` in RK4 for the plant).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import common  # pylint: disable=unused-import  (puts the repo on sys.path)
import asmc_jax as aj
from asmc_jax.control import integrators
from asmc_jax.control import metrics as metrics_lib
from asmc_jax.control import controllers
from asmc_jax.model import faults


def _mjx_control_step(plant_model, controller_model, gains: aj.Gains, fault: aj.Fault,
                      reference, config: aj.RolloutConfig, t, q, qd, psi_hat):
  """One control sample at time ``t``: ((q, qd, psi_hat) at t + dt, the controller's output)."""
  from asmc_jax.plants import mjx as mjx_plant  # pylint: disable=import-outside-toplevel
  dt = jnp.asarray(config.dt, t.dtype)
  out, controller = controllers.step(
      gains, aj.ControllerState(psi_hat), controller_model, q, qd,
      reference.at(t), dt, config.switching, inverse_dynamics=mjx_plant.inverse_dynamics)
  tau_a = faults.actuator_torque(fault, t, out.tau)
  q, qd = integrators.rk4(mjx_plant.forward_dynamics, plant_model, q, qd, tau_a, dt)
  return (q, qd, controller.psi_hat), out


def mjx_rollout(plant_model, controller_model, gains: aj.Gains, fault: aj.Fault,
                reference, config: aj.RolloutConfig):
  """One closed loop with MJX for the plant and the controller model.

  Args:
    plant_model, controller_model: ``mjx.Model`` (``mjx_plant.put_robot``).
    gains, fault, reference: as for ``asmc_jax.engines.xla``.
    config: dt, horizon, transient and switching are used; RK4 plant.

  Returns:
    the per-joint IAE (n,) and the final psi_hat (n,).
  """
  dtype = gains.alpha.dtype
  n = gains.alpha.shape[-1]
  dt = jnp.asarray(config.dt, dtype)

  def step(carry, _):
    k, q, qd, psi_hat, iae = carry
    (q, qd, psi_hat), out = _mjx_control_step(plant_model, controller_model, gains, fault,
                                              reference, config, k.astype(dtype) * dt, q, qd,
                                              psi_hat)
    return (k + 1, q, qd, psi_hat, iae + dt * jnp.abs(out.error)), None

  zeros = jnp.zeros(n, dtype)
  carry = (jnp.zeros((), jnp.int32), zeros, zeros, gains.psi0, zeros)
  carry, _ = jax.lax.scan(step, carry, None, length=config.num_steps)
  return carry[4], carry[3]


class TuningSums(NamedTuple):
  """The per-joint (n,) sums of a tuning loss, as ``asmc_jax.Metrics`` names them."""

  ise: jax.Array
  soft_max_error: jax.Array
  tau_sq_integral: jax.Array
  tau_variation: jax.Array


def mjx_tuning_rollout(plant_model, controller_model, gains: aj.Gains, fault: aj.Fault,
                       reference, config: aj.RolloutConfig) -> TuningSums:
  """``mjx_rollout``'s closed loop keeping what a tuning loss needs instead of the IAE.

  The sums are those of ``asmc_jax.control.metrics``: ISE and int tau_c^2 dt over the
  horizon, the total variation of tau_c, and the power mean of |e| (p = 16,
  accumulated with ``logaddexp``) over t >= ``config.transient``. Written as
  an MJX user would, without the library's divergence masking and overflow
  saturation, so they equal its metrics for rollouts that stay bounded.

  Returns:
    ``TuningSums`` of (n,) leaves.
  """
  dtype = gains.alpha.dtype
  n = gains.alpha.shape[-1]
  dt = jnp.asarray(config.dt, dtype)
  p, eps = metrics_lib.SOFT_MAX_POWER, metrics_lib.SOFT_MAX_EPS

  def step(carry, _):
    k, q, qd, psi_hat, tau_prev, ise, tau_sq, variation, log_pow, count = carry
    t = k.astype(dtype) * dt
    (q, qd, psi_hat), out = _mjx_control_step(plant_model, controller_model, gains, fault,
                                              reference, config, t, q, qd, psi_hat)
    window = t >= config.transient
    log_pow = jnp.where(window, jnp.logaddexp(log_pow, 0.5 * p * jnp.log(out.error**2 + eps**2)),
                        log_pow)
    variation = variation + jnp.where(k > 0, jnp.abs(out.tau - tau_prev), 0.0)
    return (k + 1, q, qd, psi_hat, out.tau, ise + dt * out.error**2,
            tau_sq + dt * out.tau**2, variation, log_pow, count + window), None

  zeros = jnp.zeros(n, dtype)
  no_samples = jnp.full(n, jnp.finfo(dtype).min / 4, dtype)  # log(0), finite
  carry = (jnp.zeros((), jnp.int32), zeros, zeros, gains.psi0, zeros, zeros, zeros, zeros,
           no_samples, jnp.zeros((), dtype))
  carry, _ = jax.lax.scan(step, carry, None, length=config.num_steps)
  _, _, _, _, _, ise, tau_sq, variation, log_pow, count = carry
  soft_max = jnp.exp((log_pow - jnp.log(jnp.maximum(count, 1))) / p)
  return TuningSums(ise=ise, soft_max_error=soft_max, tau_sq_integral=tau_sq,
                    tau_variation=variation)


def pinocchio_loop(plant: aj.Robot, model: aj.Robot, gains: aj.Gains,
                   phi, reference, num_steps: int, dt: float = 1e-3):
  """One closed loop, stepped serially in Python with Pinocchio (float64).

  Args:
    plant, model: ``Robot`` (unbatched) for the plant and the controller.
    gains: unbatched ``Gains``; ``sat`` switching, eq. (27).
    phi: (n,) PDT coefficients from t = 0.
    reference: a ``Sinusoid``.
    num_steps: control samples.
    dt: control period [s].

  Returns:
    (iae (n,), final psi_hat (n,)).
  """
  import pinocchio as pin  # pylint: disable=import-outside-toplevel
  from asmc_jax.io.pinocchio import to_pinocchio  # pylint: disable=import-outside-toplevel

  arr = lambda x: np.asarray(x, dtype=np.float64)
  plant_pin, model_pin = to_pinocchio(plant), to_pinocchio(model)
  plant_data, model_data = plant_pin.createData(), model_pin.createData()
  alpha, boundary, delta = arr(gains.alpha), arr(gains.boundary), arr(gains.delta)
  psi_hat = arr(gains.psi0).copy()
  amp, omega, phase, offset = (arr(x) for x in reference)
  phi = arr(phi)
  n = alpha.shape[0]
  q, qd, iae = np.zeros(n), np.zeros(n), np.zeros(n)
  upper = np.triu_indices(n, 1)
  aba = lambda q_, v_, tau_: pin.aba(plant_pin, plant_data, q_, v_, tau_)
  half = 0.5 * dt
  for k in range(num_steps):
    t = k * dt
    arg = omega * t + phase
    sin, cos = np.sin(arg), np.cos(arg)
    q_des, qd_des, qdd_des = offset + amp * sin, amp * omega * cos, -amp * omega**2 * sin
    error, error_rate = q_des - q, qd_des - qd
    surface = alpha * error + error_rate
    accel = qdd_des + alpha * error_rate + psi_hat * np.clip(surface / boundary, -1.0, 1.0)
    mass = pin.crba(model_pin, model_data, q)
    mass[upper[1], upper[0]] = mass[upper]
    tau = mass @ accel + pin.nonLinearEffects(model_pin, model_data, q, qd)
    tau_a = phi * tau
    a1 = aba(q, qd, tau_a).copy()
    v2 = qd + half * a1
    a2 = aba(q + half * qd, v2, tau_a).copy()
    v3 = qd + half * a2
    a3 = aba(q + half * v2, v3, tau_a).copy()
    v4 = qd + dt * a3
    a4 = aba(q + dt * v3, v4, tau_a).copy()
    q = q + dt / 6.0 * (qd + 2.0 * v2 + 2.0 * v3 + v4)
    qd = qd + dt / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    psi_hat = psi_hat + dt * delta * np.abs(surface)
    iae = iae + dt * np.abs(error)
  return iae, psi_hat

"""The rollouts a user would otherwise write: MJX for everything, or a Pinocchio loop.

Both run the paper's closed loop (ASMC, eqs. (6), (8), (11), (27); PDT fault,
eq. (2); RK4 plant at the control period with the torque held) so that their
robot-steps per second compare with ``asmc_jax.rollout``:

* ``mjx_rollout``: the controller's model M_hat, C_hat q' + g_hat comes from
  MJX too (``controllers.step`` with ``inverse_dynamics=mjx_plant.inverse_dynamics``),
  and the plant is RK4 around
  ``mjx_plant.forward_dynamics``; ``lax.scan`` over time, ``vmap`` over the
  batch, as in the MJX tutorials.
* ``pinocchio_loop``: a serial Python loop with Pinocchio (``pin.crba`` and
  ``pin.nonLinearEffects`` for the controller, ``pin.aba`` in RK4 for the plant).
"""

import jax
import jax.numpy as jnp
import numpy as np

import common  # pylint: disable=unused-import  (puts the repo on sys.path)
import asmc_jax as aj
from asmc_jax import integrators
from asmc_jax import metrics as metrics_lib


def mjx_rollout(plant_model, controller_model, gains: aj.Gains, fault: aj.Fault,
                reference, config: aj.RolloutConfig):
  """One closed loop with MJX for the plant and the controller model.

  Args:
    plant_model, controller_model: ``mjx.Model`` (``mjx_plant.put_robot``).
    gains, fault, reference: as for ``asmc_jax.rollout``.
    config: dt, horizon, transient and switching are used; RK4 plant.

  Returns:
    the per-joint IAE (n,) and the final psi_hat (n,).
  """
  from asmc_jax import mjx_plant  # pylint: disable=import-outside-toplevel
  dtype = gains.alpha.dtype
  n = gains.alpha.shape[-1]
  dt = jnp.asarray(config.dt, dtype)

  def step(carry, _):
    k, q, qd, psi_hat, iae = carry
    t = k.astype(dtype) * dt
    out, controller = aj.controllers.step(
        gains, aj.controllers.ControllerState(psi_hat), controller_model, q, qd,
        reference.at(t), dt, config.switching, inverse_dynamics=mjx_plant.inverse_dynamics)
    tau_a = aj.faults.actuator_torque(fault, t, out.tau)
    q, qd = integrators.rk4(mjx_plant.forward_dynamics, plant_model, q, qd, tau_a, dt)
    return (k + 1, q, qd, controller.psi_hat, iae + dt * jnp.abs(out.error)), None

  zeros = jnp.zeros(n, dtype)
  carry = (jnp.zeros((), jnp.int32), zeros, zeros, gains.psi0, zeros)
  carry, _ = jax.lax.scan(step, carry, None, length=config.num_steps)
  return carry[4], carry[3]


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
  from asmc_jax.pinocchio_model import to_pinocchio  # pylint: disable=import-outside-toplevel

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

"""Helpers shared by the tests: independent references computed with MuJoCo C and
Pinocchio."""

import numpy as np


def mujoco_dense_mass_matrix(mujoco, model, data) -> np.ndarray:
  """M(q) of ``data``'s last ``mj_forward``, dense: its columns are ``mj_mulM`` of the unit
  vectors (any MuJoCo version; ``mj_fullM``'s arguments changed between releases).

  ``mujoco`` is the module, passed in so that tests that skip without MuJoCo import
  this file all the same.
  """
  mass = np.zeros((model.nv, model.nv))
  for j in range(model.nv):
    column = np.zeros(model.nv)
    mujoco.mj_mulM(model, data, column, np.eye(model.nv)[j])
    mass[:, j] = column
  return mass


def rk4_step(accel, q, qd, tau, h):
  """One classical RK4 step of (q, q') under a held ``tau``, ``accel(q, qd, tau) -> q''``
  (NumPy; the independent references' integrator)."""
  k1v, k1a = qd, accel(q, qd, tau)
  k2v, k2a = qd + 0.5 * h * k1a, accel(q + 0.5 * h * k1v, qd + 0.5 * h * k1a, tau)
  k3v, k3a = qd + 0.5 * h * k2a, accel(q + 0.5 * h * k2v, qd + 0.5 * h * k2a, tau)
  k4v, k4a = qd + h * k3a, accel(q + h * k3v, qd + h * k3a, tau)
  return (q + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v),
          qd + h / 6 * (k1a + 2 * k2a + 2 * k3a + k4a))


def mujoco_mass_and_bias(mujoco, model, data, q, qd) -> tuple[np.ndarray, np.ndarray]:
  """Dense M(q) and the bias forces C(q, q') q' + g(q) (``qfrc_bias``) at (q, q')."""
  data.qpos[:], data.qvel[:] = np.asarray(q), np.asarray(qd)
  mujoco.mj_forward(model, data)
  return mujoco_dense_mass_matrix(mujoco, model, data), data.qfrc_bias.copy()


def pinocchio_loop_parts(plant, model, gains, reference):
  """What the independent Pinocchio closed loops start from, in float64.

  Returns:
    ``(alpha, boundary, delta, psi)``: the gains (``psi`` = psi_hat(0), a copy);
    ``(amplitude, omega, phase, offset)``: the reference; ``model_terms(q, qd) ->
    (M, C q' + g)`` of the controller's model (``pin.crba``, made symmetric, and
    ``pin.nonLinearEffects``); ``accel(q, qd, tau) -> q''`` of the plant (``pin.aba``).
  """
  import pinocchio as pin  # pylint: disable=import-outside-toplevel
  from asmc_jax.io.pinocchio import to_pinocchio  # pylint: disable=import-outside-toplevel
  arr = lambda x: np.asarray(x, np.float64)
  plant_pin, model_pin = to_pinocchio(plant), to_pinocchio(model)
  plant_data, model_data = plant_pin.createData(), model_pin.createData()

  def model_terms(q, qd):
    mass = pin.crba(model_pin, model_data, q)
    return (np.triu(mass) + np.triu(mass, 1).T,
            pin.nonLinearEffects(model_pin, model_data, q, qd).copy())

  def accel(q, qd, tau):
    return pin.aba(plant_pin, plant_data, q, qd, tau).copy()

  gain_arrays = (arr(gains.alpha), arr(gains.boundary), arr(gains.delta),
                 arr(gains.psi0).copy())
  return gain_arrays, tuple(arr(x) for x in reference), model_terms, accel

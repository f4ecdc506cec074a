"""Helpers shared by the tests: independent references computed with MuJoCo C."""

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

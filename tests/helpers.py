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


def mujoco_mass_and_bias(mujoco, model, data, q, qd) -> tuple[np.ndarray, np.ndarray]:
  """Dense M(q) and the bias forces C(q, q') q' + g(q) (``qfrc_bias``) at (q, q')."""
  data.qpos[:], data.qvel[:] = np.asarray(q), np.asarray(qd)
  mujoco.mj_forward(model, data)
  return mujoco_dense_mass_matrix(mujoco, model, data), data.qfrc_bias.copy()

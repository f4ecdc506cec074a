"""Desired joint trajectories q_d(t) with analytic rates and accelerations.

A reference is any pytree with a method ``at(t) -> (q_d, qd_d, qdd_d)``; the
rollout calls nothing else, so users can plug in their own.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.model import paper

PAPER_AMPLITUDE = paper.REFERENCE_AMPLITUDE


class Sinusoid(NamedTuple):
  """q_d(t) = offset + amplitude * sin(omega t + phase), per joint.

  Attributes:
    amplitude: (n,) [rad].
    omega: (n,) angular frequency [rad/s].
    phase: (n,) [rad].
    offset: (n,) [rad].
  """

  amplitude: jax.Array
  omega: jax.Array
  phase: jax.Array
  offset: jax.Array

  def at(self, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    arg = self.omega * t + self.phase
    sin, cos = jnp.sin(arg), jnp.cos(arg)
    q = self.offset + self.amplitude * sin
    qd = self.amplitude * self.omega * cos
    qdd = -self.amplitude * self.omega**2 * sin
    return q, qd, qdd


def paper_reference(dtype=None) -> Sinusoid:
  """Eq. (24): q_d = [2, 1.5, 1, 2.5, 2, 3] sin(pi t)."""
  amplitude = jnp.asarray(PAPER_AMPLITUDE, dtype)
  return Sinusoid(amplitude=amplitude,
                  omega=jnp.full_like(amplitude, paper.REFERENCE_OMEGA),
                  phase=jnp.zeros_like(amplitude),
                  offset=jnp.zeros_like(amplitude))


def range_reference(joint_range, fraction: float = paper.RANGE_FRACTION,
                    max_amplitude: float = paper.MAX_AMPLITUDE, omega: float = paper.REFERENCE_OMEGA,
                    dtype=None, unlimited_range=paper.UNLIMITED_RANGE) -> Sinusoid:
  """Eq. (24)'s sinusoid for another arm, scaled to its joint ranges.

  q_d,i = c_i + A_i sin(omega t), with c_i the middle of joint i's range and
  A_i = min(fraction * half-range, max_amplitude); an unlimited joint (a range
  of +-inf) is given ``unlimited_range`` (default one turn, [-pi, pi]: A_i =
  pi/2 rad at the defaults). Start such a rollout at q(0) = q_d(0) = c
  (``start``), as the paper's starts at q_d(0) = 0. The paper is silent on
  other arms: these are this project's choices (``asmc_jax.model.paper``).

  Args:
    joint_range: (n, 2) lower and upper limits [rad]; +-inf where unlimited.
    fraction: share of each half-range the amplitude spans, in (0, 1].
    max_amplitude: cap on every amplitude [rad], > 0.
    omega: angular frequency [rad/s], > 0.
    unlimited_range: (lower, upper) [rad], finite, lower < upper: the range
      taken for an unlimited joint.
  """
  limits = np.asarray(joint_range, float)
  if limits.ndim != 2 or limits.shape[-1] != 2 or np.any(limits[:, 0] >= limits[:, 1]):
    raise ValueError(f"joint_range={limits.tolist()} is not allowed; it must be (n, 2) "
                     "lower < upper limits")
  for name, value, top in (("fraction", fraction, 1.0), ("max_amplitude", max_amplitude, np.inf),
                           ("omega", omega, np.inf)):
    if not (np.isfinite(value) and 0 < value <= top):
      raise ValueError(f"{name}={value!r} is not allowed; it must be a finite number in "
                       f"(0, {top}]")
  default = np.asarray(unlimited_range, float)
  if default.shape != (2,) or not np.all(np.isfinite(default)) or default[0] >= default[1]:
    raise ValueError(f"unlimited_range={default.tolist()} is not allowed; it must be finite "
                     "(lower, upper) with lower < upper")
  finite = np.all(np.isfinite(limits), axis=-1)
  bounded = np.where(finite[:, None], limits, default)
  center = 0.5 * (bounded[:, 0] + bounded[:, 1])
  amplitude = np.minimum(fraction * 0.5 * (bounded[:, 1] - bounded[:, 0]), max_amplitude)
  amplitude = jnp.asarray(amplitude, dtype)
  return Sinusoid(amplitude=amplitude, omega=jnp.full_like(amplitude, omega),
                  phase=jnp.zeros_like(amplitude), offset=jnp.asarray(center, amplitude.dtype))


def start(reference) -> jax.Array:
  """q_d(0): the initial angles a rollout of ``reference`` starts from."""
  return reference.at(jnp.zeros((), jnp.asarray(jax.tree.leaves(reference)[0]).dtype))[0]

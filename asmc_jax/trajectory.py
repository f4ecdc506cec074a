"""Desired joint trajectories q_d(t) with analytic rates and accelerations.

A reference is any pytree with a method ``at(t) -> (q_d, qd_d, qdd_d)``; the
rollout calls nothing else, so users can plug in their own.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from asmc_jax import paper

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

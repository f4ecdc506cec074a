"""Actuator faults: proportional degradation of torque (PDT), eq. (2).

tau_a = Phi tau_c with Phi = diag(phi), phi_i in [0, 1]. phi_i = 1 is a healthy
actuator, 0 < phi_i < 1 a PDT fault, phi_i = 0 a free-swinging joint (allowed in
the plant; the paper's analysis assumes phi > 0).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from asmc_jax.model import paper


class Fault(NamedTuple):
  """A PDT fault that starts at ``onset``; healthy (Phi = I) before it.

  Attributes:
    phi: (n,) torque degradation coefficients in [0, 1].
    onset: () time at which the fault starts [s]; 0 for a fault present from
      the start.
  """

  phi: jax.Array
  onset: jax.Array


# Dimensions of each field of one (unbatched) fault; a batch adds a leading axis.
UNBATCHED_NDIM = Fault(phi=1, onset=0)


def healthy(num_joints: int = 6, dtype=None) -> Fault:
  """The fault-free case: phi = 1 on every joint."""
  return Fault(jnp.ones(num_joints, dtype), jnp.zeros((), dtype))


def pdt(phi, onset=0.0, dtype=None) -> Fault:
  """A PDT fault with coefficients ``phi`` starting at ``onset`` seconds."""
  phi = jnp.asarray(phi, dtype)
  return Fault(phi, jnp.asarray(onset, phi.dtype))


def degradation(fault: Fault, t: jax.Array) -> jax.Array:
  """phi in force at time ``t``: (n,)."""
  return jnp.where(t >= fault.onset, fault.phi, jnp.ones_like(fault.phi))


def actuator_torque(fault: Fault, t: jax.Array, tau_c: jax.Array) -> jax.Array:
  """tau_a = Phi(t) tau_c, eq. (2): (n,)."""
  return degradation(fault, t) * tau_c


# The paper's three cases (Sec. 4), from ``asmc_jax.model.paper``.
NORMAL_PHI = paper.CASE_PHI["normal"]
CASE1_PHI = paper.CASE_PHI["case1"]
CASE2_PHI = paper.CASE_PHI["case2"]
PAPER_CASES = paper.CASE_PHI

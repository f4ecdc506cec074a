"""Actuator faults: proportional degradation of torque (PDT), eq. (2), and beyond it.

tau_a = Phi tau_c with Phi = diag(phi), phi_i in [0, 1]. phi_i = 1 is a healthy
actuator, 0 < phi_i < 1 a PDT fault, phi_i = 0 the total loss of the joint (a
free-swinging joint: allowed in the plant; the paper's analysis assumes phi > 0).

The paper's fault is a constant Phi from ``onset`` on. A ``Fault`` may also give
(each optional, None: as the paper's):

* ``ramp``: Phi goes from I to diag(phi) linearly over ``ramp`` seconds after onset;
* ``period``, ``duty``: the fault is intermittent, in force for the first ``duty``
  fraction of every ``period`` seconds after onset (healthy in between);
* ``lock``: (n,) 1 where the actuator locks in place at onset: it keeps giving the
  torque it gave at the last sample before onset, whatever is commanded;
* ``bias``: (n,) an additive torque after onset [N m].

A joint's torque is tau_a = lock ? tau_locked : phi(t) tau + bias(t).
"""

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from asmc_jax.model import paper

TYPES = ("pdt", "ramp", "intermittent", "lock", "bias", "loss")


class Fault(NamedTuple):
  """An actuator fault that starts at ``onset``; healthy (Phi = I) before it.

  Attributes:
    phi: (n,) torque degradation coefficients in [0, 1].
    onset: () time at which the fault starts [s]; 0 for a fault present from
      the start.
    ramp: () seconds over which Phi reaches diag(phi) after onset; None or 0: at once.
    period: () seconds of one on-off cycle of an intermittent fault; None: permanent.
    duty: () the fraction of each period the fault is in force, in (0, 1].
    lock: (n,) 1 where the actuator locks at its last torque before onset, else 0.
    bias: (n,) torque added after onset [N m].
  """

  phi: jax.Array
  onset: jax.Array
  ramp: Optional[jax.Array] = None
  period: Optional[jax.Array] = None
  duty: Optional[jax.Array] = None
  lock: Optional[jax.Array] = None
  bias: Optional[jax.Array] = None


# The value of each optional field that leaves the fault as the paper's PDT (an
# intermittent "period" longer than any horizon, in force all of it).
NEUTRAL = {"ramp": 0.0, "period": 1e9, "duty": 1.0, "lock": 0.0, "bias": 0.0}


def every_field(fault: Fault) -> Fault:
  """``fault`` with every optional field given, ``NEUTRAL`` where it was None: faults of
  every type then batch into one call, and each rollout gets what it had."""
  like = jnp.asarray(fault.phi)
  changes = {}
  for name, value in NEUTRAL.items():
    if getattr(fault, name) is None:
      shape = like.shape if name in ("lock", "bias") else like.shape[:-1]
      changes[name] = jnp.full(shape, value, like.dtype)
  return fault._replace(**changes)


# Dimensions of each field of one (unbatched) fault; a batch adds a leading axis.
UNBATCHED_NDIM = Fault(phi=1, onset=0, ramp=0, period=0, duty=0, lock=1, bias=1)


def unbatched_ndim(fault: Fault) -> list[int]:
  """The unbatched ndim of each leaf of ``fault``, in ``jax.tree.leaves`` order."""
  return [UNBATCHED_NDIM[i] for i, value in enumerate(fault) if value is not None]


def is_pdt(fault: Fault) -> bool:
  """Whether ``fault`` is the paper's constant PDT (none of the optional fields given)."""
  return all(value is None for value in fault[2:])


def healthy(num_joints: int = 6, dtype=None) -> Fault:
  """The fault-free case: phi = 1 on every joint."""
  return Fault(jnp.ones(num_joints, dtype), jnp.zeros((), dtype))


def pdt(phi, onset=0.0, dtype=None) -> Fault:
  """A PDT fault with coefficients ``phi`` starting at ``onset`` seconds."""
  phi = jnp.asarray(phi, dtype)
  return Fault(phi, jnp.asarray(onset, phi.dtype))


def ramp(phi, onset, duration, dtype=None) -> Fault:
  """Phi from I to diag(phi) linearly over ``duration`` seconds after ``onset``."""
  fault = pdt(phi, onset, dtype)
  return fault._replace(ramp=jnp.asarray(duration, fault.phi.dtype))


def intermittent(phi, onset, period, duty, dtype=None) -> Fault:
  """PDT in force for the first ``duty`` of every ``period`` seconds after ``onset``."""
  fault = pdt(phi, onset, dtype)
  return fault._replace(period=jnp.asarray(period, fault.phi.dtype),
                        duty=jnp.asarray(duty, fault.phi.dtype))


def lock(joints, num_joints: int, onset=0.0, dtype=None) -> Fault:
  """The actuators of ``joints`` (indices) stuck at their last torque before ``onset``."""
  fault = healthy(num_joints, dtype)
  mask = jnp.zeros(num_joints, fault.phi.dtype).at[jnp.asarray(joints)].set(1.0)
  return fault._replace(onset=jnp.asarray(onset, fault.phi.dtype), lock=mask)


def bias(torque, onset=0.0, dtype=None) -> Fault:
  """An additive torque (n,) [N m] on the actuators after ``onset``."""
  torque = jnp.asarray(torque, dtype)
  return Fault(jnp.ones_like(torque), jnp.asarray(onset, torque.dtype), bias=torque)


def loss(joints, num_joints: int, onset=0.0, dtype=None) -> Fault:
  """The total loss of the actuators of ``joints``: phi = 0 there (a free joint)."""
  phi = jnp.ones(num_joints, dtype).at[jnp.asarray(joints)].set(0.0)
  return pdt(phi, onset)


def in_force(fault: Fault, t: jax.Array) -> jax.Array:
  """() how much of the fault is in force at ``t``, in [0, 1] (1: all of it)."""
  after = t >= fault.onset
  level = after.astype(fault.phi.dtype)
  if fault.ramp is not None:
    ramp = fault.ramp
    safe = jnp.where(ramp > 0, ramp, 1.0)
    level = jnp.where(ramp > 0, jnp.clip((t - fault.onset) / safe, 0.0, 1.0), level)
  if fault.period is not None:
    phase = jnp.mod(t - fault.onset, fault.period)
    level = jnp.where(phase < fault.duty * fault.period, level, 0.0)
  return level


def degradation(fault: Fault, t: jax.Array) -> jax.Array:
  """phi in force at time ``t``: (n,)."""
  if fault.ramp is None and fault.period is None:
    return jnp.where(t >= fault.onset, fault.phi, jnp.ones_like(fault.phi))
  return 1.0 + in_force(fault, t) * (fault.phi - 1.0)


def actuator_torque(fault: Fault, t: jax.Array, tau_c: jax.Array) -> jax.Array:
  """tau_a = Phi(t) tau_c, eq. (2) (+ the bias in force): (n,). A lock needs the
  state of ``locked_torque``."""
  tau = degradation(fault, t) * tau_c
  if fault.bias is not None:
    tau = tau + jnp.where(t >= fault.onset, fault.bias, 0.0)
  return tau


def locked_torque(fault: Fault, t: jax.Array, tau_a: jax.Array,
                  held: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(tau_a with locked joints at their held torque, the held torque for the next sample).

  Before onset the held torque follows tau_a; from onset on it stays, and a locked
  joint gives it. Without ``fault.lock`` it is tau_a, held.
  """
  if fault.lock is None:
    return tau_a, held
  before = t < fault.onset
  held = jnp.where(before, tau_a, held)
  return jnp.where((fault.lock > 0) & ~before, held, tau_a), held


# The paper's three cases (Sec. 4), from ``asmc_jax.model.paper``.
NORMAL_PHI = paper.CASE_PHI["normal"]
CASE1_PHI = paper.CASE_PHI["case1"]
CASE2_PHI = paper.CASE_PHI["case2"]
PAPER_CASES = paper.CASE_PHI

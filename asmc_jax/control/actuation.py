"""What the drive does with the controller's command: delay, saturation, rate limit, lag.

One control sample k, for a ``World`` (``model.world``):

  u_k   = tau_c[k - d]                      (d = ``command_delay``; 0 before t = 0)
  s_k   = clip(u_k, -limit, limit)          (``torque_limit``)
  r_k   = tau_{k-1} + clip(s_k - tau_{k-1}, -R dt, R dt)   (``rate_limit`` R)
  tau_k = tau_{k-1} + (1 - exp(-dt / T)) (r_k - tau_{k-1}) (``drive_lag`` T)

tau_k is the drive's torque, held over the sample; the fault (eq. (2)) acts on it:
tau_a = Phi tau_k, so with a limit alone tau_a = Phi sat(tau_c) (the limit is the
drive's, before the degradation of the actuator). Each element is the identity when
off (inf limits, T = 0), to the bit. Derivatives: the limits' subgradients (1 inside
the band, 0 where clipped), the lag's own.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from asmc_jax.model.world import World


class DriveState(NamedTuple):
  """Attributes: commands: (d, n) the last d commands, oldest first; torque: (n,) the
  drive's torque at the previous sample."""

  commands: jax.Array
  torque: jax.Array


def init(world: World, num_joints: int, dtype) -> DriveState:
  """At k = 0: no command sent before t = 0, the drive at rest (zero torque)."""
  return DriveState(jnp.zeros((world.command_delay, num_joints), dtype),
                    jnp.zeros((num_joints,), dtype))


def _received(world: World, state: DriveState,
              tau_c: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(u_k, the commands to keep): the command the drive acts on at this sample."""
  if world.command_delay:
    return state.commands[0], jnp.concatenate([state.commands[1:], tau_c[None]])
  return tau_c, state.commands


def saturated(world: World, state: DriveState, tau_c: jax.Array) -> jax.Array:
  """(n,) bool: the command the drive acts on at this sample, |u_k|, is beyond the
  torque limit (``drive`` clips it)."""
  command, _ = _received(world, state, tau_c)
  return jnp.abs(command) > world.torque_limit


def drive(world: World, state: DriveState, tau_c: jax.Array,
          dt) -> tuple[jax.Array, DriveState]:
  """(the drive's torque tau_k (n,), next state) for the command ``tau_c``."""
  command, commands = _received(world, state, tau_c)
  limit = world.torque_limit
  tau = jnp.clip(command, -limit, limit)
  rate = world.rate_limit
  step = jnp.where(jnp.isfinite(rate), rate, 0.0) * dt
  rated = state.torque + jnp.clip(tau - state.torque, -step, step)
  tau = jnp.where(jnp.isfinite(rate), rated, tau)
  lag = world.drive_lag
  gain = 1.0 - jnp.exp(-dt / jnp.where(lag > 0, lag, 1.0))
  tau = jnp.where(lag > 0, state.torque + gain * (tau - state.torque), tau)
  return tau, DriveState(commands, tau)

"""What the controller sees: encoder readings, their noise, delay and the velocity estimate.

One control sample k, for a ``World`` (``model.world``):

  y_k = quantize(q_k) + noise_std * z_k,     z_k ~ N(0, I) keyed by (seed, rollout, k)

the encoder reads the true angle to its resolution 2 pi / encoder_counts, then the
reading chain adds Gaussian noise. The controller sees y_{k-d} (d =
``measurement_delay``; before t = 0 the arm is at rest at q0) and estimates q' from
what it sees:

* ``"exact"``: the true q'_{k-d} (the paper's loop, with d = 0);
* ``"difference"``: (y_{k-d} - y_{k-d-1}) / dt;
* ``"filtered"``: that difference through a first-order low-pass of cutoff f_c,
  v_k = v_{k-1} + b (diff_k - v_{k-1}), b = 1 - exp(-2 pi f_c dt) (exact
  discretisation of the low-pass for a held input).

Derivatives: the noise is a fixed realisation (no derivative); ``quantize`` passes
derivatives straight through (d quantize(q) / dq = 1, the straight-through
estimator: the staircase's own derivative is 0 almost everywhere, which would tell a
tuner nothing).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from asmc_jax.model.world import World


class SensorState(NamedTuple):
  """What the sensing keeps between control samples.

  Attributes:
    readings: (d, n) the last d readings, oldest first (d = ``measurement_delay``).
    rates: (d, n) the true q' at those readings (for ``"exact"`` with a delay).
    previous: (n,) the reading the controller saw at the previous sample.
    velocity: (n,) the filtered velocity estimate at the previous sample.
  """

  readings: jax.Array
  rates: jax.Array
  previous: jax.Array
  velocity: jax.Array


def noise(world: World, rollout, step, num_joints: int, dtype) -> jax.Array:
  """(n,) standard normal draws of control sample ``step`` of rollout ``rollout``:
  the same for every engine and batch size (threefry keyed by seed, rollout, step)."""
  key = jax.random.fold_in(jax.random.fold_in(jax.random.key(world.seed), rollout), step)
  return jax.random.normal(key, (num_joints,), dtype)


def quantize(q: jax.Array, counts: jax.Array) -> jax.Array:
  """q read by an encoder of ``counts`` per revolution (0: exactly), rounded to the
  nearest count; its derivative is passed straight through."""
  resolution = 2 * jnp.pi / jnp.where(counts > 0, counts, 1.0)
  read = jnp.round(q / resolution) * resolution
  return jnp.where(counts > 0, q + jax.lax.stop_gradient(read - q), q)


def read(world: World, q: jax.Array, rollout, step) -> jax.Array:
  """(n,) the encoder reading y_k of the true angles ``q`` at sample ``step``."""
  y = quantize(q, world.encoder_counts)
  return y + world.noise_std * noise(world, rollout, step, q.shape[-1], q.dtype)


def init(world: World, q0: jax.Array, qd0: jax.Array) -> SensorState:
  """The state at k = 0: the arm at rest at (q0, qd0) before t = 0, read without noise
  (the readings before the start); the filtered estimate starts at qd0."""
  d = world.measurement_delay
  y0 = quantize(q0, world.encoder_counts)
  return SensorState(readings=jnp.broadcast_to(y0, (d,) + y0.shape),
                     rates=jnp.broadcast_to(qd0, (d,) + qd0.shape),
                     previous=y0, velocity=qd0)


def observe(world: World, state: SensorState, q: jax.Array, qd: jax.Array, dt, rollout,
            step) -> tuple[tuple[jax.Array, jax.Array], SensorState]:
  """((q seen, q' estimated), next state) at sample ``step``, true state (q, qd)."""
  y = read(world, q, rollout, step)
  if world.measurement_delay:
    seen, rate = state.readings[0], state.rates[0]
    readings = jnp.concatenate([state.readings[1:], y[None]])
    rates = jnp.concatenate([state.rates[1:], qd[None]])
  else:
    seen, rate, readings, rates = y, qd, state.readings, state.rates
  difference = (seen - state.previous) / dt
  if world.velocity == "exact":
    velocity = rate
  elif world.velocity == "difference":
    velocity = difference
  else:
    gain = 1.0 - jnp.exp(-2 * jnp.pi * world.velocity_cutoff * dt)
    velocity = state.velocity + gain * (difference - state.velocity)
  return (seen, velocity), SensorState(readings, rates, seen, velocity)

"""Per-rollout performance metrics, accumulated online inside the scan.

Accumulating in the scan carry keeps sweeps of many thousands of rollouts free
of stored time series. Windows:

* ``max_abs_error`` and ``rms_error`` use the samples with t >= ``transient``
  (the paper judges tracking "after about 0.5 s"; the default window starts
  at 1 s);
* ``iae``, ``max_abs_tau`` and ``tau_variation`` use the whole horizon.

Once a rollout diverges its accumulators stop changing, so metrics stay finite
and ``diverged`` tells which rollouts to leave out of aggregates.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Metrics(NamedTuple):
  """Per-rollout metrics; (n,) per joint unless noted.

  Attributes:
    max_abs_error: max |e| over t >= transient [rad].
    rms_error: root mean square of e over t >= transient [rad].
    iae: integral of |e| dt over the horizon [rad s].
    max_abs_tau: max |tau_c| over the horizon [N m].
    tau_variation: total variation sum |tau_c[k] - tau_c[k-1]| (chattering) [N m].
    final_psi_hat: psi_hat at the end of the horizon [rad/s^2].
    diverged: () bool, the state left the finite, bounded region.
    divergence_time: () time of divergence [s]; inf if it never diverged.
  """

  max_abs_error: jax.Array
  rms_error: jax.Array
  iae: jax.Array
  max_abs_tau: jax.Array
  tau_variation: jax.Array
  final_psi_hat: jax.Array
  diverged: jax.Array
  divergence_time: jax.Array


class Accumulator(NamedTuple):
  """Running sums of ``Metrics`` carried through the scan."""

  max_abs_error: jax.Array
  sum_sq_error: jax.Array
  window_count: jax.Array
  iae: jax.Array
  max_abs_tau: jax.Array
  tau_variation: jax.Array
  previous_tau: jax.Array
  diverged: jax.Array
  divergence_time: jax.Array


def init(num_joints: int, dtype) -> Accumulator:
  zeros = jnp.zeros(num_joints, dtype)
  return Accumulator(
      max_abs_error=zeros, sum_sq_error=zeros, window_count=jnp.zeros((), dtype),
      iae=zeros, max_abs_tau=zeros, tau_variation=zeros, previous_tau=zeros,
      diverged=jnp.zeros((), bool),
      divergence_time=jnp.full((), jnp.inf, dtype))


def update(acc: Accumulator, t, error, tau, dt, transient, is_first,
           diverged_now) -> Accumulator:
  """Adds the sample at time ``t`` unless the rollout has already diverged."""
  live = ~acc.diverged
  in_window = live & (t >= transient)
  abs_error = jnp.abs(error)
  step_variation = jnp.where(is_first, 0.0, jnp.abs(tau - acc.previous_tau))
  new = Accumulator(
      max_abs_error=jnp.where(in_window, jnp.maximum(acc.max_abs_error, abs_error),
                              acc.max_abs_error),
      sum_sq_error=jnp.where(in_window, acc.sum_sq_error + error**2, acc.sum_sq_error),
      window_count=jnp.where(in_window, acc.window_count + 1, acc.window_count),
      iae=jnp.where(live, acc.iae + dt * abs_error, acc.iae),
      max_abs_tau=jnp.where(live, jnp.maximum(acc.max_abs_tau, jnp.abs(tau)),
                            acc.max_abs_tau),
      tau_variation=jnp.where(live, acc.tau_variation + step_variation,
                              acc.tau_variation),
      previous_tau=jnp.where(live, tau, acc.previous_tau),
      diverged=acc.diverged | diverged_now,
      divergence_time=jnp.where(live & diverged_now, t, acc.divergence_time),
  )
  return new


def finalize(acc: Accumulator, psi_hat) -> Metrics:
  count = jnp.maximum(acc.window_count, 1)
  return Metrics(
      max_abs_error=acc.max_abs_error,
      rms_error=jnp.sqrt(acc.sum_sq_error / count),
      iae=acc.iae,
      max_abs_tau=acc.max_abs_tau,
      tau_variation=acc.tau_variation,
      final_psi_hat=psi_hat,
      diverged=acc.diverged,
      divergence_time=acc.divergence_time,
  )


def masked_mean(values: jax.Array, diverged: jax.Array) -> jax.Array:
  """Mean over the leading (batch) axis of the rollouts that did not diverge.

  Args:
    values: (batch, ...) a metric.
    diverged: (batch,) flags.

  Returns:
    (...) the mean over finite rollouts; NaN only if every rollout diverged.
  """
  keep = ~diverged.reshape(diverged.shape + (1,) * (values.ndim - 1))
  total = jnp.sum(jnp.where(keep, values, 0.0), axis=0)
  return total / jnp.sum(keep, axis=0)

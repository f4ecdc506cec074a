"""Per-rollout performance metrics, accumulated online inside the scan.

Accumulating in the scan carry keeps sweeps of many thousands of rollouts free
of stored time series. Windows:

* ``max_abs_error``, ``rms_error`` and ``steady_tau_variation`` use the samples
  with t >= ``transient`` (the paper judges tracking "after about 0.5 s"; the
  default window starts at 1 s);
* ``iae``, ``max_abs_tau``, ``tau_variation`` and ``time_saturated`` use the
  whole horizon.

``time_saturated`` is the time the drive clipped the command at its torque limit
(``model.world.World.torque_limit``); only a loop in a world can saturate
(``WORLD_METRICS``), so an engine that runs the ideal loop alone reports 0.

``tau_variation`` over the whole horizon counts the start-up transient: with
q'(0) = 0 != q_d'(0), the first sample's alpha e'(0) term commands a torque
that decays within about 0.1 s, and for large alpha that one transient is most
of the total. ``steady_tau_variation`` is the chattering of the tracking phase
alone.

Three further sums serve gradient-based tuning: ``ise`` and
``tau_sq_integral`` (whole horizon) and ``soft_max_error``, a smooth stand-in
for ``max_abs_error`` on the same window: the power mean

  soft_max_error = ((1 / N) sum_k (e_k^2 + eps^2)^(p / 2))^(1 / p),  p = 16,

accumulated in the log domain (``logaddexp``) so that small errors neither
underflow in float32 nor leave the gradient undefined at e = 0. It lies
between about N^(-1/p) max|e| and max|e|; for the paper's smooth error
histories it is within tens of percent of the max and moves with it.

Once a rollout diverges its accumulators stop changing (the sample of the
step that diverges is left out too: its torque may already be non-finite), so
``diverged`` tells which rollouts to leave out of aggregates. Every metric is
finite for every rollout, diverged or not, except ``divergence_time`` (inf
exactly when the rollout did not diverge): a sum that would overflow the dtype
(e.g. ``tau_sq_integral`` for a huge psi_hat(0) or k) saturates at the dtype's
largest finite number, ``jnp.finfo(dtype).max``, instead of becoming inf. Sums
that stay finite are unchanged to the bit.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

SOFT_MAX_POWER = 16.0
SOFT_MAX_EPS = 1e-9  # [rad], keeps log(e^2 + eps^2) finite at e = 0


class Metrics(NamedTuple):
  """Per-rollout metrics; (n,) per joint unless noted.

  Attributes:
    max_abs_error: max |e| over t >= transient [rad].
    rms_error: root mean square of e over t >= transient [rad].
    iae: integral of |e| dt over the horizon [rad s].
    max_abs_tau: max |tau_c| over the horizon [N m].
    tau_variation: total variation sum |tau_c[k] - tau_c[k-1]| (chattering) [N m].
    steady_tau_variation: the same sum over the samples with t_k >= transient
      (tau_c[k-1] may precede the window) [N m].
    final_psi_hat: psi_hat at the end of the horizon [rad/s^2].
    diverged: () bool, the state left the finite, bounded region.
    divergence_time: () time of divergence [s]; inf if it never diverged.
    ise: integral of e^2 dt over the horizon [rad^2 s].
    tau_sq_integral: integral of tau_c^2 dt over the horizon [N^2 m^2 s].
    soft_max_error: smooth surrogate of ``max_abs_error`` (power mean with
      p = ``SOFT_MAX_POWER``) over t >= transient [rad].
    time_saturated: time over the horizon the command the drive received was
      beyond its torque limit (clipped) [s].
  """

  max_abs_error: jax.Array
  rms_error: jax.Array
  iae: jax.Array
  max_abs_tau: jax.Array
  tau_variation: jax.Array
  final_psi_hat: jax.Array
  diverged: jax.Array
  divergence_time: jax.Array
  ise: jax.Array
  tau_sq_integral: jax.Array
  soft_max_error: jax.Array
  steady_tau_variation: jax.Array
  time_saturated: jax.Array


# Metrics only a loop in a world changes (0 in the ideal loop).
WORLD_METRICS = ("time_saturated",)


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
  ise: jax.Array
  tau_sq_integral: jax.Array
  log_sum_pow_error: jax.Array
  steady_tau_variation: jax.Array
  time_saturated: jax.Array


def init(num_joints: int, dtype) -> Accumulator:
  zeros = jnp.zeros(num_joints, dtype)
  return Accumulator(
      max_abs_error=zeros, sum_sq_error=zeros, window_count=jnp.zeros((), dtype),
      iae=zeros, max_abs_tau=zeros, tau_variation=zeros, previous_tau=zeros,
      diverged=jnp.zeros((), bool),
      divergence_time=jnp.full((), jnp.inf, dtype),
      ise=zeros, tau_sq_integral=zeros,
      # log(0) stand-in: finite, so logaddexp and its gradient stay finite.
      log_sum_pow_error=jnp.full(num_joints, jnp.finfo(dtype).min / 4, dtype),
      steady_tau_variation=zeros, time_saturated=zeros)


def _saturate(x):
  """``x`` with +inf (an overflowed sum of non-negative terms) replaced by the
  dtype's largest finite number; finite values unchanged."""
  return jnp.minimum(x, jnp.finfo(jnp.result_type(x)).max)


def update(acc: Accumulator, t, error, tau, dt, transient, is_first,
           diverged_now, saturated=None) -> Accumulator:
  """Adds the sample at time ``t`` unless the rollout diverges at or before it;
  ``saturated``: (n,) bool, the drive clipped this sample's command (None: it did not)."""
  live = ~acc.diverged
  take = live & ~diverged_now
  in_window = take & (t >= transient)
  abs_error = jnp.abs(error)
  step_variation = jnp.where(is_first, 0.0, jnp.abs(tau - acc.previous_tau))
  new = Accumulator(
      max_abs_error=jnp.where(in_window, jnp.maximum(acc.max_abs_error, abs_error),
                              acc.max_abs_error),
      sum_sq_error=jnp.where(in_window, _saturate(acc.sum_sq_error + error**2),
                             acc.sum_sq_error),
      window_count=jnp.where(in_window, acc.window_count + 1, acc.window_count),
      iae=jnp.where(take, _saturate(acc.iae + dt * abs_error), acc.iae),
      max_abs_tau=jnp.where(take, jnp.maximum(acc.max_abs_tau, jnp.abs(tau)),
                            acc.max_abs_tau),
      tau_variation=jnp.where(take, _saturate(acc.tau_variation + step_variation),
                              acc.tau_variation),
      previous_tau=jnp.where(take, tau, acc.previous_tau),
      diverged=acc.diverged | diverged_now,
      divergence_time=jnp.where(live & diverged_now, t, acc.divergence_time),
      ise=jnp.where(take, _saturate(acc.ise + dt * error**2), acc.ise),
      tau_sq_integral=jnp.where(take, _saturate(acc.tau_sq_integral + dt * tau**2),
                                acc.tau_sq_integral),
      log_sum_pow_error=jnp.where(
          in_window,
          jnp.logaddexp(acc.log_sum_pow_error,
                        0.5 * SOFT_MAX_POWER * jnp.log(error**2 + SOFT_MAX_EPS**2)),
          acc.log_sum_pow_error),
      steady_tau_variation=jnp.where(
          in_window, _saturate(acc.steady_tau_variation + step_variation),
          acc.steady_tau_variation),
      time_saturated=(acc.time_saturated if saturated is None else
                      jnp.where(take & saturated, acc.time_saturated + dt,
                                acc.time_saturated)),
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
      final_psi_hat=_saturate(psi_hat),
      diverged=acc.diverged,
      divergence_time=acc.divergence_time,
      ise=acc.ise,
      tau_sq_integral=acc.tau_sq_integral,
      soft_max_error=_saturate(
          jnp.exp((acc.log_sum_pow_error - jnp.log(count)) / SOFT_MAX_POWER)),
      steady_tau_variation=acc.steady_tau_variation,
      time_saturated=acc.time_saturated,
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

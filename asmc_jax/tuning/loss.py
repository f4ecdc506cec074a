"""The loss: per-rollout costs, the stability penalty, the risk over the batch.

``evaluate`` and ``loss_and_grad`` are the two jitted functions of the gains
that run the rollouts (``rollout`` under ``vmap``, or the fused engine). The
gradient is assembled per rollout (``_batch_loss_and_grad``), so a rollout
past ``trust_ratio`` or with a non-finite gradient is steered by its penalty
alone.
"""

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from asmc_jax import controllers
from asmc_jax.faults import Fault
from asmc_jax.metrics import Metrics
from asmc_jax.plants import plant_params
from asmc_jax.rollout import RolloutConfig, rollout, simulate
from asmc_jax.tuning.scenarios import Scenarios
from asmc_jax.tuning.spec import LossSpec


class Terms(NamedTuple):
  """Raw per-rollout cost terms, each (B,) (before normalisation).

  Attributes:
    ise: sum_j int e_j^2 dt [rad^2 s].
    soft_max: mean_j of the smooth max |e_j| for t >= transient [rad].
    effort: sum_j int tau_j^2 dt [N^2 m^2 s].
    chattering: sum_j total variation of tau_c,j [N m].
  """

  ise: jax.Array
  soft_max: jax.Array
  effort: jax.Array
  chattering: jax.Array


class LossAux(NamedTuple):
  """Diagnostics of one loss evaluation.

  Attributes:
    costs: (B,) per-rollout costs.
    performance: () the risk of the costs without the stability penalty (the
      part of the loss that measures the closed loop, not the gains).
    terms: raw ``Terms``.
    stability_ratio: (B, n) dt max(psi_hat(T) / a, alpha).
    stability_penalty: (B,).
    metrics: the rollouts' ``Metrics`` (leading axis B).
    dropped: (B,) rollouts whose trajectory derivative was left out of the
      gradient: past ``trust_ratio``, or a finite cost with a non-finite
      gradient (``loss_and_grad``; all False from ``evaluate``).
  """

  costs: jax.Array
  performance: jax.Array
  terms: Terms
  stability_ratio: jax.Array
  stability_penalty: jax.Array
  metrics: Metrics
  dropped: jax.Array


def cost_terms(metrics: Metrics) -> Terms:
  """The raw tracking, effort and chattering terms of each rollout."""
  return Terms(ise=jnp.sum(metrics.ise, axis=-1),
               soft_max=jnp.mean(metrics.soft_max_error, axis=-1),
               effort=jnp.sum(metrics.tau_sq_integral, axis=-1),
               chattering=jnp.sum(metrics.tau_variation, axis=-1))


def stability_ratio(gains: controllers.Gains, metrics: Metrics, dt: float) -> jax.Array:
  """dt max(psi_hat_max / a, alpha): (B, n); the sampled loop needs it below 2."""
  psi_max = jnp.maximum(metrics.final_psi_hat, gains.psi0)
  return dt * jnp.maximum(psi_max / gains.boundary, gains.alpha)


def _direct_stability_ratio(gains: controllers.Gains, metrics: Metrics, dt: float):
  """``stability_ratio`` in value; in derivative, the gains' direct effect only.

  psi_hat(T) = psi_hat(0) + delta int |s| dt (eq. 11) enters with the
  integral held constant, so no derivative goes through the trajectory.
  """
  active = gains.delta > 0
  safe_delta = jnp.where(active, gains.delta, 1.0)
  surface_integral = jax.lax.stop_gradient(
      jnp.where(active, (metrics.final_psi_hat - gains.psi0) / safe_delta, 0.0))
  psi_max = jnp.maximum(gains.psi0 + gains.delta * surface_integral, gains.psi0)
  return dt * jnp.maximum(psi_max / gains.boundary, gains.alpha)


def stability_penalty(ratio: jax.Array, loss: LossSpec) -> jax.Array:
  """weight x sum_j (relu(ratio_j - margin) / margin)^2 over the last axis."""
  excess = jax.nn.relu(ratio - loss.stability_margin) / loss.stability_margin
  return loss.stability_weight * jnp.sum(excess**2, axis=-1)


def risk_measure(costs: jax.Array, risk: str, fraction: float) -> jax.Array:
  """Mean of ``costs`` (B,), or CVaR: the mean of the worst ceil(fraction B)."""
  if risk == "mean":
    return jnp.mean(costs)
  worst = max(1, math.ceil(fraction * costs.shape[0]))
  return jnp.mean(jax.lax.top_k(costs, worst)[0])


class RolloutCost(NamedTuple):
  """One rollout's share of the loss: ``cost = performance + penalty``."""

  cost: jax.Array
  performance: jax.Array
  penalty: jax.Array
  ratio: jax.Array
  metrics: Metrics


def rollout_cost(gains: controllers.Gains, plant, fault: Fault, model, reference,
                 normalizers: jax.Array, config: RolloutConfig,
                 loss: LossSpec, q0=None) -> tuple[jax.Array, RolloutCost]:
  """One rollout's cost: weighted normalised terms + divergence + stability penalty.

  A diverged rollout adds ``divergence_penalty`` x (1 + the share of the
  horizon lost), with no gradient. ``q0``: (n,) initial angles (None: zeros).
  Returns (cost, its parts).
  """
  metrics = rollout(plant_params(config.plant, plant), model, gains, fault, reference,
                    config, q0=q0).metrics
  return metrics_cost(gains, metrics, normalizers, config, loss)


def metrics_cost(gains: controllers.Gains, metrics: Metrics, normalizers: jax.Array,
                 config: RolloutConfig, loss: LossSpec) -> tuple[jax.Array, RolloutCost]:
  """``rollout_cost`` from one rollout's metrics (whichever engine ran it)."""
  terms = cost_terms(metrics)
  weights = (loss.ise_weight, loss.soft_max_weight, loss.effort_weight,
             loss.chattering_weight)
  cost = sum(w * term / norm for w, term, norm in zip(weights, terms, normalizers) if w)
  lost = (config.horizon - jnp.minimum(metrics.divergence_time, config.horizon)) / config.horizon
  diverged = jnp.where(metrics.diverged, loss.divergence_penalty * (1.0 + lost), 0.0)
  performance = cost + jax.lax.stop_gradient(diverged)
  ratio = stability_ratio(gains, metrics, config.dt)
  penalty = stability_penalty(ratio, loss)
  total = performance + penalty
  return total, RolloutCost(total, performance, penalty, ratio, metrics)


def _loss_from_parts(parts: RolloutCost, loss: LossSpec, dropped=None) -> tuple[jax.Array,
                                                                               LossAux]:
  value = risk_measure(parts.cost, loss.risk, loss.cvar_fraction)
  performance = risk_measure(parts.performance, loss.risk, loss.cvar_fraction)
  dropped = jnp.zeros(parts.cost.shape, bool) if dropped is None else dropped
  return value, LossAux(parts.cost, performance, cost_terms(parts.metrics), parts.ratio,
                        parts.penalty, parts.metrics, dropped)


def batch_loss(gains: controllers.Gains, scenarios: Scenarios, model,
               reference, normalizers: jax.Array, config: RolloutConfig,
               loss: LossSpec, engine: str = "xla", q0=None) -> tuple[jax.Array, LossAux]:
  """The risk of the per-rollout costs for ``gains`` (see the module docstring).

  Args:
    gains: (n,) leaves, shared by the batch.
    scenarios: the batch.
    model: the controller's (nominal) model (a ``Robot`` or a ``SerialChain``).
    reference: desired trajectory.
    normalizers: (4,) I_0, S_0, E_0, V_0 (ones for raw terms).
    config: static rollout options.
    loss: static loss options.
    engine: ``"xla"`` or ``"fused"`` (static; see ``rollout.simulate``).
    q0: (n,) initial angles shared by the batch; None: zeros (the paper's start).

  Returns:
    () loss and diagnostics.
  """
  if engine == "fused":
    tiled = _tile(gains, scenarios.fault.onset.shape[0])
    _, parts = _fused_costs(tiled, scenarios, model, reference, normalizers, config, loss, q0)
    return _loss_from_parts(parts, loss)
  one = lambda plant, fault: rollout_cost(gains, plant, fault, model, reference, normalizers,
                                          config, loss, q0)[1]
  return _loss_from_parts(jax.vmap(one)(scenarios.plant, scenarios.fault), loss)


def _tile(gains: controllers.Gains, batch: int) -> controllers.Gains:
  return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), gains)


def _fused_costs(tiled, scenarios, model, reference, normalizers, config, loss, q0=None):
  """(costs (B,), parts) of ``metrics_cost`` with per-rollout gains, on the fused engine."""
  metrics = simulate(scenarios.plant, model, tiled, scenarios.fault, reference, config,
                     q0=q0, engine="fused", batch_bucket=0).metrics  # B is fixed by the jit
  return jax.vmap(lambda g, m: metrics_cost(g, m, normalizers, config, loss))(tiled, metrics)


def _per_rollout_value_and_grad(gains, scenarios, model, reference, normalizers, config,
                                loss, engine, q0=None):
  """((costs, parts), d cost_b / d gains per rollout b): (B,) and (B, n) leaves.

  ``"xla"``: ``vmap`` of ``value_and_grad`` through ``rollout``. ``"fused"``:
  one reverse pass of the fused engine's adjoint, with every rollout given its
  own copy of the gains, so d (sum_b cost_b) / d gains_b is rollout b's
  gradient.
  """
  if engine == "xla":
    def one(g, plant, fault):
      return rollout_cost(g, plant, fault, model, reference, normalizers, config, loss, q0)
    return jax.vmap(jax.value_and_grad(one, has_aux=True), in_axes=(None, 0, 0))(
        gains, scenarios.plant, scenarios.fault)

  def total(tiled):
    costs, parts = _fused_costs(tiled, scenarios, model, reference, normalizers, config, loss,
                                q0)
    return jnp.sum(costs), (costs, parts)

  (_, (costs, parts)), per_rollout = jax.value_and_grad(total, has_aux=True)(
      _tile(gains, scenarios.fault.onset.shape[0]))
  return (costs, parts), per_rollout


def _all_finite_per_row(tree) -> jax.Array:
  leaves = [jnp.isfinite(x).reshape(x.shape[0], -1).all(axis=1) for x in jax.tree.leaves(tree)]
  return functools.reduce(jnp.logical_and, leaves)


def _batch_loss_and_grad(gains: controllers.Gains, scenarios: Scenarios, model,
                         reference, normalizers: jax.Array, config: RolloutConfig,
                         loss: LossSpec, engine: str = "xla", q0=None):
  """``batch_loss`` and its gradient, assembled from per-rollout gradients.

  d loss / d gains = sum_b (d risk / d c_b) (d c_b / d gains). A rollout past
  ``loss.trust_ratio``, or whose cost is finite but whose gradient is not, is
  "dropped" (``aux.dropped``): its d c_b / d gains is replaced by the
  derivative of its stability penalty with the trajectory held fixed, which
  still pushes its gains back from the limit. With nothing dropped this is
  ``grad(batch_loss)``.
  """
  (costs, parts), per_rollout = _per_rollout_value_and_grad(
      gains, scenarios, model, reference, normalizers, config, loss, engine, q0)
  weights = jax.grad(lambda c: risk_measure(c, loss.risk, loss.cvar_fraction))(costs)
  untrusted = jnp.max(parts.ratio, axis=-1) > loss.trust_ratio
  dropped = jnp.isfinite(costs) & (untrusted | ~_all_finite_per_row(per_rollout))
  metrics = jax.lax.stop_gradient(parts.metrics)
  direct = jax.vmap(jax.grad(lambda g, m: stability_penalty(
      _direct_stability_ratio(g, m, config.dt), loss)), in_axes=(None, 0))(gains, metrics)
  mask = lambda x: dropped.reshape((-1,) + (1,) * (x.ndim - 1))
  grad = jax.tree.map(
      lambda g, d: jnp.tensordot(weights, jnp.where(mask(g), d, g), axes=1),
      per_rollout, direct)
  return _loss_from_parts(parts, loss, dropped), grad


evaluate = jax.jit(batch_loss, static_argnames=("config", "loss", "engine"))
evaluate.__doc__ = """``batch_loss``, jit-compiled (forward only).

Pass gains of the model's dtype, strongly typed (``paper_gains``, or
``jnp.asarray(x, dtype)``): weakly typed leaves compile a second program."""

loss_and_grad = jax.jit(_batch_loss_and_grad, static_argnames=("config", "loss", "engine"))
loss_and_grad.__doc__ = ("((loss, aux), d loss / d gains) of ``batch_loss``, "
                         "jit-compiled; gradients for every ``Gains`` field. Rollouts "
                         "past ``loss.trust_ratio`` or with a non-finite gradient count "
                         "only through their stability penalty (``aux.dropped``; see "
                         "``_batch_loss_and_grad``).")


def normalizers_for(aux: LossAux) -> jax.Array:
  """(4,) I_0, S_0, E_0, V_0: batch means of the raw terms, floored away from zero."""
  means = jnp.stack([jnp.mean(t) for t in aux.terms])
  return jnp.maximum(means, jnp.finfo(means.dtype).tiny ** 0.5)

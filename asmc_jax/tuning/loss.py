"""The loss: per-rollout costs, the stability penalty, the risk over the batch,
and budgets on batch means.

  loss = risk_b(cost_b) + sum_k (relu(lambda_k + rho g_k)^2 - lambda_k^2) / (2 rho),
  g_k  = mean_b(X_kb) / budget_k - 1   (X: chattering, effort; budgets > 0 only)

``evaluate`` and ``loss_and_grad`` are the two jitted functions of the gains
that run the rollouts (``rollout`` under ``vmap``, or the fused engine). The
gradient is assembled per rollout (``_batch_loss_and_grad``), so a rollout
past ``trust_ratio``, with a non-finite gradient or (``outlier_factor``) with
an outlying one is steered by its penalty alone.
"""

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from asmc_jax import validation
from asmc_jax.control import controllers
from asmc_jax.engines import program_cache
from asmc_jax.model.faults import Fault
from asmc_jax.control.metrics import Metrics
from asmc_jax.plants import plant_params
from asmc_jax.engines.config import RolloutConfig
from asmc_jax.engines.xla import rollout
from asmc_jax.engines.simulate import simulate
from asmc_jax.tuning.scenarios import Scenarios
from asmc_jax.tuning.spec import BUDGETED, UNSCALED, WEIGHTS, LossSpec


class Terms(NamedTuple):
  """Raw per-rollout cost terms, each (B,) (before normalisation).

  Attributes:
    ise: sum_j int e_j^2 dt [rad^2 s].
    soft_max: mean_j of the smooth max |e_j| for t >= transient [rad].
    effort: sum_j int tau_j^2 dt [N^2 m^2 s].
    chattering: sum_j total variation of tau_c,j [N m].
    max_error: max_j max |e_j| for t >= transient [rad].
    band: 1 - prod_j sigmoid((band - max |e_j|) / (temperature band)): a
      smooth "outside the band" in [0, 1].
    saturation: mean_j of the time the drive clipped tau_c at its limit [s].
  """

  ise: jax.Array
  soft_max: jax.Array
  effort: jax.Array
  chattering: jax.Array
  max_error: jax.Array
  band: jax.Array
  saturation: jax.Array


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
      gradient: past ``trust_ratio``, a finite cost with a non-finite
      gradient, or an outlying one (``outlier_factor``) (``loss_and_grad``;
      all False from ``evaluate``).
    violation: (2,) g_k = batch mean / budget - 1 of chattering and effort
      (``spec.BUDGETED``; 0 where there is no budget).
    constraint: () the budgets' term of the loss.
  """

  costs: jax.Array
  performance: jax.Array
  terms: Terms
  stability_ratio: jax.Array
  stability_penalty: jax.Array
  metrics: Metrics
  dropped: jax.Array
  violation: jax.Array
  constraint: jax.Array


def in_band_indicator(max_abs_error: jax.Array, loss: LossSpec) -> jax.Array:
  """prod_j sigmoid((band - max |e_j|) / (temperature band)): (...) from (..., n)."""
  margin = (loss.band - max_abs_error) / (loss.band_temperature * loss.band)
  return jnp.prod(jax.nn.sigmoid(margin), axis=-1)


def cost_terms(metrics: Metrics, loss: LossSpec = LossSpec()) -> Terms:
  """The raw tracking, effort, chattering and band terms of each rollout."""
  return Terms(ise=jnp.sum(metrics.ise, axis=-1),
               soft_max=jnp.mean(metrics.soft_max_error, axis=-1),
               effort=jnp.sum(metrics.tau_sq_integral, axis=-1),
               chattering=jnp.sum(metrics.steady_tau_variation
                                  if loss.chattering_window == "transient"
                                  else metrics.tau_variation, axis=-1),
               max_error=jnp.max(metrics.max_abs_error, axis=-1),
               band=1.0 - in_band_indicator(metrics.max_abs_error, loss),
               saturation=jnp.mean(metrics.time_saturated, axis=-1))


def stability_ratio(gains: controllers.Gains, metrics: Metrics, dt: float) -> jax.Array:
  """dt max(psi_hat_max / a, alpha): (B, n); the sampled loop needs it below 2."""
  psi_max = jnp.maximum(metrics.final_psi_hat, gains.psi0)
  return dt * jnp.maximum(psi_max / gains.boundary, gains.alpha)


def _direct_stability_ratio(gains: controllers.Gains, metrics: Metrics, dt: float):
  """``stability_ratio`` in value; in derivative, the gains' direct effect only.

  psi_hat(T) = psi_hat(0) + delta int |s| dt (eq. 11) enters with the
  integral held constant, so no derivative goes through the trajectory; a
  psi_hat(T) at its bound ``gains.psi_max`` enters as that bound.
  """
  active = gains.delta > 0
  safe_delta = jnp.where(active, gains.delta, 1.0)
  surface_integral = jax.lax.stop_gradient(
      jnp.where(active, (metrics.final_psi_hat - gains.psi0) / safe_delta, 0.0))
  psi_max = jnp.maximum(gains.psi0 + gains.delta * surface_integral, gains.psi0)
  if gains.psi_max is not None:
    psi_max = jnp.where(metrics.final_psi_hat >= gains.psi_max, gains.psi_max, psi_max)
  return dt * jnp.maximum(psi_max / gains.boundary, gains.alpha)


def bounded_ratio(gains: controllers.Gains, ratio: jax.Array, dt: float) -> jax.Array:
  """The ratio the stability penalty holds: (B, n) or (n,), like ``ratio``.

  With a finite bound ``gains.psi_max`` it is dt max(psi_max / a, alpha): psi_hat
  only grows (eq. (11)), so some plant, at some time, takes it to its bound, and a
  bound inside the margin keeps every plant inside it; the derivative is then the
  gains' alone. Unbounded joints (None or +inf) keep the rollout's ``ratio``.
  """
  if gains.psi_max is None:
    return ratio
  finite = jnp.isfinite(gains.psi_max)
  cap = jnp.where(finite, gains.psi_max, 0.0)  # no inf in the unused branch's derivative
  bound = dt * jnp.maximum(cap / gains.boundary, gains.alpha)
  return jnp.where(finite, jnp.maximum(bound, ratio), ratio)


def stability_penalty(ratio: jax.Array, loss: LossSpec) -> jax.Array:
  """weight x sum_j (relu(ratio_j - margin) / margin)^2 over the last axis."""
  excess = jax.nn.relu(ratio - loss.stability_margin) / loss.stability_margin
  return loss.stability_weight * jnp.sum(excess**2, axis=-1)


def risk_measure(costs: jax.Array, risk: str, fraction: float,
                 quantile: float = 0.95) -> jax.Array:
  """Of ``costs`` (B,): the mean, CVaR (the mean of the worst ceil(fraction B)) or
  the ``quantile``-quantile (linear interpolation between order statistics)."""
  if risk == "mean":
    return jnp.mean(costs)
  if risk == "quantile":
    return jnp.quantile(costs, quantile)
  worst = max(1, math.ceil(fraction * costs.shape[0]))
  return jnp.mean(jax.lax.top_k(costs, worst)[0])


def _risk(costs: jax.Array, loss: LossSpec) -> jax.Array:
  return risk_measure(costs, loss.risk, loss.cvar_fraction, loss.quantile)


def budget_violation(budgeted: jax.Array, loss: LossSpec) -> jax.Array:
  """(2,) g_k = mean_b X_kb / budget_k - 1 from ``budgeted`` (B, 2); 0 without a budget."""
  budgets = jnp.asarray(loss.budgets, budgeted.dtype)
  active = budgets > 0
  means = jnp.mean(budgeted, axis=0)
  return jnp.where(active, means / jnp.where(active, budgets, 1.0) - 1.0, 0.0)


def constraint_term(violation: jax.Array, multipliers: jax.Array, loss: LossSpec) -> jax.Array:
  """sum_k (relu(lambda_k + rho g_k)^2 - lambda_k^2) / (2 rho) over active budgets.

  With lambda = 0 it is the quadratic penalty rho / 2 sum_k relu(g_k)^2.
  """
  rho = loss.constraint_weight
  active = jnp.asarray(loss.budgets) > 0
  term = (jax.nn.relu(multipliers + rho * violation) ** 2 - multipliers**2) / (2 * rho)
  return jnp.sum(jnp.where(active, term, 0.0))


def updated_multipliers(multipliers: jax.Array, violation: jax.Array,
                        loss: LossSpec) -> jax.Array:
  """lambda <- relu(lambda + rho g) (augmented Lagrangian); unchanged for ``"penalty"``."""
  if loss.constraint != "augmented_lagrangian":
    return multipliers
  return jax.nn.relu(multipliers + loss.constraint_weight * violation)


def _budgeted(parts, loss: LossSpec) -> jax.Array:
  """(B, 2) per-rollout chattering (over ``loss.chattering_window``) and effort, the
  order of ``BUDGETED``."""
  terms = cost_terms(parts.metrics, loss)
  return jnp.stack([getattr(terms, name) for name in BUDGETED], axis=-1)


class RolloutCost(NamedTuple):
  """One rollout's share of the loss: ``cost = performance + penalty``."""

  cost: jax.Array
  performance: jax.Array
  penalty: jax.Array
  ratio: jax.Array
  metrics: Metrics


def rollout_cost(gains: controllers.Gains, plant, fault: Fault, model, reference,
                 normalizers: jax.Array, config: RolloutConfig,
                 loss: LossSpec, q0=None, world=None) -> tuple[jax.Array, RolloutCost]:
  """One rollout's cost: weighted normalised terms + divergence + stability penalty.

  A diverged rollout adds ``divergence_penalty`` x (1 + the share of the
  horizon lost), with no gradient. ``q0``: (n,) initial angles (None: zeros);
  ``world``: the loop's ``World`` (None: the ideal loop). Returns (cost, its parts).
  """
  metrics = rollout(plant_params(config.plant, plant), model, gains, fault, reference,
                    config, q0=q0, world=world).metrics
  return metrics_cost(gains, metrics, normalizers, config, loss)


def metrics_cost(gains: controllers.Gains, metrics: Metrics, normalizers: jax.Array,
                 config: RolloutConfig, loss: LossSpec) -> tuple[jax.Array, RolloutCost]:
  """``rollout_cost`` from one rollout's metrics (whichever engine ran it)."""
  if normalizers.shape != (len(Terms._fields),):
    raise ValueError(f"normalizers has shape {normalizers.shape}; expected "
                     f"({len(Terms._fields)},), one scale per term of {Terms._fields} "
                     "(normalizers_for, or ones for raw terms)")
  terms = cost_terms(metrics, loss)
  weights = [getattr(loss, name) for name in WEIGHTS]
  cost = sum(w * term / norm for w, term, norm in zip(weights, terms, normalizers) if w)
  lost = (config.horizon - jnp.minimum(metrics.divergence_time, config.horizon)) / config.horizon
  diverged = jnp.where(metrics.diverged, loss.divergence_penalty * (1.0 + lost), 0.0)
  performance = cost + jax.lax.stop_gradient(diverged)
  ratio = stability_ratio(gains, metrics, config.dt)
  penalty = stability_penalty(bounded_ratio(gains, ratio, config.dt), loss)
  total = performance + penalty
  return total, RolloutCost(total, performance, penalty, ratio, metrics)


def _multipliers(multipliers, dtype) -> jax.Array:
  return (jnp.zeros(len(BUDGETED), dtype) if multipliers is None
          else jnp.asarray(multipliers, dtype))


def _loss_from_parts(parts: RolloutCost, loss: LossSpec, multipliers, dropped=None
                     ) -> tuple[jax.Array, LossAux]:
  violation = budget_violation(_budgeted(parts, loss), loss)
  constraint = constraint_term(violation, multipliers, loss)
  value = _risk(parts.cost, loss) + constraint
  performance = _risk(parts.performance, loss)
  dropped = jnp.zeros(parts.cost.shape, bool) if dropped is None else dropped
  return value, LossAux(parts.cost, performance, cost_terms(parts.metrics, loss), parts.ratio,
                        parts.penalty, parts.metrics, dropped, violation, constraint)


def batch_loss(gains: controllers.Gains, scenarios: Scenarios, model,
               reference, normalizers: jax.Array, config: RolloutConfig,
               loss: LossSpec, engine: str = "xla", q0=None,
               multipliers=None) -> tuple[jax.Array, LossAux]:
  """The risk of the per-rollout costs for ``gains`` (see the module docstring).

  Args:
    gains: (n,) leaves, shared by the batch.
    scenarios: the batch.
    model: the controller's (nominal) model (a ``Robot`` or a ``SerialChain``).
    reference: desired trajectory.
    normalizers: (7,) the terms' scales (``normalizers_for``; ones for raw terms).
    config: static rollout options.
    loss: static loss options.
    engine: ``"xla"`` or ``"fused"`` (static; see ``rollout.simulate``).
    q0: (n,) initial angles shared by the batch; None: zeros (the paper's start).
    multipliers: (2,) the budgets' lambda; None: zeros (the penalty).

  Returns:
    () loss and diagnostics.
  """
  multipliers = _multipliers(multipliers, normalizers.dtype)
  _, parts = _by_engine(SHARED_GAIN_COSTS, engine)(gains, scenarios, model, reference, normalizers, config,
                                       loss, q0)
  return _loss_from_parts(parts, loss, multipliers)


def _tile(gains: controllers.Gains, batch: int) -> controllers.Gains:
  return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), gains)


def _fused_costs(tiled, scenarios, model, reference, normalizers, config, loss, q0=None):
  """(costs (B,), parts) of ``metrics_cost`` with per-rollout gains, on the fused engine."""
  metrics = simulate(scenarios.plant, model, tiled, scenarios.fault, reference, config,
                     q0=q0, engine="fused", batch_bucket=0).metrics  # B is fixed by the jit
  return jax.vmap(lambda g, m: metrics_cost(g, m, normalizers, config, loss))(tiled, metrics)


def _xla_costs(tiled, scenarios, model, reference, normalizers, config, loss, q0=None):
  """(costs (B,), parts) with per-rollout gains, on the XLA engine (``vmap`` of the rollout)."""
  def one(g, plant, fault, world):
    return rollout_cost(g, plant, fault, model, reference, normalizers, config, loss, q0,
                        world)
  return jax.vmap(one, in_axes=(0, 0, 0, 0))(
      tiled, scenarios.plant, scenarios.fault, scenarios.world)


def _xla_shared_gain_costs(gains, scenarios, model, reference, normalizers, config, loss,
                           q0=None):
  """(costs (B,), parts) with (n,) gains shared by the batch, on the XLA engine."""
  def one(plant, fault, world):
    return rollout_cost(gains, plant, fault, model, reference, normalizers, config, loss, q0,
                        world)
  return jax.vmap(one, in_axes=(0, 0, 0))(
      scenarios.plant, scenarios.fault, scenarios.world)


def _fused_shared_gain_costs(gains, scenarios, model, reference, normalizers, config, loss,
                             q0=None):
  """(costs (B,), parts) with shared gains on the fused engine (which takes them per rollout)."""
  tiled = _tile(gains, scenarios.fault.onset.shape[0])
  return _fused_costs(tiled, scenarios, model, reference, normalizers, config, loss, q0)


# Per engine of ``engines.table.ENGINES``: the batch's costs with gains per rollout, and
# with gains shared by the batch.
PER_ROLLOUT_COSTS = {"xla": _xla_costs, "fused": _fused_costs}
SHARED_GAIN_COSTS = {"xla": _xla_shared_gain_costs, "fused": _fused_shared_gain_costs}


def _by_engine(functions: dict, engine: str):
  """``functions[engine]`` for an engine that runs (``"auto"`` is resolved before here:
  ``tuning.resolve_engine``)."""
  validation.check_choice("engine", engine, tuple(functions))
  return functions[engine]


def _per_rollout_costs(tiled, scenarios, model, reference, normalizers, config, loss, engine,
                       q0=None):
  """(costs (B,), parts) with rollout b run with gains ``tiled[b]`` ((B, n) leaves)."""
  return _by_engine(PER_ROLLOUT_COSTS, engine)(tiled, scenarios, model, reference, normalizers, config,
                                   loss, q0)


def _all_finite_per_row(tree) -> jax.Array:
  leaves = [jnp.isfinite(x).reshape(x.shape[0], -1).all(axis=1) for x in jax.tree.leaves(tree)]
  return functools.reduce(jnp.logical_and, leaves)


def gradient_row_sizes(gains: controllers.Gains, rows: controllers.Gains) -> jax.Array:
  """(B,) |gains * row_b| over every gain: rollout b's gradient row ((B, n) leaves) in
  log-gain units, the measure of ``LossSpec.outlier_factor``."""
  squares = [jnp.sum(jnp.reshape((g * r) ** 2, (r.shape[0], -1)), axis=1)
             for g, r in zip(jax.tree.leaves(gains), jax.tree.leaves(rows))]
  return jnp.sqrt(functools.reduce(jnp.add, squares))


def _outlier_rows(gains: controllers.Gains, rows: controllers.Gains, dropped: jax.Array,
                  factor: float) -> jax.Array:
  """(B,) whether row b's ``gradient_row_sizes`` exceeds ``factor`` times the median
  of the rows that count: not already ``dropped``, finite and not zero (a row the
  risk gives no weight, e.g. outside CVaR's tail; ``LossSpec.outlier_factor``)."""
  norms = gradient_row_sizes(gains, rows)
  counted = ~dropped & jnp.isfinite(norms) & (norms > 0)
  median = jnp.nanmedian(jnp.where(counted, norms, jnp.nan))
  return norms > factor * median


def _batch_loss_and_grad(gains: controllers.Gains, scenarios: Scenarios, model,
                         reference, normalizers: jax.Array, config: RolloutConfig,
                         loss: LossSpec, engine: str = "xla", q0=None, multipliers=None):
  """``batch_loss`` and its gradient, assembled from per-rollout gradients.

  Every rollout is given its own copy of the gains, so one reverse pass (the
  XLA engine's through ``vmap``, or the fused engine's adjoint) with the
  cotangent (d loss / d cost_b, d loss / d X_b) gives rollout b's share of
  d loss / d gains as row b: the risk's weight times d cost_b / d gains plus
  the budgets' derivative through its chattering and effort X_b. A rollout
  past ``loss.trust_ratio``, or whose cost is finite but whose row is not, is
  "dropped" (``aux.dropped``), and so is one whose row is an outlier
  (``loss.outlier_factor``): its row is replaced by the risk's weight times
  the derivative of its stability penalty with the trajectory held fixed,
  which still pushes its gains back from the limit. With nothing dropped this
  is ``grad(batch_loss)``.
  """
  multipliers = _multipliers(multipliers, normalizers.dtype)
  budgeted_too = any(budget > 0 for budget in loss.budgets)  # else no reverse pass through X

  def outputs(tiled):
    costs, parts = _per_rollout_costs(tiled, scenarios, model, reference, normalizers, config,
                                      loss, engine, q0)
    return ((costs, _budgeted(parts, loss)) if budgeted_too else costs), parts

  if engine == "xla" and not budgeted_too:
    # The same rows as below, weighted after: vmap of value_and_grad compiles faster on a
    # CPU than the reverse pass through the tiled batch (40 s against 47 s for a tuning
    # run of asmc tune's tests).
    def one(g, plant, fault, world):
      return rollout_cost(g, plant, fault, model, reference, normalizers, config, loss, q0,
                          world)
    (costs, parts), grads = jax.vmap(
        jax.value_and_grad(one, has_aux=True),
        in_axes=(None, 0, 0, 0))(gains, scenarios.plant,
                                                            scenarios.fault, scenarios.world)
    weights = jax.grad(lambda c: _risk(c, loss))(costs)
    rows = jax.tree.map(lambda g: weights.reshape((-1,) + (1,) * (g.ndim - 1)) * g, grads)
  else:
    tiled = _tile(gains, scenarios.fault.onset.shape[0])
    out, pullback, parts = jax.vjp(outputs, tiled, has_aux=True)
    costs = out[0] if budgeted_too else out
    weights = jax.grad(lambda c: _risk(c, loss))(costs)
    if budgeted_too:
      budget_weights = jax.grad(
          lambda x: constraint_term(budget_violation(x, loss), multipliers, loss))(out[1])
      rows, = pullback((weights, budget_weights))
    else:
      rows, = pullback(weights)
  untrusted = jnp.max(parts.ratio, axis=-1) > loss.trust_ratio
  dropped = jnp.isfinite(costs) & (untrusted | ~_all_finite_per_row(rows))
  if loss.outlier_factor:
    dropped = dropped | (jnp.isfinite(costs) & _outlier_rows(gains, rows, dropped,
                                                             loss.outlier_factor))
  metrics = jax.lax.stop_gradient(parts.metrics)
  direct = jax.vmap(jax.grad(lambda g, m: stability_penalty(bounded_ratio(
      g, _direct_stability_ratio(g, m, config.dt), config.dt), loss)),
      in_axes=(None, 0))(gains, metrics)
  mask = lambda x: dropped.reshape((-1,) + (1,) * (x.ndim - 1))
  scale = lambda x: weights.reshape((-1,) + (1,) * (x.ndim - 1)).astype(x.dtype)
  grad = jax.tree.map(lambda r, d: jnp.sum(jnp.where(mask(r), scale(d) * d, r), axis=0),
                      rows, direct)
  return _loss_from_parts(parts, loss, multipliers, dropped), grad


evaluate = program_cache.cached_jit(batch_loss, static_argnames=("config", "loss", "engine"))
evaluate.__doc__ = """``batch_loss``, jit-compiled (forward only), its traced program kept
beside the compilation cache (``program_cache.cached_jit``).

Pass gains of the model's dtype, strongly typed (``paper_gains``, or
``jnp.asarray(x, dtype)``): weakly typed leaves compile a second program."""

loss_and_grad = program_cache.cached_jit(_batch_loss_and_grad,
                                         static_argnames=("config", "loss", "engine"))
loss_and_grad.__doc__ = ("((loss, aux), d loss / d gains) of ``batch_loss``, "
                         "jit-compiled (``program_cache.cached_jit``); gradients for "
                         "every ``Gains`` field. Rollouts "
                         "past ``loss.trust_ratio`` or with a non-finite gradient count "
                         "only through their stability penalty (``aux.dropped``; see "
                         "``_batch_loss_and_grad``).")


def _population_loss(population: controllers.Gains, scenarios: Scenarios, model, reference,
                     normalizers: jax.Array, config: RolloutConfig, loss: LossSpec,
                     engine: str = "xla", q0=None) -> tuple[jax.Array, LossAux]:
  """``batch_loss`` of each of P gain sets on the same B scenarios, as one batch of P B
  rollouts (one fused-engine call).

  Args:
    population: (P, n) leaves.
    scenarios, model, reference, normalizers, config, loss, engine, q0: as for
      ``batch_loss``; budgets enter as the penalty (lambda = 0).

  Returns:
    (P,) losses and their ``LossAux`` with a leading axis P.
  """
  size = population.alpha.shape[0]
  batch = scenarios.fault.onset.shape[0]
  tiled = jax.tree.map(lambda x: jnp.repeat(x, batch, axis=0), population)
  repeated = jax.tree.map(lambda x: jnp.tile(x, (size,) + (1,) * (x.ndim - 1)), scenarios)
  _, parts = _per_rollout_costs(tiled, repeated, model, reference, normalizers, config, loss,
                                engine, q0)
  parts = jax.tree.map(lambda x: x.reshape((size, batch) + x.shape[1:]), parts)
  zeros = _multipliers(None, normalizers.dtype)
  return jax.vmap(lambda p: _loss_from_parts(p, loss, zeros))(parts)


population_loss = program_cache.cached_jit(_population_loss,
                                           static_argnames=("config", "loss", "engine"))
population_loss.__doc__ = _population_loss.__doc__


def normalizers_for(aux: LossAux) -> jax.Array:
  """(7,) the terms' scales: batch means of the raw terms, floored away from zero, and
  1 for ``spec.UNSCALED`` (``band``, a share already; ``saturation``, in seconds)."""
  means = jnp.stack([jnp.mean(t) for t in aux.terms])
  means = jnp.maximum(means, jnp.finfo(means.dtype).tiny ** 0.5)
  for name in UNSCALED:
    means = means.at[Terms._fields.index(name)].set(1.0)
  return means

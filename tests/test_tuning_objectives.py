"""Objectives stated directly (the band share, a quantile of max |e|, budgets on
chattering and effort) and the CMA-ES baseline on the same loss.

Every rollout here shares one static configuration (0.1 s, batch 3, float64),
on the IRB 120's first two links, so each jitted function compiles once for
the module.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax.spec import robot as spec_robot
from asmc_jax import tuning
from test_tuning import _two_link_model_file, _two_links  # pylint: disable=wrong-import-order

CONFIG = aj.RolloutConfig(horizon=0.1, transient=0.05, switching="sat", record_every=0)
# The IRB 120's first two links (their programs compile three times faster than the six
# joints'), with budgets their paper gains break (batch-mean chattering about 19 N m,
# effort about 11 N^2 m^2 s over 0.1 s), so the constraint term is active; trust_ratio = 2
# keeps every trajectory derivative, so the assembled gradient is the exact one.
LOSS = tuning.LossSpec(ise_weight=1.0, max_error_weight=0.5, band_weight=1.0, band=0.002,
                       risk="quantile", quantile=0.6, chattering_budget=10.0,
                       effort_budget=5.0, constraint="augmented_lagrangian",
                       constraint_weight=3.0, trust_ratio=2.0)


def _gains(controller="asmc"):
  return tuning.paper_gains(controller, num_joints=2)


@pytest.fixture(scope="module")
def problem():
  model, reference = _two_links(aj.irb120()), _two_links(aj.paper_reference())
  scenarios = tuning.sample_scenarios(jax.random.key(1), model,
                                      tuning.ScenarioSpec(onset_high=0.02), 3)
  ones = jnp.ones(len(tuning.Terms._fields))
  _, aux = tuning.evaluate(_gains(), scenarios, model, reference, ones, CONFIG, LOSS)
  return model, reference, scenarios, tuning.normalizers_for(aux), aux


def test_band_term_is_a_smooth_share_outside_the_band(problem):
  *_, aux = problem
  max_error = np.asarray(aux.metrics.max_abs_error)
  outside = np.asarray(aux.terms.band)
  sigmoid = 0.5 * (1 + np.tanh((LOSS.band - max_error) / (2 * LOSS.band_temperature * LOSS.band)))
  np.testing.assert_allclose(outside, 1 - np.prod(sigmoid, axis=-1), rtol=1e-12)
  sharp = dataclasses.replace(LOSS, band_temperature=1e-6)
  indicator = np.asarray(tuning.in_band_indicator(jnp.asarray(max_error), sharp))
  np.testing.assert_array_equal(indicator, np.all(max_error < LOSS.band, axis=-1) * 1.0)
  np.testing.assert_allclose(np.asarray(aux.terms.max_error), max_error.max(axis=-1))


def test_band_term_is_not_normalised(problem):
  *_, norms, aux = problem
  assert float(norms[tuning.Terms._fields.index("band")]) == 1.0
  assert float(norms[0]) == pytest.approx(float(jnp.mean(aux.terms.ise)))


def test_quantile_risk_is_numpys_quantile():
  costs = jnp.asarray([3.0, 1.0, 7.0, 2.0, 5.0])
  for level in (0.2, 0.5, 0.95):
    assert float(tuning.risk_measure(costs, "quantile", 0.25, level)) == pytest.approx(
        np.quantile(np.asarray(costs), level), rel=1e-12)


def test_constraint_term_is_the_penalty_at_zero_multipliers_and_the_phr_term_otherwise():
  loss = LOSS
  g = jnp.asarray([0.5, -0.25])
  penalty = tuning.constraint_term(g, jnp.zeros(2), loss)
  assert float(penalty) == pytest.approx(loss.constraint_weight / 2 * 0.5**2)
  lam = jnp.asarray([1.0, 2.0])
  rho = loss.constraint_weight
  expected = ((1.0 + rho * 0.5) ** 2 - 1.0) / (2 * rho) + (max(0.0, 2.0 - 0.25 * rho) ** 2
                                                           - 4.0) / (2 * rho)
  assert float(tuning.constraint_term(g, lam, loss)) == pytest.approx(expected)
  np.testing.assert_allclose(tuning.updated_multipliers(lam, g, loss),
                             np.maximum(np.asarray(lam) + rho * np.asarray(g), 0.0))
  as_penalty = dataclasses.replace(loss, constraint="penalty")
  np.testing.assert_array_equal(tuning.updated_multipliers(lam, g, as_penalty), lam)
  only_effort = dataclasses.replace(loss, chattering_budget=0.0)
  assert float(tuning.constraint_term(g, jnp.zeros(2), only_effort)) == 0.0


def test_budget_violation_is_the_batch_mean_over_the_budget(problem):
  *_, aux = problem
  chattering = float(jnp.mean(aux.terms.chattering))
  effort = float(jnp.mean(aux.terms.effort))
  np.testing.assert_allclose(np.asarray(aux.violation),
                             [chattering / LOSS.chattering_budget - 1.0,
                              effort / LOSS.effort_budget - 1.0], rtol=1e-12)
  assert np.all(np.asarray(aux.violation) > 0), "the budgets should be active here"


def test_chattering_window_picks_the_metric_of_the_tracking_window(problem):
  *_, aux = problem
  steady = tuning.cost_terms(aux.metrics, dataclasses.replace(LOSS, chattering_window="transient"))
  np.testing.assert_array_equal(steady.chattering,
                                np.sum(aux.metrics.steady_tau_variation, axis=-1))
  np.testing.assert_array_equal(tuning.cost_terms(aux.metrics, LOSS).chattering,
                                aux.terms.chattering)
  # The start-up transient (t < 0.05 s here) holds part of the whole-horizon total.
  assert np.all(np.asarray(steady.chattering) < np.asarray(aux.terms.chattering))
  assert np.all(np.asarray(steady.chattering) > 0)


def test_chattering_budget_counts_over_the_chattering_window(problem):
  model, reference, scenarios, _, aux = problem
  steady_loss = dataclasses.replace(LOSS, chattering_window="transient")
  ones = jnp.ones(len(tuning.Terms._fields))
  _, steady = tuning.evaluate(_gains(), scenarios, model, reference, ones, CONFIG, steady_loss)
  steady_mean = float(jnp.mean(jnp.sum(steady.metrics.steady_tau_variation, axis=-1)))
  assert float(steady.violation[0]) == pytest.approx(
      steady_mean / LOSS.chattering_budget - 1.0, rel=1e-12)
  assert float(steady.violation[0]) < float(aux.violation[0])
  assert float(steady.violation[1]) == pytest.approx(float(aux.violation[1]), rel=1e-12)


def test_assembled_gradient_with_budgets_and_multipliers_is_the_loss_gradient(problem):
  """Rows from one reverse pass with the risk's and the budgets' cotangents sum to
  ``grad(batch_loss)`` when no rollout is dropped (the fused engine's assembly is
  checked against this one in tests/test_fused_grad.py)."""
  engine = "xla"
  model, reference, scenarios, norms, _ = problem
  gains = _gains()
  multipliers = jnp.asarray([0.7, 0.2])
  (value, aux), grad = tuning.loss_and_grad(gains, scenarios, model, reference, norms, CONFIG,
                                            LOSS, engine, None, multipliers)
  assert not bool(jnp.any(aux.dropped))
  full = jax.jit(jax.grad(lambda g: tuning.batch_loss(
      g, scenarios, model, reference, norms, CONFIG, LOSS, engine, None,
      multipliers)[0]))(gains)
  direct, _ = tuning.evaluate(gains, scenarios, model, reference, norms, CONFIG, LOSS,
                              engine, None, multipliers)
  assert float(value) == pytest.approx(float(direct), rel=1e-12)
  assert float(aux.constraint) > 0
  for field in ("alpha", "boundary", "delta"):
    np.testing.assert_allclose(np.asarray(getattr(grad, field)),
                               np.asarray(getattr(full, field)), rtol=1e-9, atol=1e-12)


def test_gradient_of_the_whole_objective_matches_central_differences(problem):
  """Band, max |e|, the quantile risk and both budgets with multipliers, against
  central differences along a random direction of each gain."""
  model, reference, scenarios, norms, _ = problem
  gains = _gains()
  multipliers = jnp.asarray([0.3, 0.1])
  _, grad = tuning.loss_and_grad(gains, scenarios, model, reference, norms, CONFIG,
                                 LOSS, "xla", None, multipliers)
  rng = np.random.default_rng(2)
  for field in ("alpha", "boundary", "delta"):
    direction = jnp.asarray(rng.uniform(0.5, 1.5, 2))
    base = getattr(gains, field)

    def at(eps, field=field, base=base, direction=direction):
      g = gains._replace(**{field: base * jnp.exp(eps * direction)})
      return float(tuning.evaluate(g, scenarios, model, reference, norms, CONFIG,
                                   LOSS, "xla", None, multipliers)[0])

    analytic = float(jnp.sum(getattr(grad, field) * base * direction))
    numeric = (at(1e-5) - at(-1e-5)) / 2e-5
    assert analytic != 0.0, field
    assert abs(analytic - numeric) <= 1e-4 * abs(analytic), (field, analytic, numeric)


def test_population_loss_is_each_candidates_batch_loss(problem):
  model, reference, scenarios, norms, _ = problem
  base = _gains()
  scales = jnp.asarray([1.0, 0.7, 1.3])[:, None]
  population = base._replace(alpha=base.alpha * scales, boundary=base.boundary / scales,
                             delta=jnp.broadcast_to(base.delta, (3, 2)),
                             psi0=jnp.broadcast_to(base.psi0, (3, 2)))
  losses, aux = tuning.population_loss(population, scenarios, model, reference, norms, CONFIG,
                                       LOSS)
  assert losses.shape == (3,) and aux.costs.shape == (3, 3)
  for p in range(3):
    gains = jax.tree.map(lambda x, p=p: x[p], population)
    value, _ = tuning.evaluate(gains, scenarios, model, reference, norms, CONFIG,
                               LOSS)
    assert float(losses[p]) == pytest.approx(float(value), rel=1e-12)


def _spec(**optimizer):
  return tuning.TuneSpec(
      robot=spec_robot.resolve("robot", _two_link_model_file()),
      reference=_two_links(aj.paper_reference(jnp.float64)), rollout=CONFIG,
      loss=LOSS, scenarios=tuning.ScenarioSpec(onset_high=0.02),
      optimizer=tuning.OptimizerSpec(**{"steps": 4, "patience": 0, **optimizer}),
      train_size=3, validation_size=3, seed=5, dtype="float64")


def test_augmented_lagrangian_raises_the_multipliers_of_violated_budgets():
  result = tuning.tune(_spec(learning_rate=0.05))
  lam = np.array([r.multipliers for r in result.history])
  g = np.array([r.violation for r in result.history])
  rho = LOSS.constraint_weight
  np.testing.assert_allclose(lam[0], np.maximum(rho * g[0], 0.0), rtol=1e-9)
  np.testing.assert_allclose(lam[1:], np.maximum(lam[:-1] + rho * g[1:], 0.0), rtol=1e-9)
  assert np.all(lam[-1] > 0)
  np.testing.assert_allclose(np.asarray(result.multipliers), lam[-1])
  assert [r.rollouts for r in result.history] == [3, 6, 9, 12]


def test_cma_es_lowers_the_validation_loss_and_counts_its_rollouts():
  result = tuning.tune(_spec(name="cmaes", population=4, sigma=0.3, steps=3))
  assert len(result.history) == 3
  assert result.best_val_loss < result.initial_val_loss
  assert result.best_step > 0
  assert [r.rollouts for r in result.history] == [15, 30, 45]  # (4 + mean) x 3 each
  assert all(r.grad_norm > 0 for r in result.history)  # the step size sigma
  assert not np.allclose(result.gains.alpha, result.initial_gains.alpha)


def test_time_limit_stops_either_optimizer():
  for name in ("adam", "cmaes"):
    result = tuning.tune(_spec(name=name, population=4, max_seconds=1e-9, steps=50))
    assert len(result.history) == 1
    assert result.stop_reason.startswith("time limit"), result.stop_reason


@pytest.mark.parametrize("section,key,value,message", [
    ("loss", "risk", "median", "loss.risk"),
    ("loss", "quantile", 1.0, "loss.quantile"),
    ("loss", "band", 0.0, "loss.band"),
    ("loss", "chattering_budget", -1.0, "loss.chattering_budget"),
    ("loss", "constraint", "barrier", "loss.constraint"),
    ("loss", "chattering_window", "start", "loss.chattering_window"),
    ("optimizer", "population", 1, "optimizer.population"),
    ("optimizer", "max_seconds", -5.0, "optimizer.max_seconds"),
    ("optimizer", "name", "lbfgs", "optimizer.name"),
])
def test_bad_objective_options_are_refused_by_name(section, key, value, message):
  with pytest.raises(ValueError, match=message):
    tuning.spec_from_dict({section: {key: value}})


def test_normalizers_of_the_wrong_length_are_refused(problem):
  model, reference, scenarios, _, _ = problem
  with pytest.raises(ValueError, match="normalizers has shape"):
    tuning.evaluate(_gains(), scenarios, model, reference, jnp.ones(4), CONFIG,
                    LOSS)

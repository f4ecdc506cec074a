"""Gain tuning: gradients against finite differences, the optimiser guard, the
dt-halved check, the gains file and the config reader.

Every rollout here shares one static configuration (0.2 s, batch 2, sat
switching), so the jitted loss and its gradient compile once for the module.
"""

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax import gains_io
from asmc_jax import tuning

REPO = pathlib.Path(__file__).resolve().parents[1]
FD_RTOL = 1e-4
FD_EPS = 1e-5  # relative (log-space) step: truncation ~eps^2, round-off ~1e-16 / eps
HALF_DT_RTOL = 0.03

CONFIG = aj.RolloutConfig(horizon=0.2, transient=0.1, switching="sat", record_every=0)
LOSS = tuning.LossSpec(ise_weight=1.0, soft_max_weight=0.5, effort_weight=0.2,
                       chattering_weight=0.2, risk="cvar", cvar_fraction=0.5)


def _spec(controller, **optimizer):
  tune = tuning.TUNABLE[controller][:3]
  return tuning.TuneSpec(
      controller=controller, rollout=CONFIG, loss=LOSS,
      params=tuning.ParamSpec(tune=tune),
      scenarios=tuning.ScenarioSpec(phi_low=0.5, phi_high=1.0, onset_high=0.05),
      optimizer=tuning.OptimizerSpec(**{"steps": 4, "learning_rate": 0.1, "patience": 0,
                                        **optimizer}),
      train_size=2, validation_size=2, seed=3, dtype="float64")


@pytest.fixture(scope="module")
def problem():
  model = aj.irb120()
  reference = aj.paper_reference()
  scenarios = tuning.sample_scenarios(jax.random.key(0), model,
                                      tuning.ScenarioSpec(onset_high=0.05), 2)
  ones = jnp.ones(4)
  _, aux = tuning.evaluate(tuning.paper_gains("asmc"), scenarios, model, reference, ones, CONFIG, LOSS)
  return model, reference, scenarios, tuning.normalizers_for(aux)


@pytest.fixture(scope="module")
def tuned():
  return tuning.tune(_spec("asmc"))


@pytest.mark.parametrize("controller,fields", [
    ("smc", ("alpha", "boundary", "psi0")),
    ("asmc", ("alpha", "boundary", "delta")),
])
def test_gradient_matches_central_differences(problem, controller, fields):
  model, reference, scenarios, norms = problem
  gains = tuning.paper_gains(controller)
  (value, _), grad = tuning.loss_and_grad(gains, scenarios, model, reference, norms,
                                          CONFIG, LOSS)
  assert np.isfinite(float(value))
  rng = np.random.default_rng(7)
  for field in fields:
    direction = jnp.asarray(rng.uniform(0.5, 1.5, 6))
    base = getattr(gains, field)

    def loss_at(eps):
      g = gains._replace(**{field: base * jnp.exp(eps * direction)})
      return float(tuning.evaluate(g, scenarios, model, reference, norms, CONFIG, LOSS)[0])

    analytic = float(jnp.sum(getattr(grad, field) * base * direction))
    numeric = (loss_at(FD_EPS) - loss_at(-FD_EPS)) / (2 * FD_EPS)
    assert analytic != 0.0, field
    assert abs(analytic - numeric) <= FD_RTOL * abs(analytic), (field, analytic, numeric)


def test_short_tuning_run_lowers_validation_loss(tuned):
  assert len(tuned.history) == 4
  assert all(r.accepted for r in tuned.history)
  assert tuned.best_val_loss < 0.98 * tuned.initial_val_loss
  assert tuned.best_step > 0
  changed = [f for f in ("alpha", "boundary", "delta")
             if not np.allclose(getattr(tuned.gains, f), getattr(tuned.initial_gains, f))]
  assert changed == ["alpha", "boundary", "delta"]
  np.testing.assert_array_equal(tuned.gains.psi0, tuned.initial_gains.psi0)


def test_tuned_gains_give_nearly_the_same_loss_with_dt_halved(problem, tuned):
  model, reference, _, _ = problem
  spec = _spec("asmc")
  check = tuning.half_dt_check(tuned.gains, tuned.val, model, reference, tuned.normalizers,
                               spec)
  assert check["relative_change"] < HALF_DT_RTOL, check


def test_gains_at_the_sampling_limit_are_flagged(problem):
  model, reference, scenarios, norms = problem
  # k / a dt = 1.9: the sampled boundary layer rings at the Nyquist frequency.
  gains = tuning.paper_gains("smc")
  gains = gains._replace(psi0=jnp.full(6, 380.0, gains.psi0.dtype))
  loss, aux = tuning.evaluate(gains, scenarios, model, reference, norms, CONFIG, LOSS)
  report = tuning.discrete_time_report(gains, aux, CONFIG.dt, LOSS.stability_margin)
  assert not report["within_margin"]
  assert report["max_ratio"] == pytest.approx(1.9)
  assert float(jnp.min(aux.stability_penalty)) > 0.0
  spec = _spec("smc")
  check = tuning.half_dt_check(gains, scenarios, model, reference, norms, spec)
  assert not check["ok"], check


def test_nonfinite_update_leaves_optimizer_state_untouched():
  optimizer = tuning.make_optimizer(tuning.OptimizerSpec(learning_rate=0.1))
  params = {"alpha": jnp.log(jnp.full(6, 15.0)), "boundary": jnp.log(jnp.full(1, 0.2))}
  state = optimizer.init(params)
  grads = jax.tree.map(jnp.ones_like, params)
  params, state, ok, _ = tuning.guarded_update(optimizer, params, state, jnp.array(1.0), grads)
  assert bool(ok)
  for bad_loss, bad_grads in [
      (jnp.array(jnp.nan), grads),
      (jnp.array(1.0), {**grads, "alpha": grads["alpha"].at[2].set(jnp.nan)}),
      (jnp.array(1.0), {**grads, "boundary": jnp.full(1, jnp.inf)}),
  ]:
    new_params, new_state, ok, _ = tuning.guarded_update(optimizer, params, state, bad_loss,
                                                         bad_grads)
    assert not bool(ok)
    jax.tree.map(np.testing.assert_array_equal, new_params, params)
    jax.tree.map(np.testing.assert_array_equal, new_state, state)
  new_params, new_state, ok, _ = tuning.guarded_update(optimizer, params, state,
                                                       jnp.array(1.0), grads)
  assert bool(ok)
  assert not np.allclose(new_params["alpha"], params["alpha"])
  adam = new_state[1][0]
  assert int(adam.count) == 2 and np.all(np.isfinite(adam.mu["alpha"]))


def test_nan_in_the_rollout_is_rejected_by_the_step(problem):
  model, reference, scenarios, norms = problem
  bad = scenarios._replace(plant=scenarios.plant._replace(
      mass=scenarios.plant.mass.at[1, 2].set(jnp.nan)))
  gains = tuning.paper_gains("asmc")
  spec = tuning.ParamSpec(tune=("alpha", "boundary", "delta"))
  params = tuning.init_params(gains, spec)
  optimizer = tuning.make_optimizer(tuning.OptimizerSpec())
  state = optimizer.init(params)
  step = tuning.make_step(optimizer, gains, spec)
  (loss, _), grad = tuning.loss_and_grad(gains, bad, model, reference, norms, CONFIG, LOSS)
  new_params, new_state, ok, _ = step(params, state, loss, grad)
  assert not bool(ok)
  jax.tree.map(np.testing.assert_array_equal, (new_params, new_state), (params, state))


def test_reparameterisation_round_trip_and_sharing():
  gains = aj.asmc_gains(alpha=jnp.arange(1.0, 7.0))
  for transform in tuning.TRANSFORMS:
    spec = tuning.ParamSpec(tune=("alpha", "boundary", "delta"), shared=("boundary",),
                            transform=transform)
    params = tuning.init_params(gains, spec)
    assert params["boundary"].shape == (1,) and params["alpha"].shape == (6,)
    back = tuning.gains_from_params(params, gains, spec)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-12), back, gains)
  with pytest.raises(ValueError, match="psi0"):
    tuning.init_params(aj.asmc_gains(), tuning.ParamSpec(tune=("psi0",)))


def test_cvar_is_the_mean_of_the_worst_fraction():
  costs = jnp.array([1.0, 5.0, 2.0, 4.0, 3.0, 0.0, 6.0, 7.0])
  assert float(tuning.risk_measure(costs, "cvar", 0.25)) == pytest.approx(6.5)
  assert float(tuning.risk_measure(costs, "cvar", 0.3)) == pytest.approx(6.0)
  assert float(tuning.risk_measure(costs, "mean", 0.25)) == pytest.approx(3.5)


# --- Gains file ---------------------------------------------------------------------


def test_gains_file_round_trip(tmp_path):
  gains = {"asmc": aj.asmc_gains(alpha=jnp.arange(10.0, 16.0), psi0=1.5),
           "smc": aj.smc_gains(k=jnp.linspace(20.0, 40.0, 6))}
  path = tmp_path / "gains.json"
  gains_io.save_gains(path, gains, {"note": "test", "steps": 3})
  loaded = gains_io.load_gains(path)
  assert set(loaded) == {"asmc", "smc"}
  for name in gains:
    jax.tree.map(np.testing.assert_array_equal, loaded[name], gains[name])
  assert gains_io.load_metadata(path) == {"note": "test", "steps": 3}
  gains_io.save_gains(path, {"smc": gains["smc"]})
  assert set(gains_io.load_gains(path)) == {"smc"}


def _write(tmp_path, document) -> pathlib.Path:
  path = tmp_path / "g.json"
  path.write_text(json.dumps(document))
  return path


def _entry(**overrides):
  entry = {"alpha": [15.0] * 6, "boundary": [0.2] * 6, "psi0": [0.0] * 6,
           "delta": [300.0] * 6}
  entry.update(overrides)
  return entry


@pytest.mark.parametrize("document,message", [
    ({"format": "asmc-jax-gains/2", "asmc": _entry()}, "format"),
    ({"asmc": _entry()}, "format"),
    ({"format": "asmc-jax-gains/1"}, "no gains"),
    ({"format": "asmc-jax-gains/1", "pid": _entry()}, "unknown keys"),
    ({"format": "asmc-jax-gains/1", "asmc": _entry(alpha=[15.0] * 5)}, "asmc.alpha"),
    ({"format": "asmc-jax-gains/1", "asmc": _entry(boundary=[0.2] * 5 + [0.0])},
     r"asmc.boundary\[5\]=0.0"),
    ({"format": "asmc-jax-gains/1", "asmc": _entry(alpha=[-1.0] * 6)}, "must be > 0"),
    ({"format": "asmc-jax-gains/1", "asmc": _entry(delta=[300.0] * 5 + [-1.0])},
     "must be >= 0"),
    ({"format": "asmc-jax-gains/1", "asmc": _entry(psi0=[-0.1] * 6)}, "asmc.psi0"),
    ({"format": "asmc-jax-gains/1", "smc": _entry()}, "SMC has delta = 0"),
    ({"format": "asmc-jax-gains/1", "asmc": {"alpha": [15.0] * 6}}, "missing keys"),
    ({"format": "asmc-jax-gains/1", "asmc": _entry(alpha=["a"] * 6)}, "not a finite number"),
])
def test_gains_file_validation(tmp_path, document, message):
  with pytest.raises(ValueError, match=message):
    gains_io.load_gains(_write(tmp_path, document))


def test_gains_file_errors(tmp_path):
  with pytest.raises(FileNotFoundError):
    gains_io.load_gains(tmp_path / "missing.json")
  (tmp_path / "bad.json").write_text("{not json")
  with pytest.raises(ValueError, match="not valid JSON"):
    gains_io.load_gains(tmp_path / "bad.json")
  with pytest.raises(ValueError, match="boundary"):
    gains_io.save_gains(tmp_path / "x.json", {"asmc": aj.asmc_gains(boundary=0.0)})
  with pytest.raises(ValueError, match="controller"):
    gains_io.save_gains(tmp_path / "x.json", {"pid": aj.asmc_gains()})


# --- Configs ------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["asmc_robust", "smc"])
@pytest.mark.parametrize("quick", [False, True])
def test_shipped_configs_load(name, quick):
  spec = tuning.load_spec(REPO / "tuning" / f"{name}.toml", quick=quick, steps=7)
  assert spec.optimizer.steps == 7
  assert spec.controller == name.split("_")[0]
  if quick:
    assert spec.train_size <= 4 and spec.rollout.horizon <= 1.0


@pytest.mark.parametrize("document,message", [
    ({"controller": "pid"}, "controller"),
    ({"colour": 1}, "unknown key"),
    ({"loss": {"weight": 1.0}}, "unknown key"),
    ({"controller": "smc", "params": {"tune": ["delta"]}}, "delta"),
    ({"params": {"tune": ["psi0"]}}, "psi0"),
    ({"params": {"tune": ["alpha"], "shared": ["delta"]}}, "not tuned"),
    ({"rollout": {"horizon": 0.5, "transient": 1.0}, "loss": {"soft_max_weight": 1.0}},
     "transient"),
    ({"loss": {"risk": "worst"}}, "risk"),
    ({"loss": {"cvar_fraction": 0.0}}, "cvar_fraction"),
    ({"scenarios": {"phi_low": 0.9, "phi_high": 0.5}}, "phi_low"),
    ({"scenarios": {"phi": "list", "phi_list": [[1.0] * 5]}}, "phi_list"),
    ({"init": {"alpha": [1.0, 2.0]}}, "init.alpha"),
    ({"optimizer": {"name": "lbfgs"}}, "optimizer.name"),
])
def test_bad_configs_raise(document, message):
  with pytest.raises(ValueError, match=message):
    tuning.spec_from_dict(document)


def test_cli_reports_a_missing_config(tmp_path, capsys):
  from asmc_jax.cli.main import main  # pylint: disable=import-outside-toplevel
  assert main(["tune", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")]) == 2
  assert "no such config" in capsys.readouterr().err

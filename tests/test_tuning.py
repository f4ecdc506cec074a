"""Gain tuning: gradients against finite differences, the optimiser guard, the
dt-halved check, the gains file and the config reader.

Every rollout here shares one static configuration (0.2 s, batch 2, sat
switching) on the IRB 120's first two links (as a DH robot for the checks of
the gradient's assembly, as a model file for the tuning runs), so the jitted
loss and its gradient compile once per form.
"""

import dataclasses
import hashlib
import json
import os
import pathlib
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import asmc_jax as aj
from asmc_jax.io import gains as gains_io
from asmc_jax.io import mjcf
from asmc_jax.spec import robot as spec_robot
from asmc_jax import tuning
from asmc_jax.tuning import loss as tuning_loss

REPO = pathlib.Path(__file__).resolve().parents[1]
FD_RTOL = 1e-4
FD_EPS = 1e-5  # relative (log-space) step: truncation ~eps^2, round-off ~1e-16 / eps
HALF_DT_RTOL = 0.03

CONFIG = aj.RolloutConfig(horizon=0.2, transient=0.1, switching="sat", record_every=0)
# The paper's ASMC reaches dt psi_hat / a = 1.3 within these 0.2 s: trust_ratio = 2 keeps
# every rollout's trajectory derivative, so the gradient is the exact one.
LOSS = tuning.LossSpec(ise_weight=1.0, soft_max_weight=0.5, effort_weight=0.2,
                       chattering_weight=0.2, risk="cvar", cvar_fraction=0.5, trust_ratio=2.0)


def _two_links(tree):
  return jax.tree.map(lambda x: x if x.ndim == 0 else x[:2], tree)


def _two_link_model_file() -> str:
  """The IRB 120's first two links as an MJCF file (``to_mjcf``), for the tuning runs:
  their programs compile about three times faster than the six-joint arm's, and what
  these tests check of the loop holds for any arm (the 6- and 7-joint runs are the
  autotune notebook's and tests/test_robot_pipeline.py's)."""
  text = mjcf.to_mjcf(_two_links(aj.irb120(jnp.float64)), name="irb120_two_links")
  digest = hashlib.sha256(text.encode()).hexdigest()[:12]
  path = os.path.join(tempfile.gettempdir(), f"asmc_test_irb120_two_links_{digest}.xml")
  if not os.path.exists(path):
    with open(path + f".{os.getpid()}", "w", encoding="utf-8") as f:
      f.write(text)
    os.replace(path + f".{os.getpid()}", path)
  return path


def _spec(controller, **optimizer):
  tune = tuning.TUNABLE[controller][:3]
  return tuning.TuneSpec(
      controller=controller, robot=spec_robot.resolve("robot", _two_link_model_file()),
      reference=_two_links(aj.paper_reference(jnp.float64)), rollout=CONFIG, loss=LOSS,
      params=tuning.ParamSpec(tune=tune),
      scenarios=tuning.ScenarioSpec(phi_low=0.5, phi_high=1.0, onset_high=0.05),
      optimizer=tuning.OptimizerSpec(**{"steps": 4, "learning_rate": 0.1, "patience": 0,
                                        **optimizer}),
      train_size=2, validation_size=2, seed=3, dtype="float64")


@pytest.fixture(scope="module")
def two_link():
  """A batch on the IRB 120's first two links: the gradient-assembly checks hold for
  any arm, and its programs compile three times faster than the six-joint ones."""
  model, reference = _two_links(aj.irb120()), _two_links(aj.paper_reference())
  scenarios = tuning.sample_scenarios(jax.random.key(0), model,
                                      tuning.ScenarioSpec(onset_high=0.05), 2)
  ones = jnp.ones(len(tuning.Terms._fields))
  _, aux = tuning.evaluate(tuning.paper_gains("asmc", num_joints=2), scenarios, model,
                           reference, ones, CONFIG, LOSS)
  return model, reference, scenarios, tuning.normalizers_for(aux)


@pytest.fixture(scope="module")
def tuned():
  return tuning.tune(_spec("asmc"))


@pytest.mark.parametrize("controller,fields", [
    ("smc", ("alpha", "boundary", "psi0")),
    ("asmc", ("alpha", "boundary", "delta")),
])
def test_gradient_matches_central_differences(two_link, controller, fields):
  model, reference, scenarios, norms = two_link
  gains = tuning.paper_gains(controller, num_joints=2)
  (value, _), grad = tuning.loss_and_grad(gains, scenarios, model, reference, norms,
                                          CONFIG, LOSS)
  assert np.isfinite(float(value))
  rng = np.random.default_rng(7)
  for field in fields:
    direction = jnp.asarray(rng.uniform(0.5, 1.5, 2))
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


def test_a_warm_start_given_the_first_runs_normalizers_minimises_the_same_loss(tuned):
  """Scales default to the terms at the start, so a warm start from ``tuned.gains``
  would weigh the terms differently; with the first run's scales its start is scored
  exactly as the first run scored its best."""
  spec = _spec("asmc")
  warm = dataclasses.replace(spec, init=tuned.gains, loss=dataclasses.replace(
      spec.loss, normalizers=tuple(np.asarray(tuned.normalizers).tolist())))
  run = tuning.prepare_run(warm)
  np.testing.assert_array_equal(run.normalizers, tuned.normalizers)
  np.testing.assert_allclose(run.validate(run.init), tuned.best_val_loss, rtol=1e-12)
  rescaled = tuning.prepare_run(dataclasses.replace(spec, init=tuned.gains)).normalizers
  assert not np.allclose(rescaled, tuned.normalizers)


def test_tuned_gains_give_nearly_the_same_loss_with_dt_halved(tuned):
  spec = _spec("asmc")
  model, reference = tuning.setup(spec)[:2]
  check = tuning.half_dt_check(tuned.gains, tuned.val, model, reference, tuned.normalizers,
                               spec)
  assert check["relative_change"] < HALF_DT_RTOL, check


def test_a_bound_set_at_the_margin_is_within_it(two_link):
  """dt psi_max / a = margin, up to float32 rounding above it, is not a violation."""
  model, reference, scenarios, norms = two_link
  margin = 1.8
  # One float32 step above 900: dt psi_max / a rounds above the margin.
  psi_max = np.nextafter(np.float32(900.0), np.float32(np.inf))
  gains = tuning.paper_gains("asmc", num_joints=2)
  gains = gains._replace(boundary=jnp.full(2, 0.5, jnp.float32),
                         psi_max=jnp.full(2, psi_max, jnp.float32))
  _, aux = tuning.evaluate(gains, scenarios, model, reference, norms, CONFIG, LOSS)
  report = tuning.discrete_time_report(gains, aux, CONFIG.dt, margin)
  assert margin < report["max_ratio"] < margin * (1 + 1e-6)
  assert report["within_margin"]
  assert not tuning.discrete_time_report(gains, aux, CONFIG.dt, 0.999 * margin)["within_margin"]


def test_gains_at_the_sampling_limit_are_flagged(two_link):
  model, reference, scenarios, norms = two_link
  # k / a dt = 1.9: the sampled boundary layer rings at the Nyquist frequency.
  gains = tuning.paper_gains("smc", num_joints=2)
  gains = gains._replace(psi0=jnp.full(2, 380.0, gains.psi0.dtype))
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


def test_clipping_survives_a_gradient_whose_squared_norm_overflows():
  from asmc_jax.tuning import params as tuning_params  # pylint: disable=import-outside-toplevel
  clip, reference = tuning_params.clip_by_global_norm(1.0), optax.clip_by_global_norm(1.0)
  huge = {"alpha": jnp.array([3e19, 4e19], jnp.float32), "delta": jnp.array([1.0], jnp.float32)}
  assert not np.isfinite(float(optax.tree_utils.tree_norm(huge)))
  assert float(tuning_params.global_norm(huge)) == pytest.approx(5e19, rel=1e-6)
  clipped, _ = clip.update(huge, clip.init(huge))
  np.testing.assert_allclose(clipped["alpha"], [0.6, 0.8], rtol=1e-6)  # optax gives zeros
  for scale in (1e-3, 1.0, 1e3):  # elsewhere exactly optax's
    grads = {"alpha": scale * jnp.array([0.3, -2.0], jnp.float32),
             "delta": scale * jnp.array([0.7], jnp.float32)}
    jax.tree.map(np.testing.assert_array_equal, clip.update(grads, None)[0],
                 reference.update(grads, reference.init(grads))[0])


def test_nan_in_a_rollout_is_dropped_and_a_nan_loss_is_rejected(two_link):
  model, reference, scenarios, norms = two_link
  gains = tuning.paper_gains("asmc", num_joints=2)
  spec = tuning.ParamSpec(tune=("alpha", "boundary", "delta"))
  params = tuning.init_params(gains, spec)
  optimizer = tuning.make_optimizer(tuning.OptimizerSpec())
  state = optimizer.init(params)
  step = tuning.make_step(optimizer, gains, spec)
  # A NaN plant: that rollout diverges at once, costs the divergence penalty and
  # is left out of the gradient; the step goes ahead on the other rollout.
  bad = scenarios._replace(plant=scenarios.plant._replace(
      mass=scenarios.plant.mass.at[1, 1].set(jnp.nan)))
  (loss, aux), grad = tuning.loss_and_grad(gains, bad, model, reference, norms, CONFIG, LOSS)
  np.testing.assert_array_equal(aux.metrics.diverged, [False, True])
  np.testing.assert_array_equal(aux.dropped, [False, True])
  assert float(aux.costs[1]) >= LOSS.divergence_penalty
  new_params, _, ok, _ = step(params, state, loss, grad)
  assert bool(ok)
  assert all(np.isfinite(v).all() for v in jax.tree.leaves(new_params))
  # A NaN loss (here a NaN normaliser) is rejected and leaves the state as it was.
  (loss, _), grad = tuning.loss_and_grad(gains, scenarios, model, reference,
                                         norms.at[0].set(jnp.nan), CONFIG, LOSS)
  assert not np.isfinite(float(loss))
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
  assert gains_io.load_gains(path)["smc"].psi_max is None  # the paper's unbounded law
  bounded = aj.asmc_gains(psi_max=jnp.linspace(300.0, 400.0, 6))
  gains_io.save_gains(path, {"asmc": bounded})
  jax.tree.map(np.testing.assert_array_equal, gains_io.load_gains(path)["asmc"], bounded)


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
    ({"format": "asmc-jax-gains/1", "asmc": _entry(psi0=[5.0] * 6, psi_max=[4.0] * 6)},
     r"asmc.psi_max\[0\]=4.0 is not allowed; it must be >= asmc.psi0\[0\]=5.0"),
    ({"format": "asmc-jax-gains/1", "asmc": _entry(psi_max=[300.0] * 5)}, "asmc.psi_max"),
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


@pytest.mark.parametrize("name", ["asmc_robust", "asmc_band", "asmc_bounded", "smc"])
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
    ({"params": {"tune": ["alpha", "psi_max"]}}, "cannot tune psi_max: it has no initial"),
    ({"init": {"psi0": 1.0, "psi_max": 300.0}, "params": {"tune": ["psi0", "psi_max"]}},
     "tune psi0 or psi_max, not both"),
    ({"init": {"psi0": 10.0, "psi_max": 5.0}}, "gains.psi_max"),
    ({"loss": {"normalizers": [1.0] * 5}}, r"loss.normalizers=\[1.0, 1.0, 1.0, 1.0, 1.0\]"),
    ({"loss": {"normalizers": [1.0] * 6 + [0.0]}}, "7 finite numbers > 0"),
    ({"loss": {"normalizers": [1.0] * 5 + ["x"]}}, "loss.normalizers"),
])
def test_bad_configs_raise(document, message):
  with pytest.raises(ValueError, match=message):
    tuning.spec_from_dict(document)


def test_cli_reports_a_missing_config(tmp_path, capsys):
  from asmc_jax.cli.main import main  # pylint: disable=import-outside-toplevel
  assert main(["tune", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")]) == 2
  assert "no such config" in capsys.readouterr().err


def test_gradient_equals_grad_of_the_batch_loss(two_link):
  model, reference, scenarios, norms = two_link
  gains = tuning.paper_gains("asmc", num_joints=2)
  (value, aux), grad = tuning.loss_and_grad(gains, scenarios, model, reference, norms,
                                          CONFIG, LOSS)
  (ref_value, _), ref_grad = jax.jit(
      jax.value_and_grad(tuning.batch_loss, has_aux=True), static_argnums=(5, 6))(
          gains, scenarios, model, reference, norms, CONFIG, LOSS)
  assert not bool(jnp.any(aux.dropped))
  np.testing.assert_allclose(float(value), float(ref_value), rtol=1e-12)
  for field in ("alpha", "boundary", "delta", "psi0"):
    np.testing.assert_allclose(getattr(grad, field), getattr(ref_grad, field), rtol=1e-9,
                               atol=1e-12 * float(jnp.max(jnp.abs(getattr(ref_grad, field)))))


@jax.custom_jvp
def _zero_with_inf_derivative(x, flag):
  """0 x x in value; derivative inf where ``flag`` (a stand-in for an exploding one)."""
  return 0.0 * x


@_zero_with_inf_derivative.defjvp
def _zero_with_inf_derivative_jvp(primals, tangents):
  x, flag = primals
  return 0.0 * x, tangents[0] * jnp.where(flag, jnp.inf, 0.0)


@jax.jit
def _rollout_cost_grad(gains, plant, fault, model, reference, norms):
  return jax.grad(lambda g: tuning.rollout_cost(g, plant, fault, model, reference, norms,
                                                CONFIG, LOSS)[0])(gains)


def test_rollouts_past_the_trust_ratio_keep_only_the_direct_penalty_gradient(two_link):
  model, reference, scenarios, norms = two_link
  gains = tuning.paper_gains("asmc", num_joints=2)
  strict = dataclasses.replace(LOSS, trust_ratio=0.6)  # drops the rollout at 0.63, keeps 0.55
  (value, aux), grad = tuning.loss_and_grad(gains, scenarios, model, reference, norms,
                                          CONFIG, strict)
  ratio = np.asarray(aux.stability_ratio).max(-1)
  np.testing.assert_array_equal(aux.dropped, ratio > strict.trust_ratio)
  assert aux.dropped.any() and not aux.dropped.all()
  (ref_value, _), _ = tuning.loss_and_grad(gains, scenarios, model, reference, norms, CONFIG,
                                           LOSS)
  assert float(value) == float(ref_value)
  _assert_assembled_from_rows(grad, gains, two_link, aux, strict)


def _assert_assembled_from_rows(grad, gains, two_link, aux, loss):
  """``grad`` is the risk-weighted sum of the rollouts' own gradients, a dropped
  rollout's replaced by that of its stability penalty at a fixed trajectory."""
  model, reference, scenarios, norms = two_link
  weights = jax.grad(lambda c: tuning.risk_measure(c, loss.risk, loss.cvar_fraction))(aux.costs)
  expected = 0.0
  for b in range(2):
    one = jax.tree.map(lambda x: x[b], scenarios)
    if aux.dropped[b]:
      metrics = jax.tree.map(lambda x: x[b], aux.metrics)
      g = jax.grad(lambda g_: tuning.stability_penalty(
          tuning_loss._direct_stability_ratio(g_, metrics, CONFIG.dt), loss))(gains)
    else:
      g = _rollout_cost_grad(gains, one.plant, one.fault, model, reference, norms)
    expected = jax.tree.map(lambda e, x: e + weights[b] * x, expected, g) if b else \
        jax.tree.map(lambda x: weights[b] * x, g)
  for field in ("alpha", "boundary", "delta"):
    np.testing.assert_allclose(getattr(grad, field), getattr(expected, field), rtol=1e-10)


def test_an_outlying_gradient_row_keeps_only_the_direct_penalty_gradient(two_link):
  """``loss.outlier_factor``: the row far above the batch's median (here, of two rows,
  the larger one) is replaced as a row past the trust ratio is."""
  model, reference, scenarios, norms = two_link
  gains = tuning.paper_gains("asmc", num_joints=2)
  outlying = dataclasses.replace(LOSS, risk="mean", outlier_factor=1.01)
  (_, aux), grad = tuning.loss_and_grad(gains, scenarios, model, reference, norms, CONFIG,
                                        outlying)
  sizes = []
  for b in range(2):
    one = jax.tree.map(lambda x: x[b], scenarios)
    row = _rollout_cost_grad(gains, one.plant, one.fault, model, reference, norms)
    sizes.append(np.sqrt(sum(np.sum((np.asarray(g) * np.asarray(r)) ** 2)
                             for g, r in zip(jax.tree.leaves(gains), jax.tree.leaves(row)))))
  assert max(sizes) > 1.01 * np.mean(sizes)  # an outlier to find
  np.testing.assert_array_equal(aux.dropped, np.asarray(sizes) == max(sizes))
  _assert_assembled_from_rows(grad, gains, two_link, aux, outlying)


def test_outlier_rows_measure_in_log_gain_units_against_the_counted_rows():
  gains = aj.Gains(alpha=jnp.array([1.0, 100.0]), boundary=jnp.array([1.0, 1.0]),
                               delta=None, psi0=None)
  rows = gains._replace(alpha=jnp.array([[1.0, 0.0], [1.0, 0.0], [0.0, 0.05], [1e6, 0.0],
                                         [0.0, 0.0], [50.0, 0.0]]),
                        boundary=jnp.zeros((6, 2)))
  # |gains * row|: 1, 1, 5 (0.05 on the gain of 100), 1e6 (dropped already), 0 (no weight), 50
  dropped = jnp.array([False, False, False, True, False, False])
  flagged = tuning_loss._outlier_rows(gains, rows, dropped, 4.0)  # median of 1, 1, 5, 50: 3
  np.testing.assert_array_equal(flagged, [False, False, False, True, False, True])


def test_direct_stability_ratio_at_the_bound_moves_with_psi_max_only():
  dt = 1e-3
  gains = aj.asmc_gains(num_joints=2, psi_max=jnp.array([100.0, 300.0]))
  metrics = aj.Metrics(*([jnp.zeros(2)] * len(aj.Metrics._fields)))._replace(
      final_psi_hat=jnp.array([100.0, 250.0]))  # joint 1 at its bound, joint 2 below
  ratio = lambda g: tuning_loss._direct_stability_ratio(g, metrics, dt)
  np.testing.assert_allclose(ratio(gains), tuning_loss.stability_ratio(gains, metrics, dt))
  d = jax.jacobian(ratio)(gains)
  np.testing.assert_allclose(np.diag(d.psi_max), [dt / 0.2, 0.0])
  np.testing.assert_allclose(np.diag(d.delta), [0.0, dt * 250.0 / 300.0 / 0.2])
  # The penalty holds the bound's ratio dt psi_max / a (joint 2: 1.5, not 1.25);
  # unbounded joints (+inf) keep the rollout's own.
  held = tuning.bounded_ratio(gains, ratio(gains), dt)
  np.testing.assert_allclose(held, [0.5, 1.5])
  free = gains._replace(psi_max=jnp.array([100.0, jnp.inf]))
  np.testing.assert_allclose(tuning.bounded_ratio(free, ratio(free), dt), [0.5, 1.25])
  d_free = jax.grad(lambda g: jnp.sum(tuning.bounded_ratio(g, ratio(g), dt)))(free)
  assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(d_free))


@jax.jit
def _poisoned_loss_and_grad(gains, scenarios, model, reference, norms, marker):
  """``loss_and_grad`` with an infinite derivative in the rollout whose plant's first
  link mass is ``marker`` (traced, so both cases below run one compiled program)."""
  original = tuning_loss.rollout_cost

  def poisoned_cost(g, plant, fault, *args):
    cost, metrics = original(g, plant, fault, *args)
    return cost + _zero_with_inf_derivative(g.alpha[0], plant.mass[0] == marker), metrics

  tuning_loss.rollout_cost = poisoned_cost  # read when _batch_loss_and_grad is traced
  try:
    return tuning_loss._batch_loss_and_grad(gains, scenarios, model, reference, norms,
                                            CONFIG, LOSS)
  finally:
    tuning_loss.rollout_cost = original


@pytest.mark.parametrize("poisoned", ["worst", "other"])
def test_a_rollout_with_a_nonfinite_gradient_is_left_out(two_link, poisoned):
  model, reference, scenarios, norms = two_link
  gains = tuning.paper_gains("asmc", num_joints=2)
  (value, aux), clean = tuning.loss_and_grad(gains, scenarios, model, reference, norms,
                                             CONFIG, LOSS)
  worst = int(jnp.argmax(aux.costs))  # CVaR of the worst half of 2 = that rollout alone
  target = worst if poisoned == "worst" else 1 - worst
  (value_p, aux_p), grad = _poisoned_loss_and_grad(gains, scenarios, model, reference, norms,
                                                   scenarios.plant.mass[target, 0])
  assert float(value_p) == float(value)
  np.testing.assert_array_equal(aux_p.dropped, np.arange(2) == target)
  for field in ("alpha", "boundary", "delta"):
    g = np.asarray(getattr(grad, field))
    assert np.isfinite(g).all(), field
    if poisoned == "other":  # the dropped rollout had no weight: nothing changes
      np.testing.assert_array_equal(g, getattr(clean, field))
    else:  # only the direct derivative of the worst rollout's stability penalty is left
      ratio = lambda gains_: tuning_loss._direct_stability_ratio(
          gains_, jax.tree.map(lambda x: x[target], aux.metrics), CONFIG.dt)
      direct = jax.grad(lambda gains_: tuning.stability_penalty(ratio(gains_), LOSS))(gains)
      np.testing.assert_allclose(g, getattr(direct, field), rtol=1e-12, atol=0)
      assert field == "alpha" or np.any(g != 0.0), field


SHARDED_RUN = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, {tests!r})
import test_tuning
from asmc_jax import tuning
result = tuning.tune(test_tuning._spec("asmc"))
print(json.dumps(dict(
    devices=len(result.train.fault.phi.sharding.device_set),
    losses=[r.loss for r in result.history], val=[r.val_loss for r in result.history],
    alpha=result.gains.alpha.tolist(), delta=result.gains.delta.tolist())))
"""


def test_tuning_with_scenarios_split_over_two_devices_equals_one(tuned):
  """The CLI splits a CPU into devices; tune() then shards the scenarios over them."""
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
  proc = subprocess.run([sys.executable, "-c", SHARDED_RUN.format(tests=str(REPO / "tests"))],
                        capture_output=True, text=True, env=env, timeout=600, check=False)
  assert proc.returncode == 0, proc.stderr[-3000:]
  got = json.loads(proc.stdout.strip().splitlines()[-1])
  assert got["devices"] == 2
  np.testing.assert_allclose(got["losses"], [r.loss for r in tuned.history], rtol=1e-9)
  np.testing.assert_allclose(got["val"], [r.val_loss for r in tuned.history], rtol=1e-9)
  np.testing.assert_allclose(got["alpha"], tuned.gains.alpha, rtol=1e-9)
  np.testing.assert_allclose(got["delta"], tuned.gains.delta, rtol=1e-9)


def test_early_stopping_after_patience_evaluations_without_improvement():
  spec = _spec("asmc", learning_rate=1e-12, patience=2, steps=10)
  result = tuning.tune(spec)
  assert result.stop_reason == "no validation improvement in 2 evaluations"
  evaluated = [r for r in result.history if r.val_loss is not None]
  assert len(evaluated) == 2 and len(result.history) < 10
  assert result.best_step == 0

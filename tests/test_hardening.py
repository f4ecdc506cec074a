"""Bad input refused at every boundary (API, specs, CLI), and metrics that stay finite.

None of the refusals compiles a rollout; the few rollouts here are 20 samples.
"""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax import sweep, tuning, validation
from asmc_jax.studies import paper_case as case_study
from asmc_jax.engines.fused import engine as fused
from asmc_jax.cli.main import main
from asmc_jax.model import robot as robot_lib

from test_sweep import TINY, TINY_TOML  # pylint: disable=wrong-import-order

SHORT = aj.RolloutConfig(horizon=0.02, transient=0.01, record_every=0)


def _args(**changes):
  model = aj.irb120()
  args = dict(plant=aj.scale_parameters(model, 1.1), model=model, gains=aj.asmc_gains(),
              fault=aj.pdt(aj.PAPER_CASES["case1"]), reference=aj.paper_reference())
  args.update(changes)
  return args


def _inertia(value):
  return aj.irb120().inertia.at[2].set(jnp.asarray(value))


ROBOT_CASES = {
    "not_symmetric": (dict(inertia=_inertia([[1.0, 0.5, 0], [0, 1.0, 0], [0, 0, 1.0]])),
                      ("plant.inertia[", "2]=", "not symmetric")),
    "not_positive_definite": (dict(inertia=_inertia(np.diag([1.0, 1.0, -0.1]))),
                              ("plant.inertia[", "2]=", "positive definite")),
    "triangle": (dict(inertia=_inertia(np.diag([0.1, 0.1, 1.0]))),
                 ("plant.inertia[", "2]=", "triangle inequality")),
    "integer_masses": (dict(mass=jnp.asarray([4, 5, 4, 2, 1, 1])),
                       ("plant.mass", "int", "floating")),
    "zero_mass": (dict(mass=aj.irb120().mass.at[5].set(0.0)), ("plant.mass[", "5]=0.0")),
}


@pytest.mark.parametrize("name", sorted(ROBOT_CASES))
@pytest.mark.parametrize("engine", ["simulate", "fused"])
def test_physically_invalid_robots_are_refused(name, engine):
  fields, fragments = ROBOT_CASES[name]
  args = _args()
  args["plant"] = args["plant"]._replace(**fields)
  with pytest.raises(ValueError) as info:
    if engine == "simulate":
      aj.simulate(config=SHORT, **args)
    else:
      tile = lambda t: jax.tree.map(lambda x: jnp.broadcast_to(x, (2,) + jnp.shape(x)), t)
      fused.simulate_fused(config=SHORT, **{k: tile(v) for k, v in args.items()})
  for fragment in fragments:
    assert fragment in str(info.value), (fragment, str(info.value))


def test_the_model_is_checked_as_the_plant_is():
  args = _args()
  args["model"] = args["model"]._replace(inertia=_inertia(np.diag([0.1, 0.1, 1.0])))
  with pytest.raises(ValueError, match=r"model\.inertia\[2\].*triangle"):
    aj.simulate(config=SHORT, **args)


def test_perturbed_plants_stay_physical():
  plants = aj.random_parameter_errors(jax.random.key(0), aj.irb120(), 0.5, 64)
  validation.check_robot("plant", plants)
  validation.check_robot("plant", robot_lib.astype(aj.irb120(), jnp.float32))


@pytest.mark.parametrize("reference, fragment", [
    (None, "reference=None"),
    (aj.Sinusoid(*(jnp.ones(5),) * 4), "5"),
    (aj.paper_reference()._replace(amplitude=jnp.full(6, jnp.nan)), "reference.amplitude"),
])
def test_bad_references_are_refused(reference, fragment):
  with pytest.raises(ValueError, match=fragment.replace("[", r"\[")):
    aj.simulate(config=SHORT, **_args(reference=reference))


def test_mixed_precision_is_refused_naming_the_inputs():
  args = _args(plant=robot_lib.astype(aj.scale_parameters(aj.irb120(), 1.1), jnp.float32))
  with pytest.raises(ValueError, match=r"mixed precision.*float64.*plant\.mass \(float32\)"):
    aj.simulate(config=SHORT, **args)
  tile = lambda t: jax.tree.map(lambda x: jnp.broadcast_to(x, (2,) + jnp.shape(x)), t)
  with pytest.raises(ValueError, match=r"mixed precision.*plant\."):
    fused.simulate_fused(config=SHORT, **{k: tile(v) for k, v in args.items()})


def test_fused_engine_names_a_phi_with_two_batch_axes():
  tile = lambda t: jax.tree.map(lambda x: jnp.broadcast_to(x, (2,) + jnp.shape(x)), t)
  args = {k: tile(v) for k, v in _args().items()}
  args["fault"] = aj.Fault(jnp.full((2, 3, 6), 0.9), jnp.zeros(2))
  with pytest.raises(ValueError, match=r"fault\.phi has shape \(2, 3, 6\)"):
    fused.simulate_fused(config=SHORT, **args)


@pytest.mark.parametrize("options, fragment", [
    (dict(horizon=1e308), "horizon=1e+308"),
    (dict(dt=1e-300), "dt=1e-300"),
    (dict(dt=1e-9, horizon=10.0), "1e+10 samples"),
])
def test_absurd_rollout_configs_are_refused(options, fragment):
  with pytest.raises(ValueError, match=fragment.replace("+", r"\+")):
    aj.RolloutConfig(**options)


def test_case_study_refuses_an_empty_window_and_absurd_plant_errors():
  with pytest.raises(ValueError, match="transient=1.0 .*horizon=0.5"):
    case_study.run_case_study(aj.RolloutConfig(horizon=0.5))
  for error in (1e38, -1.0, float("nan"), "0.1"):
    with pytest.raises(ValueError, match="plant_error="):
      case_study.run_case_study(aj.RolloutConfig(horizon=1.5), plant_error=error)


def test_rollout_config_needs_a_sample_in_the_max_error_window():
  assert aj.RolloutConfig(horizon=1.0, transient=0.999).num_steps == 1000  # t_999 = 0.999
  for transient in (0.9995, 1.0, 2.0):
    with pytest.raises(ValueError, match=f"transient={transient} .*last sample time 0.999"):
      aj.RolloutConfig(horizon=1.0, transient=transient)
  with pytest.raises(ValueError, match="simulation.transient=0.0995"):
    sweep.load_spec({**copy.deepcopy(TINY), "simulation": {
        **TINY["simulation"], "horizon": 0.1, "dt": 0.001, "transient": 0.0995}})


def test_float32_rollouts_past_two_to_the_24_samples_are_refused():
  long = aj.RolloutConfig(dt=1e-3, horizon=2.0**24 * 1e-3 + 1.0, record_every=0)
  args = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), _args())
  for engine in ("xla", "fused"):
    with pytest.raises(ValueError, match=r"16778216 samples .*float32.*2\^24"):
      aj.simulate(config=long, engine=engine, **args)
  with pytest.raises(ValueError, match="rollout.horizon=.*float32"):
    tuning.spec_from_dict({"dtype": "float32", "rollout": {"horizon": 2.0**24 * 1e-3 + 1.0}})
  with pytest.raises(ValueError, match="simulation.horizon=.*float32"):
    sweep.load_spec({**copy.deepcopy(TINY), "simulation": {
        **TINY["simulation"], "horizon": 2.0**24 * 1e-3 + 1.0, "dtype": "float32"}})
  tuning.spec_from_dict({"dtype": "float64", "rollout": {"horizon": 2.0**24 * 1e-3 + 1.0,
                                                         "checkpoint_every": 4096}})


def test_tuning_refuses_a_gradient_step_beyond_the_hosts_memory(monkeypatch):
  monkeypatch.setattr(validation, "memory_limit", lambda: 4 * 2**30)  # a host with 8 GiB
  big = {"batch": {"train": 1024}, "rollout": {"horizon": 4.0}}
  with pytest.raises(ValueError, match=r"batch.train=1024 x 4000 samples needs about 61"
                                       r" GiB .*checkpoint_every"):
    tuning.spec_from_dict(big)
  checkpointed = tuning.spec_from_dict({**big, "rollout": {"horizon": 4.0,
                                                           "checkpoint_every": 64}})
  assert tuning.estimate_memory(checkpointed) < 1.1 * 2**30
  fused_spec = tuning.spec_from_dict({**big, "engine": "fused"})
  assert tuning.estimate_memory(fused_spec) < tuning.estimate_memory(checkpointed) / 10
  tuning.spec_from_dict({"batch": {"train": 1024, "allow_large": True},
                         "rollout": {"horizon": 4.0}})


# ---------------------------------------------------------------- metrics overflow


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_metrics_stay_finite_for_huge_switching_gains(dtype):
  """k = 1e150 (float64) / 1e18 (float32): tau is finite, tau^2 overflows; the sums
  saturate at the dtype's largest number and the same holds in the fused engine."""
  k = 1e150 if dtype == jnp.float64 else 1e18
  model = aj.irb120(dtype)
  gains = aj.smc_gains(k=k, dtype=dtype)
  args = dict(plant=model, model=model, gains=gains, fault=aj.healthy(dtype=dtype),
              reference=aj.paper_reference(dtype))
  config = aj.RolloutConfig(horizon=0.02, transient=0.0, record_every=0)
  m = aj.simulate(config=config, **args).metrics
  big = float(jnp.finfo(dtype).max)
  for field in aj.Metrics._fields:
    value = np.asarray(getattr(m, field))
    if field == "divergence_time":
      assert np.isinf(value).all() == (not bool(m.diverged[0]))
    else:
      assert np.isfinite(value).all(), (field, value)
  assert np.asarray(m.tau_sq_integral).max() == big or bool(m.diverged[0])
  tile = lambda t: jax.tree.map(lambda x: jnp.broadcast_to(x, (1,) + jnp.shape(x)), t)
  f = fused.simulate_fused(config=config, **{k_: tile(v) for k_, v in args.items()}).metrics
  for field in aj.Metrics._fields:
    np.testing.assert_array_equal(np.asarray(getattr(f, field)),
                                  np.asarray(getattr(m, field)), err_msg=field)


def test_a_diverged_rollout_keeps_finite_metrics():
  """The sample of the diverging step is left out: its torque may be non-finite."""
  model = aj.irb120()
  plant = aj.scale_parameters(model, 0.01)
  config = aj.RolloutConfig(horizon=0.05, transient=0.0, record_every=0)
  m = aj.simulate(plant, model, aj.smc_gains(k=1e6), aj.healthy(), aj.paper_reference(),
                  config).metrics
  assert bool(m.diverged[0]) and np.isfinite(m.divergence_time[0])
  for field in aj.Metrics._fields:
    if field != "divergence_time":
      assert np.isfinite(np.asarray(getattr(m, field))).all(), field


# ---------------------------------------------------------------- specs


def _sweep_spec(**tables):
  spec = copy.deepcopy(TINY)
  for name, table in tables.items():
    spec[name] = {**spec.get(name, {}), **table} if "mode" not in table else table
  return spec


@pytest.mark.parametrize("tables, fragment", [
    (dict(phi={"samples": 10**12}), "2e+12 rollouts"),
    (dict(phi={"mode": "grid", "values": [{"start": 0.0, "stop": 1.0, "num": 100}] * 6},
          parameter_error={"mode": "none"}), "2e+12 rollouts"),
    (dict(phi={"mode": "uniform", "levels": {"start": 0, "stop": 1, "num": 10**12}},
          parameter_error={"mode": "none"}), "phi.levels.num"),
    (dict(phi={"samples": 10**7}, run={"batch_size": 1}), "chunks"),
    (dict(phi={"samples": 9 * 10**8}, controllers={"names": ["asmc"]},
          run={"batch_size": 10**6}), "GiB of host memory"),
    (dict(simulation={"horizon": 1e308}), "simulation.horizon=1e+308"),
    (dict(simulation={"dt": 1e-300}), "simulation.dt=1e-300"),
    (dict(parameter_error={"mode": "scale", "levels": [1e38]}), "parameter_error.levels[0]"),
    (dict(run={"allow_large": "yes"}), "run.allow_large='yes'"),
])
def test_absurd_sweep_specs_are_refused_before_allocating(tables, fragment):
  with pytest.raises(ValueError) as info:
    sweep.load_spec(_sweep_spec(**tables))
  assert fragment in str(info.value), str(info.value)


def test_the_size_limit_can_be_overridden():
  spec = sweep.load_spec(_sweep_spec(phi={"samples": 2 * 10**9}), allow_large=True)
  assert aj.sweep.size.estimate(spec.spec)["rollouts"] == 4 * 10**9


def test_a_scale_level_that_overflows_float32_is_refused_by_the_plan():
  spec = sweep.load_spec(_sweep_spec(simulation={"dtype": "float32"},
                                     parameter_error={"mode": "scale", "levels": [0.0, 99.0]}))
  aj.sweep.plan.expand(spec)  # 100 x the masses is finite and physical
  tiny = robot_lib.astype(aj.irb120(), jnp.float32)._replace(inertia=jnp.zeros((6, 3, 3)))
  with pytest.raises(ValueError, match="positive definite"):
    validation.check_robot("plant", tiny)


@pytest.mark.parametrize("document, fragment", [
    ({"init": {"alpha": {"a": 1}}}, "init.alpha={'a': 1}"),
    ({"scenarios": {"phi_low": "x"}}, "scenarios.phi_low='x'"),
    ({"params": {"tune": 5}}, "params.tune=5"),
    ({"loss": {"cvar_fraction": "x"}}, "loss.cvar_fraction='x'"),
    ({"optimizer": {"resample": "yes"}}, "optimizer.resample='yes'"),
    ({"batch": {"train": 10**12}}, "batch.train"),
    ({"rollout": {"horizon": 0.5}}, "rollout.transient=1.0"),
    ({"rollout": {"horizon": 1e308}}, "horizon=1e+308"),
    ({"rollout": {"backward_form": "two"}}, "rollout.backward_form='two'"),
    ({"rollout": {"fused_backend": "cuda"}}, "rollout.fused_backend='cuda'"),
    ({"loss": {"outlier_factor": 0.5}}, "loss.outlier_factor=0.5"),
    ({"seed": 1.5}, "seed=1.5"),
    ({"scenarios": {"phi": "list", "phi_list": [["a"] * 6]}}, "scenarios.phi_list[0]"),
])
def test_tuning_specs_with_wrong_types_are_refused(document, fragment):
  with pytest.raises(ValueError) as info:
    tuning.spec_from_dict(document)
  assert fragment in str(info.value), str(info.value)


def test_tuning_spec_types_of_good_values_pass():
  spec = tuning.spec_from_dict({"optimizer": {"resample": True, "steps": 3},
                                "init": {"alpha": 10}, "loss": {"cvar_fraction": 1},
                                "rollout": {"backward_form": "split", "fused_backend": "xla"}})
  assert spec.optimizer.resample is True and spec.loss.cvar_fraction == 1
  assert spec.rollout.backward_form == "split" and spec.rollout.fused_backend == "xla"


# ---------------------------------------------------------------- CLI


def _this_cpu():
  """``--cpu-devices`` as this process's JAX already runs (no re-split warning)."""
  return ["--cpu-devices", str(len(jax.devices("cpu")))]


def test_cli_sweep_refuses_a_bad_summary_json_before_running(tmp_path, capsys):
  (tmp_path / "tiny.toml").write_text(TINY_TOML)
  (tmp_path / "file").write_text("x")
  for bad in (tmp_path, tmp_path / "file" / "summary.json"):
    code = main(["sweep", str(tmp_path / "tiny.toml"), "--out", str(tmp_path / "o.zarr"),
                 "--summary-json", str(bad), "--no-progress", *_this_cpu()])
    assert code == 2
    assert "--summary-json" in capsys.readouterr().err
  assert not (tmp_path / "o.zarr").exists()


def test_cli_dry_run_refuses_a_huge_sweep(tmp_path, capsys):
  big = TINY_TOML.replace("samples = 8", "samples = 1000000000000")
  (tmp_path / "big.toml").write_text(big)
  code = main(["sweep", str(tmp_path / "big.toml"), "--out", str(tmp_path / "o.zarr"),
               "--dry-run", *_this_cpu()])
  err = capsys.readouterr().err
  assert code == 2 and "rollouts" in err and "--allow-large" in err
  assert len([l for l in err.splitlines() if "error" in l]) == 1


def test_cli_paper_validates_before_creating_out(tmp_path, capsys):
  out = tmp_path / "paper"
  for extra in (["--horizon", "0.5"], ["--plant-error", "1e38"]):
    assert main(["paper", "--out", str(out), "--no-figures", *extra]) == 2
    assert "error" in capsys.readouterr().err
    assert not out.exists()

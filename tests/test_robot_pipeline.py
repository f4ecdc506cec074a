"""Sweeps and tuning of any robot: a 7-joint arm (the Panda) end to end, n-joint checks.

The runs are tiny (a few rollouts of 0.15 s, semi-implicit Euler, so they compile
fast); the spec checks run no rollout.
"""

import hashlib
import pathlib
import tomllib

import numpy as np
import pytest
import xarray as xr

from asmc_jax import sweep, tuning
from asmc_jax.io import gains as gains_io, loaders
from asmc_jax.cli.main import main
from asmc_jax.sweep.plan import expand
from asmc_jax.sweep.size import estimate
from asmc_jax.sweep.store import ZarrStore

REPO = pathlib.Path(__file__).resolve().parents[1]
PANDA_SHA256 = hashlib.sha256(loaders.model_path("panda").read_bytes()).hexdigest()

SEVEN_JOINT_TOML = """
name = "panda_tiny"
robot = "panda"

[simulation]
horizon = 0.15
transient = 0.05
integrator = "semi_implicit_euler"

[phi]
mode = "random"
samples = 3
low = 0.5
high = 1.0

[parameter_error]
mode = "random"
levels = [0.1]
fields = ["mass", "com", "inertia", "translation", "tool_translation"]

[run]
batch_size = 4
"""
TINY_TUNE = {
    "robot": "panda", "dtype": "float64", "seed": 0,
    "rollout": {"horizon": 0.15, "transient": 0.05, "integrator": "semi_implicit_euler"},
    "batch": {"train": 2, "validation": 2},
    "optimizer": {"steps": 2, "patience": 0, "learning_rate": 0.1},
    "evaluation": {"paper_horizon": 1.05},
}


def _spec(**tables):
  return {"name": "t", "robot": "panda", "phi": {"mode": "uniform", "levels": [0.5]},
          **tables}


def test_seven_joint_sweep_end_to_end(tmp_path):
  path = tmp_path / "panda_tiny.toml"
  path.write_text(SEVEN_JOINT_TOML)
  spec = sweep.load_spec(path)
  assert spec.spec["robot"] == {"name": "panda", "num_joints": 7, "sha256": PANDA_SHA256}
  assert len(spec.spec["reference"]["offset"]) == 7
  # The normalised TOML is the same sweep, read back.
  assert sweep.load_spec(tomllib.loads(spec.toml())).hash == spec.hash
  out = tmp_path / "panda.zarr"
  sweep.run_sweep(path, out=out)
  ds = sweep.load_results(out)
  np.testing.assert_array_equal(ds["joint"].values, np.arange(1, 8))
  assert list(ds["joint_name"].values) == [f"panda_joint{i}" for i in range(1, 8)]
  assert ds["max_abs_error"].dims == ("controller", "sample", "joint")
  assert ds["plant_translation"].dims == ("sample", "joint", "xyz")
  assert ds["plant_tool_translation"].dims == ("sample", "xyz")
  assert ds["phi"].shape == (3, 7)
  assert ds["completed"].values.all() and not ds["diverged"].values.any()
  for name in ("max_abs_error", "rms_error", "ise", "max_abs_tau"):
    assert np.isfinite(ds[name].values).all(), name
  assert (ds.attrs["robot"], ds.attrs["robot_sha256"], ds.attrs["num_joints"]) == (
      "panda", PANDA_SHA256, 7)
  assert xr.open_zarr(str(out)).sizes["joint"] == 7  # plain xarray opens it too
  summary = sweep.summarize(ds)
  assert summary["completed"] == 6
  assert "panda, 7 joints" in sweep.format_summary(ds, summary)


def test_seven_joint_tuning_end_to_end(tmp_path):
  spec = tuning.spec_from_dict(TINY_TUNE)
  assert spec.robot.num_joints == 7 and spec.reference.offset.shape == (7,)
  result = tuning.tune(spec)
  assert len(result.history) == 2
  assert all(np.isfinite(r.loss) for r in result.history)
  assert result.gains.alpha.shape == (7,)
  path = tmp_path / "gains.json"
  metadata = tuning.run_metadata(spec, result, str(tmp_path / "cfg.toml"), quick=False)
  gains_io.save_gains(path, {"asmc": result.gains}, metadata)
  assert gains_io.load_metadata(path)["robot"] == {"name": "panda", "num_joints": 7,
                                                   "sha256": PANDA_SHA256}
  loaded = gains_io.load_gains(path, num_joints=7, robot="panda")["asmc"]
  np.testing.assert_array_equal(loaded.delta, result.gains.delta)
  # The gains file is the Panda's: a sweep of the Panda takes it, one of the irb120 not.
  spec = sweep.load_spec(_spec(controllers={"gains_file": str(path)}))
  assert spec.spec["controllers"]["asmc"]["delta"] == [float(x) for x in result.gains.delta]
  with pytest.raises(ValueError, match=r"holds gains for 7 joints \(tuned on robot 'panda'\); "
                     r"robot 'irb120' has 6 joints"):
    sweep.load_spec(_spec(robot="irb120", controllers={"gains_file": str(path)}))


def test_paper_refuses_gains_of_another_robot(tmp_path, capsys):
  path = tmp_path / "gains7.json"
  gains_io.save_gains(path, {"asmc": tuning.paper_gains("asmc", num_joints=7)})
  assert main(["paper", "--out", str(tmp_path / "out"), "--gains", str(path)]) == 2
  err = capsys.readouterr().err
  assert "holds gains for 7 joints; robot 'irb120' has 6 joints" in err
  assert "Traceback" not in err and err.count("\n") == 1
  assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("change, fragment", [
    (dict(phi={"mode": "cases", "labels": ["case2"], "values": [[0.5] * 6]}),
     "phi.values[0]=[0.5, 0.5, 0.5, 0.5, 0.5, 0.5] is not allowed; it must be a list of 7 "
     "numbers (robot 'panda' has 7 joints)"),
    (dict(phi={"mode": "grid", "values": [[1.0]] * 6}), "grid needs a list of 7 level lists"),
    (dict(phi={"mode": "pairs", "levels": [0.5], "joints": [1, 8]}), "joints in 1..7"),
    (dict(controllers={"asmc": {"alpha": [15.0] * 6}}),
     "controllers.asmc.alpha=[15.0, 15.0, 15.0, 15.0, 15.0, 15.0] is not allowed; it must be "
     "a number or a list of 7 numbers (robot 'panda' has 7 joints)"),
    (dict(reference={"amplitude": [0.5] * 6}), "list of 7 numbers (robot 'panda'"),
    (dict(parameter_error={"mode": "scale", "levels": [0.1], "fields": ["dh_d"]}),
     "robot 'panda' (7 joints)"),
    (dict(robot="nonexistent.urdf"), "robot='nonexistent.urdf' is not allowed; it is neither"),
])
def test_a_seven_joint_spec_refuses_lists_of_another_length(change, fragment):
  with pytest.raises(ValueError) as err:
    sweep.load_spec(_spec(**change))
  assert fragment in str(err.value)
  assert "\n" not in str(err.value)


@pytest.mark.parametrize("change, fragment", [
    ({"scenarios": {"phi": "list", "phi_list": [[1.0] * 6]}},
     "scenarios.phi_list[0] has 6 entries; expected 7 (robot 'panda' has 7 joints)"),
    ({"init": {"delta": [300.0] * 6}}, "init.delta"),
    ({"reference": {"offset": [0.0] * 6}}, "reference.offset"),
    ({"rollout": {"plant": "mjx"}}, "rollout.plant='mjx' is not allowed; tuning runs the MJX "
     "plant on the IRB 120's DH model only"),
    ({"robot": "ur5e", "scenarios": {"phi": "list", "phi_list": [[1.0] * 7]}},
     "expected 6 (robot 'ur5e' has 6 joints)"),
])
def test_a_seven_joint_tuning_spec_refuses_lists_of_another_length(change, fragment):
  with pytest.raises(ValueError) as err:
    tuning.spec_from_dict({**TINY_TUNE, **change})
  assert fragment in str(err.value)


def test_a_store_is_not_resumed_with_another_robot(tmp_path):
  path = tmp_path / "panda_tiny.toml"
  path.write_text(SEVEN_JOINT_TOML)
  out = tmp_path / "s.zarr"
  panda = expand(sweep.load_spec(path))
  ZarrStore.open_or_create(out, panda, 4)
  ZarrStore.open_or_create(out, panda, 4)  # the same sweep: reopened
  ur5e = expand(sweep.load_spec(path, robot="ur5e"))
  assert ur5e.num_joints == 6
  with pytest.raises(FileExistsError, match=r"holds a sweep of robot 'panda'; this spec runs "
                     r"robot 'ur5e' \(6 joints\)"):
    ZarrStore.open_or_create(out, ur5e, 4)
  # A spec of the same file elsewhere is the same sweep; another file of it is not.
  moved = tmp_path / "copy.urdf"
  moved.write_bytes(loaders.model_path("panda").read_bytes())
  same = expand(sweep.load_spec(path, robot=str(moved)))
  assert same.spec.spec["robot"]["path"] == str(moved) and same.spec.hash == panda.spec.hash
  ZarrStore.open_or_create(out, same, 4)
  edited = tmp_path / "edited.urdf"
  edited.write_text(moved.read_text().replace("<robot name=\"panda\"", "<robot name=\"panda2\""))
  other = expand(sweep.load_spec(path, robot=str(edited)))
  with pytest.raises(FileExistsError, match="holds a sweep of robot 'panda'"):
    ZarrStore.open_or_create(out, other, 4)


def test_the_irb120_by_default_keeps_the_specs_of_before(tmp_path):
  for name in ("monte_carlo", "degradation_grid", "uniform_vs_error"):
    spec = sweep.load_spec(REPO / "sweeps" / f"{name}.toml", quick=True)
    assert "robot" not in spec.spec and "reference" not in spec.spec
    raw = tomllib.loads((REPO / "sweeps" / f"{name}.toml").read_text())
    explicit = sweep.load_spec({**raw, "robot": "irb120"}, quick=True)
    assert explicit.spec == spec.spec and explicit.hash == spec.hash
  assert estimate(spec.spec)["input_bytes"] == estimate(
      sweep.load_spec(spec.spec).spec)["input_bytes"]
  panda = sweep.load_spec(_spec(parameter_error={"mode": "scale", "levels": [0.1]}))
  sizes = estimate(panda.spec)
  assert sizes["input_bytes"] == (7 + (16 * 7 + 3)) * 8


def test_shipped_panda_specs_load():
  for quick in (False, True):
    spec = sweep.load_spec(REPO / "sweeps" / "panda.toml", quick=quick)
    assert spec.num_joints == 7 and spec.robot.name == "panda"
    config = tuning.load_spec(REPO / "tuning" / "panda_asmc.toml", quick=quick)
    assert config.robot.num_joints == 7 and config.init.alpha.shape == (7,)
  assert config.train_size <= 4 and config.rollout.horizon <= 1.0


def test_a_relative_robot_path_is_relative_to_the_spec(tmp_path):
  (tmp_path / "models").mkdir()
  model = tmp_path / "models" / "arm.xml"
  model.write_bytes(loaders.model_path("ur5e").read_bytes())
  path = tmp_path / "arm.toml"
  path.write_text('name = "arm"\nrobot = "models/arm.xml"\n[phi]\nmode = "uniform"\n'
                  'levels = [0.5]\n')
  spec = sweep.load_spec(path)
  assert spec.spec["robot"]["path"] == str(model) and spec.num_joints == 6
  config = tmp_path / "arm_tune.toml"
  config.write_text('robot = "models/arm.xml"\n')
  assert tuning.load_spec(config).robot.path == str(model)
  path.write_text(path.read_text().replace("models/arm.xml", "arm.xml"))
  with pytest.raises(ValueError, match=r"looked for .*arm.xml, relative paths are relative "
                     "to the spec's folder"):
    sweep.load_spec(path)


@pytest.mark.parametrize("command", ["sweep", "tune"])
def test_cli_refuses_a_bad_robot_in_one_line(tmp_path, capsys, command):
  spec = REPO / ("sweeps/panda.toml" if command == "sweep" else "tuning/panda_asmc.toml")
  (tmp_path / "bad.xml").write_text("<mujoco><worldbody><body><joint type='ball'/>"
                                    "<geom size='0.1'/></body></worldbody></mujoco>")
  for robot, fragment in (("kuka", "robot='kuka' is not allowed; it is neither a shipped"),
                          (str(tmp_path / "bad.xml"), "is a ball joint")):
    code = main([command, str(spec), "--quick", "--cpu-devices", "1", "--robot", robot, "--out",
                 str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith(f"asmc {command}: error: ") and fragment in err, err
    assert err.count("\n") == 1 and "Traceback" not in err

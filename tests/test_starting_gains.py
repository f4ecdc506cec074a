"""Starting gains for a new arm (``control.starting_gains``, ``--gains auto``).

The disturbance the rule sizes the gains from is checked against Pinocchio
(``pin.rnea`` of the controller's model, ``pin.aba`` and ``pin.crba`` of the
plant, float64) at the same reference samples; the gains against the relations
the rule states; the closed loop against the band on an arm where the paper's
gains lose it.
"""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax.cli.main import main
from asmc_jax.control import starting_gains as sg
from asmc_jax.io import gains as gains_io
from asmc_jax.io import loaders
from asmc_jax.model.parameters import scale_parameters
from asmc_jax.model.robot import INERTIAL_FIELDS
from asmc_jax.studies import paper_case

DT = 1e-3
HORIZON = 4.0


def _arm(name):
  arm = paper_case.resolve_robot(None if name == "irb120" else loaders.load_robot(name),
                                 dtype=jnp.float64)
  plant = scale_parameters(arm.model, 1.1, INERTIAL_FIELDS)
  return arm, plant, paper_case.reference_for(arm.joint_range, jnp.float64)


@pytest.mark.parametrize("name", ["irb120", "ur5e"])
def test_the_disturbance_equals_pinocchios(name):
  pin = pytest.importorskip("pinocchio")
  from asmc_jax.io.pinocchio import to_pinocchio  # pylint: disable=import-outside-toplevel
  arm, plant, reference = _arm(name)
  phi = np.linspace(0.6, 1.0, arm.model.num_joints)
  disturbance, kappa = sg.reference_load(arm.model, plant, reference, HORIZON, phi,
                                         num_samples=50)
  model_pin, plant_pin = to_pinocchio(arm.model), to_pinocchio(plant)
  model_data, plant_data = model_pin.createData(), plant_pin.createData()
  residual, gain = [], []
  for t in np.linspace(0.0, HORIZON, 50):
    q, qd, qdd = (np.asarray(x, float) for x in reference.at(jnp.float64(t)))
    feedforward = pin.rnea(model_pin, model_data, q, qd, qdd)
    residual.append(np.abs(qdd - pin.aba(plant_pin, plant_data, q, qd, phi * feedforward)))
    full = lambda m: np.triu(m) + np.triu(m, 1).T
    model_mass = full(pin.crba(model_pin, model_data, q))
    plant_mass = full(pin.crba(plant_pin, plant_data, q))
    gain.append(np.diag(np.linalg.solve(plant_mass, phi[:, None] * model_mass)))
  np.testing.assert_allclose(disturbance, np.max(residual, axis=0), rtol=1e-9, atol=1e-9)
  np.testing.assert_allclose(kappa, np.min(gain, axis=0), rtol=1e-9)


def test_the_gains_keep_the_rules_relations():
  arm, plant, reference = _arm("ur5e")
  starting = sg.starting_gains(arm.model, plant, reference, dt=DT, horizon=HORIZON)
  smc, asmc = starting.smc, starting.asmc
  k, a, alpha = (np.asarray(x) for x in (smc.psi0, smc.boundary, smc.alpha))
  rate = k / a
  assert np.all(rate * DT >= sg.LAYER_RATE - 1e-12)
  assert np.all(rate * DT <= sg.MAX_LAYER_RATE + 1e-12)
  assert np.all(alpha >= sg.MIN_ALPHA) and np.all(alpha <= rate / 4 + 1e-9)
  covered = k * starting.effective_gain
  assert np.all(covered >= sg.MARGIN * starting.disturbance * (1 - 1e-12))
  start_rate = np.abs(np.asarray(reference.at(jnp.float64(0.0))[1]))
  assert np.all(k >= start_rate / sg.REACH_TIME * (1 - 1e-12))
  np.testing.assert_allclose(np.minimum(covered / (sg.MARGIN * starting.disturbance),
                                        k * sg.REACH_TIME / start_rate), 1.0)
  assert np.all(np.asarray(smc.delta) == 0)
  np.testing.assert_allclose(np.asarray(asmc.psi0), k)
  np.testing.assert_allclose(np.asarray(asmc.psi_max) * DT / a, sg.ADAPTIVE_RATE)
  np.testing.assert_allclose(np.asarray(asmc.delta), rate / sg.ADAPTATION_TIME)
  np.testing.assert_allclose(starting.predicted_error,
                             starting.disturbance / (starting.effective_gain * rate * alpha))
  # The UR5e's wrist needs lambda at its cap: its predicted error says so.
  assert np.all(starting.predicted_error[:3] <= sg.TARGET_ERROR * (1 + 1e-9))
  assert np.all(starting.predicted_error[3:] > sg.TARGET_ERROR)


def test_auto_gains_track_the_normal_case_where_the_papers_do_not():
  loaded = loaders.load_robot("ur5e", dtype=jnp.float64)
  paper = paper_case.run_case_study(robot=loaded, dtype=jnp.float64)
  auto = paper_case.run_case_study(robot=loaded, dtype=jnp.float64, gains="auto")
  normal = lambda study, c: np.asarray(paper_case._row(study.table, "normal", c)["max_abs_error"])
  for controller in ("SMC", "ASMC"):
    assert np.max(normal(paper, controller)) > 0.005
    assert np.max(normal(auto, controller)) < 0.005
  assert auto.starting is not None and paper.starting is None
  assert any(note.startswith("gains: auto") for note in auto.notes)


def test_cli_writes_the_starting_gains_it_ran(tmp_path, capsys):
  out = tmp_path / "auto"
  args = ["paper", "--robot", "ur5e", "--gains", "auto", "--horizon", "1.5",
          "--no-figures", "--dtype", "float64", "--out", str(out)]
  assert main(args) == 0
  table = (out / "summary.md").read_text()
  summary = json.loads((out / "summary.json").read_text())
  assert summary["config"]["gains"] == "auto"
  assert summary["starting_gains"]["file"] == "starting_gains.json"
  assert any(n.startswith("gains: auto") for n in summary["robot"]["notes"])
  loaded = gains_io.load_gains(out / "starting_gains.json", num_joints=6)
  assert np.asarray(loaded["asmc"].psi_max).shape == (6,)
  again = tmp_path / "file"
  args[args.index("auto")] = str(out / "starting_gains.json")
  args[-1] = str(again)
  capsys.readouterr()
  assert main(args) == 0
  assert (again / "summary.md").read_text() == table


@pytest.mark.parametrize("kw, fragment", [
    ({"design_phi": 0.0}, "design_phi=0.0 is not allowed"),
    ({"design_phi": [0.9] * 5}, "6 numbers in (0, 1]"),
    ({"margin": 1.0}, "margin=1.0 is not allowed; it must be > 1"),
    ({"layer_rate": 2.0}, "layer_rate=2.0 is not allowed"),
    ({"target_error": float("nan")}, "target_error=nan"),
    ({"dt": -1e-3}, "dt=-0.001"),
])
def test_bad_rule_parameters_are_named(kw, fragment):
  arm, plant, reference = _arm("irb120")
  with pytest.raises(ValueError) as err:
    sg.starting_gains(arm.model, plant, reference, **kw)
  assert fragment in str(err.value)


def test_unknown_gains_word_is_refused(tmp_path, capsys):
  with pytest.raises(ValueError, match="gains='automatic' is not allowed; give 'auto'"):
    paper_case.check_inputs(aj.RolloutConfig(), "automatic", 0.1)
  assert main(["paper", "--gains", "automatic", "--out", str(tmp_path / "x")]) != 0
  assert "--gains automatic: no such file" in capsys.readouterr().err


def test_a_tuning_spec_starts_from_a_gains_file(tmp_path):
  arm, plant, reference = _arm("ur5e")
  starting = sg.starting_gains(arm.model, plant, reference)
  path = tmp_path / "starting_gains.json"
  gains_io.save_gains(path, {"smc": starting.smc, "asmc": starting.asmc})
  spec_path = "tuning/panda_asmc.toml"
  spec = aj.load_tune_spec(spec_path, robot="ur5e", overrides={"init": {"file": str(path)}})
  for field in ("alpha", "boundary", "psi0", "delta", "psi_max"):
    np.testing.assert_allclose(np.asarray(getattr(spec.init, field)),
                               np.asarray(getattr(starting.asmc, field)), rtol=1e-6)
  (tmp_path / "spec.toml").write_text(
      'robot = "ur5e"\ncontroller = "smc"\n[init]\nfile = "starting_gains.json"\nalpha = 20.0\n')
  spec = aj.load_tune_spec(tmp_path / "spec.toml")  # relative to the spec; alpha overrides
  np.testing.assert_allclose(np.asarray(spec.init.alpha), 20.0)
  np.testing.assert_allclose(np.asarray(spec.init.psi0), np.asarray(starting.smc.psi0),
                             rtol=1e-6)
  with pytest.raises(ValueError, match=r"init.file='missing.json'.*no such file"):
    aj.load_tune_spec(spec_path, overrides={"init": {"file": "missing.json"}})
  with pytest.raises(ValueError, match="holds gains for 6 joints"):
    aj.load_tune_spec(spec_path, overrides={"init": {"file": str(path)}})  # the Panda's 7

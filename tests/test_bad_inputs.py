"""The last bad inputs: robot files, gains files, narrow dtypes, the transient window and
robots of the wrong type, each refused with a ValueError that names the value.

Nothing here compiles a rollout.
"""

import copy
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax import sweep
from asmc_jax.cli import paper as cli_paper
from asmc_jax.cli.main import main
from asmc_jax.engines.fused import engine as fused
from asmc_jax.io import gains as gains_io
from asmc_jax.io import loaders

from test_sweep import TINY  # pylint: disable=wrong-import-order

UR5E = loaders.model_path("ur5e").read_text(encoding="utf-8")
PANDA = loaders.model_path("panda").read_text(encoding="utf-8")


def _edit(text: str, old: str, new: str) -> str:
  assert old in text, old
  return text.replace(old, new, 1)


ROBOT_FILES = {
    "lower_above_upper": ("arm.urdf", _edit(PANDA, 'lower="-2.8973" upper="2.8973"',
                                           'lower="2.8973" upper="-2.8973"'),
                          "lower=2.8973 > upper=-2.8973"),
    "infinite_mass": ("arm.xml", _edit(UR5E, 'mass="3.761"', 'mass="inf"'), 'mass="inf"'),
    "nan_centroid": ("arm.xml", _edit(UR5E, 'inertial pos="0.0 -0.00193 0.13689"',
                                      'inertial pos="nan -0.00193 0.13689"'),
                     'pos="nan -0.00193 0.13689"'),
    "infinite_origin": ("arm.xml", _edit(UR5E, 'body name="link2" pos="0.0 0.0 0.1625"',
                                         'body name="link2" pos="0.0 0.0 inf"'),
                        'pos="0.0 0.0 inf"'),
}


@pytest.mark.parametrize("case", sorted(ROBOT_FILES))
def test_robot_files_with_non_finite_numbers_or_reversed_limits_are_refused(tmp_path, case):
  name, text, fragment = ROBOT_FILES[case]
  path = tmp_path / name
  path.write_text(text, encoding="utf-8")
  with pytest.raises(ValueError, match="is not allowed") as info:
    loaders.load_robot(path)
  assert fragment in str(info.value), str(info.value)


def test_a_joint_named_nan_is_a_name_not_a_number(tmp_path):
  path = tmp_path / "arm.xml"
  path.write_text(UR5E.replace('"shoulder_pan"', '"nan"'), encoding="utf-8")
  assert loaders.load_robot(path).joint_names[0] == "nan"


def test_a_name_that_is_not_utf8_is_kept_with_its_bytes_escaped(tmp_path):
  path = tmp_path / "arm.xml"
  path.write_bytes(UR5E.encode().replace(b'body name="link2"', b'body name="li\xffnk2"', 1))
  loaded = loaders.load_robot(path)
  reference = loaders.load_robot("ur5e")
  np.testing.assert_array_equal(np.asarray(loaded.robot.mass), np.asarray(reference.robot.mass))
  assert loaders._name(loaders._mujoco(), loaders._compile(path, True)[1],  # pylint: disable=protected-access
                       loaders._mujoco().mjtObj.mjOBJ_BODY, 2) == "li\\xffnk2"


def test_cli_paper_refuses_a_bad_robot_file_without_leaving_a_folder(tmp_path, capsys):
  name, text, _ = ROBOT_FILES["infinite_mass"]
  (tmp_path / name).write_text(text, encoding="utf-8")
  out = tmp_path / "out"
  assert main(["paper", "--robot", str(tmp_path / name), "--out", str(out),
               "--no-figures"]) == 2
  err = capsys.readouterr().err
  assert 'mass="inf"' in err and "Traceback" not in err
  assert not out.exists()


def _gains_document(**asmc):
  entry = dict(alpha=[15.0] * 6, boundary=[0.2] * 6, psi0=[0.0] * 6, delta=[300.0] * 6)
  entry.update(asmc)
  return {"format": gains_io.FORMAT, "asmc": entry}


@pytest.mark.parametrize("asmc, fragment", [
    (dict(alpha=None), "asmc.alpha=null is not allowed"),
    (dict(alpha=[10 ** 400] + [15.0] * 5), "asmc.alpha[0]=1000"),
    (dict(psi_max=[0.0] * 6), "asmc.psi_max[0]=0.0 is not allowed; it must be > 0"),
])
def test_gains_files_with_nulls_huge_numbers_or_a_zero_bound_are_refused(tmp_path, asmc,
                                                                        fragment):
  path = tmp_path / "gains.json"
  path.write_text(json.dumps(_gains_document(**asmc)), encoding="utf-8")
  with pytest.raises(ValueError) as info:
    gains_io.load_gains(path)
  assert fragment in str(info.value), str(info.value)


def test_a_gain_beyond_float32_is_refused_in_float32_and_kept_in_float64(tmp_path):
  path = tmp_path / "gains.json"
  path.write_text(json.dumps(_gains_document(alpha=[1e300] * 6)), encoding="utf-8")
  with pytest.raises(ValueError, match=r"asmc.alpha\[0\]=1e\+300 is not allowed in float32"):
    gains_io.load_gains(path, dtype=jnp.float32)
  with jax.enable_x64(True):
    assert float(gains_io.load_gains(path, dtype=jnp.float64)["asmc"].alpha[0]) == 1e300


def test_a_float32_sweep_refuses_a_gain_beyond_float32(tmp_path):
  spec = copy.deepcopy(TINY)
  spec["simulation"] = {**spec.get("simulation", {}), "dtype": "float32"}
  spec["controllers"] = {**spec.get("controllers", {}), "asmc": {"alpha": 1e300}}
  with pytest.raises(ValueError, match=r"controllers.asmc.alpha=.*float32"):
    sweep.load_spec(spec)
  spec["simulation"]["dtype"] = "float64"
  sweep.load_spec(spec)


def test_cli_paper_takes_a_gains_file_of_the_robot_it_runs(tmp_path):
  seven = aj.Gains(*(None if x is None else jnp.full(7, float(np.ravel(x)[0]))
                     for x in aj.asmc_gains()))
  path = tmp_path / "panda_gains.json"
  gains_io.save_gains(path, {"asmc": seven})
  loaded = cli_paper._load_gains(str(path), "float32", loaders.load_robot("panda"))  # pylint: disable=protected-access
  assert loaded["ASMC"].alpha.shape == (7,)
  with pytest.raises(ValueError, match="holds gains for 7 joints"):
    cli_paper._load_gains(str(path), "float32")  # pylint: disable=protected-access


@pytest.mark.parametrize("dtype", [jnp.float16, jnp.bfloat16])
def test_floats_narrower_than_float32_are_refused(dtype):
  narrow = lambda tree: jax.tree.map(lambda x: jnp.asarray(x, dtype), tree)
  robot = narrow(aj.irb120())
  with pytest.raises(ValueError, match=f"has dtype {jnp.dtype(dtype).name}, which is not "
                     "allowed; parameters must be float32 or float64"):
    aj.simulate(robot, robot, narrow(aj.asmc_gains()), narrow(aj.pdt(jnp.ones(6))),
                narrow(aj.paper_reference()), aj.RolloutConfig(horizon=0.01, transient=0.0))


def test_a_negative_transient_is_refused_by_the_api_and_the_cli(tmp_path, capsys):
  with pytest.raises(ValueError, match="transient=-1.0 is not allowed"):
    aj.RolloutConfig(transient=-1.0)
  out = tmp_path / "out"
  assert main(["paper", "--transient", "-1", "--out", str(out), "--no-figures"]) == 2
  err = capsys.readouterr().err
  assert "transient=-1.0 is not allowed" in err and "Traceback" not in err
  assert not out.exists()


def test_the_fused_engine_refuses_a_robot_of_the_wrong_type():
  robot = aj.irb120()
  config = aj.RolloutConfig(horizon=0.01, transient=0.0, record_every=0)
  args = (aj.asmc_gains(), aj.pdt(jnp.ones(6)), aj.paper_reference())
  batched = jax.tree.map(lambda x: x[None], args)
  with pytest.raises(ValueError, match="plant=dict is not allowed"):
    fused.simulate_fused(robot._asdict(), robot, *batched, config=config)
  with pytest.raises(ValueError, match="model=dict is not allowed"):
    aj.simulate(robot, robot._asdict(), *args, config, engine="fused")


def _chain_mjcf(n: int) -> str:
  bodies = "".join(f'<body name="l{i}" pos="0 0 0.05"><joint name="j{i}" axis="0 1 0" '
                   f'range="-2 2"/><inertial pos="0 0 0.02" mass="1" '
                   f'diaginertia="0.002 0.002 0.001"/>' for i in range(n))
  return f'<mujoco model="chain{n}"><worldbody>{bodies}{"</body>" * n}</worldbody></mujoco>'


def test_an_arm_too_large_for_the_memory_is_refused_up_front(tmp_path, monkeypatch, capsys):
  from asmc_jax import validation  # pylint: disable=import-outside-toplevel
  assert validation.arm_memory_bytes(60) > 18 * 2**30  # 24.4 GB measured before this check
  monkeypatch.setattr(validation, "memory_limit", lambda: 2 * 2**30)
  validation.check_arm_size(12)
  with pytest.raises(ValueError, match=r"24 joints; .* about 2.04 GiB .* up to 23 joints"):
    validation.check_arm_size(24)
  path = tmp_path / "chain24.xml"
  path.write_text(_chain_mjcf(24))
  assert main(["paper", "--robot", str(path), "--out", str(tmp_path / "out")]) == 2
  assert "compiling its rollout needs about 2.04 GiB" in capsys.readouterr().err
  assert not (tmp_path / "out").exists()
  spec = copy.deepcopy(TINY)
  spec["robot"] = str(path)
  spec.pop("controllers", None)
  with pytest.raises(ValueError, match="robot 'chain24' has 24 joints"):
    sweep.execute(sweep.load_spec(spec), out=None)

"""The ``asmc`` command line and the examples: end to end, help, progress, bad input."""

import json
import math
import os
import pathlib
import shutil
import subprocess
import sys
import time

import pytest

from test_tuning import _two_link_model_file  # pylint: disable=wrong-import-order

REPO = pathlib.Path(__file__).resolve().parents[1]


def _asmc(*args, cache_dir, timeout=600):
  env = dict(os.environ, ASMC_CACHE_DIR=str(cache_dir), PYTHONUNBUFFERED="1")
  return subprocess.run([sys.executable, "-m", "asmc_jax.cli.main", *args],
                        capture_output=True, text=True, env=env, timeout=timeout)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
  return tmp_path_factory.mktemp("jax_cache")


def test_paper_writes_figures_and_summary(tmp_path, cache_dir):
  out = tmp_path / "paper"
  proc = _asmc("paper", "--out", str(out), "--horizon", "0.3", "--transient", "0.2",
               cache_dir=cache_dir)
  assert proc.returncode == 0, proc.stderr
  expected = [f"fig{n:02d}" for n in range(2, 12)]
  names = sorted(os.listdir(out))
  for prefix in expected:
    assert any(name.startswith(prefix) and name.endswith(".png") for name in names), prefix
  summary = json.loads((out / "summary.json").read_text())
  assert {(r["case"], r["controller"]) for r in summary["rows"]} == {
      (c, k) for c in ("normal", "case1", "case2") for k in ("SMC", "ASMC")}
  assert all(len(r["max_abs_error"]) == 6 for r in summary["rows"])
  assert len(summary["claims"]) == 4
  assert "| case | controller |" in proc.stdout


def test_paper_claims_hold_in_float32_at_full_size(tmp_path, cache_dir):
  """The README's configuration (float32, 4 s), outside the float64 test session."""
  out = tmp_path / "paper"
  proc = _asmc("paper", "--out", str(out), "--no-figures", cache_dir=cache_dir)
  assert proc.returncode == 0, proc.stderr
  summary = json.loads((out / "summary.json").read_text())
  assert [c["holds"] for c in summary["claims"]] == [True] * 4, summary["claims"]
  rows = {(r["case"], r["controller"]): r for r in summary["rows"]}
  # The README's table, case 2, ASMC [mrad]: within its rounding.
  readme = [3.26, 2.67, 3.72, 2.86, 2.62, 3.31]
  got = [1e3 * e for e in rows[("case2", "ASMC")]["max_abs_error"]]
  assert got == pytest.approx(readme, abs=0.006)


def test_paper_on_another_robot_names_it_and_checks_the_claims_on_it(tmp_path, cache_dir):
  out = tmp_path / "panda"
  proc = _asmc("paper", "--robot", "panda", "--out", str(out), "--horizon", "0.3",
               "--transient", "0.2", cache_dir=cache_dir)
  assert proc.returncode == 0, proc.stderr  # whether or not the claims hold on the Panda
  summary = json.loads((out / "summary.json").read_text())
  robot = summary["robot"]
  assert robot["name"] == "panda" and len(robot["joint_names"]) == 7
  assert robot["reference"]["kind"] == "range_reference"
  assert robot["q0"] == pytest.approx(robot["reference"]["offset"])
  assert robot["notes"] and robot["fault_phi"]["case2"] == [0.5, 0.8, 0.8, 0.5, 0.5, 0.5, 0.5]
  assert all(len(r["max_abs_error"]) == 7 for r in summary["rows"])
  assert all(c["checked_on"] == "panda" for c in summary["claims"])
  assert "max\\|e7\\|" in proc.stdout and "checked on panda" in proc.stdout
  assert len([n for n in os.listdir(out) if n.endswith(".png")]) == 12


@pytest.mark.parametrize("args, fragment", [
    (["--robot", "/nonexistent/arm.urdf"], "/nonexistent/arm.urdf"),
    (["--robot", "kuka"], "neither a file nor a shipped model"),
    (["--robot", "panda", "--tool", "nosuch"], "tool='nosuch'"),
    (["--dt", "-0.001"], "dt=-0.001"),
    (["--horizon", "0"], "horizon=0.0"),
    (["--switching", "sigmoid"], "switching='sigmoid'"),
    (["--integrator", "euler"], "integrator='euler'"),
    (["--dtype", "float16"], "dtype='float16'"),
    (["--plant", "bullet"], "plant='bullet'"),
    (["--plant-error", "-1.5"], "plant_error=-1.5"),
    (["--gains", "/nonexistent/gains.json"], "/nonexistent/gains.json"),
])
def test_paper_bad_input_exits_2_with_one_line(tmp_path, cache_dir, args, fragment):
  proc = _asmc("paper", "--out", str(tmp_path / "o"), "--no-figures", *args,
               cache_dir=cache_dir)
  assert proc.returncode == 2, (proc.stdout, proc.stderr)
  lines = [line for line in proc.stderr.splitlines() if line.strip()]
  assert len(lines) == 1, proc.stderr
  assert "Traceback" not in proc.stderr
  assert fragment in lines[0]


def _python(code, *args, env=None, timeout=600):
  return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                        env=dict(os.environ, **(env or {})), timeout=timeout)


def test_help_imports_no_jax_and_shows_every_default():
  code = """
import sys
from asmc_jax.cli import main
parser = main.build_parser()
texts = [parser.format_help()]
sub = next(a for a in parser._actions if a.dest == "command")
for name, p in sub.choices.items():
  texts.append(p.format_help())
  shown = p._get_formatter()._get_help_string
  for a in p._actions:
    if a.option_strings and a.default not in (None, False, "==SUPPRESS=="):
      assert "default" in shown(a), (name, a.dest)
print("jax" in sys.modules, "matplotlib" in sys.modules, len(texts))
"""
  proc = _python(code)
  assert proc.returncode == 0, proc.stderr
  assert proc.stdout.split() == ["False", "False", "4"]


def test_help_lists_defaults_and_choices():
  proc = subprocess.run([sys.executable, "-m", "asmc_jax.cli.main", "paper", "--help"],
                        capture_output=True, text=True, timeout=60)
  assert proc.returncode == 0, proc.stderr
  text = " ".join(proc.stdout.split())
  assert "--switching {sign,sat,tanh}" in text and "(default: sat)" in text
  assert "--dt DT control and plant step [s] (default: 0.001)" in text
  assert "--integrator {rk4,semi_implicit_euler}" in text and "{jax,mjx}" in text


def test_version_is_the_package_metadata():
  from importlib import metadata  # pylint: disable=import-outside-toplevel

  proc = subprocess.run([sys.executable, "-m", "asmc_jax.cli.main", "--version"],
                        capture_output=True, text=True, timeout=60)
  assert proc.returncode == 0
  assert proc.stdout.split()[:2] == ["asmc", metadata.version("asmc-jax")]


def test_cli_choices_are_the_library_choices():
  from asmc_jax import plants
  from asmc_jax.engines import table
  from asmc_jax.control import controllers, integrators  # pylint: disable=import-outside-toplevel
  from asmc_jax.cli import main  # pylint: disable=import-outside-toplevel

  assert set(main.SWITCHINGS) == set(controllers.SWITCHING)
  assert set(main.INTEGRATORS) == set(integrators.INTEGRATORS)
  assert set(main.PLANTS) == set(plants.PLANTS)
  assert main.ENGINES == table.CHOICES


def test_package_import_is_lazy_and_exports_resolve():
  code = """
import sys
import asmc_jax as aj
lazy = "jax" not in sys.modules
missing = [n for n in aj.__all__ if getattr(aj, n, None) is None]
from asmc_jax import tuning  # imports the engines; aj.rollout stays the function
print(lazy, missing, aj.rollout.__module__, callable(aj.rollout))
"""
  proc = _python(code)
  assert proc.returncode == 0, proc.stderr
  assert proc.stdout.split() == ["True", "[]", "asmc_jax.engines.xla", "True"]


def test_configure_splits_the_cpu_and_caches_compilations(tmp_path):
  """A second process with the same cache loads the executable instead of compiling it."""
  code = """
import sys
import asmc_jax as aj
config = aj.configure(cache_dir=sys.argv[1], cpu_devices=3, x64=True)
import jax
import jax.numpy as jnp
hits = []
jax.monitoring.register_event_listener(
    lambda event, **kw: hits.append(event) if event.endswith("cache_hits") else None)
x = jax.jit(lambda v: jnp.sin(v) * 2.0 + 1.0)(jnp.arange(6.0))
print(config.cpu_devices, jax.device_count(), x.dtype, len(hits))
"""
  first = _python(code, str(tmp_path / "cache"))
  assert first.returncode == 0, first.stderr
  assert first.stdout.split() == ["3", "3", "float64", "0"]
  assert any((tmp_path / "cache").iterdir())
  second = _python(code, str(tmp_path / "cache"))
  assert second.returncode == 0, second.stderr
  assert second.stdout.split()[-1] != "0", second.stdout


def test_configure_rejects_bad_device_counts():
  from asmc_jax import runtime  # pylint: disable=import-outside-toplevel

  for bad in (0, -2, 1.5, True, "all"):
    with pytest.raises(ValueError, match="cpu_devices"):
      runtime.resolve_cpu_devices(bad)
  assert runtime.resolve_cpu_devices(None) is None
  assert runtime.resolve_cpu_devices(4) == 4


def test_ticker_reports_elapsed_time_and_stops_when_told():
  import io  # pylint: disable=import-outside-toplevel
  from asmc_jax.cli import progress  # pylint: disable=import-outside-toplevel

  stream, flag = io.StringIO(), []
  with progress.Ticker("compiling", stream=stream, until=lambda: bool(flag), poll_s=0.01,
                       delay_s=0.0):
    time.sleep(0.05)
    flag.append(1)
    time.sleep(0.1)
  lines = stream.getvalue().splitlines()
  assert lines[0] == "compiling ..." and len(lines) == 2, lines
  assert lines[1].startswith("compiling: ") and lines[1].endswith(" s")
  for kwargs in (dict(enabled=False), dict(delay_s=10.0)):  # off; done before the delay
    quiet = io.StringIO()
    with progress.Ticker("x", stream=quiet, poll_s=0.01, **kwargs):
      time.sleep(0.05)
    assert quiet.getvalue() == "", kwargs
  failed = io.StringIO()
  with pytest.raises(ValueError):
    with progress.Ticker("x", stream=failed, poll_s=0.01, delay_s=0.0):
      time.sleep(0.05)
      raise ValueError("bad input")
  assert failed.getvalue() == "x ...\n"  # no final line: the error message follows


# On the IRB 120's first two links (a model file beside the config): what this test checks
# of the command holds for any arm, and the run compiles about three times faster.
TINY_TUNE = """
controller = "asmc"
dtype = "float32"
robot = "two_links.xml"
[rollout]
horizon = 0.2
transient = 0.1
checkpoint_every = 0
[batch]
train = 2
validation = 2
[optimizer]
steps = 3
patience = 0
[evaluation]
paper_horizon = 1.1
"""


def test_tune_logs_every_step_and_reports_the_wall_time(tmp_path, cache_dir):
  (tmp_path / "tiny.toml").write_text(TINY_TUNE)
  shutil.copy(_two_link_model_file(), tmp_path / "two_links.xml")
  out = tmp_path / "run"
  started = time.perf_counter()
  proc = _asmc("tune", str(tmp_path / "tiny.toml"), "--out", str(out), cache_dir=cache_dir)
  elapsed = time.perf_counter() - started  # the process, start-up and exit included
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert "compiling the loss" in proc.stderr.splitlines()[0]
  assert "tuning:" in proc.stderr  # the bar
  lines = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
  assert [line["step"] for line in lines] == [1, 2, 3]
  assert {"loss", "val_loss", "grad_norm", "step_s", "wall_s", "accepted"} <= set(lines[0])
  walls = [line["wall_s"] for line in lines]
  assert walls == sorted(walls) and walls[0] > lines[0]["step_s"]
  report = json.loads((out / "report.json").read_text())
  assert report["wall_seconds"] >= report["tuning_seconds"] >= walls[-1] - walls[0]
  assert report["wall_seconds"] >= walls[-1]
  assert elapsed - 10 <= report["wall_seconds"] <= elapsed  # honest: the whole run
  last = proc.stdout.splitlines()[-1].split()
  assert last[:2] == ["wall", "time"]  # printed after report.json is written
  assert report["wall_seconds"] - 0.1 <= float(last[2]) <= report["wall_seconds"] + 30
  assert [r["step"] for r in report["history"]] == [1, 2, 3]


def test_tune_runs_the_shipped_band_config_with_cma_es(tmp_path, cache_dir):
  """tuning/asmc_band.toml (--quick) end to end with the gradient-free baseline, on the
  IRB 120's first two links (``--robot``; the six-joint tuning run is the autotune
  notebook's, the seven-joint one tests/test_robot_pipeline.py's)."""
  out = tmp_path / "cma"
  shutil.copy(_two_link_model_file(), tmp_path / "two_links.xml")
  proc = _asmc("tune", str(REPO / "tuning" / "asmc_band.toml"), "--quick", "--optimizer",
               "cmaes", "--steps", "2", "--max-seconds", "600", "--no-progress", "--out",
               str(out), "--robot", str(tmp_path / "two_links.xml"), cache_dir=cache_dir)
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert "2 CMA-ES generations" in proc.stdout and "sigma" in proc.stdout
  report = json.loads((out / "report.json").read_text())
  assert report["spec"]["optimizer"]["name"] == "cmaes"
  assert report["spec"]["optimizer"]["max_seconds"] == 600
  population = 4 + int(3 * math.log(6))  # 3 gains x 2 joints
  assert [r["rollouts"] for r in report["history"]] == [(population + 1) * 4 * k
                                                        for k in (1, 2)]
  assert 0.0 <= report["validation"]["tuned"]["in_band"] <= 1.0
  assert "in_band" in proc.stdout
  assert set(report["stress"]) == {"paper", "tuned"} and "+-25%" in proc.stdout
  metadata = json.loads((out / "gains.json").read_text())["metadata"]
  assert metadata["optimizer"] == "cmaes" and metadata["engine"] == "xla"
  assert metadata["seed"] == 0 and "jax" in metadata["versions"]
  assert metadata["rollouts_run"] == report["history"][-1]["rollouts"]
  assert metadata["spec"]["loss"]["band_weight"] == 1.0
  # Provenance without the machine's paths: files by base name and sha256.
  for record in (metadata, report):
    text = json.dumps(record)
    assert str(REPO) not in text and str(tmp_path) not in text, text[:300]


def test_tune_refuses_a_bad_optimizer_override_without_a_traceback(tmp_path, cache_dir):
  proc = _asmc("tune", str(REPO / "tuning" / "asmc_band.toml"), "--quick", "--max-seconds",
               "-1", "--out", str(tmp_path / "x"), cache_dir=cache_dir)
  assert proc.returncode == 2
  assert "optimizer.max_seconds=-1" in proc.stderr and "Traceback" not in proc.stderr


# examples/custom_sweep.py's spec at --levels 2 --horizon 1.1: compiled here (cold, so the
# ticker shows), then found in the module's compilation cache by test_examples_run.
SWEEP_TOML = """
name = "uniform_phi_cli"
[simulation]
horizon = 1.1
transient = 1.0
dtype = "float32"
[controllers]
names = ["smc", "asmc"]
[phi]
mode = "uniform"
levels = { start = 0.3, stop = 1.0, num = 2 }
[parameter_error]
mode = "scale"
levels = [0.1]
[run]
batch_size = 4
"""


def test_sweep_shows_compiling_then_the_bar(tmp_path, cache_dir):
  (tmp_path / "s.toml").write_text(SWEEP_TOML)
  proc = _asmc("sweep", str(tmp_path / "s.toml"), "--out", str(tmp_path / "s.zarr"),
               cache_dir=cache_dir)
  assert proc.returncode == 0, proc.stderr[-3000:]
  err = proc.stderr
  first = err.splitlines()[0]
  assert first == "sweep uniform_phi_cli: compiling the first chunk ...", err[:500]
  done = err.index("sweep uniform_phi_cli: compiling the first chunk: ")
  assert done < err.index("uniform_phi_cli: 100%")  # then the bar, to the end
  quiet = _asmc("sweep", str(tmp_path / "s.toml"), "--out", str(tmp_path / "q.zarr"),
                "--no-progress", cache_dir=cache_dir)
  assert quiet.returncode == 0 and "compiling" not in quiet.stderr, quiet.stderr[-2000:]


EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples")


def test_examples_run(tmp_path, cache_dir):
  env = dict(os.environ, ASMC_CACHE_DIR=str(cache_dir), MPLBACKEND="Agg")
  run = lambda name, *args: subprocess.run(
      [sys.executable, os.path.join(EXAMPLES, name), *args], capture_output=True, text=True,
      env=env, timeout=600, cwd=tmp_path)
  simulated = run("simulate.py", "--horizon", "1.2")
  assert simulated.returncode == 0, simulated.stderr[-3000:]
  assert "ASMC" in simulated.stdout and "SMC" in simulated.stdout
  store = tmp_path / "uniform.zarr"
  swept = run("custom_sweep.py", "--out", str(store), "--levels", "2", "--horizon", "1.1")
  assert swept.returncode == 0, swept.stderr[-3000:]
  assert "within 0.005" in swept.stdout
  plotted = run("plot_results.py", str(store), "--png", str(tmp_path / "u.png"))
  assert plotted.returncode == 0, plotted.stderr[-3000:]
  assert (tmp_path / "u.png").stat().st_size > 10_000

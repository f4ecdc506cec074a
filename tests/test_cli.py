"""The ``asmc`` command line: the case study end to end, and bad input at the boundary."""

import json
import os
import subprocess
import sys

import pytest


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


@pytest.mark.parametrize("args, fragment", [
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

"""Sweeps: spec validation, chunking and sharding, resume after kill -9, multi-process runs.

Every run here is 16 rollouts of 0.2 s (semi-implicit Euler, so it compiles
fast); the subprocess runs share one persistent compilation cache.
"""

import copy
import functools
import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr

import asmc_jax as aj
from asmc_jax import sweep
from asmc_jax.sweep.plan import expand
from asmc_jax.sweep.run import RUNNERS, fused_rollout
from asmc_jax.sweep.store import ZarrStore, result_layout
from asmc_jax.control.metrics import masked_mean

TINY_TOML = """
name = "tiny"

[simulation]
horizon = 0.2
transient = 0.1
integrator = "semi_implicit_euler"

[phi]
mode = "random"
samples = 8
low = 0.3
high = 1.0
seed = 3

[parameter_error]
mode = "random"
levels = [0.1]

[run]
batch_size = 6

[quick]
phi = { samples = 4 }
"""
TINY = tomllib.loads(TINY_TOML)  # 2 controllers x 8 samples = 16 rollouts; chunks of
# (1 controller, 6 samples): 4 chunks of 6, 2, 6, 2 rollouts
SUBPROCESS_TIMEOUT = 600
BATCH_SHAPE_RTOL = 1e-12


def _variant(**tables):
  """TINY with tables merged in; a table with a ``mode`` replaces the old one; None removes it."""
  spec = copy.deepcopy(TINY)
  for name, table in tables.items():
    if table is None:
      spec.pop(name, None)
    elif isinstance(table, dict) and "mode" not in table:
      spec[name] = {**spec.get(name, {}), **table}
    else:
      spec[name] = table
  return spec


# ---------------------------------------------------------------- validation


@pytest.mark.parametrize("change, fragment", [
    (dict(colour="red"), "unknown key 'colour'"),
    (dict(simulation={"horizn": 1.0}), "unknown key 'simulation.horizn'"),
    (dict(simulation={"dt": -0.001}), "simulation.dt=-0.001"),
    (dict(simulation={"dtype": "float16"}), "simulation.dtype='float16'"),
    (dict(simulation={"integrator": "euler"}), "simulation.integrator='euler'"),
    (dict(simulation={"plant": "bullet"}), "simulation.plant='bullet'"),
    (dict(simulation={"transient": 0.5}), "simulation.transient=0.5"),
    (dict(phi={"mode": "spiral"}), "phi.mode='spiral'"),
    (dict(phi={"low": 1.2}), "phi.low=1.2"),
    (dict(phi={"low": 0.9, "high": 0.5}), "phi.low=0.9"),
    (dict(phi={"samples": 0}), "phi.samples=0"),
    (dict(phi={"levels": [0.5]}), "unknown key 'phi.levels' with phi.mode = 'random'"),
    (dict(phi={"mode": "pairs", "levels": [0.5, 1.5]}), "phi.levels[1]=1.5"),
    (dict(phi={"mode": "pairs", "levels": [0.5], "joints": [1, 7]}), "phi.joints=[1, 7]"),
    (dict(phi={"mode": "cases", "labels": ["case3"]}), "phi.labels='case3'"),
    (dict(phi={"mode": "grid", "values": [[1.0]] * 5}), "phi.values="),
    (dict(controllers={"names": ["pid"]}), "controllers.pid.kind"),
    (dict(controllers={"names": ["smc"], "asmc": {"delta": 1.0}}),
     "unknown key 'controllers.asmc'"),
    (dict(controllers={"names": ["smc"], "smc": {"delta": 3.0}}), "controllers.smc.delta"),
    (dict(controllers={"names": ["smc"], "smc": {"k": 3.0, "psi0": 3.0}}), "k or psi0"),
    (dict(controllers={"names": ["smc2"], "smc2": {"kind": "smc", "delta": 3.0}}),
     "controllers.smc2.delta"),
    (dict(controllers={"asmc": {"alpha": [1.0, 2.0]}}), "controllers.asmc.alpha"),
    (dict(controllers={"asmc": {"boundary": 0.0}}), "controllers.asmc.boundary=0.0"),
    (dict(controllers={"gains_file": "/nonexistent/gains.json"}), "/nonexistent/gains.json"),
    (dict(onset={"values": [0.5]}), "onset.values[0]=0.5"),
    (dict(parameter_error={"mode": "exact"}), "parameter_error.mode='exact'"),
    (dict(parameter_error={"levels": [1.5]}), "parameter_error.levels[0]=1.5"),
    (dict(parameter_error={"fields": ["colour"]}), "parameter_error.fields=['colour']"),
    (dict(phi={"mode": "uniform", "levels": [0.5]}, parameter_error={"levels": [0.1]}),
     None),
    (dict(phi={"mode": "uniform", "levels": [0.5]},
          parameter_error={"mode": "random", "levels": [0.1], "draws": "sample"}),
     "parameter_error.draws='sample'"),
    (dict(parameter_error={"mode": "scale", "levels": [-1.0]}), "parameter_error.levels[0]=-1.0"),
    (dict(run={"batch_size": 0}), "run.batch_size=0"),
    (dict(run={"engine": "gpu"}), "run.engine='gpu'"),
    (dict(run={"engine": "fused"}, simulation={"plant": "mjx"}), "simulation.plant='jax'"),
    (dict(run={"engine": "fused"}, output={"series": True}), "output.series = false"),
    (dict(run={"engine": "fused"}), None),
    (dict(run={"engine": "auto"}, simulation={"plant": "mjx"}, output={"series": True}), None),
    (dict(output={"series": "yes"}), "output.series='yes'"),
    (dict(summary={"tolerance": -1.0}), "summary.tolerance=-1.0"),
    (dict(phi=None), "[phi] table"),
])
def test_spec_validation_names_the_bad_key(change, fragment):
  spec = _variant(**change)
  if fragment is None:
    sweep.load_spec(spec)  # a valid neighbour of the invalid ones
    return
  with pytest.raises((ValueError, FileNotFoundError)) as err:
    sweep.load_spec(spec)
  assert fragment in str(err.value)
  assert "\n" not in str(err.value)


def test_quick_and_size_overrides():
  assert sweep.load_spec(TINY, quick=True).spec["phi"]["samples"] == 4
  assert sweep.load_spec(TINY, size=5).spec["phi"]["samples"] == 5
  with pytest.raises(ValueError, match=r"no \[quick\] table"):
    sweep.load_spec(_variant(quick=None), quick=True)
  pairs = _variant(phi={"mode": "pairs", "levels": [0.5, 1.0]}, parameter_error=None)
  with pytest.raises(ValueError, match=r"size needs phi.levels as a range"):
    sweep.load_spec(pairs, size=3)
  pairs["phi"]["levels"] = {"start": 0.1, "stop": 1.0, "num": 10}
  assert sweep.load_spec(pairs, size=3).spec["phi"]["levels"] == pytest.approx([0.1, 0.55, 1.0])
  with pytest.raises(ValueError, match="cases"):
    sweep.load_spec(_variant(phi={"mode": "cases", "labels": ["normal"]}), size=3)


def test_normalised_toml_reproduces_the_spec(tmp_path):
  path = tmp_path / "tiny.toml"
  path.write_text(TINY_TOML)
  spec = sweep.load_spec(path, quick=True)
  again = sweep.load_spec(tomllib.loads(spec.toml()))
  assert again.spec == spec.spec
  assert again.hash == spec.hash
  assert sweep.load_spec(path, batch_size=2).hash == sweep.load_spec(path).hash
  assert sweep.load_spec(path, size=9).hash != sweep.load_spec(path).hash


def test_gains_file_replaces_the_paper_gains(tmp_path):
  gains_io = pytest.importorskip("asmc_jax.io.gains")
  path = tmp_path / "gains.json"
  tuned = aj.asmc_gains(alpha=12.5, delta=410.0, boundary=0.15)
  gains_io.save_gains(path, {"asmc": tuned})
  spec = sweep.load_spec(TINY, gains=str(path)).spec["controllers"]
  assert spec["asmc"]["alpha"] == [12.5] * 6
  assert spec["asmc"]["delta"] == [410.0] * 6
  assert spec["smc"]["psi0"] == [30.0] * 6  # not in the file: the paper's k
  inline = _variant(controllers={"asmc": {"delta": 100.0}})
  spec = sweep.load_spec(inline, gains=str(path)).spec["controllers"]
  assert spec["asmc"]["delta"] == [100.0] * 6 and spec["asmc"]["alpha"] == [12.5] * 6


def test_bounded_adaptive_law_in_a_sweep_spec():
  spec = _variant(controllers={"asmc": {"psi_max": 350.0}})
  plan = expand(sweep.load_spec(spec))
  np.testing.assert_array_equal(plan.coords["gain_psi_max"][1],
                                [[np.inf] * 6, [350.0] * 6])  # smc, asmc
  assert "gain_psi_max" not in expand(sweep.load_spec(TINY)).coords  # paper's: unbounded
  with pytest.raises(ValueError, match=r"controllers.asmc.psi_max.*must be >= psi0"):
    sweep.load_spec(_variant(controllers={"asmc": {"psi0": 10.0, "psi_max": 5.0}}))
  with pytest.raises(ValueError, match="controllers.smc"):
    sweep.load_spec(_variant(controllers={"smc": {"psi_max": 50.0}}))


def test_random_draws_of_a_smaller_sweep_are_a_prefix_of_a_larger_one():
  small = expand(sweep.load_spec(TINY, size=4))
  large = expand(sweep.load_spec(TINY, size=8))
  np.testing.assert_array_equal(small.coords["phi"][1], large.coords["phi"][1][:4])
  np.testing.assert_array_equal(small.coords["plant_mass"][1], large.coords["plant_mass"][1][:4])
  assert np.all((large.coords["phi"][1] >= 0.3) & (large.coords["phi"][1] <= 1.0))
  relative = large.coords["plant_mass"][1] / np.asarray(aj.irb120().mass)
  assert np.all(np.abs(relative - 1.0) <= 0.1) and np.std(relative) > 0.01


def test_pairs_grid_degrades_two_joints_only():
  spec = _variant(phi={"mode": "pairs", "levels": [0.2, 0.6], "joints": [1, 3, 5]},
                  parameter_error=None)
  plan = expand(sweep.load_spec(spec))
  assert plan.dims == ("controller", "pair", "phi_i", "phi_j")
  assert plan.shape == (2, 3, 2, 2)
  phi = plan.coords["phi"][1]
  assert list(plan.coords["pair"][1]) == ["1-3", "1-5", "3-5"]
  np.testing.assert_array_equal(phi[1, 0, 1], [0.2, 1.0, 1.0, 1.0, 0.6, 1.0])
  _, _, fault = plan.inputs(np.arange(plan.num_rollouts))
  np.testing.assert_array_equal(fault.phi[12:], phi.reshape(-1, 6))


# ---------------------------------------------------------------- in-process runs


def test_chunked_run_equals_one_big_vmap():
  spec = sweep.load_spec(TINY)
  ds = sweep.run_sweep(spec)  # 4 chunks of 6, 2, 6, 2 rollouts
  plan = expand(spec)
  plant, gains, fault = plan.inputs(np.arange(plan.num_rollouts))
  one_vmap = jax.jit(jax.vmap(functools.partial(aj.rollout, config=plan.config),
                              in_axes=(0, None, 0, 0, None)))
  expected = one_vmap(plant, plan.model, gains, fault, plan.reference).metrics
  assert ds["completed"].all()
  assert ds["max_abs_error"].dims == ("controller", "sample", "joint")
  for field in aj.Metrics._fields:
    want = np.asarray(getattr(expected, field)).reshape(ds[field].shape)
    # XLA may round differently at another batch shape (6 vs 16): last-bit differences.
    np.testing.assert_allclose(ds[field].values, want, rtol=BATCH_SHAPE_RTOL, atol=0,
                               err_msg=field)
  # Both controllers saw the same faults and plants.
  np.testing.assert_array_equal(fault.phi[:8], fault.phi[8:])
  np.testing.assert_array_equal(ds["phi"].values, fault.phi[:8])


@pytest.mark.parametrize("backend", [None, "interpret"])
def test_fused_engine_matches_the_xla_engine(monkeypatch, backend):
  """``run.engine = "fused"`` = ``"xla"``: on CPU the fused step as XLA vector code
  (the default off a GPU) and the Pallas kernel in its interpreter (CI has no GPU)."""
  spec = _variant(simulation={"horizon": 0.03, "transient": 0.01, "integrator": "rk4"},
                  phi={"samples": 3}, run={"batch_size": 4})  # 6 rollouts, chunks of 4 and 2
  expected = sweep.run_sweep(spec)
  monkeypatch.setitem(RUNNERS, "fused", functools.partial(fused_rollout, backend=backend))
  got = sweep.run_sweep(spec, engine="fused")
  assert got["completed"].all()
  for field in aj.Metrics._fields:
    np.testing.assert_allclose(got[field].values, expected[field].values, rtol=1e-12,
                               atol=0, err_msg=field)
  assert np.isfinite(got["iae"].values).all() and (got["iae"].values > 0).all()


def test_diverged_rollout_is_flagged_and_aggregates_stay_finite():
  # A plant with 1% of the nominal inertia: the nominal-model controller's torque
  # blows the discrete loop up within a few samples.
  spec = _variant(phi={"mode": "cases", "labels": ["normal"]},
                  parameter_error={"mode": "scale", "levels": [0.0, -0.99]})
  ds = sweep.run_sweep(spec)
  diverged = ds["diverged"].sel(case="normal")
  assert diverged.sel(param_error=-0.99).all()
  assert not diverged.sel(param_error=0.0).any()
  times = ds["divergence_time"].values
  assert np.isfinite(times[ds["diverged"].values]).all()
  assert np.isinf(times[~ds["diverged"].values]).all()
  for field in aj.Metrics._fields:
    if field not in ("diverged", "divergence_time"):
      assert np.isfinite(ds[field].values).all(), field
  flat = ds.stack(rollout=("controller", "param_error", "case"))
  mean = masked_mean(jnp.asarray(flat["max_abs_error"].transpose("rollout", "joint").values),
                     jnp.asarray(flat["diverged"].values))
  assert np.isfinite(np.asarray(mean)).all()
  summary = sweep.summarize(ds)
  for row in summary["controllers"].values():
    assert row["diverged"] == 1 and row["rollouts"] == 2
    # The diverged rollout's max|e| is 0 (its window was never reached); it does not count.
    assert row["within"] == 0
    for key in ("mean_max_error", "median_max_error", "p95_max_error"):
      assert np.isfinite(row[key]), key
  for label, row in summary["controllers"].items():
    kept = ~ds["diverged"].sel(controller=label)
    sel = lambda name, label=label, kept=kept: ds[name].sel(controller=label).where(kept)
    assert row["mean_chattering"] == pytest.approx(
        float(sel("tau_variation").sum("joint", min_count=1).mean(skipna=True)))
    steady = sel("steady_tau_variation").sum("joint", min_count=1)
    assert row["median_steady_chattering"] == pytest.approx(float(steady.median(skipna=True)))
    assert row["max_max_tau"] == pytest.approx(float(sel("max_abs_tau").max()))
    gains = ds.sel(controller=label)
    ratio = ds.attrs["dt"] * np.maximum(sel("final_psi_hat") / gains["gain_boundary"],
                                        gains["gain_alpha"])
    assert row["max_stability_ratio"] == pytest.approx(float(ratio.max()))
  json.dumps(summary, allow_nan=False)


def test_time_series_only_when_asked_and_decimated(tmp_path):
  ds = sweep.run_sweep(_variant(output={"series": True, "series_every": 2}),
                       out=tmp_path / "series.zarr")
  assert ds["series_error"].dims == ("controller", "sample", "time", "joint")
  np.testing.assert_allclose(ds["time"].values, np.arange(100) * 0.002, rtol=0, atol=1e-15)
  amplitude = np.asarray(aj.paper_reference().amplitude)
  want = amplitude * np.sin(np.pi * ds["time"].values)[:, None]
  np.testing.assert_allclose(ds["series_q_desired"].sel(controller="asmc", sample=0).values,
                             want, rtol=0, atol=1e-12)
  recorded = np.abs(ds["series_error"]).where(ds["time"] >= 0.1).max("time")
  assert (recorded <= ds["max_abs_error"]).all()  # every other sample of the same window
  assert (recorded > 0.5 * ds["max_abs_error"]).all()
  assert "series_error" not in result_layout(expand(sweep.load_spec(TINY)))


def test_a_different_spec_or_batch_size_into_the_same_store_is_refused(tmp_path):
  out = tmp_path / "s.zarr"
  plan = expand(sweep.load_spec(TINY))
  ZarrStore.open_or_create(out, plan, 6)
  ZarrStore.open_or_create(out, plan, 6)  # the same sweep: reopened
  other = expand(sweep.load_spec(_variant(phi={"seed": 4})))
  with pytest.raises(FileExistsError, match=r"holds a different sweep .* differs in phi.seed"):
    ZarrStore.open_or_create(out, other, 6)
  with pytest.raises(FileExistsError, match=r"--batch-size 6"):
    ZarrStore.open_or_create(out, plan, 4)
  (tmp_path / "file.txt").write_text("x")
  with pytest.raises(FileExistsError, match="not an asmc sweep store"):
    ZarrStore.open_or_create(tmp_path / "file.txt", plan, 6)
  assert not ZarrStore(str(out)).completed().any()


# ---------------------------------------------------------------- subprocess runs


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
  root = tmp_path_factory.mktemp("sweep")
  (root / "tiny.toml").write_text(TINY_TOML)
  return root


def _env(workdir, **extra):
  env = dict(os.environ, ASMC_CACHE_DIR=str(workdir / "jax_cache"), PYTHONUNBUFFERED="1")
  env.update(extra)
  return env


def _asmc(workdir, *args, env=None, timeout=SUBPROCESS_TIMEOUT):
  return subprocess.run([sys.executable, "-m", "asmc_jax.cli.main", "sweep", *args],
                        capture_output=True, text=True, env=env or _env(workdir),
                        timeout=timeout, cwd=workdir)


def run_concurrently(argvs, env, cwd):
  """Runs the commands ``argvs`` at once; asserts each exits 0; returns their (stdout, stderr)."""
  procs = [subprocess.Popen(argv, env=env, cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True) for argv in argvs]
  try:
    outputs = [p.communicate(timeout=SUBPROCESS_TIMEOUT) for p in procs]
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
  for p, (_, err) in zip(procs, outputs):
    assert p.returncode == 0, err
  return outputs


@pytest.fixture(scope="module")
def reference(workdir):
  """An uninterrupted one-process, one-device CLI run of the tiny sweep.

  One device whatever the machine's core count, so the runs compared with it
  (two processes, four devices, resumed) differ from it in their layout.
  """
  out = workdir / "reference.zarr"
  proc = _asmc(workdir, "tiny.toml", "--out", str(out), "--cpu-devices", "1", "--summary-json",
               str(workdir / "reference.json"))
  assert proc.returncode == 0, proc.stderr
  assert "rollouts/s" in proc.stdout and "robot-steps/s" in proc.stdout
  return sweep.load_results(out)


def test_cli_run_summary_and_store(reference, workdir):
  doc = json.loads((workdir / "reference.json").read_text())
  assert doc["dims"] == {"controller": 2, "sample": 8}
  assert doc["throughput"]["rollouts_run"] == 16 and doc["throughput"]["chunks_run"] == 4
  assert set(doc["summary"]["controllers"]) == {"smc", "asmc"}
  assert reference["completed"].all()
  attrs = reference.attrs
  assert attrs["asmc_jax_version"] == aj.__version__ and attrs["jax_version"] == jax.__version__
  assert json.loads(attrs["seeds"]) == {"phi": 3, "parameter_error": 0}
  assert sweep.load_spec(tomllib.loads(attrs["spec"])).hash == attrs["spec_hash"]
  assert attrs["spec_source"] == TINY_TOML


def test_resume_after_kill_loses_and_duplicates_nothing(reference, workdir):
  out = workdir / "killed.zarr"
  signal_file = workdir / "in_chunk_1"
  # Stall in the middle of committing chunk 1 (two of its arrays written), then kill -9.
  code = f"""
import pathlib, sys, time
from asmc_jax.sweep.store import ZarrStore
write = ZarrStore._write
seen = []
def stalling_write(self, name, start, stop, value):
  if start // self.batch_size == 1:
    seen.append(name)
    if len(seen) == 3:
      pathlib.Path({str(signal_file)!r}).write_text("x")
      time.sleep(600)
  write(self, name, start, stop, value)
ZarrStore._write = stalling_write
from asmc_jax.cli.main import main
sys.exit(main(["sweep", "tiny.toml", "--out", {str(out)!r}, "--no-progress"]))
"""
  proc = subprocess.Popen([sys.executable, "-c", code], env=_env(workdir), cwd=workdir,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
  try:
    deadline = time.monotonic() + SUBPROCESS_TIMEOUT
    while not signal_file.exists():
      assert proc.poll() is None, proc.communicate()[1]
      assert time.monotonic() < deadline, "the run never reached chunk 1"
      time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
  finally:
    if proc.poll() is None:
      proc.kill()
  store = ZarrStore(str(out))
  np.testing.assert_array_equal(store.completed(), [True, False, False, False])
  partial = sweep.load_results(out)
  assert int(partial["completed"].sum()) == 6
  doc_path = workdir / "resumed.json"
  resumed = _asmc(workdir, "tiny.toml", "--out", str(out), "--summary-json", str(doc_path))
  assert resumed.returncode == 0, resumed.stderr
  throughput = json.loads(doc_path.read_text())["throughput"]
  assert (throughput["chunks_skipped"], throughput["chunks_run"]) == (1, 3)
  assert throughput["rollouts_run"] == 10
  xr.testing.assert_identical(sweep.load_results(out), reference)
  assert not list(pathlib.Path(out).rglob("*.partial"))
  again = _asmc(workdir, "tiny.toml", "--out", str(out))
  assert again.returncode == 0 and "nothing to run" in again.stdout


def test_two_processes_under_jax_distributed_equal_one(reference, workdir):
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  out = workdir / "two_processes.zarr"
  doc_path = workdir / "two_processes.json"
  outputs = run_concurrently(
      [[sys.executable, "-m", "asmc_jax.cli.main", "sweep", "tiny.toml", "--out", str(out),
        "--no-progress", "--summary-json", str(doc_path), "--coordinator", f"127.0.0.1:{port}",
        "--num-processes", "2", "--process-id", str(i)] for i in range(2)],
      env=_env(workdir), cwd=workdir)
  assert "robot-steps/s" in outputs[0][0] and "robot-steps/s" not in outputs[1][0]
  throughput = json.loads(doc_path.read_text())["throughput"]
  assert throughput["processes"] == 2 and throughput["chunks_run"] == 4
  xr.testing.assert_identical(sweep.load_results(out), reference)


def test_four_devices_equal_one(reference, workdir):
  flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
  out = workdir / "four_devices.zarr"
  doc_path = workdir / "four_devices.json"
  proc = _asmc(workdir, "tiny.toml", "--out", str(out), "--no-progress", "--summary-json",
               str(doc_path), env=_env(workdir, XLA_FLAGS=flags))
  assert proc.returncode == 0, proc.stderr
  assert json.loads(doc_path.read_text())["throughput"]["devices_per_process"] == 4
  reference_doc = json.loads((workdir / "reference.json").read_text())
  assert reference_doc["throughput"]["devices_per_process"] == 1  # like against unlike
  xr.testing.assert_identical(sweep.load_results(out), reference)


def test_cli_refuses_another_spec_into_the_same_store(reference, workdir):
  proc = _asmc(workdir, "tiny.toml", "--out", str(workdir / "reference.zarr"), "--quick")
  assert proc.returncode == 2
  assert "holds a different sweep" in proc.stderr and "phi.samples" in proc.stderr
  errors = [l for l in proc.stderr.strip().splitlines() if "error" in l]
  assert len(errors) == 1 and proc.stderr.strip().splitlines()[-1] == errors[0]
  xr.testing.assert_identical(sweep.load_results(workdir / "reference.zarr"), reference)


def test_a_robot_given_in_place_of_the_specs_is_named_in_the_description():
  spec = sweep.load_spec(str(pathlib.Path(__file__).parents[1] / "sweeps" / "monte_carlo.toml"), robot="ur5e", quick=True)
  assert spec.robot.name == "ur5e"
  assert spec.spec["description"].endswith(
      "[run on robot 'ur5e' (6 joints) (robot= replacing the spec's 'irb120')]")
  own = sweep.load_spec(str(pathlib.Path(__file__).parents[1] / "sweeps" / "monte_carlo.toml"), robot="irb120", quick=True)
  assert "run on" not in own.spec["description"]


SHIPPED_SPECS = sorted((pathlib.Path(__file__).parents[1] / "sweeps").glob("*.toml"))


@pytest.mark.parametrize("path", SHIPPED_SPECS, ids=lambda p: p.name)
def test_every_shipped_sweep_spec_loads_as_written_and_quick(path):
  full = sweep.load_spec(str(path))
  quick = sweep.load_spec(str(path), quick=True)
  assert full.hash != quick.hash and expand(quick).num_rollouts < expand(full).num_rollouts

"""Sweep stores: the labelled cube in plain xarray, damage detection, concurrent writers.

Every sweep here is TINY of ``test_sweep`` (16 rollouts of 0.2 s in 4 chunks).
"""

import json
import os
import pathlib
import socket
import subprocess
import sys
import warnings

import numpy as np
import pytest
import xarray as xr

from asmc_jax import sweep
from asmc_jax.sweep.plan import expand
from asmc_jax.sweep.store import ChunkGrid, StoreDamagedError, ZarrStore

from test_sweep import TINY, TINY_TOML, _env, run_concurrently  # pylint: disable=wrong-import-order

SUBPROCESS_TIMEOUT = 600


@pytest.fixture(scope="module")
def good(tmp_path_factory):
  """A finished store and its dataset."""
  out = tmp_path_factory.mktemp("store") / "good.zarr"
  ds = sweep.run_sweep(TINY, out=out)
  return out, ds


def _copy(src: pathlib.Path, dst: pathlib.Path) -> pathlib.Path:
  subprocess.run(["cp", "-r", str(src), str(dst)], check=True)
  return dst


def _chunk_file(store: pathlib.Path, name: str, block=(0, 1, 0)) -> pathlib.Path:
  path = store / name / "c" / pathlib.Path(*map(str, block))
  assert path.is_file(), path
  return path


def test_the_store_opens_as_the_labelled_cube_in_plain_xarray(good):
  out, ds = good
  with warnings.catch_warnings():
    warnings.simplefilter("error")  # no "consolidated metadata" or other warning
    cube = xr.open_zarr(out)
  assert cube["max_abs_error"].dims == ("controller", "sample", "joint")
  assert cube["completed"].dims == ("controller", "sample")
  assert list(cube["controller"].values) == ["smc", "asmc"]
  for name in ("controller_kind", "phi", "plant_mass", "gain_alpha"):
    assert name in cube.coords, name
  for name, var in cube.data_vars.items():
    assert var.attrs.get("units") and var.attrs.get("long_name"), name
  assert cube["max_abs_error"].attrs["units"] == "rad"
  assert cube["tau_sq_integral"].attrs["units"] == "N2 m2 s"
  xr.testing.assert_identical(cube.load(), ds)
  xr.testing.assert_identical(sweep.load_results(out), ds)
  from asmc_jax.sweep.summary import per_rollout_of_store  # pylint: disable=import-outside-toplevel
  assert sweep.summarize(per_rollout_of_store(out)) == sweep.summarize(ds)
  some = sweep.load_results(out, variables=["max_abs_error", "diverged"])
  rollout_variables = [v for v in ds.data_vars if "controller" in ds[v].dims]
  assert sorted(v for v in some.data_vars if v in rollout_variables) == [
      "completed", "diverged", "max_abs_error"]
  xr.testing.assert_identical(some, ds.drop_vars(
      [v for v in rollout_variables if v not in ("completed", "diverged", "max_abs_error")]))


def test_chunk_grid_blocks_are_contiguous_and_cover_the_grid():
  for shape, batch in [((2, 8), 6), ((3, 4, 5), 7), ((2, 5, 5), 50), ((4,), 10), ((2, 3), 1)]:
    grid = ChunkGrid.of(shape, batch)
    seen = np.zeros(shape, int)
    for i in range(grid.num_chunks):
      start, stop = grid.range(i)
      assert 0 < stop - start <= batch
      block = np.zeros(shape, int)
      block[grid.slices(i)] = 1
      np.testing.assert_array_equal(np.flatnonzero(block.ravel()), np.arange(start, stop))
      seen += block
    np.testing.assert_array_equal(seen, 1)
    # Every chunk runs at the largest one's size; the suggested batch size pads nothing.
    sizes = [grid.range(i)[1] - grid.range(i)[0] for i in range(grid.num_chunks)]
    assert np.isclose(grid.padding_share(), 1 - sum(sizes) / (len(sizes) * max(sizes)))
    better = ChunkGrid.of(shape, grid.batch_without_padding())
    assert better.padding_share() == 0 and better.max_rollouts <= batch
  grid = ChunkGrid.of((2, 1000, 5000), 262_144)  # the 10^7 benchmark: 52 of 1000 draws a chunk
  assert grid.num_chunks == 40 and np.isclose(grid.padding_share(), 0.4e6 / 10.4e6)
  assert grid.batch_without_padding() == 250_000


@pytest.mark.parametrize("damage", ["delete", "flip", "truncate", "record"])
def test_damaged_store_is_refused_on_read_and_redone_on_resume(good, tmp_path, damage):
  src, ds = good
  out = _copy(src, tmp_path / "damaged.zarr")
  path = _chunk_file(out, "max_abs_error")
  if damage == "delete":
    path.unlink()
  elif damage == "flip":
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
  elif damage == "truncate":
    path.write_bytes(path.read_bytes()[:len(path.read_bytes()) // 2])
  else:
    (out / ".asmc" / "commits" / "1.json").unlink()
  if damage == "record":  # no record: the chunk is not committed; its values are not shown
    assert not ZarrStore(str(out)).completed()[1]
    got = sweep.load_results(out)
    block = (slice(0, 1), slice(6, 8))
    assert not got["completed"].values[block].any()
    assert np.isnan(got["max_abs_error"].values[block]).all()
    ok = got["completed"].values
    assert ok.sum() == 14
    np.testing.assert_array_equal(got["max_abs_error"].values[ok], ds["max_abs_error"].values[ok])
    run = sweep.execute(sweep.load_spec(TINY), out)
  else:
    with pytest.raises(StoreDamagedError,
                       match=r"chunk 1 \(rollouts 6\.\.7\): 'max_abs_error'"):
      sweep.load_results(out)
    with pytest.warns(UserWarning, match="chunk 1 is damaged"):
      run = sweep.execute(sweep.load_spec(TINY), out)
  assert run.throughput()["chunks_run"] == 1 and run.throughput()["chunks_skipped"] == 3
  xr.testing.assert_identical(sweep.load_results(out), ds)


def test_claims_of_live_writers_are_respected_and_of_gone_ones_taken_over(good, tmp_path):
  out = _copy(good[0], tmp_path / "claims.zarr")
  store = ZarrStore(str(out))
  claims = out / ".asmc" / "claims"
  host = socket.gethostname()
  (claims / "0").write_text(json.dumps({"host": host, "pid": os.getppid(), "time": 0}))
  dead = subprocess.Popen([sys.executable, "-c", "pass"])
  dead.wait()
  (claims / "1").write_text(json.dumps({"host": host, "pid": dead.pid, "time": 0}))
  assert not store.claim(0)  # the parent process (alive) holds it
  assert store.claim(1)  # its writer is gone
  assert store.claim(2)
  other = subprocess.run(  # another process cannot take chunk 2 while this one holds it
      [sys.executable, "-c", f"from asmc_jax.sweep.store import ZarrStore; "
       f"print(ZarrStore({str(out)!r}).claim(2))"],
      capture_output=True, text=True, check=True, timeout=SUBPROCESS_TIMEOUT)
  assert other.stdout.strip() == "False"
  store.release(2)
  assert not (claims / "2").exists()


def test_stale_creation_folders_are_removed(tmp_path):
  dead = subprocess.Popen([sys.executable, "-c", "pass"])
  dead.wait()
  host = socket.gethostname()
  stale = tmp_path / f".s.zarr.creating-{host}-{dead.pid}-abc"
  live = tmp_path / f".s.zarr.creating-{host}-{os.getppid()}-def"
  for folder in (stale, live):
    (folder / "x").mkdir(parents=True)
  plan = expand(sweep.load_spec(TINY))
  ZarrStore.open_or_create(tmp_path / "s.zarr", plan, 6)
  assert not stale.exists() and live.exists()


def test_two_concurrent_runs_into_one_store_split_the_chunks(good, tmp_path,
                                                            in_process_xla_flags):
  """Two `asmc sweep` processes at once: each chunk runs once, the result is identical."""
  (tmp_path / "tiny.toml").write_text(TINY_TOML)
  out = tmp_path / "shared.zarr"
  # Each commit takes 1 s, so the two runs overlap whatever their start-up times.
  code = """
import sys, time
from asmc_jax.sweep.store import ZarrStore
write = ZarrStore.write_chunk
def slow_write(self, index, values):
  time.sleep(1.0)
  write(self, index, values)
ZarrStore.write_chunk = slow_write
from asmc_jax.cli.main import main
sys.exit(main(sys.argv[1:]))
"""
  # Compiled as the fixture's in-process run was, so that the datasets compare bitwise.
  env = _env(tmp_path,
             XLA_FLAGS=f"{in_process_xla_flags} --xla_force_host_platform_device_count=1")
  run_concurrently(
      [[sys.executable, "-c", code, "sweep", "tiny.toml", "--out", str(out), "--no-progress",
        "--cpu-devices", "1", "--summary-json", str(tmp_path / f"run{i}.json")]
       for i in range(2)], env=env, cwd=tmp_path)
  runs = [json.loads((tmp_path / f"run{i}.json").read_text())["throughput"] for i in range(2)]
  assert sum(r["chunks_run"] for r in runs) == 4  # none twice
  assert all(r["chunks_run"] + r["chunks_skipped"] == 4 for r in runs)
  assert not list((out / ".asmc" / "claims").iterdir())
  got = sweep.load_results(out)
  assert got.attrs.pop("spec_source") == TINY_TOML  # the fixture's spec came from a dict
  want = good[1].copy()
  want.attrs = {k: v for k, v in want.attrs.items() if k != "spec_source"}
  xr.testing.assert_identical(got, want)

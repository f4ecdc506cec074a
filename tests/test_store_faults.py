"""Fault injection into sweep stores: no wrong number is ever returned as good.

The store is driven directly with chunks of known values (the plan of
``test_sweep.TINY``: 16 rollouts in 4 chunks; no simulation), so every case
runs in milliseconds:

* a kill at each write step of a chunk (``ZarrStore.write_hook`` raises),
* a full disk (``ENOSPC``) at each write step,
* a reader at each write step of a writer,
* a byte flipped in, the second half cut from, or the removal of each file
  of a finished store.

After each, ``load_results`` either refuses the store (``StoreDamagedError``,
naming the file or chunk) or returns, for every rollout it marks completed,
the values written, and NaN elsewhere; a resumed writer then ends with the
finished store, bit for bit.
"""

import errno
import pathlib
import shutil
import warnings

import numpy as np
import pytest
import xarray as xr

from asmc_jax import sweep
from asmc_jax.sweep.plan import expand
from asmc_jax.sweep.store import (INTEGRITY_DIR, StoreDamagedError, StoreFullError, ZarrStore,
                                  result_layout)

from test_sweep import TINY  # pylint: disable=wrong-import-order


class Killed(BaseException):
  """The writer's process ends here (no ``except Exception`` catches it)."""


@pytest.fixture(scope="module")
def plan():
  return expand(sweep.load_spec(TINY))


@pytest.fixture(scope="module")
def batch_size():
  return sweep.load_spec(TINY).batch_size


def _values(plan, store: ZarrStore, index: int) -> dict[str, np.ndarray]:
  """Chunk ``index``'s values: distinct per chunk and variable, some NaN, no fill-only."""
  start, stop = store.grid.range(index)
  rng = np.random.default_rng(index)
  values = {}
  for name, (_, trailing, dtype) in result_layout(plan).items():
    shape = (stop - start,) + trailing
    if dtype == bool:
      values[name] = rng.random(shape) < 0.5
    else:
      value = rng.standard_normal(shape).astype(dtype)
      value.ravel()[0] = np.nan
      values[name] = value
  return values


def _write_all(plan, store: ZarrStore) -> None:
  for index in range(store.grid.num_chunks):
    if not store.completed()[index]:
      store.write_chunk(index, _values(plan, store, index))


@pytest.fixture(scope="module")
def finished(plan, batch_size, tmp_path_factory):
  """A finished store of known values and its dataset."""
  out = tmp_path_factory.mktemp("faults") / "finished.zarr"
  store = ZarrStore.open_or_create(out, plan, batch_size)
  _write_all(plan, store)
  return out, sweep.load_results(out)


def _steps(store: ZarrStore) -> list[str]:
  return [f"data {name}" for name in store.rollout_variables] + ["record", "completed"]


def _check_consistent(ds: xr.Dataset, want: xr.Dataset) -> int:
  """Asserts that every completed rollout holds ``want``'s values and the rest NaN;
  returns the number of completed rollouts."""
  done = ds["completed"].values
  for name in want.data_vars:
    if name == "completed":
      continue
    got, ref = ds[name].values, want[name].values
    np.testing.assert_array_equal(got[done], ref[done], err_msg=name)
    if got.dtype.kind == "f":
      assert np.isnan(got[~done]).all(), name
  return int(done.sum())


def _resume(plan, batch_size, out) -> None:
  with warnings.catch_warnings():
    warnings.simplefilter("ignore", UserWarning)  # "rebuilt ...", "chunk i is damaged"
    store = ZarrStore.open_or_create(out, plan, batch_size)
    store.verify(repair=True)
  _write_all(plan, store)


def _fresh(plan, batch_size, tmp_path) -> ZarrStore:
  store = ZarrStore.open_or_create(tmp_path / "s.zarr", plan, batch_size)
  store.write_chunk(0, _values(plan, store, 0))
  return store


def test_a_kill_at_each_write_step_loses_at_most_that_chunk(plan, batch_size, finished,
                                                             tmp_path):
  out, want = finished
  steps = _steps(ZarrStore(str(out)))
  for k, step in enumerate(steps):
    store = ZarrStore.open_or_create(tmp_path / f"kill{k}.zarr", plan, batch_size)
    store.write_chunk(0, _values(plan, store, 0))

    def kill(at, index, step=step):
      if index == 1 and at == step:
        raise Killed(step)

    store.write_hook = kill
    with pytest.raises(Killed):
      store.write_chunk(1, _values(plan, store, 1))
    done = _check_consistent(sweep.load_results(store.path), want)
    assert done == (8 if step == "completed" else 6), step  # chunk 0 (+ 1 once recorded)
    _resume(plan, batch_size, store.path)
    xr.testing.assert_identical(sweep.load_results(store.path), want)


def test_a_full_disk_at_each_write_step_is_named_and_resumes(plan, batch_size, finished,
                                                             tmp_path):
  out, want = finished
  for k, step in enumerate(_steps(ZarrStore(str(out)))):
    store = ZarrStore.open_or_create(tmp_path / f"full{k}.zarr", plan, batch_size)
    store.write_chunk(0, _values(plan, store, 0))

    def fill(at, index, step=step):
      if index == 1 and at == step:
        raise OSError(errno.ENOSPC, "No space left on device")

    store.write_hook = fill
    with pytest.raises(StoreFullError, match=r"writing chunk 1 \(rollouts 6\.\.7\); [12] of 4 "
                                             r"chunks are committed and kept"):
      store.write_chunk(1, _values(plan, store, 1))
    _check_consistent(sweep.load_results(store.path), want)
    _resume(plan, batch_size, store.path)
    xr.testing.assert_identical(sweep.load_results(store.path), want)


def test_a_reader_at_each_write_step_sees_only_committed_chunks(plan, batch_size, finished,
                                                               tmp_path):
  out, want = finished
  store = ZarrStore.open_or_create(tmp_path / "read.zarr", plan, batch_size)
  seen = []

  def read(step, index):
    ds = sweep.load_results(store.path)  # never StoreDamagedError
    seen.append((step, index, _check_consistent(ds, want)))
    assert store.progress()["chunks_committed"] == index + (step == "completed")

  store.write_hook = read
  _write_all(plan, store)
  assert len(seen) == 4 * len(_steps(store))
  assert [n for step, _, n in seen if step == "completed"] == [6, 8, 14, 16]
  xr.testing.assert_identical(sweep.load_results(store.path), want)


def _damage(path: pathlib.Path, how: str) -> None:
  if how == "delete":
    path.unlink()
    return
  data = bytearray(path.read_bytes())
  if how == "flip":
    data[len(data) // 2] ^= 0xFF
  else:  # a torn write: the file's second half never reached the disk
    del data[len(data) // 2:]
  path.write_bytes(bytes(data))


def _files(root: pathlib.Path) -> list[str]:
  return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


def _kind(rel: str, store: ZarrStore) -> str:
  """The kind of a store file: root/record/manifest, or (coordinate|variable|completed,
  metadata|chunk)."""
  parts = rel.split("/")
  if len(parts) == 1 or parts[0] == INTEGRITY_DIR:
    return parts[-1] if parts[-1] == "manifest.json" else parts[0] if len(parts) == 1 else "record"
  role = ("completed" if parts[0] == "completed" else
          "variable" if parts[0] in store.rollout_variables else "coordinate")
  return f"{role} {'metadata' if parts[-1] == 'zarr.json' else 'chunk'}"


def _one_of_each_kind(files: list[str], store: ZarrStore) -> list[str]:
  first = {}
  for rel in files:
    first.setdefault(_kind(rel, store), rel)
  return sorted(first.values())


@pytest.mark.parametrize("how", ["flip", "truncate", "delete"])
def test_each_file_damaged_is_refused_or_harmless_and_a_resume_repairs_it(
    plan, batch_size, finished, tmp_path, how):
  """Every file with a flipped byte; one file of each kind torn or deleted. A resume
  repairs one damaged file of each kind (a resume runs chunks: every file would take
  minutes of CPU, and the files of one kind are repaired by one code path)."""
  out, want = finished
  files = _files(out)
  assert f"{INTEGRITY_DIR}/manifest.json" in files and len(files) > 50
  resumed = _one_of_each_kind(files, ZarrStore(str(out)))
  assert len(resumed) == 9, resumed
  if how != "flip":
    files = resumed
  outcomes = {"refused": 0, "unaffected": 0, "unverified chunk left out": 0}
  for k, rel in enumerate(files):
    copy = tmp_path / f"{k}.zarr"
    shutil.copytree(out, copy)
    if how == "truncate" and (copy / rel).stat().st_size < 2:
      continue
    _damage(copy / rel, how)
    try:
      ds = sweep.load_results(copy)
    except StoreDamagedError as err:
      assert str(copy) in str(err) and "is damaged" in str(err), rel
      outcomes["refused"] += 1
    else:  # any other exception fails the test
      done = _check_consistent(ds, want)
      outcomes["unaffected" if done == 16 else "unverified chunk left out"] += 1
    if rel in resumed:
      _resume(plan, batch_size, copy)
      xr.testing.assert_identical(sweep.load_results(copy), want)
  print(how, outcomes)
  # A damaged data, metadata, coordinate or record file is always noticed; only the
  # files no reader trusts (``completed``, derived from the records) may go unnoticed,
  # and a deleted record leaves its chunk out.
  unnoticed = outcomes["unaffected"] + outcomes["unverified chunk left out"]
  assert unnoticed == sum(rel.startswith("completed/c/") for rel in files) + sum(
      rel.startswith(f"{INTEGRITY_DIR}/commits/") for rel in files if how == "delete")
  assert outcomes["unverified chunk left out"] == sum(
      rel.startswith(f"{INTEGRITY_DIR}/commits/") for rel in files if how == "delete")


def test_a_sweep_that_does_not_fit_the_disk_is_refused_up_front(tmp_path, monkeypatch):
  monkeypatch.setattr("asmc_jax.sweep.size.shutil.disk_usage",
                      lambda _: shutil._ntuple_diskusage(10**9, 10**9 - 1000, 1000))
  out = tmp_path / "nospace.zarr"
  with pytest.raises(ValueError, match=r"needs up to .* GiB more .* has 9\.31e-07 GiB free"):
    sweep.run_sweep(TINY, out=out)
  assert not out.exists() and not list(tmp_path.iterdir())
  with pytest.raises(ValueError, match="needs up to"):
    sweep.run_sweep(TINY, out=out, batch_size=4)  # also before anything compiles


def test_the_cli_reports_a_full_disk_and_a_rerun_finishes(tmp_path, monkeypatch, capsys):
  from asmc_jax.cli.main import main  # pylint: disable=import-outside-toplevel
  (tmp_path / "tiny.toml").write_text(__import__("test_sweep").TINY_TOML)
  out = tmp_path / "full.zarr"
  write = ZarrStore._write_chunk

  def full_at_chunk_2(self, index, values):
    if index == 2:
      raise OSError(errno.ENOSPC, "No space left on device")
    write(self, index, values)

  monkeypatch.chdir(tmp_path)
  monkeypatch.setattr(ZarrStore, "_write_chunk", full_at_chunk_2)
  args = ["sweep", "tiny.toml", "--out", str(out), "--no-progress", "--cpu-devices", "1"]
  assert main(args) == 1
  err = capsys.readouterr().err
  assert "no space left on the disk" in err and "chunk 2" in err and "Traceback" not in err
  assert sweep.store_progress(out)["chunks_committed"] == 2
  monkeypatch.setattr(ZarrStore, "_write_chunk", write)
  assert main(args + ["--summary-json", str(tmp_path / "s.json")]) == 0
  assert sweep.store_progress(out)["chunks_committed"] == 4
  capsys.readouterr()
  assert main(args + ["--dry-run"]) == 0
  said = capsys.readouterr().out
  assert f"store {out}: 4 of 4 chunks committed (16 of 16 rollouts), 0 being run" in said
  assert "padding: 33.3% of the computed rollouts (every chunk runs at 6); --batch-size 4" in said

"""Sweep results on disk: a zarr store committed chunk by chunk, and resumed.

Layout of a store (zarr v3, one folder, safe to ``tar``):

* per-rollout arrays, dims ``("rollout", ...)``: the fields of
  ``asmc_jax.metrics.Metrics`` and, if the spec asks, the time series
  (``series_<field>``, dims ``("rollout", "time", "joint")``); zarr chunks of
  ``batch_size`` rollouts, so each sweep chunk owns whole zarr chunks;
* coordinate arrays with their own dims (``controller``, ``phi``, ...),
  written once when the store is created;
* ``completed_chunks``: (num_chunks,) bool, one zarr chunk per sweep chunk;
* attributes: the normalised spec (TOML text), its source text, its hash,
  ``asmc_jax`` and ``jax`` versions, seeds, the sweep's dims and shape.

Commit protocol: a chunk's arrays are written first (zarr writes each chunk
file to a temporary name and renames it), then its ``completed_chunks`` entry.
A process killed mid-chunk leaves that entry False, so a rerun redoes exactly
that chunk; every process writes only the chunks it owns, so several processes
share one store without locks. A store is created in a temporary folder and
renamed into place, so it exists either whole or not at all.

``load_results`` reads a store back as the labelled N-D ``xarray.Dataset``
(the sweep's dims; see ``asmc_jax.sweep_plan``).
"""

import importlib
import json
import math
import os
import pathlib
import shutil
import uuid
import warnings
import numpy as np
import xarray as xr
import zarr

from asmc_jax import sweep_spec
from asmc_jax.metrics import Metrics
from asmc_jax.rollout import Series

STORE_FORMAT = "asmc-jax-sweep-store/1"
COMPLETED = "completed_chunks"
SERIES_FIELDS = tuple(f for f in Series._fields if f != "t")


def _dims(name: str, shape: tuple) -> tuple[str, ...]:
  """Dims of a result leaf's axes: a last axis of length n is ``joint``."""
  dims = [f"{name}_axis{k}" for k in range(len(shape))]
  if shape and shape[-1] == sweep_spec.NUM_JOINTS:
    dims[-1] = "joint"
  return tuple(dims)


def result_layout(plan) -> dict[str, tuple[tuple[str, ...], tuple[int, ...], np.dtype]]:
  """name -> (trailing dims, trailing shape, dtype) of each per-rollout array.

  The names are the fields of ``Metrics`` and, with time series, ``series_``
  and the fields of ``Series`` but ``t`` (dims ``time``, ``joint``).
  """
  result = plan.result_shapes
  layout = {}
  for field in Metrics._fields:
    leaf = getattr(result.metrics, field)
    layout[field] = (_dims(field, leaf.shape), leaf.shape, np.dtype(leaf.dtype))
  if result.series is not None:
    for field in SERIES_FIELDS:
      leaf = getattr(result.series, field)
      layout[f"series_{field}"] = (("time",) + _dims(field, leaf.shape[1:]), leaf.shape,
                                   np.dtype(leaf.dtype))
  return layout


def chunk_values(result, layout) -> dict[str, np.ndarray]:
  """The arrays of a ``RolloutResult`` (host, batched) keyed as in ``result_layout``."""
  values = {f: np.asarray(getattr(result.metrics, f)) for f in Metrics._fields}
  if result.series is not None:
    for f in SERIES_FIELDS:
      values[f"series_{f}"] = np.asarray(getattr(result.series, f))
  return {k: values[k] for k in layout}


def metadata(plan, batch_size: int) -> dict:
  """Attributes of a store (the same for every run of the same sweep)."""
  spec = plan.spec
  return {
      "format": STORE_FORMAT,
      "name": spec.name,
      "description": spec.spec["description"],
      "spec": spec.toml(),
      "spec_source": spec.source,
      "spec_hash": spec.hash,
      "spec_normalised": json.dumps(spec.spec, sort_keys=True),
      "asmc_jax_version": _version("asmc_jax"),
      "jax_version": _version("jax"),
      "seeds": json.dumps(spec.seeds(), sort_keys=True),
      "sweep_dims": list(plan.dims),
      "sweep_shape": [int(s) for s in plan.shape],
      "num_rollouts": plan.num_rollouts,
      "batch_size": int(batch_size),
      "num_chunks": num_chunks(plan.num_rollouts, batch_size),
      "num_steps": plan.num_steps,
      "dt": plan.config.dt,
      "dtype": str(np.dtype(plan.dtype)),
      "tolerance": spec.spec["summary"]["tolerance"],
  }


def num_chunks(num_rollouts: int, batch_size: int) -> int:
  return max(1, math.ceil(num_rollouts / batch_size))


def chunk_range(index: int, num_rollouts: int, batch_size: int) -> tuple[int, int]:
  start = index * batch_size
  return start, min(start + batch_size, num_rollouts)


def _fill(dtype: np.dtype):
  return False if dtype == bool else np.nan


class MemoryStore:
  """Results kept in memory: the store of ``run_sweep(out=None)``."""

  def __init__(self, plan, batch_size: int):
    self.attrs = metadata(plan, batch_size)
    self.coords = {k: (dims, np.asarray(v)) for k, (dims, v) in plan.coords.items()}
    self.layout = result_layout(plan)
    n = plan.num_rollouts
    self.arrays = {k: np.full((n,) + shape, _fill(dtype), dtype)
                   for k, (_, shape, dtype) in self.layout.items()}
    self._completed = np.zeros(self.attrs["num_chunks"], bool)

  @property
  def batch_size(self) -> int:
    return self.attrs["batch_size"]

  def completed(self) -> np.ndarray:
    return self._completed.copy()

  def write_chunk(self, index: int, values: dict[str, np.ndarray]) -> None:
    start, stop = chunk_range(index, self.attrs["num_rollouts"], self.batch_size)
    for name, value in values.items():
      self.arrays[name][start:stop] = value
    self._completed[index] = True

  def dataset(self) -> xr.Dataset:
    return _dataset(self.attrs, self.coords,
                    {k: (self.layout[k][0], v) for k, v in self.arrays.items()},
                    self._completed)


class ZarrStore:
  """A sweep's zarr store; see the module docstring."""

  def __init__(self, path: str):
    self.path = str(path)
    self.attrs = _read_attrs(pathlib.Path(path))
    self.group = zarr.open_group(self.path, mode="r+")
    self.rollout_variables = list(self.attrs["rollout_variables"])

  @property
  def batch_size(self) -> int:
    return self.attrs["batch_size"]

  @classmethod
  def open_or_create(cls, path, plan, batch_size: int) -> "ZarrStore":
    """Opens the store of this sweep at ``path``, creating it if absent.

    Raises:
      FileExistsError: ``path`` holds something else, or another sweep (its
        spec hash differs), or the same sweep in chunks of another batch size.
    """
    path = pathlib.Path(path)
    if not path.exists():
      _create(path, plan, batch_size)
    store = cls(str(path))
    store.check_matches(plan, batch_size)
    return store

  def check_matches(self, plan, batch_size: int) -> None:
    attrs = self.attrs
    if attrs["spec_hash"] != plan.spec.hash:
      stored = json.loads(attrs["spec_normalised"])
      excluded = sweep_spec.IDENTITY_EXCLUDED
      changed = sweep_spec.differences(
          {k: v for k, v in stored.items() if k not in excluded},
          {k: v for k, v in plan.spec.spec.items() if k not in excluded})
      raise FileExistsError(
          f"{self.path} holds a different sweep ({attrs['name']!r}, spec hash "
          f"{attrs['spec_hash'][:12]}); this spec hashes to {plan.spec.hash[:12]} and differs "
          f"in {', '.join(changed) or 'its content'}. Use another --out, or remove "
          f"{self.path} to start over")
    if attrs["batch_size"] != batch_size:
      raise FileExistsError(
          f"{self.path} was written in chunks of batch_size={attrs['batch_size']}, not "
          f"{batch_size}; rerun with --batch-size {attrs['batch_size']} to resume, or use "
          "another --out")
    layout = result_layout(plan)
    if list(layout) != self.rollout_variables or any(
        tuple(self.group[k].shape[1:]) != layout[k][1] for k in layout):
      raise FileExistsError(
          f"{self.path} was written by asmc_jax {attrs['asmc_jax_version']} with other "
          f"result fields ({', '.join(self.rollout_variables)}); use another --out")
    versions = {"asmc_jax": (attrs["asmc_jax_version"], _version("asmc_jax")),
                "jax": (attrs["jax_version"], _version("jax"))}
    for name, (stored, current) in versions.items():
      if stored != current:
        warnings.warn(f"{self.path} was started with {name} {stored}; resuming with "
                      f"{current} may change the last bits of the new chunks' results")

  def completed(self) -> np.ndarray:
    return np.asarray(self.group[COMPLETED][...], bool)

  def write_chunk(self, index: int, values: dict[str, np.ndarray]) -> None:
    """Writes chunk ``index`` of every array, then marks it completed."""
    start, stop = chunk_range(index, self.attrs["num_rollouts"], self.batch_size)
    for name in self.rollout_variables:
      self._write(name, start, stop, values[name])
    self.group[COMPLETED][index] = True

  def _write(self, name: str, start: int, stop: int, value: np.ndarray) -> None:
    self.group[name][start:stop] = value

  def remove_partial_files(self) -> None:
    """Deletes temporary files left by a killed writer (call when no one writes)."""
    for root, _, files in os.walk(self.path):
      for name in files:
        if name.endswith(".partial"):
          os.unlink(os.path.join(root, name))

  def dataset(self) -> xr.Dataset:
    return load_results(self.path)


def _create(path: pathlib.Path, plan, batch_size: int) -> None:
  """Builds the store in a temporary folder and renames it to ``path``."""
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.parent / f".{path.name}.creating-{uuid.uuid4().hex}"
  attrs = metadata(plan, batch_size)
  layout = result_layout(plan)
  try:
    group = zarr.open_group(str(tmp), mode="w-")
    for name, (dims, value) in plan.coords.items():
      value = np.asarray(value)
      dtype = str if value.dtype.kind in "US" else value.dtype
      array = group.create_array(name, shape=value.shape, dtype=dtype,
                                 dimension_names=dims, chunks=value.shape,
                                 fill_value=_coord_fill(value.dtype))
      array[...] = value
    n = plan.num_rollouts
    for name, (dims, shape, dtype) in layout.items():
      group.create_array(name, shape=(n,) + shape, dtype=dtype,
                         chunks=(min(batch_size, n),) + shape,
                         dimension_names=("rollout",) + dims, fill_value=_fill(dtype))
    group.create_array(COMPLETED, shape=(attrs["num_chunks"],), dtype=bool, chunks=(1,),
                       dimension_names=("chunk",), fill_value=False)
    group.attrs.update({**attrs, "rollout_variables": list(layout),
                        "coordinate_variables": list(plan.coords)})
    try:
      os.rename(tmp, path)
    except OSError:
      if not path.exists():
        raise
      # Another process created it first; ours is discarded.
  finally:
    if tmp.exists():
      shutil.rmtree(tmp, ignore_errors=True)


def _version(module: str) -> str:
  return importlib.import_module(module).__version__


def _read_attrs(path: pathlib.Path) -> dict:
  """The attributes of the sweep store at ``path``."""
  try:
    attrs = dict(zarr.open_group(str(path), mode="r").attrs)
  except Exception:  # pylint: disable=broad-except
    attrs = {}
  if attrs.get("format") != STORE_FORMAT:
    raise FileExistsError(f"{path} exists and is not an asmc sweep store; "
                          "choose another --out or remove it")
  return attrs


def _coord_fill(dtype: np.dtype):
  if dtype.kind in "US":
    return ""
  if dtype.kind == "b":
    return False
  return 0


def _dataset(attrs: dict, coords: dict, variables: dict, completed_chunks: np.ndarray
             ) -> xr.Dataset:
  """The labelled N-D dataset from flat per-rollout arrays."""
  dims = tuple(attrs["sweep_dims"])
  shape = tuple(attrs["sweep_shape"])
  n = attrs["num_rollouts"]
  data = {}
  for name, (trailing, value) in variables.items():
    data[name] = (dims + tuple(trailing), value.reshape(shape + value.shape[1:]))
  completed = np.repeat(completed_chunks, attrs["batch_size"])[:n].reshape(shape)
  data["completed"] = (dims, completed)
  keep = ("format", "name", "description", "spec", "spec_source", "spec_hash",
          "asmc_jax_version", "jax_version", "seeds", "num_rollouts", "batch_size",
          "num_steps", "dt", "dtype", "tolerance")
  out_coords = {k: (d, _as_str(v)) for k, (d, v) in coords.items()}
  return xr.Dataset(data, coords=out_coords, attrs={k: attrs[k] for k in keep})


def _as_str(value: np.ndarray) -> np.ndarray:
  value = np.asarray(value)
  if value.dtype.kind in "OUT" or value.dtype.name.startswith("StringDType"):
    return np.array(value.tolist(), dtype=str)
  return value


def load_results(path) -> xr.Dataset:
  """A sweep's results as a labelled ``xarray.Dataset``.

  Dims are the sweep's axes (e.g. ``controller``, ``sample``, ``joint``);
  variables are the ``Metrics`` fields, ``series_*`` if stored, and
  ``completed`` (False where a chunk has not finished; its values are NaN).

  Raises:
    FileNotFoundError: no such path; FileExistsError: not a sweep store.
  """
  path = pathlib.Path(path)
  if not path.exists():
    raise FileNotFoundError(f"sweep results {str(path)!r} do not exist")
  attrs = _read_attrs(path)
  group = zarr.open_group(str(path), mode="r")
  coords = {}
  for name in attrs["coordinate_variables"]:
    array = group[name]
    coords[name] = (tuple(array.metadata.dimension_names or ()), np.asarray(array[...]))
  variables = {}
  for name in attrs["rollout_variables"]:
    array = group[name]
    variables[name] = (tuple(array.metadata.dimension_names[1:]), np.asarray(array[...]))
  return _dataset(attrs, coords, variables, np.asarray(group[COMPLETED][...], bool))


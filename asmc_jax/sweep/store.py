"""Sweep results on disk: a zarr store that is the labelled cube, committed chunk by chunk.

A store is one folder (zarr v3, consolidated metadata, safe to ``tar``) that
``xr.open_zarr(path)`` opens as the sweep's labelled N-D dataset:

* result variables with the sweep's dims (``controller``, ``sample``, ...,
  see ``asmc_jax.sweep.plan``) and their own trailing dims (``joint``, n
  entries for the robot's n joints; ``time, joint`` for the time series
  ``series_<field>``), each with CF-style ``units`` and ``long_name`` attributes;
* ``completed``: bool over the sweep's dims, False where a chunk has not been
  committed (its values are NaN);
* coordinates (the dims' labels, the gains, phi and plant parameters of every
  point), written once when the store is created;
* attributes: the normalised spec (TOML text), its source text, its hash,
  ``asmc_jax`` and ``jax`` versions, seeds, the sweep's dims and shape, the
  robot (``robot``: its name, ``robot_sha256``: of its model file, "" for the
  irb120; ``num_joints``). A store of one robot is never resumed with another.

Chunks: a sweep chunk is a block of the grid (``ChunkGrid``): whole trailing
dims and a run of the first dim that does not fit, at most ``batch_size``
rollouts, a contiguous range of flat rollout indices. Every variable's zarr
chunks are exactly those blocks, so each sweep chunk owns whole zarr chunks
and writers never share a file.

Integrity (folder ``.asmc`` inside the store, ignored by zarr and xarray):

* ``manifest.json``: a sha256 of every file the store was created with (the
  attributes and metadata ``zarr.json`` files, the coordinates' chunk files),
  none of which changes afterwards. Every open checks it and names the file
  (and so the variable and chunk) that no longer matches; a resumed run
  rebuilds those files from the spec where it writes them byte for byte and
  refuses the store where it does not.
* ``commits/<i>.json``: the commit record of chunk i, a sha256 of each
  variable's values in the chunk. Commit protocol: the chunk's arrays are
  written (zarr writes each file to a temporary name and renames it), then
  the record (renamed into place), then its ``completed`` entries. A process
  killed mid-chunk leaves no record, so a rerun redoes exactly that chunk.
  The records are the truth: ``load_results`` returns the values of the
  chunks with a record that their values match (a snapshot: chunks committed
  while it reads are left out), NaN and ``completed = False`` elsewhere, and
  refuses a damaged store (a chunk file deleted, truncated, torn or with
  flipped bytes, a record unreadable) naming the chunk and variable; a reader
  beside a writer never sees values that are not committed. A resumed run
  (``verify``) redoes damaged chunks and sets ``completed`` from the records.
* ``claims/<i>``: a chunk being run, created with ``O_EXCL`` (one winner) and
  removed after its commit, so concurrent ``asmc sweep`` runs into one store
  split the chunks between them instead of both running each one. A claim
  whose process is gone (same host: its pid no longer runs; another host: not
  refreshed for ``CLAIM_STALE_S``) is taken over.

A full disk while a chunk is written raises ``StoreFullError`` (an
``OSError``) naming the chunk; the committed chunks are kept and a rerun
resumes. ``asmc_jax.sweep.size.check_disk`` refuses a sweep up front when its
estimate does not fit the free space.

A store is created in a temporary folder (``.<name>.creating-<host>-<pid>-*``)
and renamed into place, so it exists either whole or not at all; temporary
folders of creators that are gone are removed.
"""

import errno
import hashlib
import importlib
import json
import math
import os
import pathlib
import re
import shutil
import socket
import tempfile
import time
import uuid
import warnings
from typing import Callable, NamedTuple, Optional

import numpy as np
import xarray as xr
import zarr

from asmc_jax.control.metrics import Metrics
from asmc_jax.engines.config import Series
from asmc_jax.sweep.spec import differences, identity

STORE_FORMAT = "asmc-jax-sweep-store/4"
COMPLETED = "completed"
SERIES_FIELDS = tuple(f for f in Series._fields if f != "t")
INTEGRITY_DIR = ".asmc"
MANIFEST = f"{INTEGRITY_DIR}/manifest.json"
CLAIM_STALE_S = 3600.0  # a claim of another host not refreshed for this long is stale
CLAIM_POLL_S = 0.5  # how often a run waiting for another writer's chunks looks again
_BREAK_STALE_S = 60.0

# CF-style (units, long_name) of every variable; "1" is dimensionless.
ATTRS = {
    "max_abs_error": ("rad", "max |e| for t >= transient"),
    "rms_error": ("rad", "RMS of e for t >= transient"),
    "iae": ("rad s", "integral of |e| dt over the horizon"),
    "max_abs_tau": ("N m", "max |tau_c| over the horizon"),
    "tau_variation": ("N m", "total variation of tau_c (chattering)"),
    "final_psi_hat": ("rad s-2", "adaptive switching gain psi_hat at the end"),
    "diverged": ("1", "the rollout left the finite, bounded region"),
    "divergence_time": ("s", "time of divergence (inf: never)"),
    "ise": ("rad2 s", "integral of e^2 dt over the horizon"),
    "tau_sq_integral": ("N2 m2 s", "integral of tau_c^2 dt over the horizon"),
    "soft_max_error": ("rad", "smooth max |e| for t >= transient (power mean)"),
    "steady_tau_variation": ("N m", "total variation of tau_c for t >= transient"),
    "time_saturated": ("s", "time the drive clipped the command at its torque limit"),
    "series_q": ("rad", "joint angle q"),
    "series_qd": ("rad s-1", "joint rate q'"),
    "series_q_desired": ("rad", "desired joint angle q_d"),
    "series_error": ("rad", "tracking error e = q_d - q"),
    "series_surface": ("rad s-1", "sliding surface s = alpha e + e'"),
    "series_tau_c": ("N m", "control torque tau_c"),
    "series_tau_a": ("N m", "actuator torque tau_a = phi tau_c"),
    "series_psi_hat": ("rad s-2", "adaptive switching gain psi_hat"),
    COMPLETED: ("1", "the rollout's chunk was committed"),
    "controller": (None, "controller label"),
    "controller_kind": (None, "controller kind (smc or asmc)"),
    "gain_alpha": ("s-1", "sliding surface slope alpha, eq. (6)"),
    "gain_boundary": ("rad s-1", "boundary layer width a, eq. (27)"),
    "gain_psi0": ("rad s-2", "switching gain at t = 0 (k or psi_hat(0))"),
    "gain_delta": ("s-2", "adaptation speed delta, eq. (11)"),
    "gain_psi_max": ("rad s-2", "bound on psi_hat of the projected eq. (11) (inf: none)"),
    "joint": ("1", "joint number"),
    "joint_name": (None, "joint name in the model file"),
    "onset": ("s", "fault onset time"),
    "param_error": ("1", "relative plant parameter error"),
    "draw": ("1", "plant draw index"),
    "sample": ("1", "random sample index"),
    "phi": ("1", "torque degradation coefficients phi, eq. (2)"),
    "pair": (None, "degraded joint pair"),
    "joint_i": ("1", "first joint of the pair"),
    "joint_j": ("1", "second joint of the pair"),
    "phi_i": ("1", "phi of the pair's first joint"),
    "phi_j": ("1", "phi of the pair's second joint"),
    "phi_level": ("1", "phi of every joint"),
    "case": (None, "fault case"),
    "time": ("s", "time t_k of the stored sample"),
    "plant_mass": ("kg", "plant link masses"),
    "plant_com": ("m", "plant link centroids"),
    "plant_inertia": ("kg m2", "plant link inertia tensors about the centroid"),
    "plant_dh_d": ("m", "plant DH offsets d"),
    "plant_dh_a": ("m", "plant DH lengths a"),
    "plant_translation": ("m", "plant joint frame origins in the parent joint frame"),
    "plant_tool_translation": ("m", "plant tool frame origin in the last joint frame"),
}
_PHI_JOINT = re.compile(r"phi_([1-9][0-9]*)")


def variable_attrs(name: str) -> dict:
  """``units`` and ``long_name`` of a store variable (a generic long name if unknown)."""
  joint = _PHI_JOINT.fullmatch(name)
  if joint:
    units, long_name = "1", f"phi of joint {joint.group(1)}"
  else:
    units, long_name = ATTRS.get(name, (None, name.replace("_", " ")))
  return {"long_name": long_name, **({"units": units} if units is not None else {})}


# ---------------------------------------------------------------- chunk grid


def chunk_shape(shape: tuple, batch_size: int, leading_ones: int = 0) -> tuple[int, ...]:
  """The block of the sweep grid of each chunk: whole trailing dims, then a run of
  the first dim that does not fit whole, ones before it; at most ``batch_size`` points.
  The first ``leading_ones`` dims are one per chunk whatever the batch size (dims that
  set the compiled program: a chunk holds one value of each)."""
  chunks = [1] * len(shape)
  rest = 1
  for k in range(len(shape) - 1, leading_ones - 1, -1):
    if shape[k] * rest <= batch_size:
      chunks[k] = shape[k]
      rest *= shape[k]
    else:
      chunks[k] = max(1, batch_size // rest)
      break
  return tuple(chunks)


class ChunkGrid(NamedTuple):
  """The sweep grid ``shape`` cut into blocks of ``chunks`` (C order of blocks)."""

  shape: tuple
  chunks: tuple

  @classmethod
  def of(cls, shape, batch_size: int, leading_ones: int = 0) -> "ChunkGrid":
    shape = tuple(int(s) for s in shape)
    return cls(shape, chunk_shape(shape, batch_size, leading_ones))

  @property
  def blocks(self) -> tuple[int, ...]:
    return tuple(-(-s // c) for s, c in zip(self.shape, self.chunks))

  @property
  def num_chunks(self) -> int:
    return max(1, math.prod(self.blocks))

  @property
  def num_rollouts(self) -> int:
    return math.prod(self.shape)

  @property
  def max_rollouts(self) -> int:
    """Rollouts of the largest chunk."""
    return min(math.prod(self.chunks), self.num_rollouts)

  def padding_share(self, num_devices: int = 1) -> float:
    """The share of the rollouts a sweep computes that are padding: every chunk runs
    at the largest chunk's size (rounded up to a multiple of ``num_devices``)."""
    padded = -(-self.max_rollouts // num_devices) * num_devices
    return 1.0 - self.num_rollouts / (self.num_chunks * padded)

  def batch_without_padding(self) -> int:
    """The largest batch size up to this grid's whose chunks are all of one size."""
    rest, k = 1, len(self.shape) - 1
    while k >= 0 and self.chunks[k] == self.shape[k]:
      rest *= self.shape[k]
      k -= 1
    if k < 0:
      return rest
    run = max(c for c in range(1, self.chunks[k] + 1) if self.shape[k] % c == 0)
    return run * rest

  def slices(self, index: int) -> tuple[slice, ...]:
    """The N-D block of chunk ``index``."""
    block = np.unravel_index(index, self.blocks) if self.shape else ()
    return tuple(slice(b * c, min((b + 1) * c, s))
                 for b, c, s in zip(block, self.chunks, self.shape))

  def range(self, index: int) -> tuple[int, int]:
    """[start, stop) of the chunk's flat (C order) rollout indices (a contiguous run)."""
    slices = self.slices(index)
    first = [s.start for s in slices]
    last = [s.stop - 1 for s in slices]
    if not self.shape:
      return 0, 1
    return (int(np.ravel_multi_index(first, self.shape)),
            int(np.ravel_multi_index(last, self.shape)) + 1)


# ---------------------------------------------------------------- layout


def _dims(name: str, shape: tuple, num_joints: int) -> tuple[str, ...]:
  """Dims of a result leaf's axes: a last axis of length n is ``joint``."""
  dims = [f"{name}_axis{k}" for k in range(len(shape))]
  if shape and shape[-1] == num_joints:
    dims[-1] = "joint"
  return tuple(dims)


def result_layout(plan) -> dict[str, tuple[tuple[str, ...], tuple[int, ...], np.dtype]]:
  """name -> (trailing dims, trailing shape, dtype) of each per-rollout array.

  The names are the fields of ``Metrics`` and, with time series, ``series_``
  and the fields of ``Series`` but ``t`` (dims ``time``, ``joint``).
  """
  result = plan.result_shapes
  n = plan.num_joints
  layout = {}
  for field in Metrics._fields:
    leaf = getattr(result.metrics, field)
    layout[field] = (_dims(field, leaf.shape, n), leaf.shape, np.dtype(leaf.dtype))
  if result.series is not None:
    for field in SERIES_FIELDS:
      leaf = getattr(result.series, field)
      layout[f"series_{field}"] = (("time",) + _dims(field, leaf.shape[1:], n), leaf.shape,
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
  grid = plan.grid(batch_size)
  return {
      "format": STORE_FORMAT,
      "Conventions": "CF-1.10",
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
      "chunk_shape": list(grid.chunks),
      "num_rollouts": plan.num_rollouts,
      "batch_size": int(batch_size),
      "num_chunks": grid.num_chunks,
      "num_steps": plan.num_steps,
      "dt": plan.config.dt,
      "dtype": str(np.dtype(plan.dtype)),
      "tolerance": spec.spec["summary"]["tolerance"],
      "robot": spec.robot.name,
      "robot_sha256": spec.robot.sha256,
      "num_joints": plan.num_joints,
      "rollout_variables": list(result_layout(plan)),
      "coordinate_variables": list(plan.coords),
  }


def _fill(dtype: np.dtype):
  return False if dtype == bool else np.nan


def _digest(values) -> str:
  """sha256 of an array's dtype, shape and values (NaNs made canonical)."""
  values = np.asarray(values)
  if values.dtype.kind == "f":
    values = np.where(np.isnan(values), np.nan, values).astype(values.dtype)
  h = hashlib.sha256(f"{values.dtype.str}{values.shape}".encode())
  h.update(np.ascontiguousarray(values).tobytes())
  return h.hexdigest()


def _grid_value(value: np.ndarray, grid: ChunkGrid, index: int) -> np.ndarray:
  """A chunk's flat (rollouts, ...) values reshaped to its N-D block."""
  block = tuple(s.stop - s.start for s in grid.slices(index))
  return np.asarray(value).reshape(block + np.shape(value)[1:])


def _dataset(attrs: dict, coords: dict, variables: dict) -> xr.Dataset:
  """The labelled dataset of in-memory N-D variables (name -> (dims, values))."""
  data = {name: xr.Variable(dims, value, attrs=variable_attrs(name))
          for name, (dims, value) in variables.items()}
  out_coords = {k: xr.Variable(d, _as_str(v), attrs=variable_attrs(k))
                for k, (d, v) in coords.items()}
  return xr.Dataset(data, coords=out_coords, attrs=dict(attrs))


def _as_str(value: np.ndarray) -> np.ndarray:
  value = np.asarray(value)
  if value.dtype.kind in "OUT" or value.dtype.name.startswith("StringDType"):
    return np.array(value.tolist(), dtype=str)
  return value


class MemoryStore:
  """Results kept in memory: the store of ``run_sweep(out=None)``."""

  def __init__(self, plan, batch_size: int):
    self.attrs = metadata(plan, batch_size)
    self.coords = {k: (dims, np.asarray(v)) for k, (dims, v) in plan.coords.items()}
    self.layout = result_layout(plan)
    self.dims = tuple(plan.dims)
    self.grid = plan.grid(batch_size)
    shape = self.grid.shape
    self.arrays = {k: np.full(shape + trailing, _fill(dtype), dtype)
                   for k, (_, trailing, dtype) in self.layout.items()}
    self._completed = np.zeros(self.grid.num_chunks, bool)

  @property
  def batch_size(self) -> int:
    return self.attrs["batch_size"]

  def completed(self) -> np.ndarray:
    return self._completed.copy()

  def claim(self, index: int) -> bool:  # pylint: disable=unused-argument
    return True

  def release(self, index: int) -> None:
    pass

  def write_chunk(self, index: int, values: dict[str, np.ndarray]) -> None:
    slices = self.grid.slices(index)
    for name, value in values.items():
      self.arrays[name][slices] = _grid_value(value, self.grid, index)
    self._completed[index] = True

  def dataset(self, variables=None) -> xr.Dataset:
    completed = np.zeros(self.grid.shape, bool)
    for i in np.flatnonzero(self._completed):
      completed[self.grid.slices(int(i))] = True
    arrays = {k: (self.dims + self.layout[k][0], v) for k, v in self.arrays.items()
              if variables is None or k in variables}
    arrays[COMPLETED] = (self.dims, completed)
    return _dataset(self.attrs, self.coords, arrays)


# ---------------------------------------------------------------- claims


def _alive(pid: int) -> bool:
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:
    return True
  return True


def _owner_gone(host: str, pid: int, mtime: float, stale_s: float) -> bool:
  """Whether the process that wrote a claim (or a temporary folder) is gone."""
  if host == socket.gethostname():
    return pid != os.getpid() and not _alive(pid)
  return time.time() - mtime > stale_s


# Claims this process holds, by claims folder (shared by every store object).
_HELD: dict[str, set[int]] = {}


class _Claims:
  """Per-chunk claim files in ``folder`` (see the module docstring)."""

  def __init__(self, folder: pathlib.Path):
    self.folder = folder
    self.held = _HELD.setdefault(os.path.realpath(folder), set())

  def _path(self, index: int) -> pathlib.Path:
    return self.folder / str(index)

  def _create(self, index: int) -> bool:
    record = json.dumps({"host": socket.gethostname(), "pid": os.getpid(),
                         "time": time.time()})
    try:
      fd = os.open(self._path(index), os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
      return False
    with os.fdopen(fd, "w") as f:
      f.write(record)
    self.held.add(index)
    return True

  def _stale(self, path: pathlib.Path) -> bool:
    try:
      record = json.loads(path.read_text())
      mtime = path.stat().st_mtime
    except FileNotFoundError:
      return True
    except (ValueError, OSError):  # half-written by a killed process
      return time.time() - path.stat().st_mtime > _BREAK_STALE_S
    if record.get("pid") == os.getpid() and record.get("host") == socket.gethostname():
      return int(path.name) not in self.held  # left by an earlier run of this process
    return _owner_gone(record.get("host"), int(record.get("pid", -1)), mtime, CLAIM_STALE_S)

  def claim(self, index: int) -> bool:
    """True if this process now holds chunk ``index``'s claim."""
    if index in self.held or self._create(index):
      return True
    path = self._path(index)
    if not self._stale(path):
      return False
    # One process breaks a stale claim: the holder of the break lock.
    lock = self.folder / f"{index}.break"
    try:
      fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
      try:
        if time.time() - lock.stat().st_mtime > _BREAK_STALE_S:
          lock.unlink()
      except FileNotFoundError:
        pass
      return False
    os.close(fd)
    try:
      if self._stale(path):
        path.unlink(missing_ok=True)
      return self._create(index)
    finally:
      lock.unlink(missing_ok=True)

  def release(self, index: int) -> None:
    self._path(index).unlink(missing_ok=True)
    self.held.discard(index)

  def count(self) -> int:
    """Chunks claimed now (by any writer)."""
    try:
      return sum(name.isdigit() for name in os.listdir(self.folder))
    except FileNotFoundError:
      return 0

  def held_by_another(self, index: int) -> bool:
    """Whether another live writer holds chunk ``index``."""
    path = self._path(index)
    return (index not in self.held and path.exists() and not self._stale(path))

  def refresh(self) -> None:
    """Marks the held claims as alive (for writers on other hosts)."""
    for index in self.held:
      try:
        os.utime(self._path(index))
      except FileNotFoundError:
        pass


# ---------------------------------------------------------------- zarr store


class StoreDamagedError(ValueError):
  """A store's file no longer matches its manifest, or a committed chunk its record."""


class StoreFullError(OSError):
  """The disk filled while a chunk was written; the committed chunks are kept."""


# ---------------------------------------------------------------- manifest


def _file_digest(path: pathlib.Path) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for block in iter(lambda: f.read(1 << 20), b""):
      h.update(block)
  return h.hexdigest()


def _store_files(root: pathlib.Path) -> list[str]:
  """The store's files outside ``INTEGRITY_DIR``, as sorted relative POSIX paths."""
  files = []
  for folder, subfolders, names in os.walk(root):
    if pathlib.Path(folder) == root:
      subfolders[:] = [d for d in subfolders if d != INTEGRITY_DIR]
    files += [pathlib.Path(folder, name).relative_to(root).as_posix() for name in names]
  return sorted(files)


def _write_text_atomic(path: pathlib.Path, text: str) -> None:
  tmp = path.parent / f".{path.name}.{uuid.uuid4().hex}.tmp"
  tmp.write_text(text)
  os.replace(tmp, path)


def _write_manifest(root: pathlib.Path) -> None:
  files = {rel: _file_digest(root / rel) for rel in _store_files(root)}
  _write_text_atomic(root / MANIFEST, json.dumps({"format": STORE_FORMAT, "files": files},
                                                 indent=0, sort_keys=True))


def _read_manifest(root: pathlib.Path) -> Optional[dict[str, str]]:
  """The manifest's file -> sha256 (None: missing or unreadable)."""
  try:
    files = json.loads((root / MANIFEST).read_bytes())["files"]
  except (OSError, ValueError, KeyError, TypeError):
    return None
  if not isinstance(files, dict) or not all(
      isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
    return None
  return files


def manifest_problems(root) -> dict[str, str]:
  """file -> what is wrong, for the files of the store's manifest (empty: all intact)."""
  root = pathlib.Path(root)
  files = _read_manifest(root)
  if files is None:
    return {MANIFEST: "is unreadable" if (root / MANIFEST).exists() else "is missing"}
  return _differences(root, files, "does not match the store's manifest")


def describe_file(rel: str) -> str:
  """What a store file holds, for messages: ``'phi', chunk file c/0/0``."""
  parts = rel.split("/")
  if rel == "zarr.json":
    return "the store's attributes (zarr.json)"
  if parts[0] == INTEGRITY_DIR:
    return f"its manifest ({rel})"
  if parts[-1] == "zarr.json":
    return f"the metadata of {parts[0]!r} ({rel})"
  return f"{parts[0]!r}, chunk file {'/'.join(parts[1:])}"


def _damage_message(root, problems: dict[str, str], advice: str) -> str:
  rel, problem = next(iter(sorted(problems.items())))
  more = f" ({len(problems) - 1} more file(s) too)" if len(problems) > 1 else ""
  return f"{root} is damaged: {describe_file(rel)} {problem}{more}. {advice}"


_RESUME_ADVICE = ("Rerun the same `asmc sweep` command (same spec and --out): it rebuilds "
                  "what the spec rebuilds and redoes damaged chunks")


def check_manifest(root) -> None:
  """Raises StoreDamagedError if a file of the store's manifest changed or is gone."""
  problems = manifest_problems(root)
  if problems:
    raise StoreDamagedError(_damage_message(root, problems, _RESUME_ADVICE))


def rebuild_from_spec(root, plan, batch_size: int) -> list[str]:
  """Rewrites the damaged files of the manifest where ``plan`` writes them byte for byte.

  Returns:
    the files rewritten (empty: nothing was damaged).

  Raises:
    StoreDamagedError: a damaged file that this spec (or this version of
      asmc_jax) does not rebuild as it was written.
  """
  root = pathlib.Path(root)
  problems = manifest_problems(root)
  if not problems:
    return []
  with tempfile.TemporaryDirectory(dir=root.parent, prefix=f".{root.name}.rebuild-") as tmp:
    skeleton = pathlib.Path(tmp) / "store"
    _build_skeleton(skeleton, plan, batch_size)
    want, stored = _read_manifest(skeleton), _read_manifest(root)
    rebuilt, cannot, manifest_wrong = [], {}, stored is None
    for rel, problem in sorted(problems.items()):
      if rel == MANIFEST:
        continue
      if stored is not None and rel in want and want[rel] == stored.get(rel):
        _copy_atomic(skeleton / rel, root / rel)
        rebuilt.append(rel)
      elif _as_written(root, rel, want):
        manifest_wrong = True  # the file is what this spec writes: its manifest entry is off
      else:
        cannot[rel] = problem
    if cannot:
      raise StoreDamagedError(_damage_message(
          root, cannot, "This spec and version of asmc_jax do not write that file as it was "
          f"written, so it cannot be rebuilt; remove {root} and rerun the sweep"))
    if manifest_wrong:
      different = _differences(root, want)
      if different:
        raise StoreDamagedError(_damage_message(
            root, {MANIFEST: "is damaged", **different},
            f"Its files differ from what this spec writes; remove {root} and rerun"))
      _copy_atomic(skeleton / MANIFEST, root / MANIFEST)
      rebuilt.append(MANIFEST)
  return rebuilt


def _as_written(root: pathlib.Path, rel: str, want: dict[str, str]) -> bool:
  """Whether file ``rel`` of ``root`` is as ``want`` (file -> sha256) has it (absent if
  ``want`` has no such file)."""
  if rel not in want:
    return not (root / rel).exists()
  try:
    return _file_digest(root / rel) == want[rel]
  except OSError:
    return False


def _copy_atomic(source: pathlib.Path, target: pathlib.Path) -> None:
  target.parent.mkdir(parents=True, exist_ok=True)
  scratch = target.parent / f".{target.name}.{uuid.uuid4().hex}.tmp"
  shutil.copyfile(source, scratch)
  os.replace(scratch, target)


def _differences(root: pathlib.Path, files: dict[str, str],
                 mismatch: str = "differs from what this spec writes") -> dict[str, str]:
  """file -> what is wrong, for the files of ``files`` (file -> sha256) in ``root``."""
  problems = {}
  for rel, digest in files.items():
    try:
      if _file_digest(root / rel) != digest:
        problems[rel] = mismatch
    except FileNotFoundError:
      problems[rel] = "is missing"
    except OSError as err:
      problems[rel] = f"cannot be read ({err.strerror})"
  return problems


# ---------------------------------------------------------------- zarr store


class ZarrStore:
  """A sweep's zarr store; see the module docstring.

  Args:
    path: the store.
    writable: open for writing chunks (False: a reader, which writes nothing).
    check: check the manifest first (False: only to count commits, as
      ``store_progress`` does without reading the coordinates).

  Attributes:
    write_hook: None, or ``hook(step, index)`` called before each write step of
      chunk ``index`` (``"data <variable>"``, ``"record"``, ``"completed"``): the
      fault-injection point of the tests.
  """

  def __init__(self, path: str, writable: bool = True, check: bool = True):
    self.path = str(path)
    self.attrs = _read_attrs(pathlib.Path(path), check=check)
    self.group = zarr.open_group(self.path, mode="r+" if writable else "r",
                                 use_consolidated=False)
    self.rollout_variables = list(self.attrs["rollout_variables"])
    self.grid = ChunkGrid(tuple(self.attrs["sweep_shape"]), tuple(self.attrs["chunk_shape"]))
    root = pathlib.Path(self.path) / INTEGRITY_DIR
    self._commits = root / "commits"
    self._claims = _Claims(root / "claims")
    if writable:
      self._commits.mkdir(parents=True, exist_ok=True)
      self._claims.folder.mkdir(parents=True, exist_ok=True)
    self._chunk_at = None
    self.write_hook: Optional[Callable[[str, int], None]] = None

  @property
  def batch_size(self) -> int:
    return self.attrs["batch_size"]

  @classmethod
  def open_or_create(cls, path, plan, batch_size: int) -> "ZarrStore":
    """Opens the store of this sweep at ``path``, creating it if absent; damaged
    files of its manifest that the spec rebuilds are rebuilt (with a warning).

    Raises:
      FileExistsError: ``path`` holds something else, or another sweep (its
        spec hash differs), or the same sweep in chunks of another batch size.
      StoreDamagedError: a damaged file that cannot be rebuilt.
    """
    path = pathlib.Path(path)
    if not path.exists():
      _create(path, plan, batch_size)
    elif _has_manifest(path):
      rebuilt = rebuild_from_spec(path, plan, batch_size)
      if rebuilt:
        warnings.warn(f"{path} was damaged: rebuilt {', '.join(map(describe_file, rebuilt))} "
                      "from the spec")
    store = cls(str(path))
    store.check_matches(plan, batch_size)
    return store

  def check_matches(self, plan, batch_size: int) -> None:
    attrs = self.attrs
    robot = plan.spec.robot
    # A model file is known by its content: the same file moved or renamed is the same robot.
    stored_name, stored_sha = attrs.get("robot", "irb120"), attrs.get("robot_sha256", "")
    if stored_sha != robot.sha256 or (not stored_sha and stored_name != robot.name):
      other = "" if stored_name != robot.name else " (another version of its model file)"
      raise FileExistsError(
          f"{self.path} holds a sweep of robot {stored_name!r}{other}; this spec runs "
          f"{robot.describe()}. Use another --out, or remove {self.path} to start over")
    if attrs["spec_hash"] != plan.spec.hash:
      stored = json.loads(attrs["spec_normalised"])
      changed = differences(identity(stored), identity(plan.spec.spec))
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
    shape = tuple(int(s) for s in plan.shape)
    if list(layout) != self.rollout_variables or any(
        tuple(self.group[k].shape) != shape + layout[k][1] for k in layout):
      raise FileExistsError(
          f"{self.path} was written by asmc_jax {attrs['asmc_jax_version']} with other "
          f"result fields ({', '.join(self.rollout_variables)}); use another --out")
    versions = {"asmc_jax": (attrs["asmc_jax_version"], _version("asmc_jax")),
                "jax": (attrs["jax_version"], _version("jax"))}
    for name, (stored, current) in versions.items():
      if stored != current:
        warnings.warn(f"{self.path} was started with {name} {stored}; resuming with "
                      f"{current} may change the last bits of the new chunks' results")

  # -- commits

  def _record_path(self, index: int) -> pathlib.Path:
    return self._commits / f"{index}.json"

  def _recorded(self) -> list[int]:
    """The chunks with a commit record file (listed, not read)."""
    try:
      names = os.listdir(self._commits)
    except FileNotFoundError:
      return []
    stems = (os.path.splitext(name) for name in names)
    return [int(stem) for stem, ext in stems
            if ext == ".json" and stem.isdigit() and int(stem) < self.grid.num_chunks]

  def _records(self) -> dict[int, Optional[dict]]:
    """chunk index -> its commit record (None: unreadable), read once: a snapshot."""
    records = {}
    for index in self._recorded():
      try:
        record = json.loads(self._record_path(index).read_bytes())
        if not isinstance(record.get("checksums"), dict):
          record = None
      except FileNotFoundError:
        continue  # removed since the listing (a repair)
      except (OSError, ValueError, AttributeError):
        record = None
      records[index] = record
    return records

  def completed(self) -> np.ndarray:
    """(num_chunks,) bool: the chunks with a commit record (listed, not read: a run asks
    this before every chunk it claims; ``verify`` and ``snapshot`` read the records)."""
    done = np.zeros(self.grid.num_chunks, bool)
    done[self._recorded()] = True
    return done

  def claim(self, index: int) -> bool:
    """Takes chunk ``index`` for this process (False: another live writer has it)."""
    return self._claims.claim(index)

  def release(self, index: int) -> None:
    self._claims.release(index)

  def _step(self, step: str, index: int) -> None:
    if self.write_hook is not None:
      self.write_hook(step, index)

  def write_chunk(self, index: int, values: dict[str, np.ndarray]) -> None:
    """Writes chunk ``index`` of every array, its commit record, then ``completed``.

    Raises:
      StoreFullError: the disk filled (nothing of this chunk counts as committed).
    """
    try:
      self._write_chunk(index, values)
    except OSError as err:
      if err.errno not in (errno.ENOSPC, errno.EDQUOT):
        raise
      start, stop = self.grid.range(index)
      done = int(self.completed().sum())
      raise StoreFullError(
          err.errno, f"no space left on the disk of {self.path} while writing chunk {index} "
          f"(rollouts {start}..{stop - 1}); {done} of {self.grid.num_chunks} chunks are "
          "committed and kept: free space and rerun the same command to resume") from err

  def _write_chunk(self, index: int, values: dict[str, np.ndarray]) -> None:
    start, stop = self.grid.range(index)
    checksums = {}
    for name in self.rollout_variables:
      self._step(f"data {name}", index)
      value = _grid_value(values[name], self.grid, index)
      self._write(name, start, stop, values[name])
      checksums[name] = _digest(value)
    self._step("record", index)
    record = {"chunk": index, "rollouts": [start, stop], "checksums": checksums}
    _write_text_atomic(self._record_path(index), json.dumps(record))
    self._step("completed", index)
    self.group[COMPLETED][self.grid.slices(index)] = True
    self._claims.refresh()

  def _write(self, name: str, start: int, stop: int, value: np.ndarray) -> None:
    """Writes the flat rollouts [start, stop) (one chunk) of variable ``name``."""
    if self._chunk_at is None:
      self._chunk_at = {self.grid.range(i)[0]: i for i in range(self.grid.num_chunks)}
    index = self._chunk_at[start]
    self.group[name][self.grid.slices(index)] = _grid_value(value, self.grid, index)

  def _read_chunk(self, index: int, record: Optional[dict], check: bool = True,
                  names: Optional[list] = None) -> tuple[Optional[str], dict[str, np.ndarray]]:
    """(None or what is wrong, the chunk's values of ``names``, None: every rollout
    variable) of a committed chunk."""
    if record is None:
      return "its commit record is unreadable", {}
    slices = self.grid.slices(index)
    values = {}
    for name in self.rollout_variables if names is None else names:
      try:
        values[name] = self.group[name][slices]
      except Exception as err:  # pylint: disable=broad-except
        return f"{name!r} cannot be read ({type(err).__name__}: {err})", {}
      if check and _digest(values[name]) != record["checksums"].get(name):
        return f"{name!r} does not match its checksum", {}
    return None, values

  def _record_changed(self, index: int, record: Optional[dict]) -> bool:
    """Whether chunk ``index``'s record is no longer ``record`` (a writer repaired it)."""
    try:
      return json.loads(self._record_path(index).read_bytes()) != record
    except FileNotFoundError:
      return True
    except (OSError, ValueError):
      return record is not None

  def verify(self, repair: bool = False, process: int = 0, processes: int = 1
             ) -> dict[int, str]:
    """Checks the committed chunks (those i with i % processes == process) against
    their commit records.

    Args:
      repair: un-commit the damaged chunks, so that a run redoes them, and set
        these chunks' ``completed`` entries from the records.
      process, processes: which chunks to check (each process checks its own).

    Returns:
      chunk index -> what is wrong, for the damaged chunks.
    """
    records = self._records()
    mine = [i for i in range(self.grid.num_chunks) if i % processes == process]
    damaged = {}
    for index in mine:
      if index in records:
        problem = self._read_chunk(index, records[index])[0]
        if problem is not None:
          damaged[index] = problem
    if repair:
      for index in damaged:
        self._record_path(index).unlink(missing_ok=True)
      for index in mine:
        self._set_completed(index, index in records and index not in damaged)
    return damaged

  def _set_completed(self, index: int, committed: bool) -> None:
    """Makes chunk ``index``'s ``completed`` entries ``committed`` (a chunk another
    live writer is committing is left to it)."""
    slices = self.grid.slices(index)
    try:
      if np.all(self.group[COMPLETED][slices] == committed):
        return
    except Exception:  # pylint: disable=broad-except  (a damaged file is rewritten)
      pass
    if not committed and (self._record_path(index).exists()
                          or self._claims.held_by_another(index)):
      return
    self.group[COMPLETED][slices] = committed

  def snapshot(self, verify: bool = True, variables=None) -> xr.Dataset:
    """The committed chunks' values (checked against their records with ``verify``),
    NaN and ``completed = False`` elsewhere, of the rollout ``variables`` (None: all);
    see ``load_results``."""
    records = self._records()
    names = [v for v in self.rollout_variables if variables is None or v in variables]
    arrays = {}
    for name in names:
      array = self.group[name]
      arrays[name] = np.full(array.shape, _fill(np.dtype(array.dtype)), array.dtype)
    completed = np.zeros(self.grid.shape, bool)
    damaged = {}
    for index in sorted(records):
      problem, values = self._read_chunk(index, records[index], check=verify, names=names)
      if problem is None:
        slices = self.grid.slices(index)
        for name, value in values.items():
          arrays[name][slices] = value
        completed[slices] = True
      elif not self._record_changed(index, records[index]):
        damaged[index] = problem
    if damaged:
      index, problem = next(iter(sorted(damaged.items())))
      start, stop = self.grid.range(index)
      raise StoreDamagedError(
          f"{self.path} is damaged: {len(damaged)} committed chunk(s) fail their check, "
          f"first chunk {index} (rollouts {start}..{stop - 1}): {problem}. {_RESUME_ADVICE}")
    with warnings.catch_warnings():
      warnings.simplefilter("ignore", RuntimeWarning)
      lazy = xr.open_zarr(self.path, consolidated=True)
      ds = lazy.drop_vars(self.rollout_variables + [COMPLETED]).load()
    for name in names + [COMPLETED]:
      value = completed if name == COMPLETED else arrays[name]
      ds[name] = xr.Variable(lazy[name].dims, value, attrs=lazy[name].attrs)
    return ds

  def progress(self) -> dict:
    """Committed chunks and rollouts, and chunks claimed by running writers."""
    committed = self.completed()
    rollouts = sum(b - a for a, b in (self.grid.range(int(i)) for i in np.flatnonzero(committed)))
    return {"chunks_committed": int(committed.sum()), "num_chunks": self.grid.num_chunks,
            "rollouts_committed": int(rollouts), "num_rollouts": self.grid.num_rollouts,
            "chunks_claimed": self._claims.count()}

  def remove_partial_files(self, min_age_s: float = 60.0) -> None:
    """Deletes temporary files left by a killed writer: all of them when no chunk is
    claimed (no one writes), else those older than ``min_age_s`` (a concurrent
    writer's files in flight are younger)."""
    if not any(name.isdigit() for name in os.listdir(self._claims.folder)):
      min_age_s = 0.0
    now = time.time()
    for root, _, files in os.walk(self.path):
      for name in files:
        if name.endswith(".partial") or (name.startswith(".") and name.endswith(".tmp")):
          path = os.path.join(root, name)
          try:
            if now - os.stat(path).st_mtime >= min_age_s:
              os.unlink(path)
          except FileNotFoundError:
            pass

  def dataset(self, variables=None) -> xr.Dataset:
    return load_results(self.path, variables=variables)


def _remove_stale_creations(path: pathlib.Path) -> None:
  """Removes ``.<name>.creating-*`` folders whose creator is gone."""
  prefix = f".{path.name}.creating-"
  if not path.parent.is_dir():
    return
  for entry in path.parent.iterdir():
    if not entry.name.startswith(prefix):
      continue
    parts = entry.name[len(prefix):].rsplit("-", 2)
    try:
      mtime = entry.stat().st_mtime
      host, pid = (parts[0], int(parts[1])) if len(parts) == 3 else ("", -1)
    except (OSError, ValueError):
      continue
    if _owner_gone(host, pid, mtime, CLAIM_STALE_S):
      shutil.rmtree(entry, ignore_errors=True)


def _build_skeleton(folder: pathlib.Path, plan, batch_size: int) -> None:
  """Writes a new store's metadata, coordinates and manifest into ``folder`` (absent)."""
  attrs = metadata(plan, batch_size)
  layout = result_layout(plan)
  grid = plan.grid(batch_size)
  dims = tuple(plan.dims)
  group = zarr.open_group(str(folder), mode="w-", zarr_format=3)
  for name, (coord_dims, value) in plan.coords.items():
    value = np.asarray(value)
    dtype = str if value.dtype.kind in "US" else value.dtype
    array = group.create_array(name, shape=value.shape, dtype=dtype,
                               dimension_names=coord_dims, chunks=value.shape,
                               fill_value=_coord_fill(value.dtype),
                               attributes=variable_attrs(name))
    array[...] = value
  for name, (trailing_dims, trailing, dtype) in layout.items():
    group.create_array(name, shape=grid.shape + trailing, dtype=dtype,
                       chunks=grid.chunks + trailing,
                       dimension_names=dims + trailing_dims, fill_value=_fill(dtype),
                       attributes=variable_attrs(name))
  group.create_array(COMPLETED, shape=grid.shape, dtype=bool, chunks=grid.chunks,
                     dimension_names=dims, fill_value=False,
                     attributes=variable_attrs(COMPLETED))
  non_dim = [k for k, (d, _) in plan.coords.items() if tuple(d) != (k,)]
  group.attrs.update({**attrs, "coordinates": " ".join(non_dim)})
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # "consolidated metadata is not in the v3 spec"
    zarr.consolidate_metadata(str(folder))
  (folder / INTEGRITY_DIR / "commits").mkdir(parents=True)
  (folder / INTEGRITY_DIR / "claims").mkdir()
  _write_manifest(folder)


def _create(path: pathlib.Path, plan, batch_size: int) -> None:
  """Builds the store in a temporary folder and renames it to ``path``."""
  path.parent.mkdir(parents=True, exist_ok=True)
  _remove_stale_creations(path)
  tmp = path.parent / (f".{path.name}.creating-{socket.gethostname()}-{os.getpid()}-"
                       f"{uuid.uuid4().hex}")
  try:
    _build_skeleton(tmp, plan, batch_size)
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


def _read_attrs(path: pathlib.Path, check: bool = True) -> dict:
  """The attributes of the sweep store at ``path``, after checking its manifest.

  Raises:
    FileExistsError: not a sweep store of this format; StoreDamagedError: damaged.
  """
  if check and _has_manifest(path):
    check_manifest(path)
  try:
    attrs = dict(zarr.open_group(str(path), mode="r").attrs)
  except Exception:  # pylint: disable=broad-except
    attrs = {}
  if attrs.get("format") != STORE_FORMAT:
    if str(attrs.get("format", "")).startswith("asmc-jax-sweep-store/"):
      raise FileExistsError(f"{path} is a sweep store of format {attrs['format']!r}; this "
                            f"version reads {STORE_FORMAT!r}: rerun the sweep into a new --out")
    raise FileExistsError(f"{path} exists and is not an asmc sweep store; "
                          "choose another --out or remove it")
  return attrs


def _has_manifest(path: pathlib.Path) -> bool:
  """Whether the store at ``path`` has (or, of this format, should have) a manifest."""
  if (path / MANIFEST).exists():
    return True
  try:
    return json.loads((path / "zarr.json").read_bytes())["attributes"]["format"] == STORE_FORMAT
  except (OSError, ValueError, KeyError, TypeError):
    return False


def _coord_fill(dtype: np.dtype):
  if dtype.kind in "US":
    return ""
  if dtype.kind == "b":
    return False
  return 0


def load_results(path, verify: bool = True, variables=None) -> xr.Dataset:
  """A sweep's results as a labelled ``xarray.Dataset``, read into memory.

  For a finished store, the same as ``xr.open_zarr(path).load()`` (dims are
  the sweep's axes, e.g. ``controller``, ``sample``, ``joint``; variables are
  the ``Metrics`` fields, ``series_*`` if stored, and ``completed``), after
  checking the store's manifest and every committed chunk against its record.
  Read while a sweep writes, it is a snapshot of the chunks committed when it
  starts: their values, and NaN with ``completed = False`` everywhere else.

  Args:
    path: the store.
    verify: check the committed chunks' checksums (the manifest and the
      readability of every chunk are checked either way).
    variables: the rollout variables to read (and check), e.g. ``["max_abs_error",
      "diverged"]``; None: all of them (``completed`` and the coordinates always).
      A sweep of 10^7 rollouts of 6 joints holds 2.7 GB of them in float32.

  Raises:
    FileNotFoundError: no such path; FileExistsError: not a sweep store;
    StoreDamagedError (a ValueError): a file or committed chunk is damaged.
  """
  path = pathlib.Path(path)
  if not path.exists():
    raise FileNotFoundError(f"sweep results {str(path)!r} do not exist")
  return ZarrStore(str(path), writable=False).snapshot(verify=verify, variables=variables)


def store_progress(path) -> dict:
  """How far the sweep in the store at ``path`` is (``ZarrStore.progress``): cheap
  enough to poll while it runs (the manifest and the values are not read)."""
  return ZarrStore(str(pathlib.Path(path)), writable=False, check=False).progress()

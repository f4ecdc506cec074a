"""Traced programs kept on disk beside JAX's compilation cache.

In a new process, the first call of a ``jax.jit`` function traces and lowers
it before the persistent compilation cache can answer; for the fused engine's
value-and-grad that takes longer than loading the compiled program from the
cache. ``cached_jit`` keeps the lowered program, a ``jax.export.Exported``
serialized, in ``<compilation cache folder>/asmc_programs``. A second process
reads it back in milliseconds and lowers only the call around it, and its
compile is a hit in JAX's cache.

Without a compilation cache folder (``jax_compilation_cache_dir`` unset;
``asmc_jax.configure`` sets one), or with ``ASMC_PROGRAM_CACHE=0`` in the
environment, a ``cached_jit`` function is its ``jax.jit``.
An entry is found again under the digest of:
- the function's module, name and bytecode;
- its static arguments' ``repr`` (one that shows an address, `` at 0x``, keeps the
  program off the disk);
- the tree structure, shapes, dtypes, weak types and shardings of its other
  arguments;
- the JAX and jaxlib versions, the devices, 64-bit mode;
- the asmc_jax sources and the function's own file.
Changing any of these traces afresh. So only a function whose program
depends on nothing else can be wrapped: one with a closure (a ``jax.grad``
of a function, a nested function that reads its enclosing scope) is refused,
and one that reads a global that changes must not be wrapped.
"""

import functools
import hashlib
import inspect
import os
import pickle
import tempfile
import warnings
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import jax
from jax.sharding import NamedSharding

PROGRAMS_FOLDER = "asmc_programs"
SWITCH_ENV = "ASMC_PROGRAM_CACHE"
ENTRY_SUFFIX = ".jaxprogram"
# Pallas' Triton kernels are not a stable export format; the entries never leave the
# machine (and JAX's version is part of their key), so that does not matter here.
_TRITON_CALL_TARGET = "__gpu$xla.gpu.triton"
_PACKAGE_ROOT = Path(__file__).resolve().parent


def programs_folder() -> Optional[Path]:
  """``<jax_compilation_cache_dir>/asmc_programs``, or None when JAX has no cache folder
  or ``$ASMC_PROGRAM_CACHE`` is ``0`` (the programs are then traced in every process)."""
  cache_dir = jax.config.jax_compilation_cache_dir
  if not cache_dir or os.environ.get(SWITCH_ENV, "1") == "0":
    return None
  return Path(cache_dir) / PROGRAMS_FOLDER


@functools.cache
def _file_digest(path: str) -> str:
  return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@functools.cache
def package_digest() -> str:
  """Digest of every asmc_jax source file (its path in the package and its bytes)."""
  digest = hashlib.sha256()
  for path in sorted(_PACKAGE_ROOT.rglob("*.py")):
    digest.update(str(path.relative_to(_PACKAGE_ROOT)).encode())
    digest.update(_file_digest(str(path)).encode())
  return digest.hexdigest()


def _environment() -> tuple:
  import jaxlib  # pylint: disable=import-outside-toplevel
  devices = jax.devices()
  return (jax.__version__, jaxlib.__version__, jax.default_backend(),
          tuple(sorted({d.device_kind for d in devices})), len(devices),
          bool(jax.config.jax_enable_x64), str(jax.config.jax_default_matmul_precision))


def _leaf_spec(x) -> tuple:
  """(shape, dtype, weak_type, sharding) of an argument leaf; the sharding only where the
  leaf spans several devices (a single-device leaf lowers alike on any device)."""
  aval = jax.typeof(x)
  sharding = getattr(x, "sharding", None)
  if not (isinstance(sharding, NamedSharding) and sharding.num_devices > 1):
    sharding = None
  return tuple(aval.shape), str(aval.dtype), bool(aval.weak_type), sharding


class CachedJit:
  """``jax.jit(fn, static_argnames=...)`` whose traced program persists between
  processes (see the module's docstring). ``jitted`` is the plain ``jax.jit``,
  for ``lower``/``trace`` and for calls under another transformation."""

  def __init__(self, fn: Callable, static_argnames: Sequence[str] = ()):
    if getattr(fn, "__closure__", None) or not hasattr(fn, "__code__"):
      raise ValueError(
          f"cached_jit needs a plain function of its arguments alone; {fn!r} closes over "
          "values (a jax.grad of a function, a functools.partial, a nested function) that "
          "would not be part of its key: pass them as static arguments of a module-level "
          "function")
    self.fn = fn
    self.static_argnames = tuple(static_argnames)
    self.jitted = jax.jit(fn, static_argnames=self.static_argnames)
    self._signature = inspect.signature(fn)
    self._entries = {}  # in-memory: (static, names, treedef, specs) -> (call, out_tree)
    functools.update_wrapper(self, fn)

  def __call__(self, *args, **kwargs):
    folder = programs_folder()
    if folder is None:
      return self.jitted(*args, **kwargs)
    bound = self._signature.bind(*args, **kwargs)
    bound.apply_defaults()
    static = tuple((k, v) for k, v in bound.arguments.items() if k in self.static_argnames)
    names = tuple(k for k in bound.arguments if k not in self.static_argnames)
    leaves, treedef = jax.tree.flatten(tuple(bound.arguments[k] for k in names))
    if any(isinstance(x, jax.core.Tracer) for x in leaves):  # inside jit, vmap, grad
      return self.jitted(*args, **kwargs)
    specs = tuple(_leaf_spec(x) for x in leaves)
    memo = (static, names, treedef, specs)
    if memo not in self._entries:
      # A static value whose repr names its address would make a new entry in every process.
      keyable = " at 0x" not in repr(static)
      self._entries[memo] = (self._entry(folder, static, names, treedef, specs) if keyable
                             else None)
    entry = self._entries[memo]
    if entry is None:  # a program jax.export could not hold: traced in every process
      return self.jitted(*args, **kwargs)
    call, out_tree = entry
    return jax.tree.unflatten(out_tree, call(*leaves))

  def entry_path(self, folder: Path, static, names, treedef, specs) -> Path:
    """The file of the program for these arguments (see the module's docstring)."""
    source = inspect.getsourcefile(self.fn)
    code = self.fn.__code__
    key = repr((self.fn.__module__, self.fn.__qualname__, code.co_code, code.co_names,
                static, names, str(treedef), specs,
                _environment(), package_digest(), _file_digest(source) if source else ""))
    return folder / (hashlib.sha256(key.encode()).hexdigest() + ENTRY_SUFFIX)

  def _entry(self, folder: Path, static, names, treedef, specs):
    path = self.entry_path(folder, static, names, treedef, specs)
    loaded = _load(_read(path))
    if loaded is None:
      try:
        stored = self._export(static, names, treedef, specs)
      except _RaisedByFunction as raised:  # bad input: the error jax.jit would raise
        raise raised.error from None
      except Exception as error:  # pylint: disable=broad-except
        warnings.warn(f"{self.fn.__qualname__}: its program cannot be kept on disk "
                      f"({type(error).__name__}: {error}); it is traced in every process",
                      stacklevel=3)
        return None
      _write(path, stored)
      loaded = _load(stored)  # the program a later process reads back, compiled alike
    exported, out_tree = loaded
    return jax.jit(exported.call), out_tree

  def _export(self, static, names, treedef, specs) -> tuple[bytes, Any]:
    out_trees = []

    def flat(*leaves):
      values = jax.tree.unflatten(treedef, leaves)
      try:
        result = self.fn(**dict(zip(names, values)), **dict(static))
      except Exception as error:
        raise _RaisedByFunction(error) from error
      out, out_tree = jax.tree.flatten(result)
      out_trees.append(out_tree)
      return out

    avals = [jax.ShapeDtypeStruct(shape, dtype, sharding=sharding, weak_type=weak)
             for shape, dtype, weak, sharding in specs]
    exported = jax.export.export(
        jax.jit(flat),
        disabled_checks=[jax.export.DisabledSafetyCheck.custom_call(_TRITON_CALL_TARGET)],
    )(*avals)
    return bytes(exported.serialize()), out_trees[-1]


class _RaisedByFunction(Exception):
  """What the wrapped function itself raised while it was traced for export."""

  def __init__(self, error: Exception):
    super().__init__(str(error))
    self.error = error


def cached_jit(fn: Optional[Callable] = None, *, static_argnames: Sequence[str] = ()):
  """``jax.jit`` with the traced program kept on disk (a ``CachedJit``); usable as
  ``cached_jit(fn, static_argnames=...)`` or as a decorator."""
  if fn is None:
    return functools.partial(cached_jit, static_argnames=static_argnames)
  return CachedJit(fn, static_argnames)


def _read(path: Path):
  """(serialized program, output tree), or None if ``path`` is missing or unreadable."""
  try:
    with path.open("rb") as f:
      stored = pickle.load(f)
    serialized, out_tree = stored
    if not isinstance(serialized, bytes):
      return None
    return serialized, out_tree
  except (OSError, EOFError, ValueError, TypeError, AttributeError, ImportError,
          pickle.UnpicklingError):
    return None


def _load(stored):
  """(``Exported``, output tree) of a stored entry, or None if it does not deserialize."""
  if stored is None:
    return None
  serialized, out_tree = stored
  try:
    return jax.export.deserialize(bytearray(serialized)), out_tree
  except Exception:  # pylint: disable=broad-except  # a truncated or foreign entry
    return None


def _write(path: Path, stored) -> None:
  """Writes ``stored`` to ``path`` whole or not at all (another process may be writing the
  same entry); a folder that cannot be written, or an output tree that does not pickle,
  leaves the program in memory only."""
  temporary = None
  try:
    data = pickle.dumps(stored)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(handle, "wb") as f:
      f.write(data)
    os.replace(temporary, path)
  except (OSError, pickle.PicklingError, AttributeError, TypeError) as error:
    warnings.warn(f"could not keep a traced program in {path.parent}: {error}", stacklevel=4)
    if temporary is not None and os.path.exists(temporary):
      os.remove(temporary)

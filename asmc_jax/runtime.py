"""Process-wide JAX set-up: the persistent compilation cache, CPU devices, 64-bit mode.

``configure`` is what ``asmc`` runs before any work, and what a notebook or a
script calls first:

```python
import asmc_jax as aj
aj.configure(cpu_devices="auto")  # cache in ~/.cache/asmc_jax, one device per core
```

The CPU split and 64-bit mode only take effect before JAX's backend starts
(the first array or compilation), so call it first.
"""

import os
import warnings
from typing import NamedTuple, Optional, Union

CACHE_ENV = "ASMC_CACHE_DIR"
DEVICE_COUNT_FLAG = "xla_force_host_platform_device_count"

PathLike = Union[str, os.PathLike]


class Configuration(NamedTuple):
  """What ``configure`` set: None where it left JAX's setting as it was.

  ``cpu_devices`` is the number of CPU devices asked for (the CPU backend
  has that many once it starts, unless it had started before).
  """

  cache_dir: Optional[str]
  cpu_devices: Optional[int]
  x64: Optional[bool]


def default_cache_dir() -> str:
  """``$ASMC_CACHE_DIR``, else ``~/.cache/asmc_jax``."""
  return os.environ.get(CACHE_ENV) or os.path.join(os.path.expanduser("~"), ".cache",
                                                   "asmc_jax")


def available_cores() -> int:
  """Cores this process may run on (its CPU affinity where the OS tells it)."""
  if hasattr(os, "sched_getaffinity"):
    return len(os.sched_getaffinity(0))
  return os.cpu_count() or 1


def enable_compilation_cache(cache_dir: PathLike) -> str:
  """Persistent XLA compilation cache in ``cache_dir``: a second run skips compilation.

  Every executable is cached, however short its compilation. Returns the
  folder as an absolute path.
  """
  import jax  # pylint: disable=import-outside-toplevel

  path = os.path.abspath(os.fspath(cache_dir))
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
  return path


def resolve_cpu_devices(cpu_devices: Union[int, str, None]) -> Optional[int]:
  """The device count ``cpu_devices`` asks for; None: leave the CPU as it is.

  ``"auto"``: one device per available core, unless ``XLA_FLAGS`` already
  sets ``--xla_force_host_platform_device_count`` (then None).
  """
  if cpu_devices is None:
    return None
  if cpu_devices == "auto":
    if DEVICE_COUNT_FLAG in os.environ.get("XLA_FLAGS", ""):
      return None
    return available_cores()
  if isinstance(cpu_devices, bool) or not isinstance(cpu_devices, int) or cpu_devices < 1:
    raise ValueError(f"cpu_devices={cpu_devices!r} is not allowed; it must be an integer "
                     ">= 1, 'auto' or None")
  return cpu_devices


def split_cpu(count: int) -> None:
  """Splits the host CPU into ``count`` JAX devices (no effect on GPU devices).

  Warns, and changes nothing, when the CPU backend has already started with
  another number of devices.
  """
  import jax  # pylint: disable=import-outside-toplevel

  try:
    jax.config.update("jax_num_cpu_devices", count)
  except RuntimeError:  # the backend is up: the devices stay as they are
    current = len(jax.devices("cpu"))
    if current != count:
      warnings.warn(f"cpu_devices={count} has no effect: JAX's CPU backend already runs "
                    f"with {current} device(s); call asmc_jax.configure first",
                    RuntimeWarning, stacklevel=3)


def configure(cache_dir: Union[PathLike, str, None] = "auto",
              cpu_devices: Union[int, str, None] = None,
              x64: Optional[bool] = None) -> Configuration:
  """Sets up JAX for asmc-jax work in this process; call it before anything else.

  Args:
    cache_dir: folder of the persistent XLA compilation cache, so a second
      run (of a notebook, a sweep, a script) finds its executables instead of
      compiling them; ``"auto"``: ``$ASMC_CACHE_DIR`` or ``~/.cache/asmc_jax``;
      None: leave JAX's cache setting as it is.
    cpu_devices: split the CPU into this many JAX devices, so sharded sweeps
      and tuning batches run on every core; ``"auto"``: one per available core
      (unless ``XLA_FLAGS`` sets a count); None: leave it (JAX's default is one
      CPU device). No effect on GPUs.
    x64: enable (True) or disable (False) 64-bit JAX, needed for float64
      robots and rollouts; None: leave it.

  Returns:
    the ``Configuration`` that was set.

  Raises:
    ValueError: for a ``cpu_devices`` that is not a positive integer, "auto" or None.
  """
  import jax  # pylint: disable=import-outside-toplevel

  count = resolve_cpu_devices(cpu_devices)
  if count is not None:
    split_cpu(count)
  if x64 is not None:
    jax.config.update("jax_enable_x64", bool(x64))
  path = None
  if cache_dir is not None:
    path = enable_compilation_cache(default_cache_dir() if cache_dir == "auto" else cache_dir)
  return Configuration(cache_dir=path, cpu_devices=count, x64=x64)

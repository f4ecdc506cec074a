"""``asmc``: the command-line entry point.

Each subcommand lives in its own module of this package with two functions,
``add_parser(subparsers)`` and ``run(args) -> int``. Errors in the user's
input (``ValueError``, missing files) print one line and exit with status 2.
"""

import argparse
import importlib
import os
import sys

SUBCOMMANDS = ("paper", "sweep", "tune")


def enable_compilation_cache() -> None:
  """Persistent XLA compilation cache, so a second run skips compilation.

  The folder is ``$ASMC_CACHE_DIR`` or ``~/.cache/asmc_jax``.
  """
  import jax  # pylint: disable=import-outside-toplevel

  cache = os.environ.get("ASMC_CACHE_DIR",
                         os.path.join(os.path.expanduser("~"), ".cache", "asmc_jax"))
  jax.config.update("jax_compilation_cache_dir", cache)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def set_cpu_devices(count) -> None:
  """Splits the host CPU into ``count`` JAX devices, so sharded sweeps use every core.

  ``count`` None: one device per core this process may run on, unless
  ``XLA_FLAGS`` already sets ``--xla_force_host_platform_device_count``. Only
  the CPU backend is affected; in a process whose JAX backend is already up
  (an in-process call of ``main``) the devices stay as they are.
  """
  import jax  # pylint: disable=import-outside-toplevel

  if count is None:
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
      return
    count = len(os.sched_getaffinity(0))
  if isinstance(count, bool) or not isinstance(count, int) or count < 1:
    raise ValueError(f"cpu_devices={count!r} is not allowed; it must be an integer >= 1")
  try:
    jax.config.update("jax_num_cpu_devices", count)
  except RuntimeError:
    pass


def set_dtype(dtype: str) -> None:
  """Enables 64-bit JAX for ``dtype == "float64"``; call before any array is made."""
  import jax  # pylint: disable=import-outside-toplevel

  if dtype not in ("float32", "float64"):
    raise ValueError(f"dtype={dtype!r} is not allowed; choose float32 or float64")
  jax.config.update("jax_enable_x64", dtype == "float64")


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
      prog="asmc",
      description="Sliding mode control of the IRB 120 under actuator faults.")
  subparsers = parser.add_subparsers(dest="command", required=True)
  for name in SUBCOMMANDS:
    try:
      module = importlib.import_module(f"asmc_jax.cli.{name}")
    except ModuleNotFoundError as err:
      if err.name != f"asmc_jax.cli.{name}":
        raise
      continue
    module.add_parser(subparsers)
  return parser


def main(argv=None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  try:
    return int(args.run(args) or 0)
  except (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError,
          PermissionError) as err:
    print(f"asmc {args.command}: error: {err}", file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print(f"asmc {args.command}: interrupted; finished results are kept", file=sys.stderr)
    return 130


if __name__ == "__main__":
  sys.exit(main())

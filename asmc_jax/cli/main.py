"""``asmc``: the command-line entry point.

Each subcommand lives in its own module of this package with two functions,
``add_parser(subparsers)`` and ``run(args) -> int``. Building the parser
imports no JAX (``asmc --help`` answers at once); a subcommand imports what it
needs inside ``run``, after ``configure_runtime``. Errors in the user's input
(``ValueError``, missing files) print one line and exit with status 2.
"""

import argparse
import importlib
import sys
import textwrap
import time

from asmc_jax.cli import progress

SUBCOMMANDS = ("paper", "sweep", "tune")

# The library's choices, spelled here so that --help needs no JAX
# (tests/test_cli.py checks them against the library).
PLANTS = ("jax", "mjx")
ENGINES = ("xla", "fused", "auto")
DTYPES = ("float32", "float64")
SWITCHINGS = ("sign", "sat", "tanh")
INTEGRATORS = ("rk4", "semi_implicit_euler")


def choices_metavar(choices) -> str:
  """``{a,b,c}``, argparse's notation, for an option the library validates itself."""
  return "{" + ",".join(choices) + "}"


class HelpFormatter(argparse.HelpFormatter):
  """Keeps the description's line breaks (wrapping long lines) and shows defaults.

  A default is not shown where it is None or False (an optional input, a
  flag) or where the help text already names it.
  """

  def _fill_text(self, text, width, indent):
    return "\n".join(textwrap.fill(line, width, initial_indent=indent,
                                    subsequent_indent=indent) if line.strip() else ""
                     for line in text.splitlines())

  def _get_help_string(self, action):
    text = action.help or ""
    default = action.default
    if ("default" in text or default is None or default is False
        or default is argparse.SUPPRESS or not action.option_strings):
      return text
    return text + " (default: %(default)s)"


def version() -> str:
  from asmc_jax import __version__  # pylint: disable=import-outside-toplevel

  return f"asmc {__version__} (asmc-jax)"


def set_dtype(dtype: str) -> None:
  """Enables 64-bit JAX for ``dtype == "float64"``; call before any array is made."""
  if dtype not in DTYPES:
    raise ValueError(f"dtype={dtype!r} is not allowed; choose float32 or float64")
  configure_runtime("keep", dtype=dtype, cache=False)


def configure_runtime(cpu_devices="auto", dtype=None, cache=True) -> None:
  """``asmc_jax.configure`` as every subcommand uses it.

  Args:
    cpu_devices: the ``--cpu-devices`` value; None or "auto": one device per
      core (no effect on a GPU); "keep": leave the CPU as it is.
    dtype: "float32", "float64" or None (leave 64-bit mode as it is).
    cache: turn on the persistent compilation cache (``$ASMC_CACHE_DIR`` or
      ``~/.cache/asmc_jax``).
  """
  from asmc_jax import runtime  # pylint: disable=import-outside-toplevel

  if cpu_devices == "keep":
    cpu_devices = None
  elif cpu_devices is None:
    cpu_devices = "auto"
  runtime.configure(cache_dir="auto" if cache else None, cpu_devices=cpu_devices,
                    x64=None if dtype is None else dtype == "float64")


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
      prog="asmc", formatter_class=HelpFormatter,
      description="Sliding mode control of the IRB 120 under actuator faults.")
  parser.add_argument("--version", action="version", version=version())
  subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
  for name in SUBCOMMANDS:
    try:
      module = importlib.import_module(f"asmc_jax.cli.{name}")
    except ModuleNotFoundError as err:
      if err.name != f"asmc_jax.cli.{name}":
        raise
      continue
    module.add_parser(subparsers)
  for sub in subparsers.choices.values():  # defaults in every subcommand's --help
    sub.formatter_class = HelpFormatter
  return parser


def main(argv=None) -> int:
  started = time.perf_counter()
  parser = build_parser()
  args = parser.parse_args(argv)
  args.started = started  # for wall times that include imports and compilation
  try:
    return int(args.run(args) or 0)
  except (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError,
          PermissionError) as err:
    progress.stop_all()
    print(f"asmc {args.command}: error: {err}", file=sys.stderr)
    return 2
  except OSError as err:  # a full disk, an unreadable file: said, not a traceback
    progress.stop_all()
    where = f": {err.filename}" if err.filename else ""
    print(f"asmc {args.command}: error: {err.strerror or err}{where}", file=sys.stderr)
    return 1
  except KeyboardInterrupt:
    progress.stop_all()
    print(f"asmc {args.command}: interrupted; finished results are kept", file=sys.stderr)
    return 130


if __name__ == "__main__":
  sys.exit(main())

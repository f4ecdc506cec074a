"""Test session setup: float64 everywhere unless a test asks for float32; one compile
cache; a fast compile.

Enabling x64 here (not at import of the library) keeps the library's default
dtype JAX's own; tests that want float32 pass ``dtype=jnp.float32``. A test that
turns x64 off for the process (an in-process ``asmc`` call with a float32 run
does) gets it back on afterwards, so the tests that follow it on the same
worker, in whatever order xdist runs them, still see float64.

The in-process tests share a persistent compilation cache, so a function that
two test files (or the two ``pytest -n 2`` workers) compile alike is compiled
once: a fresh folder per session, made by the first process (the xdist
controller) and inherited by the workers through ``ASMC_TEST_CACHE_DIR``. Set
that variable yourself to keep the cache between sessions. Subprocess tests
(the CLI, the notebooks) choose their own caches.

The in-process tests compile with XLA's CPU backend optimisations off
(``TEST_XLA_FLAGS``): a test checks what a program computes, not how fast it
runs, and these programs are tiny to run but large to compile; it cuts their
compile time by about a third. Neither setting allows fast-math, but the
results can differ in the last bits (how multiply-adds are fused), so a
subprocess whose numbers must equal the in-process ones bit for bit passes
``IN_PROCESS_XLA_FLAGS``. Other subprocesses (the CLI tests, the notebooks,
which run longer simulations) compile as a user's process does, and so does
everything with ``ASMC_TEST_FULL_OPT=1``.
"""

import os
import shutil
import tempfile

import jax
import pytest

import asmc_jax as aj

CACHE_ENV = "ASMC_TEST_CACHE_DIR"
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
_created = []  # the folder this process made (and removes at the end)


def _compile_fast_in_this_process() -> str:
  """XLA reads ``$XLA_FLAGS`` once, at the process's first compile: make that
  compile here with ``TEST_XLA_FLAGS`` added, then put the variable back, so that
  subprocesses (the CLI tests, the notebooks' kernels) compile as users' do.
  Returns the flags this process compiles with."""
  saved = os.environ.get("XLA_FLAGS")
  if os.environ.get("ASMC_TEST_FULL_OPT", "") not in ("", "0"):
    return saved or ""
  os.environ["XLA_FLAGS"] = f"{saved or ''} {TEST_XLA_FLAGS}".strip()
  try:
    jax.jit(lambda x: x + 1)(0).block_until_ready()
    return os.environ["XLA_FLAGS"]
  finally:
    if saved is None:
      del os.environ["XLA_FLAGS"]
    else:
      os.environ["XLA_FLAGS"] = saved


# A subprocess whose numbers must equal this process's bit for bit compiles with these.
IN_PROCESS_XLA_FLAGS = _compile_fast_in_this_process()


@pytest.fixture(name="in_process_xla_flags")
def _in_process_xla_flags() -> str:
  """``IN_PROCESS_XLA_FLAGS`` for a test that starts such a subprocess."""
  return IN_PROCESS_XLA_FLAGS
jax.config.update("jax_enable_x64", True)


def pytest_configure(config):
  del config
  if not os.environ.get(CACHE_ENV):
    os.environ[CACHE_ENV] = tempfile.mkdtemp(prefix="asmc_jax_test_cache_")
    _created.append(os.environ[CACHE_ENV])
  aj.configure(cache_dir=os.environ[CACHE_ENV])


@pytest.fixture(autouse=True)
def _session_config_after_each_test():
  yield
  if not jax.config.jax_enable_x64:
    jax.config.update("jax_enable_x64", True)
  if jax.config.jax_compilation_cache_dir != os.environ[CACHE_ENV]:  # asmc's default cache
    aj.configure(cache_dir=os.environ[CACHE_ENV])


def pytest_unconfigure(config):
  del config
  for path in _created:
    shutil.rmtree(path, ignore_errors=True)

"""Test session setup: float64 everywhere unless a test asks for float32; one compile cache.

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
"""

import os
import shutil
import tempfile

import jax
import pytest

import asmc_jax as aj

CACHE_ENV = "ASMC_TEST_CACHE_DIR"
_created = []  # the folder this process made (and removes at the end)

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

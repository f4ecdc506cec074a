"""program_cache.cached_jit: a traced program kept on disk and read back by a fresh
instance (what a second process does), against ``jax.jit`` of the same function."""

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asmc_jax.engines import program_cache

TRACES = []  # one entry per trace of _weighted_sum


def _weighted_sum(x, pair, power, scale=2.0):
  TRACES.append(power)
  return {"sum": scale * jnp.sum(x ** power) + pair[0], "scaled": 3.0 * pair[1]}


def _inputs(size=4):
  return jnp.linspace(0.5, 2.0, size), (jnp.asarray(1.5), jnp.arange(3.0))


@pytest.fixture(name="folder")
def _folder(tmp_path, monkeypatch):
  monkeypatch.setattr(program_cache, "programs_folder", lambda: tmp_path)
  return tmp_path


def _entries(folder):
  return sorted(folder.glob("*" + program_cache.ENTRY_SUFFIX))


def _assert_same(got, want):
  for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
    np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
  assert jax.tree.structure(got) == jax.tree.structure(want)


def test_a_fresh_instance_reads_the_program_back_without_tracing(folder):
  x, pair = _inputs()
  want = jax.jit(_weighted_sum, static_argnames=("power",))(x, pair, power=3)
  first = program_cache.cached_jit(_weighted_sum, static_argnames=("power",))
  _assert_same(first(x, pair, power=3), want)
  assert len(_entries(folder)) == 1

  TRACES.clear()
  second = program_cache.cached_jit(_weighted_sum, static_argnames=("power",))
  _assert_same(second(x, pair, 3), want)  # positional or keyword: the same program
  assert TRACES == []
  second(x, pair, power=3)
  assert TRACES == [] and len(_entries(folder)) == 1


def test_a_new_static_value_or_shape_is_a_new_program(folder):
  x, pair = _inputs()
  fn = program_cache.cached_jit(_weighted_sum, static_argnames=("power",))
  fn(x, pair, power=3)
  TRACES.clear()
  _assert_same(fn(x, pair, power=2), _weighted_sum(x, pair, 2))
  longer, _ = _inputs(5)
  _assert_same(fn(longer, pair, power=3), _weighted_sum(longer, pair, 3))
  assert len(TRACES) >= 2 and len(_entries(folder)) == 3


def test_an_unreadable_entry_is_traced_again_and_rewritten(folder):
  x, pair = _inputs()
  program_cache.cached_jit(_weighted_sum, static_argnames=("power",))(x, pair, power=3)
  entry, = _entries(folder)
  entry.write_bytes(b"not a program")
  TRACES.clear()
  got = program_cache.cached_jit(_weighted_sum, static_argnames=("power",))(x, pair, power=3)
  _assert_same(got, _weighted_sum(x, pair, 3))
  assert TRACES and entry.read_bytes() != b"not a program"
  TRACES.clear()
  program_cache.cached_jit(_weighted_sum, static_argnames=("power",))(x, pair, power=3)
  assert TRACES == []


def test_without_a_cache_folder_or_under_a_transformation_it_is_jax_jit(tmp_path, monkeypatch):
  x, pair = _inputs()
  fn = program_cache.cached_jit(_weighted_sum, static_argnames=("power",))
  monkeypatch.setattr(program_cache, "programs_folder", lambda: None)
  _assert_same(fn(x, pair, power=3), _weighted_sum(x, pair, 3))
  monkeypatch.setattr(program_cache, "programs_folder", lambda: tmp_path)
  grad = jax.grad(lambda v: fn(v, pair, power=3)["sum"])(x)
  np.testing.assert_allclose(grad, 2.0 * 3 * x ** 2, rtol=1e-12)
  assert not _entries(tmp_path)


@pytest.mark.parametrize("wrapped", [jax.grad(_weighted_sum),
                                     functools.partial(_weighted_sum, power=3)])
def test_a_function_with_hidden_inputs_is_refused(wrapped):
  with pytest.raises(ValueError, match="closes over"):
    program_cache.cached_jit(wrapped)



def _negative_root(x, pair):
  if x.shape[0] > 3:
    raise ValueError(f"x has {x.shape[0]} entries; at most 3 are allowed")
  return jnp.sqrt(-x) + pair[0]


def test_the_functions_own_error_is_raised_as_jax_jit_raises_it(folder):
  x, pair = _inputs()
  fn = program_cache.cached_jit(_negative_root)
  with warnings.catch_warnings():
    warnings.simplefilter("error")  # no "cannot be kept on disk" warning first
    with pytest.raises(ValueError, match="x has 4 entries; at most 3"):
      fn(x, pair)
  assert not _entries(folder)


def _apply(x, fn):
  return fn(x)


def test_a_static_value_shown_by_its_address_keeps_the_program_off_the_disk(folder):
  x, _ = _inputs()
  fn = program_cache.cached_jit(_apply, static_argnames=("fn",))
  np.testing.assert_array_equal(fn(x, fn=jnp.sin), np.sin(x))
  np.testing.assert_array_equal(fn(x, fn=lambda v: 2 * v), 2 * x)
  assert not _entries(folder)

"""Closed-loop rollouts: sliding condition, adaptation law, batching, faults,
divergence, float32, compilation, and the paper's claims.

Compilation dominates the cost on CPU, so the tests share few shapes: one
short recorded config (``SHORT``) at batch sizes 1 and 3, one
float32 run, and the six paper rollouts once per module.
"""

import contextlib
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax.engines.xla import simulate_batch

SHORT = aj.RolloutConfig(horizon=1.0, transient=0.5, record_every=1)  # sat switching, RK4, 1 ms
DT = SHORT.dt
K, BOUNDARY, DELTA = 30.0, 0.2, 300.0  # the paper's k, a, delta (smc/asmc_gains)
# Sliding condition, eq. (26) with sat: over one sample the torque is held
# while e' moves, so the finite-difference s' departs from -K sat(s/a) by
# about alpha |e''| dt / 2 (~1.3 rad/s^2 at the start of the reaching phase,
# e'' ~ -165 rad/s^2); observed max 1.40 against |s'| = 30.
SLIDING_RATE_ATOL = 2000.0 * DT
# Reaching time of the boundary layer, (|s(0)| - a) / k from eq. (26);
# observed within 4 samples of the prediction.
REACH_TIME_ATOL = 10 * DT
# Same loop, same shapes, batched or not: identical up to round-off.
BATCH_RTOL = 1e-10
BATCH_ATOL = 1e-12
# psi_hat against its closed form dt * delta * sum |s|, eq. (11).
ADAPTATION_RTOL = 1e-12
# float32 vs float64, case 1 ASMC over 1 s: observed max |dq| = 1.3e-6 rad
# (float32 resolution of q ~ 3 rad is 2.4e-7; the closed loop damps the
# accumulated round-off instead of letting it grow).
FLOAT32_Q_ATOL = 1e-5
# alpha dt > 2 makes the sampled error dynamics unstable (alpha = 2100 diverges
# within 0.05 s, 1900 does not).
DIVERGING_ALPHA = 2500.0
ONSET = 0.3
SLIDING_Q0 = -0.3
# The paper's claims (Sec. 4), metric max |e| for t >= 1 s.
TRACKING_BOUND = 0.005
LOST_TRACKING = 0.05
CASE2_LOST_JOINTS = (0, 3, 4, 5)  # joints 1, 4, 5, 6


def _stack(*trees):
  return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def _sample(tree, i):
  return jax.tree.map(lambda x: x[i], tree)


@pytest.fixture(scope="module")
def robot():
  return aj.irb120()


@pytest.fixture(scope="module")
def batch(robot):
  """One mixed batch on the nominal plant (plant == model):

  0: SMC from q0 = -0.3 rad, healthy (sliding condition);
  1: ASMC with the case 2 fault starting at t = ONSET (adaptation law, onset);
  2: SMC with alpha dt > 2, healthy (diverges).
  """
  gains = _stack(aj.smc_gains(), aj.asmc_gains(), aj.smc_gains(alpha=DIVERGING_ALPHA))
  healthy = aj.healthy()
  fault = _stack(healthy, aj.pdt(aj.PAPER_CASES["case2"], ONSET), healthy)
  q0 = jnp.zeros((3, 6)).at[0].set(SLIDING_Q0)
  inputs = dict(gains=gains, fault=fault, q0=q0)
  result = aj.simulate(robot, robot, gains, fault, aj.paper_reference(), SHORT, q0=q0)
  return inputs, jax.tree.map(np.asarray, result)


# --- sliding condition and adaptation --------------------------------------------


def test_smc_sliding_condition_on_nominal_plant(batch):
  """s' = -K sat(s / a), eq. (26) with (27), when plant == model and no fault."""
  _, result = batch
  s = result.series.surface[0]
  rate = np.diff(s, axis=0) / DT
  expected = -K * np.clip(s[:-1] / BOUNDARY, -1.0, 1.0)
  np.testing.assert_allclose(rate, expected, rtol=0, atol=SLIDING_RATE_ATOL)


def test_smc_surface_reaches_boundary_layer_monotonically(batch):
  _, result = batch
  s = np.abs(result.series.surface[0])
  assert (s[0] > 5.0).all()  # a real reaching phase on every joint
  inside = s <= BOUNDARY
  assert inside[-1].all()
  for joint in range(6):
    reach = int(np.argmax(inside[:, joint]))
    assert (np.diff(s[:reach + 1, joint]) < 0).all(), joint
    assert inside[reach:, joint].all(), joint  # and stays in the layer
    predicted = (s[0, joint] - BOUNDARY) / K
    assert abs(reach * DT - predicted) <= REACH_TIME_ATOL, (joint, reach, predicted)


def test_smc_gain_is_constant_and_asmc_gain_follows_eq11(batch):
  _, result = batch
  np.testing.assert_array_equal(result.series.psi_hat[0], K)
  s, psi = result.series.surface[1], result.series.psi_hat[1]
  assert (np.diff(psi, axis=0) >= 0).all()
  assert (psi[-1] > psi[0]).all()
  np.testing.assert_array_equal(psi[0], 0.0)  # psi_hat(0) = 0 by default
  integral = DT * DELTA * np.cumsum(np.abs(s), axis=0)
  np.testing.assert_allclose(psi[1:], integral[:-1], rtol=ADAPTATION_RTOL)
  np.testing.assert_allclose(result.metrics.final_psi_hat[1], integral[-1],
                             rtol=ADAPTATION_RTOL)


def test_bounded_adaptive_law_projects_eq11_onto_psi_max():
  from asmc_jax.control import controllers  # pylint: disable=import-outside-toplevel
  gains = aj.asmc_gains(num_joints=3)
  psi_hat = jnp.array([10.0, 99.0, 200.0])
  args = (psi_hat, jnp.zeros(3), jnp.zeros(3), (jnp.full(3, 0.5), jnp.zeros(3), jnp.zeros(3)),
          DT)
  free = controllers.sliding_mode_law(gains, *args)
  bounded = controllers.sliding_mode_law(gains._replace(psi_max=jnp.full(3, 100.0)), *args)
  np.testing.assert_array_equal(bounded.psi_hat_next, np.minimum(free.psi_hat_next, 100.0))
  assert float(free.psi_hat_next[1]) > 100.0  # eq. (11) alone crosses the bound
  unbounded = controllers.sliding_mode_law(controllers.with_psi_max(gains), *args)
  jax.tree.map(np.testing.assert_array_equal, unbounded, free)


# --- faults -------------------------------------------------------------------------


def test_fault_is_healthy_before_onset(batch):
  _, result = batch
  series = result.series
  t, tau_c, tau_a = series.t[1], series.tau_c[1], series.tau_a[1]
  before = t < ONSET
  assert 0 < before.sum() < len(t)
  np.testing.assert_array_equal(tau_a[before], tau_c[before])
  phi = np.asarray(aj.PAPER_CASES["case2"])
  np.testing.assert_array_equal(tau_a[~before], phi * tau_c[~before])


# --- divergence ----------------------------------------------------------------------


def test_diverged_rollout_is_flagged_and_finite(batch):
  _, result = batch
  metrics = result.metrics
  np.testing.assert_array_equal(metrics.diverged, [False, False, True])
  assert 0.0 < metrics.divergence_time[2] < SHORT.horizon
  np.testing.assert_array_equal(metrics.divergence_time[:2], np.inf)
  for name, value in metrics._asdict().items():
    assert np.isfinite(value[2]).all(), name
  for name, value in result.series._asdict().items():
    assert np.isfinite(value[2]).all(), name


def test_masked_mean_ignores_diverged_rollout(batch):
  _, result = batch
  metrics = result.metrics
  for name in ("max_abs_error", "rms_error", "iae", "max_abs_tau"):
    values = getattr(metrics, name)
    mean = aj.masked_mean(jnp.asarray(values), jnp.asarray(metrics.diverged))
    np.testing.assert_allclose(mean, values[:2].mean(0), rtol=1e-12, err_msg=name)
  # the diverged rollout's torques are huge: leaving it out matters
  assert (metrics.max_abs_tau[2] > 10 * metrics.max_abs_tau[:2].max(0)).any()
  every = aj.masked_mean(jnp.asarray(metrics.iae), jnp.ones(3, bool))
  assert np.isnan(every).all()


# --- batching ------------------------------------------------------------------------


def test_batched_call_equals_unbatched_calls(robot, batch):
  inputs, batched = batch
  for i in range(len(batched.metrics.diverged)):
    single = aj.simulate(robot, robot, _sample(inputs["gains"], i),
                         _sample(inputs["fault"], i), aj.paper_reference(), SHORT,
                         q0=inputs["q0"][i])
    assert single.metrics.diverged.shape == (1,)
    for part in ("metrics", "series"):
      expected = getattr(batched, part)._asdict()
      for name, value in getattr(single, part)._asdict().items():
        np.testing.assert_allclose(value[0], expected[name][i], rtol=BATCH_RTOL,
                                   atol=BATCH_ATOL, err_msg=f"sample {i} {part}.{name}")


def test_batch_over_plant_parameters(robot):
  """A batched plant leaf (per-sample mass scale) against one plant per call."""
  scale = jnp.array([1.0, 1.2, 0.9])
  plants = jax.vmap(lambda f: aj.scale_parameters(robot, f))(scale)
  gains = aj.asmc_gains()
  fault = aj.pdt(aj.PAPER_CASES["case1"])
  batched = aj.simulate(plants, robot, gains, fault, aj.paper_reference(), SHORT)
  assert batched.series.q.shape == (3, SHORT.num_records, 6)
  for i in (1, 2):
    single = aj.simulate(_sample(plants, i), robot, gains, fault,
                         aj.paper_reference(), SHORT)
    np.testing.assert_allclose(single.series.q[0], batched.series.q[i],
                               rtol=BATCH_RTOL, atol=BATCH_ATOL)
  assert not np.allclose(batched.series.q[0], batched.series.q[1])


# --- compilation ----------------------------------------------------------------------


class _CompileCounter(logging.Handler):
  """Collects the compilations JAX logs under ``jax.log_compiles``."""

  def __init__(self):
    super().__init__(logging.DEBUG)
    self.compiled = []

  def emit(self, record):
    message = record.getMessage()
    if message.startswith("Compiling "):
      self.compiled.append(message[:120])


@contextlib.contextmanager
def _count_compilations():
  counter = _CompileCounter()
  logger = logging.getLogger("jax")
  logger.addHandler(counter)
  try:
    with jax.log_compiles():
      yield counter.compiled
  finally:
    logger.removeHandler(counter)


def _new_values(robot, scale):
  """Plant, gains, fault, reference and q0 that differ with ``scale``, as arrays."""
  reference = aj.paper_reference()
  return dict(plant=aj.scale_parameters(robot, scale),
              gains=aj.Gains(*(np.full(6, v * scale) for v in (12.0, 0.3, 1.0, 200.0))),
              fault=aj.pdt(np.asarray(aj.PAPER_CASES["case2"]) * scale, 0.2 * scale),
              reference=reference._replace(amplitude=scale * reference.amplitude),
              q0=np.full(6, 0.1 * scale))


def _simulate_new(robot, values):
  result = aj.simulate(values["plant"], robot, values["gains"], values["fault"],
                       values["reference"], SHORT, q0=values["q0"])
  return jax.block_until_ready(result)


def test_second_call_with_new_values_does_not_recompile(robot):
  first = aj.simulate(aj.scale_parameters(robot, 1.1), robot, aj.asmc_gains(),
                      aj.pdt(aj.PAPER_CASES["case1"]), aj.paper_reference(), SHORT,
                      q0=np.zeros(6))
  cache_size = simulate_batch._cache_size()
  # Gains as arrays where the first call had Python scalars: the rollout is
  # not compiled again (converting a new kind of input may compile a copy).
  second_values = jax.block_until_ready(_new_values(robot, 0.95))
  with _count_compilations() as compiled:
    second = _simulate_new(robot, second_values)
  assert not [c for c in compiled if "simulate_batch" in c], compiled
  assert simulate_batch._cache_size() == cache_size
  # The same kinds of input with other values: nothing compiles at all.
  third_values = jax.block_until_ready(_new_values(robot, 0.9))
  with _count_compilations() as compiled:
    third = _simulate_new(robot, third_values)
  assert compiled == []
  assert simulate_batch._cache_size() == cache_size
  with _count_compilations() as compiled:
    jax.jit(lambda x: x + 1)(np.zeros(7))
  assert compiled, "the counter must see a compilation"
  assert not np.allclose(first.series.q, second.series.q)
  assert not np.allclose(second.series.q, third.series.q)


# --- precision -------------------------------------------------------------------------


def _case1_asmc(dtype):
  model = aj.irb120(dtype)
  return aj.simulate(aj.scale_parameters(model, 1.1), model, aj.asmc_gains(dtype=dtype),
                     aj.pdt(aj.PAPER_CASES["case1"], dtype=dtype),
                     aj.paper_reference(dtype), SHORT)


def test_float32_rollout_agrees_with_float64():
  single = _case1_asmc(jnp.float32)
  double = _case1_asmc(jnp.float64)
  assert single.series.q.dtype == jnp.float32
  assert double.series.q.dtype == jnp.float64
  assert not single.metrics.diverged.any()
  dq = np.abs(np.asarray(single.series.q, np.float64) - np.asarray(double.series.q))
  assert dq.max() < FLOAT32_Q_ATOL, dq.max()


# --- the paper's case study -------------------------------------------------------------


@pytest.fixture(scope="module")
def paper_errors(robot):
  """max |e| for t >= 1 s of the six paper rollouts, {(case, controller): (6,)}."""
  cases = ("normal", "case1", "case2")
  keys = [(c, g) for g in ("smc", "asmc") for c in cases]
  phi = jnp.array([aj.PAPER_CASES[c] for c, _ in keys])
  gains = _stack(*[aj.smc_gains() if g == "smc" else aj.asmc_gains() for _, g in keys])
  config = aj.RolloutConfig(record_every=0)
  assert config.horizon == 4.0 and config.transient == 1.0 and config.dt == 1e-3
  result = aj.simulate(aj.scale_parameters(robot, 1.1), robot, gains,
                       aj.pdt(phi), aj.paper_reference(), config)
  assert not result.metrics.diverged.any()
  errors = np.asarray(result.metrics.max_abs_error)
  return dict(zip(keys, errors))


def test_paper_normal_case_both_track(paper_errors):
  for controller in ("smc", "asmc"):
    errors = paper_errors["normal", controller]
    assert (errors < TRACKING_BOUND).all(), (controller, errors)


def test_paper_case1_asmc_beats_smc_on_every_joint(paper_errors):
  smc, asmc = paper_errors["case1", "smc"], paper_errors["case1", "asmc"]
  assert (asmc < smc).all(), (smc, asmc)


def test_paper_case2_smc_loses_tracking_and_asmc_does_not(paper_errors):
  smc, asmc = paper_errors["case2", "smc"], paper_errors["case2", "asmc"]
  assert (smc[list(CASE2_LOST_JOINTS)] > LOST_TRACKING).all(), smc
  assert (asmc < TRACKING_BOUND).all(), asmc

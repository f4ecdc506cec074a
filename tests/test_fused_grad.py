"""Reverse mode through the fused engine against the XLA rollout and finite differences.

The adjoint (``asmc_jax.engines.fused.engine``'s ``custom_vjp``) runs here as XLA vector code
and in Pallas' interpreter (the GPU kernel's plumbing); the Triton form is
only lowered. Two links of the IRB 120, float64, 30 samples, K = 7 (so the
last segment has identity steps), gains inside the boundary layer (so
d/da is not zero), the bounded adaptive law binding on some joints, and a
pair of rollouts of which one diverges (``MIXED``). Last, the batch buckets:
batches of one bucket compile once, and a batch of 5 run padded to 8 gives
the unpadded metrics and gradients.
"""

import dataclasses
import functools
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax.engines.fused import engine as fused
from asmc_jax.dynamics import dh

RTOL = 1e-8  # float64, fused adjoint vs XLA reverse mode
FD_RTOL = 1e-5  # central differences, step 1e-6 relative

CONFIG = aj.RolloutConfig(horizon=0.03, transient=0.01, record_every=0, checkpoint_every=7)
# max |q| of the two rollouts is about 0.028 and 0.022 rad: the first diverges late in the
# horizon (after the transient), the second never (asserted where it is used).
MIXED = dataclasses.replace(CONFIG, position_limit=0.025)
# Gains.psi_max of the bounded adaptive law: it binds on (0, 0) and (1, 0) (asserted).
PSI_MAX = jnp.array([[45.0, 1e3], [12.0, 22.0]])


def _two_link(robot):
  return jax.tree.map(lambda x: x if x.ndim == 0 else x[:2], robot)


def _inputs(batch=2, bounded=False):
  nominal = _two_link(aj.irb120(jnp.float64))
  plant = aj.random_parameter_errors(jax.random.key(5), nominal, 0.1, batch)
  tile = lambda tree: jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), tree)
  gains = aj.Gains(alpha=jnp.array([[15.0, 12.0], [9.0, 15.0]]),
                   boundary=jnp.array([[8.0, 10.0], [12.0, 6.0]]),
                   psi0=jnp.array([[30.0, 20.0], [5.0, 0.0]]),
                   delta=jnp.array([[300.0, 0.0], [100.0, 300.0]]))
  if bounded:
    gains = gains._replace(psi_max=PSI_MAX)
  fault = aj.Fault(jnp.array([[0.5, 0.8], [0.9, 0.6]]), jnp.array([0.0, 0.01]))
  reference = tile(aj.Sinusoid(jnp.array([2.0, 1.5]), jnp.full(2, jnp.pi), jnp.zeros(2),
                               jnp.zeros(2)))
  return dict(plant=plant, model=tile(nominal), gains=gains, fault=fault, reference=reference)


def _loss(metrics):
  """A scalar of every differentiable metric."""
  return (jnp.sum(metrics.ise) + jnp.sum(metrics.iae) + jnp.sum(metrics.soft_max_error)
          + 1e-4 * jnp.sum(metrics.tau_sq_integral) + 1e-3 * jnp.sum(metrics.tau_variation)
          + 1e-3 * jnp.sum(metrics.final_psi_hat) + jnp.sum(metrics.rms_error)
          + jnp.sum(metrics.max_abs_error))


WRT = ("gains", "fault", "plant", "model", "reference")


def _fused_loss(config, backend, wrt_values, inputs, backward_form="one_kernel"):
  merged = dict(inputs, **wrt_values)
  return _loss(fused.simulate_fused(**merged, config=config, block=2, backend=backend,
                                    validate=False, backward_form=backward_form).metrics)


def _xla_loss(config, wrt_values, inputs):
  merged = dict(inputs, **wrt_values)
  return _loss(aj.simulate(**merged, config=config).metrics)


@functools.lru_cache(maxsize=None)
def _xla_value_and_grad(config):
  """The reference: XLA reverse mode, bounded law, on the ``_inputs(bounded=True)`` pair."""
  inputs = _inputs(bounded=True)
  wrt = {k: inputs[k] for k in WRT}
  return jax.jit(jax.value_and_grad(functools.partial(_xla_loss, config)))(wrt, inputs)


def _symmetric_inertia(grads):
  """Inertia tensors are symmetric: the engines split d/dI_kl and d/dI_lk
  differently, and only their sum (a symmetric perturbation) is defined."""
  sym = lambda g: g + jnp.swapaxes(g, -1, -2)
  if not isinstance(grads, dict):
    return grads
  return {k: v._replace(inertia=sym(v.inertia)) if isinstance(v, aj.Robot) else v
          for k, v in grads.items()}


def _assert_trees_close(got, expected, rtol):
  got, expected = _symmetric_inertia(got), _symmetric_inertia(expected)
  for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(got)[0],
                          jax.tree.leaves(expected)):
    a, b = np.asarray(a), np.asarray(b)
    scale = np.max(np.abs(b)) + 1e-300
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * scale,
                               err_msg=jax.tree_util.keystr(path))


@pytest.mark.parametrize("backend, backward_form", [("xla", "one_kernel"),
                                                   ("interpret", "one_kernel"),
                                                   ("interpret", "split"),
                                                   ("interpret", "staged"),
                                                   ("interpret", "staged_loop")])
def test_fused_gradient_matches_xla_reverse_mode(backend, backward_form):
  """Bounded law, one rollout of the pair diverging: the value and the gradient."""
  inputs = _inputs(bounded=True)
  diverged = aj.simulate(**inputs, config=MIXED).metrics.diverged
  np.testing.assert_array_equal(np.asarray(diverged), [True, False])
  wrt = {k: inputs[k] for k in WRT}
  value, got = jax.jit(jax.value_and_grad(functools.partial(
      _fused_loss, MIXED, backend, backward_form=backward_form)))(wrt, inputs)
  expected_value, expected = _xla_value_and_grad(MIXED)
  np.testing.assert_allclose(float(value), float(expected_value), rtol=RTOL)
  _assert_trees_close(got, expected, RTOL)
  # Not vacuous: every gain and the fault of both rollouts move the loss; the bound
  # moves it where it binds.
  gains = got["gains"]
  for leaf in [gains.alpha, gains.boundary, gains.psi0, gains.delta, got["fault"].phi]:
    assert np.all(np.abs(np.asarray(leaf)) > 0)
  assert np.all(np.abs(np.asarray(gains.psi_max)[:, 0]) > 0)


@pytest.mark.parametrize("backward_form", ["staged", "staged_loop"])
def test_staged_gradient_of_the_gains_alone_matches_xla_reverse_mode(backward_form):
  """Only the gains differentiated: the plant's dynamics read none of them, so the RK4
  stage kernels carry no parameter cotangents."""
  inputs = _inputs(bounded=True)
  value, got = jax.jit(jax.value_and_grad(lambda gains: _fused_loss(
      MIXED, "interpret", {"gains": gains}, inputs, backward_form)))(inputs["gains"])
  expected_value, expected = _xla_value_and_grad(MIXED)
  np.testing.assert_allclose(float(value), float(expected_value), rtol=RTOL)
  _assert_trees_close(got, expected["gains"], RTOL)


def test_bounded_adaptive_law_caps_psi_hat():
  """psi_hat <= psi_max (``Gains.psi_max``) and the bound binds on some joints. (Its
  gradient: the tests above and below.)"""
  free = aj.simulate(**_inputs(), config=CONFIG).metrics.final_psi_hat
  capped = aj.simulate(**_inputs(bounded=True), config=CONFIG).metrics.final_psi_hat
  np.testing.assert_array_equal(capped, np.minimum(free, PSI_MAX))
  binds = np.asarray(free) > np.asarray(PSI_MAX)
  np.testing.assert_array_equal(binds[:, 0], [True, True])


def test_fused_gradient_matches_central_differences():
  inputs = _inputs(bounded=True)
  loss = jax.jit(lambda w: _fused_loss(CONFIG, "xla", w, inputs))
  grad = jax.jit(jax.grad(lambda w: _fused_loss(CONFIG, "xla", w, inputs)))
  wrt = {"gains": inputs["gains"], "fault": inputs["fault"], "plant": inputs["plant"]}
  g = grad(wrt)
  picks = [("gains", lambda t: t.alpha, (0, 1)), ("gains", lambda t: t.boundary, (1, 0)),
           ("gains", lambda t: t.psi0, (0, 0)), ("gains", lambda t: t.delta, (1, 1)),
           ("gains", lambda t: t.psi_max, (0, 0)), ("gains", lambda t: t.psi_max, (1, 0)),
           ("fault", lambda t: t.phi, (0, 0)), ("plant", lambda t: t.mass, (0, 1)),
           ("plant", lambda t: t.dh_a, (1, 0))]
  for group, field, index in picks:
    x = field(wrt[group])[index]
    h = 1e-6 * max(abs(float(x)), 1.0)
    shift = lambda d: {**wrt, group: jax.tree.map(
        lambda leaf: leaf.at[index].add(d) if leaf is field(wrt[group]) else leaf, wrt[group])}
    numeric = (float(loss(shift(h))) - float(loss(shift(-h)))) / (2 * h)
    analytic = float(field(g[group])[index])
    assert analytic != 0.0, (group, index)
    assert analytic == pytest.approx(numeric, rel=FD_RTOL, abs=1e-9), (group, index)


@pytest.mark.parametrize("bounded, backward_form", [(False, "one_kernel"), (True, "one_kernel"),
                                                   (False, "split"), (False, "staged"),
                                                   (False, "staged_loop")])
def test_fused_gradient_kernels_lower_to_triton_for_cuda(bounded, backward_form):
  inputs = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), _inputs())
  if bounded:  # the projected adaptive law, Gains.psi_max
    inputs["gains"] = inputs["gains"]._replace(psi_max=jnp.full((2, 2), 40.0, jnp.float32))
  # The form as RolloutConfig.backward_form (the tuning spec's rollout.backward_form).
  config = aj.RolloutConfig(horizon=0.01, transient=0.0, record_every=0,
                            backward_form=backward_form)

  def loss(gains):
    return _loss(fused.simulate_fused(**dict(inputs, gains=gains), config=config, block=2,
                                      backend="triton", validate=False).metrics)

  text = jax.jit(jax.grad(loss)).trace(inputs["gains"]).lower(
      lowering_platforms=("cuda",)).as_text()
  # The checkpointing forward, and the backward kernel (split: replay and reverse;
  # staged: replay and the VJPs of finish, of one RK4 stage and of the controller;
  # staged_loop: the same with the VJP of all four stages as one kernel).
  kernels = {"one_kernel": 2, "split": 3, "staged": 5, "staged_loop": 5}[backward_form]
  assert text.count('ir = "') == kernels
  if backward_form in fused.STAGED_FORMS:
    # XLA slices out only each segment's checkpoint; the kernels read every sample's rows
    # of the segment's buffers in place (no copy per sample).
    assert text.count("stablehlo.dynamic_slice") == 1


def test_tuning_gradient_on_the_fused_engine_matches_the_xla_engine():
  """``tuning.loss_and_grad(engine="fused")``: the per-rollout gradients from one adjoint pass."""
  from asmc_jax import tuning  # pylint: disable=import-outside-toplevel
  inputs = _inputs()
  scenarios = tuning.Scenarios(plant=inputs["plant"], fault=inputs["fault"])
  model = jax.tree.map(lambda x: x[0], inputs["model"])
  reference = jax.tree.map(lambda x: x[0], inputs["reference"])
  gains = jax.tree.map(lambda x: x[0], inputs["gains"])
  # Every term, and budgets the batch breaks (with multipliers): the budgets' share of
  # the gradient reaches the fused adjoint as a second per-rollout cotangent.
  loss = tuning.LossSpec(risk="cvar", cvar_fraction=0.5, chattering_weight=0.1,
                         effort_weight=0.1, max_error_weight=0.3, band_weight=0.5,
                         chattering_budget=1.0, effort_budget=1e-3,
                         constraint="augmented_lagrangian")
  norms = jnp.ones(len(tuning.Terms._fields))
  multipliers = jnp.asarray([0.5, 0.2])
  (value_x, aux_x), grad_x = tuning.loss_and_grad(gains, scenarios, model, reference, norms,
                                                  CONFIG, loss, "xla", None, multipliers)
  (value_f, aux_f), grad_f = tuning.loss_and_grad(gains, scenarios, model, reference, norms,
                                                  CONFIG, loss, "fused", None, multipliers)
  assert np.all(np.asarray(aux_x.violation) > 0)
  np.testing.assert_allclose(float(value_f), float(value_x), rtol=1e-12)
  np.testing.assert_array_equal(np.asarray(aux_f.dropped), np.asarray(aux_x.dropped))
  _assert_trees_close(grad_f, grad_x, RTOL)
  forward, _ = tuning.evaluate(gains, scenarios, model, reference, norms, CONFIG, loss, "fused",
                               None, multipliers)
  np.testing.assert_allclose(float(forward), float(value_x), rtol=1e-12)


def test_xla_reverse_mode_with_rematerialised_blocks_equals_plain_reverse_mode():
  """``checkpoint_every > 0`` (blocks of ``jax.checkpoint``) changes memory, not the gradient."""
  _, plain = _xla_value_and_grad(dataclasses.replace(MIXED, checkpoint_every=0))
  _assert_trees_close(_xla_value_and_grad(MIXED)[1], plain, 1e-12)


# --- Batch buckets: B = 5 runs padded to 8 -----------------------------------------

BUCKET_RTOL = 1e-12  # float64, padded vs unpadded: the same per-rollout arithmetic


def _batch_of(batch):
  """``_inputs`` grown to ``batch`` rollouts, each with its own plant and gains."""
  inputs = _inputs()
  rows = np.arange(batch) % 2
  take = lambda tree: jax.tree.map(lambda x: x[rows], tree)
  scale = 1.0 + 0.05 * jnp.arange(batch)[:, None]
  nominal = _two_link(aj.irb120(jnp.float64))
  return dict(plant=aj.random_parameter_errors(jax.random.key(6), nominal, 0.1, batch),
              model=take(inputs["model"]),
              gains=jax.tree.map(lambda x: x[rows] * scale, inputs["gains"]),
              fault=take(inputs["fault"]), reference=take(inputs["reference"]))


def test_bucket_size_is_a_power_of_two_then_a_multiple_of_the_bucket():
  sizes = [fused.bucket_size(b, 1024) for b in (1, 5, 8, 9, 1000, 1025, 3000)]
  assert sizes == [1, 8, 8, 16, 1024, 2048, 3072]
  assert fused.bucket_size(5, 16384, minimum=32) == 32
  assert fused.bucket_size(40000, 16384, minimum=32) == 49152
  assert fused.bucket_size(5, 0) == 5
  assert fused.bucket_size(5, fused.DEFAULT_BATCH_BUCKET["xla"]) == 8


def test_padded_rows_pass_no_cotangent():
  """The adjoint itself gives rows whose metrics are unused a zero cotangent
  (here with nothing padded: B = 8 run as it is, loss of the first 5)."""
  inputs = _batch_of(8)

  def loss(wrt):
    metrics = fused.simulate_fused(**dict(inputs, **wrt), config=CONFIG, backend="xla",
                                   validate=False, batch_bucket=0).metrics
    return _loss(jax.tree.map(lambda x: x[:5], metrics))

  grads = jax.grad(loss)({k: inputs[k] for k in ("gains", "reference")})
  for leaf in jax.tree.leaves(grads):
    np.testing.assert_array_equal(np.asarray(leaf[5:]), 0.0)
    assert np.all(np.abs(np.asarray(leaf[:5])) > 0)


def _fused_batch_compiles(caplog, fn):
  """``fn()`` and how many programs of the fused engine's jit it compiles."""
  caplog.clear()
  with jax.log_compiles(), caplog.at_level(logging.WARNING):
    result = fn()
  compiles = sum(r.getMessage().startswith("Compiling jit(_fused_batch)")
                 for r in caplog.records)
  return result, compiles


def test_batch_buckets_compile_once_and_change_no_result(caplog):
  """B = 5 then 7 (one bucket, 8): one compile, or two (the forward with
  checkpoints, the backward) for an eager ``jax.grad``; without buckets, one per B.
  B = 5 padded to 8 gives the metrics and the gradients of B = 5 run as it is, for
  per-rollout gains (alpha, psi0: (B, n)), shared ones (boundary, delta: (n,)) and a
  shared reference broadcast by ``simulate``: the padding rows add to none of them."""
  config = dataclasses.replace(CONFIG, horizon=0.02)  # a program no other test compiled

  def forward(batch, bucket=None):
    return lambda: fused.simulate_fused(**_batch_of(batch), config=config, backend="xla",
                                        batch_bucket=bucket).metrics

  def gradient(batch, bucket=None):
    inputs = _batch_of(batch)
    gains = inputs["gains"]
    wrt = {"gains": gains._replace(boundary=gains.boundary[1], delta=gains.delta[1]),
           "reference": jax.tree.map(lambda x: x[0], inputs["reference"])}
    loss = lambda wrt: _loss(aj.simulate(**dict(inputs, **wrt), config=config, engine="fused",
                                         batch_bucket=bucket).metrics)
    return lambda: jax.grad(loss)(wrt)

  calls = [forward(5), forward(7), gradient(5), gradient(7), forward(5, 0), forward(7, 0),
           gradient(5, 0)]
  results, compiles = zip(*[_fused_batch_compiles(caplog, call) for call in calls])
  assert list(compiles) == [1, 0, 2, 0, 1, 1, 2]
  padded, exact = results[0], results[4]
  for name in aj.Metrics._fields:
    a, b = np.asarray(getattr(padded, name)), np.asarray(getattr(exact, name))
    assert a.shape == b.shape, name
    np.testing.assert_allclose(a, b, rtol=BUCKET_RTOL, atol=0.0, err_msg=name)
  padded, exact = results[2], results[6]
  assert padded["gains"].alpha.shape == (5, 2) and padded["gains"].delta.shape == (2,)
  _assert_trees_close(padded, exact, BUCKET_RTOL)
  for leaf in jax.tree.leaves(padded["gains"]):
    assert np.all(np.abs(np.asarray(leaf)) > 0)


@pytest.mark.parametrize("backend", ["xla", "interpret"])
def test_forward_mode_matches_xla_jvp(backend):
  """``derivatives="forward"``: ``jax.jvp`` through the fused engine (no adjoint) equals
  the XLA engine's forward mode, in a direction moving every gain and phi."""
  inputs = _inputs()
  primals = (inputs["gains"], inputs["fault"])
  tangents = (jax.tree.map(jnp.ones_like, inputs["gains"]),
              inputs["fault"]._replace(phi=jnp.full_like(inputs["fault"].phi, 0.5),
                                       onset=jnp.zeros_like(inputs["fault"].onset)))

  def fused_loss(gains, fault):
    return _loss(fused.simulate_fused(**dict(inputs, gains=gains, fault=fault), config=CONFIG,
                                      block=2, backend=backend, validate=False,
                                      derivatives="forward").metrics)

  def xla_loss(gains, fault):
    return _loss(aj.simulate(**dict(inputs, gains=gains, fault=fault), config=CONFIG).metrics)

  value, tangent = jax.jit(lambda: jax.jvp(fused_loss, primals, tangents))()
  expected_value, expected_tangent = jax.jit(lambda: jax.jvp(xla_loss, primals, tangents))()
  np.testing.assert_allclose(value, expected_value, rtol=RTOL)
  np.testing.assert_allclose(tangent, expected_tangent, rtol=RTOL)
  assert abs(float(tangent)) > 0


def test_forward_mode_lowers_to_one_triton_kernel_for_cuda():
  inputs = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), _inputs())
  config = aj.RolloutConfig(horizon=0.01, transient=0.0, record_every=0)

  def loss(gains):
    return _loss(fused.simulate_fused(**dict(inputs, gains=gains), config=config, block=2,
                                      backend="triton", validate=False,
                                      derivatives="forward").metrics)

  ones = jax.tree.map(jnp.ones_like, inputs["gains"])
  text = jax.jit(lambda g: jax.jvp(loss, (g,), (ones,))).trace(inputs["gains"]).lower(
      lowering_platforms=("cuda",)).as_text()
  assert text.count('ir = "') == 1  # primal and tangent in one kernel


def test_auto_backend_runs_the_adjoint_as_xla_vector_code_beside_a_kernel_forward(monkeypatch):
  """``backend="auto"`` on a GPU: the Triton forward where it compiles, the adjoint as XLA
  vector code. The choice is checked with a GPU faked, the plumbing of a kernel forward
  with an XLA adjoint on this CPU (the interpreter standing in for Triton): the forward is
  the kernel's, the gradient the XLA adjoint's, with no kernel in its program."""
  monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
  irb120 = aj.irb120()
  seven_joints = jax.tree.map(lambda x: x if x.ndim == 0 else jnp.concatenate([x, x[:1]]),
                              irb120)
  assert seven_joints.num_joints == 7
  assert fused.resolve_backends("auto", irb120) == ("triton", "xla")
  assert fused.resolve_backends("auto", seven_joints) == ("xla", "xla")
  assert fused.resolve_backends("auto", dh.as_chain(irb120)) == ("xla", "xla")
  assert fused.resolve_backends("triton", seven_joints) == ("triton", "triton")
  monkeypatch.undo()

  inputs = _inputs()
  run = lambda gains: fused._fused_batch(
      inputs["plant"], inputs["model"], gains, inputs["fault"], inputs["reference"],
      jnp.zeros((2, 2)), jnp.zeros((2, 2)), config=CONFIG, block=2, num_warps=1,
      stage_form="loop", backend="interpret", adjoint_backend="xla")
  loss = lambda gains: _loss(run(gains))
  assert "pallas_call" in str(jax.make_jaxpr(run)(inputs["gains"]))
  assert "pallas_call" not in str(jax.make_jaxpr(jax.grad(loss))(inputs["gains"]))
  value, grad = jax.value_and_grad(loss)(inputs["gains"])
  expected_value, expected_grad = jax.value_and_grad(
      lambda g: _fused_loss(CONFIG, "xla", {"gains": g}, inputs))(inputs["gains"])
  np.testing.assert_allclose(float(loss(inputs["gains"])), float(expected_value), rtol=1e-12)
  np.testing.assert_allclose(float(value), float(expected_value), rtol=1e-12)
  _assert_trees_close(grad, expected_grad, 1e-12)

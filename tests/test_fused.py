"""The one-kernel rollout (``asmc_jax.engines.fused.engine``) against ``rollout``.

CI has no GPU: the kernel runs in Pallas' interpreter (``backend="interpret"``,
which exercises its table and padding) and as XLA vector code
(``backend="xla"``); the Triton form is only lowered for CUDA. The checks use
the first two links of the IRB 120 (the code is generic in n) and short
horizons; the 6-joint arm is checked by the sweep tests (``test_sweep.py``).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax.engines.fused import engine as fused
from asmc_jax.engines import table

TOLERANCE = 1e-10  # float64, relative


def _two_link(robot):
  return jax.tree.map(lambda x: x if x.ndim == 0 else x[:2], robot)


def _inputs(batch, dtype=jnp.float64):
  nominal = _two_link(aj.irb120(dtype))
  plant = aj.random_parameter_errors(jax.random.key(3), nominal, 0.1, batch)
  tile = lambda tree: jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), tree)
  gains = tile(aj.asmc_gains(num_joints=2, dtype=dtype))
  fault = aj.Fault(jnp.array([[0.5, 0.8]] * batch, dtype), jnp.linspace(0.0, 0.05, batch, dtype=dtype))
  reference = tile(aj.Sinusoid(jnp.array([2.0, 1.5], dtype), jnp.full(2, jnp.pi, dtype),
                               jnp.zeros(2, dtype), jnp.zeros(2, dtype)))
  return plant, tile(nominal), gains, fault, reference


@pytest.mark.parametrize("stage_form, backend", [("loop", "interpret"),
                                                 ("unrolled", "interpret"), ("loop", "xla")])
def test_fused_matches_rollout(stage_form, backend):
  config = aj.RolloutConfig(horizon=0.06, transient=0.02, record_every=0)
  inputs = _inputs(3)
  expected = aj.simulate(*inputs, config=config).metrics
  got = fused.simulate_fused(*inputs, config=config, block=2, stage_form=stage_form,
                             backend=backend).metrics
  for name in aj.Metrics._fields:
    a, b = np.asarray(getattr(got, name)), np.asarray(getattr(expected, name))
    assert a.shape == b.shape, name
    if a.dtype == bool:
      np.testing.assert_array_equal(a, b, err_msg=name)
    else:
      np.testing.assert_allclose(a, b, rtol=TOLERANCE, atol=1e-14, err_msg=name)


@pytest.mark.parametrize("backend", ["interpret", "xla"])
def test_fused_divergence_matches_rollout(backend):
  config = aj.RolloutConfig(horizon=0.05, transient=0.0, record_every=0, position_limit=0.01)
  inputs = _inputs(2)
  expected = aj.simulate(*inputs, config=config).metrics
  got = fused.simulate_fused(*inputs, config=config, block=2, backend=backend).metrics
  np.testing.assert_array_equal(np.asarray(got.diverged), np.asarray(expected.diverged))
  np.testing.assert_allclose(np.asarray(got.divergence_time),
                             np.asarray(expected.divergence_time))
  assert bool(np.all(np.asarray(got.diverged)))


def test_engine_table_resolves_auto_and_names_what_is_unmet():
  reference = aj.paper_reference()
  loop = dict(plant="jax", record_every=0, reference=reference)
  assert table.resolve("auto", **loop, batch=4096, platform="gpu") == "fused"
  assert table.resolve("auto", **loop, batch=4096, platform="cpu") == "xla"
  assert table.resolve("auto", **loop, batch=table.AUTO_FUSED_MIN_BATCH - 1,
                       platform="gpu") == "xla"
  assert table.resolve("auto", plant="mjx", record_every=0, reference=reference,
                       batch=4096, platform="gpu") == "xla"
  assert table.resolve("auto", plant="jax", record_every=1, reference=reference,
                       batch=4096, platform="gpu") == "xla"
  assert table.resolve("fused", **loop, batch=1, platform="cpu") == "fused"
  assert table.unmet("xla", plant="mjx", record_every=5, reference=reference) == []
  assert [m.option for m in table.unmet("fused", plant="mjx", record_every=5,
                                        reference=object())] == [
      "plant", "record_every", "reference"]
  with pytest.raises(ValueError, match=r"run.engine='fused' is not allowed: it needs "
                     r"simulation.plant='jax', got 'mjx'"):
    table.check("fused", plant="mjx", record_every=0, where="run.engine",
                names={"plant": "simulation.plant"})
  with pytest.raises(ValueError, match="engine='gpu'"):
    table.check("gpu", plant="jax", record_every=0)
  assert set(table.CHOICES) == set(table.ENGINES) | {"auto"}


def test_fused_rejects_unsupported_config():
  inputs = _inputs(2)
  with pytest.raises(ValueError, match="record_every"):
    fused.simulate_fused(*inputs, config=aj.RolloutConfig(horizon=0.01, transient=0.0, record_every=1))
  config = aj.RolloutConfig(horizon=0.01, transient=0.0, record_every=0)
  bad = [(dict(block=3), "block"), (dict(stage_form="scan"), "stage_form='scan'"),
         (dict(backend="cuda"), "backend='cuda'"),
         (dict(backward_form="two"), "backward_form='two'"),
         (dict(derivatives="both"), "derivatives='both'")]
  for kwargs, message in bad:
    with pytest.raises(ValueError, match=message):
      fused.simulate_fused(*inputs, config=config, **kwargs)
  # The staged adjoint is cut at RK4's stages: other integrators are refused where it runs.
  euler = aj.RolloutConfig(horizon=0.01, transient=0.0, record_every=0,
                           integrator="semi_implicit_euler", backward_form="staged")
  for kwargs, message in [(dict(config=euler), "integrator='semi_implicit_euler'"),
                          (dict(config=config, stage_form="unrolled"), "stage_form='unrolled'")]:
    with pytest.raises(ValueError, match=f"backward_form='staged' needs .*{message}"):
      fused.simulate_fused(*inputs, **dict(dict(backend="interpret", backward_form="staged"),
                                           **kwargs))
  fused.simulate_fused(*inputs, config=euler, backend="xla")  # XLA's adjoint takes any


@pytest.mark.parametrize("integrator, stage_form, substeps, requested, expected", [
    ("rk4", "loop", 1, "auto", "staged_loop"),
    ("rk4", "unrolled", 1, "auto", "one_kernel"),
    ("rk4", "loop", 2, "auto", "one_kernel"),
    ("semi_implicit_euler", "loop", 1, "auto", "one_kernel"),
    ("rk4", "loop", 1, "split", "split")])
def test_auto_backward_form_is_staged_loop_where_its_cut_applies(integrator, stage_form, substeps,
                                                            requested, expected):
  config = aj.RolloutConfig(horizon=0.01, transient=0.0, record_every=0,
                            integrator=integrator, plant_substeps=substeps)
  assert aj.RolloutConfig().backward_form == "auto"
  assert fused.resolve_backward_form(requested, config, stage_form) == expected


def test_auto_backward_form_reaches_the_kernel_as_staged_loop(monkeypatch):
  """The default config's adjoint form arrives at the kernel resolved (Pallas' interpreter)."""
  seen = []
  real = fused._fused_batch
  monkeypatch.setattr(fused, "_fused_batch",
                      lambda *a, **kw: seen.append(kw["backward_form"]) or real(*a, **kw))
  config = aj.RolloutConfig(horizon=0.003, transient=0.0, record_every=0)
  fused.simulate_fused(*_inputs(2), config=config, backend="interpret", batch_bucket=0)
  assert seen == ["staged_loop"]


@pytest.mark.parametrize("fused_backend, expected", [("auto", "xla"), ("interpret", "interpret"),
                                                     ("xla", "xla")])
def test_simulate_takes_the_fused_backend_from_the_config(monkeypatch, fused_backend, expected):
  """``RolloutConfig.fused_backend`` reaches the kernel (``"auto"``: ``"xla"`` off a GPU)."""
  seen = []
  real = fused._fused_batch
  monkeypatch.setattr(fused, "_fused_batch",
                      lambda *a, **kw: seen.append(kw["backend"]) or real(*a, **kw))
  config = aj.RolloutConfig(horizon=0.005, transient=0.0, record_every=0,
                            fused_backend=fused_backend)
  metrics = aj.simulate(*_inputs(2), config=config, engine="fused", batch_bucket=0).metrics
  assert seen == [expected]
  assert np.all(np.isfinite(np.asarray(metrics.iae)))
  with pytest.raises(ValueError, match="fused_backend='cuda'"):
    aj.RolloutConfig(fused_backend="cuda")


@pytest.mark.parametrize("stage_form", sorted(fused.STAGE_FORMS))
def test_fused_kernel_lowers_to_triton_for_cuda(stage_form):
  """The GPU form (not the interpreter) lowers: Triton rejects some scalar ops."""
  plant, model, gains, fault, reference = _inputs(4, jnp.float32)
  q0 = jnp.zeros((4, 2), jnp.float32)
  config = aj.RolloutConfig(horizon=0.01, transient=0.0, record_every=0)
  run = jax.jit(lambda *a: fused._fused_batch(
      *a, q0, q0, config=config, block=2, num_warps=1, stage_form=stage_form,
      backend="triton").iae)
  text = run.trace(plant, model, gains, fault, reference).lower(
      lowering_platforms=("cuda",)).as_text()
  assert "triton" in text


def test_fused_rejects_bad_inputs_naming_them():
  plant, model, gains, fault, reference = _inputs(2)
  config = aj.RolloutConfig(horizon=0.01, transient=0.0, record_every=0)
  bad_phi = fault._replace(phi=fault.phi.at[1, 0].set(1.5))
  with pytest.raises(ValueError, match="fault.phi"):
    fused.simulate_fused(plant, model, gains, bad_phi, reference, config)
  unbatched = jax.tree.map(lambda x: x[0], model)
  with pytest.raises(ValueError, match="B=2 .*; model are not"):
    fused.simulate_fused(plant, unbatched, gains, fault, reference, config)


def test_simulate_engine_switch_broadcasts_like_the_xla_engine():
  """``simulate(engine="fused")`` takes ``simulate``'s contract: unbatched leaves broadcast."""
  plant, model, gains, fault, reference = _inputs(3)
  model, reference, gains = (jax.tree.map(lambda x: x[0], t) for t in (model, reference, gains))
  config = aj.RolloutConfig(horizon=0.03, transient=0.01, record_every=0)
  expected = aj.simulate(plant, model, gains, fault, reference, config, engine="xla").metrics
  got = aj.simulate(plant, model, gains, fault, reference, config, engine="fused").metrics
  for name in aj.Metrics._fields:
    np.testing.assert_allclose(np.asarray(getattr(got, name), float),
                               np.asarray(getattr(expected, name), float),
                               rtol=TOLERANCE, atol=1e-14, err_msg=name)
  with pytest.raises(ValueError, match=r"engine='fused' is not allowed: it needs "
                     r"record_every=0 \(metrics only\), got 1"):
    aj.simulate(plant, model, gains, fault, reference, aj.RolloutConfig(horizon=0.01, transient=0.0),
                engine="fused")
  with pytest.raises(ValueError, match="engine='gpu'"):
    aj.simulate(plant, model, gains, fault, reference, config, engine="gpu")

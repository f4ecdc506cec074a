"""The engines on a ``SerialChain``: fused against XLA, and a DH robot's chain against the robot.

* ``simulate_fused`` (its XLA form, and 3 steps in Pallas' interpreter) and
  ``simulate`` agree on the 7-joint Panda chain loaded from its URDF, given a
  rotor armature per joint (the URDF has none; Menagerie's files do) and
  started on its range reference (``range_reference``, ``trajectory.start``),
  and so do their gradients, which central differences confirm for the armature;
* ``simulate`` on ``from_dh(irb120())`` equals ``simulate`` on ``irb120()``
  under the paper's plant error (``scale_parameters(robot, 1.1)``): the chain
  form of the dynamics and of the parameter error are the DH ones.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax.engines.fused import engine as fused
from asmc_jax.engines.fused import step as fused_step
from asmc_jax.model import trajectory

TOLERANCE = dict(rtol=1e-10, atol=1e-13)  # float64 metrics, engine against engine
BATCH = 2
ARMATURE = jnp.linspace(0.02, 0.1, 7)  # kg m^2, about the Menagerie Panda's 0.1
GRAD_RTOL = 1e-8  # float64, fused adjoint vs XLA reverse mode
FD_RTOL = 1e-6  # central differences, step 1e-6


def _tile(tree, batch=BATCH):
  return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), tree)


def _assert_metrics_equal(got, expected):
  for name in aj.Metrics._fields:
    a, b = np.asarray(getattr(got, name)), np.asarray(getattr(expected, name))
    assert a.shape == b.shape, name
    if a.dtype == bool:
      np.testing.assert_array_equal(a, b, err_msg=name)
    else:
      np.testing.assert_allclose(a, b, err_msg=name, **TOLERANCE)


@pytest.fixture(scope="module")
def panda_inputs():
  """(plant, model, gains, fault, reference), each batched over B = 2, and q0: (B, 7)."""
  loaded = aj.load_robot("panda", dtype=jnp.float64)
  nominal = loaded.robot._replace(armature=ARMATURE)
  plant = jax.vmap(lambda s: aj.scale_parameters(nominal, s))(jnp.array([1.1, 0.9]))
  reference = aj.range_reference(loaded.joint_range, dtype=jnp.float64)
  gains = aj.asmc_gains(num_joints=7, dtype=jnp.float64)
  fault = aj.pdt(jnp.stack([jnp.linspace(0.5, 1.0, 7), jnp.linspace(1.0, 0.4, 7)]))
  inputs = (plant, _tile(nominal), _tile(gains), fault._replace(onset=jnp.zeros(BATCH)),
            _tile(reference))
  return inputs, _tile(trajectory.start(reference))


def test_fused_xla_equals_simulate_on_a_panda_chain(panda_inputs):
  inputs, q0 = panda_inputs
  config = aj.RolloutConfig(horizon=0.05, transient=0.02, record_every=0)
  expected = aj.simulate(*inputs, config=config, q0=q0).metrics
  got = fused.simulate_fused(*inputs, config=config, q0=q0, backend="xla").metrics
  _assert_metrics_equal(got, expected)
  assert np.all(np.asarray(expected.iae) > 0) and not np.any(np.asarray(expected.diverged))
  assert np.abs(np.asarray(expected.iae[0] - expected.iae[1])).max() > 0  # the plants differ


def test_fused_interpret_equals_simulate_on_a_panda_chain(panda_inputs):
  """3 steps through the Pallas kernel's plumbing (table, padding) for a chain."""
  inputs, q0 = panda_inputs
  config = aj.RolloutConfig(horizon=0.003, transient=0.0, record_every=0)
  expected = aj.simulate(*inputs, config=config, q0=q0).metrics
  got = fused.simulate_fused(*inputs, config=config, q0=q0, block=2,
                             backend="interpret").metrics
  _assert_metrics_equal(got, expected)


def _three_links(tree):
  """The first three joints of the Panda's inputs (the gradient's compile grows fast with n)."""
  def cut(x):
    if x.ndim >= 2 and x.shape[1] == 7:
      return x[:, :3]
    return x
  return jax.tree.map(cut, tree)


def _grad_loss(simulate, inputs, q0, config, wrt):
  plant, model, gains, fault, reference = inputs

  def loss(wrt):
    merged = gains._replace(alpha=wrt["alpha"])
    metrics = simulate(plant._replace(armature=wrt["armature"]), model, merged, fault,
                       reference, config=config, q0=q0).metrics
    return jnp.sum(metrics.ise) + jnp.sum(metrics.soft_max_error)
  return jax.jit(jax.value_and_grad(loss))(wrt)


def test_gradients_through_a_chain_with_armature_agree(panda_inputs):
  inputs, q0 = _three_links(panda_inputs)
  config = aj.RolloutConfig(horizon=0.02, transient=0.005, record_every=0)
  wrt = {"alpha": inputs[2].alpha, "armature": inputs[0].armature}
  value, expected = _grad_loss(aj.simulate, inputs, q0, config, wrt)
  fused_xla = lambda *a, **k: fused.simulate_fused(*a, **k, backend="xla", validate=False)
  fused_value, got = _grad_loss(fused_xla, inputs, q0, config, wrt)
  np.testing.assert_allclose(float(fused_value), float(value), rtol=GRAD_RTOL)
  for name in wrt:
    np.testing.assert_allclose(got[name], expected[name], rtol=GRAD_RTOL,
                               atol=GRAD_RTOL * np.abs(expected[name]).max(), err_msg=name)
  assert np.all(np.abs(np.asarray(expected["armature"])) > 0)
  step, direction = 1e-6, np.array([1.0, -0.5, 0.25])
  shifted = lambda sign: _grad_loss(aj.simulate, inputs, q0, config, dict(
      wrt, armature=wrt["armature"] + sign * step * direction))[0]
  central = (float(shifted(1.0)) - float(shifted(-1.0))) / (2 * step)
  directional = float(np.sum(np.asarray(expected["armature"]) * direction))
  np.testing.assert_allclose(directional, central, rtol=FD_RTOL)


def _chain_kernel_text(armature: float) -> str:
  chain = aj.from_dh(aj.irb120(jnp.float32))
  chain = jax.tree.map(lambda x: x[:3] if x.ndim and x.shape[0] == 6 else x, chain)
  chain = chain._replace(armature=jnp.full(3, armature, jnp.float32))
  inputs = (_tile(chain), _tile(chain), _tile(aj.asmc_gains(num_joints=3, dtype=jnp.float32)),
            _tile(aj.pdt(jnp.full(3, 0.8, jnp.float32))),
            _tile(aj.Sinusoid(*(jnp.full(3, v, jnp.float32) for v in (1.0, 3.0, 0.0, 0.0)))))
  config = aj.RolloutConfig(horizon=0.005, transient=0.0, record_every=0)
  run = jax.jit(lambda *a: fused.simulate_fused(*a, config=config, block=2, backend="triton",
                                                validate=False).metrics.iae)
  return run.trace(*inputs).lower(lowering_platforms=("cuda",)).as_text()


def test_a_chain_kernel_with_armature_lowers_to_triton_for_cuda():
  """The GPU form lowers with armature columns."""
  assert _chain_kernel_text(0.05).count('ir = "') == 1


def test_an_armature_of_zero_is_folded_away_and_another_is_a_column():
  chain = aj.from_dh(aj.irb120(jnp.float32))
  turning = chain._replace(armature=jnp.zeros(6, jnp.float32).at[2].set(0.05))
  cases = (((chain,), (0.0,) * 6), ((chain, turning), (0.0, 0.0, None, 0.0, 0.0, 0.0)))
  for chains, folded in cases:
    structure = fused_step.chain_structure(*chains)
    assert structure.armature == folded
    rows = fused_step.columns(chain, chain, aj.asmc_gains(dtype=jnp.float32),
                              aj.pdt(jnp.ones(6, jnp.float32)), aj.paper_reference(jnp.float32),
                              jnp.zeros(6), jnp.zeros(6), structure)
    assert [k for k in rows if "armature" in k] == (
        [] if None not in folded else ["plant.armature2", "model.armature2"])


def test_simulate_on_the_chain_of_a_dh_robot_equals_simulate_on_the_robot():
  robot = aj.irb120(jnp.float64)
  chain = aj.from_dh(robot)
  gains = aj.asmc_gains(dtype=jnp.float64)
  fault = aj.pdt(jnp.asarray(aj.PAPER_CASES["case2"], jnp.float64))
  reference = aj.paper_reference(jnp.float64)
  config = aj.RolloutConfig(horizon=0.05, transient=0.02, record_every=5)
  on_robot = aj.simulate(aj.scale_parameters(robot, 1.1), robot, gains, fault, reference, config)
  on_chain = aj.simulate(aj.scale_parameters(chain, 1.1), chain, gains, fault, reference, config)
  _assert_metrics_equal(on_chain.metrics, on_robot.metrics)
  np.testing.assert_allclose(on_chain.series.q, on_robot.series.q, rtol=0, atol=1e-13)
  assert np.abs(np.asarray(on_robot.series.q)).max() > 1e-3

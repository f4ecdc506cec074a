"""The benchmark's serial Pinocchio peer runs the same closed loop as the engines."""

import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj

pytest.importorskip("pinocchio")
import peers  # pylint: disable=import-error,wrong-import-position

STEPS = 30
DT = 1e-3


def test_the_pinocchio_peer_gives_the_xla_engines_iae():
  """Sat switching, the case-2 fault from t = 0, psi_hat(0) = 5: the peer's IAE per joint
  equals the XLA engine's (float64; two libraries' recursions, so not bit for bit)."""
  model = aj.irb120(jnp.float64)
  plant = aj.scale_parameters(model, 1.1)
  gains = aj.asmc_gains(dtype=jnp.float64)._replace(psi0=jnp.full(6, 5.0))
  fault = aj.pdt(aj.PAPER_CASES["case2"], dtype=jnp.float64)
  reference = aj.paper_reference(dtype=jnp.float64)
  iae, psi_hat = peers.pinocchio_loop(plant, model, gains, fault.phi, reference, STEPS)
  config = aj.RolloutConfig(dt=DT, horizon=STEPS * DT, transient=0.0, record_every=0)
  result = aj.simulate(plant, model, gains, fault, reference, config)
  np.testing.assert_allclose(iae, np.asarray(result.metrics.iae[0]), rtol=1e-9)
  np.testing.assert_allclose(psi_hat, np.asarray(result.metrics.final_psi_hat[0]), rtol=1e-9)

"""The closed loop as a whole against an independent serial loop with Pinocchio (float64).

The reference steps the controller law (eqs. (6), (8), (11), (25)) with
``pin.crba`` and ``pin.nonLinearEffects`` on the controller's model, the PDT
fault (eq. (2)) and RK4 on ``pin.aba`` of the plant, one sample at a time in
NumPy: nothing of ``asmc_jax`` but the parameter export. The metrics are then
recomputed from the recorded series (``record_every=1``).
"""

import jax
import numpy as np
import pytest

import asmc_jax as aj

pin = pytest.importorskip("pinocchio")
from asmc_jax.control import metrics as metrics_lib
from helpers import pinocchio_loop_parts, rk4_step  # pylint: disable=wrong-import-position

STEPS = 60  # 60 ms at 1 ms: far past the first switching, seconds to compile
DT = 1e-3
STATE_ATOL = 1e-9  # [rad], [rad/s]: float64 recursions of two libraries
TORQUE_RTOL = 1e-8
METRIC_RTOL = 1e-10
SWITCH = {"sat": lambda s, a: np.clip(s / a, -1.0, 1.0), "tanh": lambda s, a: np.tanh(s / a),
          "sign": lambda s, a: np.sign(s)}


def _inputs():
  model = aj.irb120()
  plant = aj.scale_parameters(model, 1.1)
  gains = aj.asmc_gains()._replace(psi0=np.full(6, 5.0))
  fault = aj.pdt(aj.PAPER_CASES["case2"], onset=0.02)
  return plant, model, gains, fault, aj.paper_reference()


def pinocchio_loop(plant, model, gains, fault, reference, switching, substeps, steps, dt=DT):
  """(q (steps, n), tau_c (steps, n), error (steps, n), psi_hat (steps, n)) per sample."""
  arr = lambda x: np.asarray(x, np.float64)
  (alpha, boundary, delta, psi), (amp, omega, phase, offset), model_terms, accel_fn = (
      pinocchio_loop_parts(plant, model, gains, reference))
  n = alpha.shape[0]
  q, qd = np.zeros(n), np.zeros(n)
  h = dt / substeps
  out = {k: [] for k in ("q", "tau", "error", "psi")}
  for k in range(steps):
    t = k * dt
    arg = omega * t + phase
    q_d, qd_d, qdd_d = offset + amp * np.sin(arg), amp * omega * np.cos(arg), \
        -amp * omega**2 * np.sin(arg)
    e, e_rate = q_d - q, qd_d - qd
    s = alpha * e + e_rate
    mass, bias = model_terms(q, qd)
    tau = mass @ (qdd_d + alpha * e_rate + psi * SWITCH[switching](s, boundary)) + bias
    phi = arr(fault.phi) if t >= float(fault.onset) else np.ones(n)
    for name, value in zip(out, (q, tau, e, psi)):
      out[name].append(value.copy())
    tau_a = phi * tau
    for _ in range(substeps):  # RK4 on (q, qd)
      q, qd = rk4_step(accel_fn, q, qd, tau_a, h)
    psi = psi + dt * delta * np.abs(s)
  return {k: np.asarray(v) for k, v in out.items()}


@pytest.mark.parametrize("switching, substeps", [("sat", 1), ("sign", 1), ("tanh", 1)])
def test_closed_loop_matches_a_serial_pinocchio_loop(switching, substeps):
  plant, model, gains, fault, reference = _inputs()
  config = aj.RolloutConfig(dt=DT, horizon=STEPS * DT, switching=switching,
                            plant_substeps=substeps, transient=0.03, record_every=1)
  series = jax.tree.map(lambda x: np.asarray(x[0]),
                        aj.simulate(plant, model, gains, fault, reference, config).series)
  want = pinocchio_loop(plant, model, gains, fault, reference, switching, substeps, STEPS)
  np.testing.assert_allclose(series.q, want["q"], rtol=0, atol=STATE_ATOL)
  np.testing.assert_allclose(series.error, want["error"], rtol=0, atol=STATE_ATOL)
  np.testing.assert_allclose(series.psi_hat, want["psi"], rtol=1e-9, atol=STATE_ATOL)
  scale = np.abs(want["tau"]).max()
  np.testing.assert_allclose(series.tau_c, want["tau"], rtol=0, atol=TORQUE_RTOL * scale)
  # The loop moved: q changes by far more than the tolerance, and the fault bit.
  assert np.abs(want["q"][-1]).max() > 1e3 * STATE_ATOL


def test_plant_substeps_match_the_serial_loop_with_substeps():
  """At dt = 10 ms RK4's error is large enough that 3 sub-steps differ from one:
  the rollout with plant_substeps = 3 matches the serial loop with 3, not with 1."""
  dt, steps = 0.01, 15
  plant, model, gains, fault, reference = _inputs()
  config = aj.RolloutConfig(dt=dt, horizon=steps * dt, switching="tanh", plant_substeps=3,
                            transient=0.05, record_every=1)
  q = np.asarray(aj.simulate(plant, model, gains, fault, reference, config).series.q[0])
  want3 = pinocchio_loop(plant, model, gains, fault, reference, "tanh", 3, steps, dt)["q"]
  want1 = pinocchio_loop(plant, model, gains, fault, reference, "tanh", 1, steps, dt)["q"]
  np.testing.assert_allclose(q, want3, rtol=0, atol=STATE_ATOL)
  assert np.abs(want1 - want3).max() > 100 * STATE_ATOL


def test_metrics_recomputed_from_the_recorded_series():
  plant, model, gains, fault, reference = _inputs()
  transient = 0.03
  config = aj.RolloutConfig(dt=DT, horizon=STEPS * DT, transient=transient, record_every=1)
  result = aj.simulate(plant, model, gains, fault, reference, config)
  m = jax.tree.map(lambda x: np.asarray(x[0]), result.metrics)
  s = jax.tree.map(lambda x: np.asarray(x[0]), result.series)
  window = s.t >= transient
  e, tau = s.error, s.tau_c
  assert not m.diverged and np.isinf(m.divergence_time)
  expected = {
      "max_abs_error": np.abs(e[window]).max(0),
      "rms_error": np.sqrt(np.mean(e[window] ** 2, 0)),
      "iae": DT * np.abs(e).sum(0),
      "ise": DT * (e**2).sum(0),
      "max_abs_tau": np.abs(tau).max(0),
      "tau_variation": np.abs(np.diff(tau, axis=0)).sum(0),
      "steady_tau_variation": np.abs(np.diff(tau, axis=0))[window[1:]].sum(0),
      "tau_sq_integral": DT * (tau**2).sum(0),
      "soft_max_error": np.mean((e[window] ** 2 + metrics_lib.SOFT_MAX_EPS**2)
                                ** (metrics_lib.SOFT_MAX_POWER / 2), 0)
                        ** (1 / metrics_lib.SOFT_MAX_POWER),
  }
  for name, want in expected.items():
    np.testing.assert_allclose(getattr(m, name), want, rtol=METRIC_RTOL, err_msg=name)
  # psi_hat at the end: one more adaptation step after the last recorded sample.
  surface = s.surface[-1]
  np.testing.assert_allclose(m.final_psi_hat, s.psi_hat[-1] + DT * gains.delta * np.abs(surface),
                             rtol=METRIC_RTOL)

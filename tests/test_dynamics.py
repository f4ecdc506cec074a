"""Dynamics against Pinocchio and against the identities of a Lagrangian system.

Pinocchio (``pin``) is the independent reference: its CRBA, RNEA and Coriolis
algorithms share no code with ``asmc_jax.dynamics``; only the model
description (``to_pinocchio``) is ours. Its kinematics are checked by the flange
pose against a plain product of DH matrices, its inertias by the kinetic
energy from link velocities and the potential energy from link positions.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pinocchio as pin
import pytest

import asmc_jax as aj
from asmc_jax.control import integrators
from asmc_jax.io.pinocchio import to_pinocchio
from asmc_jax.model.robot import PERTURBABLE_FIELDS

NUM_STATES = 20
# float64 agreement with Pinocchio: |a - b| <= 1e-10 (1 + |b|); observed <= ~1e-14.
PIN_RTOL = 1e-10
PIN_ATOL = 1e-10
# Algebraic identities of one implementation (round-off only); observed <= ~1e-14.
IDENTITY_ATOL = 1e-10
# forward_dynamics(inverse_dynamics(qdd)) == qdd [rad/s^2]: round-off amplified
# by cond(M) (link 6 inertias are ~1e-6 kg m^2); observed <= 3e-14.
ROUNDTRIP_ATOL = 1e-10
# float32 mass matrix vs float64, relative to max |M|.
FLOAT32_RTOL = 1e-5
# Energy conservation over 1 s at dt = 1 ms: RK4 observed ~2e-12, semi-implicit
# Euler (first order, not symplectic for a q-dependent M) observed ~3e-3.
RK4_ENERGY_DRIFT = 1e-9
EULER_ENERGY_DRIFT = 1e-2
ENERGY_DT = 1e-3
ENERGY_HORIZON = 1.0


def _robots():
  nominal = aj.irb120()
  inertial = aj.random_parameter_error(jax.random.key(1), nominal, 0.2)
  with_dh = aj.random_parameter_error(jax.random.key(2), nominal, 0.2,
                                      fields=PERTURBABLE_FIELDS)
  return {"nominal": nominal, "perturbed": inertial, "perturbed_dh": with_dh}


ROBOTS = _robots()


@pytest.fixture(params=sorted(ROBOTS))
def robot(request):
  return ROBOTS[request.param]


@pytest.fixture(scope="module")
def states():
  rng = np.random.default_rng(0)
  q = rng.uniform(-np.pi, np.pi, (NUM_STATES, 6))
  qd = rng.uniform(-3.0, 3.0, (NUM_STATES, 6))
  qdd = rng.uniform(-10.0, 10.0, (NUM_STATES, 6))
  return q, qd, qdd


def _vmap_states(fn, num_state_args=2, jit=False):
  """vmap(fn) over the state arguments, one robot shared.

  Not jitted by default: for these one-off checks op-by-op dispatch costs far
  less CPU than compiling the unrolled recursions.
  """
  batched = jax.vmap(fn, in_axes=(None,) + (0,) * num_state_args)
  return jax.jit(batched) if jit else batched


mass_matrix = _vmap_states(aj.mass_matrix, 1)
bias_forces = _vmap_states(aj.bias_forces, 2)
gravity_vector = _vmap_states(aj.gravity_vector, 1)
inverse_dynamics = _vmap_states(aj.inverse_dynamics, 3)
forward_dynamics = _vmap_states(aj.forward_dynamics, 3)
coriolis_matrix = _vmap_states(aj.coriolis_matrix, 2)
link_frames = _vmap_states(aj.link_frames, 1, jit=True)
kinetic_energy = _vmap_states(aj.kinetic_energy, 2)
potential_gradient = _vmap_states(jax.grad(aj.potential_energy, argnums=1), 1,
                                  jit=True)


@_vmap_states
def mass_matrix_rate(robot, q, qd):
  """dM/dt along q' = qd, by forward-mode differentiation."""
  return jax.jvp(lambda x: aj.mass_matrix(robot, x), (q,), (qd,))[1]


@_vmap_states
def kinetic_energy_from_links(robot, q, qd):
  """sum_i 1/2 m_i |v_Ci|^2 + 1/2 w_i^T I_i w_i from link velocities (not from M)."""
  (rot, pos), (rot_dot, pos_dot) = jax.jvp(
      lambda x: aj.link_frames(robot, x), (q,), (qd,))
  rot, pos, rot_dot, pos_dot = rot[1:], pos[1:], rot_dot[1:], pos_dot[1:]
  v_com = pos_dot + jnp.einsum("nij,nj->ni", rot_dot, robot.com)
  omega_skew = jnp.einsum("nij,nkj->nik", rot_dot, rot)  # R' R^T = [w]x
  omega = jnp.stack([omega_skew[:, 2, 1], omega_skew[:, 0, 2],
                     omega_skew[:, 1, 0]], -1)
  omega_body = jnp.einsum("nji,nj->ni", rot, omega)
  rotational = jnp.einsum("ni,nij,nj->n", omega_body, robot.inertia, omega_body)
  return 0.5 * jnp.sum(robot.mass * jnp.sum(v_com**2, -1) + rotational)


def _assert_close(actual, expected, rtol=PIN_RTOL, atol=PIN_ATOL):
  np.testing.assert_allclose(np.asarray(actual), np.asarray(expected),
                             rtol=rtol, atol=atol)


def _pinocchio_each(robot, fn, *arrays):
  model = to_pinocchio(robot)
  data = model.createData()
  return np.stack([fn(model, data, *args) for args in zip(*arrays)])


def _pin_mass(model, data, q):
  upper = np.triu(pin.crba(model, data, q))  # pin fills the upper triangle only
  return upper + np.triu(upper, 1).T


def _pin_flange(model, data, q):
  pin.framesForwardKinematics(model, data, q)
  placement = data.oMf[model.getFrameId("link6")]
  return np.concatenate([placement.rotation.ravel(), placement.translation])


def _dh_flange(robot, q):
  """Product of standard DH matrices Rz(theta) Tz(d) Tx(a) Rx(alpha), numpy."""
  transform = np.eye(4)
  for i in range(6):
    theta = q[i] + float(robot.theta_offset[i])
    d, a, alpha = (float(robot.dh_d[i]), float(robot.dh_a[i]),
                   float(robot.dh_alpha[i]))
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    transform = transform @ np.array([[ct, -st * ca, st * sa, a * ct],
                                      [st, ct * ca, -ct * sa, a * st],
                                      [0.0, sa, ca, d],
                                      [0.0, 0.0, 0.0, 1.0]])
  return np.concatenate([transform[:3, :3].ravel(), transform[:3, 3]])


# --- against Pinocchio ------------------------------------------------------


def test_mass_matrix_matches_pinocchio(robot, states):
  q, _, _ = states
  _assert_close(mass_matrix(robot, q), _pinocchio_each(robot, _pin_mass, q))


def test_bias_forces_match_pinocchio(robot, states):
  q, qd, _ = states
  expected = _pinocchio_each(robot, pin.nonLinearEffects, q, qd)
  _assert_close(bias_forces(robot, q, qd), expected)


def test_gravity_vector_matches_pinocchio(robot, states):
  q, _, _ = states
  expected = _pinocchio_each(robot, pin.computeGeneralizedGravity, q)
  _assert_close(gravity_vector(robot, q), expected)


def test_inverse_dynamics_matches_pinocchio(robot, states):
  q, qd, qdd = states
  expected = _pinocchio_each(robot, pin.rnea, q, qd, qdd)
  _assert_close(inverse_dynamics(robot, q, qd, qdd), expected)


def test_coriolis_matrix_matches_pinocchio(robot, states):
  q, qd, _ = states
  expected = _pinocchio_each(robot, pin.computeCoriolisMatrix, q, qd)
  _assert_close(coriolis_matrix(robot, q, qd), expected)


def test_flange_pose_matches_pinocchio_and_dh_product(robot, states):
  q, _, _ = states
  rotation, position = link_frames(robot, q)
  actual = np.concatenate([np.asarray(rotation[:, -1]).reshape(-1, 9),
                           np.asarray(position[:, -1])], -1)
  _assert_close(actual, _pinocchio_each(robot, _pin_flange, q))
  _assert_close(actual, np.stack([_dh_flange(robot, x) for x in q]))
  _assert_close(jax.vmap(aj.tool_position, (None, 0))(robot, q), position[:, -1])


def test_link_frames_start_at_base(states):
  q, _, _ = states
  rotation, position = link_frames(ROBOTS["nominal"], q)
  assert rotation.shape == (NUM_STATES, 7, 3, 3)
  assert position.shape == (NUM_STATES, 7, 3)
  np.testing.assert_array_equal(rotation[:, 0], np.broadcast_to(np.eye(3), (NUM_STATES, 3, 3)))
  np.testing.assert_array_equal(position[:, 0], 0.0)


# --- identities ---------------------------------------------------------------


def test_mass_matrix_symmetric_positive_definite(robot, states):
  q, _, _ = states
  m = np.asarray(mass_matrix(robot, q))
  np.testing.assert_allclose(m, np.swapaxes(m, -1, -2), rtol=0, atol=IDENTITY_ATOL)
  assert np.linalg.eigvalsh(m).min() > 0.0


def test_mass_matrix_columns_are_rnea_differences(robot, states):
  """CRBA against RNEA: M e_j = ID(q, qd, e_j) - ID(q, qd, 0)."""
  q, qd, _ = states
  m = mass_matrix(robot, q)
  units = np.broadcast_to(np.eye(6), (NUM_STATES, 6, 6))
  columns = jax.vmap(inverse_dynamics, in_axes=(None, None, None, 2), out_axes=2)(
      robot, q, qd, units)
  _assert_close(columns - bias_forces(robot, q, qd)[:, :, None], m,
                rtol=0, atol=IDENTITY_ATOL)


def test_mass_matrix_rate_minus_twice_coriolis_is_skew(robot, states):
  q, qd, _ = states
  n = np.asarray(mass_matrix_rate(robot, q, qd) - 2.0 * coriolis_matrix(robot, q, qd))
  np.testing.assert_allclose(n + np.swapaxes(n, -1, -2), 0.0, atol=IDENTITY_ATOL)
  # and the rate of M is C + C^T, the Christoffel form of eq. (21)
  c = np.asarray(coriolis_matrix(robot, q, qd))
  _assert_close(mass_matrix_rate(robot, q, qd), c + np.swapaxes(c, -1, -2),
                rtol=0, atol=IDENTITY_ATOL)


def test_coriolis_times_rate_is_bias_minus_gravity(robot, states):
  q, qd, _ = states
  c_qd = jnp.einsum("bij,bj->bi", coriolis_matrix(robot, q, qd), qd)
  _assert_close(c_qd, bias_forces(robot, q, qd) - gravity_vector(robot, q),
                rtol=0, atol=IDENTITY_ATOL)


def test_forward_dynamics_inverts_inverse_dynamics(robot, states):
  q, qd, qdd = states
  tau = inverse_dynamics(robot, q, qd, qdd)
  _assert_close(forward_dynamics(robot, q, qd, tau), qdd, rtol=0, atol=ROUNDTRIP_ATOL)


def test_kinetic_energy(robot, states):
  q, qd, _ = states
  quadratic = 0.5 * jnp.einsum("bi,bij,bj->b", qd, mass_matrix(robot, q), qd)
  _assert_close(kinetic_energy(robot, q, qd), quadratic, rtol=0, atol=IDENTITY_ATOL)
  _assert_close(kinetic_energy_from_links(robot, q, qd), quadratic,
                rtol=0, atol=IDENTITY_ATOL)


def test_gravity_vector_is_gradient_of_potential_energy(robot, states):
  """eq. (22): g = (dP/dq)^T, with P from forward kinematics, not from RNEA."""
  q, _, _ = states
  _assert_close(potential_gradient(robot, q), gravity_vector(robot, q),
                rtol=0, atol=IDENTITY_ATOL)


def test_float32_dynamics_agree_with_float64(states):
  q, qd, qdd = states
  robot64, robot32 = aj.irb120(jnp.float64), aj.irb120(jnp.float32)
  state32 = [jnp.asarray(x[0], jnp.float32) for x in (q, qd, qdd)]
  state64 = [x.astype(jnp.float64) for x in state32]  # the same numbers
  m32 = aj.mass_matrix(robot32, state32[0])
  m64 = aj.mass_matrix(robot64, state64[0])
  assert m32.dtype == jnp.float32
  np.testing.assert_allclose(m32, m64, rtol=0, atol=FLOAT32_RTOL * np.abs(m64).max())
  tau32 = aj.inverse_dynamics(robot32, *state32)
  tau64 = aj.inverse_dynamics(robot64, *state64)
  assert tau32.dtype == jnp.float32
  np.testing.assert_allclose(tau32, tau64, rtol=0,
                             atol=FLOAT32_RTOL * np.abs(tau64).max())


# --- energy conservation -------------------------------------------------------


def _free_motion_start():
  rng = np.random.default_rng(1)
  q0 = jnp.asarray(rng.uniform(-np.pi, np.pi, 6))
  qd0 = jnp.asarray(rng.uniform(-2.0, 2.0, 6))
  return q0, qd0


def _relative_energy(robot, q, qd, q0, qd0):
  e0 = aj.kinetic_energy(robot, q0, qd0)
  assert e0 > 0.1  # a motion worth the name
  return np.asarray(kinetic_energy(robot, q, qd) / e0 - 1.0)


def test_unforced_gravity_free_rollout_conserves_energy():
  """RK4 rollout with every actuator free (phi = 0): tau_a = 0, no gravity.

  The config is the short one of ``test_rollout.py``, so in one session the
  compiled rollout is shared.
  """
  robot = ROBOTS["nominal"]._replace(gravity=jnp.zeros(()))
  q0, qd0 = _free_motion_start()
  config = aj.RolloutConfig(dt=ENERGY_DT, horizon=ENERGY_HORIZON, transient=0.0, record_every=1)
  assert config.integrator == "rk4"
  result = aj.simulate(robot, ROBOTS["nominal"], aj.smc_gains(), aj.pdt(jnp.zeros(6)),
                       aj.paper_reference(), config, q0=q0, qd0=qd0)
  assert not result.metrics.diverged[0]
  np.testing.assert_array_equal(result.series.tau_a[0], 0.0)
  drift = np.abs(_relative_energy(robot, result.series.q[0], result.series.qd[0],
                                  q0, qd0))
  assert drift.max() < RK4_ENERGY_DRIFT, drift.max()


def test_semi_implicit_euler_energy_drift_is_bounded():
  robot = ROBOTS["nominal"]._replace(gravity=jnp.zeros(()))
  q0, qd0 = _free_motion_start()
  zero = jnp.zeros(6)

  @jax.jit
  def trajectory(q, qd):
    def step(state, _):
      state = integrators.semi_implicit_euler(aj.forward_dynamics, robot, *state,
                                              zero, ENERGY_DT)
      return state, state
    return jax.lax.scan(step, (q, qd), None,
                        length=int(round(ENERGY_HORIZON / ENERGY_DT)))[1]

  drift = np.abs(_relative_energy(robot, *trajectory(q0, qd0), q0, qd0))
  assert drift.max() < EULER_ENERGY_DRIFT, drift.max()


@pytest.mark.parametrize("form", [integrators.rk4, integrators.looped_rk4])
def test_rk4_forms_match_the_written_out_stages(form):
  """The scanned and looped stages do unrolled_rk4's arithmetic, in its order.

  Equal up to the compiler's choice of fused multiply-adds: a few ulp (a
  wrong stage offset or weight moves q' by ~1e-4).
  """
  robot = ROBOTS["perturbed_dh"]
  key_q, key_qd, key_tau = jax.random.split(jax.random.key(11), 3)
  q = jax.random.uniform(key_q, (6,), jnp.float64, -2.0, 2.0)
  qd = jax.random.uniform(key_qd, (6,), jnp.float64, -3.0, 3.0)
  tau = jax.random.uniform(key_tau, (6,), jnp.float64, -20.0, 20.0)
  step = lambda integrate: jax.jit(
      lambda *s: integrate(aj.forward_dynamics, robot, *s, tau, 1e-3))(q, qd)
  expected, got = step(integrators.unrolled_rk4), step(form)
  np.testing.assert_allclose(got[0], expected[0], rtol=1e-14, atol=1e-14)
  np.testing.assert_allclose(got[1], expected[1], rtol=1e-14, atol=1e-14)
  assert not np.allclose(got[1], qd)  # the step moved the state

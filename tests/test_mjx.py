"""The MJX plant against the pure-JAX dynamics and against MuJoCo C (float64).

MJX compiles slowly on CPU, so each test compiles one function and batches
what it checks into it.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax import dynamics
from asmc_jax.io import mjcf
from asmc_jax.plants import mjx as mjx_plant
from asmc_jax import plants
from asmc_jax.model import trajectory
from asmc_jax.model.robot import PERTURBABLE_FIELDS
from helpers import mujoco_mass_and_bias

DYNAMICS_ATOL = 1e-10   # M [kg m^2], C qd + g and torques [N m]
ACCEL_RTOL = 1e-8       # q'' relative to its largest entry: cond(M) ~ 1e6
GRAD_RTOL = 1e-6


def _robots():
  """Nominal, the paper's plant (x 1.1) and a random +-10% error in everything."""
  nominal = aj.irb120(jnp.float64)
  return {
      "nominal": nominal,
      "scaled": aj.scale_parameters(nominal, 1.1),
      "random": aj.random_parameter_error(jax.random.PRNGKey(7), nominal, 0.1,
                                          fields=PERTURBABLE_FIELDS),
  }


def _states(num: int = 3):
  keys = jax.random.split(jax.random.PRNGKey(3), 3)
  q = jax.random.uniform(keys[0], (num, 6), jnp.float64, -np.pi, np.pi)
  qd = jax.random.normal(keys[1], (num, 6), jnp.float64) * 2.0
  tau = jax.random.normal(keys[2], (num, 6), jnp.float64) * 5.0
  return q, qd, tau


def _stack(robots):
  return jax.tree.map(lambda *x: jnp.stack(x), *robots)


def _mujoco_c(robot, q, qd):
  """M and qfrc_bias from MuJoCo C on the MJCF of ``robot``."""
  model = mjcf.to_mjmodel(robot)
  data = mujoco.MjData(model)
  return mujoco_mass_and_bias(mujoco, model, data, q, qd)


def test_mjcf_compiles_with_massless_visual_geoms(tmp_path):
  robot = aj.irb120(jnp.float64)
  path = tmp_path / "irb120.xml"
  mjcf.save_mjcf(robot, path)
  model = mujoco.MjModel.from_xml_path(str(path))
  assert (model.nbody, model.njnt, model.nv, model.nu) == (7, 6, 6, 6)
  assert model.ngeom >= 7
  np.testing.assert_array_equal(model.geom_contype, 0)
  np.testing.assert_array_equal(model.geom_conaffinity, 0)
  np.testing.assert_allclose(model.body_mass[1:], robot.mass, rtol=1e-15)
  np.testing.assert_allclose(model.opt.gravity, [0.0, 0.0, -9.807])
  assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
  assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
  np.testing.assert_array_equal(model.jnt_limited, 0)
  np.testing.assert_array_equal(model.dof_damping, 0)
  np.testing.assert_array_equal(model.dof_armature, 0)


def test_principal_axes_reconstruct_inertia_with_proper_rotation():
  robot = _robots()["random"]
  _, _, inertia = dynamics.body_inertias(robot)
  diag, quat = mjcf.principal_axes(inertia)
  rotation = np.stack([_quat_to_mat(q) for q in np.asarray(quat)])
  np.testing.assert_allclose(np.linalg.det(rotation), 1.0, atol=1e-14)
  rebuilt = np.einsum("nij,nj,nkj->nik", rotation, diag, rotation)
  np.testing.assert_allclose(rebuilt, inertia, atol=1e-17)


def _quat_to_mat(q):
  mat = np.zeros(9)
  mujoco.mju_quat2Mat(mat, np.asarray(q, np.float64))
  return mat.reshape(3, 3)


@pytest.mark.parametrize("name", ["nominal", "random"])
def test_put_robot_matches_the_model_mujoco_compiles(name):
  robot = _robots()[name]
  ours = mjx_plant.put_robot(robot)
  compiled = mjcf.to_mjmodel(robot, actuators=False)
  for field in ("body_pos", "body_quat", "body_ipos", "body_mass",
                "body_inertia", "body_subtreemass"):
    np.testing.assert_allclose(getattr(ours, field), getattr(compiled, field),
                               atol=1e-15, err_msg=field)
  # q and -q are one rotation.
  iquat = np.asarray(ours.body_iquat)
  sign = np.sign(np.sum(iquat * compiled.body_iquat, -1, keepdims=True))
  np.testing.assert_allclose(iquat * sign, compiled.body_iquat, atol=1e-15)
  np.testing.assert_allclose(ours.opt.gravity, compiled.opt.gravity, atol=0)


def test_mjx_dynamics_match_pure_jax_and_mujoco_c():
  robots = _robots()
  q, qd, tau = _states()

  def evaluate(robot, q, qd, tau):
    model = mjx_plant.put_robot(robot)
    qdd = mjx_plant.forward_dynamics(model, q, qd, tau)
    return dict(
        mass=mjx_plant.mass_matrix(model, q),
        bias=mjx_plant.bias_forces(model, q, qd),
        qdd=qdd,
        tau=mjx_plant.inverse_dynamics(model, q, qd, qdd),
        mass_ref=dynamics.mass_matrix(robot, q),
        bias_ref=dynamics.bias_forces(robot, q, qd),
        qdd_ref=dynamics.forward_dynamics(robot, q, qd, tau),
    )

  per_state = jax.vmap(evaluate, in_axes=(None, 0, 0, 0))
  batch = _stack(list(robots.values()))
  out = jax.jit(jax.vmap(per_state, in_axes=(0, None, None, None)))(batch, q, qd, tau)
  out = jax.tree.map(np.asarray, out)
  np.testing.assert_allclose(out["mass"], out["mass_ref"], rtol=0, atol=DYNAMICS_ATOL)
  np.testing.assert_allclose(out["bias"], out["bias_ref"], rtol=0, atol=DYNAMICS_ATOL)
  relative = np.abs(out["qdd"] - out["qdd_ref"]).max(-1) / np.abs(out["qdd_ref"]).max(-1)
  assert relative.max() < ACCEL_RTOL, relative
  np.testing.assert_allclose(out["tau"], np.broadcast_to(tau, out["tau"].shape),
                             rtol=0, atol=DYNAMICS_ATOL)
  for r, robot in enumerate(robots.values()):
    for k in range(q.shape[0]):
      mass_c, bias_c = _mujoco_c(robot, q[k], qd[k])
      np.testing.assert_allclose(mass_c, out["mass_ref"][r, k], rtol=0, atol=DYNAMICS_ATOL)
      np.testing.assert_allclose(bias_c, out["bias_ref"][r, k], rtol=0, atol=DYNAMICS_ATOL)


def _paper_setup(joints=None):
  """The IRB 120's case-2 closed loop, or its links ``joints`` alone (as a shorter chain
  with the same per-joint gains, fault and reference), which compiles faster in MJX."""
  nominal = aj.irb120(jnp.float64)
  fault = aj.Fault(jnp.asarray(aj.PAPER_CASES["case2"], jnp.float64),
                   jnp.zeros((), jnp.float64))
  setup = nominal, aj.asmc_gains(dtype=jnp.float64), fault, aj.paper_reference(jnp.float64)
  if joints is None:
    return setup
  index = jnp.asarray(joints)
  return jax.tree.map(lambda x: x if x.ndim == 0 else x[index], setup)


# One dynamics evaluation per step (semi-implicit Euler) keeps the compiled
# MJX code of the next two tests small; RK4 is covered by the sweep test below.
SHORT = dict(horizon=0.05, integrator="semi_implicit_euler", transient=0.0)


def test_batch_over_model_fields_equals_unbatched_runs():
  nominal, gains, fault, reference = _paper_setup(joints=(0, 1))
  plants = jax.vmap(lambda s: aj.scale_parameters(nominal, s, fields=("mass",)))(
      jnp.array([1.1, 0.9]))
  config = aj.RolloutConfig(plant="mjx", record_every=1, **SHORT)
  model, in_axes = mjx_plant.put_robots(plants)
  one = lambda m: aj.rollout(m, nominal, gains, fault, reference, config).series.q
  batched = jax.jit(jax.vmap(one, in_axes=(in_axes,)))(model)
  unbatched = jax.jit(one)
  for i in range(2):
    alone = unbatched(mjx_plant.put_robot(jax.tree.map(lambda x: x[i], plants)))
    np.testing.assert_allclose(batched[i], alone, rtol=0, atol=1e-13)
  assert np.abs(batched[0] - batched[1]).max() > 0


def test_put_robots_batches_parameter_fields_only():
  nominal, _, _, _ = _paper_setup()
  batch = jax.vmap(lambda s: aj.scale_parameters(nominal, s, fields=("mass",)))(
      jnp.array([1.1, 0.9]))
  model, in_axes = mjx_plant.put_robots(batch)
  assert model.body_mass.shape == (2, 7) and model.jnt_axis.shape == (6, 3)
  each = [mjx_plant.put_robot(jax.tree.map(lambda x: x[i], batch)) for i in range(2)]
  for field in mjx_plant.PARAMETER_FIELDS:
    assert getattr(in_axes, field) == 0
    for i in range(2):
      np.testing.assert_array_equal(getattr(model, field)[i], getattr(each[i], field))
  assert in_axes.jnt_axis is None and in_axes.opt.gravity == 0


def test_gradient_through_mjx_rollout_matches_jax_plant():
  """d(IAE)/d(alpha, plant inertia scale) over 50 steps, both plants, on the IRB 120's
  links 1 and 6 as a two-link chain.

  The inertia scale reaches MJX through the principal-axes decomposition,
  whose derivative must stay finite at link 6's repeated moments.
  """
  nominal, gains, fault, reference = _paper_setup(joints=(0, 5))
  assert nominal.mass.shape == (2,)

  def loss(backend, alpha, scale):
    config = aj.RolloutConfig(plant=backend, record_every=0, **SHORT)
    plant = aj.scale_parameters(nominal, scale, fields=("inertia",))
    result = aj.rollout(plants.plant_params(backend, plant), nominal,
                        gains._replace(alpha=alpha), fault, reference, config)
    return jnp.sum(result.metrics.iae)

  args = (gains.alpha, jnp.asarray(1.1, jnp.float64))
  grads = {b: jax.jit(jax.grad(lambda a, s, b=b: loss(b, a, s), argnums=(0, 1)))(*args)
           for b in ("mjx", "jax")}
  for g_mjx, g_jax in zip(grads["mjx"], grads["jax"]):
    assert np.isfinite(g_mjx).all()
    np.testing.assert_allclose(g_mjx, g_jax, rtol=GRAD_RTOL, atol=1e-12)
  assert np.abs(grads["mjx"][0]).max() > 0 and np.abs(grads["mjx"][1]) > 0


def test_put_robot_of_a_chain_matches_the_model_mujoco_compiles():
  chain = aj.scale_parameters(aj.load_robot("panda").robot, 1.1)
  ours = mjx_plant.put_robot(chain)
  compiled = mjcf.to_mjmodel(chain, actuators=False)
  assert ours.nbody == compiled.nbody == 8
  for field in ("body_pos", "body_ipos", "body_mass", "body_inertia", "body_subtreemass"):
    np.testing.assert_allclose(getattr(ours, field), getattr(compiled, field),
                               atol=1e-15, err_msg=field)
  for field in ("body_quat", "body_iquat"):  # q and -q are one rotation
    quat = np.asarray(getattr(ours, field))
    sign = np.sign(np.sum(quat * getattr(compiled, field), -1, keepdims=True))
    np.testing.assert_allclose(quat * sign, getattr(compiled, field), atol=1e-15, err_msg=field)
  np.testing.assert_allclose(ours.opt.gravity, compiled.opt.gravity, atol=0)


def test_closed_loop_mjx_plant_runs_a_serial_chain():
  """5 steps of ASMC on a 7-joint Panda chain (plant x 1.1): MJX plant equals the JAX plant."""
  loaded = aj.load_robot("panda", dtype=jnp.float64)
  nominal = loaded.robot
  plant = aj.scale_parameters(nominal, 1.1)
  reference = aj.range_reference(loaded.joint_range, dtype=jnp.float64)
  gains = aj.asmc_gains(num_joints=7, dtype=jnp.float64)
  fault = aj.pdt(jnp.linspace(0.5, 1.0, 7, dtype=jnp.float64))
  q = {}
  for backend in ("mjx", "jax"):
    config = aj.RolloutConfig(plant=backend, horizon=0.005, transient=0.0, record_every=1,
                              integrator="semi_implicit_euler")
    result = aj.simulate(plant, nominal, gains, fault, reference, config,
                         q0=trajectory.start(reference))
    q[backend] = np.asarray(result.series.q)
  assert q["mjx"].shape == (1, 5, 7)
  np.testing.assert_allclose(q["mjx"], q["jax"], rtol=0, atol=1e-12)
  assert np.abs(q["jax"][0, -1] - q["jax"][0, 0]).max() > 1e-6  # the arm moved


def test_float32_model_keeps_its_dtype():
  robot = aj.irb120(jnp.float32)
  model = mjx_plant.put_robot(robot)
  assert model.body_mass.dtype == jnp.float32 and model.opt.gravity.dtype == jnp.float32
  q = jnp.zeros(6, jnp.float32)
  out = jax.eval_shape(mjx_plant.forward_dynamics, model, q, q, q)
  assert out.dtype == jnp.float32 and out.shape == (6,)


def test_batched_robot_is_rejected_with_a_clear_message():
  batch = jax.tree.map(lambda x: jnp.stack([x, x]), aj.irb120(jnp.float64))
  with pytest.raises(ValueError, match="unbatched Robot"):
    mjx_plant.put_robot(batch)
  with pytest.raises(ValueError, match="unbatched Robot"):
    mjcf.to_mjcf(batch)
  with pytest.raises(ValueError, match="batched Robot"):
    mjx_plant.put_robots(aj.irb120(jnp.float64))
  robot = aj.irb120(jnp.float64)
  with pytest.raises(ValueError, match=r"robot.mass\[2\]=-1.0"):
    mjcf.to_mjcf(robot._replace(mass=robot.mass.at[2].set(-1.0)))


def test_sweep_with_the_mjx_plant_matches_the_jax_plant():
  """The RK4 closed loop (the sweep's default integrator) on two random +-10% plants:
  50 steps of ASMC through ``asmc_jax.sweep``, MJX plant against the JAX plant, on the
  IRB 120's first two links read from an MJCF file (the six-joint arm's MJX dynamics are
  checked above; its RK4 program takes minutes to compile here)."""
  from asmc_jax import sweep  # pylint: disable=import-outside-toplevel
  from test_tuning import _two_link_model_file  # pylint: disable=import-outside-toplevel

  def spec(plant):
    return {"name": f"mjx_{plant}", "robot": _two_link_model_file(),
            "simulation": {"horizon": 0.05, "transient": 0.02, "plant": plant},
            "controllers": {"names": ["asmc"]},
            "phi": {"mode": "random", "samples": 2, "low": 0.4, "high": 1.0, "seed": 1},
            "parameter_error": {"mode": "random", "levels": [0.1], "seed": 1},
            "run": {"batch_size": 2}}

  with_mjx, with_jax = sweep.run_sweep(spec("mjx")), sweep.run_sweep(spec("jax"))
  assert 'plant = "mjx"' in with_mjx.attrs["spec"]
  np.testing.assert_array_equal(with_mjx["phi"].values, with_jax["phi"].values)
  for name in ("max_abs_error", "iae", "final_psi_hat"):
    np.testing.assert_allclose(with_mjx[name].values, with_jax[name].values, rtol=1e-9,
                               atol=1e-12, err_msg=name)
  assert not with_mjx["diverged"].values.any()
  iae = with_mjx["iae"].values.reshape(2, -1)
  assert np.abs(iae[0] - iae[1]).max() > 0  # two different plants and faults


def test_a_world_runs_with_the_mjx_plant_as_with_the_jax_plant():
  """A two-link chain of the IRB 120 in a world with every element on and a lock fault:
  the MJX plant's states equal the pure-JAX plant's within 1e-6 rad."""
  nominal, gains, fault, reference = _paper_setup(joints=(0, 1))
  fault = aj.lock_fault([1], 2, onset=0.02, dtype=jnp.float64)
  world = aj.World(torque_limit=20.0, rate_limit=5e3, drive_lag=2e-3, encoder_counts=2.0**16,
                   noise_std=1e-5, velocity="filtered", velocity_cutoff=100.0,
                   measurement_delay=1, command_delay=1, seed=4)
  q = {}
  for backend in ("mjx", "jax"):
    config = aj.RolloutConfig(plant=backend, record_every=1, **SHORT)
    result = aj.simulate(aj.scale_parameters(nominal, 1.1), nominal, gains, fault,
                         reference, config, world=world)
    q[backend] = np.asarray(result.series.q)
  np.testing.assert_allclose(q["mjx"], q["jax"], rtol=0, atol=1e-6)
  assert np.abs(q["jax"][0, -1] - q["jax"][0, 0]).max() > 1e-4  # the arm moved

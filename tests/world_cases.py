"""The loop in a non-ideal world (``asmc_jax.World``) and faults beyond PDT, against an
independent serial loop with Pinocchio (float64).

Run by ``test_world.py`` in a pytest process of its own (see there).

The reference is ``test_closed_loop``'s NumPy loop with the world written out from
its definitions (the encoder, the noise, the delays, the velocity estimates, the
drive's limits and lag, the fault types): nothing of ``asmc_jax`` but the parameter
export and the noise's draws, which are the generator the world is defined by
(``sensing.noise``, keyed by seed, rollout and step).
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax.control import sensing
from asmc_jax.model import faults
from asmc_jax.model.world import World
from helpers import pinocchio_loop_parts, rk4_step

pin = pytest.importorskip("pinocchio")

STEPS = 60
DT = 1e-3
STATE_ATOL = 1e-9  # [rad], [rad/s]
TORQUE_ATOL = 1e-7  # [N m]
FD_RTOL = 1e-5


def _inputs():
  model = aj.irb120()
  plant = aj.scale_parameters(model, 1.1)
  gains = aj.asmc_gains()._replace(psi0=np.full(6, 5.0))
  return plant, model, gains, aj.paper_reference()


def _fault_in_force(fault, t):
  """The reference's reading of the fault types (``faults`` module docstring)."""
  onset = float(fault.onset)
  level = 1.0 if t >= onset else 0.0
  if fault.ramp is not None and float(fault.ramp) > 0:
    level = min(max((t - onset) / float(fault.ramp), 0.0), 1.0)
  if fault.period is not None:
    period, duty = float(fault.period), float(fault.duty)
    if ((t - onset) % period) >= duty * period:
      level = 0.0
  return level


def reference_loop(plant, model, gains, fault, reference, world, steps=STEPS, dt=DT, row=0):
  """(q, tau_a, saturated) per sample (steps, n) of the loop in ``world``, in NumPy and
  Pinocchio; saturated: the command the drive received was beyond its limit."""
  arr = lambda x: np.asarray(x, np.float64)
  (alpha, boundary, delta, psi), (amp, omega, phase, offset), model_terms, accel = (
      pinocchio_loop_parts(plant, model, gains, reference))
  n = alpha.shape[0]
  full = lambda x: np.broadcast_to(arr(x), (n,)).copy()
  limit, rate, lag = full(world.torque_limit), full(world.rate_limit), full(world.drive_lag)
  counts, std, cutoff = full(world.encoder_counts), full(world.noise_std), \
      full(world.velocity_cutoff)

  def encoder(q_):
    res = 2 * np.pi / np.where(counts > 0, counts, 1.0)
    return np.where(counts > 0, np.round(q_ / res) * res, q_)

  q, qd = np.zeros(n), np.zeros(n)
  readings = [encoder(q)] * world.measurement_delay
  rates = [qd.copy()] * world.measurement_delay
  previous, velocity = encoder(q), qd.copy()
  commands = [np.zeros(n)] * world.command_delay
  drive_torque, held = np.zeros(n), np.zeros(n)
  out = {"q": [], "tau_a": [], "saturated": []}
  for k in range(steps):
    t = k * dt
    arg = omega * t + phase
    q_d, qd_d, qdd_d = offset + amp * np.sin(arg), amp * omega * np.cos(arg), \
        -amp * omega**2 * np.sin(arg)
    z = np.asarray(sensing.noise(world, row, k, n, jnp.float64))
    y = encoder(q) + std * z
    readings.append(y)
    rates.append(qd.copy())
    seen, rate_seen = readings.pop(0), rates.pop(0)
    difference = (seen - previous) / dt
    if world.velocity == "exact":
      v = rate_seen
    elif world.velocity == "difference":
      v = difference
    else:
      v = velocity + (1 - np.exp(-2 * np.pi * cutoff * dt)) * (difference - velocity)
    previous, velocity = seen, v
    e, e_rate = q_d - seen, qd_d - v
    s = alpha * e + e_rate
    mass, bias = model_terms(seen, v)
    tau_c = mass @ (qdd_d + alpha * e_rate + psi * np.clip(s / boundary, -1.0, 1.0)) + bias
    psi = psi + dt * delta * np.abs(s)
    commands.append(tau_c)
    command = commands.pop(0)
    out["saturated"].append(np.abs(command) > limit)
    tau = np.clip(command, -limit, limit)
    tau = np.where(np.isfinite(rate),
                   drive_torque + np.clip(tau - drive_torque, -rate * dt, rate * dt), tau)
    tau = np.where(lag > 0, drive_torque + (1 - np.exp(-dt / np.where(lag > 0, lag, 1.0)))
                   * (tau - drive_torque), tau)
    drive_torque = tau
    level = _fault_in_force(fault, t)
    tau_a = (1.0 + level * (arr(fault.phi) - 1.0)) * tau
    if fault.bias is not None and t >= float(fault.onset):
      tau_a = tau_a + arr(fault.bias)
    if fault.lock is not None:
      if t < float(fault.onset):
        held = tau_a.copy()
      else:
        tau_a = np.where(arr(fault.lock) > 0, held, tau_a)
    out["q"].append(q.copy())
    out["tau_a"].append(tau_a.copy())
    q, qd = rk4_step(accel, q, qd, tau_a, dt)
  return {k: np.asarray(v) for k, v in out.items()}


REAL = World(torque_limit=40.0, rate_limit=2e4, drive_lag=4e-3, encoder_counts=2.0 ** 16,
             noise_std=1e-4, velocity_cutoff=150.0, seed=7, velocity="filtered",
             measurement_delay=2, command_delay=1)
WORLDS = {
    "limit_noise_difference_delay": World(torque_limit=40.0, noise_std=1e-5, seed=3,
                                          velocity="difference", measurement_delay=1),
    "everything": REAL,
    "exact_velocity_delayed": World(velocity="exact", measurement_delay=3, command_delay=2),
}
FAULTS = {
    "pdt": faults.pdt(aj.PAPER_CASES["case2"], onset=0.02),
    "ramp": faults.ramp(aj.PAPER_CASES["case2"], onset=0.01, duration=0.03),
    "intermittent": faults.intermittent(aj.PAPER_CASES["case1"], onset=0.0053, period=0.01,
                                        duty=0.4),
    "lock": faults.lock([1, 4], 6, onset=0.03),
    "bias": faults.bias([3.0, -2.0, 1.0, 0.5, 0.0, 0.1], onset=0.015),
    "loss": faults.loss([2], 6, onset=0.02),
}


def _check_rows(got, expected_rows):
  for b, expected in enumerate(expected_rows):
    np.testing.assert_allclose(np.asarray(got.series.q[b]), expected["q"], rtol=0,
                               atol=STATE_ATOL, err_msg=f"row {b}")
    np.testing.assert_allclose(np.asarray(got.series.tau_a[b]), expected["tau_a"], rtol=0,
                               atol=TORQUE_ATOL, err_msg=f"row {b}")
    np.testing.assert_allclose(np.asarray(got.metrics.time_saturated[b]),
                               DT * expected["saturated"].sum(axis=0), rtol=1e-12,
                               err_msg=f"row {b}")


@pytest.mark.parametrize("world_name", sorted(WORLDS))
def test_the_loop_in_a_world_matches_an_independent_pinocchio_loop(world_name):
  """Each world with the paper's PDT; the fullest one with every fault type, mixed in one
  batch (row b is fault type b, its noise keyed by rollout b)."""
  plant, model, gains, reference = _inputs()
  world = WORLDS[world_name]
  config = aj.RolloutConfig(dt=DT, horizon=STEPS * DT, transient=0.03, record_every=1)
  names = sorted(FAULTS) if world_name == "everything" else ["pdt"]
  rows = [faults.every_field(FAULTS[name]) for name in names]  # types batch together
  fault = jax.tree.map(lambda *leaves: jnp.stack(leaves), *rows)
  got = aj.simulate(plant, model, gains, fault, reference, config, world=world)
  assert np.any(got.metrics.time_saturated > 0) == (world_name != "exact_velocity_delayed")
  _check_rows(got, [reference_loop(plant, model, gains, FAULTS[name], reference, world,
                                   row=b) for b, name in enumerate(names)])


def test_the_default_world_is_the_ideal_loop_to_the_bit():
  plant, model, gains, reference = _inputs()
  fault = FAULTS["pdt"]
  config = aj.RolloutConfig(dt=DT, horizon=0.04, transient=0.01, record_every=0)
  ideal = aj.simulate(plant, model, gains, fault, reference, config).metrics
  default = aj.simulate(plant, model, gains, fault, reference, config, world=World()).metrics
  for name, a, b in zip(ideal._fields, ideal, default):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)


def test_noise_is_keyed_by_rollout_not_by_batch_position_or_size():
  plant, model, gains, reference = _inputs()
  config = aj.RolloutConfig(dt=DT, horizon=0.02, transient=0.0, record_every=0)
  world = World(noise_std=1e-3, velocity="difference", seed=11)
  fault = aj.pdt(jnp.ones((3, 6)))
  three = aj.simulate(plant, model, gains, fault, reference, config, world=world).metrics
  alone = aj.simulate(plant, model, gains, aj.pdt(jnp.ones(6)), reference, config,
                      world=world.replace(rollout=2)).metrics
  np.testing.assert_array_equal(np.asarray(three.iae[2]), np.asarray(alone.iae[0]))
  assert not np.array_equal(np.asarray(three.iae[0]), np.asarray(three.iae[1]))


def gradient_and_differences() -> tuple[list, list]:
  """(d ISE / d (alpha, boundary, delta) scales, their central differences) with every
  element of the world on and a lock fault."""
  plant, model, gains, reference = _inputs()
  fault = FAULTS["lock"]
  world = REAL.replace(torque_limit=60.0, encoder_counts=0.0)  # quantization: see below
  config = aj.RolloutConfig(dt=DT, horizon=0.05, transient=0.0, record_every=0)

  def ise(scale):
    g = gains._replace(alpha=gains.alpha * scale[0], boundary=gains.boundary * scale[1],
                       delta=gains.delta * scale[2])
    return jnp.sum(aj.simulate(plant, model, g, fault, reference, config,
                               world=world).metrics.ise)

  x = jnp.ones(3)
  grad = np.asarray(jax.grad(ise)(x))
  steps = 1e-6 * np.eye(3)
  fd = [(float(ise(x + s)) - float(ise(x - s))) / 2e-6 for s in steps]
  return grad.tolist(), fd


def test_gradients_in_a_world_match_central_differences():
  grad, fd = gradient_and_differences()
  for g, d in zip(grad, fd):
    np.testing.assert_allclose(g, d, rtol=FD_RTOL, atol=1e-12 * abs(d))


def test_quantization_passes_derivatives_straight_through():
  q = jnp.array([0.1, -0.3, 1.7])
  counts = jnp.array([4096.0, 0.0, 100.0])
  read = sensing.quantize(q, counts)
  np.testing.assert_allclose(np.asarray(read[1]), -0.3)
  assert abs(float(read[0]) - round(0.1 / (2 * np.pi / 4096)) * 2 * np.pi / 4096) < 1e-15
  np.testing.assert_array_equal(np.asarray(jax.jacfwd(sensing.quantize)(q, counts)),
                                np.eye(3))


@pytest.mark.parametrize("world, fragment", [
    (World(torque_limit=-1.0), "world.torque_limit[0]=-1.0 is not allowed; it must be > 0"),
    (World(noise_std=float("nan")), "world.noise_std[0]=nan is not allowed"),
    (World(noise_std=-1e-5), "world.noise_std[0]=-1e-05 is not allowed"),
    (World(encoder_counts=10.5), "world.encoder_counts[0]=10.5 is not allowed"),
    (World(measurement_delay=100), "world.measurement_delay=100 is not allowed"),
    (World(command_delay=-1), "world.command_delay=-1 is not allowed"),
    (World(velocity="kalman"), "world.velocity='kalman' is not allowed"),
    (World(torque_limit=jnp.ones(4)), "world.torque_limit has shape (4,)"),
])
def test_bad_worlds_are_refused(world, fragment):
  plant, model, gains, reference = _inputs()
  config = aj.RolloutConfig(dt=DT, horizon=0.02, transient=0.0, record_every=0)
  with pytest.raises(ValueError) as info:
    aj.simulate(plant, model, gains, FAULTS["pdt"], reference, config, world=world)
  assert fragment in str(info.value), str(info.value)


@pytest.mark.parametrize("fault, fragment", [
    (FAULTS["ramp"]._replace(ramp=jnp.asarray(-1.0)), "fault.ramp[]=-1.0 is not allowed"),
    (FAULTS["intermittent"]._replace(duty=jnp.asarray(1.5)), "fault.duty[]=1.5 is outside"),
    (FAULTS["intermittent"]._replace(duty=None), "fault.period and fault.duty go together"),
    (FAULTS["lock"]._replace(lock=jnp.full(6, 0.5)), "fault.lock[0]=0.5 is not allowed"),
    (FAULTS["bias"]._replace(bias=jnp.full(6, jnp.inf)), "is not finite"),
])
def test_bad_fault_types_are_refused(fault, fragment):
  plant, model, gains, reference = _inputs()
  config = aj.RolloutConfig(dt=DT, horizon=0.02, transient=0.0, record_every=0)
  with pytest.raises(ValueError) as info:
    aj.simulate(plant, model, gains, fault, reference, config)
  assert fragment in str(info.value), str(info.value)


def test_the_fused_engine_refuses_a_world_and_auto_falls_back():
  plant, model, gains, reference = _inputs()
  config = aj.RolloutConfig(dt=DT, horizon=0.02, transient=0.0, record_every=0)
  with pytest.raises(ValueError, match="engine='fused' is not allowed: it needs world=None"):
    aj.simulate(plant, model, gains, FAULTS["pdt"], reference, config, world=REAL,
                engine="fused")
  with pytest.raises(ValueError, match="it needs fault=a PDT fault"):
    aj.simulate(plant, model, gains, FAULTS["lock"], reference, config, engine="fused")
  auto = aj.simulate(plant, model, gains, FAULTS["pdt"], reference, config, world=REAL,
                     engine="auto").metrics
  xla = aj.simulate(plant, model, gains, FAULTS["pdt"], reference, config, world=REAL).metrics
  np.testing.assert_array_equal(np.asarray(auto.iae), np.asarray(xla.iae))


WORLD_TABLE = {"torque_limit": 40.0, "noise_std": 1e-4, "velocity": "filtered",
               "velocity_cutoff": 200.0, "measurement_delay": 1, "command_delay": 1,
               "seed": 5}


def test_a_sweep_in_a_world_equals_simulate_with_each_rollout_keyed_by_its_index():
  from asmc_jax import sweep  # pylint: disable=import-outside-toplevel
  from asmc_jax.sweep.plan import expand  # pylint: disable=import-outside-toplevel
  from test_sweep import BATCH_SHAPE_RTOL, TINY  # pylint: disable=import-outside-toplevel
  spec = sweep.load_spec({**TINY, "world": WORLD_TABLE})
  ds = sweep.run_sweep(spec)  # 4 chunks of 6, 2, 6, 2 rollouts
  plan = expand(spec)
  assert plan.world.velocity == "filtered" and plan.world.command_delay == 1
  plant, gains, fault = plan.inputs(np.arange(plan.num_rollouts))
  expected = aj.simulate(plant, plan.model, gains, fault, plan.reference, plan.config,
                         world=plan.world).metrics
  for field in ("max_abs_error", "iae", "max_abs_tau", "tau_variation"):
    want = np.asarray(getattr(expected, field)).reshape(ds[field].shape)
    np.testing.assert_allclose(ds[field].values, want, rtol=BATCH_SHAPE_RTOL, atol=0,
                               err_msg=field)
  assert float(ds["max_abs_tau"].max()) <= 40.0
  ideal = sweep.run_sweep(sweep.load_spec(TINY))
  assert not np.array_equal(ds["iae"].values, ideal["iae"].values)
  assert "world" not in sweep.load_spec(TINY).spec  # specs without a world keep their form


@pytest.mark.parametrize("table, fragment", [
    ({"torque_limit": -5.0}, "world.torque_limit=-5.0 is not allowed"),
    ({"noise_std": float("nan")}, "world.noise_std=nan is not allowed"),
    ({"velocity": "kalman"}, "world.velocity='kalman' is not allowed"),
    ({"measurement_delay": 10**6}, "world.measurement_delay=1000000 is not allowed"),
    ({"encoder_counts": 0.5}, "world.encoder_counts=0.5 is not allowed"),
    ({"lag": 0.1}, "world"),
])
def test_bad_world_tables_are_refused(table, fragment):
  from asmc_jax import sweep  # pylint: disable=import-outside-toplevel
  from test_sweep import TINY  # pylint: disable=import-outside-toplevel
  with pytest.raises(ValueError) as info:
    sweep.load_spec({**TINY, "world": table})
  assert fragment in str(info.value), str(info.value)
  with pytest.raises(ValueError, match="run.engine='fused' is not allowed; it needs no "
                     r"\[world\] table"):
    sweep.load_spec({**TINY, "world": WORLD_TABLE, "run": {"engine": "fused"}})


AXES_WORLD = {"velocity": "difference", "noise_std": 1e-5, "measurement_delay": 1,
              "axes": {"torque_limit": [float("inf"), 30.0], "noise_std": [0.0, 1e-4],
                       "measurement_delay": [1, 2]}}
TYPED_FAULT = {"types": ["pdt", "lock", "loss", "bias", "intermittent", "ramp"],
               "bias": [2.0, 2.0, 1.0, 0.2, 0.2, 0.05], "period": 0.05, "duty": 0.6,
               "ramp": 0.04}


def test_a_sweep_over_world_axes_and_fault_types_equals_simulate_per_rollout():
  """Dims world_measurement_delay (a program per delay, first) x world_torque_limit x
  world_noise_std x fault_type; each rollout's world and fault are its rows, and simulate
  with those rows, one call per delay, gives the sweep's metrics."""
  from asmc_jax import sweep  # pylint: disable=import-outside-toplevel
  from asmc_jax.sweep.plan import expand  # pylint: disable=import-outside-toplevel
  from test_sweep import BATCH_SHAPE_RTOL, TINY  # pylint: disable=import-outside-toplevel
  raw = {**TINY, "world": AXES_WORLD, "fault": TYPED_FAULT, "onset": {"values": [0.05]},
         "phi": {**TINY["phi"], "samples": 3}, "run": {"batch_size": 40}}
  spec = sweep.load_spec(raw)
  ds = sweep.run_sweep(spec)  # 2 x 2 x 2 x 2 x 6 x 3 = 288 rollouts in chunks of 36
  assert ds["max_abs_error"].dims[:6] == ("controller", "world_measurement_delay",
                                          "world_torque_limit", "world_noise_std",
                                          "fault_type", "sample")
  assert list(ds["fault_type"].values) == TYPED_FAULT["types"]
  plan = expand(spec)
  assert plan.grid(40).chunks == (1, 1, 1, 2, 6, 3)
  assert plan.grid(10**6).chunks == (1, 1, 2, 2, 6, 3)  # one delay a chunk, however large
  rows = np.arange(plan.num_rollouts)
  with pytest.raises(ValueError, match="rollouts of 2 loop structures"):
    plan.world_rows(rows)
  delay = np.unravel_index(rows, plan.shape)[1]
  for d in (0, 1):
    mine = rows[delay == d]
    plant, gains, fault = plan.inputs(mine)
    world = plan.world_rows(mine).replace(rollout=mine.astype(np.uint32))
    assert world.measurement_delay == d + 1
    expected = aj.simulate(plant, plan.model, gains, fault, plan.reference, plan.config,
                           world=world).metrics
    for field in ("max_abs_error", "iae", "max_abs_tau", "time_saturated"):
      got = ds[field].values.reshape((len(rows),) + ds[field].shape[len(plan.shape):])[mine]
      np.testing.assert_allclose(got, np.asarray(getattr(expected, field)),
                                 rtol=BATCH_SHAPE_RTOL, atol=0, err_msg=f"{field}, delay {d}")
  one, two = (ds["iae"].sel(world_measurement_delay=d) for d in (1, 2))
  assert not np.array_equal(one.values, two.values)
  saturated = ds["time_saturated"].sum("joint")
  assert float(saturated.sel(world_torque_limit=float("inf")).max()) == 0.0
  assert float(saturated.sel(world_torque_limit=30.0).min()) > 0.0
  assert float(ds["max_abs_tau"].sel(world_torque_limit=30.0).max()) <= 30.0
  noisy = ds["iae"].sel(world_noise_std=1e-4, world_torque_limit=float("inf"))
  quiet = ds["iae"].sel(world_noise_std=0.0, world_torque_limit=float("inf"))
  assert not np.array_equal(noisy.values, quiet.values)


def test_typed_faults_act_on_the_joints_phi_degrades():
  from asmc_jax.model.faults import Fault, NEUTRAL, TYPES  # pylint: disable=import-outside-toplevel
  from asmc_jax.sweep.plan import typed_faults  # pylint: disable=import-outside-toplevel
  phi = np.array([[1.0, 0.4, 0.0]] * len(TYPES))
  table = {"ramp": 0.3, "period": 0.2, "duty": 0.25, "bias": [1.0, 2.0, 3.0]}
  got = typed_faults(np.arange(len(TYPES)), Fault(phi, np.full(len(TYPES), 0.1)), table)
  row = {name: i for i, name in enumerate(TYPES)}
  np.testing.assert_array_equal(got.phi[row["pdt"]], [1.0, 0.4, 0.0])
  np.testing.assert_array_equal(got.phi[row["loss"]], [1.0, 0.0, 0.0])
  np.testing.assert_array_equal(got.phi[row["lock"]], [1.0, 1.0, 1.0])
  np.testing.assert_array_equal(got.lock[row["lock"]], [0.0, 1.0, 1.0])
  np.testing.assert_array_equal(got.phi[row["bias"]], [1.0, 1.0, 1.0])
  np.testing.assert_allclose(got.bias[row["bias"]], [0.0, 1.2, 3.0])
  assert got.ramp[row["ramp"]] == 0.3 and got.ramp[row["pdt"]] == NEUTRAL["ramp"]
  assert (got.period[row["intermittent"]], got.duty[row["intermittent"]]) == (0.2, 0.25)
  assert (got.period[row["pdt"]], got.duty[row["pdt"]]) == (NEUTRAL["period"], 1.0)
  assert not got.lock[row["pdt"]].any() and not got.bias[row["pdt"]].any()


@pytest.mark.parametrize("tables, fragment", [
    ({"world": {"axes": {"measurement_delay": [0, 10**6]}}},
     "world.axes.measurement_delay[1]=1000000 is not allowed; a delay must be shorter"),
    ({"world": {"axes": {"command_delay": [1, 1]}}}, "the levels must be distinct"),
    ({"world": {"axes": {"velocity": ["exact", "kalman"]}}},
     "world.axes.velocity[1]='kalman' is not allowed"),
    ({"world": {"axes": {"noise_std": [0.0, -1e-5]}}},
     "world.axes.noise_std[1]=-1e-05 is not allowed"),
    ({"world": {"axes": {"torque_limit": [150.0, 150.0]}}}, "the levels must be distinct"),
    ({"world": {"axes": {"noise": [0.0]}}}, "noise"),
    ({"fault": {"types": ["pdt", "stuck"]}}, "fault.types[1]='stuck' is not allowed; choose "
     "one of ('pdt', 'ramp', 'intermittent', 'lock', 'bias', 'loss')"),
    ({"fault": {"types": ["bias"]}}, "it needs fault.bias"),
    ({"fault": {"types": ["intermittent"], "duty": 0.0}}, "fault.duty=0.0 is not allowed"),
    ({"fault": {"types": ["lock"]}, "run": {"engine": "fused"}},
     "run.engine='fused' is not allowed; it needs fault.types = [\"pdt\"]"),
])
def test_bad_world_axes_and_fault_tables_are_refused(tables, fragment):
  from asmc_jax import sweep  # pylint: disable=import-outside-toplevel
  from test_sweep import TINY  # pylint: disable=import-outside-toplevel
  with pytest.raises(ValueError) as info:
    sweep.load_spec({**TINY, **tables})
  assert fragment in str(info.value), str(info.value)


def test_a_tuning_spec_trains_in_its_world_with_each_scenario_keyed_by_its_index():
  from asmc_jax import tuning  # pylint: disable=import-outside-toplevel
  from asmc_jax.tuning import loss as tuning_loss  # pylint: disable=import-outside-toplevel
  document = {"controller": "asmc", "dtype": "float64", "world": WORLD_TABLE,
              "rollout": {"horizon": 0.05, "transient": 0.02},
              "batch": {"train": 2, "validation": 3}}
  spec = tuning.spec_from_dict(document)
  assert spec.world["velocity"] == "filtered" and tuning.resolve_engine(spec) == "xla"
  setup = tuning.setup(spec)
  val = setup.val
  np.testing.assert_array_equal(np.asarray(val.world.rollout), [0, 1, 2])
  ones = jnp.ones(len(tuning_loss.Terms._fields))
  _, aux = tuning_loss.batch_loss(setup.init, val, setup.model, setup.reference, ones,
                                  spec.rollout, spec.loss)
  world = jax.tree.map(lambda x: x[0], val.world.replace(rollout=None))
  expected = aj.simulate(val.plant, setup.model, setup.init, val.fault, setup.reference,
                         spec.rollout, world=world).metrics
  np.testing.assert_allclose(np.asarray(aux.metrics.iae), np.asarray(expected.iae),
                             rtol=1e-12)
  with pytest.raises(ValueError, match=r"engine='fused' is not allowed: it needs \[world\]"):
    tuning.spec_from_dict({**document, "engine": "fused"})


def test_a_tuning_spec_draws_each_scenarios_world_from_its_ranges():
  from asmc_jax import tuning  # pylint: disable=import-outside-toplevel
  ranges = {"noise_std": [1e-6, 3e-5], "torque_limit": [80.0, 120.0]}
  document = {"controller": "asmc", "dtype": "float64",
              "world": {**WORLD_TABLE, "ranges": ranges},
              "rollout": {"horizon": 0.05, "transient": 0.02},
              "batch": {"train": 2, "validation": 64}}
  spec = tuning.spec_from_dict(document)
  val = tuning.setup(spec).val
  for name, (low, high) in ranges.items():
    values = np.asarray(getattr(val.world, name))
    assert values.shape == (64, 6) and np.all(values == values[:, :1]), name
    assert low <= values.min() < values.max() <= high, name
    assert len(np.unique(values[:, 0])) == 64, name
  fixed = tuning.setup(tuning.spec_from_dict({**document, "world": WORLD_TABLE})).val
  np.testing.assert_array_equal(np.asarray(val.fault.phi), np.asarray(fixed.fault.phi))
  np.testing.assert_array_equal(np.asarray(val.world.drive_lag), np.asarray(fixed.world.drive_lag))
  for ranges_, fragment in [({"noise_std": [2e-5, 1e-5]}, "low <= high"),
                            ({"measurement_delay": [0, 2]}, "sets the loop's structure"),
                            ({"noise_std": [0.0]}, "it must be [low, high]")]:
    with pytest.raises(ValueError, match=re.escape(fragment)):
      tuning.spec_from_dict({**document, "world": {**WORLD_TABLE, "ranges": ranges_}})


def test_the_saturation_term_is_the_time_at_the_limit_and_needs_cma_es():
  from asmc_jax import tuning  # pylint: disable=import-outside-toplevel
  from asmc_jax.tuning import loss as tuning_loss  # pylint: disable=import-outside-toplevel
  document = {"controller": "asmc", "dtype": "float64",
              "world": {**WORLD_TABLE, "torque_limit": 20.0},
              "rollout": {"horizon": 0.05, "transient": 0.02},
              "loss": {"ise_weight": 1.0, "saturation_weight": 2.0},
              "optimizer": {"name": "cmaes"}, "batch": {"train": 2, "validation": 3}}
  spec = tuning.spec_from_dict(document)
  setup = tuning.setup(spec)
  ones = jnp.ones(len(tuning_loss.Terms._fields))
  _, aux = tuning_loss.batch_loss(setup.init, setup.val, setup.model, setup.reference, ones,
                                  spec.rollout, spec.loss)
  saturated = np.asarray(aux.metrics.time_saturated)
  assert saturated.max() > 0
  np.testing.assert_allclose(np.asarray(aux.terms.saturation), saturated.mean(axis=-1))
  scales = np.asarray(tuning_loss.normalizers_for(aux))
  assert scales[tuning_loss.Terms._fields.index("saturation")] == 1.0
  with pytest.raises(ValueError, match="loss.saturation_weight=2.0 is not allowed with "
                     "optimizer.name='adam'"):
    tuning.spec_from_dict({**document, "optimizer": {"name": "adam"}})


def test_the_shipped_realistic_gains_load_by_name_and_name_no_machine_path():
  gains = aj.load_gains("irb120-realistic")["asmc"]
  assert gains.alpha.shape == (6,) and gains.psi_max is not None
  from asmc_jax.io import gains as gains_io  # pylint: disable=import-outside-toplevel
  metadata = gains_io.load_metadata("irb120-realistic")
  assert metadata["world"]["measurement_delay"] == 1
  assert metadata["world"]["torque_limit"] == [150.0] * 6

  def strings(value):
    if isinstance(value, dict):
      return [s for v in value.values() for s in strings(v)]
    if isinstance(value, list):
      return [s for v in value for s in strings(v)]
    return [value] if isinstance(value, str) else []

  assert not [s for s in strings(metadata) if s.startswith("/") or ":\\" in s]


def test_the_cli_and_sweep_specs_take_the_shipped_gains_by_name():
  from asmc_jax import sweep  # pylint: disable=import-outside-toplevel
  from asmc_jax.cli import paper as cli_paper  # pylint: disable=import-outside-toplevel
  from test_sweep import TINY  # pylint: disable=import-outside-toplevel
  shipped = aj.load_gains("irb120-realistic")["asmc"]
  loaded = cli_paper._load_gains("irb120-realistic", "float64")  # pylint: disable=protected-access
  np.testing.assert_array_equal(np.asarray(loaded["ASMC"].alpha), np.asarray(shipped.alpha))
  spec = sweep.load_spec(TINY, gains="irb120-realistic")
  np.testing.assert_allclose(spec.spec["controllers"]["asmc"]["alpha"],
                             np.asarray(shipped.alpha), rtol=1e-7)
  with pytest.raises(FileNotFoundError, match="nor a shipped set: irb120-realistic"):
    cli_paper._load_gains("irb120-robust", "float64")  # pylint: disable=protected-access

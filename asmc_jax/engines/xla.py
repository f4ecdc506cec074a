"""The XLA engine: one closed loop as a ``lax.scan``, batched by ``jit(vmap(rollout))``.

Each control sample k (t_k = k dt):

  1. the controller reads (q_k, q'_k) and q_d(t_k) and computes tau_c, eqs. (8)/(25);
  2. the fault gives tau_a = Phi(t_k) tau_c, eq. (2), held over the sample;
  3. the plant integrates eq. (1) from t_k to t_k + dt (RK4 by default, in
     ``plant_substeps`` equal sub-steps).

In a ``World`` (``model.world``) the controller reads what ``control.sensing`` gives
(encoder, noise, delay, an estimated q') instead of (q_k, q'_k), and the drive
(``control.actuation``: delay, limits, lag) stands between tau_c and the fault.
The metrics are then of the true error q_d - q and of the drive's torque (tau_c in
the ideal world).

``rollout`` is written for one closed loop; ``simulate_xla`` runs a batch of them.
"""

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from asmc_jax import dynamics
from asmc_jax.control import actuation, controllers, sensing
from asmc_jax.control import metrics as metrics_lib
from asmc_jax.control.integrators import INTEGRATORS
from asmc_jax.engines.config import RolloutConfig, RolloutResult, Series
from asmc_jax.model import faults as faults_lib
from asmc_jax.model.robot import Robot
from asmc_jax.model.world import World
from asmc_jax.plants import plant_dynamics


class _Carry(NamedTuple):
  step: jax.Array
  q: jax.Array
  qd: jax.Array
  controller: controllers.ControllerState
  metrics: metrics_lib.Accumulator
  loop: Optional["_LoopState"] = None  # None: the paper's ideal loop and PDT fault


class _LoopState(NamedTuple):
  sensor: Optional[sensing.SensorState]  # None without a world
  drive: Optional[actuation.DriveState]
  held: jax.Array  # (n,) the torque a locking actuator keeps (faults.locked_torque)


def _plant_step(config: RolloutConfig, plant, q, qd, tau_a):
  dynamics = plant_dynamics(config.plant)
  integrate = INTEGRATORS[config.integrator]
  h = config.dt / config.plant_substeps

  def substep(_, state):
    return integrate(dynamics, plant, state[0], state[1], tau_a, h)

  if config.plant_substeps == 1:
    return substep(0, (q, qd))
  return jax.lax.fori_loop(0, config.plant_substeps, substep, (q, qd))


def _in_bounds(config: RolloutConfig, q, qd, tau):
  finite = jnp.isfinite(q).all() & jnp.isfinite(qd).all() & jnp.isfinite(tau).all()
  return (finite & (jnp.abs(q) <= config.position_limit).all()
          & (jnp.abs(qd) <= config.velocity_limit).all())


def _scan_unrecorded(control_step, carry, num_steps: int, block: int):
  """Runs ``num_steps`` samples keeping no outputs, rematerialised per block."""

  def unrecorded(carry, x):
    carry, _ = control_step(carry, x)
    return carry, None

  def run(carry, length):
    return jax.lax.scan(unrecorded, carry, None, length=length)[0]

  if not block or block >= num_steps:
    return run(carry, num_steps)
  num_blocks, remainder = divmod(num_steps, block)
  run_block = jax.checkpoint(lambda c: run(c, block))
  carry = jax.lax.scan(lambda c, _: (run_block(c), None), carry, None,
                       length=num_blocks)[0]
  return run(carry, remainder) if remainder else carry


def rollout(plant, model: Robot, gains: controllers.Gains,
            fault: faults_lib.Fault, reference, config: RolloutConfig,
            q0: Optional[jax.Array] = None,
            qd0: Optional[jax.Array] = None,
            world: Optional[World] = None) -> RolloutResult:
  """One closed-loop rollout; pure, so ``vmap`` and ``grad`` apply.

  Args:
    plant: the plant's parameters, as backend ``config.plant`` wants them (a
      ``Robot`` for ``"jax"``, an ``mjx.Model`` for ``"mjx"``).
    model: the controller's model (nominal parameters).
    gains: controller gains; SMC is ``delta = 0``.
    fault: PDT fault applied to the control torque.
    reference: desired trajectory, any pytree with ``at(t)``.
    config: static options.
    q0, qd0: (n,) initial state; zero by default (the paper's q(0) = q'(0) = 0).
    world: the loop's non-idealities (``model.world.World``, its per-joint fields
      (n,), as ``world.as_arrays`` gives them); None: the paper's ideal loop.

  Returns:
    metrics and, if ``config.record_every``, the time series.
  """
  n = model.num_joints
  dtype = model.mass.dtype
  q0 = jnp.zeros(n, dtype) if q0 is None else q0
  qd0 = jnp.zeros(n, dtype) if qd0 is None else qd0
  dt = jnp.asarray(config.dt, dtype)
  model = dynamics.prepare(model)
  if config.plant == "jax":
    plant = dynamics.prepare(plant)

  ideal = world is None and faults_lib.is_pdt(fault)
  index = None if world is None or world.rollout is None else world.rollout
  index = jnp.zeros((), jnp.uint32) if index is None else index

  def control_step(carry: _Carry, _):
    t = carry.step.astype(dtype) * dt
    desired = reference.at(t)
    # No world: the controller sees (q, q'), the drive gives tau_c and never clips it.
    sensor = drive = clipped = None
    if world is None:
      q_seen, qd_seen = carry.q, carry.qd
    else:
      (q_seen, qd_seen), sensor = sensing.observe(world, carry.loop.sensor, carry.q,
                                                  carry.qd, dt, index, carry.step)
    out, controller_next = controllers.step(
        gains, carry.controller, model, q_seen, qd_seen, desired, dt,
        config.switching)
    if world is None:
      tau, error = out.tau, out.error
    else:
      clipped = actuation.saturated(world, carry.loop.drive, out.tau)
      tau, drive = actuation.drive(world, carry.loop.drive, out.tau, dt)
      error = desired[0] - carry.q
    tau_a = faults_lib.actuator_torque(fault, t, tau)
    if not ideal:
      tau_a, held = faults_lib.locked_torque(fault, t, tau_a, carry.loop.held)
    q_next, qd_next = _plant_step(config, plant, carry.q, carry.qd, tau_a)
    ok = _in_bounds(config, q_next, qd_next, tau)
    diverged = carry.metrics.diverged | ~ok
    acc = metrics_lib.update(carry.metrics, t, error, tau, dt,
                             config.transient, carry.step == 0, ~ok, clipped)
    record = Series(t=t, q=carry.q, qd=carry.qd, q_desired=desired[0],
                    error=error, surface=out.surface, tau_c=out.tau,
                    tau_a=tau_a, psi_hat=carry.controller.psi_hat)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(diverged, b, a), new, old)
    loop = None if ideal else keep(_LoopState(sensor, drive, held), carry.loop)
    carry = _Carry(
        step=carry.step + 1,
        q=jnp.where(diverged, carry.q, q_next),
        qd=jnp.where(diverged, carry.qd, qd_next),
        controller=keep(controller_next, carry.controller),
        metrics=acc, loop=loop)
    return carry, record

  loop = None if ideal else _LoopState(
      None if world is None else sensing.init(world, q0, qd0),
      None if world is None else actuation.init(world, n, dtype), jnp.zeros(n, dtype))
  carry = _Carry(step=jnp.zeros((), jnp.int32), q=q0, qd=qd0,
                 controller=controllers.init(gains),
                 metrics=metrics_lib.init(n, dtype), loop=loop)

  if config.record_every:
    def recorded_block(carry, _):
      carry, records = jax.lax.scan(control_step, carry, None,
                                    length=config.record_every)
      return carry, jax.tree.map(lambda x: x[0], records)

    carry, series = jax.lax.scan(recorded_block, carry, None,
                                 length=config.num_records)
    remainder = config.num_steps - config.num_records * config.record_every
    if remainder:
      carry, _ = jax.lax.scan(control_step, carry, None, length=remainder)
  else:
    carry = _scan_unrecorded(control_step, carry, config.num_steps,
                             config.checkpoint_every)
    series = None

  metrics = metrics_lib.finalize(carry.metrics, carry.controller.psi_hat)
  return RolloutResult(metrics=metrics, series=series)


@functools.partial(jax.jit, static_argnames=("config",))
def simulate_batch(plant, model, gains, fault, reference, config, q0, qd0, world=None):
  """``vmap(rollout)`` over a batch whose every leaf has a leading axis B; a world's
  ``rollout`` (None) becomes each row's index, 0 to B - 1."""
  if world is not None and world.rollout is None:
    world = world.replace(rollout=jnp.arange(q0.shape[0], dtype=jnp.uint32))
  return jax.vmap(rollout, in_axes=(0, 0, 0, 0, 0, None, 0, 0, 0))(
      plant, model, gains, fault, reference, config, q0, qd0, world)

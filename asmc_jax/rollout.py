"""Closed-loop rollouts: controller, fault and plant stepped by ``lax.scan``.

Each control sample k (t_k = k dt):

  1. the controller reads (q_k, q'_k) and q_d(t_k) and computes tau_c, eqs. (8)/(25);
  2. the fault gives tau_a = Phi(t_k) tau_c, eq. (2), held over the sample;
  3. the plant integrates eq. (1) from t_k to t_k + dt (RK4 by default, in
     ``plant_substeps`` equal sub-steps).

``rollout`` is written for one closed loop; ``simulate`` validates its inputs,
broadcasts them to one batch and runs ``jit(vmap(rollout))``.
"""

import dataclasses
import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from asmc_jax import controllers
from asmc_jax import dynamics
from asmc_jax import faults as faults_lib
from asmc_jax import metrics as metrics_lib
from asmc_jax import validation
from asmc_jax.integrators import INTEGRATORS
from asmc_jax.plants import BACKENDS, plant_dynamics
from asmc_jax import chain as chain_lib
from asmc_jax.robot import Robot
from asmc_jax.trajectory import Sinusoid

# The fused engine's GPU adjoint.
BACKWARD_FORMS = ("auto", "one_kernel", "split", "staged", "staged_loop")
FUSED_BACKENDS = ("auto", "triton", "xla", "interpret")  # the fused engine's code form


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
  """Static options of a rollout (hashable: changing one recompiles).

  Attributes:
    dt: control sample time, also the plant step [s]. The paper uses 1 ms.
    horizon: simulated time [s]; the rollout has round(horizon / dt) samples.
    integrator: plant integrator, ``"rk4"`` or ``"semi_implicit_euler"``.
    plant_substeps: plant integration steps per control sample.
    switching: ``"sign"`` (eq. 9), ``"sat"`` (eq. 27) or ``"tanh"``.
    plant: plant backend, ``"jax"`` or ``"mjx"``.
    transient: start of the window of ``max_abs_error``, ``rms_error`` and
      ``soft_max_error`` [s]; the window must hold a sample (transient <=
      (num_steps - 1) dt).
    record_every: store the time series every this many samples; 0 stores none
      (metrics only, the fast path for sweeps).
    position_limit: |q| above which a rollout counts as diverged [rad].
    velocity_limit: |q'| above which a rollout counts as diverged [rad/s].
    checkpoint_every: with ``record_every == 0``, rematerialise the scan in
      blocks of this many samples (``jax.checkpoint``) so reverse-mode memory
      grows with num_steps / checkpoint_every + checkpoint_every instead of
      num_steps; 0 disables it. The fused engine's adjoint takes it as its K
      (checkpoints every K samples; 0: ceil(sqrt(num_steps))).
    backward_form: the fused engine's adjoint on a GPU, one kernel
      (``"one_kernel"``), two per segment (``"split"``: smaller kernels for
      Triton to compile) or a replay kernel per segment and six per sample
      (``"staged"``: the step's VJP cut into its parts, finish, each RK4 stage
      and the controller, the smallest kernels), or three per sample
      (``"staged_loop"``: the RK4 stages' VJPs as a loop in one kernel); same values
      (``fused.simulate_fused``). ``"auto"`` (``fused.resolve_backward_form``):
      ``"staged_loop"`` where it applies (RK4, stage_form ``"loop"``, one
      plant sub-step), the fastest Triton adjoint measured (1.5e8 robot-steps/s
      at 65,536 rollouts on an H200, about 500 s to compile), else
      ``"one_kernel"``. The XLA engine ignores it.
    fused_backend: the fused engine's code form (``fused.simulate_fused``'s
      ``backend``): ``"triton"`` (one GPU thread per rollout, forward and
      adjoint), ``"xla"`` (the same step as XLA vector code, both), or
      ``"interpret"``; ``"auto"`` (``fused.resolve_backends``): on a GPU the
      Triton forward for standard-DH arms of up to 6 joints (else XLA vector
      code) and the adjoint as XLA vector code, which compiles in about a
      minute (the staged Triton adjoint, which ``"triton"`` runs, took 430 s
      on an H200 and then runs 4.3 times faster); off a GPU ``"xla"``.
      The XLA engine ignores it.
  """

  dt: float = 1e-3
  horizon: float = 4.0
  integrator: str = "rk4"
  plant_substeps: int = 1
  switching: str = "sat"
  plant: str = "jax"
  transient: float = 1.0
  record_every: int = 1
  position_limit: float = 1e3
  velocity_limit: float = 1e4
  checkpoint_every: int = 0
  backward_form: str = "auto"
  fused_backend: str = "auto"

  def __post_init__(self):
    validation.check_positive_scalar("dt", self.dt)
    validation.check_positive_scalar("horizon", self.horizon)
    if self.dt > self.horizon:
      raise ValueError(f"dt={self.dt} must not exceed horizon={self.horizon}")
    validation.check_choice("integrator", self.integrator, tuple(INTEGRATORS))
    validation.check_choice("switching", self.switching,
                            tuple(controllers.SWITCHING))
    validation.check_choice("plant", self.plant, BACKENDS)
    validation.check_int("plant_substeps", self.plant_substeps, minimum=1)
    validation.check_int("record_every", self.record_every, minimum=0)
    validation.check_finite_scalar("transient", self.transient)
    validation.check_positive_scalar("position_limit", self.position_limit)
    validation.check_positive_scalar("velocity_limit", self.velocity_limit)
    validation.check_int("checkpoint_every", self.checkpoint_every, minimum=0)
    validation.check_choice("backward_form", self.backward_form, BACKWARD_FORMS)
    validation.check_choice("fused_backend", self.fused_backend, FUSED_BACKENDS)
    validation.check_rollout_config(self)
    validation.check_window(self)

  @property
  def num_steps(self) -> int:
    return int(round(self.horizon / self.dt))

  @property
  def num_records(self) -> int:
    return self.num_steps // self.record_every if self.record_every else 0


class Series(NamedTuple):
  """Time series sampled every ``record_every`` control samples.

  Leaves are (T, n) except ``t``: (T,). Values are those at the sample time
  t_k, before the step from t_k to t_k + dt.
  """

  t: jax.Array
  q: jax.Array
  qd: jax.Array
  q_desired: jax.Array
  error: jax.Array
  surface: jax.Array
  tau_c: jax.Array
  tau_a: jax.Array
  psi_hat: jax.Array


class RolloutResult(NamedTuple):
  """metrics: per-rollout ``Metrics``; series: ``Series`` or None."""

  metrics: metrics_lib.Metrics
  series: Optional[Series]


class _Carry(NamedTuple):
  step: jax.Array
  q: jax.Array
  qd: jax.Array
  controller: controllers.ControllerState
  metrics: metrics_lib.Accumulator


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
            qd0: Optional[jax.Array] = None) -> RolloutResult:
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

  def control_step(carry: _Carry, _):
    t = carry.step.astype(dtype) * dt
    desired = reference.at(t)
    out, controller_next = controllers.step(
        gains, carry.controller, model, carry.q, carry.qd, desired, dt,
        config.switching)
    tau_a = faults_lib.actuator_torque(fault, t, out.tau)
    q_next, qd_next = _plant_step(config, plant, carry.q, carry.qd, tau_a)
    ok = _in_bounds(config, q_next, qd_next, out.tau)
    diverged = carry.metrics.diverged | ~ok
    acc = metrics_lib.update(carry.metrics, t, out.error, out.tau, dt,
                             config.transient, carry.step == 0, ~ok)
    record = Series(t=t, q=carry.q, qd=carry.qd, q_desired=desired[0],
                    error=out.error, surface=out.surface, tau_c=out.tau,
                    tau_a=tau_a, psi_hat=carry.controller.psi_hat)
    carry = _Carry(
        step=carry.step + 1,
        q=jnp.where(diverged, carry.q, q_next),
        qd=jnp.where(diverged, carry.qd, qd_next),
        controller=jax.tree.map(lambda new, old: jnp.where(diverged, old, new),
                                controller_next, carry.controller),
        metrics=acc)
    return carry, record

  carry = _Carry(step=jnp.zeros((), jnp.int32), q=q0, qd=qd0,
                 controller=controllers.init(gains),
                 metrics=metrics_lib.init(n, dtype))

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


def _batch_size(trees) -> int:
  sizes = set()
  for name, tree, unbatched_ndim in trees:
    for leaf, base in zip(jax.tree.leaves(tree), unbatched_ndim):
      extra = jnp.ndim(leaf) - base
      if extra not in (0, 1):
        raise ValueError(
            f"{name}: a leaf of shape {jnp.shape(leaf)} has {extra} batch axes; "
            "allowed: none or one leading batch axis")
      if extra == 1:
        sizes.add(jnp.shape(leaf)[0])
  if len(sizes) > 1:
    raise ValueError(f"batch sizes disagree across arguments: {sorted(sizes)}")
  return sizes.pop() if sizes else 0


def _broadcast(tree, unbatched_ndim, batch: int, dtype):
  leaves, treedef = jax.tree.flatten(tree)
  out = []
  for leaf, base in zip(leaves, unbatched_ndim):
    leaf = jnp.asarray(leaf)
    if leaf.weak_type:
      # Python-scalar leaves (e.g. from smc_gains()) would compile a signature
      # of their own, apart from the same call with arrays; give them dtype.
      leaf = jnp.asarray(leaf, dtype)
    if leaf.ndim == base:
      leaf = jnp.broadcast_to(leaf, (batch,) + leaf.shape)
    out.append(leaf)
  return jax.tree.unflatten(treedef, out)


@functools.partial(jax.jit, static_argnames=("config",))
def _simulate_batch(plant, model, gains, fault, reference, config, q0, qd0):
  return jax.vmap(rollout, in_axes=(0, 0, 0, 0, 0, None, 0, 0))(
      plant, model, gains, fault, reference, config, q0, qd0)


ENGINES = ("xla", "fused", "auto")
AUTO_FUSED_MIN_BATCH = 1024


def choose_engine(engine: str, config: RolloutConfig, reference, batch: int) -> str:
  """``"xla"`` or ``"fused"`` for ``simulate(engine=...)``.

  ``"auto"`` takes the fused engine where it applies (pure-JAX plant, metrics
  only, a ``Sinusoid`` reference) and pays for its compile: on a GPU, for
  batches of at least ``AUTO_FUSED_MIN_BATCH`` (there it is 30x the XLA
  engine, after a compile of 100-175 s). On a CPU the XLA engine compiles in
  a third of the time and is as fast in float64, so ``"auto"`` keeps it.
  """
  validation.check_choice("engine", engine, ENGINES)
  applies = (config.plant == "jax" and config.record_every == 0
             and isinstance(reference, Sinusoid))
  if engine == "fused" and not applies:
    raise ValueError(
        f"engine='fused' needs plant='jax', record_every=0 and a Sinusoid reference; got "
        f"plant={config.plant!r}, record_every={config.record_every}, reference of type "
        f"{type(reference).__name__}")
  if engine == "auto":
    worth_it = jax.default_backend() == "gpu" and batch >= AUTO_FUSED_MIN_BATCH
    return "fused" if applies and worth_it else "xla"
  return engine


def simulate(plant: Robot, model: Robot, gains: controllers.Gains,
             fault: faults_lib.Fault, reference, config: RolloutConfig = RolloutConfig(),
             q0=None, qd0=None, engine: str = "xla",
             batch_bucket: Optional[int] = None) -> RolloutResult:
  """Validated, batched, jit-compiled rollouts on either engine; differentiable.

  Every argument may carry one leading batch axis on any of its leaves (e.g.
  a (B, 6) ``fault.phi`` and a (B,) ``plant.mass`` scaled per sample); the
  others are broadcast. Inputs are checked at this boundary (phi in [0, 1],
  positive gains, finite parameters, shapes) and a ``ValueError`` names the
  bad value. ``jax.grad`` of a function of the result works on both engines
  (the XLA engine by JAX's reverse mode through the scan, the fused engine by
  its discrete adjoint).

  Args:
    plant: plant parameters, a ``Robot`` (converted for ``config.plant``;
      for ``"mjx"`` an unbatched ``Robot`` only, or use ``rollout`` directly
      with a batched ``mjx.Model``).
    model: the controller's model.
    gains, fault, reference: as in ``rollout``.
    config: static options.
    q0, qd0: (n,) or (B, n) initial state; zero by default.
    engine: ``"xla"``: ``jit(vmap(rollout))``; ``"fused"``: ``asmc_jax.fused``
      (one GPU thread per rollout; metrics only, pure-JAX plant, ``Sinusoid``
      reference); ``"auto"``: see ``choose_engine``.
    batch_bucket: the fused engine's batch buckets (``fused.bucket_size``):
      None, its default; 0, none (inside a jit of your own, whose shapes are
      fixed anyway). The XLA engine compiles once per B.

  Returns:
    ``RolloutResult`` with a leading batch axis of size B (1 if nothing was
    batched).
  """
  validation.check_choice("engine", engine, ENGINES)
  n = model.num_joints
  dtype = model.mass.dtype
  q0 = jnp.zeros(n, dtype) if q0 is None else jnp.asarray(q0, dtype)
  qd0 = jnp.zeros(n, dtype) if qd0 is None else jnp.asarray(qd0, dtype)
  validation.check_rollout_inputs(plant, model, gains, fault, q0, qd0, reference)
  validation.check_float32_steps(config.num_steps, dtype,
                                 f"horizon={config.horizon} with dt={config.dt}")
  args = [("plant", plant, list(chain_lib.unbatched_ndim(plant))),
          ("model", model, list(chain_lib.unbatched_ndim(model))),
          ("gains", gains, [1] * len(jax.tree.leaves(gains))),
          ("fault", fault, list(faults_lib.UNBATCHED_NDIM)),
          ("reference", reference, [1] * len(jax.tree.leaves(reference))),
          ("q0", q0, [1]), ("qd0", qd0, [1])]
  batch = max(_batch_size(args), 1)
  plant, model, gains, fault, reference, q0, qd0 = (
      _broadcast(tree, ndims, batch, dtype) for _, tree, ndims in args)
  if choose_engine(engine, config, reference, batch) == "fused":
    from asmc_jax import fused  # pylint: disable=import-outside-toplevel (fused imports this module)
    return fused.simulate_fused(plant, model, gains, fault, reference, config, q0, qd0,
                                validate=False, batch_bucket=batch_bucket)
  if config.plant != "jax":
    from asmc_jax.plants import plant_params  # pylint: disable=import-outside-toplevel
    plant = jax.vmap(lambda r: plant_params(config.plant, r))(plant)
  return _simulate_batch(plant, model, gains, fault, reference, config, q0, qd0)

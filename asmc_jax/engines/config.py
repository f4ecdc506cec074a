"""The static options of a rollout and the shapes of its results (types only)."""

import dataclasses
from typing import NamedTuple, Optional

import jax

from asmc_jax import validation
from asmc_jax.control import controllers
from asmc_jax.control import metrics as metrics_lib
from asmc_jax.control.integrators import INTEGRATORS
from asmc_jax.plants import PLANTS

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
      plant sub-step), the fastest Triton adjoint, else ``"one_kernel"``. The XLA engine ignores it.
    fused_backend: the fused engine's code form (``fused.simulate_fused``'s
      ``backend``): ``"triton"`` (one GPU thread per rollout, forward and
      adjoint), ``"xla"`` (the same step as XLA vector code, both), or
      ``"interpret"``; ``"auto"`` (``fused.resolve_backends``): on a GPU the
      Triton forward for standard-DH arms of up to 6 joints (else XLA vector
      code) and the adjoint as XLA vector code, which compiles several times
      faster than the staged Triton adjoint that ``"triton"`` runs; off a GPU
      ``"xla"``.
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
    validation.check_choice("plant", self.plant, PLANTS)
    validation.check_int("plant_substeps", self.plant_substeps, minimum=1)
    validation.check_int("record_every", self.record_every, minimum=0)
    validation.check_finite_scalar("transient", self.transient)
    if self.transient < 0:
      raise ValueError(f"transient={self.transient} is not allowed; the metrics' window starts "
                       "at transient >= 0 s")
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

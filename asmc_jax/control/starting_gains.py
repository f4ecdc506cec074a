"""Starting gains for an arm the paper's gains were not made for (``--gains auto``).

The paper tunes one set (alpha = 15, a = 0.2, k = 30, delta = 300) for the IRB
120; on a lighter or faster arm the same numbers lose the band or diverge. This
rule sizes the gains of eqs. (6), (8), (11), (25) and (27) from the arm's own
dynamics along the reference, in the units the controllers use (the switching
term is an acceleration, multiplied by M_hat).

On the reference (q_d, q'_d, q''_d) the controller's feed-forward is the nominal
computed torque tau_ff = M_hat q''_d + C_hat q'_d + g_hat (eq. 1 on the model);
the plant, degraded to ``design_phi`` (eq. 2), answers with
q'' = fd_plant(q_d, q'_d, Phi tau_ff). The switching term must cancel

  U_i = max_t |q''_d - fd_plant(q_d, q'_d, Phi tau_ff)|_i        [rad/s^2]

through an effective gain kappa_i = min_t diag(M_plant^-1 Phi M_hat)_ii (about
phi / (1 + plant error)). The rule (all choices of this project, the paper is
silent; each is an argument):

* SMC switching gain k_i = ``margin`` U_i / kappa_i, and at least |s_i(0)| /
  ``reach_time``, so that the loop reaches the boundary layer from the study's
  start (q(0) = q_d(0), at rest: s(0) = q'_d(0)) within that time (a quarter of
  the paper's 1 s transient), and at least ``min_switching``.
* In the boundary layer the loop is s' = d - kappa (k / a) s: |s| <= a U /
  (kappa k), and e follows s through e' = -alpha e + s, so |e| <= U / (kappa
  lambda alpha) with lambda = k / a the layer's rate. The surface
  is kept slower than the layer (alpha <= lambda / 4), so meeting |e| <=
  e_target (``target_error``) asks lambda_i >= sqrt(4 U_i / (kappa_i e_target)).
  lambda_i is that, clipped to [``layer_rate``, ``max_layer_rate``] / dt:
  dt k / a = 0.15 is the paper's SMC (1 ms, k = 30, a = 0.2), 0.5 a quarter of
  the sampled layer's limit of 2.
* Boundary layer a_i = k_i / lambda_i; surface slope alpha_i = U_i / (kappa_i
  lambda_i e_target), within [15 (the paper's), lambda_i / 4].
* ASMC: psi_hat(0) = k_i (the adaptation starts where SMC is), delta_i =
  lambda_i / ``adaptation_time`` (the paper's 300 at lambda = 150 1/s and
  0.5 s), and psi_max_i = ``adaptive_rate`` a_i / dt (dt psi / a <= 1: half the
  sampled layer's limit), at least k_i.

``StartingGains.predicted_error`` is the rule's own bound U / (kappa lambda alpha)
(more than e_target where lambda or alpha is at its cap); it is a design
estimate of the continuous loop, not a guarantee of the sampled one.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax import dynamics
from asmc_jax.control.controllers import Gains
from asmc_jax.model import paper

DESIGN_PHI = 0.9  # the paper's case 1: the gains cover a 10 % loss on every joint
MARGIN = 1.5
LAYER_RATE = 0.15  # dt k / a of the paper's SMC gains (1 ms, k = 30, a = 0.2)
MAX_LAYER_RATE = 0.5
ADAPTIVE_RATE = 0.5  # dt psi_max / a: the discrete-time margin the tuner checks (limit 2)
TARGET_ERROR = 0.5 * paper.TRACKING_BAND  # 2.5 mrad
ADAPTATION_TIME = 0.5  # s: the paper's delta = 300 at lambda = 150 1/s
REACH_TIME = 0.25  # s: a quarter of the paper's transient (claims are judged after 1 s)
MIN_SWITCHING = 1.0  # rad/s^2
MIN_ALPHA = paper.ALPHA
NUM_SAMPLES = 400  # points of the reference the maxima are taken over


class StartingGains(NamedTuple):
  """What ``starting_gains`` chose and why; every array (n,).

  Attributes:
    smc: conventional SMC gains (eq. 25).
    asmc: adaptive SMC gains (eqs. 8, 11), with ``psi_max``.
    disturbance: U, the acceleration the switching term must cancel [rad/s^2].
    effective_gain: kappa, the share of the switching term the plant receives.
    predicted_error: U / (kappa lambda alpha), the rule's bound on |e| in the layer [rad].
    design_phi: the degradation the gains cover, eq. (2).
  """

  smc: Gains
  asmc: Gains
  disturbance: np.ndarray
  effective_gain: np.ndarray
  predicted_error: np.ndarray
  design_phi: np.ndarray


def _positive(name: str, value, top: float = np.inf) -> float:
  if (isinstance(value, bool) or not isinstance(value, (int, float, np.floating))
      or not np.isfinite(value) or not 0 < value <= top):
    upper = "" if top == np.inf else f", at most {top:g}"
    raise ValueError(f"{name}={value!r} is not allowed; it must be a finite number > 0{upper}")
  return float(value)


def reference_load(model, plant, reference, horizon: float, design_phi,
                   num_samples: int = NUM_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
  """U and kappa of the module docstring, as (n,) float arrays.

  Args:
    model: the controller's nominal model (``Robot`` or ``SerialChain``).
    plant: the plant's parameters (the same type).
    reference: any reference with ``at(t) -> (q_d, q'_d, q''_d)``.
    horizon: the span [0, horizon] the maxima are taken over [s].
    design_phi: () or (n,) the degradation the gains must cover, eq. (2).
    num_samples: points of [0, horizon] sampled.
  """
  dtype = jnp.asarray(model.mass).dtype
  times = jnp.linspace(0.0, horizon, num_samples, dtype=dtype)
  phi = jnp.broadcast_to(jnp.asarray(design_phi, dtype), (model.num_joints,))
  model_arm, plant_arm = dynamics.prepare(model), dynamics.prepare(plant)

  def at(t):
    q, qd, qdd = reference.at(t)
    feedforward = dynamics.inverse_dynamics(model_arm, q, qd, qdd)
    residual = qdd - dynamics.forward_dynamics(plant_arm, q, qd, phi * feedforward)
    gain = jnp.linalg.solve(dynamics.mass_matrix(plant_arm, q),
                            phi[:, None] * dynamics.mass_matrix(model_arm, q))
    return jnp.abs(residual), jnp.diagonal(gain)

  residual, gain = jax.jit(jax.vmap(at))(times)
  return np.asarray(residual.max(axis=0), float), np.asarray(gain.min(axis=0), float)


def starting_gains(model, plant, reference, dt: float = paper.DT,
                   horizon: float = paper.HORIZON, design_phi=DESIGN_PHI,
                   margin: float = MARGIN, layer_rate: float = LAYER_RATE,
                   target_error: float = TARGET_ERROR,
                   adaptation_time: float = ADAPTATION_TIME,
                   min_switching: float = MIN_SWITCHING,
                   max_layer_rate: float = MAX_LAYER_RATE,
                   adaptive_rate: float = ADAPTIVE_RATE,
                   reach_time: float = REACH_TIME, dtype=None) -> StartingGains:
  """Gains sized to an arm's dynamics along its reference (the module docstring's rule).

  Args:
    model: the controller's nominal model (``Robot`` or ``SerialChain``).
    plant: the plant the gains are designed against (e.g. the model with its
      inertial parameters x 1.1, as the case study's).
    reference: the reference the arm tracks (``at(t)``).
    dt: control step [s].
    horizon: the span of the reference the maxima are taken over [s].
    design_phi: degradation covered, in (0, 1], () or (n,).
    margin: switching gain over the disturbance, > 1.
    layer_rate: dt k / a, in (0, 1].
    target_error: |e| the surface slope is sized for [rad], > 0.
    adaptation_time: seconds for psi_hat to grow by k at |s| = a, > 0.
    min_switching: the smallest switching gain [rad/s^2], > 0.
    max_layer_rate: the largest dt k / a a joint is given, in (0, 1].
    adaptive_rate: dt psi_max / a, the bound of the adaptive gain, in (0, 1.5].
    reach_time: seconds to reach the layer from s(0) = q'_d(0) (the rollout starts at
      q_d(0), at rest), > 0.
    dtype: dtype of the gains; the model's if None.

  Raises:
    ValueError: a parameter outside its range (named with the value).
  """
  dt = _positive("dt", dt)
  horizon = _positive("horizon", horizon)
  margin = _positive("margin", margin)
  if margin <= 1:
    raise ValueError(f"margin={margin!r} is not allowed; it must be > 1 (the switching "
                     "gain must exceed the disturbance)")
  layer_rate = _positive("layer_rate", layer_rate, 1.0)
  target_error = _positive("target_error", target_error)
  adaptation_time = _positive("adaptation_time", adaptation_time)
  min_switching = _positive("min_switching", min_switching)
  max_layer_rate = _positive("max_layer_rate", max_layer_rate, 1.0)
  adaptive_rate = _positive("adaptive_rate", adaptive_rate, 1.5)
  reach_time = _positive("reach_time", reach_time)
  phi = np.asarray(design_phi, float)
  if phi.ndim > 1 or (phi.ndim == 1 and phi.shape != (model.num_joints,)) or not (
      np.all(np.isfinite(phi)) and np.all(phi > 0) and np.all(phi <= 1)):
    raise ValueError(f"design_phi={phi.tolist()} is not allowed; it must be one number or "
                     f"{model.num_joints} numbers in (0, 1]")
  disturbance, kappa = reference_load(model, plant, reference, horizon, phi)
  if not (np.all(np.isfinite(disturbance)) and np.all(kappa > 0)):
    raise ValueError(f"the plant does not follow the reference's torque (disturbance "
                     f"{disturbance.tolist()}, effective gain {kappa.tolist()}): no "
                     "starting gains; check the robot's inertias")
  needed = np.sqrt(4.0 * disturbance / (kappa * target_error))
  rate = np.clip(needed, layer_rate / dt, max(layer_rate, max_layer_rate) / dt)
  start_rate = np.abs(np.asarray(reference.at(jnp.zeros((), jnp.asarray(model.mass).dtype))[1],
                                 float))
  switching = np.maximum.reduce([margin * disturbance / kappa, start_rate / reach_time,
                                 np.full_like(disturbance, min_switching)])
  boundary = switching / rate
  layer_error = disturbance / (kappa * rate)  # |s| <= a U / (kappa k) in the layer
  alpha = np.clip(layer_error / target_error, MIN_ALPHA, np.maximum(MIN_ALPHA, rate / 4))
  dtype = dtype or jnp.asarray(model.mass).dtype
  as_leaf = lambda x: jnp.asarray(x, dtype)
  smc = Gains(alpha=as_leaf(alpha), boundary=as_leaf(boundary), psi0=as_leaf(switching),
              delta=as_leaf(np.zeros_like(alpha)))
  asmc = Gains(alpha=as_leaf(alpha), boundary=as_leaf(boundary), psi0=as_leaf(switching),
               delta=as_leaf(rate / adaptation_time),
               psi_max=as_leaf(np.maximum(adaptive_rate * boundary / dt, switching)))
  return StartingGains(smc=smc, asmc=asmc, disturbance=disturbance, effective_gain=kappa,
                       predicted_error=layer_error / alpha,
                       design_phi=np.broadcast_to(phi, alpha.shape))


def _numbers(values) -> str:
  return "[" + ", ".join(f"{float(v):.3g}" for v in np.asarray(values).reshape(-1)) + "]"


def describe(starting: StartingGains) -> str:
  """One line for a study's notes: the gains ``starting_gains`` chose, and from what."""
  smc, asmc = starting.smc, starting.asmc
  return (f"gains: auto (control.starting_gains): alpha {_numbers(smc.alpha)}, a "
          f"{_numbers(smc.boundary)}, SMC k {_numbers(smc.psi0)}; ASMC psi_hat(0) = k, "
          f"delta {_numbers(asmc.delta)}, psi_max {_numbers(asmc.psi_max)}; from the "
          f"disturbance U {_numbers(starting.disturbance)} rad/s^2 at phi = "
          f"{_numbers(starting.design_phi)} "
          f"(predicted |e| in the layer {_numbers(1e3 * starting.predicted_error)} mrad)")

"""The world a loop runs in: the drive's limits and the sensing, beyond the paper's ideal.

The paper's loop is ideal: the controller reads the exact q and q', the drive gives
any torque at once, and measurement and command are instantaneous. A ``World``
names what a real arm adds, each element off by default:

* **drive** (``control.actuation``): a torque limit per joint (saturation of the
  command: with the fault, tau_a = Phi sat(tau_c), eq. (2)), a rate limit, and a
  first-order lag of time constant ``drive_lag``;
* **sensing** (``control.sensing``): an encoder of ``encoder_counts`` counts per
  revolution (q read to its resolution), Gaussian noise of ``noise_std`` on the
  reading, and the controller's q' estimated from the readings (``velocity``:
  ``"exact"``, the paper's, ``"difference"``, the backward difference, or
  ``"filtered"``, the backward difference through a first-order low-pass of cutoff
  ``velocity_cutoff``), never the true q';
* **delay**: ``measurement_delay`` control periods between a reading and the
  controller, ``command_delay`` between the controller and the drive.

The control period is the rollout's ``dt`` (``RolloutConfig.dt``): the command is
held (zero-order hold) while the plant integrates in ``plant_substeps`` finer steps.

Numeric fields are leaves: per joint, (n,) (a scalar is every joint's), batched by
``vmap`` and varied by sweeps. ``velocity`` and the delays set the loop's structure
and are static (part of the tree's structure, as jit's static arguments are).

The noise is a counter-based draw keyed by (``seed``, ``rollout``, step): every
engine and every batch size sees the same noise bit for bit, and a reverse pass
regenerates it instead of storing it. ``rollout`` is the rollout's index (None:
its row in the batch, which ``simulate`` fills in).
"""

import dataclasses
import math
from typing import Optional

import jax
import jax.numpy as jnp

VELOCITY_ESTIMATES = ("exact", "difference", "filtered")
PER_JOINT = ("torque_limit", "rate_limit", "drive_lag", "encoder_counts", "noise_std",
             "velocity_cutoff")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class World:
  """Non-idealities of the loop (see the module docstring); the defaults are the ideal.

  Attributes:
    torque_limit: (n,) |tau| the drive delivers at most [N m]; inf: no limit.
    rate_limit: (n,) |d tau / dt| of the drive at most [N m/s]; inf: no limit.
    drive_lag: (n,) the drive's first-order time constant [s]; 0: none.
    encoder_counts: (n,) encoder counts per revolution; 0: exact angles.
    noise_std: (n,) standard deviation of the Gaussian noise on each reading [rad].
    velocity_cutoff: (n,) cutoff of the ``"filtered"`` differentiator [Hz].
    seed: () the noise's key.
    rollout: () the rollout's index in the noise's key; None: its row in the batch.
    velocity: ``"exact"``, ``"difference"`` or ``"filtered"`` (static).
    measurement_delay: control periods from a reading to the controller (static).
    command_delay: control periods from the controller to the drive (static).
  """

  torque_limit: jax.Array = math.inf
  rate_limit: jax.Array = math.inf
  drive_lag: jax.Array = 0.0
  encoder_counts: jax.Array = 0.0
  noise_std: jax.Array = 0.0
  velocity_cutoff: jax.Array = math.inf
  seed: jax.Array = 0
  rollout: Optional[jax.Array] = None
  velocity: str = dataclasses.field(default="exact", metadata=dict(static=True))
  measurement_delay: int = dataclasses.field(default=0, metadata=dict(static=True))
  command_delay: int = dataclasses.field(default=0, metadata=dict(static=True))

  def replace(self, **changes) -> "World":
    return dataclasses.replace(self, **changes)

  @property
  def senses_exactly(self) -> bool:
    """Whether the controller sees the true (q, q') at once (numeric fields aside)."""
    return self.velocity == "exact" and self.measurement_delay == 0


# Dimensions of each numeric field of one (unbatched) world; a batch adds a leading axis.
UNBATCHED_NDIM = dict(torque_limit=1, rate_limit=1, drive_lag=1, encoder_counts=1,
                      noise_std=1, velocity_cutoff=1, seed=0, rollout=0)


def ideal() -> World:
  """The paper's world: no limits, exact and instantaneous sensing and command."""
  return World()


def realistic(torque_limit=150.0, noise_std=1e-5, measurement_delay: int = 1,
              velocity: str = "difference", **fields) -> World:
  """A world an arm like the IRB 120 lives in (each value an assumption; see the docs'
  "Values chosen where the paper is silent"): a 150 N m drive limit on every joint,
  10 µrad of Gaussian noise on q, q' by backward difference at the control rate, one
  control period of measurement delay."""
  return World(torque_limit=torque_limit, noise_std=noise_std,
               measurement_delay=measurement_delay, velocity=velocity, **fields)


def as_arrays(world: World, num_joints: int, dtype) -> World:
  """``world`` with every per-joint field as a (..., n) array of ``dtype`` (a scalar
  becomes n copies), ``seed`` and ``rollout`` as uint32: the form the engines take."""
  changes = {}
  for name in PER_JOINT:
    value = jnp.asarray(getattr(world, name), dtype)
    if value.ndim == 0:
      value = jnp.full((num_joints,), value)
    changes[name] = value
  changes["seed"] = jnp.asarray(world.seed).astype(jnp.uint32)
  if world.rollout is not None:
    changes["rollout"] = jnp.asarray(world.rollout).astype(jnp.uint32)
  return world.replace(**changes)


def with_rollouts(world: Optional[World], num: int) -> Optional[World]:
  """``world`` for a batch of ``num`` rollouts, every leaf with a leading axis ``num``
  (so the batch can be split over devices as its other inputs are) and ``rollout`` =
  0, ..., num - 1; None stays None."""
  if world is None:
    return None
  shared = world.replace(rollout=None)
  batched = jax.tree.map(lambda x: jnp.broadcast_to(x, (num,) + jnp.shape(x)), shared)
  return batched.replace(rollout=jnp.arange(num, dtype=jnp.uint32))


def ndims(world: World) -> list[int]:
  """The unbatched ndim of each leaf of ``world``, in ``jax.tree.leaves`` order."""
  names = [f.name for f in dataclasses.fields(World)
           if f.name in UNBATCHED_NDIM and getattr(world, f.name) is not None]
  return [UNBATCHED_NDIM[name] for name in names]

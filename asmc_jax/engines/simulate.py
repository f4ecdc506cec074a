"""``simulate``: validated, broadcast, batched rollouts on the engine that fits."""

from typing import Optional

import jax
import jax.numpy as jnp

from asmc_jax import validation
from asmc_jax.control import controllers
from asmc_jax.engines import table, xla
from asmc_jax.engines.config import RolloutConfig, RolloutResult
from asmc_jax.engines.fused import engine as fused
from asmc_jax.model import faults as faults_lib
from asmc_jax.model.parameters import unbatched_ndim
from asmc_jax.model import world as world_lib
from asmc_jax.model.robot import Robot
from asmc_jax.model.world import World
from asmc_jax.plants import plant_params


def _batch_size(trees) -> int:
  sizes = set()
  for name, tree, ndims in trees:
    for leaf, base in zip(jax.tree.leaves(tree), ndims):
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


def _broadcast(tree, ndims, batch: int, dtype):
  leaves, treedef = jax.tree.flatten(tree)
  out = []
  for leaf, base in zip(leaves, ndims):
    leaf = jnp.asarray(leaf)
    if leaf.weak_type:
      # Python-scalar leaves (e.g. from smc_gains()) would compile a signature
      # of their own, apart from the same call with arrays; give them dtype.
      leaf = jnp.asarray(leaf, dtype)
    if leaf.ndim == base:
      leaf = jnp.broadcast_to(leaf, (batch,) + leaf.shape)
    out.append(leaf)
  return jax.tree.unflatten(treedef, out)


def simulate(plant: Robot, model: Robot, gains: controllers.Gains,
             fault: faults_lib.Fault, reference, config: RolloutConfig = RolloutConfig(),
             q0=None, qd0=None, engine: str = "xla",
             batch_bucket: Optional[int] = None,
             world: Optional[World] = None) -> RolloutResult:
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
    engine: ``"xla"``: ``jit(vmap(rollout))``; ``"fused"``: ``asmc_jax.engines.fused.engine``
      (one GPU thread per rollout; metrics only, pure-JAX plant, ``Sinusoid``
      reference); ``"auto"``: the fused engine where it runs on a GPU for at
      least ``table.AUTO_FUSED_MIN_BATCH`` rollouts, else XLA (``table.resolve``).
    batch_bucket: the fused engine's batch buckets (``fused.bucket_size``):
      None, its default; 0, none (inside a jit of your own, whose shapes are
      fixed anyway). The XLA engine compiles once per B.
    world: the loop's non-idealities (``asmc_jax.World``: torque limits, sensing,
      delay), its numeric fields scalars, (n,) or (B, n); None: the paper's ideal
      loop. The fused engine runs the ideal loop only (``engines.table``).

  Returns:
    ``RolloutResult`` with a leading batch axis of size B (1 if nothing was
    batched).
  """
  validation.check_choice("engine", engine, table.CHOICES)
  validation.check_robot("model", model)  # before its fields are read
  n = model.num_joints
  dtype = model.mass.dtype
  q0 = jnp.zeros(n, dtype) if q0 is None else jnp.asarray(q0, dtype)
  qd0 = jnp.zeros(n, dtype) if qd0 is None else jnp.asarray(qd0, dtype)
  validation.check_rollout_inputs(plant, model, gains, fault, q0, qd0, reference)
  if world is not None:
    if not isinstance(world, World):
      validation.check_world(world, n)  # names the wrong type
    world = world_lib.as_arrays(world, n, dtype)
    validation.check_world(world, n, config)
  validation.check_float32_steps(config.num_steps, dtype,
                                 f"horizon={config.horizon} with dt={config.dt}")
  args = [("plant", plant, list(unbatched_ndim(plant))),
          ("model", model, list(unbatched_ndim(model))),
          ("gains", gains, [1] * len(jax.tree.leaves(gains))),
          ("fault", fault, faults_lib.unbatched_ndim(fault)),
          ("reference", reference, [1] * len(jax.tree.leaves(reference))),
          ("q0", q0, [1]), ("qd0", qd0, [1]),
          ("world", world, [] if world is None else world_lib.ndims(world))]
  batch = max(_batch_size(args), 1)
  plant, model, gains, fault, reference, q0, qd0, world = (
      _broadcast(tree, ndims, batch, dtype) for _, tree, ndims in args)
  chosen = table.resolve(engine, plant=config.plant, record_every=config.record_every,
                         reference=reference, batch=batch, world=world, fault=fault)
  if chosen == "fused":
    return fused.simulate_fused(plant, model, gains, fault, reference, config, q0, qd0,
                                validate=False, batch_bucket=batch_bucket)
  if config.plant != "jax":
    plant = jax.vmap(lambda r: plant_params(config.plant, r))(plant)
  return xla.simulate_batch(plant, model, gains, fault, reference, config, q0, qd0, world)

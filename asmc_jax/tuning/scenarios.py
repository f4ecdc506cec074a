"""Batches of closed-loop scenarios: a PDT fault (eq. (2)) and a perturbed plant each, in
one world (the ideal loop, or a ``World`` whose noise is keyed by the scenario's index),
or in worlds drawn per scenario from ranges (domain randomisation)."""

from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp

from asmc_jax.model import paper
from asmc_jax.model.faults import Fault
from asmc_jax.model.parameters import random_parameter_errors, scale_parameters
from asmc_jax.model.world import World, with_rollouts
from asmc_jax.tuning.spec import ScenarioSpec


class Scenarios(NamedTuple):
  """A batch of B closed-loop scenarios.

  Attributes:
    plant: ``Robot`` or ``SerialChain`` with a leading axis B on every leaf.
    fault: ``Fault`` with phi (B, n) and onset (B,).
    world: a ``World`` with a leading axis B on every leaf, ``rollout`` the scenario's
      index (``world.with_rollouts``), or None: the ideal loop.
  """

  plant: Any
  fault: Fault
  world: Optional[World] = None


# Folded into a batch's key for the world's draws (the phi, onset and plant draws split
# the key itself, so they stay what they were without ranges).
WORLD_STREAM = 3


def randomized_worlds(key: jax.Array, worlds: World, ranges: dict) -> World:
  """``worlds`` (leaves (B, ...)) with each key of ``ranges`` drawn per scenario from
  U[low, high], one value for every joint."""
  if not ranges:
    return worlds
  changes = {}
  for i, (name, (low, high)) in enumerate(sorted(ranges.items())):
    leaf = getattr(worlds, name)
    u = jax.random.uniform(jax.random.fold_in(key, i), leaf.shape[:1], leaf.dtype)
    changes[name] = jnp.broadcast_to((low + (high - low) * u)[:, None], leaf.shape)
  return worlds.replace(**changes)


def sample_scenarios(key: jax.Array, nominal, spec: ScenarioSpec,
                     num: int, world: Optional[World] = None,
                     world_ranges: Optional[dict] = None) -> Scenarios:
  """``num`` scenarios drawn from ``spec``, in ``world`` (None: the ideal loop), its keys
  of ``world_ranges`` (name -> [low, high]) drawn per scenario; dtype that of
  ``nominal``."""
  dtype = nominal.mass.dtype
  n = nominal.num_joints
  key_phi, key_onset, key_plant = jax.random.split(key, 3)
  if spec.phi == "uniform":
    phi = jax.random.uniform(key_phi, (num, n), dtype, spec.phi_low, spec.phi_high)
  else:
    table = jnp.asarray(spec.phi_list, dtype)
    phi = table[jnp.arange(num) % table.shape[0]]
  onset = jax.random.uniform(key_onset, (num,), dtype, spec.onset_low, spec.onset_high)
  base = scale_parameters(nominal, spec.plant_scale, spec.fields)
  plant = random_parameter_errors(key_plant, base, spec.parameter_error, num, spec.fields)
  worlds = with_rollouts(world, num)
  if worlds is not None and world_ranges:
    worlds = randomized_worlds(jax.random.fold_in(key, WORLD_STREAM), worlds, world_ranges)
  return Scenarios(plant=plant, fault=Fault(phi, onset), world=worlds)


def paper_scenarios(nominal, world: Optional[World] = None) -> Scenarios:
  """The paper's cases (normal, case 1, case 2; Sec. 4) on its plant, nominal x 1.1, in
  ``world``; for an arm of n != 6 joints, the cases of ``paper.case_phi(case, n)``."""
  dtype = nominal.mass.dtype
  num = len(paper.CASES)
  plant = scale_parameters(nominal, paper.PLANT_SCALE)
  plant = jax.tree.map(lambda x: jnp.broadcast_to(x, (num,) + x.shape), plant)
  phi = jnp.asarray([paper.case_phi(c, nominal.num_joints) for c in paper.CASES], dtype)
  return Scenarios(plant=plant, fault=Fault(phi, jnp.zeros(num, dtype)),
                   world=with_rollouts(world, num))

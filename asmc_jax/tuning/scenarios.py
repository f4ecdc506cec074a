"""Batches of closed-loop scenarios: a PDT fault (eq. (2)) and a perturbed plant each, in
one world (the ideal loop, or a ``World`` whose noise is keyed by the scenario's index)."""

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


def sample_scenarios(key: jax.Array, nominal, spec: ScenarioSpec,
                     num: int, world: Optional[World] = None) -> Scenarios:
  """``num`` scenarios drawn from ``spec``, in ``world`` (None: the ideal loop); dtype that
  of ``nominal``."""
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
  return Scenarios(plant=plant, fault=Fault(phi, onset), world=with_rollouts(world, num))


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

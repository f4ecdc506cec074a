"""Operations on either parameter type (``Robot`` or ``SerialChain``): batch
dimensions, the fields a parameter error may scale, uniform and random errors.

The paper's plant has "an error of 10% in all parameters" (Sec. 4);
``scale_parameters(robot, 1.1)`` is that plant.
"""

from typing import Sequence

import jax
import jax.numpy as jnp

from asmc_jax.model import chain as chain_lib
from asmc_jax.model import robot as robot_lib


def unbatched_ndim(robot):
  """The ``UNBATCHED_NDIM`` pytree of ``robot``'s type (a ``Robot`` or a ``SerialChain``)."""
  if isinstance(robot, chain_lib.SerialChain):
    return chain_lib.UNBATCHED_NDIM
  return robot_lib.UNBATCHED_NDIM


def perturbable_fields(robot) -> tuple[str, ...]:
  """The fields a parameter error may scale: those of a ``Robot`` or a ``SerialChain``."""
  if isinstance(robot, chain_lib.SerialChain):
    return chain_lib.PERTURBABLE_FIELDS
  return robot_lib.PERTURBABLE_FIELDS


def _check_fields(robot, fields: Sequence[str]) -> tuple[str, ...]:
  fields = tuple(fields)
  allowed = perturbable_fields(robot)
  unknown = [f for f in fields if f not in allowed]
  if unknown:
    raise ValueError(
        f"cannot perturb field(s) {unknown} of a {type(robot).__name__}; allowed: {allowed}")
  return fields


def _scaled(robot, name: str, factor):
  """Field ``name`` of ``robot`` times ``factor``; a chain's centroids about their distal frames.

  A centroid error is relative to the frame the centroid is given in. A DH
  ``Robot`` gives it in DH link frame i, whose origin is joint i+1's (or, for
  the last link, the flange). A ``SerialChain`` stores it in the proximal
  joint frame J_i, so it is scaled about that same point, the origin of
  J_{i+1} (or of the tool frame): the chain of a DH robot (``dynamics.dh.from_dh``,
  or a file written by ``mjcf.to_mjcf``) then gets the DH robot's plant.
  """
  value = getattr(robot, name)
  if name != "com" or not isinstance(robot, chain_lib.SerialChain):
    return value * factor
  distal = jnp.concatenate([robot.translation[..., 1:, :], robot.tool_translation[..., None, :]],
                           axis=-2)
  return distal + (value - distal) * factor


def scale_parameters(robot, factor, fields=robot_lib.INERTIAL_FIELDS):
  """A copy of ``robot`` with the named fields multiplied by ``factor``.

  The paper's plant has "an error of 10% in all parameters": with the default
  fields (masses, centroids, inertia tensors) ``factor=1.1`` gives the plant of
  the case study. Lengths (DH d and a, or a chain's translations) stay nominal
  unless ``fields`` names them. A chain's centroids scale about each link's
  distal frame (``_scaled``), as a DH robot's do.

  Args:
    robot: the parameters to scale (a ``Robot`` or a ``SerialChain``).
    factor: scalar relative factor (1 + error), may be traced.
    fields: names of the fields to scale, from ``perturbable_fields(robot)``
      (``robot.PERTURBABLE_FIELDS`` for a ``Robot``, ``chain.PERTURBABLE_FIELDS``).

  Returns:
    the scaled robot (same type).
  """
  fields = _check_fields(robot, fields)
  return robot._replace(**{f: _scaled(robot, f, factor) for f in fields})


def random_parameter_error(key: jax.Array, robot, scale, fields=robot_lib.INERTIAL_FIELDS):
  """``robot`` with independent uniform relative errors in U[-scale, scale].

  Each scalar parameter gets its own error, except the inertia tensor of a link,
  which is scaled by one factor per link so that it stays a physical (positive
  definite, triangle-inequality) tensor. A chain's centroid coordinates are
  perturbed about the link's distal frame in J_i axes (``_scaled``); for the
  chain of a DH robot those axes differ from the DH link axes, so the random
  plants differ from the DH robot's (the uniform ``scale_parameters`` agree).

  Args:
    key: PRNG key; ``vmap`` over keys for a batch.
    robot: nominal parameters (a ``Robot`` or a ``SerialChain``).
    scale: () maximum relative error, e.g. 0.1 for +-10%.
    fields: names of the fields to perturb, from ``perturbable_fields(robot)``.

  Returns:
    the perturbed robot (same type).
  """
  fields = _check_fields(robot, fields)
  allowed = perturbable_fields(robot)
  keys = jax.random.split(key, len(allowed))
  updates = {}
  for name, field_key in zip(allowed, keys):
    if name not in fields:
      continue
    value = getattr(robot, name)
    shape = value.shape[:-2] if name == "inertia" else value.shape
    u = jax.random.uniform(field_key, shape, value.dtype, -1.0, 1.0)
    factor = 1.0 + scale * u
    if name == "inertia":
      factor = factor[..., None, None]
    updates[name] = _scaled(robot, name, factor)
  return robot._replace(**updates)


def random_parameter_errors(key: jax.Array, robot, scale, num: int, fields=robot_lib.INERTIAL_FIELDS):
  """A batch of ``num`` perturbed robots, leading axis ``num`` on every leaf."""
  keys = jax.random.split(key, num)
  return jax.vmap(lambda k: random_parameter_error(k, robot, scale, fields))(keys)

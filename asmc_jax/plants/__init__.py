"""Plant backends: what integrates the "virtual robot" inside the rollout.

A backend is a forward-dynamics function ``(params, q, qd, tau_a) -> qdd`` and
a way to build its ``params`` pytree from a ``Robot``:

* ``"jax"``: the recursive algorithms of ``asmc_jax.dynamics``; params is a
  ``Robot``.
* ``"mjx"``: MuJoCo MJX (``asmc_jax.plants.mjx``); params is an ``mjx.Model``.

Backends are looked up by name, so every feature built on the rollout works
with either.
"""

from typing import Callable

from asmc_jax import dynamics
from asmc_jax.model.robot import Robot

PLANTS = ("jax", "mjx")


def _check(name: str) -> None:
  if name not in PLANTS:
    raise ValueError(f"plant={name!r} is not allowed; allowed: {PLANTS}")


def _mjx_plant():
  try:
    from asmc_jax.plants import mjx as mjx_plant  # pylint: disable=import-outside-toplevel
  except ImportError as err:
    raise ValueError(f"plant='mjx' needs MuJoCo and MJX ({err}); install them with "
                     "pip install 'asmc-jax[mujoco]'") from None
  return mjx_plant


def plant_dynamics(name: str) -> Callable:
  """The forward-dynamics function of backend ``name``."""
  _check(name)
  if name == "mjx":
    return _mjx_plant().forward_dynamics
  return dynamics.forward_dynamics


def plant_params(name: str, robot: Robot):
  """The params pytree of backend ``name`` for the (unbatched) ``robot``."""
  _check(name)
  if name == "mjx":
    return _mjx_plant().put_robot(robot)
  return robot

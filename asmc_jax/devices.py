"""The devices a batch of rollouts is split over: one 1-D mesh, axis ``"batch"``.

Sweeps (``asmc_jax.sweep_run``) and tuning (``asmc_jax.tuning``) place their
batch rows along this axis; on a CPU, ``asmc sweep`` and ``asmc tune`` first
split the processor into one JAX device per core (``cli.main.set_cpu_devices``).
"""

import jax
import numpy as np
from jax.sharding import Mesh

BATCH_AXIS = "batch"


def local_mesh() -> Mesh:
  """A 1-D mesh over this process's devices, axis ``BATCH_AXIS``."""
  return Mesh(np.array(jax.local_devices()), (BATCH_AXIS,))

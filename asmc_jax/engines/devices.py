"""The devices a batch of rollouts is split over: one 1-D mesh, axis ``"batch"``.

Sweeps (``asmc_jax.sweep.run``) and tuning (``asmc_jax.tuning``) place their
batch rows along this axis. On a CPU, JAX has one device unless the processor
is split first: ``asmc sweep`` and ``asmc tune`` do it, and a script or a
notebook calls ``asmc_jax.configure(cpu_devices="auto")`` (one device per core,
``asmc_jax.runtime``) before anything else.
"""

import jax
import numpy as np
from jax.sharding import Mesh

BATCH_AXIS = "batch"


def local_mesh() -> Mesh:
  """A 1-D mesh over this process's devices, axis ``BATCH_AXIS``."""
  return Mesh(np.array(jax.local_devices()), (BATCH_AXIS,))

"""The size of a sweep, estimated from its normalised spec before anything is allocated.

A spec beyond these limits is refused unless ``run.allow_large = true``
(``asmc sweep --allow-large``): more than ``MAX_ROLLOUTS`` rollouts, more than
``MAX_CHUNKS`` chunks, or input tables plus one chunk's results (plus the whole
result when it is kept in memory) above ``memory_limit()``, half the host's
physical memory. A sweep into a store is also refused when the results still
to write (uncompressed, an upper bound) do not fit the free space of its disk
(``check_disk``). ``asmc sweep --dry-run`` prints the estimate.
"""

import math
import os
import shutil

from asmc_jax.control.metrics import Metrics
from asmc_jax.model.paper import NUM_JOINTS
from asmc_jax.validation import check_arm_size, memory_limit

MAX_ROLLOUTS = 10**9
MAX_CHUNKS = 10**6


def plant_values(num_joints: int, chain: bool) -> int:
  """Values per plant of the table's perturbable fields: a DH robot's mass n, com 3n,
  inertia 9n, dh_d n, dh_a n; a chain's mass n, com 3n, inertia 9n, translation 3n,
  tool_translation 3."""
  return 16 * num_joints + 3 if chain else 15 * num_joints


SCALAR_METRICS = ("diverged", "divergence_time")


def metric_values(num_joints: int) -> int:
  """Values per rollout of the metrics: every field of ``Metrics`` per joint but the
  ``SCALAR_METRICS``."""
  per_joint = len(Metrics._fields) - len(SCALAR_METRICS)
  return per_joint * num_joints + len(SCALAR_METRICS)


def series_values(num_joints: int) -> int:
  """Values per stored sample of the time series: 8 fields per joint."""
  return 8 * num_joints


# The irb120's (6 joints, DH).
PLANT_VALUES = plant_values(NUM_JOINTS, chain=False)
METRIC_VALUES = metric_values(NUM_JOINTS)
SERIES_VALUES = series_values(NUM_JOINTS)


def _phi_count(phi: dict) -> int:
  """Points of the phi dims of ``phi.mode``."""
  mode = phi["mode"]
  if mode == "random":
    return phi["samples"]
  if mode == "pairs":
    return math.comb(len(phi["joints"]), 2) * len(phi["levels"]) ** 2
  if mode == "uniform":
    return len(phi["levels"])
  if mode == "grid":
    return math.prod(len(v) for v in phi["values"])
  return len(phi["labels"])


def estimate(spec: dict) -> dict:
  """Sizes of a normalised spec's sweep, from the spec alone (nothing allocated), for
  its robot's n joints and plant fields (a spec without ``robot``: the irb120).

  Returns:
    ``rollouts``, ``chunks``, ``steps`` (rollouts x samples), ``input_bytes``
    (the phi and plant tables), ``chunk_bytes`` (one chunk's results),
    ``result_bytes`` (the whole result, uncompressed).
  """
  itemsize = 4 if spec["simulation"]["dtype"] == "float32" else 8
  n = spec.get("robot", {}).get("num_joints", NUM_JOINTS)
  per_plant = plant_values(n, chain="robot" in spec)
  phi = _phi_count(spec["phi"])
  error = spec["parameter_error"]
  plants = 1
  if error["mode"] != "none":
    plants = len(error["levels"])
    if error["mode"] == "random":
      plants *= phi if error["draws"] == "sample" else error["draws"]
  draws = error["draws"] if error["mode"] == "random" and error["draws"] != "sample" else 1
  levels = len(error["levels"]) if error["mode"] != "none" else 1
  world_points = math.prod(len(v) for v in spec.get("world", {}).get("axes", {}).values())
  fault_types = len(spec.get("fault", {}).get("types", [None]))
  rollouts = (len(spec["controllers"]["names"]) * world_points * fault_types
              * len(spec["onset"]["values"]) * levels * draws * phi)
  sim = spec["simulation"]
  num_steps = int(round(sim["horizon"] / sim["dt"]))
  per_rollout = metric_values(n)
  if spec["output"]["series"]:
    per_rollout += series_values(n) * (num_steps // spec["output"]["series_every"])
  batch = min(spec["run"]["batch_size"], rollouts)
  return {"rollouts": rollouts,
          "chunks": -(-rollouts // spec["run"]["batch_size"]),
          "steps": rollouts * num_steps,
          "input_bytes": (phi * n + plants * per_plant) * itemsize,
          "chunk_bytes": batch * per_rollout * itemsize,
          "result_bytes": rollouts * per_rollout * itemsize}


def _gib(num_bytes: int) -> str:
  return f"{num_bytes / 2**30:.3g} GiB"


def check_size(spec: dict, in_memory: bool = False) -> dict:
  """``estimate(spec)``, refusing a sweep beyond the limits unless ``run.allow_large``.

  Args:
    spec: a normalised spec.
    in_memory: the results are kept in memory (``run_sweep(out=None)``).

  Raises:
    ValueError: naming the size, the limit and the override.
  """
  sizes = estimate(spec)
  if spec["run"]["allow_large"]:
    return sizes
  override = "set run.allow_large = true (asmc sweep --allow-large) to run it anyway"
  if sizes["rollouts"] > MAX_ROLLOUTS:
    raise ValueError(f"the sweep has {sizes['rollouts']:.3g} rollouts; at most "
                     f"{MAX_ROLLOUTS:.0e} are allowed; shrink phi, onset, parameter_error "
                     f"or controllers, or {override}")
  if sizes["chunks"] > MAX_CHUNKS:
    raise ValueError(f"run.batch_size={spec['run']['batch_size']} gives {sizes['chunks']} "
                     f"chunks; at most {MAX_CHUNKS} are allowed; raise run.batch_size, or "
                     f"{override}")
  n = spec.get("robot", {}).get("num_joints", NUM_JOINTS)
  check_arm_size(n, f"robot {spec.get('robot', {}).get('name', 'irb120')!r}")
  memory = sizes["input_bytes"] + sizes["chunk_bytes"]
  if in_memory:
    memory += sizes["result_bytes"]
  if memory > memory_limit():
    raise ValueError(f"the sweep needs about {_gib(memory)} of host memory (inputs "
                     f"{_gib(sizes['input_bytes'])}, one chunk {_gib(sizes['chunk_bytes'])}"
                     f"{', results ' + _gib(sizes['result_bytes']) if in_memory else ''}); "
                     f"the limit is {_gib(memory_limit())} (half this host's memory); "
                     f"shrink the sweep or run.batch_size, or {override}")
  return sizes


def _existing_ancestor(path: str) -> str:
  path = os.path.abspath(os.fspath(path))
  while not os.path.exists(path):
    path = os.path.dirname(path)
  return path


def check_disk(spec: dict, out, remaining: float = 1.0, *, new_store: bool = True) -> int:
  """Refuses a sweep whose results do not fit the free space at ``out``.

  Args:
    spec: a normalised spec.
    out: the store's path (it may not exist yet).
    remaining: the share of the sweep's rollouts still to run, in [0, 1].
    new_store: the store is created (its coordinate tables count too).

  Returns:
    the bytes the estimate needs: the results still to write, uncompressed (an
    upper bound; zarr compresses them), and the input tables of a new store.

  Raises:
    ValueError: naming the estimate, the free space and the override, unless
      ``run.allow_large``.
  """
  sizes = estimate(spec)
  need = int(math.ceil(sizes["result_bytes"] * remaining))
  if new_store:
    need += sizes["input_bytes"]
  free = shutil.disk_usage(_existing_ancestor(out)).free
  if need > free and not spec["run"]["allow_large"]:
    raise ValueError(
        f"the sweep's store at {out} needs up to {_gib(need)} more (results still to write, "
        f"uncompressed{', and the input tables' if new_store else ''}) and its disk has "
        f"{_gib(free)} free; free space or choose another --out, or set run.allow_large = "
        "true (asmc sweep --allow-large) to start anyway (zarr compresses, so it may fit; "
        "a full disk stops the sweep with its finished chunks kept)")
  return need

"""A sweep expanded: its axes, coordinates and the inputs of every rollout.

The rollouts of a sweep are the points of an N-D grid whose dims are, in this
order (a dim of one point is left out, its value kept as a scalar coordinate):

  controller, the world dims (``world_<key>``, one per key of ``[world.axes]``, those
  that set the loop's structure first), fault_type, onset, param_error, draw, then the
  phi dims of ``phi.mode``
  (sample | pair, phi_i, phi_j | phi_level | phi_1 ... phi_n | case).

n is the robot's number of joints (``spec.robot``; the irb120's 6 by default),
the length of the ``joint`` dim.

Rollout ``r`` is grid point ``np.unravel_index(r, shape)`` (C order). Each
input (gains, onset, phi, plant, fault type, world) is a table indexed by the few
dims it depends on, built once from the spec; ``Plan.inputs(r)`` and
``Plan.world_rows(r)`` gather rows of those tables, so any chunk of rollouts gets
exactly the inputs it would get in one batch.

A fault type other than the paper's PDT acts on the joints the phi dims degrade
(phi_i < 1; ``sweep.spec``'s ``[fault]``); a sweep of PDT alone gives the paper's
``Fault(phi, onset)``, one that mixes types gives every rollout every field,
neutral (``faults.NEUTRAL``) where its type does not use it.
"""

import dataclasses
import functools
import itertools
import math
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.spec import robot as spec_robot
from asmc_jax.spec import world as spec_world
from asmc_jax import validation
from asmc_jax.control.controllers import Gains
from asmc_jax.model import faults as faults_lib
from asmc_jax.model.faults import Fault
from asmc_jax.model.world import World
from asmc_jax.model.parameters import random_parameter_error, scale_parameters
from asmc_jax.plants import plant_params
from asmc_jax.engines.config import RolloutConfig, RolloutResult
from asmc_jax.engines.xla import rollout
from asmc_jax.sweep.spec import PHI_STREAM, PLANT_STREAM, STATIC_WORLD_AXES, SweepSpec
from asmc_jax.sweep.store import ChunkGrid

# Trailing dims of the plant parameters stored as coordinates (a DH Robot's and a
# SerialChain's perturbable fields).
_FIELD_DIMS = {"mass": ("joint",), "com": ("joint", "xyz"),
               "inertia": ("joint", "row", "col"), "dh_d": ("joint",),
               "dh_a": ("joint",), "translation": ("joint", "xyz"),
               "tool_translation": ("xyz",)}


class Table(NamedTuple):
  """Rows of one rollout input.

  Attributes:
    dims: the sweep dims the rows are indexed by (C order), () for one row.
    values: a pytree whose leaves have a leading axis of prod(dim sizes).
  """

  dims: tuple[str, ...]
  values: Any


@dataclasses.dataclass(frozen=True)
class Plan:
  """A sweep ready to run.

  Attributes:
    spec: the sweep.
    dims, shape: the sweep's grid, one rollout per point.
    coords: name -> (dims, numpy values), the coordinates of the result.
    config: the static options of every rollout.
    model: the controller's (nominal) model, a ``Robot`` or a ``SerialChain``.
    reference: desired trajectory (eq. (24) for the irb120).
    gains, onset, phi, plant: input tables (``Gains``, (k,) onsets,
      (k, n) phi, the model's type).
    q0: (n,) initial angles q_d(0), or None for the rollout's zero start (the
      paper's reference starts at 0).
    world: the ``[world]`` table as a ``World`` ((n,) leaves, no ``rollout``: each
      rollout's noise is keyed by its flat index in the sweep), or None: the ideal loop.
    world_axes: the world dims and the world of each of their points (``WorldAxes``),
      or None: the ideal loop.
    fault_type: (k,) index in ``faults.TYPES`` of each point of the fault_type dim.
    fault: the ``[fault]`` table (None: the paper's PDT alone).
  """

  spec: SweepSpec
  dims: tuple[str, ...]
  shape: tuple[int, ...]
  coords: dict
  config: RolloutConfig
  model: Any
  reference: Any
  gains: Table
  onset: Table
  phi: Table
  plant: Table
  q0: Any = None
  world: Any = None
  world_axes: Optional["WorldAxes"] = None
  fault_type: Optional[Table] = None
  fault: Optional[dict] = None

  @property
  def num_joints(self) -> int:
    return self.model.num_joints

  @property
  def num_rollouts(self) -> int:
    return int(np.prod(self.shape, dtype=np.int64))

  @property
  def num_steps(self) -> int:
    return self.config.num_steps

  @property
  def dtype(self):
    return self.model.mass.dtype

  @functools.cached_property
  def result_shapes(self) -> RolloutResult:
    """Shapes and dtypes of one rollout's result (``jax.ShapeDtypeStruct`` leaves)."""
    plant, gains, fault = jax.tree.map(lambda x: x[0], self.inputs(np.zeros(1, np.int64)))

    def one(robot, gains, fault):
      return rollout(plant_params(self.config.plant, robot), self.model, gains, fault,
                     self.reference, self.config, q0=self.q0)

    return jax.eval_shape(one, plant, gains, fault)

  def _row_index(self, table: Table, rollouts: np.ndarray) -> np.ndarray:
    """(B,) the row of ``table`` of each flat rollout index."""
    if not table.dims:
      return np.zeros(len(rollouts), np.int64)
    index = dict(zip(self.dims, np.unravel_index(np.asarray(rollouts), self.shape)))
    size = dict(zip(self.dims, self.shape))
    return np.ravel_multi_index([index[d] for d in table.dims], [size[d] for d in table.dims])

  def inputs(self, rollouts: np.ndarray) -> tuple[Any, Gains, Fault]:
    """(plant, gains, fault) of the given flat rollout indices, each leaf (B, ...)."""

    def rows(table: Table):
      i = self._row_index(table, rollouts)
      return jax.tree.map(lambda x: x[i], table.values)

    fault = Fault(rows(self.phi), rows(self.onset))
    if self.fault is not None and self.fault["types"] != ["pdt"]:
      fault = typed_faults(rows(self.fault_type), fault, self.fault)
    return rows(self.plant), rows(self.gains), fault

  @property
  def example_fault(self) -> Fault:
    """The first rollout's fault: the structure every rollout's fault has."""
    return jax.tree.map(lambda x: x[0], self.inputs(np.zeros(1, np.int64))[2])

  def grid(self, batch_size: int):
    """The chunks of the sweep (``store.ChunkGrid``): a chunk holds one point of the
    dims up to the last one that sets the loop's structure (``WorldAxes.static_dims``),
    so that one compiled program runs it."""
    static = () if self.world_axes is None else self.world_axes.static_dims
    leading = max((self.dims.index(d) + 1 for d in static), default=0)
    return ChunkGrid.of(self.shape, batch_size, leading)

  def world_rows(self, rollouts: np.ndarray) -> Optional[World]:
    """The ``World`` of the given flat rollout indices (leaves (B, ...), no ``rollout``);
    None for the ideal loop.

    Raises:
      ValueError: the rollouts span points of a dim that sets the loop's structure
        (a chunk of ``grid`` never does).
    """
    if self.world_axes is None:
      return None
    axes = self.world_axes
    i = self._row_index(axes.worlds, rollouts)
    world = jax.tree.map(lambda x: x[i], axes.worlds.values)
    structures = np.unique(axes.structures.values[self._row_index(axes.structures, rollouts)])
    if len(structures) > 1:
      raise ValueError(f"rollouts of {len(structures)} loop structures "
                       f"({', '.join(axes.static_dims)}) cannot run as one batch")
    return world.replace(**axes.structure_list[int(structures[0])])


def typed_faults(types: np.ndarray, fault: Fault, table: dict) -> Fault:
  """The faults of ``types`` ((B,) indices in ``faults.TYPES``) on the joints ``fault.phi``
  degrades (phi_i < 1), with the parameters of the ``[fault]`` table (``sweep.spec``);
  every field given, neutral where a rollout's type does not use it."""
  phi = np.asarray(fault.phi)
  onset = np.asarray(fault.onset)
  dtype = phi.dtype
  kind = lambda name: (types == faults_lib.TYPES.index(name))
  degraded = phi < 1
  joint = lambda name: kind(name)[:, None]
  neutral = faults_lib.NEUTRAL
  new_phi = np.where(joint("loss") & degraded, 0.0, phi)
  new_phi = np.where(joint("lock") | joint("bias"), 1.0, new_phi)
  return Fault(
      phi=new_phi.astype(dtype), onset=onset,
      ramp=np.where(kind("ramp"), table["ramp"], neutral["ramp"]).astype(dtype),
      period=np.where(kind("intermittent"), table["period"], neutral["period"]).astype(dtype),
      duty=np.where(kind("intermittent"), table["duty"], neutral["duty"]).astype(dtype),
      lock=(joint("lock") & degraded).astype(dtype),
      bias=np.where(joint("bias"), np.asarray(table["bias"]) * (1.0 - phi), 0.0).astype(dtype))


def _config(spec: dict) -> RolloutConfig:
  sim = spec["simulation"]
  output = spec["output"]
  return RolloutConfig(
      dt=sim["dt"], horizon=sim["horizon"], integrator=sim["integrator"],
      plant_substeps=sim["plant_substeps"], switching=sim["switching"],
      plant=sim["plant"], transient=sim["transient"],
      record_every=output["series_every"] if output["series"] else 0,
      position_limit=sim["position_limit"], velocity_limit=sim["velocity_limit"])


def _keys(seed: int, stream: int, num: int) -> jax.Array:
  """Key of each index 0..num-1: depends on (seed, stream, index) only."""
  base = jax.random.fold_in(jax.random.key(seed), stream)
  return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(num))


def _phi(phi: dict, n: int, dtype) -> tuple[tuple[str, ...], tuple[int, ...], np.ndarray,
                                          dict]:
  """(dims, shape, table (k, n), coords) of the phi axes of an n-joint robot."""
  mode = phi["mode"]
  if mode == "random":
    keys = _keys(phi["seed"], PHI_STREAM, phi["samples"])
    table = np.asarray(jax.vmap(lambda k: jax.random.uniform(
        k, (n,), dtype, phi["low"], phi["high"]))(keys))
    dims = ("sample",)
    coords = {"sample": (dims, np.arange(phi["samples"]))}
  elif mode == "pairs":
    levels = np.asarray(phi["levels"], dtype)
    pairs = list(itertools.combinations(phi["joints"], 2))
    table = np.ones((len(pairs), len(levels), len(levels), n), dtype)
    for p, (i, j) in enumerate(pairs):
      table[p, :, :, i - 1] = levels[:, None]
      table[p, :, :, j - 1] = levels[None, :]
    dims = ("pair", "phi_i", "phi_j")
    coords = {"pair": (("pair",), np.array([f"{i}-{j}" for i, j in pairs])),
              "joint_i": (("pair",), np.array([i for i, _ in pairs])),
              "joint_j": (("pair",), np.array([j for _, j in pairs])),
              "phi_i": (("phi_i",), levels), "phi_j": (("phi_j",), levels)}
    table = table.reshape(-1, n)
  elif mode == "uniform":
    levels = np.asarray(phi["levels"], dtype)
    table = np.repeat(levels[:, None], n, axis=1)
    dims = ("phi_level",)
    coords = {"phi_level": (dims, levels)}
  elif mode == "grid":
    axes = [np.asarray(v, dtype) for v in phi["values"]]
    dims = tuple(f"phi_{j + 1}" for j in range(n))
    table = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
    coords = {d: ((d,), a) for d, a in zip(dims, axes)}
  else:
    table = np.asarray(phi["values"], dtype)
    dims = ("case",)
    coords = {"case": (dims, np.array(phi["labels"]))}
  shape = tuple(len(coords[d][1]) for d in dims)
  coords["phi"] = (dims + ("joint",), table.reshape(shape + (n,)))
  return dims, shape, table, coords


def _stack_robots(robots: list):
  return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *robots)


def _plant(error: dict, nominal, sample_dims: tuple, num_samples: int):
  """(dims, sizes, table, coords) of the plant axes (param_error, draw); ``nominal`` a
  ``Robot`` or a ``SerialChain``."""
  mode = error["mode"]
  if mode == "none":
    table = jax.tree.map(lambda x: np.asarray(x)[None], nominal)
    return (), {}, table, {"param_error": ((), np.asarray(0.0))}
  levels = np.asarray(error["levels"])
  level_dims = ("param_error",) if len(levels) > 1 else ()
  fields = tuple(error["fields"])
  if mode == "scale":
    table = _stack_robots([scale_parameters(nominal, 1.0 + float(l), fields) for l in levels])
    draw_dims, num_draws = (), 1
  else:
    draws = error["draws"]
    num_draws = num_samples if draws == "sample" else draws
    draw_dims = sample_dims if draws == "sample" else (("draw",) if draws > 1 else ())
    keys = _keys(error["seed"], PLANT_STREAM, num_draws)
    # The same draws at every level: the levels scale one set of errors.
    per_level = [jax.vmap(lambda k, l=float(l): random_parameter_error(k, nominal, l, fields))(keys)
                 for l in levels]
    table = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]).reshape(
        (-1,) + xs[0].shape[1:]), *per_level)
  _check_plants(table, levels, num_draws)
  dims = level_dims + draw_dims
  sizes = {"param_error": len(levels), "draw": num_draws}
  coords = {"param_error": (level_dims, levels if level_dims else levels[0])}
  if draw_dims == ("draw",):
    coords["draw"] = (("draw",), np.arange(num_draws))
  shape = tuple(len(levels) if d == "param_error" else num_draws for d in dims)
  for field in fields:
    value = getattr(table, field)
    coords[f"plant_{field}"] = (dims + _FIELD_DIMS[field], value.reshape(shape + value.shape[1:]))
  return dims, sizes, table, coords


def _check_plants(table, levels: np.ndarray, num_draws: int) -> None:
  """Every plant of the table is physical in the sweep's dtype (finite, positive masses,
  valid inertia tensors): a huge level can overflow float32."""
  for i, level in enumerate(levels):
    rows = slice(i * num_draws, (i + 1) * num_draws)
    try:
      validation.check_robot("plant", jax.tree.map(lambda x, r=rows: x[r], table))
    except ValueError as err:
      raise ValueError(f"parameter_error.levels[{i}]={float(level)!r} gives an invalid "
                       f"plant in {np.asarray(table.mass).dtype}: {err}") from None


def _gains(controllers: dict, dtype) -> tuple[Table, dict]:
  names = controllers["names"]
  # psi_max only where a controller bounds psi_hat; the others' bound is then +inf
  fields = [f for f in Gains._fields if any(f in controllers[c] for c in names)]
  unbounded = [math.inf] * len(controllers[names[0]]["alpha"])
  gains = Gains(**{f: np.asarray([controllers[c].get(f, unbounded) for c in names], dtype)
                   for f in fields})
  coords = {"controller": (("controller",), np.array(names)),
            "controller_kind": (("controller",), np.array([controllers[c]["kind"]
                                                           for c in names]))}
  for field in fields:
    coords[f"gain_{field}"] = (("controller", "joint"), getattr(gains, field))
  return Table(("controller",), gains), coords


class WorldAxes(NamedTuple):
  """The world dims of a sweep (``[world.axes]``).

  Attributes:
    static_dims: dims of the keys that set the loop's structure
      (``spec.STATIC_WORLD_AXES``), first.
    dims: dims of the numeric keys.
    sizes: dim -> length.
    worlds: ``Table`` over ``dims``: the ``World`` of each point, (k, n) leaves.
    structures: ``Table`` over ``static_dims``: an index into ``structure_list``.
    structure_list: the static fields (``World.replace`` keywords) of each point.
    coords: the dims' coordinates.
  """

  static_dims: tuple
  dims: tuple
  sizes: dict
  worlds: Table
  structures: Table
  structure_list: tuple
  coords: dict


def _worlds(table: Optional[dict], n: int, dtype) -> Optional[WorldAxes]:
  """The world dims of a normalised ``[world]`` table; None for the ideal loop."""
  base = spec_world.to_world(table, dtype)
  if base is None:
    return None
  axes = table.get("axes", {})
  static = {k: axes[k] for k in STATIC_WORLD_AXES if k in axes}
  numeric = {k: v for k, v in axes.items() if k not in STATIC_WORLD_AXES}
  static_dims = tuple(f"world_{name}" for name in static)
  dims = tuple(f"world_{name}" for name in numeric)
  grids = np.meshgrid(*[np.asarray(v, dtype) for v in numeric.values()], indexing="ij")
  points = math.prod(len(v) for v in numeric.values())
  leaves = {name: np.broadcast_to(np.asarray(getattr(base, name)), (points, n)).copy()
            for name in spec_world.CHECKS}
  for name, grid in zip(numeric, grids):
    leaves[name] = np.repeat(grid.reshape(-1, 1), n, axis=1)
  worlds = base.replace(**leaves, seed=np.full(points, base.seed, np.uint32))
  structure_list = tuple(dict(zip(static, combo))
                         for combo in itertools.product(*static.values()))
  coords = {d: ((d,), np.asarray(v, dtype)) for d, v in zip(dims, numeric.values())}
  coords |= {d: ((d,), np.asarray(v)) for d, v in zip(static_dims, static.values())}
  sizes = {d: len(v) for d, v in zip(static_dims + dims, [*static.values(), *numeric.values()])}
  return WorldAxes(static_dims, dims, sizes, Table(dims, worlds),
                   Table(static_dims, np.arange(len(structure_list))), structure_list, coords)


def expand(spec: SweepSpec) -> Plan:
  """The ``Plan`` of a sweep: grid, coordinates and input tables.

  Raises:
    ValueError: ``float64`` asked for while 64-bit JAX is off.
  """
  s = spec.spec
  dtype = jnp.dtype(s["simulation"]["dtype"])
  if dtype == jnp.float64 and not jax.config.jax_enable_x64:
    raise ValueError("simulation.dtype='float64' needs 64-bit JAX: set "
                     "jax.config.update('jax_enable_x64', True) first")
  robot = spec.robot
  loaded = spec_robot.load(robot, dtype)
  nominal = loaded.robot
  n = robot.num_joints
  gains, coords = _gains(s["controllers"], dtype)
  coords["joint"] = (("joint",), np.arange(1, n + 1))
  if robot.is_chain:
    coords["joint_name"] = (("joint",), np.array(loaded.joint_names))
  reference = spec_robot.reference(s.get("reference"), dtype)
  q0 = spec_robot.start(s.get("reference"), reference)

  onsets = np.asarray(s["onset"]["values"], dtype)
  onset_dims = ("onset",) if len(onsets) > 1 else ()
  coords["onset"] = (onset_dims, onsets if onset_dims else onsets[0])

  phi_dims, phi_shape, phi_table, phi_coords = _phi(s["phi"], n, dtype)
  num_samples = phi_shape[0] if s["phi"]["mode"] == "random" else 0
  plant_dims, plant_sizes, plant_table, plant_coords = _plant(
      s["parameter_error"], nominal, phi_dims[:1] if num_samples else (), num_samples)
  coords.update(phi_coords)
  coords.update(plant_coords)

  world_axes = _worlds(s.get("world"), n, dtype)
  world_dims = () if world_axes is None else world_axes.static_dims + world_axes.dims
  if world_axes is not None:
    coords.update(world_axes.coords)
  fault = s.get("fault")
  types = fault["types"] if fault is not None else ["pdt"]
  type_dims = ("fault_type",) if len(types) > 1 else ()
  coords["fault_type"] = (type_dims, np.array(types) if type_dims else np.asarray(types[0]))
  fault_type = Table(type_dims, np.array([faults_lib.TYPES.index(t) for t in types]))

  sizes = {"controller": len(s["controllers"]["names"]), "onset": len(onsets),
           "fault_type": len(types), **({} if world_axes is None else world_axes.sizes),
           **plant_sizes,
           **dict(zip(phi_dims, phi_shape))}
  dims = ("controller",) + world_dims + type_dims + onset_dims
  dims += tuple(d for d in plant_dims if d not in phi_dims) + phi_dims
  config = _config(s)
  if config.record_every:
    coords["time"] = (("time",), np.arange(config.num_records) * config.record_every
                      * config.dt)
  return Plan(
      spec=spec, dims=dims, shape=tuple(sizes[d] for d in dims), coords=coords,
      config=config, model=jax.tree.map(np.asarray, nominal),
      reference=jax.tree.map(np.asarray, reference),
      gains=gains, onset=Table(onset_dims, onsets), phi=Table(phi_dims, phi_table),
      plant=Table(plant_dims, plant_table),
      q0=None if q0 is None else np.asarray(q0), world=spec_world.to_world(s.get("world"), dtype),
      world_axes=world_axes, fault_type=fault_type, fault=fault)

"""A tuning run's parts, shared by the gradient loop and CMA-ES: its types
(``StepRecord``, ``TuneResult``, ``Run``), its set-up (``prepare_run``) and its
finish (the best gains kept, the stop reason).
"""

import dataclasses
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from asmc_jax.control import controllers
from asmc_jax.spec import robot as spec_robot
from asmc_jax.model import trajectory
from asmc_jax.engines.devices import BATCH_AXIS, local_mesh
from asmc_jax.tuning.loss import Terms, evaluate, loss_and_grad, normalizers_for, population_loss
from asmc_jax.tuning.params import Params
from asmc_jax.spec import world as spec_world
from asmc_jax.tuning.scenarios import Scenarios, sample_scenarios
from asmc_jax.tuning.spec import (BUDGETED, TuneSpec, check_spec, paper_gains, world_ranges,
                                  resolve_engine)


class StepRecord(NamedTuple):
  """One optimisation step.

  ``loss`` is the training loss at the parameters before the step, with its
  batch-mean ``stability_penalty`` and the batch's ``max_stability_ratio``
  (dt max(psi / a, alpha)); ``val_loss`` is the validation loss after the step
  (None when not validated or rejected). ``step_time`` is the wall time of the
  gradient and update [s], ``val_time`` that of the validation. ``dropped``
  counts training rollouts whose trajectory derivative was left out of the
  gradient (past ``loss.trust_ratio``, or not finite). ``rollouts`` counts the
  training rollouts run so far (a gradient step's count as one each, though
  it costs a reverse pass too), ``elapsed`` the wall time since the first
  step started [s]. ``violation`` and ``multipliers`` are the budgets' g_k
  and lambda_k (``LossAux.violation``). CMA-ES records the loss at its mean
  before the generation and its step size as ``grad_norm``.
  """

  step: int
  loss: float
  val_loss: Optional[float]
  accepted: bool
  grad_norm: float
  step_time: float
  val_time: float
  stability_penalty: float
  max_stability_ratio: float
  dropped: int = 0
  rollouts: int = 0
  elapsed: float = 0.0
  violation: tuple = ()
  multipliers: tuple = ()


@dataclasses.dataclass
class TuneResult:
  """What ``tune`` found.

  Attributes:
    gains: the tuned gains (those with the best validation loss).
    initial_gains: the starting gains.
    params: unconstrained parameters of ``gains``.
    history: one ``StepRecord`` per step.
    best_val_loss, initial_val_loss: validation losses.
    best_step: step of ``gains`` (0: the initial gains were never beaten).
    normalizers: (7,) the loss terms' scales (``normalizers_for``).
    stop_reason: why the loop ended.
    train, val: the scenario batches (the last training batch if resampled).
    engine: the engine that ran (``"auto"`` resolved).
    multipliers: (2,) the budgets' final lambda (augmented Lagrangian).
  """

  gains: controllers.Gains
  initial_gains: controllers.Gains
  params: Params
  history: list
  best_val_loss: float
  initial_val_loss: float
  best_step: int
  normalizers: jax.Array
  stop_reason: str
  train: Scenarios
  val: Scenarios
  engine: str = "xla"
  multipliers: Optional[jax.Array] = None


class Setup(NamedTuple):
  """What ``spec`` tunes on.

  Attributes:
    model: the controller's (nominal) model of ``spec.robot``, a ``Robot`` or a
      ``SerialChain``.
    reference: the desired trajectory.
    init: the initial gains, (n,) leaves.
    key_train: PRNG key of the training batches.
    val: the validation scenarios.
    q0: (n,) initial angles q_d(0), or None for the rollout's zero start (the
      paper's eq. (24) starts at 0).
  """

  model: Any
  reference: Any
  init: controllers.Gains
  key_train: jax.Array
  val: Scenarios
  q0: Optional[jax.Array]


def setup(spec: TuneSpec) -> Setup:
  """The ``Setup`` of ``spec``: its robot, reference, initial gains and scenarios."""
  dtype = jnp.dtype(spec.dtype)
  if dtype == jnp.float64 and not jax.config.jax_enable_x64:
    raise ValueError("dtype='float64' needs jax_enable_x64 (asmc tune sets it)")
  model = spec_robot.load(spec.robot, dtype).robot
  if spec.reference is None:
    reference, q0 = trajectory.paper_reference(dtype), None
  else:
    reference = jax.tree.map(lambda x: jnp.asarray(x, dtype), spec.reference)
    q0 = trajectory.start(reference)
  init = (spec.init if spec.init is not None
          else paper_gains(spec.controller, num_joints=spec.robot.num_joints))
  init = jax.tree.map(lambda x: jnp.asarray(x, dtype), init)
  key_train, key_val = jax.random.split(jax.random.key(spec.seed))
  val = sample_scenarios(key_val, model, spec.scenarios, spec.validation_size,
                         spec_world.to_world(spec.world, dtype), world_ranges(spec))
  return Setup(model, reference, init, key_train, val, q0)


def device_shardings(*batch_sizes: int) -> Optional[tuple[NamedSharding, NamedSharding]]:
  """(rows, replicated) shardings over this process's devices, or None.

  None with one device or when a batch size does not divide evenly. With
  scenarios placed by ``rows`` and everything else by ``replicated``,
  ``loss_and_grad`` and ``evaluate`` run each device's rollouts there (XLA's
  partitioner follows the input shardings); the loss is the same up to the
  order of the final reductions.
  """
  mesh = local_mesh()
  if mesh.size < 2 or any(size % mesh.size for size in batch_sizes):
    return None
  return NamedSharding(mesh, PartitionSpec(BATCH_AXIS)), NamedSharding(mesh, PartitionSpec())


def placements(*batch_sizes: int) -> tuple[Callable, Callable]:
  """(place_rows, place_shared): put a scenario batch along the devices, and put what
  every device holds whole (identities when ``device_shardings`` is None). Inputs placed
  once, from the start, keep every later call on the program they compiled."""
  shardings = device_shardings(*batch_sizes)
  if shardings is None:
    return (lambda tree: tree), (lambda tree: tree)
  return (lambda tree: jax.device_put(tree, shardings[0]),
          lambda tree: jax.device_put(tree, shardings[1]))


class Run(NamedTuple):
  """What both optimisers share: placed batches and the two evaluations.

  ``train_grad(gains, batch, multipliers)`` is ``loss_and_grad`` on a training
  batch, ``population_loss(gains, batch)`` the loss of each of P gain sets
  ((P, n) leaves), ``validate(gains)`` the validation loss (budgets as the penalty,
  lambda = 0), ``sample_train()`` a fresh placed training batch,
  ``place_rows`` places a batch as the training batch is, ``place_shared`` what
  every device holds whole.
  """

  spec: TuneSpec
  engine: str
  model: Any
  reference: Any
  init: controllers.Gains
  q0: Any
  train: Scenarios
  val: Scenarios
  normalizers: jax.Array
  train_grad: Callable
  population_loss: Callable
  validate: Callable
  sample_train: Callable
  place_rows: Callable
  place_shared: Callable


def prepare_run(spec: TuneSpec, train: Optional[Scenarios] = None,
                val: Optional[Scenarios] = None) -> Run:
  """Samples and places the batches and fixes the normalisers for ``spec``."""
  check_spec(spec)
  engine = resolve_engine(spec)
  model, reference, init, key, sampled_val, q0 = setup(spec)
  val = sampled_val if val is None else val
  keys = {"key": key}

  def draw():
    keys["key"], sub = jax.random.split(keys["key"])
    return sample_scenarios(sub, model, spec.scenarios, spec.train_size,
                            spec_world.to_world(spec.world, model.mass.dtype),
                            world_ranges(spec))

  if train is None:
    train = draw()
  place_rows, place_shared = placements(train.fault.onset.shape[0], val.fault.onset.shape[0])
  train, val = place_rows(train), place_rows(val)
  model, reference, init, q0 = place_shared((model, reference, init, q0))
  config, loss_spec = spec.rollout, spec.loss
  dtype = model.mass.dtype
  ones = place_shared(jnp.ones(len(Terms._fields), dtype))
  if spec.optimizer.name == "cmaes":  # forward only: no gradient program is compiled
    _, aux0 = evaluate(init, train, model, reference, ones, config, loss_spec, engine, q0)
  else:  # the multipliers are passed as the steps pass them: this compiles their program
    zeros = place_shared(jnp.zeros(len(BUDGETED), dtype))
    (_, aux0), _ = loss_and_grad(init, train, model, reference, ones, config, loss_spec,
                                 engine, q0, zeros)
  normalizers = place_shared(jnp.asarray(loss_spec.normalizers, dtype)
                             if loss_spec.normalizers else normalizers_for(aux0))

  def train_grad(gains, batch, multipliers):
    return loss_and_grad(gains, batch, model, reference, normalizers, config, loss_spec,
                         engine, q0, multipliers)

  def population(gains, batch):
    return population_loss(gains, batch, model, reference, normalizers, config, loss_spec,
                           engine, q0)

  def validate(gains):
    return float(evaluate(gains, val, model, reference, normalizers, config, loss_spec,
                          engine, q0)[0])

  return Run(spec, engine, model, reference, init, q0, train, val, normalizers, train_grad,
             population, validate, lambda: place_rows(draw()), place_rows, place_shared)


class BestSoFar:
  """The best validation loss so far, its parameters, and the patience count."""

  def __init__(self, val: float, params):
    self.val, self.params, self.step, self.stale = val, params, 0, 0

  def offer(self, val_loss, params, step: int, spec) -> Optional[str]:
    """Keeps ``params`` if ``val_loss`` improves; a stop reason once patience runs out."""
    if val_loss is None or not np.isfinite(val_loss):
      return None
    if val_loss < self.val * (1.0 - spec.min_improvement):
      self.val, self.params, self.step, self.stale = val_loss, params, step, 0
      return None
    self.stale += 1
    if spec.patience and self.stale >= spec.patience:
      return f"no validation improvement in {self.stale} evaluations"
    return None



def out_of_time(record: StepRecord, opt_spec) -> Optional[str]:
  """A stop reason once ``optimizer.max_seconds`` have passed."""
  if opt_spec.max_seconds and record.elapsed >= opt_spec.max_seconds:
    return f"time limit of {opt_spec.max_seconds:g} s"
  return None


def finish(run: Run, gains, best: BestSoFar, initial_val: float, history: list, stop: str,
           train: Scenarios, multipliers) -> TuneResult:
  """The ``TuneResult``, gathered back onto one device (later single-case work, the
  paper cases and checks, is not replicated)."""
  local = lambda tree: jax.tree.map(jnp.asarray, jax.device_get(tree))
  return TuneResult(gains=local(gains), initial_gains=local(run.init),
                    params=local(best.params), history=history,
                    best_val_loss=best.val, initial_val_loss=initial_val,
                    best_step=best.step, normalizers=local(run.normalizers),
                    stop_reason=stop, train=train, val=run.val, engine=run.engine,
                    multipliers=local(multipliers))

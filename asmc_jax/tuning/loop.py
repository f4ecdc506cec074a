"""The training loop: ``tune``, by gradient steps or CMA-ES.

Each step takes ``loss_and_grad`` on the training batch, the guarded update
of ``make_step``, and (every ``eval_every`` steps) ``evaluate`` on the
held-out batch; the gains with the best validation loss are kept. Scenarios
are sharded over this process's devices when the batch sizes allow.
"""

import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.tuning import cma_es
from asmc_jax.tuning.loss import updated_multipliers
from asmc_jax.tuning.params import gains_from_params, init_params, make_optimizer, make_step
from asmc_jax.tuning.run import (BestSoFar, StepRecord, TuneResult, finish, out_of_time,
                                 prepare_run, Run)
from asmc_jax.tuning.scenarios import Scenarios
from asmc_jax.tuning.spec import BUDGETED, TuneSpec


def tune(spec: TuneSpec, on_step: Optional[Callable[[StepRecord], None]] = None,
         train: Optional[Scenarios] = None, val: Optional[Scenarios] = None) -> TuneResult:
  """Runs the optimisation described by ``spec``.

  Gradient steps (Adam, AdamW, SGD) or, with ``optimizer.name = "cmaes"``,
  CMA-ES generations (``asmc_jax.tuning.cma_es``) on the same loss.

  Args:
    spec: the problem (``load_spec`` reads one from TOML).
    on_step: called after every step with its ``StepRecord`` (progress).
    train, val: scenario batches replacing the sampled ones.

  Returns:
    the tuned gains and the history.
  """
  run = prepare_run(spec, train, val)
  if spec.optimizer.name == "cmaes":
    return cma_es.search(run, on_step, resample=train is None)
  return _descend(run, on_step, resample=train is None)


@jax.jit
def _step_summary(ok, loss, grad_norm, aux):
  """The numbers a ``StepRecord`` keeps, reduced on the device in one call."""
  return (ok, loss, grad_norm, jnp.mean(aux.stability_penalty), jnp.max(aux.stability_ratio),
          jnp.sum(aux.dropped), aux.violation)


def _descend(run: Run, on_step, resample: bool) -> TuneResult:
  spec, opt_spec, init = run.spec, run.spec.optimizer, run.init
  params = init_params(init, spec.params)
  optimizer = make_optimizer(opt_spec)
  opt_state = optimizer.init(params)
  update = make_step(optimizer, init, spec.params)
  multipliers = run.place_shared(jnp.zeros(len(BUDGETED), run.normalizers.dtype))
  initial_val = run.validate(init)
  best = BestSoFar(initial_val, params)
  history, rejections, stop, train = [], 0, "max steps", run.train
  started = time.perf_counter()
  for i in range(opt_spec.steps):
    start = time.perf_counter()
    if opt_spec.resample and resample and i:
      train = run.sample_train()
    gains = gains_from_params(params, init, spec.params)
    (loss, aux), grad = run.train_grad(gains, train, multipliers)
    params, opt_state, ok, grad_norm = update(params, opt_state, loss, grad)
    # One copy to the host per step (the record's numbers), not one per number.
    ok, loss, grad_norm, penalty, ratio, dropped, violation = jax.device_get(
        _step_summary(ok, loss, grad_norm, aux))
    ok = bool(ok)
    if ok:
      multipliers = run.place_shared(updated_multipliers(multipliers, aux.violation, spec.loss))
    step_time = time.perf_counter() - start
    val_loss = None
    if ok and (i + 1) % opt_spec.eval_every == 0:
      val_loss = run.validate(gains_from_params(params, init, spec.params))
    record = StepRecord(step=i + 1, loss=float(loss), val_loss=val_loss, accepted=ok,
                        grad_norm=float(grad_norm), step_time=step_time,
                        val_time=time.perf_counter() - start - step_time,
                        stability_penalty=float(penalty), max_stability_ratio=float(ratio),
                        dropped=int(dropped), rollouts=(i + 1) * spec.train_size,
                        elapsed=time.perf_counter() - started,
                        violation=tuple(np.asarray(violation).tolist()),
                        multipliers=tuple(np.asarray(multipliers).tolist()))
    history.append(record)
    if on_step is not None:
      on_step(record)
    rejections = 0 if ok else rejections + 1
    if rejections >= opt_spec.max_rejections:
      stop = f"{rejections} consecutive non-finite steps"
      break
    reason = best.offer(val_loss, params, i + 1, opt_spec) or out_of_time(record, opt_spec)
    if reason:
      stop = reason
      break
  gains = gains_from_params(best.params, init, spec.params)
  return finish(run, gains, best, initial_val, history, stop, train, multipliers)



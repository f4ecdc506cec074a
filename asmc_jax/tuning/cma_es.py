"""The gradient-free baseline: CMA-ES on the tuner's own loss.

CMA-ES (Hansen's covariance matrix adaptation, the ``cmaes`` package's
ask-and-tell implementation) searches the same unconstrained parameters theta
(``tuning.params``) as the gradient optimisers, on the same scenarios and the
same loss (budgets as the penalty, lambda = 0). A generation evaluates its P
candidates and the current mean as one batch of (P + 1) B rollouts
(``loss.population_loss``: one fused-engine call on a GPU); only the P
candidates' losses are told to CMA-ES, a non-finite one as 10x the worst
finite loss of the generation. The mean is what is validated and kept, as
noise in a batch of scenarios misleads a best-candidate rule.
"""

import math
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from asmc_jax.tuning.run import BestSoFar, Run, StepRecord, TuneResult, finish, out_of_time
from asmc_jax.tuning.params import gains_from_params, init_params
from asmc_jax.tuning.spec import BUDGETED


def default_population(dimension: int) -> int:
  """4 + floor(3 ln d), CMA-ES's default number of candidates for d parameters."""
  return 4 + int(3 * math.log(dimension))


def _told(losses: np.ndarray) -> np.ndarray:
  """``losses`` with each non-finite entry replaced by 10x the worst finite one."""
  finite = np.isfinite(losses)
  worst = np.max(np.abs(losses[finite])) if finite.any() else 1.0
  return np.where(finite, losses, 10.0 * max(worst, 1.0))


def _optimizer(theta0: np.ndarray, spec):
  try:
    from cmaes import CMA  # pylint: disable=import-outside-toplevel
  except ImportError:
    raise ValueError("optimizer.name='cmaes' needs the cmaes package (pip install cmaes)"
                     ) from None
  o = spec.optimizer
  size = o.population or default_population(theta0.size)
  return CMA(mean=theta0.astype(np.float64), sigma=o.sigma, population_size=size,
             seed=spec.seed)


def search(run: Run, on_step: Optional[Callable[[StepRecord], None]] = None,
           resample: bool = True) -> TuneResult:
  """CMA-ES generations until ``optimizer.steps``, patience or ``max_seconds``.

  Args:
    run: the prepared problem (``run.prepare_run``).
    on_step: called after every generation with its ``StepRecord``.
    resample: allow ``optimizer.resample`` (False when the caller fixed the
      training batch).

  Returns:
    the mean with the best validation loss, and the history.
  """
  spec, o = run.spec, run.spec.optimizer
  dtype = run.normalizers.dtype
  params0 = init_params(run.init, spec.params)
  theta0, unravel = ravel_pytree(params0)
  es = _optimizer(np.asarray(theta0), spec)
  to_gains = jax.jit(jax.vmap(lambda theta: gains_from_params(unravel(theta), run.init,
                                                              spec.params)))
  initial_val = run.validate(run.init)
  best = BestSoFar(initial_val, params0)
  history, stop, train = [], "max steps", run.train
  zeros = tuple([0.0] * len(BUDGETED))
  started = time.perf_counter()
  for i in range(o.steps):
    start = time.perf_counter()
    if o.resample and resample and i:
      train = run.sample_train()
    candidates = np.stack([es.ask() for _ in range(es.population_size)])
    thetas = jnp.asarray(np.concatenate([es.mean[None], candidates]), dtype)
    losses, aux = run.population_loss(to_gains(thetas), train)
    losses = np.asarray(losses, np.float64)
    es.tell(list(zip(candidates, _told(losses[1:]))))
    step_time = time.perf_counter() - start
    params = unravel(jnp.asarray(es.mean, dtype))
    val_loss = None
    if (i + 1) % o.eval_every == 0:
      val_loss = run.validate(gains_from_params(params, run.init, spec.params))
    record = StepRecord(
        step=i + 1, loss=float(losses[0]), val_loss=val_loss, accepted=True,
        grad_norm=float(es._sigma),  # pylint: disable=protected-access
        step_time=step_time, val_time=time.perf_counter() - start - step_time,
        stability_penalty=float(jnp.mean(aux.stability_penalty[0])),
        max_stability_ratio=float(jnp.max(aux.stability_ratio[0])), dropped=0,
        rollouts=(i + 1) * thetas.shape[0] * spec.train_size,
        elapsed=time.perf_counter() - started,
        violation=tuple(np.asarray(aux.violation[0]).tolist()), multipliers=zeros)
    history.append(record)
    if on_step is not None:
      on_step(record)
    reason = best.offer(val_loss, params, i + 1, o) or out_of_time(record, o)
    if reason:
      stop = reason
      break
  gains = gains_from_params(best.params, run.init, spec.params)
  return finish(run, gains, best, initial_val, history, stop, train,
                jnp.zeros(len(BUDGETED), dtype))

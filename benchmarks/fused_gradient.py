"""Reverse mode through the fused engine: cost, memory, compile and agreement.

The paper's closed loop (ASMC, RK4, 1 ms, 4 s, sat, case-2 fault, one +-10 %
plant per rollout), float32. The loss is a tuning loss summed over the
batch (ISE + soft max |e| + 1e-6 int tau^2 + 1e-5 TV(tau), every joint);
its gradient is taken with respect to every rollout's own gains ((B, 6) for
each of alpha, a, psi0, delta: the per-rollout gradients that
``asmc_jax.tuning`` assembles). Steps, each written to ``<name>.jsonl`` as
soon as it finishes (so a run cut short keeps what it measured):

* ``grad``: fused value-and-grad (``jax.value_and_grad`` through
  ``simulate_fused``): compile (lower + compile) and run time, peak memory;
* ``grad_cached``: the same value-and-grad through ``program_cache.cached_jit``
  (its traced program kept beside the compilation cache): the first call's
  time (tracing or reading the program, compiling or loading it, one run) and
  the runs after, the loss and each gain's sum of |gradient| (to compare two
  programs); run it in a second process with the same ``--cache-dir`` to see
  the warm start a tuning run gets;
* ``check`` (at the first batch only): the fused gradient of the first
  ``--check-batch`` rollouts against the XLA path's (``vmap`` of ``value_and_grad`` through
  ``rollout``, ``checkpoint_every`` = 64), relative differences per gain;
* ``forward``: the fused forward alone, for the ratio;
* ``jvp``: forward mode for shared gains (``fused_shared_gain_jvp``: every
  rollout's derivatives with respect to alpha, a, psi0, delta shared by the
  joints, 4 tangent directions), against the reverse pass of ``grad``;
* ``xla_forward``: the XLA engine's forward (``jit(vmap(rollout))``, as
  ``simulate`` runs it) on the same batch, beside the fused forward;
* ``xla_grad``: the XLA path's value-and-grad at ``--xla-batch``, for each
  ``--xla-checkpoint-every``;
* ``mjx_grad``: the peer an MJX user would write (``peers.mjx_tuning_rollout``:
  MJX plant and controller model, RK4, ``lax.scan``), ``vmap`` of
  ``value_and_grad`` of the same loss, at ``--mjx-batch`` and over
  ``--mjx-horizon`` (MJX is slow to compile and to run).

Robot-steps/s = batch x steps / run time. Run twice with the same
``--cache-dir`` to see what a warm persistent compilation cache saves.

  python benchmarks/fused_gradient.py --batches 16384 --steps grad check forward
"""

import argparse
import contextlib
import fcntl
import functools
import json
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import common  # pylint: disable=import-error
from common import aj  # pylint: disable=import-error

from asmc_jax import runtime
from asmc_jax.engines.fused import engine as fused
from asmc_jax.engines import program_cache  # pylint: disable=wrong-import-order


def tuning_loss(metrics) -> jax.Array:
  """(B,) per-rollout loss: a weighted sum of the differentiable metrics."""
  per_joint = (metrics.ise + metrics.soft_max_error + 1e-6 * metrics.tau_sq_integral
               + 1e-5 * metrics.tau_variation)
  return jnp.sum(per_joint, axis=-1)


GRAD_STATIC = ("config", "checkpoint_every", "backend", "backward_form")


def fused_loss(gains, plant, model, fault, reference, config, checkpoint_every, backend,
               backward_form):
  """The batch's summed ``tuning_loss`` through the fused engine."""
  result = fused.simulate_fused(plant, model, gains, fault, reference, config=config,
                                validate=False, checkpoint_every=checkpoint_every,
                                backend=backend, backward_form=backward_form)
  return jnp.sum(tuning_loss(result.metrics))


def fused_loss_and_grad(gains, plant, model, fault, reference, config, checkpoint_every,
                        backend, backward_form):
  """``value_and_grad`` of ``fused_loss`` with respect to the gains; a module-level
  function of its arguments alone, as ``program_cache.cached_jit`` needs."""
  return jax.value_and_grad(fused_loss)(gains, plant, model, fault, reference, config,
                                        checkpoint_every, backend, backward_form)


def fused_value_and_grad(config, checkpoint_every: int, backend=None,
                         backward_form="one_kernel"):
  return jax.jit(functools.partial(fused_loss_and_grad, config=config,
                                   checkpoint_every=checkpoint_every, backend=backend,
                                   backward_form=backward_form))


SHARED_GAINS = ("alpha", "boundary", "psi0", "delta")


def fused_shared_gain_jvp(config, backend=None):
  """Forward mode for shared gains: every rollout's derivatives of its loss with
  respect to alpha, a, psi0 and delta shared by all joints (4 directions, ``vmap``
  of ``jax.jvp`` through ``derivatives="forward"``), the (B, 4) that a tuner of
  shared gains needs."""
  def loss(gains, plant, model, fault, reference):
    result = fused.simulate_fused(plant, model, gains, fault, reference, config=config,
                                  validate=False, backend=backend, derivatives="forward")
    return tuning_loss(result.metrics)

  def run(gains, plant, model, fault, reference):
    directions = [gains._replace(**{f: (jnp.ones_like if f == name else jnp.zeros_like)(
        getattr(gains, f)) for f in SHARED_GAINS}) for name in SHARED_GAINS]
    directions = jax.tree.map(lambda *x: jnp.stack(x), *directions)
    jvp = lambda d: jax.jvp(lambda g: loss(g, plant, model, fault, reference), (gains,), (d,))
    # The primal does not depend on the direction, but a Pallas kernel's batching rule
    # batches it anyway: take the first copy.
    values, tangents = jax.vmap(jvp)(directions)
    return values[0], tangents.T
  return jax.jit(run)


def fused_forward(config, backend=None):
  def run(gains, plant, model, fault, reference):
    result = fused.simulate_fused(plant, model, gains, fault, reference, config=config,
                                  validate=False, backend=backend)
    return tuning_loss(result.metrics)
  return jax.jit(run)


def xla_value_and_grad(config):
  def one(gains, plant, model, fault, reference):
    return tuning_loss(jax.tree.map(
        lambda x: x[None], aj.rollout(plant, model, gains, fault, reference, config).metrics))[0]
  return jax.jit(jax.vmap(jax.value_and_grad(one)))


def mjx_value_and_grad(config, inputs):
  """(jitted function, its arguments): ``xla_value_and_grad`` through the MJX peer.

  ``inputs`` as for ``xla_value_and_grad``; the plants become one batched
  ``mjx.Model``, the controller's model that of the first rollout.
  """
  import peers  # pylint: disable=import-outside-toplevel
  from asmc_jax.plants import mjx as mjx_plant  # pylint: disable=import-outside-toplevel
  gains, plant, model, fault, reference = inputs
  plant_models, axes = mjx_plant.put_robots(plant)
  controller_model = mjx_plant.put_robot(jax.tree.map(lambda x: x[0], model))

  def one(gains, plant, fault, reference):
    return tuning_loss(peers.mjx_tuning_rollout(plant, controller_model, gains, fault,
                                                reference, config))
  fn = jax.jit(jax.vmap(jax.value_and_grad(one), in_axes=(0, axes, 0, 0)))
  return fn, (gains, plant_models, fault, reference)


@contextlib.contextmanager
def _device_alone(lock: str | None, shared: bool = False):
  """Holds the file lock ``lock`` (if given), yielding the seconds waited for it:
  processes that share a GPU compile side by side and run one at a time. ``shared``
  holds it with others (a first call, which compiles and then runs once): no process
  times its runs while another is in its first call."""
  if lock is None:
    yield 0.0
    return
  start = time.perf_counter()
  with open(lock, "a") as f:
    fcntl.flock(f, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
    try:
      yield time.perf_counter() - start
    finally:
      fcntl.flock(f, fcntl.LOCK_UN)


def _timed(fn, args, repeats: int, on_compiled=None, lock: str | None = None):
  """Compiles ``fn`` at ``args`` (outside the device lock), then runs it once and times
  ``repeats`` runs holding the lock. Returns the compiled program, the timing and the
  first run's outputs."""
  compiled, lower_s, compile_s = common.compile_timed(fn, *args)
  if on_compiled is not None:  # written before the runs, in case they are cut short
    on_compiled(dict(lower_s=lower_s, compile_s=compile_s))
  with _device_alone(lock) as waited_s:
    start = time.perf_counter()
    outputs = jax.block_until_ready(compiled(*args))
    first_s = time.perf_counter() - start
    timing = common.time_median(compiled, *args, repeats=repeats, warmup=0)
  return compiled, dict(lower_s=lower_s, compile_s=compile_s, first_run_s=first_s,
                        lock_wait_s=waited_s, **timing), outputs


def _stored_programs() -> int:
  """How many traced programs ``program_cache`` keeps in the compilation cache folder."""
  folder = program_cache.programs_folder()
  if folder is None or not folder.exists():
    return 0
  return len(list(folder.glob("*" + program_cache.ENTRY_SUFFIX)))


def _abs_sums(grads) -> dict:
  """{gain: sum of |gradient|} (float64), to compare two programs' gradients."""
  return {name: float(np.sum(np.abs(np.asarray(g, np.float64))))
          for name, g in grads._asdict().items() if g is not None}


def _relative(a, b) -> dict:
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  rel = np.abs(a - b) / np.maximum(np.abs(b), 1e-12 * np.max(np.abs(b)) + 1e-30)
  return dict(median=float(np.median(rel)), p95=float(np.quantile(rel, 0.95)),
              max=float(np.max(rel)), finite=bool(np.all(np.isfinite(a))))


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--batches", type=int, nargs="+", default=[16384])
  parser.add_argument("--horizon", type=float, default=4.0)
  parser.add_argument("--robot", default="irb120", choices=common.ROBOTS,
                      help="the arm (common.benchmark_robot); ur5e and panda need MuJoCo")
  parser.add_argument("--checkpoint-every", type=int, default=0,
                      help="K of the adjoint; 0: ceil(sqrt(steps))")
  parser.add_argument("--steps", nargs="+", default=["grad", "check", "forward"],
                      choices=["grad", "grad_cached", "check", "forward", "jvp", "xla_forward",
                               "xla_grad", "mjx_grad"])
  parser.add_argument("--check-batch", type=int, default=256)
  parser.add_argument("--xla-batch", type=int, default=1024)
  parser.add_argument("--xla-checkpoint-every", type=int, nargs="+", default=[64],
                      help="checkpoint_every of the xla_grad step (0: none; 4 s of 1,024 "
                           "rollouts without it need about 65 GB)")
  parser.add_argument("--mjx-batch", type=int, default=1024)
  parser.add_argument("--mjx-horizon", type=float, default=0.05,
                      help="horizon of the mjx_grad step [s]")
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--backward-form", default="one_kernel", choices=fused.BACKWARD_FORMS,
                      help="the adjoint as one kernel, or a replay and a reverse kernel per "
                           "segment")
  parser.add_argument("--backend", default=None, choices=fused.BACKENDS,
                      help="the fused engine's backend (default: triton on a GPU); xla runs "
                           "the fused step and its adjoint as XLA vector code")
  parser.add_argument("--cache-dir", default=None)
  parser.add_argument("--name", default="fused_gradient")
  parser.add_argument("--out-dir", default=str(common.RESULTS))
  parser.add_argument("--device-lock", default=None,
                      help="a file locked while this process runs on the device, so that "
                           "processes sharing a GPU compile in parallel but time alone")
  args = parser.parse_args()
  lock = args.device_lock
  if args.cache_dir:
    runtime.enable_compilation_cache(args.cache_dir)

  info = common.device_info()
  out = Path(args.out_dir) / f"{args.name}_{common.device_tag(info)}.jsonl"
  out.parent.mkdir(parents=True, exist_ok=True)

  def record(row: dict) -> None:
    row = dict(row, device=info.get("device"), jax=info.get("jax"),
               unix_time=round(time.time(), 1))
    print(json.dumps(row), flush=True)
    with out.open("a") as f:
      f.write(json.dumps(row) + "\n")

  record(dict(step="info", robot=args.robot, xla_flags=os.environ.get("XLA_FLAGS", ""),
              **info))
  config = common.paper_config(horizon=args.horizon)
  steps = config.num_steps
  k = args.checkpoint_every or fused.default_checkpoint_every(config)
  backend = args.backend or fused.default_backend()
  for batch in args.batches:
    plant, model, gains, fault, reference = common.paper_batch(batch, jnp.float32,
                                                               robot=args.robot)
    inputs = (gains, plant, model, fault, reference)
    grads = None
    if "grad_cached" in args.steps:
      cached = program_cache.cached_jit(fused_loss_and_grad, static_argnames=GRAD_STATIC)
      statics = dict(config=config, checkpoint_every=k, backend=backend,
                     backward_form=args.backward_form)
      run = lambda *a: cached(*a, **statics)
      stored_before = _stored_programs()
      # The first call (trace or read, compile or load, one run) holds the device lock
      # with the other processes' first calls, so that they compile side by side; its run
      # may share the GPU with theirs, never with a timed run.
      with _device_alone(lock, shared=True):
        start = time.perf_counter()
        jax.block_until_ready(run(*inputs))
        first_s = time.perf_counter() - start
      with _device_alone(lock) as waited_s:
        timing = common.time_median(run, *inputs, repeats=args.repeats, warmup=0)
        loss, grads = run(*inputs)  # grads for the "check" step
      record(dict(step="grad_cached", batch=batch, num_steps=steps, checkpoint_every=k,
                  backend=backend, backward_form=args.backward_form,
                  robot_steps_per_s=batch * steps / timing["median_s"],
                  loss=float(loss), grad_abs_sum=_abs_sums(grads),
                  first_call_s=first_s, startup_s=first_s - timing["median_s"],
                  programs_stored_before=stored_before,
                  programs_stored_after=_stored_programs(), lock_wait_s=waited_s,
                  peak_bytes=common.device_peak_bytes(), **timing))
    if "grad" in args.steps:
      peak_before = common.device_peak_bytes()
      compiled, timing, outputs = _timed(
          fused_value_and_grad(config, k, backend, args.backward_form), inputs, args.repeats, lock=lock,
          on_compiled=lambda t: record(dict(step="grad_compiled", batch=batch, **t)))
      loss, grads = outputs
      record(dict(step="grad", batch=batch, num_steps=steps, checkpoint_every=k,
                  backend=backend, backward_form=args.backward_form,
                  robot_steps_per_s=batch * steps / timing["median_s"],
                  loss=float(loss), grad_finite=bool(all(
                      np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))),
                  peak_bytes_before=peak_before, peak_bytes=common.device_peak_bytes(),
                  memory=common.compiled_memory(compiled), **timing))
    if "check" in args.steps and grads is not None and batch == args.batches[0]:
      m = min(args.check_batch, batch)
      head = jax.tree.map(lambda x: x[:m], inputs)
      reference_fn = xla_value_and_grad(common.paper_config(horizon=args.horizon,
                                                            checkpoint_every=64))
      compiled_reference = reference_fn.lower(*head).compile()
      with _device_alone(lock):
        start = time.perf_counter()
        _, xla_grads = jax.block_until_ready(compiled_reference(*head))
      record(dict(step="check", batch=m, wall_s=time.perf_counter() - start,
                  **{f"rel_{name}": _relative(getattr(grads, name)[:m], getattr(xla_grads, name))
                     for name in aj.Gains._fields if getattr(grads, name) is not None}))
    if "forward" in args.steps:
      _, timing, _ = _timed(
          fused_forward(config, backend), inputs, args.repeats, lock=lock,
          on_compiled=lambda t: record(dict(step="forward_compiled", batch=batch, **t)))
      record(dict(step="forward", batch=batch, num_steps=steps,
                  backend=backend,
                  robot_steps_per_s=batch * steps / timing["median_s"], **timing))
    if "jvp" in args.steps:
      compiled, timing, outputs = _timed(
          fused_shared_gain_jvp(config, backend), inputs, args.repeats, lock=lock,
          on_compiled=lambda t: record(dict(step="jvp_compiled", batch=batch, **t)))
      _, tangents = outputs
      record(dict(step="jvp", batch=batch, num_steps=steps, backend=backend, directions=4,
                  robot_steps_per_s=batch * steps / timing["median_s"],
                  tangents_finite=bool(np.all(np.isfinite(np.asarray(tangents)))),
                  memory=common.compiled_memory(compiled), **timing))
    if "xla_forward" in args.steps:
      _, timing, _ = _timed(
          common.batched_rollout(config), (plant, model, gains, fault, reference),
          args.repeats, lock=lock)
      record(dict(step="xla_forward", batch=batch, num_steps=steps,
                  robot_steps_per_s=batch * steps / timing["median_s"], **timing))
    if "xla_grad" in args.steps:
      m = min(args.xla_batch, batch)
      head = jax.tree.map(lambda x: x[:m], inputs)
      for every in args.xla_checkpoint_every:
        fn = xla_value_and_grad(common.paper_config(horizon=args.horizon,
                                                    checkpoint_every=every))
        _, timing, _ = _timed(fn, head, 1, lock=lock)
        record(dict(step="xla_grad", batch=m, num_steps=steps, checkpoint_every=every,
                    robot_steps_per_s=m * steps / timing["median_s"],
                    peak_bytes=common.device_peak_bytes(), **timing))
    if "mjx_grad" in args.steps:
      m = min(args.mjx_batch, batch)
      mjx_config = common.paper_config(horizon=args.mjx_horizon)
      fn, mjx_args = mjx_value_and_grad(mjx_config, jax.tree.map(lambda x: x[:m], inputs))
      peak_before = common.device_peak_bytes()
      compiled, timing, (losses, mjx_grads) = _timed(fn, mjx_args, args.repeats, lock=lock)
      record(dict(step="mjx_grad", batch=m, num_steps=mjx_config.num_steps,
                  robot_steps_per_s=m * mjx_config.num_steps / timing["median_s"],
                  loss=float(jnp.sum(losses)), grad_finite=bool(all(
                      np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(mjx_grads))),
                  peak_bytes_before=peak_before, peak_bytes=common.device_peak_bytes(),
                  memory=common.compiled_memory(compiled), **timing))


if __name__ == "__main__":
  main()

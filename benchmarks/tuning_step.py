"""Cost of one tuning step: forward loss vs value-and-grad, and their memory.

For each batch size, horizon and ``checkpoint_every`` (0 = no
rematerialisation) this times, on the tuning loss of ``asmc_jax.tuning``
(ASMC, random PDT faults, perturbed plants, sat switching):

* the forward loss (``tuning.evaluate``) and ``tuning.loss_and_grad``, and
  their ratio;
* one full optimisation step (value-and-grad + the jitted Adam update);
* memory: XLA's compiled memory analysis (temporaries, all platforms) and, on
  GPU, ``peak_bytes_in_use`` after the case ran. Each case runs in its own
  process (unless ``--no-isolate``), so the GPU peak belongs to that case alone.

Usage:
  python benchmarks/tuning_step.py --batch 4 --horizon 0.5 --checkpoint-every 0 50
  python benchmarks/tuning_step.py --batch 256 1024 --horizon 4.0 \\
      --checkpoint-every 0 100 --out-dir /tmp/bench
"""

import argparse
import json
import subprocess
import sys
import time

import common  # pylint: disable=import-error

import jax
import jax.numpy as jnp

import asmc_jax as aj
from asmc_jax import tuning


def _problem(batch: int, horizon: float, checkpoint_every: int, dtype):
  spec = tuning.TuneSpec(
      rollout=aj.RolloutConfig(horizon=horizon, transient=min(1.0, horizon / 2),
                                   record_every=0, checkpoint_every=checkpoint_every),
      loss=tuning.LossSpec(ise_weight=0.5, soft_max_weight=1.0, chattering_weight=0.2,
                           risk="cvar"),
      scenarios=tuning.ScenarioSpec(phi_low=0.4, phi_high=1.0, onset_high=min(0.5, horizon / 4),
                                    parameter_error=0.15))
  model = aj.irb120(dtype)
  reference = aj.paper_reference(dtype)
  gains = jax.tree.map(lambda x: jnp.asarray(x, dtype), tuning.paper_gains("asmc"))
  scenarios = tuning.sample_scenarios(jax.random.key(0), model, spec.scenarios, batch)
  norms = jnp.ones(len(tuning.Terms._fields), dtype)
  return spec, (gains, scenarios, model, reference, norms)


def _is_oom(err: Exception) -> bool:
  text = str(err)
  return "RESOURCE_EXHAUSTED" in text or "Out of memory" in text or "out of memory" in text


def compile_case(batch: int, horizon: float, checkpoint_every: int, dtype: str) -> dict:
  """Compiled memory of value-and-grad for one case, without running it.

  XLA's memory analysis is static, so this sizes problems larger than the
  machine (e.g. 4 000 steps x 4 096 rollouts on a laptop CPU).
  """
  dtype = jnp.dtype(dtype)
  spec, args = _problem(batch, horizon, checkpoint_every, dtype)
  row = dict(batch=batch, horizon=horizon, steps=spec.rollout.num_steps,
             checkpoint_every=checkpoint_every, dtype=str(dtype))
  grad, grad_lower, grad_compile = common.compile_timed(tuning.loss_and_grad, *args,
                                                        spec.rollout, spec.loss)
  row["grad_compile_s"] = grad_lower + grad_compile
  row["grad_temp_MB"] = common.compiled_memory(grad).get("temp_bytes", float("nan")) / 2**20
  row["status"] = "compiled only"
  return row


def run_case(batch: int, horizon: float, checkpoint_every: int, dtype: str,
             repeats: int) -> dict:
  """Times and memory of one (batch, horizon, checkpoint_every)."""
  dtype = jnp.dtype(dtype)
  spec, args = _problem(batch, horizon, checkpoint_every, dtype)
  static = (spec.rollout, spec.loss)
  row = dict(batch=batch, horizon=horizon, steps=spec.rollout.num_steps,
             checkpoint_every=checkpoint_every, dtype=str(dtype))
  try:
    fwd, fwd_lower, fwd_compile = common.compile_timed(tuning.evaluate, *args, *static)
    row["fwd_compile_s"] = fwd_lower + fwd_compile
    row["fwd_s"] = common.time_median(lambda: fwd(*args), repeats=repeats)["median_s"]
    row["fwd_temp_MB"] = common.compiled_memory(fwd).get("temp_bytes", float("nan")) / 2**20
    row["fwd_peak_MB"] = _peak_mb()
    grad, grad_lower, grad_compile = common.compile_timed(tuning.loss_and_grad, *args,
                                                          *static)
    row["grad_compile_s"] = grad_lower + grad_compile
    row["grad_s"] = common.time_median(lambda: grad(*args), repeats=repeats)["median_s"]
    row["grad_temp_MB"] = common.compiled_memory(grad).get("temp_bytes", float("nan")) / 2**20
    row["ratio"] = row["grad_s"] / row["fwd_s"]
    gains = args[0]
    params = tuning.init_params(gains, spec.params)
    optimizer = tuning.make_optimizer(spec.optimizer)
    opt_state = optimizer.init(params)
    update = tuning.make_step(optimizer, gains, spec.params)

    def full_step(params, opt_state):
      g = tuning.gains_from_params(params, gains, spec.params)
      (loss, _), dg = grad(g, *args[1:])
      return update(params, opt_state, loss, dg)

    jax.block_until_ready(full_step(params, opt_state))
    row["step_s"] = common.time_median(lambda: full_step(params, opt_state),
                                       repeats=repeats)["median_s"]
    row["rollout_steps_per_s"] = batch * spec.rollout.num_steps / row["grad_s"]
    row["peak_MB"] = _peak_mb()
    row["status"] = "ok"
  except Exception as err:  # pylint: disable=broad-except
    if not _is_oom(err):
      raise
    row["status"] = "OOM"
    row["peak_MB"] = _peak_mb()
  return row


def _peak_mb():
  peak = common.device_peak_bytes()
  return None if peak is None else peak / 2**20


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--batch", type=int, nargs="+", default=[4])
  parser.add_argument("--horizon", type=float, nargs="+", default=[0.5])
  parser.add_argument("--checkpoint-every", type=int, nargs="+", default=[0, 50])
  parser.add_argument("--dtype", default="float32", choices=("float32", "float64"))
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--out-dir", default=None, help="default: benchmarks/results/")
  parser.add_argument("--no-isolate", action="store_true",
                      help="run every case in this process (GPU peaks then accumulate)")
  parser.add_argument("--compile-only", action="store_true",
                      help="compile value-and-grad and report its memory; run nothing")
  parser.add_argument("--single", action="store_true", help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  common.enable_x64_if_needed([args.dtype])
  if args.compile_only:
    rows = [compile_case(b, h, c, args.dtype) for h in args.horizon for b in args.batch
            for c in args.checkpoint_every]
    for row in rows:
      print(json.dumps(row), flush=True)
    common.write_results("tuning_memory", "Tuning gradient: compiled memory", common.device_info(),
                         rows, ["batch", "horizon", "checkpoint_every", "grad_temp_MB",
                                "grad_compile_s"], out_dir=args.out_dir,
                         notes=f"XLA compiled temporaries of value-and-grad, dtype {args.dtype}; "
                               "nothing run.")
    return 0

  cases = [(b, h, c) for h in args.horizon for b in args.batch for c in args.checkpoint_every]
  if args.single:
    (b, h, c), = cases
    print("ROW " + json.dumps(run_case(b, h, c, args.dtype, args.repeats)), flush=True)
    return 0
  info = common.device_info()
  rows = []
  for b, h, c in cases:
    start = time.perf_counter()
    if args.no_isolate:
      row = run_case(b, h, c, args.dtype, args.repeats)
    else:
      cmd = [sys.executable, __file__, "--single", "--batch", str(b), "--horizon", str(h),
             "--checkpoint-every", str(c), "--dtype", args.dtype, "--repeats",
             str(args.repeats)]
      proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
      lines = [l for l in proc.stdout.splitlines() if l.startswith("ROW ")]
      if proc.returncode or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        row = dict(batch=b, horizon=h, checkpoint_every=c, status="failed: " + " | ".join(tail))
      else:
        row = json.loads(lines[-1][4:])
    row["wall_s"] = time.perf_counter() - start
    print(json.dumps(row), flush=True)
    rows.append(row)
  columns = ["batch", "horizon", "checkpoint_every", "status", "fwd_s", "grad_s", "ratio",
             "step_s", "rollout_steps_per_s", "fwd_temp_MB", "grad_temp_MB", "peak_MB",
             "fwd_compile_s", "grad_compile_s"]
  notes = ("ASMC tuning loss (CVaR 25 %, random PDT faults, +-15 % plants, sat), dtype "
           f"{args.dtype}. fwd_s: forward loss; grad_s: value-and-grad w.r.t. the gains; "
           "step_s: value-and-grad + Adam update; *_temp_MB: XLA compiled temporaries; "
           "peak_MB: device peak_bytes_in_use (GPU only), per case process.")
  common.write_results("tuning_step", "Tuning step: forward vs gradient, memory", info, rows,
                       columns, out_dir=args.out_dir, notes=notes)
  return 0


if __name__ == "__main__":
  sys.exit(main())

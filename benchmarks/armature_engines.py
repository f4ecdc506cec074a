"""The engines on a chain with rotor armature: fused against XLA, compile and throughput.

The IRB 120 as a ``SerialChain`` (``from_dh``), with no armature and with the same
armature on every joint (``SerialChain.armature``, as Menagerie's files give), ASMC
under the paper's case-2 fault, +-10 % plants. For each armature: the XLA engine and the
fused engine (``fused_backend="auto"``: the Triton kernel on a GPU), compile and run
time, and the fused metrics' largest relative difference from the XLA engine's. A row is
written as soon as it is measured.

  python benchmarks/armature_engines.py [--batch 4096] [--horizon 2.0] [--armature 0.05]
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import common
import asmc_jax as aj

COLUMNS = ["armature", "engine", "compile_s", "run_s", "robot_steps_per_s",
           "max_rel_diff_ise", "max_rel_diff_max_abs_error"]


def _inputs(batch: int, armature: float, dtype):
  plant, model, gains, fault, reference = common.paper_batch(batch, dtype, robot="irb120-chain")
  add = lambda chain: chain._replace(armature=jnp.full_like(chain.mass, armature))
  return add(plant), add(model), gains, fault, reference


def _timed(fn, inputs):
  start = time.perf_counter()
  metrics = jax.block_until_ready(fn(*inputs))
  compiled = time.perf_counter() - start
  run = common.time_median(fn, *inputs, repeats=3, warmup=0)["median_s"]
  return metrics, compiled, run


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch", type=int, default=4096)
  parser.add_argument("--horizon", type=float, default=2.0)
  parser.add_argument("--armature", type=float, default=0.05, help="kg m^2 on every joint")
  args = parser.parse_args()
  dtype = jnp.float32
  config = common.paper_config(horizon=args.horizon, record_every=0)
  info = common.device_info()
  rows = []
  for armature in (0.0, args.armature):
    inputs = _inputs(args.batch, armature, dtype)
    results = {}
    for engine in ("xla", "fused"):
      fn = jax.jit(lambda *x, engine=engine: aj.simulate(*x, config=config,
                                                         engine=engine).metrics)
      metrics, compiled, run = _timed(fn, inputs)
      results[engine] = metrics
      row = dict(armature=armature, engine=engine, compile_s=compiled, run_s=run,
                 robot_steps_per_s=args.batch * config.num_steps / run)
      if engine == "fused":
        for name in ("ise", "max_abs_error"):
          a = np.asarray(getattr(metrics, name), np.float64)
          b = np.asarray(getattr(results["xla"], name), np.float64)
          row[f"max_rel_diff_{name}"] = float(np.max(np.abs(a - b) / (np.abs(b) + 1e-30)))
      rows.append(row)
      common.write_results(
          "armature_engines", f"Engines on the IRB 120 chain with armature ({args.batch} "
          f"rollouts x {args.horizon:g} s, float32, ASMC case 2)", info, rows, COLUMNS)


if __name__ == "__main__":
  main()

"""Closed-loop rollout throughput at several batch sizes (the paper's scenario).

ASMC, RK4, 1 ms, 4 s, sat switching, case-2 fault, one +-10% perturbed plant per
rollout, metrics only. Prints a table of robot-steps/s (batch x steps / time,
after compile) and compile times, and writes it as JSON.

  python benchmarks/quick_throughput.py --batch 1 4096 16384 65536 --dtype float32 float64
"""

import argparse
import json

import common  # pylint: disable=import-error

import jax


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch", type=int, nargs="+", default=[1, 4096, 16384, 65536])
  parser.add_argument("--dtype", nargs="+", default=["float32", "float64"])
  parser.add_argument("--f64-batch", type=int, nargs="+", default=[16384])
  parser.add_argument("--out", default=None)
  args = parser.parse_args()
  common.enable_x64_if_needed(args.dtype)
  config = common.paper_config()
  rows = []
  for dtype in args.dtype:
    batches = args.batch if dtype == "float32" else args.f64_batch
    for batch in batches:
      inputs = common.paper_batch(batch, dtype)
      compiled, lower_s, compile_s = common.compile_timed(common.batched_rollout(config), *inputs)
      timing = common.time_median(compiled, *inputs, repeats=3)
      steps = batch * config.num_steps
      row = dict(dtype=dtype, batch=batch, steps=config.num_steps, compile_s=compile_s,
                 lower_s=lower_s, run_s=timing["median_s"],
                 robot_steps_per_s=steps / timing["median_s"])
      rows.append(row)
      print(f"{dtype:8s} batch {batch:6d}: {row['robot_steps_per_s']:.3e} robot-steps/s, "
            f"run {row['run_s']:.3f} s, compile {compile_s:.1f} s", flush=True)
  result = dict(device=str(jax.devices()[0].device_kind), jax=jax.__version__, rows=rows)
  if args.out:
    with open(args.out, "w", encoding="utf-8") as f:
      json.dump(result, f, indent=2)


if __name__ == "__main__":
  main()

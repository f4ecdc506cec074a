"""The XLA engine's forward in the ideal world and in a realistic one, same batch.

16,384 rollouts (by default) of the paper's loop, 4 s at 1 ms, float32, the paper's ASMC
gains, phi ~ U[0.3, 1]^6; per world: the first call (trace, compile, run) and the median
of three timed calls after it, as robot-steps/s (rollouts x samples / s). Prints a
markdown table; ``--out`` also writes it as JSON lines.

  python benchmarks/world_throughput.py --batch 16384
"""

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import asmc_jax as aj

WORLDS = {"ideal": None,
          "realistic": dict(torque_limit=150.0, noise_std=1e-5, velocity="difference",
                            measurement_delay=1),
          "everything": dict(torque_limit=150.0, rate_limit=1e5, drive_lag=2e-3,
                             encoder_counts=2.0 ** 20, noise_std=1e-5, velocity="filtered",
                             velocity_cutoff=100.0, measurement_delay=1, command_delay=1)}


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--batch", type=int, default=16384)
  parser.add_argument("--horizon", type=float, default=4.0)
  parser.add_argument("--out", default=None)
  args = parser.parse_args(argv)
  dtype = jnp.float32
  model = aj.irb120(dtype)
  phi = jax.random.uniform(jax.random.key(0), (args.batch, 6), dtype, 0.3, 1.0)
  fault = aj.Fault(phi, jnp.zeros(args.batch, dtype))
  config = aj.RolloutConfig(horizon=args.horizon, transient=min(1.0, args.horizon / 2),
                            record_every=0)
  rows = []
  for name, fields in WORLDS.items():
    world = None if fields is None else aj.World(**fields)
    call = lambda: aj.simulate(aj.scale_parameters(model, 1.1), model, aj.asmc_gains(dtype=dtype),
                               fault, aj.paper_reference(dtype), config,
                               world=world).metrics.iae.block_until_ready()
    start = time.perf_counter()
    call()
    first = time.perf_counter() - start
    times = []
    for _ in range(3):
      start = time.perf_counter()
      call()
      times.append(time.perf_counter() - start)
    run = float(np.median(times))
    row = dict(world=name, batch=args.batch, device=jax.devices()[0].device_kind,
               first_call_s=first, run_s=run,
               robot_steps_per_s=args.batch * config.num_steps / run)
    rows.append(row)
    print(json.dumps(row), flush=True)
    if args.out:
      with open(args.out, "a") as f:
        f.write(json.dumps(row) + "\n")
  ideal = rows[0]["robot_steps_per_s"]
  print("| world | first call [s] | run [s] | robot-steps/s | vs ideal |")
  print("|---|---|---|---|---|")
  for r in rows:
    print(f"| {r['world']} | {r['first_call_s']:.1f} | {r['run_s']:.3f} | "
          f"{r['robot_steps_per_s']:.3g} | {r['robot_steps_per_s'] / ideal:.2f} |")


if __name__ == "__main__":
  main()

"""CPU peer: the paper's closed loop stepped serially in Python with Pinocchio.

What a user would otherwise write on a CPU: ``pin.crba`` and
``pin.nonLinearEffects`` for the ASMC law, ``pin.aba`` in RK4 for the plant
(``peers.pinocchio_loop``). Reports robot-steps/s of the loop, checks its IAE
against ``asmc_jax.engines.xla`` (float64) and, with ``--compare``, times the
library's batched rollout on the same machine for the ratio.

  python benchmarks/pinocchio_loop.py --steps 2000 --compare 256
  python benchmarks/pinocchio_loop.py --steps 1000 --impls rollout fused \
      --dtypes float32 float64 --cpu-devices 2
"""

import argparse
import sys
import time

import jax
import numpy as np

import common
import peers
import rollout_throughput


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--steps", type=int, default=4000, help="control samples (4000 = 4 s)")
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--compare", type=int, nargs="*", default=[256],
                      help="batch sizes of the library rollout to time beside it")
  parser.add_argument("--impls", nargs="+", default=["rollout"], choices=("rollout", "fused"),
                      help="library paths to time beside it (see rollout_throughput.py)")
  parser.add_argument("--dtypes", nargs="+", default=["float64"],
                      choices=("float32", "float64"), help="dtypes of the library paths")
  parser.add_argument("--cpu-devices", type=int, default=1,
                      help="JAX devices the CPU is split into for the library paths")
  parser.add_argument("--out-dir", default=None)
  args = parser.parse_args(argv)
  jax.config.update("jax_enable_x64", True)
  jax.config.update("jax_num_cpu_devices", args.cpu_devices)
  info = common.device_info()
  inputs = common.paper_batch(1, "float64")
  plant, model, gains, fault, reference = jax.tree.map(lambda x: x[0], inputs)
  times = []
  for _ in range(args.repeats):
    start = time.perf_counter()
    iae, psi_hat = peers.pinocchio_loop(plant, model, gains, fault.phi, reference,
                                        args.steps)
    times.append(time.perf_counter() - start)
  loop_s = float(np.median(times))
  config = common.paper_config(horizon=args.steps * 1e-3)
  check = common.batched_rollout(config)(*inputs)
  rows = [dict(impl="pinocchio loop", dtype="float64", batch=1, devices=1, steps=args.steps,
               run_s=loop_s, robot_steps_per_s=args.steps / loop_s,
               iae_vs_rollout=float(np.max(np.abs(iae - np.asarray(check.iae[0])))),
               x_pinocchio=1.0)]
  for dtype in args.dtypes:
    for impl in args.impls:
      for batch in args.compare:
        row = rollout_throughput.run_case(impl, dtype, batch, config.horizon, args.repeats, {})
        row["x_pinocchio"] = row["robot_steps_per_s"] / rows[0]["robot_steps_per_s"]
        rows.append(row)
  columns = ["impl", "dtype", "batch", "devices", "steps", "compile_s", "run_s", "robot_steps_per_s",
             "x_pinocchio", "iae_vs_rollout"]
  notes = ("ASMC, RK4 at 1 ms, sat, case-2 fault, one +-10 % plant. The Pinocchio loop is "
           f"serial Python (pin {_pin_version()}); iae_vs_rollout is its max IAE difference "
           "from asmc_jax.engines.xla [rad s].")
  common.write_results("pinocchio_loop", "CPU peer: Pinocchio serial loop", info, rows,
                       columns, out_dir=args.out_dir, notes=notes)
  return 0


def _pin_version() -> str:
  import pinocchio as pin  # pylint: disable=import-outside-toplevel
  return pin.__version__


if __name__ == "__main__":
  sys.exit(main())

"""CPU peer: the paper's closed loop stepped serially in Python with Pinocchio.

What a user would otherwise write on a CPU: ``pin.crba`` and
``pin.nonLinearEffects`` for the ASMC law, ``pin.aba`` in RK4 for the plant
(``peers.pinocchio_loop``). Reports robot-steps/s of the loop, checks its IAE
against ``asmc_jax.rollout`` (float64) and, with ``--compare``, times the
library's batched rollout on the same machine for the ratio.

  python benchmarks/pinocchio_loop.py --steps 2000 --compare 256
"""

import argparse
import sys
import time

import jax
import numpy as np

import common
import peers


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--steps", type=int, default=4000, help="control samples (4000 = 4 s)")
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--compare", type=int, nargs="*", default=[256],
                      help="batch sizes of the library rollout to time beside it")
  parser.add_argument("--out-dir", default=None)
  args = parser.parse_args(argv)
  jax.config.update("jax_enable_x64", True)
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
  rows = [dict(impl="pinocchio loop", dtype="float64", batch=1, steps=args.steps,
               run_s=loop_s, robot_steps_per_s=args.steps / loop_s,
               iae_vs_rollout=float(np.max(np.abs(iae - np.asarray(check.iae[0])))),
               x_pinocchio=1.0)]
  for batch in args.compare:
    batch_inputs = common.paper_batch(batch, "float64")
    compiled, lower_s, compile_s = common.compile_timed(common.batched_rollout(config),
                                                        *batch_inputs)
    timing = common.time_median(compiled, *batch_inputs, repeats=args.repeats)
    rate = batch * config.num_steps / timing["median_s"]
    rows.append(dict(impl="asmc_jax rollout", dtype="float64", batch=batch,
                     steps=config.num_steps, run_s=timing["median_s"],
                     compile_s=lower_s + compile_s, robot_steps_per_s=rate,
                     x_pinocchio=rate / rows[0]["robot_steps_per_s"]))
  columns = ["impl", "dtype", "batch", "steps", "compile_s", "run_s", "robot_steps_per_s",
             "x_pinocchio", "iae_vs_rollout"]
  notes = ("ASMC, RK4 at 1 ms, sat, case-2 fault, one +-10 % plant. The Pinocchio loop is "
           f"serial Python (pin {_pin_version()}); iae_vs_rollout is its max IAE difference "
           "from asmc_jax.rollout [rad s].")
  common.write_results("pinocchio_loop", "CPU peer: Pinocchio serial loop", info, rows,
                       columns, out_dir=args.out_dir, notes=notes)
  return 0


def _pin_version() -> str:
  import pinocchio as pin  # pylint: disable=import-outside-toplevel
  return pin.__version__


if __name__ == "__main__":
  sys.exit(main())

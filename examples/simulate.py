"""Library use: SMC and ASMC on the IRB 120 under a torque fault, in one batched call.

  python examples/simulate.py [--horizon 2.0]

Builds the robot, a plant 10% heavier than the controller's model, the paper's
gains and reference, and a fault that leaves half the torque on joints 1 and 4
from t = 0.5 s; prints max |e| per joint for t >= 1 s.
"""

import argparse

import asmc_jax as aj

aj.configure()  # the persistent compilation cache: a second run skips compiling

import jax  # pylint: disable=wrong-import-position
import jax.numpy as jnp  # pylint: disable=wrong-import-position
import numpy as np  # pylint: disable=wrong-import-position


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--horizon", type=float, default=2.0, help="simulated time [s]")
  args = parser.parse_args()

  model = aj.irb120()  # the controller's nominal model
  plant = aj.scale_parameters(model, 1.1)  # masses, centroids, inertias x 1.1
  reference = aj.paper_reference()
  fault = aj.pdt([0.5, 1.0, 1.0, 0.5, 1.0, 1.0], onset=0.5)
  # One leading batch axis on the gains: row 0 SMC, row 1 ASMC.
  gains = jax.tree.map(lambda *g: jnp.stack(g), aj.smc_gains(), aj.asmc_gains())
  config = aj.RolloutConfig(horizon=args.horizon, transient=1.0, record_every=0)

  result = aj.simulate(plant, model, gains, fault, reference, config)
  errors = np.asarray(result.metrics.max_abs_error)  # (2, 6) [rad]
  print(f"max |e| for t >= {config.transient} s [mrad], phi = {np.asarray(fault.phi)}:")
  for name, row in zip(("SMC", "ASMC"), errors):
    print(f"  {name:>4}: " + "  ".join(f"{1e3 * e:7.2f}" for e in row))


if __name__ == "__main__":
  main()

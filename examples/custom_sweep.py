"""A custom sweep: SMC vs ASMC over a uniform degradation of every actuator.

  python examples/custom_sweep.py [--out results/uniform_phi.zarr] [--levels 6]

The spec is a dict with the tables of the TOML files in ``sweeps/`` (here:
phi from 0.3 to 1 on all joints, the paper's 10% plant error); with ``--out``
the results go to a zarr store, which a rerun resumes. Prints the summary.
"""

import argparse

import asmc_jax as aj

aj.configure(cpu_devices="auto")  # compilation cache; one JAX device per CPU core

from asmc_jax import sweep  # pylint: disable=wrong-import-position


def spec(levels: int, horizon: float) -> dict:
  """The sweep, as ``asmc sweep`` would read it from TOML."""
  return {
      "name": "uniform_phi",
      "description": "the same phi on every actuator, SMC vs ASMC",
      "simulation": {"horizon": horizon, "transient": 1.0, "dtype": "float32"},
      "controllers": {"names": ["smc", "asmc"]},
      "phi": {"mode": "uniform", "levels": {"start": 0.3, "stop": 1.0, "num": levels}},
      "parameter_error": {"mode": "scale", "levels": [0.1]},
      "run": {"batch_size": 2 * levels},
  }


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", default=None, help="zarr folder (default: in memory)")
  parser.add_argument("--levels", type=int, default=6, help="phi levels from 0.3 to 1")
  parser.add_argument("--horizon", type=float, default=1.5, help="simulated time [s]")
  args = parser.parse_args()

  ds = aj.run_sweep(spec(args.levels, args.horizon), out=args.out)
  print(sweep.format_summary(ds, aj.summarize_sweep(ds)))
  worst = ds["max_abs_error"].max("joint")
  print(worst.to_pandas().to_string(float_format=lambda v: f"{v:.4f}"))
  if args.out:
    print(f"results: {args.out} (examples/plot_results.py {args.out} draws them)")


if __name__ == "__main__":
  main()

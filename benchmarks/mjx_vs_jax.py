"""Closed-loop throughput: the MJX plant against the pure-JAX plant.

Same batch, same device, same rollout (ASMC, case 2 fault, paper reference,
RK4 at 1 ms, metrics only): the plants differ only in how eq. (1) is
evaluated. Each batch element is the nominal controller on a plant with an
independent +-10% error in masses, centroids and inertias. The MJX batch is one
``mjx.Model`` batched in its parameter fields (``mjx_plant.put_robots``) and
vmapped with that ``in_axes`` pytree.

Reports compile time (lower + compile) and robot-steps per second after
compilation (best of ``--repeats``), prints a table and writes
``benchmarks/results/mjx_vs_jax_<device>.json``.

  python benchmarks/mjx_vs_jax.py --batch 2 --steps 200 --dtype float64
"""

import argparse
import json
import pathlib
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

BACKENDS = ("jax", "mjx")
RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def device_name() -> str:
  """A file-name slug of the default device, e.g. ``cpu`` or ``nvidia-h100-80gb-hbm3``."""
  device = jax.devices()[0]
  kind = device.device_kind if device.platform != "cpu" else "cpu"
  return re.sub(r"[^a-z0-9]+", "-", kind.lower()).strip("-")


def setup(batch: int, dtype, seed: int = 0):
  """Controller model, per-sample plants, gains, fault and reference."""
  import asmc_jax as aj  # pylint: disable=import-outside-toplevel
  nominal = aj.irb120(dtype)
  plants = aj.random_parameter_errors(jax.random.PRNGKey(seed), nominal, 0.1, batch)
  fault = aj.pdt(aj.PAPER_CASES["case2"], dtype=dtype)
  return nominal, plants, aj.asmc_gains(dtype=dtype), fault, aj.paper_reference(dtype)


def make_rollout(backend: str, steps: int, plants):
  """``(run, plant_params)``: a jitted batched rollout and its plant argument."""
  import asmc_jax as aj  # pylint: disable=import-outside-toplevel
  from asmc_jax.plants import mjx as mjx_plant  # pylint: disable=import-outside-toplevel
  dt = 1e-3
  config = aj.RolloutConfig(plant=backend, dt=dt, horizon=steps * dt,
                            record_every=0, transient=0.0)
  if backend == "mjx":
    params, plant_axes = mjx_plant.put_robots(plants)
  else:
    params, plant_axes = plants, 0

  def run(params, model, gains, fault, reference):
    one = lambda p: aj.rollout(p, model, gains, fault, reference, config).metrics
    return jax.vmap(one, in_axes=(plant_axes,))(params)

  return jax.jit(run), params


def benchmark(backend: str, batch: int, steps: int, dtype, repeats: int = 3,
              seed: int = 0) -> dict:
  """Compile time and throughput of one backend; returns a JSON-ready row."""
  model, plants, gains, fault, reference = setup(batch, dtype, seed)
  run, params = make_rollout(backend, steps, plants)
  args = (params, model, gains, fault, reference)
  start = time.perf_counter()
  compiled = run.lower(*args).compile()
  compile_s = time.perf_counter() - start
  metrics = jax.block_until_ready(compiled(*args))
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    times.append(time.perf_counter() - start)
  run_s = min(times)
  return dict(backend=backend, batch=batch, steps=steps,
              dtype=jnp.dtype(dtype).name, device=str(jax.devices()[0].device_kind),
              compile_s=compile_s, run_s=run_s,
              robot_steps_per_s=batch * steps / run_s,
              rms_error=np.asarray(metrics.rms_error).tolist(),
              diverged=int(np.asarray(metrics.diverged).sum()))


def _table(rows) -> str:
  head = f"{'plant':<6}{'batch':>7}{'steps':>7}{'dtype':>9}{'compile s':>11}{'run s':>10}{'robot-steps/s':>15}"
  lines = [head, "-" * len(head)]
  for r in rows:
    lines.append(f"{r['backend']:<6}{r['batch']:>7}{r['steps']:>7}{r['dtype']:>9}"
                 f"{r['compile_s']:>11.2f}{r['run_s']:>10.4f}{r['robot_steps_per_s']:>15.4g}")
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch", type=int, default=2)
  parser.add_argument("--steps", type=int, default=200)
  parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--backends", nargs="+", choices=BACKENDS, default=list(BACKENDS))
  parser.add_argument("--out", type=pathlib.Path, default=None,
                      help="JSON path (default benchmarks/results/mjx_vs_jax_<device>.json)")
  args = parser.parse_args(argv)
  if args.batch < 1 or args.steps < 1 or args.repeats < 1:
    parser.error("--batch, --steps and --repeats must be >= 1")
  jax.config.update("jax_enable_x64", args.dtype == "float64")
  dtype = jnp.dtype(args.dtype)

  rows = [benchmark(b, args.batch, args.steps, dtype, args.repeats) for b in args.backends]
  print(f"device: {rows[0]['device']}")
  print(_table(rows))
  by_backend = {r["backend"]: r for r in rows}
  summary = {}
  if set(BACKENDS) <= by_backend.keys():
    summary["mjx_over_jax_throughput"] = (by_backend["mjx"]["robot_steps_per_s"]
                                          / by_backend["jax"]["robot_steps_per_s"])
    summary["max_abs_rms_error_difference"] = float(np.max(np.abs(
        np.subtract(by_backend["mjx"]["rms_error"], by_backend["jax"]["rms_error"]))))
    print(f"MJX / JAX throughput: {summary['mjx_over_jax_throughput']:.3g}; "
          f"max |rms_error(mjx) - rms_error(jax)|: {summary['max_abs_rms_error_difference']:.3g} rad")

  out = args.out or RESULTS / f"mjx_vs_jax_{device_name()}.json"
  out.parent.mkdir(parents=True, exist_ok=True)
  out.write_text(json.dumps(dict(rows=rows, summary=summary), indent=2) + "\n")
  print(f"wrote {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())

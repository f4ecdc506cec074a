"""Gain sets on a held-out Monte-Carlo in the ideal world and in realistic ones.

For the paper's ASMC gains and each given gains file, runs N held-out scenarios of the
paper's loop (phi ~ U[0.3, 1]^6 from t = 0, each link's mass, centroid and inertia x
U[0.9, 1.1], 4 s, RK4 at 1 ms, the XLA engine) in each world:

- ``ideal``: the paper's loop;
- ``limited_noisy``: 150 N m on every joint, 10 µrad Gaussian noise on q, q' by backward
  difference at 1 kHz, no delay;
- ``realistic``: the same and one control period of measurement delay
  (``aj.realistic_world``);
- ``harsh``: the same with noise x 10 and a 100 N m limit (outside what a tuner trained
  on ``realistic`` saw).

Per (world, gains): the share of rollouts within +-5 mrad on every joint after the 1 s
transient, the median, p95 and worst of the worst joint's max |e|, the peak |tau| of the
drive, the median chattering sum_j TV(tau_j) (whole horizon and t >= 1 s), the time
saturated (the share of rollouts whose drive ever clips, and the median over rollouts of
the most saturated joint's time at its limit), diverged.
Each row is appended to ``<out>/world_robustness.jsonl`` as it finishes (a rerun skips
rows already there) and the table is printed and written to ``world_robustness.md``.

  python benchmarks/world_robustness.py --out runs/world --size 1000 \
      cmaes=benchmarks/results/tune_gpu_h100_2026-12-21/cmaes/gains.json
"""

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import asmc_jax as aj

BAND = 5e-3  # [rad]
WORLDS = {
    "ideal": None,
    "limited_noisy": dict(torque_limit=150.0, noise_std=1e-5, velocity="difference"),
    "realistic": dict(torque_limit=150.0, noise_std=1e-5, velocity="difference",
                      measurement_delay=1),
    "harsh": dict(torque_limit=100.0, noise_std=1e-4, velocity="difference",
                  measurement_delay=1),
}


def scenarios(size: int, seed: int, dtype):
  """(plants, faults) of ``size`` held-out scenarios (independent of the batch size)."""
  key_phi, key_plant = jax.random.split(jax.random.key(seed))
  phi = jax.random.uniform(key_phi, (size, 6), dtype, 0.3, 1.0)
  plants = aj.random_parameter_errors(key_plant, aj.irb120(dtype), 0.1, size)
  return plants, aj.Fault(phi, jnp.zeros(size, dtype))


def run(gains, world, plants, faults, batch: int, dtype) -> dict:
  model = aj.irb120(dtype)
  config = aj.RolloutConfig(horizon=4.0, transient=1.0, record_every=0)
  world = None if world is None else aj.World(**world, seed=0)
  size = faults.phi.shape[0]
  parts = []
  start = time.perf_counter()
  for lo in range(0, size, batch):
    rows = slice(lo, min(lo + batch, size))
    part_world = None if world is None else world.replace(
        rollout=jnp.arange(rows.start, rows.stop, dtype=jnp.uint32))
    metrics = aj.simulate(jax.tree.map(lambda x: x[rows], plants), model, gains,
                          jax.tree.map(lambda x: x[rows], faults), aj.paper_reference(dtype),
                          config, world=part_world).metrics
    parts.append(jax.tree.map(np.asarray, metrics))
  seconds = time.perf_counter() - start
  m = jax.tree.map(lambda *x: np.concatenate(x), *parts)
  worst = m.max_abs_error.max(axis=1)
  ok = ~m.diverged
  return dict(
      rollouts=size, seconds=seconds,
      share_within=float(np.mean(ok & (worst < BAND))),
      median_max_error=float(np.median(worst[ok])) if ok.any() else float("nan"),
      p95_max_error=float(np.percentile(worst[ok], 95)) if ok.any() else float("nan"),
      worst_max_error=float(worst[ok].max()) if ok.any() else float("nan"),
      peak_tau=float(m.max_abs_tau[ok].max()) if ok.any() else float("nan"),
      median_tv=float(np.median(m.tau_variation[ok].sum(axis=1))) if ok.any() else float("nan"),
      median_steady_tv=float(np.median(m.steady_tau_variation[ok].sum(axis=1)))
      if ok.any() else float("nan"),
      share_saturating=float(np.mean(m.time_saturated[ok].max(axis=1) > 0))
      if ok.any() else float("nan"),
      median_time_saturated=float(np.median(m.time_saturated[ok].max(axis=1)))
      if ok.any() else float("nan"),
      diverged=int((~ok).sum()))


def table(rows: list) -> str:
  head = ("| world | gains | within ±5 mrad | max\\|e\\| median / p95 / worst [mrad] | "
          "peak \\|τ\\| [N m] | TV(τ) median, all / t ≥ 1 s [N m] | saturating, "
          "time saturated median [s] | diverged |")
  lines = [head, "|---|---|---|---|---|---|---|---|"]
  for r in rows:
    saturation = (f"{100 * r['share_saturating']:.1f}%, {r['median_time_saturated']:.3g}"
                  if "share_saturating" in r else "-")
    lines.append(f"| {r['world']} | {r['gains']} | {100 * r['share_within']:.1f}% | "
                 f"{1e3 * r['median_max_error']:.2f} / {1e3 * r['p95_max_error']:.2f} / "
                 f"{1e3 * r['worst_max_error']:.2f} | {r['peak_tau']:.0f} | "
                 f"{r['median_tv']:.3g} / {r['median_steady_tv']:.3g} | {saturation} | "
                 f"{r['diverged']} |")
  return "\n".join(lines)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("gains", nargs="*", help="NAME=PATH of a gains file (asmc entry)")
  parser.add_argument("--out", required=True)
  parser.add_argument("--size", type=int, default=1000)
  parser.add_argument("--batch", type=int, default=1000)
  parser.add_argument("--seed", type=int, default=2026)
  parser.add_argument("--dtype", default="float64", choices=("float32", "float64"))
  parser.add_argument("--worlds", nargs="+", default=list(WORLDS), choices=list(WORLDS))
  args = parser.parse_args(argv)
  if args.dtype == "float64":
    jax.config.update("jax_enable_x64", True)
  dtype = jnp.dtype(args.dtype)
  gain_sets = {"paper": aj.asmc_gains(dtype=dtype)}
  for item in args.gains:
    name, path = item.split("=", 1)
    gain_sets[name] = aj.load_gains(path, dtype=dtype)["asmc"]
  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  log = out / "world_robustness.jsonl"
  rows = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
  done = {(r["world"], r["gains"], r["rollouts"]) for r in rows}
  plants, faults = scenarios(args.size, args.seed, dtype)
  for world in args.worlds:
    for name, gains in gain_sets.items():
      if (world, name, args.size) in done:
        continue
      row = dict(world=world, gains=name, device=jax.devices()[0].device_kind,
                 dtype=args.dtype, **run(gains, WORLDS[world], plants, faults, args.batch,
                                         dtype))
      rows.append(row)
      with log.open("a") as f:
        f.write(json.dumps(row) + "\n")
      print(json.dumps(row), flush=True)
  text = table([r for r in rows if r["rollouts"] == args.size])
  (out / "world_robustness.md").write_text(text + "\n")
  print(text)


if __name__ == "__main__":
  main()

"""Compile times of the rollout and its gradient, and the wall time of ``asmc paper``.

* rollout: lower + compile of ``jit(vmap(rollout))`` for the paper's scenario
  (metrics only), no persistent cache;
* gradient: lower + compile of ``value_and_grad`` of a tuning-like loss (mean
  IAE over the batch) with respect to the gains, with and without
  ``checkpoint_every``;
* ``asmc paper --out DIR``: cold (empty ``ASMC_CACHE_DIR``, compile included)
  and warm (second run, compiled programs from the persistent cache), as a
  user runs it, in a fresh process each.

  python benchmarks/compile_time.py --dtypes float32 --paper
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp

import common
import asmc_jax as aj


def _loss(config):
  def loss(gains, plant, model, fault, reference):
    metrics = jax.vmap(lambda p, m, g, f, r: aj.rollout(p, m, g, f, r, config).metrics,
                       in_axes=(0, 0, None, 0, 0))(plant, model, gains, fault, reference)
    return jnp.mean(metrics.iae)
  return jax.jit(jax.value_and_grad(loss))


def compile_rows(dtype: str, batch: int, checkpoint_every: int) -> list[dict]:
  rows = []
  inputs = common.paper_batch(batch, dtype)
  config = common.paper_config()
  _, lower_s, compile_s = common.compile_timed(common.batched_rollout(config), *inputs)
  rows.append(dict(what="rollout", dtype=dtype, batch=batch, lower_s=lower_s,
                   compile_s=compile_s, total_s=lower_s + compile_s))
  plant, model, gains, fault, reference = inputs
  unbatched_gains = jax.tree.map(lambda x: x[0], gains)
  for every in (0, checkpoint_every):
    grad_config = common.paper_config(checkpoint_every=every)
    _, lower_s, compile_s = common.compile_timed(
        _loss(grad_config), unbatched_gains, plant, model, fault, reference)
    rows.append(dict(what=f"value_and_grad (checkpoint_every={every})", dtype=dtype,
                     batch=batch, lower_s=lower_s, compile_s=compile_s,
                     total_s=lower_s + compile_s))
  return rows


def paper_rows(dtype: str) -> list[dict]:
  rows = []
  with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
    env = dict(os.environ, ASMC_CACHE_DIR=cache)
    for label in ("cold", "warm"):
      start = time.perf_counter()
      proc = subprocess.run([sys.executable, "-m", "asmc_jax.cli.main", "paper", "--out", out,
                             "--dtype", dtype], env=env, capture_output=True, text=True,
                            check=False)
      wall = time.perf_counter() - start
      rows.append(dict(what=f"asmc paper ({label})", dtype=dtype, batch=6, total_s=wall,
                       status="ok" if proc.returncode == 0 else
                       "failed: " + (proc.stderr.strip().splitlines() or ["?"])[-1][:120]))
  return rows


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--dtypes", nargs="+", default=["float32"],
                      choices=("float32", "float64"))
  parser.add_argument("--batch", type=int, default=256)
  parser.add_argument("--checkpoint-every", type=int, default=100)
  parser.add_argument("--paper", action="store_true", help="also time `asmc paper` cold/warm")
  parser.add_argument("--no-compile", action="store_true", help="skip the compile timings")
  parser.add_argument("--out-dir", default=None)
  args = parser.parse_args(argv)
  common.enable_x64_if_needed(args.dtypes)
  info = common.device_info()
  rows = []
  for dtype in args.dtypes:
    if not args.no_compile:
      rows.extend(compile_rows(dtype, args.batch, args.checkpoint_every))
    if args.paper:
      rows.extend(paper_rows(dtype))
    for row in rows:
      print(row, flush=True)
  columns = ["what", "dtype", "batch", "lower_s", "compile_s", "total_s", "status"]
  notes = ("Rollout: the paper's scenario (4 s, RK4, 1 ms, metrics only). Gradient: "
           "value_and_grad of the batch-mean IAE w.r.t. shared gains. asmc paper: wall time "
           "of the whole command in a fresh process (imports, compile or cache load, 6 "
           "rollouts with recorded series, figures).")
  common.write_results("compile_time", "Compile and command wall times", info, rows, columns,
                       out_dir=args.out_dir, notes=notes)
  return 0


if __name__ == "__main__":
  sys.exit(main())

"""A sweep of 10^7 rollouts into a zarr store on one GPU: throughput, memory, kill and resume.

The Monte-Carlo study of ``sweeps/monte_carlo.toml`` made large: ``--samples``
random phi ~ U[0.3, 1]^6, each on every one of ``--draws`` plants with their own
+-10% error in every mass, centroid and inertia, for SMC and ASMC
(2 x draws x samples rollouts; 10^7 by default), 4 s at 1 ms, float32, the
fused engine, metrics only. The input tables are small (samples + draws rows),
so the host memory measured is the streaming's, not the inputs'. Rows, each written (JSON lines) as it finishes:

* ``engine``: the sweep's compiled chunk function alone, ``--engine-chunks``
  chunks dispatched back to back (no store): the rate the store must keep up with.
* ``sweep``: ``asmc sweep`` into a new store, a fresh process (the persistent
  compilation cache warm from the ``engine`` row): rollouts/s, the process's
  peak host memory (``ru_maxrss``) and device memory (``peak_bytes_in_use``),
  the store's size on disk.
* ``killed``: the same command into a second store, killed with SIGKILL once
  ``--kill-at`` of its chunks are committed; ``resumed``: the same command
  again, its start-up (``wall - run_s``: imports, the store's checks, the
  cached executable) and total time; then every chunk's commit record of the
  resumed store must equal the uninterrupted store's (bitwise equal results).
* ``load``: ``load_results`` of the finished store (manifest, checksums, values).

  python benchmarks/sweep_scale.py --samples 5000 --draws 1000 --work /tmp/scale --out rows.jsonl
"""

import argparse
import json
import os
import pathlib
import resource
import signal
import subprocess
import sys
import time

SPEC = """name = "monte_carlo_scale"
description = "{n} rollouts: random phi in U[0.3, 1]^6 with +-10% random plant errors, SMC vs ASMC"

[simulation]
horizon = {horizon}
dt = 0.001
transient = {transient}
dtype = "float32"
switching = "sat"
integrator = "rk4"
plant = "jax"

[controllers]
names = ["smc", "asmc"]

[phi]
mode = "random"
samples = {samples}
low = 0.3
high = 1.0
seed = 0

[parameter_error]
mode = "random"
levels = [0.1]
fields = ["mass", "com", "inertia"]
draws = {draws}
seed = 0

[run]
batch_size = {batch}
engine = "fused"

[summary]
tolerance = 0.005
"""


ROWS = []


def _emit(out, row: dict) -> None:
  ROWS.append(row)
  print(json.dumps(row), flush=True)
  if out:
    with open(out, "a", encoding="utf-8") as f:
      f.write(json.dumps(row) + "\n")


def _du(path: pathlib.Path) -> int:
  return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def child(spec: str, store: str, summary: str, stats: str) -> int:
  """One ``asmc sweep`` run in this process; writes its memory high-water marks."""
  from asmc_jax.cli.main import main  # pylint: disable=import-outside-toplevel
  code = main(["sweep", spec, "--out", store, "--no-progress", "--summary-json", summary])
  import jax  # pylint: disable=import-outside-toplevel
  device = jax.local_devices()[0]
  peak = (device.memory_stats() or {}).get("peak_bytes_in_use")
  pathlib.Path(stats).write_text(json.dumps(
      {"host_peak_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
       "device_peak_bytes": peak, "device": device.device_kind}))
  return code


def _start(work: pathlib.Path, name: str) -> tuple[subprocess.Popen, float]:
  cmd = [sys.executable, __file__, "--child", str(work / "spec.toml"), str(work / name),
         str(work / f"{name}.summary.json"), str(work / f"{name}.stats.json")]
  repo = str(pathlib.Path(__file__).resolve().parents[1])
  env = dict(os.environ, PYTHONPATH=os.pathsep.join(
      p for p in (repo, *os.environ.get("PYTHONPATH", "").split(os.pathsep)) if p))
  env["PYTHONPATH"] = os.pathsep.join(os.path.abspath(p) for p in env["PYTHONPATH"].split(os.pathsep))
  env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"  # this process holds the GPU too
  return subprocess.Popen(cmd, cwd=work, env=env), time.perf_counter()


def _finished(work: pathlib.Path, name: str, proc, started: float) -> dict:
  code = proc.wait()
  wall = time.perf_counter() - started
  if code != 0:
    raise SystemExit(f"{name}: asmc sweep exited {code}")
  summary = json.loads((work / f"{name}.summary.json").read_text())["throughput"]
  stats = json.loads((work / f"{name}.stats.json").read_text())
  return {"wall_s": wall, "startup_s": wall - summary["run_s"], **summary, **stats}


def _records(store: pathlib.Path) -> dict:
  folder = store / ".asmc" / "commits"
  return {p.name: json.loads(p.read_text())["checksums"] for p in folder.glob("*.json")}


def engine_row(work: pathlib.Path, chunks: int) -> dict:
  """The sweep's chunk function on ``chunks`` chunks, dispatched back to back."""
  # pylint: disable=import-outside-toplevel
  from asmc_jax.cli.main import configure_runtime
  configure_runtime(None)  # the persistent cache the sweep processes share
  import jax
  from jax.sharding import NamedSharding, PartitionSpec as P
  from asmc_jax import sweep
  from asmc_jax.engines import table as engine_table
  from asmc_jax.engines.devices import BATCH_AXIS, local_mesh
  from asmc_jax.sweep.plan import expand
  from asmc_jax.sweep.run import RUNNERS, chunk_inputs, padded_batch

  spec = sweep.load_spec(str(work / "spec.toml"))
  plan = expand(spec)
  mesh = local_mesh()
  grid = plan.grid(spec.batch_size)
  padded = padded_batch(grid.max_rollouts, mesh.size)
  engine = engine_table.resolve(plan.spec.engine, plant=plan.config.plant,
                                record_every=plan.config.record_every,
                                reference=plan.reference, batch=padded, world=plan.world,
                                fault=plan.example_fault)
  fn = RUNNERS[engine](plan.config, mesh)
  batch, rep = NamedSharding(mesh, P(BATCH_AXIS)), NamedSharding(mesh, P())
  shared = [jax.device_put(x, rep) for x in (plan.model, plan.reference, plan.q0)]
  inputs = [jax.device_put(chunk_inputs(plan, i, spec.batch_size, padded)[2], batch)
            for i in range(min(chunks, grid.num_chunks))]

  def call(x):
    plant, gains, fault, world, rows = x
    model, reference, q0 = shared
    return fn(plant, model, gains, fault, reference, q0, world, rows)

  t0 = time.perf_counter()
  jax.block_until_ready(call(inputs[0]))
  first = time.perf_counter() - t0
  t0 = time.perf_counter()
  results = [call(x) for x in inputs]
  jax.block_until_ready(results)
  run = time.perf_counter() - t0
  rollouts = len(inputs) * grid.max_rollouts
  return {"row": "engine", "engine": engine, "chunks": len(inputs), "batch_size": spec.batch_size,
          "first_call_s": first, "run_s": run, "rollouts_per_s": rollouts / run,
          "robot_steps_per_s": rollouts * plan.num_steps / run,
          "device": jax.local_devices()[0].device_kind}


def _table(rows: list) -> str:
  keys = ("row", "wall_s", "startup_s", "run_s", "rollouts_per_s", "robot_steps_per_s",
          "share_of_engine", "host_peak_bytes", "device_peak_bytes", "store_bytes",
          "chunks_committed", "identical_to_uninterrupted", "load_s")
  keys = [k for k in keys if any(k in r for r in rows)]
  fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)
  lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
  lines += ["| " + " | ".join(fmt(r.get(k, "")) for k in keys) + " |" for r in rows]
  return "\n".join(lines)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--samples", type=int, default=5000)
  parser.add_argument("--draws", type=int, default=1000)
  parser.add_argument("--batch-size", type=int, default=262_144)
  parser.add_argument("--horizon", type=float, default=4.0)
  parser.add_argument("--engine-chunks", type=int, default=8)
  parser.add_argument("--kill-at", type=float, default=0.4)
  parser.add_argument("--work", default="/tmp/sweep_scale")
  parser.add_argument("--out", default=None, help="JSON lines, one row each as it finishes")
  parser.add_argument("--child", nargs=4, default=None, help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if args.child:
    raise SystemExit(child(*args.child))

  work = pathlib.Path(args.work)
  work.mkdir(parents=True, exist_ok=True)
  os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # leave the GPU to the runs
  os.environ.setdefault("ASMC_CACHE_DIR", str(work / "cache"))
  (work / "spec.toml").write_text(SPEC.format(n=2 * args.samples * args.draws,
                                              samples=args.samples, draws=args.draws,
                                              batch=args.batch_size, horizon=args.horizon,
                                              transient=min(1.0, args.horizon / 2)))
  _emit(args.out, engine := engine_row(work, args.engine_chunks))

  proc, started = _start(work, "a.zarr")
  row = _finished(work, "a.zarr", proc, started)
  row.update(row="sweep", store_bytes=_du(work / "a.zarr"),
             share_of_engine=row["rollouts_per_s"] / engine["rollouts_per_s"])
  _emit(args.out, row)

  from asmc_jax.sweep.store import load_results, store_progress  # pylint: disable=import-outside-toplevel
  proc, started = _start(work, "b.zarr")
  while True:
    time.sleep(0.5)
    if proc.poll() is not None:
      raise SystemExit("the run to kill finished first; lower --kill-at")
    if (work / "b.zarr").exists():
      done = store_progress(work / "b.zarr")
      if done["chunks_committed"] >= args.kill_at * done["num_chunks"]:
        break
  os.kill(proc.pid, signal.SIGKILL)
  proc.wait()
  killed_at = time.perf_counter() - started
  done = store_progress(work / "b.zarr")
  _emit(args.out, {"row": "killed", "after_s": killed_at, **done})

  proc, started = _start(work, "b.zarr")
  row = _finished(work, "b.zarr", proc, started)
  same = _records(work / "a.zarr") == _records(work / "b.zarr")
  row.update(row="resumed", chunks_before=done["chunks_committed"],
             identical_to_uninterrupted=same)
  _emit(args.out, row)

  t0 = time.perf_counter()
  ds = load_results(work / "a.zarr")
  _emit(args.out, {"row": "load", "load_s": time.perf_counter() - t0,
                   "completed": int(ds["completed"].sum()), "bytes_in_memory": int(ds.nbytes)})
  print(_table(ROWS))


if __name__ == "__main__":
  main()

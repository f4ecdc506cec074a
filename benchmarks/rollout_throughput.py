"""Closed-loop rollout throughput: robot-steps per second, after compilation.

The paper's scenario (ASMC, RK4 at 1 ms, 4 s, sat switching, case-2 PDT fault,
metrics only: ``record_every=0``); each batch element is the nominal
controller on its own plant with +-10 % errors in masses, centroids and
inertias. For each implementation, dtype and batch size it reports the
compile time, the median run time of ``--repeats`` runs (after a warm-up,
``jax.block_until_ready``) and robot-steps/s = batch x steps / time:

* ``rollout``: ``jit(vmap(asmc_jax.engines.xla))``, the library's XLA path (what
  ``simulate`` runs);
* ``fused``: ``asmc_jax.engines.fused.engine.simulate_fused``, the whole rollout as one GPU
  kernel (Pallas/Triton), when the platform supports it;
* ``mjx``: the peer a user would otherwise write: MJX for the plant and for
  the controller's model (``peers.mjx_rollout``), same loop, same device;
* ``mjwarp``: the same peer in MuJoCo Warp (``mjwarp_peer.MjwarpLoop``: one
  control sample captured in a CUDA graph; float32 only), run after its check
  against the case study's case 2 (``mjwarp_peer.check_case2``; the run stops
  if it disagrees by more than ``--mjwarp-check-rtol``).

Usage:
  python benchmarks/rollout_throughput.py --impls rollout --batches 1 256 --dtypes float64
  python benchmarks/rollout_throughput.py --impls rollout fused mjx \\
      --batches 1 256 4096 16384 65536 --dtypes float32 float64 --mjx-max-batch 16384
"""

import argparse
import json
import sys
import time
import traceback

import jax
import numpy as np

import common
import asmc_jax as aj
from asmc_jax.engines import devices


def _is_oom(err: Exception) -> bool:
  text = str(err)
  return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


FUSED_OPTIONS = dict(block=32, num_warps=1, stage_form="loop")


def _runner(impl: str, config: aj.RolloutConfig, inputs):
  """(jitted function, its arguments) for one implementation."""
  plant, model, gains, fault, reference = inputs
  if impl == "rollout":
    return common.batched_rollout(config), inputs
  if impl == "fused":
    from asmc_jax.engines.fused import engine as fused  # pylint: disable=import-outside-toplevel
    fn = jax.jit(lambda *a: fused.simulate_fused(*a, config=config, validate=False,
                                                 backend=fused.default_backend(),  # any arm
                                                 **FUSED_OPTIONS).metrics)
    return fn, inputs
  if impl == "mjx":
    import peers  # pylint: disable=import-outside-toplevel
    from asmc_jax.plants import mjx as mjx_plant  # pylint: disable=import-outside-toplevel
    plant_models, axes = mjx_plant.put_robots(plant)
    controller_model = mjx_plant.put_robot(jax.tree.map(lambda x: x[0], model))
    fn = jax.jit(jax.vmap(
        lambda p, g, f, r: peers.mjx_rollout(p, controller_model, g, f, r, config),
        in_axes=(axes, 0, 0, 0)))
    return fn, (plant_models, gains, fault, reference)
  raise ValueError(f"unknown implementation {impl!r}")


def _iae(result) -> np.ndarray:
  iae = result.iae if hasattr(result, "iae") else result[0]
  return np.asarray(iae, np.float64)


def _max_rel_diff(metrics, reference) -> float:
  """Largest relative difference of IAE, max |e| and final psi_hat between two runs."""
  worst = 0.0
  for field in ("iae", "max_abs_error", "final_psi_hat"):
    a = np.asarray(getattr(metrics, field), np.float64)
    b = np.asarray(getattr(reference, field), np.float64)
    worst = max(worst, float(np.max(np.abs(a - b) / (np.abs(b) + 1e-12))))
  return worst


def run_mjwarp(batch: int, horizon: float, repeats: int, references: dict) -> dict:
  """The MJWarp peer's row (float32 only; its own timing loop around CUDA graph replays)."""
  import mjwarp_peer  # pylint: disable=import-outside-toplevel
  row, result = mjwarp_peer.time_loop(batch, horizon, repeats)
  row.update(robot="irb120", status="ok")
  reference = references.get(("irb120", "rollout", "float32", batch, row["steps"]))
  if reference is not None:
    row["rel_diff_vs_rollout"] = _max_rel_diff(result, reference)
  return row


def run_case(impl: str, dtype: str, batch: int, horizon: float, repeats: int,
             references: dict, robot: str = "irb120", psi_max=None) -> dict:
  if impl == "mjwarp":
    if dtype != "float32" or robot != "irb120":
      return dict(robot=robot, impl=impl, dtype=dtype, batch=batch,
                  status="skipped: the MJWarp peer is float32, IRB 120")
    return run_mjwarp(batch, horizon, repeats, references)
  config = common.paper_config(horizon=horizon)
  row = dict(robot=robot, impl=impl, dtype=dtype, batch=batch, steps=config.num_steps)
  if impl == "fused":
    row["impl"] = ("fused (block {block}, {num_warps} warp, {stage_form} RK4)" if
                   jax.default_backend() == "gpu" else
                   "fused (XLA vector form, {stage_form} RK4)").format(**FUSED_OPTIONS)
  inputs = common.paper_batch(batch, dtype, robot=robot, psi_max=psi_max)
  if psi_max is not None:
    row["psi_max"] = psi_max
  try:
    fn, args = _runner(impl, config, inputs)
    mesh = devices.local_mesh()
    sharded = mesh.size > 1 and batch % mesh.size == 0 and impl != "mjx"
    if sharded:
      args = jax.device_put(args, jax.sharding.NamedSharding(
          mesh, jax.sharding.PartitionSpec(devices.BATCH_AXIS)))
    row["devices"] = mesh.size if sharded else 1
    print(f"# {row['impl']} {dtype} batch {batch}: compiling", flush=True)
    compiled, lower_s, compile_s = common.compile_timed(fn, *args)
    row["compile_s"] = lower_s + compile_s
    print(f"# compiled in {row['compile_s']:.1f} s (lowering {lower_s:.1f} s)", flush=True)
    timing = common.time_median(compiled, *args, repeats=repeats)
    row["run_s"] = timing["median_s"]
    row["spread"] = (timing["max_s"] - timing["min_s"]) / timing["median_s"]
    row["robot_steps_per_s"] = batch * config.num_steps / timing["median_s"]
    result = compiled(*args)
    row["iae_mean"] = float(np.mean(_iae(result)))
    if impl in ("rollout", "fused"):
      references[(robot, impl, dtype, batch, config.num_steps)] = result
    row["temp_MB"] = common.compiled_memory(compiled).get("temp_bytes", float("nan")) / 2**20
    if impl in ("rollout", "mjx"):
      import hlo_stats  # pylint: disable=import-outside-toplevel
      stats = hlo_stats.step_stats(compiled.as_text(), config.num_steps)
      row["kernels_per_step"] = stats.get("launches")
    row["status"] = "ok"
  except Exception as err:  # pylint: disable=broad-except
    if not _is_oom(err):
      raise
    row["status"] = "OOM"
  return row


def check_mjwarp(rtol: float, out_dir) -> dict:
  """The MJWarp peer against the case study's case 2 (4 s); raises if it disagrees."""
  import mjwarp_peer  # pylint: disable=import-outside-toplevel
  import warp as wp  # pylint: disable=import-outside-toplevel
  wp.config.log_level = wp.LOG_WARNING
  wp.init()
  check = mjwarp_peer.check_case2(4.0)
  mjwarp_peer.write_check(check, out_dir)
  worst = max(check["rel_diff_max_abs_error_vs_float32"], check["rel_diff_iae_vs_float32"])
  if not worst <= rtol:
    raise SystemExit(f"the MJWarp peer differs from the case study by {worst:.3g} > {rtol}")
  return dict(robot="irb120", impl="mjwarp (case-2 check)", dtype="float32", batch=1,
              steps=4000, status="ok", rel_diff_vs_rollout=worst)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--impls", nargs="+", default=["rollout"],
                      choices=("rollout", "fused", "mjx", "mjwarp"))
  parser.add_argument("--batches", type=int, nargs="+", default=[1, 256])
  parser.add_argument("--rollout-batches", type=int, nargs="+", default=None,
                      help="batches of the XLA rollout (default: --batches)")
  parser.add_argument("--mjx-batches", type=int, nargs="+", default=None,
                      help="batches of the MJX peer (default: --batches up to --mjx-max-batch)")
  parser.add_argument("--dtypes", nargs="+", default=["float32"],
                      choices=("float32", "float64"))
  parser.add_argument("--horizon", type=float, default=4.0, help="[s]; the paper's is 4")
  parser.add_argument("--mjx-horizon", type=float, default=None,
                      help="shorter horizon for the MJX peer (robot-steps/s is per step)")
  parser.add_argument("--mjx-max-batch", type=int, default=16384)
  parser.add_argument("--mjwarp-batches", type=int, nargs="+", default=None,
                      help="batches of the MJWarp peer (default: those of MJX)")
  parser.add_argument("--mjwarp-horizon", type=float, default=None,
                      help="horizon of the MJWarp peer (default: --mjx-horizon, else --horizon)")
  parser.add_argument("--mjwarp-check-rtol", type=float, default=1e-3,
                      help="largest relative difference of the MJWarp peer's case-2 max |e| "
                           "and IAE from the float32 case study before it is timed")
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--rollout-repeats", type=int, default=None,
                      help="timed runs of the XLA rollout and MJX (default: --repeats)")
  parser.add_argument("--fused-block", type=int, default=32, help="rollouts per GPU program")
  parser.add_argument("--fused-warps", type=int, default=1, help="warps per GPU program")
  parser.add_argument("--fused-stage-form", default="loop", choices=("loop", "unrolled"),
                      help="RK4 stages of the fused kernel: a loop or written out")
  parser.add_argument("--cpu-devices", type=int, default=1,
                      help="JAX devices the CPU is split into (the batch is sharded over "
                           "them: one per core uses every core); no effect on a GPU")
  parser.add_argument("--robots", nargs="+", default=["irb120"], choices=common.ROBOTS,
                      help="arms (common.benchmark_robot); ur5e and panda need MuJoCo")
  parser.add_argument("--psi-max", type=float, default=None,
                      help="bound psi_hat (Gains.psi_max, not in the paper; rollout, fused and "
                      "mjx, not the MJWarp peer); default: none")
  parser.add_argument("--out-dir", default=None, help="default: benchmarks/results/")
  parser.add_argument("--name", default="rollout_throughput")
  args = parser.parse_args(argv)
  common.enable_x64_if_needed(args.dtypes)
  jax.config.update("jax_num_cpu_devices", args.cpu_devices)
  FUSED_OPTIONS.update(block=args.fused_block, num_warps=args.fused_warps,
                       stage_form=args.fused_stage_form)
  info = common.device_info()
  rows, references = [], {}
  batches = dict(rollout=args.rollout_batches or args.batches, fused=args.batches,
                 mjx=args.mjx_batches or [b for b in args.batches if b <= args.mjx_max_batch])
  batches["mjwarp"] = args.mjwarp_batches or batches["mjx"]
  if "mjwarp" in args.impls:
    rows.append(check_mjwarp(args.mjwarp_check_rtol, args.out_dir))
  for robot in args.robots:
    for dtype in args.dtypes:
      for impl in args.impls:
        for batch in batches[impl]:
          horizon = args.mjx_horizon if impl == "mjx" and args.mjx_horizon else args.horizon
          if impl == "mjwarp":
            horizon = args.mjwarp_horizon or args.mjx_horizon or args.horizon
          start = time.perf_counter()
          try:
            repeats = args.repeats if impl == "fused" else (args.rollout_repeats or args.repeats)
            row = run_case(impl, dtype, batch, horizon, repeats, references, robot,
                           args.psi_max)
          except Exception as err:  # pylint: disable=broad-except
            traceback.print_exc()
            row = dict(robot=robot, impl=impl, dtype=dtype, batch=batch,
                       status="failed: " + (str(err).splitlines() or ["?"])[0][:200])
          row["wall_s"] = time.perf_counter() - start
          print(json.dumps(row), flush=True)
          rows.append(row)
  # Ratios against the MJX peer and the library path at the same robot, dtype and batch.
  by_key = {(r["robot"], r["impl"].split(" ")[0], r["dtype"], r["batch"]): r for r in rows
            if r.get("status") == "ok" and "robot_steps_per_s" in r}
  for row in rows:
    key = (row["robot"], row["dtype"], row["batch"], row.get("steps"))
    result = references.get((key[0], "fused") + key[1:])
    reference = references.get((key[0], "rollout") + key[1:])
    if row["impl"].startswith("fused") and result is not None and reference is not None:
      row["rel_diff_vs_rollout"] = _max_rel_diff(result, reference)
    if "robot_steps_per_s" not in row:
      continue
    mjx = by_key.get((row["robot"], "mjx", row["dtype"], row["batch"]))
    if mjx and row.get("status") == "ok":
      row["x_mjx"] = row["robot_steps_per_s"] / mjx["robot_steps_per_s"]
    xla = by_key.get((row["robot"], "rollout", row["dtype"], row["batch"]))
    if xla and row.get("status") == "ok":
      row["x_rollout"] = row["robot_steps_per_s"] / xla["robot_steps_per_s"]
  columns = ["robot", "impl", "dtype", "batch", "devices", "steps", "status", "compile_s", "run_s",
             "robot_steps_per_s", "x_mjx", "x_rollout", "kernels_per_step", "iae_mean",
             "rel_diff_vs_rollout", "temp_MB"]
  notes = ("ASMC, RK4, dt = 1 ms, sat switching, case-2 fault (paper.case_phi), +-10 % "
           "plants; robots: common.benchmark_robot; "
           "record_every=0. run_s: median of the timed runs after a warm-up; "
           "x_mjx: robot-steps/s over the MJX peer's at the same dtype and batch; "
           "iae_mean: mean IAE [rad s] (a check, same horizon only); rel_diff_vs_rollout: "
           "largest relative difference of IAE, max |e| and final psi_hat from the XLA "
           "rollout at the same dtype, batch and horizon.")
  common.write_results(args.name, "Closed-loop rollout throughput", info, rows, columns,
                       out_dir=args.out_dir, notes=notes)
  return 0


if __name__ == "__main__":
  sys.exit(main())

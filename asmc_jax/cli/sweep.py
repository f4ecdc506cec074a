"""``asmc sweep SPEC --out PATH``: run a robustness sweep into a zarr store.

Rerunning the same command resumes: committed chunks are skipped. On several
hosts (or several processes of one), start one process per host with
``--coordinator HOST:PORT --num-processes P --process-id I`` (or the
``ASMC_COORDINATOR``, ``ASMC_NUM_PROCESSES``, ``ASMC_PROCESS_ID``
environment variables) and the same ``--out`` on a shared file system.
"""

import argparse
import pathlib

from asmc_jax.cli.main import ENGINES


def add_parser(subparsers) -> None:
  parser = subparsers.add_parser(
      "sweep", help="run a robustness sweep (SMC vs ASMC over faults and plant errors)",
      description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("spec", help="sweep spec, a TOML file (see sweeps/)")
  parser.add_argument("--out", required=True,
                      help="zarr folder for the results (resumed if it holds this sweep)")
  parser.add_argument("--quick", action="store_true",
                      help="apply the spec's [quick] table: a size that runs in CPU minutes")
  parser.add_argument("--size", type=int, default=None,
                      help="number of random phi samples, or of points per phi level range")
  group = parser.add_mutually_exclusive_group()
  group.add_argument("--batch-size", type=int, default=None,
                     help="rollouts per chunk (default: the spec's run.batch_size)")
  group.add_argument("--batch-per-device", type=int, default=None,
                     help="rollouts per chunk and local device (batch size = this x devices)")
  parser.add_argument("--engine", default=None, choices=ENGINES,
                      help="xla: jit(vmap(rollout)); fused: one GPU thread per rollout, on "
                           "CPU the same step as vector code (metrics only); auto: fused "
                           "where it runs on a GPU, else xla (default: the spec's run.engine)")
  parser.add_argument("--cpu-devices", type=int, default=None,
                      help="JAX devices the CPU is split into, each running its share of a "
                           "chunk (default: one per core; no effect on a GPU)")
  parser.add_argument("--gains", default=None,
                      help="gains JSON file (format asmc-jax-gains/1) replacing "
                           "controllers.gains_file; its number of joints must be the robot's")
  parser.add_argument("--robot", default=None, metavar="NAME|FILE",
                      help="robot replacing the spec's robot: a shipped model (irb120, ur5e, "
                           "panda) or an MJCF / URDF file (relative to the working directory)")
  parser.add_argument("--summary-json", default=None, help="write the summary here as JSON")
  parser.add_argument("--no-progress", action="store_true", help="no progress bar")
  parser.add_argument("--dry-run", action="store_true",
                      help="validate and print the sweep's size, run nothing")
  parser.add_argument("--allow-large", action="store_true", default=None,
                      help="run a sweep beyond the size limits (rollouts, chunks, memory; "
                           "see asmc_jax.sweep.size)")
  parser.add_argument("--coordinator", default=None,
                      help="jax.distributed coordinator HOST:PORT (process 0's address)")
  parser.add_argument("--num-processes", type=int, default=None,
                      help="number of jax.distributed processes")
  parser.add_argument("--process-id", type=int, default=None,
                      help="this process's index in [0, num-processes)")
  parser.set_defaults(run=run)


def run(args) -> int:
  # pylint: disable=import-outside-toplevel
  from asmc_jax.sweep.run import initialize_distributed
  from asmc_jax.cli.main import configure_runtime, set_dtype
  from asmc_jax.cli.progress import Ticker, tqdm_bar_open

  configure_runtime(args.cpu_devices, cache=False)
  initialize_distributed(args.coordinator, args.num_processes, args.process_id)
  import jax
  from asmc_jax import sweep
  from asmc_jax.sweep.summary import per_rollout_of_store

  batch_size = args.batch_size
  if args.batch_per_device is not None:
    if args.batch_per_device < 1:
      raise ValueError(f"batch_per_device={args.batch_per_device} is not allowed; "
                       "it must be an integer >= 1")
    batch_size = args.batch_per_device * jax.local_device_count()
  if args.summary_json:
    from asmc_jax.validation import check_writable_file
    check_writable_file("--summary-json", args.summary_json)
  spec = sweep.load_spec(args.spec, quick=args.quick, size=args.size,
                         batch_size=batch_size, gains=args.gains, engine=args.engine,
                         allow_large=args.allow_large, robot=args.robot)
  set_dtype(spec.spec["simulation"]["dtype"])
  main_process = jax.process_index() == 0
  if args.dry_run:
    from asmc_jax.sweep.plan import expand
    plan = expand(spec)
    sizes = " x ".join(f"{s} {d}" for d, s in zip(plan.dims, plan.shape))
    print(f"sweep {spec.name}: {plan.num_rollouts} rollouts ({sizes}), {plan.num_steps} "
          f"steps each, batch size {spec.batch_size}, spec hash {spec.hash[:12]}, "
          f"{spec.robot.describe()}")
    from asmc_jax.sweep.size import estimate
    est = estimate(spec.spec)
    grid = plan.grid(spec.batch_size)
    print(f"estimate: {grid.num_chunks} chunks, {est['steps']:.3g} robot-steps, inputs "
          f"{est['input_bytes'] / 2**20:.3g} MiB, one chunk's results "
          f"{est['chunk_bytes'] / 2**20:.3g} MiB, results {est['result_bytes'] / 2**20:.3g} "
          "MiB (uncompressed)")
    share = grid.padding_share(jax.local_device_count())
    if share > 0.005:
      print(f"padding: {share:.1%} of the computed rollouts (every chunk runs at "
            f"{grid.max_rollouts}); --batch-size {grid.batch_without_padding()} leaves none")
    if pathlib.Path(args.out).exists():
      from asmc_jax.sweep.store import store_progress
      done = store_progress(args.out)
      print(f"store {args.out}: {done['chunks_committed']} of {done['num_chunks']} chunks "
            f"committed ({done['rollouts_committed']} of {done['num_rollouts']} rollouts), "
            f"{done['chunks_claimed']} being run")
    return 0
  configure_runtime("keep")  # the persistent compilation cache
  # Until the bar opens: preparing the store, then compiling (or loading) the chunk's code.
  with Ticker(f"sweep {spec.name}: compiling the first chunk", until=tqdm_bar_open,
              enabled=main_process and not args.no_progress) as ticker:
    # No rollout variable read back: the summary reads its own, one at a time.
    result = sweep.execute(spec, args.out, progress=not args.no_progress,
                           on_compiled=ticker.stop, variables=())
  if main_process:
    summary = sweep.summarize(per_rollout_of_store(args.out))
    print(sweep.format_summary(result.dataset, summary, result.throughput()))
    print(f"results: {args.out}")
    if args.summary_json:
      path = pathlib.Path(args.summary_json)
      path.parent.mkdir(parents=True, exist_ok=True)
      path.write_text(sweep.summary_json(result, summary) + "\n")
  return 0

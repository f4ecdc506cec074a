"""Where the fused engine's value-and-grad spends its time on the device, kernel by kernel.

The value-and-grad of ``fused_gradient.py`` (the paper's closed loop, float32, every
rollout's gains; through ``program_cache.cached_jit``) and the fused forward, each run
once under ``jax.profiler.trace``; the trace's device events are summed by kernel name
(a Pallas kernel keeps its function's name: ``kernel`` for the checkpointing forward,
``replay_kernel``, ``finish_vjp_kernel``, ``rk4_vjp_kernel``, ``controller_vjp_kernel``;
XLA's own kernels carry their fusion's name). With ``kernel_op_count.py``'s arithmetic per
kernel this says which kernels run below the forward kernel's efficiency.

Device events are those of processes named ``/device:...`` on threads whose name contains
``--thread-match`` (default ``Stream``, the CUDA streams of a GPU trace; a CPU trace has
none, so pass e.g. ``--device-match /host --thread-match XLA`` there, where events nest
and the shares add up to more than 100%).

  python benchmarks/kernel_times.py --batch 16384 --backward-form staged_loop \\
      --backend triton --cache-dir runs/asmc_cache.staged

``--efficiency TIMES_JSON OP_COUNT_JSON`` prints, for a kept run, each kernel's share of
the time beside its share of the arithmetic, and its arithmetic per µs over the
checkpointing forward kernel's (1: as efficient as the forward).
"""

import argparse
import collections
import gzip
import json
import sys
import tempfile
import time
from pathlib import Path

import jax

import common  # pylint: disable=import-error
import fused_gradient  # pylint: disable=import-error

from asmc_jax import runtime
from asmc_jax.engines.fused import engine as fused
from asmc_jax.engines import program_cache  # pylint: disable=wrong-import-order


def device_kernel_times(trace: dict, device_match: str = "/device",
                        thread_match: str = "Stream") -> dict[str, tuple[int, float]]:
  """{event name: (count, total µs)} over the complete ("X") events of processes whose
  name contains ``device_match``, on threads whose name contains ``thread_match``."""
  events = trace["traceEvents"] if isinstance(trace, dict) else trace
  processes, threads = {}, {}
  for e in events:
    if e.get("ph") == "M" and e.get("name") == "process_name":
      processes[e["pid"]] = e["args"]["name"]
    elif e.get("ph") == "M" and e.get("name") == "thread_name":
      threads[(e["pid"], e["tid"])] = e["args"]["name"]
  totals = collections.defaultdict(lambda: [0, 0.0])
  for e in events:
    if e.get("ph") != "X":
      continue
    if (device_match not in processes.get(e.get("pid"), "")
        or thread_match not in threads.get((e.get("pid"), e.get("tid")), "")):
      continue
    totals[e["name"]][0] += 1
    totals[e["name"]][1] += float(e.get("dur", 0.0))
  return {name: (count, us) for name, (count, us) in totals.items()}


def trace_names(trace: dict) -> list[str]:
  """'process / thread' for every thread of the trace (to say what a trace holds)."""
  events = trace["traceEvents"] if isinstance(trace, dict) else trace
  processes = {e["pid"]: e["args"]["name"] for e in events
               if e.get("ph") == "M" and e.get("name") == "process_name"}
  return sorted({f"{processes.get(e['pid'], e['pid'])} / {e['args']['name']}" for e in events
                 if e.get("ph") == "M" and e.get("name") == "thread_name"})


def kernel_table(times: dict[str, tuple[int, float]], wall_s: float, samples: int,
                 top: int = 12) -> str:
  """Markdown: the ``top`` kernels by total time, with launches per sample and shares of
  the kernels' time and of the run's wall time."""
  total_us = sum(us for _, us in times.values())
  out = ["| kernel | launches | per sample | total [ms] | mean [µs] | share of kernels "
         "| share of run |", "|" + " --- |" * 7]
  for name, (count, us) in sorted(times.items(), key=lambda kv: -kv[1][1])[:top]:
    out.append(f"| {name} | {count} | {count / samples:.3g} | {us / 1e3:.2f} "
               f"| {us / count:.1f} | {us / total_us:.1%} | {us / 1e6 / wall_s:.1%} |")
  out.append(f"| all {len(times)} kernels | {sum(c for c, _ in times.values())} | | "
             f"{total_us / 1e3:.2f} | | 100% | {total_us / 1e6 / wall_s:.1%} |")
  return "\n".join(out)


# kernel_times' names (the kernels' functions) -> kernel_op_count.py's rows of a program.
OP_COUNT_NAMES = {"kernel": "checkpointing forward", "replay_kernel": "replay",
                  "finish_vjp_kernel": "finish VJP", "rk4_vjp_kernel": "RK4 VJP (4 stages)",
                  "stage_vjp_kernel": "RK4 stage VJP",
                  "controller_vjp_kernel": "controller VJP"}


def efficiency_rows(kernels: dict, samples: int, op_rows: list[dict],
                    reference: str = "kernel") -> list[dict]:
  """Each kernel's time and arithmetic per sample beside the ``reference`` kernel's.

  Args:
    kernels: {kernel name: {"count", "total_us"}}, a ``kernel_times`` row's kernels.
    samples: the horizon in samples.
    op_rows: ``kernel_op_count.py``'s rows of the same program.
    reference: the kernel whose arithmetic per µs is 1 (the checkpointing forward).
  Returns:
    [{kernel, us_per_sample, arithmetic_per_sample, efficiency}] for the kernels both
    name, efficiency being arithmetic per µs over the reference's.
  """
  ops = {row["kernel"]: row["arithmetic_per_sample"] for row in op_rows}
  out = []
  for name, label in OP_COUNT_NAMES.items():
    if name in kernels and label in ops:
      us = kernels[name]["total_us"] / samples
      out.append(dict(kernel=name, us_per_sample=us, arithmetic_per_sample=ops[label],
                      rate=ops[label] / us))
  ref = next((row["rate"] for row in out if row["kernel"] == reference), None)
  for row in out:
    row["efficiency"] = row.pop("rate") / ref if ref else float("nan")
  return out


def efficiency_table(rows: list[dict]) -> str:
  """Markdown of ``efficiency_rows``, with each kernel's shares of time and arithmetic."""
  time_all = sum(row["us_per_sample"] for row in rows)
  ops_all = sum(row["arithmetic_per_sample"] for row in rows)
  out = ["| kernel | µs per sample | share of time | arithmetic per sample "
         "| share of arithmetic | arithmetic per µs / reference's |", "|" + " --- |" * 6]
  for row in rows:
    out.append(f"| {row['kernel']} | {row['us_per_sample']:.2f} "
               f"| {row['us_per_sample'] / time_all:.1%} | {row['arithmetic_per_sample']:.0f} "
               f"| {row['arithmetic_per_sample'] / ops_all:.1%} | {row['efficiency']:.2f} |")
  return "\n".join(out)


def print_efficiency(times_json: str, op_count_json: str, program: str) -> int:
  """Print ``efficiency_table`` for a kept ``kernel_times`` run and op count."""
  times = json.loads(Path(times_json).read_text())
  op_rows = [row for row in json.loads(Path(op_count_json).read_text())["rows"]
             if row["program"] == program]
  if not op_rows:
    print(f"{op_count_json}: no rows of program {program!r}", file=sys.stderr)
    return 2
  for row in times["rows"]:
    if row["program"] != "value-and-grad":
      continue
    print(f"### {times['info'].get('device')}, batch {row['batch']}, {row['samples']} "
          f"samples (run {row['wall_s']:.3f} s)\n")
    print(efficiency_table(efficiency_rows(row["kernels"], row["samples"], op_rows)))
  return 0


def profiled(fn, *args) -> tuple[dict, float]:
  """(the trace of one run of ``fn(*args)``, that run's wall time [s]); ``fn`` already
  compiled and run once."""
  with tempfile.TemporaryDirectory() as folder:
    with jax.profiler.trace(folder, create_perfetto_trace=True):
      start = time.perf_counter()
      jax.block_until_ready(fn(*args))
      wall_s = time.perf_counter() - start
    path = next(Path(folder).rglob("perfetto_trace.json.gz"))
    with gzip.open(path) as f:
      return json.load(f), wall_s


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--batch", type=int, default=16384)
  parser.add_argument("--horizon", type=float, default=4.0)
  parser.add_argument("--robot", default="irb120", choices=common.ROBOTS)
  parser.add_argument("--checkpoint-every", type=int, default=64)
  parser.add_argument("--backward-form", default="staged_loop", choices=fused.BACKWARD_FORMS)
  parser.add_argument("--backend", default=None, choices=fused.BACKENDS,
                      help="the fused engine's backend (default: the config's, \"auto\": "
                           "on a GPU the value-and-grad runs as XLA vector code, the forward "
                           "in Triton; pass triton for the Triton adjoint)")
  parser.add_argument("--no-forward", action="store_true",
                      help="profile the value-and-grad only (the forward compiles apart)")
  parser.add_argument("--device-match", default="/device")
  parser.add_argument("--thread-match", default="Stream")
  parser.add_argument("--cache-dir", default=None)
  parser.add_argument("--name", default="kernel_times")
  parser.add_argument("--out-dir", default=str(common.RESULTS))
  parser.add_argument("--efficiency", nargs=2, metavar=("TIMES_JSON", "OP_COUNT_JSON"),
                      help="print, for a kept run, each kernel's arithmetic per µs beside the "
                           "checkpointing forward's (kernel_op_count.py's json) and exit")
  parser.add_argument("--program", default="value-and-grad, staged_loop",
                      help="kernel_op_count.py's program of --efficiency")
  args = parser.parse_args(argv)
  if args.efficiency:
    return print_efficiency(*args.efficiency, args.program)
  if args.batch < 1:
    parser.error(f"--batch {args.batch}: must be at least 1")
  if args.cache_dir:
    runtime.enable_compilation_cache(args.cache_dir)

  info = common.device_info()
  config = common.paper_config(horizon=args.horizon)
  plant, model, gains, fault, reference = common.paper_batch(
      args.batch, jax.numpy.float32, robot=args.robot)
  inputs = (gains, plant, model, fault, reference)
  cached = program_cache.cached_jit(fused_gradient.fused_loss_and_grad,
                                    static_argnames=fused_gradient.GRAD_STATIC)
  programs = {"value-and-grad": lambda *a: cached(
      *a, config=config, checkpoint_every=args.checkpoint_every, backend=args.backend,
      backward_form=args.backward_form)}
  if not args.no_forward:
    programs["forward"] = fused_gradient.fused_forward(config, args.backend)

  out = Path(args.out_dir)
  out.mkdir(parents=True, exist_ok=True)
  stem = f"{args.name}_{common.device_tag(info)}"
  samples = config.num_steps
  report = [f"## Device time by kernel ({info.get('device')}, {args.robot}, batch "
            f"{args.batch}, {samples} samples, float32, backward_form={args.backward_form})"]
  rows = []
  for label, fn in programs.items():
    start = time.perf_counter()
    jax.block_until_ready(fn(*inputs))  # compile or load, one run
    first_s = time.perf_counter() - start
    trace, wall_s = profiled(fn, *inputs)
    times = device_kernel_times(trace, args.device_match, args.thread_match)
    if not times:
      print(f"{label}: no device events matched --device-match {args.device_match!r} "
            f"--thread-match {args.thread_match!r}; the trace holds: "
            + "; ".join(trace_names(trace)), file=sys.stderr)
      return 1
    rows.append(dict(program=label, batch=args.batch, samples=samples, wall_s=wall_s,
                     first_call_s=first_s, kernels={k: dict(count=c, total_us=us)
                                                    for k, (c, us) in times.items()}))
    report += ["", f"### {label}: run {wall_s:.3f} s (first call {first_s:.1f} s)", "",
               kernel_table(times, wall_s, samples)]
    print("\n".join(report[-3:]), flush=True)
    (out / f"{stem}.json").write_text(json.dumps(dict(info=info, rows=rows), indent=1))
    (out / f"{stem}.md").write_text("\n".join(report) + "\n")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())

"""Tables of ``fused_gradient.py`` runs: value-and-grad against the forwards.

Reads every ``*.jsonl`` that ``fused_gradient.py`` wrote into a folder (one GPU
call: the main process, the warm start, the forwards in their own processes)
and prints, per robot, batch and horizon, the rows measured: the value-and-grads
(fused, in each adjoint form and through ``cached_jit``; the MJX peer's), forward
mode and each forward (fused on its backend, the XLA engine), robot-steps/s, run
and compile time, the cost in forwards, and peak memory; then each program's
start-up, cold and warm, the losses and gradient sums, and the gradient checks.
Rows keep the file they came from, so a reader can find the raw numbers.

  python benchmarks/gradient_table.py benchmarks/results/device_gradient_h100_2026-12-21c
"""

import argparse
import json
from pathlib import Path


def load_rows(folder: Path) -> list[dict]:
  """Every row of every ``*.jsonl`` in ``folder``, with ``file`` and ``robot`` added."""
  rows = []
  for path in sorted(folder.glob("*.jsonl")):
    robot = "irb120"
    for line in path.read_text().splitlines():
      row = json.loads(line)
      if row["step"] == "info":
        robot = row.get("robot", robot)
      rows.append(dict(row, file=path.name, robot=robot))
  return rows


def _label(row: dict) -> str:
  step = row["step"]
  if step == "xla_forward":
    return "forward, XLA engine"
  if step == "mjx_grad":
    return "value-and-grad, MJX peer"
  if step == "xla_grad":
    return f"value-and-grad, XLA engine (K = {row.get('checkpoint_every', '?')})"
  if step == "jvp":
    return f"forward mode (4 shared gains), fused ({row.get('backend', '?')})"
  kind = {"grad": "value-and-grad", "grad_cached": "value-and-grad (cached_jit)"}.get(step, step)
  form = row.get("backward_form", "one_kernel")
  code = row.get("backend", "?") + ("" if form == "one_kernel" or step == "forward"
                                    else f", {form}")
  return f"{kind}, fused ({code})"


TIMED = ("grad", "grad_cached", "forward", "xla_forward", "jvp", "mjx_grad", "xla_grad")


def _sci(x) -> str:
  return "-" if x is None else f"{x:.3g}"


def _num(x, spec: str) -> str:
  return "-" if x is None else format(x, spec)


def throughput_table(rows: list[dict]) -> str:
  """Markdown: one line per timed row; "x fastest forward" divides the row's run
  time by the fastest forward's at the same robot, batch and horizon (from the
  folder)."""
  timed = [r for r in rows if r["step"] in TIMED]
  out = ["| robot | batch | steps | program | robot-steps/s | run [s] | compile [s] "
         "| lower [s] | x fastest forward | peak [GB] | file |", "|" + " --- |" * 11]
  for r in sorted(timed, key=lambda r: (r["robot"], r["batch"], r.get("num_steps", 0),
                                        r["step"] not in ("grad", "grad_cached", "xla_grad"),
                                        r["median_s"])):
    forwards = [f["median_s"] for f in timed if f["robot"] == r["robot"]
                and f["batch"] == r["batch"] and f.get("num_steps") == r.get("num_steps")
                and f["step"] in ("forward", "xla_forward")]
    ratio = r["median_s"] / min(forwards) if forwards else None
    peak = r.get("peak_bytes")
    out.append(f"| {r['robot']} | {r['batch']} | {r.get('num_steps', '-')} | {_label(r)} "
               f"| {_sci(r['robot_steps_per_s'])} | {r['median_s']:.3f} "
               f"| {_num(r.get('compile_s'), '.3g')} | {_num(r.get('lower_s'), '.2g')} "
               f"| {_sci(ratio)} | {'-' if peak is None else f'{peak / 1e9:.2f}'} "
               f"| {r['file']} |")
  return "\n".join(out)


def startup_table(rows: list[dict]) -> str:
  """Markdown: each timed program's start-up in its process (tracing or reading the
  program, lowering, compiling or loading it): lower + compile, or for ``grad_cached``
  its first call less one run; "warm": the process found its program kept
  (``programs_stored_before`` > 0) or its file is named ``*warm*`` (it ran after another
  process had filled the same caches). "programs kept" counts ``cached_jit``'s stored programs
  before and after the process: a rise means it traced the program afresh."""
  out = ["| robot | batch | program | process | start-up [s] | programs kept | file |",
         "|" + " --- |" * 7]
  for r in rows:
    if r["step"] == "grad_cached":
      startup = r["startup_s"]
      kept = f"{r.get('programs_stored_before', '?')} -> {r.get('programs_stored_after', '?')}"
    elif r["step"] in ("grad", "forward", "xla_grad") and r.get("compile_s") is not None:
      startup, kept = r.get("lower_s", 0.0) + r["compile_s"], None
    else:
      continue
    warm = r.get("programs_stored_before", 0) > 0 or "warm" in r["file"]
    process = "warm" if warm else "cold"
    out.append(f"| {r['robot']} | {r['batch']} | {_label(r)} | {process} | {startup:.2f} "
               f"| {'-' if kept is None else kept} | {r['file']} |")
  return "\n".join(out)


def values_table(rows: list[dict]) -> str:
  """Markdown: each value-and-grad's loss and per-gain sum of |gradient| (rows that
  recorded them), so that two programs on the same inputs can be compared."""
  out = ["| robot | batch | program | loss | sum of abs gradient per gain | file |",
         "|" + " --- |" * 6]
  for r in rows:
    if r["step"] in ("grad", "grad_cached") and "grad_abs_sum" in r:
      sums = ", ".join(f"{name} {value:.9g}" for name, value in r["grad_abs_sum"].items())
      out.append(f"| {r['robot']} | {r['batch']} | {_label(r)} | {r['loss']:.9g} | {sums} "
                 f"| {r['file']} |")
  return "\n".join(out)


def check_table(rows: list[dict]) -> str:
  """Markdown: the fused gradient's relative difference from the XLA path's, per gain."""
  out = ["| batch | gain | median | p95 | max | file |", "|" + " --- |" * 6]
  for r in rows:
    if r["step"] != "check":
      continue
    for key, stats in r.items():
      if key.startswith("rel_"):
        out.append(f"| {r['batch']} | {key[4:]} | {stats['median']:.2g} | {stats['p95']:.2g} "
                   f"| {stats['max']:.2g} | {r['file']} |")
  return "\n".join(out)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("folder", type=Path)
  args = parser.parse_args(argv)
  rows = load_rows(args.folder)
  if not rows:
    parser.error(f"no *.jsonl rows in {args.folder}")
  devices = sorted({r["device"] for r in rows if r.get("device")})
  print(f"## Value-and-grad and forwards ({', '.join(devices)}, float32, 1 ms steps)\n")
  print(throughput_table(rows))
  print("\n## Start-up in each process\n")
  print(startup_table(rows))
  if any("grad_abs_sum" in r for r in rows):
    print("\n## Loss and gradient sums of each value-and-grad\n")
    print(values_table(rows))
  if any(r["step"] == "check" for r in rows):
    print("\n## The fused gradient against the XLA path's (relative difference per rollout)\n")
    print(check_table(rows))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())

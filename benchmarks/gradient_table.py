"""Tables of ``fused_gradient.py`` runs: value-and-grad against the forwards.

Reads every ``*.jsonl`` that ``fused_gradient.py`` wrote into a folder (one GPU
call: the main process, the warm start, the forwards in their own processes)
and prints, per robot and batch, the rows measured: the value-and-grad and each
forward (fused on its backend, the XLA engine), robot-steps/s, run and compile
time, the value-and-grad's cost in forwards, and peak memory; then the warm
starts and the gradient check. Rows keep the file they came from, so a reader
can find the raw numbers.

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
  if row["step"] == "xla_forward":
    return "forward, XLA engine"
  kind = "value-and-grad" if row["step"] == "grad" else row["step"]
  return f"{kind}, fused ({row.get('backend', '?')})"


def _sci(x) -> str:
  return "-" if x is None else f"{x:.3g}"


def throughput_table(rows: list[dict]) -> str:
  """Markdown: one line per timed row; "x fastest forward" divides the row's run
  time by the fastest forward's at the same robot and batch (from the folder)."""
  timed = [r for r in rows if r["step"] in ("grad", "forward", "xla_forward", "jvp")]
  out = ["| robot | batch | program | robot-steps/s | run [s] | compile [s] | lower [s] "
         "| x fastest forward | peak [GB] | file |", "|" + " --- |" * 10]
  for r in sorted(timed, key=lambda r: (r["robot"], r["batch"], r["step"] != "grad",
                                        r["median_s"])):
    forwards = [f["median_s"] for f in timed if f["robot"] == r["robot"]
                and f["batch"] == r["batch"] and f["step"] in ("forward", "xla_forward")]
    ratio = r["median_s"] / min(forwards) if forwards else None
    peak = r.get("peak_bytes")
    out.append(f"| {r['robot']} | {r['batch']} | {_label(r)} | {_sci(r['robot_steps_per_s'])} "
               f"| {r['median_s']:.3f} | {r.get('compile_s', 0):.3g} | {r.get('lower_s', 0):.2g} "
               f"| {_sci(ratio)} | {'-' if peak is None else f'{peak / 1e9:.2f}'} "
               f"| {r['file']} |")
  return "\n".join(out)


def check_table(rows: list[dict]) -> str:
  """Markdown: the fused gradient's relative difference from the XLA path's, per gain."""
  out = ["| batch | gain | median | p95 | max |", "|" + " --- |" * 5]
  for r in rows:
    if r["step"] != "check":
      continue
    for key, stats in r.items():
      if key.startswith("rel_"):
        out.append(f"| {r['batch']} | {key[4:]} | {stats['median']:.2g} | {stats['p95']:.2g} "
                   f"| {stats['max']:.2g} |")
  return "\n".join(out)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("folder", type=Path)
  args = parser.parse_args(argv)
  rows = load_rows(args.folder)
  if not rows:
    parser.error(f"no *.jsonl rows in {args.folder}")
  devices = sorted({r["device"] for r in rows if r.get("device")})
  print(f"## Value-and-grad and forwards ({', '.join(devices)}, float32, 4 s at 1 ms)\n")
  print(throughput_table(rows))
  if any(r["step"] == "check" for r in rows):
    print("\n## The fused gradient against the XLA path's (relative difference per rollout)\n")
    print(check_table(rows))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())

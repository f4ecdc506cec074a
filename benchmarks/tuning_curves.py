"""Gradient tuning against CMA-ES: best validation loss per tuning second and per rollout,
and the held-out Monte-Carlo of each method's gains beside the paper's.

Reads every ``asmc tune`` output folder DIR/<run>/ (``log.jsonl``, ``report.json``), as
``device_session.sh PART=tune`` writes them (runs ``adam`` and ``cmaes``), and optionally
the held-out sweep summaries ``<heldout>/heldout_<run>.json`` (``PART=heldout``:
``sweeps/monte_carlo.toml`` with ``--gains``; the sweep's ``asmc`` row is the tuned
gains). Prints markdown tables and writes them to ``<out-dir>/tuning_curves.md``, and with
``--plot`` the best validation loss so far against tuning seconds and against training
rollouts, one line per run, to ``<out-dir>/tuning_curves.png``.

  python benchmarks/tuning_curves.py runs/device_tune --heldout runs/device_tune
  python benchmarks/tuning_curves.py runs/cpu_b256 --seconds 300,600,1200,1500 --plot --out-dir DIR
"""

import argparse
import json
import math
from pathlib import Path

SECONDS = (10, 30, 60, 120, 150, 300)


def load_run(folder: Path) -> dict:
  """The step lines of ``log.jsonl`` and ``report.json`` of one ``asmc tune`` run; a run
  stopped during its checks has no ``report.json``: its ``gains.json`` metadata stand in
  (no wall time, no validation rows)."""
  lines = [json.loads(line) for line in (folder / "log.jsonl").read_text().splitlines()
           if line.strip()]
  if (folder / "report.json").exists():
    report = json.loads((folder / "report.json").read_text())
  else:
    metadata = json.loads((folder / "gains.json").read_text())["metadata"]
    report = dict(metadata=metadata, wall_seconds=None, validation={})
  return dict(steps=lines, report=report)


def best_so_far(steps: list, key: str, initial: float = math.inf):
  """(x, best validation loss up to x, the start's included) over the steps with a finite
  validation loss; x starts at 0 with the start's loss."""
  points = [(s[key], s["val_loss"]) for s in steps
            if s.get("val_loss") is not None and math.isfinite(s["val_loss"])]
  xs = [0.0] + [x for x, _ in points]
  best, ys = initial, [initial]
  for _, y in points:
    best = min(best, y)
    ys.append(best)
  return xs, ys


def best_until(steps: list, key: str, limit: float, initial: float = math.inf) -> float:
  """The best validation loss among the start (``initial``) and the steps with ``key`` <=
  ``limit``: the loss of the best gains a run has at that point (nan if none)."""
  xs, ys = best_so_far(steps, key, initial)
  best = min(y for x, y in zip(xs, ys) if x <= limit)
  return best if math.isfinite(best) else float("nan")


def _fmt(x) -> str:
  if x is None or (isinstance(x, float) and math.isnan(x)):
    return "-"
  return f"{x:.4g}" if isinstance(x, float) else str(x)


def curves_table(runs: dict, seconds=SECONDS) -> str:
  rows = ["Best validation loss so far (the start included), by tuning seconds and by training "
          "rollouts.", "",
          "| method | steps | rollouts | tuning s (no compile) | compile + checks s | initial "
          "val loss | " + " | ".join(f"best val @ {t:g} s" for t in seconds) + " |",
          "|---" * (6 + len(seconds)) + "|"]
  for name, run in runs.items():
    steps, report = run["steps"], run["report"]
    elapsed = steps[-1]["elapsed"] if steps else 0.0
    initial = report["metadata"]["initial_val_loss"]
    rows.append(f"| {name} | {len(steps)} | {steps[-1]['rollouts'] if steps else 0} | "
                f"{elapsed:.1f} | {_fmt(_minus(report['wall_seconds'], elapsed))} | "
                f"{_fmt(initial)} | "
                + " | ".join(_fmt(best_until(steps, "elapsed", t, initial)) for t in seconds) + " |")
  budgets = sorted({10**k for k in range(3, 9)})
  rows += ["", "| method | " + " | ".join(f"best val @ {b:.0e} rollouts" for b in budgets)
           + " |", "|---" * (1 + len(budgets)) + "|"]
  for name, run in runs.items():
    initial = run["report"]["metadata"]["initial_val_loss"]
    rows.append(f"| {name} | " + " | ".join(
        _fmt(best_until(run["steps"], "rollouts", b, initial)) for b in budgets) + " |")
  return "\n".join(rows)


def _minus(a, b):
  return None if a is None else a - b


def curves_figure(runs: dict):
  """Best validation loss so far against tuning seconds and against training rollouts."""
  from matplotlib.figure import Figure
  fig = Figure(figsize=(10, 3.8), layout="constrained")
  axes = fig.subplots(1, 2, sharey=True)
  for i, (name, run) in enumerate(runs.items()):
    initial = run["report"]["metadata"]["initial_val_loss"]
    for ax, key in zip(axes, ("elapsed", "rollouts")):
      xs, ys = best_so_far(run["steps"], key, initial)
      ax.step(xs, ys, where="post", color=f"C{i}", label=name)
  axes[0].set_xlabel("tuning seconds (compilation not counted)")
  axes[1].set_xlabel("training rollouts evaluated")
  axes[0].set_ylabel("best validation loss so far (start included)")
  for ax in axes:
    ax.grid(alpha=0.3, which="both")
  axes[0].legend(fontsize="small")
  return fig


def validation_table(runs: dict) -> str:
  keys = ("in_band", "max_abs_error", "p95_max_abs_error", "worst_max_abs_error", "chattering",
          "max_abs_tau", "max_stability_ratio")
  rows = ["| validation batch | " + " | ".join(keys) + " |", "|---" * (1 + len(keys)) + "|"]
  for name, run in runs.items():
    for label, entry in run["report"]["validation"].items():
      if label == "paper" and name != next(iter(runs)):
        continue
      rows.append(f"| {label if label == 'paper' else f'{name}, {label}'} | "
                  + " | ".join(_fmt(entry.get(k)) for k in keys) + " |")
  return "\n".join(rows)


def heldout_table(heldout: Path, runs: dict, paper_summary: Path = None) -> str:
  keys = ("share_within", "median_max_error", "p95_max_error", "max_max_error",
          "mean_chattering", "mean_max_tau", "max_stability_ratio", "diverged")
  docs = {}
  if paper_summary is not None and paper_summary.exists():
    docs["paper ASMC gains"] = json.loads(paper_summary.read_text())
  for name in runs:
    path = heldout / f"heldout_{name}.json"
    if path.exists():
      docs[f"{name} tuned"] = json.loads(path.read_text())
  if not docs:
    return "(no held-out summaries)"
  first = next(iter(docs.values()))
  title = (f"held-out Monte-Carlo ({first['dims'].get('sample', '?')} samples, "
           f"{first['dtype']}, {first['num_steps']} steps)")
  rows = [f"| {title} | " + " | ".join(keys) + " |", "|---" * (1 + len(keys)) + "|"]
  for label, doc in docs.items():
    row = doc["summary"]["controllers"]["asmc"]
    rows.append(f"| {label} | " + " | ".join(_fmt(row.get(k)) for k in keys) + " |")
  return "\n".join(rows)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("runs", help="folder holding <run>/log.jsonl and report.json")
  parser.add_argument("--heldout", default=None, help="folder of heldout_<run>.json")
  parser.add_argument("--paper-summary", default=None,
                      help="a sweep summary JSON of monte_carlo.toml with the paper's gains")
  parser.add_argument("--seconds", default=",".join(map(str, SECONDS)),
                      help="comma-separated tuning seconds at which to read the best loss")
  parser.add_argument("--plot", action="store_true", help="write tuning_curves.png to --out-dir")
  parser.add_argument("--out-dir", default=None)
  args = parser.parse_args(argv)
  try:
    seconds = tuple(float(t) for t in args.seconds.split(","))
  except ValueError:
    parser.error(f"--seconds {args.seconds!r}: give comma-separated numbers, e.g. 300,600")
  if args.plot and not args.out_dir:
    parser.error("--plot needs --out-dir")
  root = Path(args.runs)
  runs = {p.parent.name: load_run(p.parent) for p in sorted(root.glob("*/log.jsonl"))}
  if not runs:
    parser.error(f"no <run>/log.jsonl under {root}")
  parts = [curves_table(runs, seconds), validation_table(runs)]
  if args.heldout:
    parts.append(heldout_table(Path(args.heldout), runs,
                               Path(args.paper_summary) if args.paper_summary else None))
  text = "\n\n".join(parts)
  print(text)
  if args.out_dir:
    Path(args.out_dir).mkdir(parents=True, exist_ok=True)
    (Path(args.out_dir) / "tuning_curves.md").write_text(text + "\n")
  if args.plot:
    curves_figure(runs).savefig(Path(args.out_dir) / "tuning_curves.png", dpi=120)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())

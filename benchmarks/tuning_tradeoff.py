"""The trade-off between the tracking band and the tail, over a family of tuned ASMC gains.

Each member of the family is one ``asmc tune`` run of the same spec with a different
discrete-time stability margin (``loss.stability_margin``: the allowed dt max(psi / a, alpha);
the sampled loop inside the boundary layer is unstable near 2, the paper's gains run near 9),
followed by the held-out Monte-Carlo (``sweeps/monte_carlo.toml --gains``, float64) of its
gains. The paper's gains are the reference point. Prints one table (in-band share, median,
p95 and worst max |e|, chattering, max |tau|, the largest dt max(psi / a, alpha); then, from
each tuning report, the validation batch's in-band share, p95 and chattering at the tuning
horizon, the paper's cases and the dt-halved change) and draws
in-band share against p95 max |e|, writing ``<out>/tradeoff.md`` and ``<out>/tradeoff.png``.

Resumable: a member whose ``gains.json`` or held-out summary exists is not rerun, so an
interrupted family continues where it stopped. Every tune and sweep is a subprocess of the
``asmc`` command line, as a user would run it.

  # 2-core CPU (minutes per member): CMA-ES, small batches, 2 s
  python benchmarks/tuning_tradeoff.py --out runs/tradeoff --margins 0.5 1 2 4 8 \
      --optimizer cmaes --max-seconds 240 --heldout-size 1000 \
      --set batch.train=32 --set batch.validation=64 --set rollout.horizon=2.0
  # a GPU: the spec's own size (4,096 scenarios x 4 s) and the 10,000 held-out samples
  python benchmarks/tuning_tradeoff.py --out runs/tradeoff_gpu --engine fused \
      --margins 0.5 1 2 4 8 --optimizer cmaes --max-seconds 120
  # a finished family beside this one in the figure
  python benchmarks/tuning_tradeoff.py --out runs/tradeoff4 ... --compare runs/tradeoff "2 s"
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from tuning_curves import _fmt  # pylint: disable=import-error

ROOT = Path(__file__).resolve().parent.parent
KEYS = ("share_within", "median_max_error", "p95_max_error", "max_max_error",
        "mean_chattering", "max_max_tau", "max_stability_ratio", "diverged")
# From the member's ``report.json`` (the tuning horizon's validation batch, the paper's
# cases at ``evaluation.paper_horizon``, the dt-halved re-evaluation).
REPORT_KEYS = ("val_in_band", "val_p95", "val_chattering", "case2_worst_mrad",
               "cases_in_band", "half_dt_change")


def member_name(margin: float) -> str:
  return f"margin_{margin:g}"


def run(command: list, log: Path) -> None:
  """Runs one ``asmc`` command, its output appended to ``log``; raises on failure."""
  print("$", " ".join(command), flush=True)
  t0 = time.perf_counter()
  with open(log, "a") as f:
    result = subprocess.run(command, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT)
  print(f"  rc {result.returncode}, {time.perf_counter() - t0:.0f} s", flush=True)
  if result.returncode != 0:
    raise RuntimeError(f"{command[2]} failed (rc {result.returncode}); see {log}")


def tune(args, margin: float, folder: Path) -> None:
  if (folder / "gains.json").exists():
    return
  overrides = [f"loss.stability_margin={margin:g}",
               f"loss.trust_ratio={max(args.trust_ratio, 2.0 * margin):g}"] + args.set
  command = [sys.executable, "-m", "asmc_jax.cli.main", "tune", str(args.spec),
             "--out", str(folder), "--no-progress", "--optimizer", args.optimizer]
  if args.max_seconds > 0:
    command += ["--max-seconds", f"{args.max_seconds:g}"]
  for item in overrides:
    command += ["--set", item]
  run(command, args.out / "commands.log")


def heldout(args, gains: Path, summary: Path) -> dict:
  if not summary.exists():
    store = args.out / "stores" / (summary.stem + ".zarr")
    command = [sys.executable, "-m", "asmc_jax.cli.main", "sweep", str(args.heldout_spec),
               "--out", str(store), "--no-progress", "--summary-json", str(summary)]
    if args.heldout_size:
      command += ["--size", str(args.heldout_size)]
    if args.engine:
      command += ["--engine", args.engine]
    if gains is not None:
      command += ["--gains", str(gains)]
    run(command, args.out / "commands.log")
  return json.loads(summary.read_text())["summary"]["controllers"]["asmc"]


def report_columns(report: dict, label: str) -> dict:
  """``REPORT_KEYS`` of the ``label`` gains ("paper" or "tuned") in a tuning report."""
  val = report["validation"][label]
  cases = report["paper_cases"][label]
  names = [k for k in cases if not k.endswith("_diverged")]
  in_band = all(max(cases[c]) <= 0.005 and not cases[f"{c}_diverged"] for c in names)
  return dict(val_in_band=val["in_band"], val_p95=val["p95_max_abs_error"],
              val_chattering=val["chattering"], case2_worst_mrad=1e3 * max(cases["case2"]),
              cases_in_band="yes" if in_band else "no",
              half_dt_change=report["half_dt"][label]["relative_change"])


def table(rows: dict, size) -> str:
  keys = KEYS + REPORT_KEYS
  lines = [f"| gains (held-out Monte-Carlo, {size} samples; then the tuning report) | "
           + " | ".join(keys) + " |", "|---" * (1 + len(keys)) + "|"]
  for name, entry in rows.items():
    lines.append(f"| {name} | " + " | ".join(_fmt(entry.get(k)) for k in keys) + " |")
  return "\n".join(lines)


def collected_rows(folder: Path) -> dict:
  """The rows of a finished family, from its files only (``--compare``)."""
  rows = {}
  paper = folder / "heldout_paper.json"
  if paper.exists():
    rows["paper"] = dict(json.loads(paper.read_text())["summary"]["controllers"]["asmc"])
  for summary in sorted(folder.glob("heldout_margin_*.json"),
                        key=lambda p: float(p.stem.split("_")[-1])):
    name = summary.stem[len("heldout_"):]
    if (folder / name / "report.json").exists():
      report = json.loads((folder / name / "report.json").read_text())
      rows[name] = dict(json.loads(summary.read_text())["summary"]["controllers"]["asmc"],
                        **report_columns(report, "tuned"))
  return rows


def plot(families: dict, path: Path) -> None:
  """In-band share and p95 max |e| against mean chattering; one colour per family."""
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.2))
  panels = (("share_within", 100.0, "share within ±0.005 rad on every joint [%]", "linear"),
            ("p95_max_error", 1.0, "p95 of max |e| over joints [rad]", "log"))
  paper = None
  for k, (label, rows) in enumerate(families.items()):
    members = {n: r for n, r in rows.items() if n != "paper"}
    paper = rows.get("paper", paper)
    for ax, (key, scale, _, _) in zip(axes, panels):
      x = [r["mean_chattering"] for r in members.values()]
      y = [scale * r[key] for r in members.values()]
      ax.plot(x, y, "o", ms=7, color=f"C{k}", label=label, zorder=3)
      for name, xi, yi in zip(members, x, y):
        ax.annotate(name[len("margin_"):], (xi, yi), textcoords="offset points",
                    xytext=(5, 4), fontsize=7, color=f"C{k}")
  for ax, (key, scale, ylabel, yscale) in zip(axes, panels):
    if paper is not None:
      ax.plot([paper["mean_chattering"]], [scale * paper[key]], "*", ms=13, color="C3",
              label="paper's gains", zorder=4)
    ax.set_xscale("log")
    ax.set_yscale(yscale)
    ax.set_xlabel("mean chattering, sum_j TV(tau_j) over 4 s [N m]")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
  axes[0].legend(fontsize=7, loc="best")
  fig.suptitle("tuned ASMC gains on the held-out Monte-Carlo; numbers: the stability margin "
               "dt max(psi/a, alpha) they were tuned under", fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=130)
  plt.close(fig)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--out", type=Path, required=True, help="folder of the family (resumed)")
  parser.add_argument("--spec", type=Path, default=ROOT / "tuning" / "asmc_band.toml")
  parser.add_argument("--heldout-spec", type=Path, default=ROOT / "sweeps" / "monte_carlo.toml")
  parser.add_argument("--margins", type=float, nargs="+", default=[0.5, 1.0, 2.0, 4.0, 8.0])
  parser.add_argument("--optimizer", default="cmaes", choices=("adam", "adamw", "sgd", "cmaes"))
  parser.add_argument("--max-seconds", type=float, default=240.0,
                      help="tuning wall time per member (0: the spec's steps)")
  parser.add_argument("--trust-ratio", type=float, default=1.0,
                      help="loss.trust_ratio is the larger of this and 2 x the margin")
  parser.add_argument("--heldout-size", type=int, default=0,
                      help="held-out samples (0: the sweep spec's 10,000)")
  parser.add_argument("--engine", choices=("xla", "fused"), default=None,
                      help="engine of the held-out sweeps (default: the spec's)")
  parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                      help="override of the tuning spec for every member (repeatable)")
  parser.add_argument("--label", default=None, help="this family's name in the figure")
  parser.add_argument("--compare", nargs=2, action="append", default=[],
                      metavar=("DIR", "LABEL"),
                      help="a finished family drawn beside this one (repeatable)")
  args = parser.parse_args(argv)
  for margin in args.margins:
    if not margin > 0:
      parser.error(f"--margins: {margin} is not > 0")
  args.out.mkdir(parents=True, exist_ok=True)
  rows = {"paper": dict(heldout(args, None, args.out / "heldout_paper.json"))}
  for margin in args.margins:
    name = member_name(margin)
    tune(args, margin, args.out / name)
    report = json.loads((args.out / name / "report.json").read_text())
    rows["paper"].update(report_columns(report, "paper"))
    rows[name] = dict(heldout(args, args.out / name / "gains.json",
                              args.out / f"heldout_{name}.json"),
                      **report_columns(report, "tuned"))
    text = table(rows, args.heldout_size or "spec's")
    (args.out / "tradeoff.md").write_text(text + "\n")
    print(text, flush=True)
  families = {args.label or args.out.name: rows}
  families.update({label: collected_rows(Path(folder)) for folder, label in args.compare})
  plot(families, args.out / "tradeoff.png")


if __name__ == "__main__":
  main()

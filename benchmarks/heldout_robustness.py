"""ASMC gain sets on the held-out Monte-Carlo, as trained and outside the training conditions.

For the paper's gains and each given gains file (``asmc tune``'s ``gains.json``, or one
written by hand), runs ``sweeps/monte_carlo.toml`` (phi ~ U[0.3, 1]^6, one random +-10%
plant per sample, 4 s, float64; the ASMC row only) three times through the ``asmc sweep``
command line, as a user would:

- ``nominal``: the spec as shipped (dt = 1 ms);
- ``dt/2``: the same samples at dt = 0.5 ms (gains that lean on the sampling move);
- ``+-15%``: plants with U[-15%, +15%] errors, outside the +-10% of the spec.

Prints one markdown table per condition (in-band share, median / p95 / worst max |e|, mean
and median chattering (sum_j TV(tau_j), over the 4 s and over t >= 1 s, without the
start-up transient), mean and worst max |tau|, the largest dt max(psi_hat / a, alpha), diverged) and
writes ``<out>/heldout_robustness.md`` and ``.json``. Resumable: a condition whose summary
exists is not rerun.

  python benchmarks/heldout_robustness.py --out runs/heldout --size 1000 \
      bounded=runs/asmc_bounded/gains.json
"""

import argparse
import json
import re
import sys
from pathlib import Path

from tuning_curves import _fmt  # pylint: disable=import-error
from tuning_tradeoff import run  # pylint: disable=import-error

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "sweeps" / "monte_carlo.toml"
KEYS = ("share_within", "median_max_error", "p95_max_error", "max_max_error",
        "mean_chattering", "median_chattering", "mean_steady_chattering",
        "median_steady_chattering", "mean_max_tau", "max_max_tau", "max_stability_ratio",
        "diverged")
CONDITIONS = {"nominal": {}, "dt/2": {"dt": "0.0005"}, "+-15%": {"levels": "[0.15]"}}
SLUGS = {"nominal": "nominal", "dt/2": "dt_half", "+-15%": "plants_15"}  # file names


def variant_spec(condition: str, folder: Path) -> Path:
  """monte_carlo.toml with the ASMC controller only and ``condition``'s changes."""
  text = SPEC.read_text()
  text = re.sub(r'^names = \[.*\]$', 'names = ["asmc"]', text, flags=re.M)
  for key, value in CONDITIONS[condition].items():
    text, count = re.subn(rf"^{key} = [^#\n]*", f"{key} = {value} ", text, flags=re.M)
    if count != 1:
      raise RuntimeError(f"{SPEC} has {count} lines '{key} = ...'; expected one")
  path = folder / f"monte_carlo_{SLUGS[condition]}.toml"
  path.write_text(text)
  return path


def heldout(spec: Path, gains, size: int, summary: Path, log: Path) -> dict:
  """The ``asmc`` row of the sweep's summary (runs the sweep unless ``summary`` exists)."""
  if not summary.exists():
    store = summary.with_suffix(".zarr")
    command = [sys.executable, "-m", "asmc_jax.cli.main", "sweep", str(spec), "--out",
               str(store), "--size", str(size), "--summary-json", str(summary), "--no-progress"]
    if gains is not None:
      command += ["--gains", str(gains)]
    run(command, log)
  return dict(json.loads(summary.read_text())["summary"]["controllers"]["asmc"])


def table(rows: dict) -> str:
  lines = ["| gains | " + " | ".join(KEYS) + " |", "|---" * (len(KEYS) + 1) + "|"]
  for name, row in rows.items():
    lines.append(f"| {name} | " + " | ".join(_fmt(row.get(k)) for k in KEYS) + " |")
  return "\n".join(lines)


def _relative(path: Path) -> str:
  return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("gains", nargs="*", help="NAME=PATH of a gains file (the paper's "
                      "gains are always the first row)")
  parser.add_argument("--out", required=True)
  parser.add_argument("--size", type=int, default=1000, help="Monte-Carlo samples")
  parser.add_argument("--conditions", nargs="+", default=list(CONDITIONS),
                      choices=list(CONDITIONS))
  args = parser.parse_args(argv)
  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  sets = {"paper": None}
  for item in args.gains:
    name, sep, path = item.partition("=")
    if not sep or not Path(path).is_file():
      parser.error(f"gains {item!r}: expected NAME=PATH of an existing gains file")
    sets[name] = Path(path).resolve()
  results, text = {}, []
  for condition in args.conditions:
    spec = variant_spec(condition, out)
    rows = {}
    for name, gains in sets.items():
      stem = f"{name}_{SLUGS[condition]}"
      rows[name] = heldout(spec, gains, args.size, out / f"{stem}.json", out / "sweeps.log")
    results[condition] = rows
    block = (f"### {condition} ({args.size} samples of {SPEC.name}, ASMC, float64)\n\n"
             + table(rows))
    print("\n" + block, flush=True)
    text.append(block)
  (out / "heldout_robustness.md").write_text("\n\n".join(text) + "\n")
  (out / "heldout_robustness.json").write_text(json.dumps(
      {"size": args.size, "results": results,
       "gains": {k: None if v is None else _relative(v) for k, v in sets.items()}},
      indent=1))


if __name__ == "__main__":
  main()

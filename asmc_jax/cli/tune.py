"""``asmc tune CONFIG --out DIR``: tune SMC / ASMC gains by gradient descent.

Writes ``DIR/gains.json`` (format asmc-jax-gains/1, for ``--gains FILE``),
``DIR/loss_curve.png``, ``DIR/report.json`` and ``DIR/log.jsonl`` (one JSON
line per optimisation step, written as it runs), and prints a before/after
table (the paper's gains vs the tuned ones) on the held-out validation batch
and on the paper's three cases. See ``tuning/*.toml`` for configs.
"""

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import time

from asmc_jax.model import paper
from asmc_jax.spec import schema


def add_parser(subparsers) -> None:
  parser = subparsers.add_parser(
      "tune", help="tune controller gains by gradient descent through the rollout, or CMA-ES",
      description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("config", help="tuning config, a TOML file (see tuning/)")
  parser.add_argument("--out", required=True, help="output folder (created if missing)")
  parser.add_argument("--quick", action="store_true",
                      help="apply the config's [quick] table: a size that runs in CPU minutes")
  parser.add_argument("--steps", type=int, default=None,
                      help="number of optimisation steps (default: optimizer.steps)")
  parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                      help="override a config entry, after --quick (repeatable; e.g. "
                           "--set batch.train=32 --set rollout.horizon=2.0)")
  parser.add_argument("--optimizer", default=None,
                      choices=("adam", "adamw", "sgd", "cmaes"),
                      help="replaces optimizer.name (cmaes: the gradient-free baseline on the "
                           "same loss)")
  parser.add_argument("--max-seconds", type=float, default=None,
                      help="stop after this much tuning wall time (replaces "
                           "optimizer.max_seconds; 0: no limit)")
  parser.add_argument("--robot", default=None, metavar="NAME|FILE",
                      help="robot replacing the config's robot: a shipped model (irb120, ur5e, "
                           "panda) or an MJCF / URDF file (relative to the working directory)")
  parser.add_argument("--init", default=None, metavar="FILE|NAME",
                      help="initial gains from a gains file (relative to the working "
                           "directory; e.g. OUT/starting_gains.json of `asmc paper --gains "
                           "auto`) or a shipped set: replaces [init] file")
  parser.add_argument("--cpu-devices", type=int, default=None,
                      help="JAX devices the CPU is split into, each running its share of the "
                           "scenarios (default: one per core; no effect on a GPU)")
  parser.add_argument("--no-progress", action="store_true",
                      help="no progress bar (the per-step lines are still printed)")
  parser.set_defaults(run=run)


def _step_noun(spec) -> str:
  return "CMA-ES generations" if spec.optimizer.name == "cmaes" else "steps"


def _peek_dtype(path: str, quick: bool, entries: dict) -> str:
  """The spec's dtype, read before JAX starts (``set_dtype`` must come first)."""
  config, _ = schema.load_toml(path)
  dtype = config.get("dtype", "float32")
  if quick and isinstance(config.get("quick"), dict):
    dtype = config["quick"].get("dtype", dtype)
  return entries.get("dtype", dtype)


def _fmt(value) -> str:
  if isinstance(value, bool):
    return str(value)
  if isinstance(value, int):
    return str(value)
  if isinstance(value, float):
    if value != value:
      return "nan"
    return f"{value:.4g}"
  return str(value)


def _table(header: list[str], rows: list[list]) -> str:
  cells = [header] + [[_fmt(c) for c in row] for row in rows]
  widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
  lines = ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in
                     enumerate(zip(row, widths))) for row in cells]
  lines.insert(1, "  ".join("-" * w for w in widths))
  return "\n".join(lines)


def run(args) -> int:
  # pylint: disable=import-outside-toplevel
  from asmc_jax.cli.main import configure_runtime, set_dtype
  from asmc_jax.cli.progress import Ticker

  if not os.path.isfile(args.config):
    raise FileNotFoundError(f"no such config file: {args.config}")
  if args.steps is not None and args.steps < 0:
    raise ValueError(f"--steps={args.steps} is not allowed; it must be an integer >= 0")
  entries = {}
  for assignment in args.set:
    entries = schema.merge(entries, schema.parse_assignment(assignment))
  if args.init is not None:
    from asmc_jax.io.gains import SHIPPED
    if args.init not in SHIPPED and not os.path.isfile(args.init):
      raise FileNotFoundError(f"--init {args.init}: no such file (nor a shipped set: "
                              f"{', '.join(SHIPPED)})")
    init = args.init if args.init in SHIPPED else os.path.abspath(args.init)
    entries = schema.merge(entries, {"init": {"file": init}})
  set_dtype(_peek_dtype(args.config, args.quick, entries))
  configure_runtime(args.cpu_devices)
  from tqdm import tqdm
  from asmc_jax import tuning
  from asmc_jax.io import gains as gains_io
  from asmc_jax.viz import plotting

  spec = tuning.load_spec(args.config, quick=args.quick, steps=args.steps, robot=args.robot,
                          overrides=entries)
  optimizer = {k: v for k, v in (("name", args.optimizer), ("max_seconds", args.max_seconds))
               if v is not None}
  if optimizer:
    spec = dataclasses.replace(spec, optimizer=dataclasses.replace(spec.optimizer, **optimizer))
    tuning.check_spec(spec)
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  print(f"tuning {spec.controller.upper()} gains {list(spec.params.tune)} of "
        f"{spec.robot.describe()}"
        f"{' (shared: ' + ', '.join(spec.params.shared) + ')' if spec.params.shared else ''}: "
        f"{spec.train_size} training / {spec.validation_size} validation rollouts, "
        f"horizon {spec.rollout.horizon} s, dt {spec.rollout.dt} s, "
        f"{spec.optimizer.steps} {_step_noun(spec)}, {spec.loss.risk} risk, "
        f"{spec.dtype}, engine {tuning.resolve_engine(spec)}", flush=True)
  started = time.perf_counter()
  run_started = getattr(args, "started", started)  # set by main: the command's start
  log = open(out / "log.jsonl", "w", encoding="utf-8")  # pylint: disable=consider-using-with
  compiling = Ticker("compiling the loss, its gradient and the validation rollout "
                     "(with the first step)", enabled=not args.no_progress).begin()
  bars = []

  def progress(r):
    if not bars:
      compiling.stop()
      bars.append(tqdm(total=spec.optimizer.steps, initial=r.step - 1, unit=" step",
                       desc="tuning", file=sys.stderr, disable=args.no_progress,
                       dynamic_ncols=True))
    log.write(json.dumps(tuning.step_log_line(r, time.perf_counter() - run_started)) + "\n")
    log.flush()
    val = f"{r.val_loss:.5g}" if r.val_loss is not None else "-"
    status = "" if r.accepted else "  rejected (non-finite loss or gradient)"
    if r.dropped:
      status += f"  ({r.dropped} rollouts steered by the penalty alone)"
    if any(spec.loss.budgets):
      status += "  budgets g " + ", ".join(f"{g:+.3g}" for g in r.violation)
      if spec.loss.constraint == "augmented_lagrangian":
        status += " lambda " + ", ".join(f"{m:.3g}" for m in r.multipliers)
    size = "sigma" if spec.optimizer.name == "cmaes" else "|grad|"
    bars[0].write(f"step {r.step:4d}/{spec.optimizer.steps}  loss {r.loss:.5g}  val {val}  "
                  f"(penalty {r.stability_penalty:.3g}, dt psi/a {r.max_stability_ratio:.3g})"
                  f"  {size} {r.grad_norm:.3g}  step {r.step_time:.2f} s + val "
                  f"{r.val_time:.2f} s{status}", file=sys.stdout)
    sys.stdout.flush()
    bars[0].update(1)
    bars[0].set_postfix_str(f"loss {r.loss:.4g}, val {val}", refresh=False)

  try:
    result = tuning.tune(spec, on_step=progress)
  finally:
    for bar in bars:
      bar.close()
    log.close()
  compiling.stop()  # stopped at the first step, unless there were none
  tuning_s = time.perf_counter() - started
  metadata = tuning.run_metadata(spec, result, args.config, args.quick)
  gains_io.save_gains(out / "gains.json", {spec.controller: result.gains}, metadata)
  checking = Ticker("evaluating the gains: validation batch, dt/2, the paper's cases",
                    enabled=not args.no_progress).begin()
  comparison = tuning.compare(spec, result)
  checking.stop()
  print(f"\nstopped: {result.stop_reason}; best validation loss at step {result.best_step}; "
        f"tuning {tuning_s:.1f} s (compilation included), "
        f"{time.perf_counter() - run_started:.1f} s wall so far")
  _print_comparison(spec, comparison)

  plotting.save_png(plotting.tuning_history_figure(result.history, result.initial_val_loss),
                    out / "loss_curve.png", dpi=120)
  report = tuning.run_report(spec, result, comparison, metadata, tuning_s,
                             time.perf_counter() - run_started)
  (out / "report.json").write_text(json.dumps(report, indent=1, default=str) + "\n")
  print(f"wrote {out / 'gains.json'}, {out / 'loss_curve.png'}, {out / 'report.json'}, "
        f"{out / 'log.jsonl'}")
  print(f"wall time {time.perf_counter() - run_started:.1f} s (start-up, compilation, tuning "
        f"and checks), of which tuning {tuning_s:.1f} s")
  return 0


def _print_comparison(spec, comparison) -> None:
  """The before/after tables, the warnings (stderr) and the discrete-time line."""
  import numpy as np  # pylint: disable=import-outside-toplevel

  names = list(comparison.gains)
  validation_rows, half_dt, cases = (comparison.validation, comparison.half_dt,
                                     comparison.paper_cases)
  print(f"\nvalidation batch ({spec.validation_size} held-out scenarios):")
  keys = ["loss", "performance", "in_band", "ise", "soft_max", "effort", "chattering",
          "max_abs_error", "p95_max_abs_error", "worst_max_abs_error", "max_abs_tau",
          "diverged", "max_stability_ratio"]
  print(_table(["metric"] + names, [[k] + [validation_rows[n][k] for n in names]
                                    for k in keys]))
  if comparison.stress:
    print(f"\nstress: {spec.validation_size} fresh scenarios with plant errors of "
          f"+-{spec.stress_parameter_error:.0%} (training: "
          f"+-{spec.scenarios.parameter_error:.0%})")
    stress_keys = ["loss", "in_band", "max_abs_error", "p95_max_abs_error",
                   "worst_max_abs_error", "chattering", "diverged"]
    print(_table(["metric"] + names, [[k] + [comparison.stress[n][k] for n in names]
                                      for k in stress_keys]))
  rows = [["performance at dt"] + [half_dt[n]["performance"] for n in names],
          ["performance at dt/2"] + [half_dt[n]["performance_half_dt"] for n in names],
          ["relative change"] + [half_dt[n]["relative_change"] for n in names]]
  print(_table([f"dt halved ({spec.rollout.dt / 2:g} s)"] + names, rows))
  print(f"\npaper cases, plant = nominal x {paper.PLANT_SCALE}: max |e| [rad] "
        f"for t >= {paper.TRANSIENT:g} s (horizon {spec.paper_horizon} s)")
  joints = range(1, spec.robot.num_joints + 1)
  rows = []
  for case in paper.CASES:
    for n in names:
      flag = " (diverged)" if cases[n][f"{case}_diverged"] else ""
      rows.append([f"{case} {n}{flag}"] + cases[n][case] + [max(cases[n][case])])
  print(_table(["case, gains"] + [f"e{j}" for j in joints] + ["max"], rows))
  print("\ngains:")
  fields = [f for f in comparison.gains["paper"]._fields
            if getattr(comparison.gains["paper"], f) is not None]  # psi_max: if any bounds
  rows = [[f"{field} {n}"] + np.asarray(getattr(comparison.gains[n], field)).tolist()
          for field in fields for n in names]
  print(_table(["field, gains"] + [f"j{j}" for j in joints], rows))
  for w in comparison.warnings:
    print(f"warning: {w}", file=sys.stderr)
  tuned_dt, tuned_half = comparison.discrete_time["tuned"], half_dt["tuned"]
  print(f"\ndiscrete-time check: tuned dt max(psi/a, alpha) = {tuned_dt['max_ratio']:.3g} "
        f"(margin {spec.loss.stability_margin}, limit 2); performance change with dt/2 "
        f"{tuned_half['relative_change']:.2%}")

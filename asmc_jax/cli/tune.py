"""``asmc tune CONFIG --out DIR``: tune SMC / ASMC gains by gradient descent.

Writes ``DIR/gains.json`` (format asmc-jax-gains/1, for ``--gains FILE``),
``DIR/loss_curve.png``, ``DIR/report.json`` and ``DIR/log.jsonl`` (one JSON
line per optimisation step, written as it runs), and prints a before/after
table (the paper's gains vs the tuned ones) on the held-out validation batch
and on the paper's three cases. See ``tuning/*.toml`` for configs.
"""

import argparse
import json
import os
import pathlib
import sys
import time
import tomllib


def add_parser(subparsers) -> None:
  parser = subparsers.add_parser(
      "tune", help="tune controller gains by gradient descent through the rollout",
      description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("config", help="tuning config, a TOML file (see tuning/)")
  parser.add_argument("--out", required=True, help="output folder (created if missing)")
  parser.add_argument("--quick", action="store_true",
                      help="apply the config's [quick] table: a size that runs in CPU minutes")
  parser.add_argument("--steps", type=int, default=None,
                      help="number of optimisation steps (default: optimizer.steps)")
  parser.add_argument("--cpu-devices", type=int, default=None,
                      help="JAX devices the CPU is split into, each running its share of the "
                           "scenarios (default: one per core; no effect on a GPU)")
  parser.add_argument("--no-progress", action="store_true",
                      help="no progress bar (the per-step lines are still printed)")
  parser.set_defaults(run=run)


def _peek_dtype(path: str, quick: bool) -> str:
  with open(path, "rb") as f:
    try:
      config = tomllib.load(f)
    except tomllib.TOMLDecodeError as err:
      raise ValueError(f"{path} is not valid TOML: {err}") from None
  dtype = config.get("dtype", "float32")
  if quick and isinstance(config.get("quick"), dict):
    dtype = config["quick"].get("dtype", dtype)
  return dtype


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


def plot_loss_curve(history, path, initial_val_loss=None) -> None:
  """Training and validation loss against the optimisation step (log scale)."""
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

  fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
  steps = [r.step for r in history]
  ax.plot(steps, [r.loss for r in history], label="training (before the step)")
  val = [(r.step, r.val_loss) for r in history if r.val_loss is not None]
  if initial_val_loss is not None:
    val.insert(0, (0, initial_val_loss))
  if val:
    ax.plot(*zip(*val), marker=".", label="validation (after the step)")
  rejected = [r.step for r in history if not r.accepted]
  for step in rejected:
    ax.axvline(step, color="tab:red", alpha=0.3, lw=0.8)
  ax.set_xlabel("optimisation step")
  ax.set_ylabel("loss (risk of normalised costs)")
  if all(r.loss > 0 for r in history) and all(v > 0 for _, v in val):
    ax.set_yscale("log")
  ax.grid(True, which="both", alpha=0.3)
  ax.legend()
  fig.tight_layout()
  fig.savefig(path)
  plt.close(fig)


def step_log_line(record, wall_s: float) -> dict:
  """One line of ``log.jsonl``: a ``tuning.StepRecord`` and the wall time since start [s]."""
  line = dict(record._asdict())
  line["step_s"], line["val_s"] = line.pop("step_time"), line.pop("val_time")
  line["wall_s"] = wall_s
  return line


def run(args) -> int:
  # pylint: disable=import-outside-toplevel
  from asmc_jax.cli.main import configure_runtime, set_dtype
  from asmc_jax.cli.progress import Ticker

  if not os.path.isfile(args.config):
    raise FileNotFoundError(f"no such config file: {args.config}")
  if args.steps is not None and args.steps < 0:
    raise ValueError(f"--steps={args.steps} is not allowed; it must be an integer >= 0")
  set_dtype(_peek_dtype(args.config, args.quick))
  configure_runtime(args.cpu_devices)
  import numpy as np
  from tqdm import tqdm
  from asmc_jax import gains_io, tuning

  spec = tuning.load_spec(args.config, quick=args.quick, steps=args.steps)
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  print(f"tuning {spec.controller.upper()} gains {list(spec.params.tune)}"
        f"{' (shared: ' + ', '.join(spec.params.shared) + ')' if spec.params.shared else ''}: "
        f"{spec.train_size} training / {spec.validation_size} validation rollouts, "
        f"horizon {spec.rollout.horizon} s, dt {spec.rollout.dt} s, "
        f"{spec.optimizer.steps} steps, {spec.loss.risk} risk, {spec.dtype}", flush=True)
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
    log.write(json.dumps(step_log_line(r, time.perf_counter() - run_started)) + "\n")
    log.flush()
    val = f"{r.val_loss:.5g}" if r.val_loss is not None else "-"
    status = "" if r.accepted else "  rejected (non-finite loss or gradient)"
    if r.dropped:
      status += f"  ({r.dropped} rollouts steered by the penalty alone)"
    bars[0].write(f"step {r.step:4d}/{spec.optimizer.steps}  loss {r.loss:.5g}  val {val}  "
                  f"(penalty {r.stability_penalty:.3g}, dt psi/a {r.max_stability_ratio:.3g})"
                  f"  |grad| {r.grad_norm:.3g}  step {r.step_time:.2f} s + val "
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
  checking = Ticker("evaluating the gains: validation batch, dt/2, the paper's cases",
                    enabled=not args.no_progress).begin()
  model, reference, _, _, _ = tuning.setup(spec)
  paper = tuning.paper_gains(spec.controller, model.mass.dtype)
  candidates = {"paper": paper}
  initial = result.initial_gains
  if not all(np.allclose(getattr(initial, f), getattr(paper, f)) for f in paper._fields):
    candidates["initial"] = initial
  candidates["tuned"] = result.gains

  validation_rows, discrete, half_dt, cases = {}, {}, {}, {}
  for name, gains in candidates.items():
    loss, aux = tuning.evaluate(gains, result.val, model, reference, result.normalizers,
                                spec.rollout, spec.loss)
    validation_rows[name] = tuning.summarize(aux, float(loss))
    discrete[name] = tuning.discrete_time_report(gains, aux, spec.rollout.dt,
                                                 spec.loss.stability_margin)
    half_dt[name] = tuning.half_dt_check(gains, result.val, model, reference,
                                         result.normalizers, spec)
    cases[name] = tuning.evaluate_paper_cases(gains, model, reference, spec)

  checking.stop()
  names = list(candidates)
  print(f"\nstopped: {result.stop_reason}; best validation loss at step {result.best_step}; "
        f"tuning {tuning_s:.1f} s (compilation included), "
        f"{time.perf_counter() - run_started:.1f} s wall so far")
  print(f"\nvalidation batch ({spec.validation_size} held-out scenarios):")
  keys = ["loss", "performance", "ise", "soft_max", "effort", "chattering", "max_abs_error",
          "worst_max_abs_error", "max_abs_tau", "diverged", "max_stability_ratio"]
  print(_table(["metric"] + names, [[k] + [validation_rows[n][k] for n in names]
                                    for k in keys]))
  rows = [["performance at dt"] + [half_dt[n]["performance"] for n in names],
          ["performance at dt/2"] + [half_dt[n]["performance_half_dt"] for n in names],
          ["relative change"] + [half_dt[n]["relative_change"] for n in names]]
  print(_table([f"dt halved ({spec.rollout.dt / 2:g} s)"] + names, rows))
  print(f"\npaper cases, plant = nominal x {tuning.PAPER_PLANT_SCALE}: max |e| [rad] "
        f"for t >= 1 s (horizon {spec.paper_horizon} s)")
  rows = []
  for case in ("normal", "case1", "case2"):
    for n in names:
      flag = " (diverged)" if cases[n][f"{case}_diverged"] else ""
      rows.append([f"{case} {n}{flag}"] + cases[n][case] + [max(cases[n][case])])
  print(_table(["case, gains"] + [f"e{j + 1}" for j in range(6)] + ["max"], rows))
  print("\ngains:")
  rows = [[f"{field} {n}"] + np.asarray(getattr(candidates[n], field)).tolist()
          for field in paper._fields for n in names]
  print(_table(["field, gains"] + [f"j{j + 1}" for j in range(6)], rows))

  tuned_dt = discrete["tuned"]
  warnings = []
  if not tuned_dt["within_margin"]:
    warnings.append(f"tuned gains exceed the discrete-time margin: dt max(psi/a, alpha) = "
                    f"{tuned_dt['max_ratio']:.3g} > {spec.loss.stability_margin} "
                    "(the sampled loop is unstable at 2)")
  if not half_dt["tuned"]["ok"]:
    warnings.append(f"the tuned performance changes by "
                    f"{half_dt['tuned']['relative_change']:.1%} "
                    f"with dt halved (tolerance {spec.half_dt_tolerance:.0%}): the gains "
                    "may rely on the sampling")
  for w in warnings:
    print(f"warning: {w}", file=sys.stderr)
  print(f"\ndiscrete-time check: tuned dt max(psi/a, alpha) = {tuned_dt['max_ratio']:.3g} "
        f"(margin {spec.loss.stability_margin}, limit 2); performance change with dt/2 "
        f"{half_dt['tuned']['relative_change']:.2%}")

  metadata = dict(
      config=os.path.abspath(args.config), quick=args.quick, controller=spec.controller,
      tuned=list(spec.params.tune), shared=list(spec.params.shared),
      initial_val_loss=result.initial_val_loss, best_val_loss=result.best_val_loss,
      best_step=result.best_step, steps_run=len(result.history),
      horizon=spec.rollout.horizon, dt=spec.rollout.dt, switching=spec.rollout.switching)
  gains_io.save_gains(out / "gains.json", {spec.controller: result.gains}, metadata)
  plot_loss_curve(result.history, out / "loss_curve.png", result.initial_val_loss)
  step_times = [r.step_time for r in result.history]
  report = dict(
      metadata=metadata,
      spec=tuning.spec_to_dict(spec),
      stop_reason=result.stop_reason,
      tuning_seconds=tuning_s,
      wall_seconds=time.perf_counter() - run_started,
      median_step_seconds=float(np.median(step_times[1:] or step_times or [float("nan")])),
      first_step_seconds=step_times[0] if step_times else None,
      median_validation_seconds=float(np.median([r.val_time for r in result.history]))
      if result.history else None,
      normalizers=np.asarray(result.normalizers).tolist(),
      history=[r._asdict() for r in result.history],
      gains={n: gains_io.gains_to_dict(g) for n, g in candidates.items()},
      validation=validation_rows, half_dt=half_dt, discrete_time=discrete,
      paper_cases=cases, warnings=warnings)
  (out / "report.json").write_text(json.dumps(report, indent=1, default=str) + "\n")
  print(f"wrote {out / 'gains.json'}, {out / 'loss_curve.png'}, {out / 'report.json'}, "
        f"{out / 'log.jsonl'}")
  print(f"wall time {time.perf_counter() - run_started:.1f} s (start-up, compilation, tuning "
        f"and checks), of which tuning {tuning_s:.1f} s")
  return 0

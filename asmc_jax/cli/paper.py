"""``asmc paper --out DIR``: the paper's case study, Figs. 2-11 and a summary table.

``--robot NAME|FILE`` runs the same protocol on another arm (a shipped model
or an MJCF / URDF file, ``asmc_jax.io.loaders.load_robot``). The exit status is
0 whenever the study ran and its outputs were written, whatever the claims
say (each claim's outcome is printed and stored in summary.json); 2 for bad
input (an unreadable or unsupported model, a bad option).
"""

import argparse
import json
import math
import os
import sys
import threading
import time
from typing import Optional

from asmc_jax.model import paper
from asmc_jax.cli.main import (DTYPES, INTEGRATORS, PLANTS, SWITCHINGS, choices_metavar,
                               configure_runtime, set_dtype)

def add_parser(subparsers) -> None:
  parser = subparsers.add_parser(
      "paper", help="reproduce the paper's case study (Figs. 2-11, summary table)",
      description="Runs normal / case 1 / case 2 x SMC / ASMC in one batched call "
                  "and writes Figs. 2-11 and a summary table into --out.\n"
                  "With --robot another arm runs the same protocol (its joint ranges set the "
                  "reference); the paper's claims, which are about the IRB 120, are then "
                  "reported as checked on that arm.\n"
                  "Exit status: 0 when the study ran and wrote its outputs, whether or not "
                  "the claims hold (see summary.json); 2 for bad input.")
  parser.add_argument("--out", required=True, help="output folder (created if missing)")
  parser.add_argument("--robot", default="irb120", metavar="NAME|FILE",
                      help="the arm: irb120 (the paper's), ur5e, panda, or an MJCF (.xml) or "
                           "URDF file of a serial revolute arm")
  parser.add_argument("--tool", default=None, metavar="SITE",
                      help="site or body of the model file that is the tool frame (default: "
                           "the first of tool, tool0, flange, tcp, ee_link, end_effector, "
                           "attachment_site, pinch_site; else the one body welded below the "
                           "last link; else the last joint)")
  parser.add_argument("--tip", default=None, metavar="BODY",
                      help="cut the chain at this body of the model file: the joints below "
                           "it (a gripper's) and off its path are welded at the file's pose")
  parser.add_argument("--base", default=None, metavar="BODY",
                      help="start the chain at this body of the model file: the joints above "
                           "it, its own and those off its subtree are welded at the file's "
                           "pose")
  parser.add_argument("--lock", nargs="+", default=None, metavar="JOINT[=RAD]",
                      help="freeze these hinges of the model file, at the file's pose or at "
                           "the angle given")
  parser.add_argument("--plant", default="jax", metavar=choices_metavar(PLANTS),
                      help="plant backend")
  parser.add_argument("--dtype", default="float32", metavar=choices_metavar(DTYPES),
                      help="floating-point precision of the simulation")
  parser.add_argument("--gains", default=None, metavar="FILE|NAME|auto",
                      help="gains replacing the paper's: a JSON gains file (from `asmc tune`), "
                           "a shipped set's name, or 'auto' (sized to the arm by "
                           "control.starting_gains; written to OUT/starting_gains.json)")
  parser.add_argument("--plant-error", type=float, default=0.1,
                      help="relative error of the plant's masses, centroids and inertias")
  parser.add_argument("--switching", default="sat", metavar=choices_metavar(SWITCHINGS),
                      help="switching function of the sliding mode controllers")
  parser.add_argument("--integrator", default="rk4", metavar=choices_metavar(INTEGRATORS),
                      help="plant integrator")
  parser.add_argument("--dt", type=float, default=1e-3, help="control and plant step [s]")
  parser.add_argument("--horizon", type=float, default=4.0, help="simulated time [s]")
  parser.add_argument("--transient", type=float, default=paper.TRANSIENT,
                      help="start of the max |e| window [s]")
  parser.add_argument("--no-figures", action="store_true", help="write the table only")
  parser.set_defaults(run=run)


def _config(args):
  from asmc_jax.engines.config import RolloutConfig  # pylint: disable=import-outside-toplevel

  return RolloutConfig(dt=args.dt, horizon=args.horizon, integrator=args.integrator,
                       switching=args.switching, plant=args.plant,
                       transient=args.transient, record_every=1)


def _load_gains(path, dtype, robot=None):
  """The gains file's gains, by controller, for ``robot`` (None: the paper's IRB 120)."""
  if path is None or path == "auto":
    return path
  from asmc_jax.io.gains import SHIPPED, load_gains  # pylint: disable=import-outside-toplevel
  if path not in SHIPPED and not os.path.isfile(path):
    raise FileNotFoundError(f"--gains {path}: no such file (nor a shipped set: "
                            f"{', '.join(SHIPPED)})")

  num_joints = paper.NUM_JOINTS if robot is None else robot.robot.num_joints
  name = "irb120" if robot is None else robot.name
  loaded = load_gains(path, dtype=dtype, num_joints=num_joints, robot=name)
  renamed = {name.upper(): g for name, g in loaded.items()}
  unknown = set(renamed) - {"SMC", "ASMC"}
  if unknown:
    raise ValueError(f"gains file {path} names controllers {sorted(unknown)}; allowed: smc, asmc")
  return renamed


def _warm_up_figures() -> None:
  from asmc_jax.viz import plotting  # pylint: disable=import-outside-toplevel

  plotting.warm_up()


def write_figures(study, out: str) -> list[str]:
  """Writes the paper's Figs. 2-11 (and two extra summaries) as PNG into ``out``.

  On an arm other than the paper's, the titles name it and the panels its joints.
  """
  import jax  # pylint: disable=import-outside-toplevel
  from asmc_jax.viz import plotting  # pylint: disable=import-outside-toplevel

  other = None if study.is_paper else study.robot_name
  names = None if study.is_paper else study.joint_names
  on = "" if other is None else f", {other}"
  figures = plotting.paper_figures(study.labels, study.result.series, robot_name=other,
                                   joint_names=names)
  figures["max_error_summary"] = plotting.max_error_bars_figure(
      study.table,
      f"max |e| after the transient, per joint (dotted: {paper.TRACKING_BAND} rad){on}")
  asmc2 = study.labels.index(("case2", "ASMC"))
  figures["psi_hat_case2"] = plotting.adaptive_gains_figure(
      jax.tree.map(lambda x: x[asmc2], study.result.series), f"ASMC adaptive gains, case 2{on}",
      joint_names=names)
  written = []
  for stem, fig in figures.items():
    path = os.path.join(out, f"{stem}.png")
    plotting.save_png(fig, path, dpi=100)
    written.append(path)
  return written


def write_starting_gains(study, out: str) -> dict:
  """Writes ``OUT/starting_gains.json`` (``--gains auto``'s gains, format asmc-jax-gains/1,
  usable as ``--gains FILE``) and returns what summary.json records of them."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  from asmc_jax.io import gains as gains_io  # pylint: disable=import-outside-toplevel

  starting = study.starting
  why = dict(rule="asmc_jax.control.starting_gains",
             disturbance=np.asarray(starting.disturbance).tolist(),
             effective_gain=np.asarray(starting.effective_gain).tolist(),
             predicted_error=np.asarray(starting.predicted_error).tolist(),
             design_phi=np.asarray(starting.design_phi).tolist(),
             dt=study.config.dt, horizon=study.config.horizon, plant_error=study.plant_error)
  path = os.path.join(out, "starting_gains.json")
  gains_io.save_gains(path, {"smc": starting.smc, "asmc": starting.asmc},
                      metadata=dict(why, robot=dict(name=study.robot_name,
                                                    num_joints=len(study.joint_names))))
  return dict(why, file="starting_gains.json",
              smc=gains_io.gains_to_dict(starting.smc), asmc=gains_io.gains_to_dict(starting.asmc))


def _locks(items) -> Optional[dict]:
  """``--lock NAME[=RAD] ...`` as {name: angle or None}."""
  from asmc_jax.io import loaders  # pylint: disable=import-outside-toplevel
  return loaders.parse_locks(items)


def _load_robot(args):
  """``loaders.load_robot(--robot, --tool)``; its errors as ValueError (one line, status 2)."""
  from asmc_jax.io import loaders  # pylint: disable=import-outside-toplevel

  if args.robot == "irb120" and (args.tool, args.tip, args.lock, args.base) != (None,) * 4:
    raise ValueError("--tool, --base, --tip and --lock name parts of a model file; irb120 is "
                     "the paper's DH robot")
  try:
    return loaders.load_robot(args.robot, tool=args.tool, dtype=args.dtype, tip=args.tip,
                              lock=_locks(args.lock), base=args.base)
  except (ImportError, ValueError) as err:  # MuJoCo's parse errors span lines
    raise ValueError(f"--robot {args.robot}: {' '.join(str(err).split())}") from None


def _finite_or_none(values) -> list:
  return [[float(v) if math.isfinite(v) else None for v in row] for row in values]


def robot_summary(study, source: str, tool, tip=None, lock=None, base=None) -> dict:
  """The ``robot`` entry of summary.json for an arm other than the paper's."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  from asmc_jax.studies import paper_case as case_study  # pylint: disable=import-outside-toplevel

  if case_study.uses_paper_reference(study.joint_range):
    reference = dict(kind="eq. (24)")
  else:
    reference = dict(kind="range_reference", fraction=paper.RANGE_FRACTION,
                     max_amplitude=paper.MAX_AMPLITUDE,
                     unlimited_range=list(paper.UNLIMITED_RANGE))
  reference["formula"] = "q_d = offset + amplitude sin(omega t + phase)"
  reference.update({k: np.asarray(v).tolist() for k, v in study.reference._asdict().items()})
  return dict(
      name=study.robot_name, source=source, tool=tool, base=base, tip=tip, lock=lock,
      joint_names=list(study.joint_names),
      joint_range=_finite_or_none(np.asarray(study.joint_range, float)),
      reference=reference,
      q0=np.asarray(study.q0).tolist(), qd0=[0.0] * len(study.joint_names),
      fault_phi={case: list(paper.case_phi(case, len(study.joint_names)))
                 for case in paper.CASES},
      notes=list(study.notes))


def run(args: argparse.Namespace) -> int:
  start = time.perf_counter()
  set_dtype(args.dtype)
  configure_runtime("keep")  # the compilation cache; one batched call needs one device
  config = _config(args)
  out = args.out
  if os.path.exists(out) and not os.path.isdir(out):
    raise NotADirectoryError(f"--out {out} exists and is not a folder")
  loaded = _load_robot(args)
  gains = _load_gains(args.gains, args.dtype, loaded)
  from asmc_jax.studies import paper_case as case_study  # pylint: disable=import-outside-toplevel

  case_study.check_inputs(config, gains, args.plant_error, loaded)  # before anything is written
  os.makedirs(out, exist_ok=True)

  # Matplotlib, its fonts and renderer load in a thread while XLA compiles (GIL released).
  warm = threading.Thread(target=_warm_up_figures, daemon=True)
  if not args.no_figures:
    warm.start()
  study = case_study.run_case_study(config=config, gains=gains, plant_error=args.plant_error,
                                    dtype=args.dtype, robot=loaded)
  simulated = time.perf_counter()
  other = None if study.is_paper else study.robot_name
  table_md = case_study.format_table(study.table, config.transient, robot_name=other,
                                     joint_names=study.joint_names)
  claims = case_study.check_claims(study.table, checked_on=other)
  summary = dict(
      config=dict(dt=config.dt, horizon=config.horizon, integrator=config.integrator,
                  switching=config.switching, plant=config.plant,
                  transient=config.transient, dtype=args.dtype,
                  plant_error=args.plant_error, gains=args.gains),
      rows=study.table, claims=claims)
  if other is not None:  # the paper's summary.json stays as it was
    summary["robot"] = robot_summary(study, args.robot, args.tool, args.tip, _locks(args.lock),
                                     args.base)
  if study.starting is not None:
    summary["starting_gains"] = write_starting_gains(study, out)
  with open(os.path.join(out, "summary.json"), "w", encoding="utf-8") as f:
    json.dump(summary, f, indent=2)
  with open(os.path.join(out, "summary.md"), "w", encoding="utf-8") as f:
    f.write(table_md + "\n")
  print(table_md)
  print()
  if other is not None:
    print(f"The paper's claims are about the IRB 120; the same quantities checked on {other} "
          "(the exit status does not depend on them):")
  suffix = "" if other is None else f" on {other}"
  for c in claims:
    print(f"[{'holds' if c['holds'] else 'FAILS'}{suffix}] {c['claim']}: {c['detail']}")
  if not args.no_figures:
    warm.join()
    figures = write_figures(study, out)
    print(f"\nwrote {len(figures)} figures, summary.json and summary.md to {out}")
  total = time.perf_counter() - start
  print(f"simulation {simulated - start:.1f} s (compile included), total {total:.1f} s",
        file=sys.stderr)
  return 0

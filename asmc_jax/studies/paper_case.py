"""The paper's case study (Sec. 4): three fault cases x two controllers in one batch.

normal (phi = 1), case 1 (phi = 0.9) and case 2 (phi = [0.5, 0.8, 0.8, 0.5,
0.5, 0.5]), each with SMC (eq. 25) and ASMC (eqs. 8, 11), track eq. (24) on a
plant whose masses, centroids and inertia tensors are 10% off the controller's
nominal model, from q(0) = q'(0) = 0 at a 1 ms step.

The same protocol runs on any arm (``robot=``, e.g. a ``loaders.load_robot``
result), where the paper is silent on the details: the fault cases of
``paper.case_phi(case, n)``, the paper's gains on every joint, and, for an
arm with joint ranges, the reference ``trajectory.range_reference`` about the
middle of each range, started at q(0) = q_d(0), q'(0) = 0. The paper's claims
are about the IRB 120; ``check_claims`` reports the same quantities for
another arm, marked with the arm it was checked on.
"""

import warnings
from typing import Mapping, NamedTuple, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.control import controllers
from asmc_jax.control import starting_gains
from asmc_jax.model import paper
from asmc_jax.model import trajectory
from asmc_jax import validation
from asmc_jax.model.chain import SerialChain
from asmc_jax.model.faults import Fault
from asmc_jax.io.loaders import LoadedRobot
from asmc_jax.model.robot import INERTIAL_FIELDS, Robot, irb120
from asmc_jax.model.parameters import scale_parameters
from asmc_jax.engines.config import RolloutConfig, RolloutResult
from asmc_jax.engines.simulate import simulate
from asmc_jax.model.trajectory import paper_reference

CASES = paper.CASES
CONTROLLERS = ("SMC", "ASMC")
TRACKING_BAND = paper.TRACKING_BAND
MAX_PLANT_ERROR = 100.0  # a plant 101 x the nominal parameters
PAPER_ROBOT = "irb120"  # the name of the paper's arm (``loaders.load_robot``)
AUTO_GAINS = "auto"  # gains= value: ``starting_gains`` sized to the arm


class CaseStudy(NamedTuple):
  """Result of ``run_case_study``.

  Attributes:
    labels: (case, controller) of each batch entry, in batch order.
    result: batched ``RolloutResult`` (leading axis len(labels)).
    table: one row per label: case, controller, max_abs_error, rms_error,
      max_abs_tau (lists of n floats), diverged.
    config: the rollout options used.
    plant_error: the relative parameter error of the plant.
    robot_name: the arm's name (``PAPER_ROBOT`` for the paper's IRB 120).
    joint_names: n joint names.
    joint_range: (n, 2) joint limits [rad] (+-inf: unlimited) the reference used.
    reference: the ``Sinusoid`` q_d(t) tracked (eq. (24) for the IRB 120).
    q0: (n,) initial angles q_d(0) [rad] (q'(0) = 0).
    notes: what the model file holds that the simulation ignores (loader's notes).
    is_paper: whether this is the paper's arm and reference, so that its claims
      are the paper's own rather than checked on another arm.
    starting: the ``StartingGains`` of ``gains="auto"`` (what the rule chose and
      why), else None.
  """

  labels: tuple[tuple[str, str], ...]
  result: RolloutResult
  table: list[dict]
  config: RolloutConfig
  plant_error: float
  robot_name: str = PAPER_ROBOT
  joint_names: tuple[str, ...] = ()
  joint_range: Optional[np.ndarray] = None
  reference: object = None
  q0: Optional[np.ndarray] = None
  notes: tuple[str, ...] = ()
  is_paper: bool = True
  starting: Optional[starting_gains.StartingGains] = None


class StudyArm(NamedTuple):
  """The arm of a case study: a ``LoadedRobot`` as ``resolve_robot`` resolves it, and
  whether it is the paper's.

  Attributes:
    model: the nominal parameters (a ``Robot`` or a ``SerialChain``).
    name: the arm's name.
    joint_names: n names.
    joint_range: (n, 2) [rad] limits, +-inf where unlimited.
    notes: the loader's notes.
    is_paper: the paper's IRB 120 (DH ``Robot``, no ranges).
    velocity_limit: (n,) [rad/s] the file's joint speed limits (inf: none), or None.
  """

  model: object
  name: str
  joint_names: tuple[str, ...]
  joint_range: np.ndarray
  notes: tuple[str, ...]
  is_paper: bool
  velocity_limit: Optional[np.ndarray] = None


RobotLike = Union[None, Robot, SerialChain, LoadedRobot]


def resolve_robot(robot: RobotLike = None, joint_range=None, dtype=None) -> StudyArm:
  """The arm of ``run_case_study``'s ``robot`` and ``joint_range`` arguments.

  Args:
    robot: None (the paper's ``irb120()``), a ``LoadedRobot`` (its robot,
      name, joint names, ranges and notes), or a ``Robot`` / ``SerialChain``.
    joint_range: (n, 2) limits [rad] replacing the robot's (+-inf: unlimited).
    dtype: floating dtype of the model; the robot's own (or JAX's default) if None.

  Raises:
    ValueError: a robot of another type, or a joint_range of the wrong shape.
  """
  if robot is None:
    robot = LoadedRobot(irb120(dtype), PAPER_ROBOT, (), np.full((paper.NUM_JOINTS, 2),
                                                               [-np.inf, np.inf]), ())
  if not isinstance(robot, LoadedRobot):
    if not isinstance(robot, (Robot, SerialChain)):
      raise ValueError(f"robot of type {type(robot).__name__} is not allowed; give None (the "
                       "paper's IRB 120), an asmc_jax.LoadedRobot, a Robot or a SerialChain")
    robot = LoadedRobot(robot, "robot", (), np.full((robot.num_joints, 2), [-np.inf, np.inf]),
                        ())
  model = robot.robot
  if dtype is not None:
    model = jax.tree.map(lambda x: jnp.asarray(x, dtype), model)
  n = model.num_joints
  if np.ndim(model.mass) != 1:
    raise ValueError(f"robot must be one arm (mass of shape (n,)); got mass of shape "
                     f"{np.shape(model.mass)}")
  names = tuple(robot.joint_names) or tuple(f"joint{i + 1}" for i in range(n))
  ranges = np.asarray(robot.joint_range if joint_range is None else joint_range, float)
  if ranges.shape != (n, 2) or len(names) != n:
    raise ValueError(f"joint_range of shape {ranges.shape} and {len(names)} joint names are "
                     f"not allowed for a robot of {n} joints; give (n, 2) limits")
  is_paper = (robot.name == PAPER_ROBOT and isinstance(model, Robot)
              and not np.isfinite(ranges).any())
  notes = tuple(robot.notes)
  unlimited = [name for name, r in zip(names, ranges) if not np.all(np.isfinite(r))]
  if unlimited and not uses_paper_reference(ranges):
    low, high = paper.UNLIMITED_RANGE
    notes += (f"joints {unlimited} have no range: the reference takes [{low:.4g}, {high:.4g}] "
              "rad for them (paper.UNLIMITED_RANGE)",)
  return StudyArm(model, robot.name, names, ranges, notes, is_paper, robot.velocity_limit)


def speed_notes(reference, joint_names, velocity_limit) -> tuple[str, ...]:
  """A note (and a warning) naming the joints whose reference peak speed |A omega|
  exceeds the file's joint speed limit; empty where none does or nothing is known."""
  if velocity_limit is None or not isinstance(reference, trajectory.Sinusoid):
    return ()
  peak = np.abs(np.asarray(reference.amplitude, float) * np.asarray(reference.omega, float))
  over = [f"{name!r} {p:.3g} > {limit:.3g}"
          for name, p, limit in zip(joint_names, peak, np.asarray(velocity_limit, float))
          if p > limit]
  if not over:
    return ()
  note = ("the reference asks more speed than the file's joint velocity limits allow "
          f"(peak |A omega| rad/s): {', '.join(over)}; the limits are not enforced")
  warnings.warn(note)
  return (note,)


def reference_for(joint_range, dtype=None) -> trajectory.Sinusoid:
  """The reference of the case study on an arm with these joint ranges.

  Eq. (24) where no joint has a finite range and there are six joints (the
  paper's IRB 120, whose ranges the paper never uses); else
  ``trajectory.range_reference(joint_range)`` (an unlimited joint of another
  arm is given ``paper.UNLIMITED_RANGE``, one turn: centre 0, amplitude pi/2).

  Args:
    joint_range: (n, 2) limits [rad], +-inf where unlimited.
  """
  if uses_paper_reference(joint_range):
    return paper_reference(dtype)
  return trajectory.range_reference(joint_range, dtype=dtype)


def uses_paper_reference(joint_range) -> bool:
  """Whether ``reference_for(joint_range)`` is eq. (24): six joints, none with a finite range."""
  ranges = np.asarray(joint_range, float)
  return ranges.shape[0] == paper.NUM_JOINTS and not np.isfinite(ranges).any()


def check_inputs(config: RolloutConfig,
                 gains: Union[None, str, Mapping[str, controllers.Gains]],
                 plant_error, robot: RobotLike = None) -> None:
  """The checks of ``run_case_study``, without running anything.

  Args:
    robot: as in ``run_case_study``; its joint count sizes the gains.

  Raises:
    ValueError: an empty max|e| window (transient >= horizon), a plant error
      outside (-1, ``MAX_PLANT_ERROR``], gains of an unknown controller, out of
      range or of another joint count, the MJX plant for a ``SerialChain``, or an
      arm too large to compile in this host's memory (``validation.check_arm_size``).
  """
  if isinstance(robot, LoadedRobot):
    robot = robot.robot
  num_joints = paper.NUM_JOINTS if robot is None else robot.num_joints
  validation.check_arm_size(num_joints)
  if not isinstance(config, RolloutConfig):
    raise ValueError(f"config={config!r} is not allowed; give an asmc_jax.RolloutConfig")
  validation.check_window(config)
  if not config.record_every:
    raise ValueError(f"config.record_every={config.record_every} is not allowed; the case "
                     "study plots time series, so it must be >= 1")
  if (isinstance(plant_error, bool) or not isinstance(plant_error, (int, float, np.floating))
      or not np.isfinite(plant_error) or not -1.0 < plant_error <= MAX_PLANT_ERROR):
    raise ValueError(f"plant_error={plant_error!r} is not allowed; it must be a finite number "
                     f"in (-1, {MAX_PLANT_ERROR}]")
  if isinstance(gains, str):
    if gains != AUTO_GAINS:
      raise ValueError(f"gains={gains!r} is not allowed; give {AUTO_GAINS!r} or gains by "
                       f"controller name {CONTROLLERS}")
    gains = None
  for name, g in (gains or {}).items():
    validation.check_choice("gains key", name, CONTROLLERS)
    validation.check_gains(g, num_joints)
    if name == "SMC" and np.any(np.asarray(g.delta) != 0):
      raise ValueError(f"gains['SMC'].delta={np.asarray(g.delta).tolist()} is not allowed; "
                       "SMC has delta = 0")


def run_case_study(config: RolloutConfig = RolloutConfig(),
                   gains: Union[None, str, Mapping[str, controllers.Gains]] = None,
                   plant_error: float = paper.PLANT_ERROR,
                   error_fields=INERTIAL_FIELDS,
                   dtype=None, robot: RobotLike = None, joint_range=None,
                   reference=None) -> CaseStudy:
  """Runs the six closed loops of the case study in one batched call.

  Args:
    config: rollout options (1 ms, 4 s, RK4, sat switching by default).
    gains: gains per controller name ("SMC", "ASMC"), leaves (n,); the
      paper's (on every joint) by default; ``"auto"``: both controllers'
      ``starting_gains`` for this arm, plant, reference and step (a starting
      point for an arm other than the paper's; ``CaseStudy.starting`` says
      what it chose).
    plant_error: relative error of the plant parameters (0.1: "an error of
      10% in all parameters", as a factor 1.1).
    error_fields: which parameters carry the error (masses, centroids and
      inertia tensors by default; DH lengths or chain translations stay nominal).
    dtype: floating dtype; JAX's default (or a given robot's) if None.
    robot: the arm (see ``resolve_robot``): None for the paper's IRB 120, or
      a ``LoadedRobot`` (``loaders.load_robot("panda")``), ``Robot`` or
      ``SerialChain``; the controller's model is its nominal parameters, the
      plant the same scaled by ``1 + plant_error``.
    joint_range: (n, 2) limits [rad] replacing the robot's, for the reference.
    reference: a ``Sinusoid`` (or any reference) replacing ``reference_for``'s.
      The rollouts start at q(0) = q_d(0) (``trajectory.start``), q'(0) = 0.

  Returns:
    the ``CaseStudy``.
  """
  arm = resolve_robot(robot, joint_range, dtype)
  model = arm.model
  check_inputs(config, gains, plant_error, model)
  dtype = model.mass.dtype
  n = model.num_joints
  plant = scale_parameters(model, 1.0 + plant_error, error_fields)
  is_paper = arm.is_paper and reference is None
  if reference is None:
    reference = reference_for(arm.joint_range, dtype)
  notes = arm.notes + speed_notes(reference, arm.joint_names, arm.velocity_limit)
  starting = None
  if isinstance(gains, str):  # check_inputs let only AUTO_GAINS through
    starting = starting_gains.starting_gains(model, plant, reference, dt=config.dt,
                                             horizon=config.horizon, dtype=dtype)
    gains = {"SMC": starting.smc, "ASMC": starting.asmc}
    notes += (starting_gains.describe(starting),)
  gains = dict({"SMC": controllers.paper_gains("smc", n, dtype),
                "ASMC": controllers.paper_gains("asmc", n, dtype)}, **(gains or {}))
  gains = dict(zip(gains, controllers.same_structure(*gains.values())))
  labels = tuple((case, name) for name in CONTROLLERS for case in CASES)
  phi = jnp.asarray([paper.case_phi(case, n) for case, _ in labels], dtype)
  stacked = jax.tree.map(lambda *g: jnp.stack([jnp.asarray(x, dtype) for x in g]),
                         *[gains[name] for _, name in labels])
  fault = Fault(phi=phi, onset=jnp.zeros(len(labels), dtype))
  q0 = trajectory.start(reference)
  result = simulate(plant, model, stacked, fault, reference, config, q0=q0)
  result = jax.device_get(result)
  return CaseStudy(labels=labels, result=result, table=summary_table(labels, result),
                   config=config, plant_error=plant_error, robot_name=arm.name,
                   joint_names=arm.joint_names, joint_range=arm.joint_range,
                   reference=jax.device_get(reference), q0=np.asarray(q0), notes=notes,
                   is_paper=is_paper, starting=starting)


def summary_table(labels, result: RolloutResult) -> list[dict]:
  """Per-rollout rows of the summary: per-joint max |e| (t >= transient), RMS, max |tau|."""
  m = result.metrics
  rows = []
  for i, (case, name) in enumerate(labels):
    rows.append(dict(
        case=case, controller=name,
        max_abs_error=np.asarray(m.max_abs_error[i]).tolist(),
        rms_error=np.asarray(m.rms_error[i]).tolist(),
        max_abs_tau=np.asarray(m.max_abs_tau[i]).tolist(),
        diverged=bool(m.diverged[i])))
  return rows


def _row(table, case, controller):
  return next(r for r in table if r["case"] == case and r["controller"] == controller)


def check_claims(table: list[dict], band: float = TRACKING_BAND,
                 checked_on: Optional[str] = None) -> list[dict]:
  """The paper's claims (Sec. 4), checked against a summary table.

  On an arm of n joints "joints 1, 4, 5, 6" (where SMC loses tracking) are
  the joints of 50% loss in ``paper.case_phi("case2", n)``.

  Args:
    table: ``summary_table`` rows.
    band: the tracking band [rad].
    checked_on: the name of the arm, where it is not the paper's IRB 120:
      each claim then carries ``checked_on`` (the paper claims nothing there).

  Returns:
    one dict per claim: ``claim`` (text), ``holds`` (bool), ``detail``
    (numbers), and ``checked_on`` where given.
  """
  n = len(table[0]["max_abs_error"])
  err = lambda case, c: np.asarray(_row(table, case, c)["max_abs_error"])
  fmt = lambda x: "[" + ", ".join(f"{v:.4f}" for v in x) + "]"
  claims = []
  normal = np.maximum(err("normal", "SMC"), err("normal", "ASMC"))
  claims.append(dict(
      claim=f"normal case: both controllers track (max |e| < {band} rad on all joints)",
      holds=bool((normal < band).all()), detail=f"worse of the two per joint {fmt(normal)}"))
  smc1, asmc1 = err("case1", "SMC"), err("case1", "ASMC")
  claims.append(dict(
      claim="case 1: ASMC's errors are below SMC's on every joint",
      holds=bool((asmc1 < smc1).all()),
      detail=f"SMC {fmt(smc1)}, ASMC {fmt(asmc1)}"))
  smc2, asmc2 = err("case2", "SMC"), err("case2", "ASMC")
  lost = [j for j, p in enumerate(paper.case_phi("case2", n)) if p == 0.5]
  joints = ", ".join(str(j + 1) for j in lost)
  claims.append(dict(
      claim=f"case 2: SMC loses tracking on joints {joints} (max |e| > 10x {band} rad)",
      holds=bool((smc2[lost] > 10 * band).all()), detail=f"SMC {fmt(smc2)}"))
  claims.append(dict(
      claim=f"case 2: ASMC stays within +-{band} rad on all joints",
      holds=bool((asmc2 < band).all()), detail=f"ASMC {fmt(asmc2)}"))
  if checked_on is not None:
    claims = [dict(c, checked_on=checked_on) for c in claims]
  return claims


def format_table(table: list[dict], transient: float, robot_name: Optional[str] = None,
                 joint_names=None) -> str:
  """The summary as a Markdown table (max |e| per joint in mrad).

  With ``robot_name`` (an arm other than the paper's), a last line names the
  arm and its joints (``joint_names``) in the table's order.
  """
  n = len(table[0]["max_abs_error"])
  head = (["case", "controller"] + [f"max\\|e{j + 1}\\| [mrad]" for j in range(n)]
          + ["RMS e [mrad]", "max \\|τ\\| [N m]"])
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  for r in table:
    cells = [r["case"], r["controller"]]
    cells += [f"{1e3 * v:.2f}" for v in r["max_abs_error"]]
    cells += [f"{1e3 * float(np.sqrt(np.mean(np.square(r['rms_error'])))):.2f}",
              f"{max(r['max_abs_tau']):.1f}"]
    if r["diverged"]:
      cells[1] += " (diverged)"
    lines.append("| " + " | ".join(cells) + " |")
  lines.append(f"\nmax |e| over t >= {transient:g} s; RMS over the same window, all joints; "
               "max |τ| over the horizon and all joints.")
  if robot_name is not None:
    names = ", ".join(f"{j + 1} {name}" for j, name in enumerate(joint_names or ()))
    lines.append(f"Robot: {robot_name}" + (f"; joints {names}." if names else "."))
  return "\n".join(lines)

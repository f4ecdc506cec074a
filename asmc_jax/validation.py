"""Checks at the API boundary: a bad value raises ``ValueError`` naming it.

These run on concrete values before anything is traced; under a JAX trace
(where values are unknown) only shapes are checked.

Limits on finite but absurd numbers (each names the bad value when exceeded):

* ``MIN_DT``: the smallest control sample time [s];
* ``MAX_NUM_STEPS``: the most control samples per rollout (round(horizon / dt));
  ``FLOAT32_MAX_STEPS`` (2^24) in float32;
* robots must be physical: finite floating parameters, masses > 0 and inertia
  tensors that are symmetric, positive definite and satisfy the triangle
  inequality of principal moments (I_1 + I_2 >= I_3), to within
  ``INERTIA_RTOL`` (times the dtype's epsilon) of the largest moment.
"""


import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax.checks import (check_choice, check_finite_scalar, check_int,  # the scalars
                             check_positive_scalar, fail, is_finite, is_number)
from asmc_jax.model import chain as chain_lib
from asmc_jax.model import world as world_lib

MIN_DT = 1e-9  # [s]
MAX_NUM_STEPS = 10**8
# float32 holds every integer up to 2^24 exactly: past it, t_k = k dt and the
# metrics' sample counts drift, so float32 rollouts are limited to this many samples.
FLOAT32_MAX_STEPS = 2**24
INERTIA_RTOL = 64.0  # in units of the dtype's machine epsilon
# Unbatched ndim of each leaf of the rollout inputs (a leaf may add one batch axis).
ROBOT_NDIM = {"dh_d": 1, "dh_a": 1, "dh_alpha": 1, "theta_offset": 1, "mass": 1,
              "com": 2, "inertia": 3, "gravity": 0}
_UNCHECKED = object()


def _is_traced(x) -> bool:
  return isinstance(x, jax.core.Tracer)


def _dtype(x) -> np.dtype:
  return np.dtype(x.dtype) if hasattr(x, "dtype") else np.result_type(x)


def _first_bad(values: np.ndarray, bad: np.ndarray):
  index = tuple(int(i) for i in np.argwhere(bad)[0])
  return index, values[index]


def check_finite(name: str, tree) -> None:
  """Every leaf of ``tree`` is finite."""
  leaves, _ = jax.tree.flatten_with_path(tree)
  for path, leaf in leaves:
    if _is_traced(leaf):
      continue
    values = np.asarray(leaf)
    bad = ~np.isfinite(values)
    if bad.any():
      label = name + jax.tree_util.keystr(path)
      index, value = _first_bad(values, bad)
      raise ValueError(f"{label}{list(index)}={value} is not finite; "
                       "parameters must be finite numbers")


def check_last_axis(name: str, value, n: int) -> None:
  shape = np.shape(value)
  if len(shape) == 0 or shape[-1] != n:
    raise ValueError(f"{name} has shape {shape}; expected (..., {n})")


def check_in_range(name: str, value, low: float, high: float) -> None:
  if _is_traced(value):
    return
  values = np.asarray(value)
  bad = ~((values >= low) & (values <= high))
  if bad.any():
    index, v = _first_bad(values, bad)
    raise ValueError(f"{name}{list(index)}={v} is outside the allowed range [{low}, {high}]")


def check_positive(name: str, value) -> None:
  if _is_traced(value):
    return
  values = np.asarray(value)
  bad = ~(values > 0)
  if bad.any():
    index, v = _first_bad(values, bad)
    raise ValueError(f"{name}{list(index)}={v} is not allowed; it must be > 0")


def check_nonnegative(name: str, value) -> None:
  if _is_traced(value):
    return
  values = np.asarray(value)
  bad = ~(values >= 0)
  if bad.any():
    index, v = _first_bad(values, bad)
    raise ValueError(f"{name}{list(index)}={v} is not allowed; it must be >= 0")


def check_floating(name: str, tree) -> None:
  """Every leaf of ``tree`` is a float32 or float64 array (Python floats allowed).

  Narrower floats (float16, bfloat16, float8) are refused rather than upcast: at
  three significant digits the dynamics and the metrics would be silently wrong,
  and an upcast would hide that the caller's arrays are not what they meant.
  """
  leaves, _ = jax.tree.flatten_with_path(tree)
  for path, leaf in leaves:
    if isinstance(leaf, float):
      continue
    dtype = _dtype(leaf)
    label = name + jax.tree_util.keystr(path)
    if not jnp.issubdtype(dtype, jnp.floating):
      raise ValueError(f"{label} has dtype {dtype}; parameters must be floating-point "
                       "arrays (float32 or float64), e.g. jnp.asarray(x, jnp.float32)")
    if jnp.finfo(dtype).bits < 32:
      raise ValueError(f"{label} has dtype {dtype}, which is not allowed; parameters must be "
                       "float32 or float64 (narrower floats keep about three digits), e.g. "
                       "jnp.asarray(x, jnp.float32)")


def check_batch_axes(name: str, tree, unbatched_ndim) -> None:
  """Each leaf has its unbatched ndim or one leading batch axis more."""
  leaves, _ = jax.tree.flatten_with_path(tree)
  for (path, leaf), base in zip(leaves, unbatched_ndim):
    extra = np.ndim(leaf) - base
    if extra not in (0, 1):
      label = name + jax.tree_util.keystr(path)
      raise ValueError(f"{label} has shape {np.shape(leaf)}: {extra} batch axes; allowed: "
                       f"{base} axes unbatched, or one leading batch axis ({base + 1} axes)")


def check_inertia(name: str, inertia) -> None:
  """Symmetric, positive definite and triangle-inequality inertia tensors (..., 3, 3)."""
  if _is_traced(inertia):
    return
  dtype = _dtype(inertia)
  values = np.asarray(inertia, np.float64)
  eps = np.finfo(dtype).eps if np.issubdtype(dtype, np.floating) else np.finfo(float).eps
  tol = INERTIA_RTOL * eps * np.abs(values).max(axis=(-2, -1))
  asym = np.abs(values - np.swapaxes(values, -2, -1)).max(axis=(-2, -1))
  moments = np.linalg.eigvalsh(0.5 * (values + np.swapaxes(values, -2, -1)))
  checks = [
      (asym > tol, "is not symmetric; an inertia tensor must equal its transpose"),
      (~(moments[..., 0] > tol), "is not positive definite; every principal moment must "
                                 "be > 0"),
      (moments[..., 0] + moments[..., 1] < moments[..., 2] - tol,
       "violates the triangle inequality of principal moments, I_1 + I_2 >= I_3"),
  ]
  for bad, what in checks:
    if bad.any():
      index = tuple(int(i) for i in np.argwhere(bad)[0])
      raise ValueError(f"{name}{list(index)}={values[index].tolist()} {what} (principal "
                       f"moments {moments[index].tolist()})")


ROTATION_ATOL = 1e-6  # |R R^T - I| and |det R - 1|, at any precision


def check_rotation(name: str, rotation) -> None:
  """Proper rotation matrices (..., 3, 3): R R^T = I and det R = 1 to ``ROTATION_ATOL``."""
  if _is_traced(rotation):
    return
  values = np.asarray(rotation, np.float64)
  error = np.abs(values @ np.swapaxes(values, -2, -1) - np.eye(3)).max(axis=(-2, -1))
  error = np.maximum(error, np.abs(np.linalg.det(values) - 1.0))
  bad = error > ROTATION_ATOL
  if bad.any():
    index = tuple(int(i) for i in np.argwhere(bad)[0])
    raise ValueError(f"{name}{list(index)}={values[index].tolist()} is not a rotation matrix "
                     f"(|R R^T - I| or |det R - 1| = {error[index]:.3g} > {ROTATION_ATOL})")


def _check_chain(name: str, robot) -> None:
  check_floating(name, robot)
  n = np.shape(robot.mass)[-1] if np.ndim(robot.mass) else 0
  shapes = {"rotation": (n, 3, 3), "translation": (n, 3), "mass": (n,), "com": (n, 3),
            "inertia": (n, 3, 3), "gravity": (), "tool_rotation": (3, 3),
            "tool_translation": (3,)}
  if robot.armature is not None:
    shapes["armature"] = (n,)
  for field, shape in shapes.items():
    value = np.shape(getattr(robot, field))
    if value[len(value) - len(shape):] != shape or len(value) < len(shape):
      raise ValueError(f"{name}.{field} has shape {value}; expected (..., "
                       f"{', '.join(map(str, shape))}) for a chain of {n} joints")
  check_batch_axes(name, robot, list(chain_lib.UNBATCHED_NDIM))
  check_finite(name, robot)
  check_positive(f"{name}.mass", robot.mass)
  if robot.armature is not None:
    check_nonnegative(f"{name}.armature", robot.armature)
  check_nonnegative(f"{name}.gravity", robot.gravity)
  check_inertia(f"{name}.inertia", robot.inertia)
  check_rotation(f"{name}.rotation", robot.rotation)
  check_rotation(f"{name}.tool_rotation", robot.tool_rotation)


def check_robot(name: str, robot) -> None:
  """Floating, finite parameters, per-joint shapes and a physical robot.

  A ``Robot`` (standard DH) or a ``SerialChain``: masses > 0, gravity >= 0,
  inertia tensors that are symmetric, positive definite and satisfy the
  triangle inequality (``check_inertia``), and a chain's rotations proper.
  """
  if isinstance(robot, chain_lib.SerialChain):
    _check_chain(name, robot)
    return
  if not all(hasattr(robot, f) for f in ROBOT_NDIM):
    raise ValueError(f"{name}={type(robot).__name__} is not allowed; give an "
                     "asmc_jax.Robot (e.g. asmc_jax.irb120()) or an asmc_jax.SerialChain "
                     "(e.g. asmc_jax.load_robot(path))")
  check_floating(name, robot)
  n = np.shape(robot.dh_d)[-1] if np.ndim(robot.dh_d) else 0
  for field in ("dh_d", "dh_a", "dh_alpha", "theta_offset", "mass"):
    check_last_axis(f"{name}.{field}", getattr(robot, field), n)
  if np.shape(robot.com)[-2:] != (n, 3):
    raise ValueError(f"{name}.com has shape {np.shape(robot.com)}; expected (..., {n}, 3)")
  if np.shape(robot.inertia)[-3:] != (n, 3, 3):
    raise ValueError(
        f"{name}.inertia has shape {np.shape(robot.inertia)}; expected (..., {n}, 3, 3)")
  check_batch_axes(name, robot, [ROBOT_NDIM[f] for f in robot._fields])
  check_finite(name, robot)
  check_positive(f"{name}.mass", robot.mass)
  check_nonnegative(f"{name}.gravity", robot.gravity)
  check_inertia(f"{name}.inertia", robot.inertia)


def check_gains(gains, n: int) -> None:
  """alpha, a > 0; psi0, delta >= 0; psi_max (if given) >= psi0, +inf allowed; finite;
  last axis n."""
  if not all(hasattr(gains, f) for f in ("alpha", "boundary", "psi0", "delta")):
    raise ValueError(f"gains={type(gains).__name__} is not allowed; give an "
                     "asmc_jax.Gains (e.g. asmc_jax.asmc_gains())")
  check_floating("gains", gains)
  given = [f for f in gains._fields if getattr(gains, f) is not None]
  for field in given:
    check_last_axis(f"gains.{field}", getattr(gains, field), n)
  check_batch_axes("gains", gains, [1] * len(given))
  check_finite("gains", gains._replace(psi_max=None) if hasattr(gains, "psi_max") else gains)
  if getattr(gains, "psi_max", None) is not None:  # +inf: no bound
    check_positive("gains.psi_max", gains.psi_max)
  check_positive("gains.alpha", gains.alpha)
  check_positive("gains.boundary", gains.boundary)
  check_nonnegative("gains.psi0", gains.psi0)
  check_nonnegative("gains.delta", gains.delta)
  if (getattr(gains, "psi_max", None) is not None
      and not _is_traced(gains.psi_max) and not _is_traced(gains.psi0)):
    below = np.asarray(gains.psi_max) < np.asarray(gains.psi0)
    if np.any(below):
      raise ValueError(f"gains.psi_max={np.asarray(gains.psi_max).tolist()} is not allowed "
                       f"below gains.psi0={np.asarray(gains.psi0).tolist()}; the bound on "
                       "psi_hat must be >= psi_hat(0)")


def check_fault(fault, n: int) -> None:
  """phi in [0, 1] with last axis n; finite onset; and where given, ramp >= 0, period
  > 0, duty in (0, 1], lock 0 or 1 and a finite bias, per joint ones with last axis n."""
  if not all(hasattr(fault, f) for f in ("phi", "onset")):
    raise ValueError(f"fault={type(fault).__name__} is not allowed; give an "
                     "asmc_jax.Fault (e.g. asmc_jax.pdt(phi))")
  check_floating("fault", fault)
  check_last_axis("fault.phi", fault.phi, n)
  given = [name for name, value in zip(fault._fields, fault) if value is not None]
  ndim = dict(zip(fault._fields, (1, 0, 0, 0, 0, 1, 1)))
  check_batch_axes("fault", fault, [ndim[name] for name in given])
  check_in_range("fault.phi", fault.phi, 0.0, 1.0)
  check_finite("fault", fault)
  if getattr(fault, "ramp", None) is not None:
    check_nonnegative("fault.ramp", fault.ramp)
  if (getattr(fault, "period", None) is None) != (getattr(fault, "duty", None) is None):
    raise ValueError("fault.period and fault.duty go together (an intermittent fault); "
                     "give both or neither")
  if getattr(fault, "period", None) is not None:
    check_positive("fault.period", fault.period)
    check_positive("fault.duty", fault.duty)
    check_in_range("fault.duty", fault.duty, 0.0, 1.0)
  for name in ("lock", "bias"):
    if getattr(fault, name, None) is not None:
      check_last_axis(f"fault.{name}", getattr(fault, name), n)
  if getattr(fault, "lock", None) is not None and not _is_traced(fault.lock):
    values = np.asarray(fault.lock)
    bad = (values != 0) & (values != 1)
    if bad.any():
      index, v = _first_bad(values, bad)
      raise ValueError(f"fault.lock{list(index)}={v} is not allowed; it must be 0 (free) or "
                       "1 (locked)")


def check_world(world, n: int, config=None) -> None:
  """A ``World``: torque and rate limits > 0 (inf: none), lags, encoder counts and
  noise >= 0 and finite, counts whole, cutoffs > 0, a known velocity estimate, delays
  whole and >= 0 and shorter than the horizon; per-joint fields with last axis n (as
  ``world.as_arrays`` makes them)."""
  if not isinstance(world, world_lib.World):
    raise ValueError(f"world={type(world).__name__} is not allowed; give an "
                     "asmc_jax.World (e.g. asmc_jax.realistic_world())")
  check_choice("world.velocity", world.velocity, world_lib.VELOCITY_ESTIMATES)
  check_int("world.measurement_delay", world.measurement_delay, minimum=0)
  check_int("world.command_delay", world.command_delay, minimum=0)
  if config is not None:
    for name in ("measurement_delay", "command_delay"):
      delay = getattr(world, name)
      if delay >= config.num_steps:
        raise ValueError(f"world.{name}={delay} is not allowed; a delay must be shorter "
                         f"than the horizon's {config.num_steps} control periods")
  for name in world_lib.PER_JOINT:
    value = getattr(world, name)
    check_last_axis(f"world.{name}", value, n)
    if not _is_traced(value) and np.isnan(np.asarray(value)).any():
      index, v = _first_bad(np.asarray(value), np.isnan(np.asarray(value)))
      raise ValueError(f"world.{name}{list(index)}={v} is not allowed; it must be a number")
  check_positive("world.torque_limit", world.torque_limit)
  check_positive("world.rate_limit", world.rate_limit)
  check_positive("world.velocity_cutoff", world.velocity_cutoff)
  for name in ("drive_lag", "encoder_counts", "noise_std"):
    check_nonnegative(f"world.{name}", getattr(world, name))
    check_finite(f"world.{name}", getattr(world, name))
  if not _is_traced(world.encoder_counts):
    counts = np.asarray(world.encoder_counts)
    bad = counts != np.round(counts)
    if bad.any():
      index, v = _first_bad(counts, bad)
      raise ValueError(f"world.encoder_counts{list(index)}={v} is not allowed; it must be a "
                       "whole number of counts per revolution (0: exact angles)")


def check_state(name: str, value, n: int) -> None:
  check_floating(name, value)
  check_last_axis(name, value, n)
  check_batch_axes(name, value, [1])
  check_finite(name, value)


def check_reference(reference, n: int, dtype) -> None:
  """A trajectory with ``at(t) -> (q_d, qd_d, qdd_d)``, each (..., n), finite leaves."""
  if reference is None or not callable(getattr(reference, "at", None)):
    raise ValueError(f"reference={reference!r} is not allowed; give a trajectory with a "
                     "method at(t) -> (q_d, qd_d, qdd_d), e.g. asmc_jax.paper_reference()")
  check_floating("reference", reference)
  check_finite("reference", reference)
  try:
    out = jax.eval_shape(reference.at, jax.ShapeDtypeStruct((), dtype))
  except Exception as err:  # pylint: disable=broad-except
    raise ValueError(f"reference.at(t) fails for a scalar t of dtype {np.dtype(dtype)}: "
                     f"{type(err).__name__}: {err}") from None
  if not isinstance(out, (tuple, list)) or len(out) != 3:
    raise ValueError(f"reference.at(t) must return (q_d, qd_d, qdd_d), got {out!r}")
  for label, value in zip(("q_d", "qd_d", "qdd_d"), out):
    if not np.shape(value) or np.shape(value)[-1] != n:
      raise ValueError(f"reference.at(t) gives {label} of shape {np.shape(value)}; the "
                       f"model has {n} joints, so expected (..., {n})")


def check_dtypes(dtype, **trees) -> None:
  """Every floating leaf has ``dtype`` (the model's); weakly typed scalars are allowed."""
  bad = []
  for name, tree in trees.items():
    leaves, _ = jax.tree.flatten_with_path(tree)
    for path, leaf in leaves:
      if isinstance(leaf, float) or getattr(leaf, "weak_type", False):
        continue
      leaf_dtype = _dtype(leaf)
      if jnp.issubdtype(leaf_dtype, jnp.floating) and leaf_dtype != dtype:
        bad.append(f"{name}{jax.tree_util.keystr(path)} ({leaf_dtype})")
  if bad:
    raise ValueError(f"mixed precision: the model is {np.dtype(dtype)} but "
                     f"{', '.join(bad[:6])}{' ...' if len(bad) > 6 else ''} are not; cast "
                     f"every input to one dtype (asmc_jax.model.robot.astype, jnp.asarray(x, dtype))")


def check_rollout_inputs(plant, model, gains, fault, q0, qd0, reference=_UNCHECKED) -> None:
  """The checks of ``simulate`` (and ``simulate_fused``) at the API boundary.

  Shapes, dtypes (floating, one precision for all), finite values, physical
  robots (``check_robot``), gains and fault ranges, and the reference when
  given.
  """
  check_robot("model", model)
  n = model.num_joints
  check_robot("plant", plant)
  if plant.num_joints != n:
    raise ValueError(f"plant has {plant.num_joints} joints but model has {n}; they must "
                     "describe the same arm")
  check_gains(gains, n)
  check_fault(fault, n)
  check_state("q0", q0, n)
  check_state("qd0", qd0, n)
  dtype = _dtype(model.mass)
  inputs = dict(plant=plant, gains=gains, fault=fault, q0=q0, qd0=qd0)
  if reference is not _UNCHECKED:
    check_reference(reference, n, dtype)
    inputs["reference"] = reference
  check_dtypes(dtype, model=model, **inputs)


def check_rollout_config(config) -> None:
  """Finite-but-absurd options of a ``RolloutConfig``: dt >= ``MIN_DT``, and at most
  ``MAX_NUM_STEPS`` samples (checked before round(horizon / dt) is formed)."""
  if config.dt < MIN_DT:
    raise ValueError(f"dt={config.dt!r} is not allowed; it must be >= {MIN_DT} s")
  steps = config.horizon / config.dt
  if not np.isfinite(steps) or steps > MAX_NUM_STEPS:
    raise ValueError(f"horizon={config.horizon!r} with dt={config.dt!r} gives {steps:.3g} "
                     f"samples per rollout; at most {MAX_NUM_STEPS} are allowed")


def check_float32_steps(num_steps: int, dtype, where: str = "horizon") -> None:
  """At most ``FLOAT32_MAX_STEPS`` samples per rollout in float32."""
  if np.dtype(dtype) == np.float32 and num_steps > FLOAT32_MAX_STEPS:
    raise ValueError(f"{where} gives {num_steps} samples per rollout, which float32 cannot "
                     f"count exactly; at most {FLOAT32_MAX_STEPS} (2^24) are allowed in "
                     "float32: use float64, a shorter horizon or a longer dt")


def memory_limit() -> int:
  """Half the host's physical memory [bytes]: the most a run may plan to hold."""
  import os  # pylint: disable=import-outside-toplevel
  try:
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2
  except (ValueError, OSError, AttributeError):
    return 8 * 2**30


# Peak host memory of compiling and running one closed-loop rollout of an n-joint chain
# on the CPU [GiB]: a + b n + c n^3, fitted above the measurements of `asmc paper
# --robot` on synthetic chains (2-core x86-64, jax 0.11; 0.62, 0.94, 1.87, 4.52 GiB at
# n = 6, 12, 24, 36; the n^3 is XLA compiling the unrolled recursions). 60 joints: 19 GiB.
ARM_MEMORY_GIB = (0.45, 0.02, 8e-5)


def arm_memory_bytes(num_joints: int) -> int:
  """The estimated peak host memory [bytes] of compiling an n-joint rollout."""
  a, b, c = ARM_MEMORY_GIB
  return int((a + b * num_joints + c * num_joints ** 3) * 2**30)


def check_arm_size(num_joints: int, where: str = "the robot") -> int:
  """Refuses an arm whose rollout would not compile within ``memory_limit()``.

  Returns:
    the estimate [bytes].
  """
  need = arm_memory_bytes(num_joints)
  if need > memory_limit():
    largest = max(n for n in range(1, num_joints) if arm_memory_bytes(n) <= memory_limit())
    raise ValueError(
        f"{where} has {num_joints} joints; compiling its rollout needs about "
        f"{need / 2**30:.3g} GiB of host memory (validation.ARM_MEMORY_GIB, measured on CPU), "
        f"more than the limit of {memory_limit() / 2**30:.3g} GiB (half this host's memory); "
        f"this host takes arms of up to {largest} joints")
  return need


def check_window(config, where: str = "") -> None:
  """The max|e| and RMS window (samples t_k = k dt >= transient, k < num_steps) holds
  at least one sample: transient <= (num_steps - 1) dt."""
  last_sample = (config.num_steps - 1) * config.dt
  if not config.transient <= last_sample:
    raise ValueError(f"{where}transient={config.transient!r} is not allowed; it must be at "
                     f"most the last sample time {last_sample:g} s of {where}horizon="
                     f"{config.horizon!r} (the max|e| and RMS window starts at the "
                     "transient, so it would be empty)")


def check_writable_file(name: str, path) -> None:
  """``path`` can be written as a file: not a folder, and its nearest existing
  ancestor is a writable folder (checked before any work, so nothing is lost)."""
  import os  # pylint: disable=import-outside-toplevel
  path = os.path.abspath(os.fspath(path))
  if os.path.isdir(path):
    raise ValueError(f"{name}={path!r} is a folder; give a file path")
  if os.path.exists(path):
    if not os.access(path, os.W_OK):
      raise ValueError(f"{name}={path!r} is not writable")
    return
  parent = os.path.dirname(path)
  while not os.path.exists(parent):
    parent = os.path.dirname(parent)
  if not os.path.isdir(parent):
    raise ValueError(f"{name}={path!r} cannot be created: {parent!r} is not a folder")
  if not os.access(parent, os.W_OK | os.X_OK):
    raise ValueError(f"{name}={path!r} cannot be created: {parent!r} is not writable")

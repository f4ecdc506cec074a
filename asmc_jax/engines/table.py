"""The engine table: every engine, registered once, with what it runs.

``simulate``, sweeps, tuning and the CLI ask this table which engine names
exist (``CHOICES``), whether an engine runs a loop (``check``) and which engine
``"auto"`` picks (``resolve``), so the rules live here alone.

* ``"xla"``: ``jit(vmap(rollout))`` (``engines.xla``); any plant, time series
  or metrics, any reference.
* ``"fused"``: whole rollouts as one GPU kernel (``engines.fused``); the
  pure-JAX plant, metrics only, a ``Sinusoid`` reference. Its code form is
  its ``backend`` (``config.FUSED_BACKENDS``).
* ``"auto"``: the fused engine where it runs and pays for its compile (a GPU
  and at least ``AUTO_FUSED_MIN_BATCH`` rollouts), else the XLA engine. On a
  CPU the XLA engine compiles faster and runs as fast, so ``"auto"`` keeps it.
"""

from typing import NamedTuple, Optional

import jax

from asmc_jax import validation
from asmc_jax.engines.config import FUSED_BACKENDS
from asmc_jax.model import faults as faults_lib
from asmc_jax.model.trajectory import Sinusoid
from asmc_jax.plants import PLANTS


class Engine(NamedTuple):
  """What one engine runs.

  Attributes:
    name: the name ``simulate(engine=...)`` and the specs take.
    plants: the plants (``plants.PLANTS``) it integrates.
    records_series: whether it can store time series (``record_every > 0``).
    references: the reference types it follows; None: any.
    backends: its code forms (``"auto"`` first where it has several); () if none.
    summary: one line for docs and error messages.
    worlds: whether it runs a non-ideal ``World`` (limits, sensing, delay).
    fault_types: whether it runs faults beyond the paper's PDT (ramp, intermittent,
      lock, bias).
  """

  name: str
  plants: tuple[str, ...]
  records_series: bool
  references: Optional[tuple[type, ...]]
  backends: tuple[str, ...]
  summary: str
  worlds: bool = True
  fault_types: bool = True


ENGINES: dict[str, Engine] = {
    "xla": Engine("xla", PLANTS, True, None, (),
                  "jit(vmap(rollout)): any plant, time series or metrics"),
    "fused": Engine("fused", ("jax",), False, (Sinusoid,), FUSED_BACKENDS,
                    "one GPU thread per rollout: pure-JAX plant, metrics only, "
                    "a Sinusoid reference, the ideal world and PDT faults",
                    worlds=False, fault_types=False),
}
CHOICES = tuple(ENGINES) + ("auto",)
AUTO_FUSED_MIN_BATCH = 1024


class Unmet(NamedTuple):
  """One requirement of an engine that a loop does not meet."""

  option: str
  needs: str
  got: str


def unmet(name: str, *, plant: str, record_every: int, reference=None, world=None,
          fault=None) -> list[Unmet]:
  """The requirements of engine ``name`` that the loop does not meet ([] if it runs).

  Args:
    name: a key of ``ENGINES``.
    plant: the plant (``RolloutConfig.plant``).
    record_every: ``RolloutConfig.record_every`` (0: metrics only).
    reference: the reference, or None where it is not known yet (not checked).
    world: the loop's ``World``; None: the ideal loop.
    fault: the ``Fault``, or None where it is not known yet (not checked).
  """
  engine = ENGINES[name]
  missing = []
  if plant not in engine.plants:
    missing.append(Unmet("plant", " or ".join(repr(p) for p in engine.plants), repr(plant)))
  if record_every and not engine.records_series:
    missing.append(Unmet("record_every", "0 (metrics only)", str(record_every)))
  if (reference is not None and engine.references is not None
      and not isinstance(reference, engine.references)):
    missing.append(Unmet("reference", " or ".join(t.__name__ for t in engine.references),
                         type(reference).__name__))
  if world is not None and not engine.worlds:
    missing.append(Unmet("world", "None (the ideal loop)", "a World"))
  if fault is not None and not engine.fault_types and not faults_lib.is_pdt(fault):
    given = [f for f, v in zip(fault._fields[2:], fault[2:]) if v is not None]
    missing.append(Unmet("fault", "a PDT fault (phi, onset)", "fault." + ", fault.".join(given)))
  return missing


def check(name: str, *, plant: str, record_every: int, reference=None, world=None,
          fault=None, where: str = "engine", names: Optional[dict[str, str]] = None) -> None:
  """Raises ``ValueError`` unless ``name`` is an engine choice that runs the loop.

  Args:
    name: one of ``CHOICES`` (``"auto"`` always runs: it falls back to XLA).
    plant, record_every, reference, world, fault: as for ``unmet``.
    where: the option's name in the caller's terms (``"run.engine"`` in a sweep spec).
    names: the caller's names for ``plant``, ``record_every`` and ``reference``
      (e.g. ``{"plant": "simulation.plant"}``).

  Raises:
    ValueError: e.g. "engine='fused' is not allowed: it needs plant='jax', got 'mjx'".
  """
  validation.check_choice(where, name, CHOICES)
  if name == "auto":
    return
  missing = unmet(name, plant=plant, record_every=record_every, reference=reference,
                  world=world, fault=fault)
  if missing:
    names = names or {}
    needs = "; ".join(f"{names.get(m.option, m.option)}={m.needs}, got {m.got}"
                      for m in missing)
    raise ValueError(f"{where}={name!r} is not allowed: it needs {needs}")


def resolve(name: str, *, plant: str, record_every: int, reference, batch: int,
            world=None, fault=None, platform: Optional[str] = None) -> str:
  """The engine that runs: ``name`` after ``check``, or ``"auto"``'s pick.

  Args:
    name: one of ``CHOICES``.
    plant, record_every, reference, world, fault: as for ``unmet``.
    batch: the number of rollouts of the call.
    platform: ``"gpu"``, ``"cpu"``, ...; None: JAX's default backend.
  """
  check(name, plant=plant, record_every=record_every, reference=reference, world=world,
        fault=fault)
  if name != "auto":
    return name
  platform = jax.default_backend() if platform is None else platform
  runs = not unmet("fused", plant=plant, record_every=record_every, reference=reference,
                   world=world, fault=fault)
  worth_it = platform == "gpu" and batch >= AUTO_FUSED_MIN_BATCH
  return "fused" if runs and worth_it else "xla"

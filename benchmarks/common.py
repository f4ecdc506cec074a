"""Shared pieces of the benchmarks: the paper's scenario, timing, device info, output.

The benchmarks are scripts, not tests. Each writes its table as JSON and as
Markdown under ``benchmarks/results/`` (or ``--out-dir``), naming the device,
dtype and versions.
"""

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
  sys.path.insert(0, str(REPO))

import asmc_jax as aj  # pylint: disable=wrong-import-position
from asmc_jax.model import paper

RESULTS = Path(__file__).resolve().parent / "results"


def enable_x64_if_needed(dtypes: Sequence[str]) -> None:
  """float64 needs ``jax_enable_x64``; float32 arrays are still created explicitly."""
  if "float64" in dtypes:
    jax.config.update("jax_enable_x64", True)


def paper_config(**overrides) -> aj.RolloutConfig:
  """The paper's scenario: RK4, 1 ms, 4 s, saturation, metrics only (the max|e|
  window from 1 s, or from half the horizon if that is shorter)."""
  kwargs = dict(dt=1e-3, horizon=4.0, integrator="rk4", switching="sat",
                record_every=0)
  kwargs.update(overrides)
  kwargs.setdefault("transient", min(1.0, kwargs["horizon"] / 2))
  return aj.RolloutConfig(**kwargs)


ROBOTS = ("irb120", "irb120-chain", "ur5e", "panda")


def benchmark_robot(name: str, dtype):
  """(nominal robot, reference) of a benchmark arm.

  ``irb120``: the paper's DH robot and eq. (24); ``irb120-chain``: the same
  arm as a general ``SerialChain`` (``from_dh``: the dense-rotation form of
  the recursions); ``ur5e``, ``panda``: the shipped model files (MuJoCo
  reads them) with ``range_reference``'s amplitudes about q = 0, so that every
  rollout starts from rest at q_d(0) = 0 as the paper's does.
  """
  if name == "irb120":
    return aj.irb120(dtype), aj.paper_reference(dtype)
  if name == "irb120-chain":
    return aj.from_dh(aj.irb120(dtype)), aj.paper_reference(dtype)
  loaded = aj.load_robot(name, dtype=dtype)
  reference = aj.range_reference(loaded.joint_range, dtype=dtype)
  return loaded.robot, reference._replace(offset=jnp.zeros_like(reference.offset))


def paper_batch(batch: int, dtype, seed: int = 0, robot: str = "irb120", psi_max=None):
  """Inputs of a batch of ASMC rollouts under the paper's case-2 fault.

  Each rollout has its own plant, the nominal arm (``benchmark_robot``; the
  IRB 120 by default) with independent +-10 % errors in masses, centroids and
  inertias (the paper's "virtual robot"); the controller uses the nominal
  model. ``psi_max`` bounds psi_hat (``Gains.psi_max``; None: the paper's law).

  Returns:
    (plant, model, gains, fault, reference), every leaf with a leading axis
    ``batch``.
  """
  dtype = jnp.dtype(dtype)
  nominal, reference = benchmark_robot(robot, dtype)
  n = nominal.num_joints
  plant = aj.random_parameter_errors(jax.random.key(seed), nominal, 0.1, batch)
  tile = lambda tree: jax.tree.map(
      lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), tree)
  fault = aj.Fault(jnp.asarray(paper.case_phi("case2", n), dtype), jnp.zeros((), dtype))
  gains = aj.asmc_gains(num_joints=n, dtype=dtype, psi_max=psi_max)
  return (plant, tile(nominal), tile(gains), tile(fault),
          tile(reference))


def batched_rollout(config: aj.RolloutConfig) -> Callable:
  """jit(vmap(rollout)) returning the metrics, as ``simulate`` runs it (no checks)."""
  def one(plant, model, gains, fault, reference):
    return aj.rollout(plant, model, gains, fault, reference, config).metrics
  return jax.jit(jax.vmap(one))


def compile_timed(fn: Callable, *args):
  """(compiled, lower_s, compile_s) of a jitted ``fn`` for ``args``."""
  start = time.perf_counter()
  lowered = fn.lower(*args)
  lowered_at = time.perf_counter()
  compiled = lowered.compile()
  done = time.perf_counter()
  return compiled, lowered_at - start, done - lowered_at


def time_median(fn: Callable, *args, repeats: int = 3, warmup: int = 1) -> dict:
  """Median wall time of ``fn(*args)`` to ``block_until_ready``, after warm-up."""
  for _ in range(warmup):
    jax.block_until_ready(fn(*args))
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - start)
  return dict(median_s=statistics.median(times), min_s=min(times),
              max_s=max(times), repeats=repeats)


def compiled_memory(compiled) -> dict:
  """Bytes XLA reserved for a compiled program (arguments, outputs, temporaries)."""
  try:
    stats = compiled.memory_analysis()
  except Exception:  # pylint: disable=broad-except
    return {}
  if stats is None:
    return {}
  return dict(argument_bytes=int(stats.argument_size_in_bytes),
              output_bytes=int(stats.output_size_in_bytes),
              temp_bytes=int(stats.temp_size_in_bytes),
              total_bytes=int(stats.argument_size_in_bytes + stats.output_size_in_bytes
                              + stats.temp_size_in_bytes))


def device_peak_bytes() -> int | None:
  """Peak bytes in use on the default device so far (GPU only; None on CPU)."""
  stats = jax.devices()[0].memory_stats()
  if not stats:
    return None
  return int(stats.get("peak_bytes_in_use", 0))


def _cpu_model() -> str:
  try:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
      if line.startswith("model name"):
        return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return platform.processor()


def device_info() -> dict:
  """Device, host and versions, for the header of every result table."""
  import jaxlib  # pylint: disable=import-outside-toplevel
  device = jax.devices()[0]
  info = dict(
      platform=device.platform,
      device=device.device_kind,
      device_count=jax.device_count(),
      host_cpu=_cpu_model(),
      host_cores=os.cpu_count(),
      jax=jax.__version__,
      jaxlib=jaxlib.__version__,
      python=platform.python_version(),
  )
  try:
    info["load_average"] = os.getloadavg()
  except OSError:
    pass
  if device.platform == "gpu":
    try:
      info["driver"] = subprocess.run(
          ["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
          capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
      pass
  return info


def device_tag(info: dict) -> str:
  """A short file-name tag for a device: 'cpu' or e.g. 'nvidia-h100-80gb-hbm3'."""
  if info["platform"] == "cpu":
    return "cpu"
  return "".join(c if c.isalnum() else "-" for c in info["device"].lower()).strip("-")


def _fmt(value) -> str:
  if isinstance(value, float):
    if value != value:  # NaN
      return "-"
    if abs(value) >= 1e5 or (value and abs(value) < 1e-2):
      return f"{value:.3g}"
    return f"{value:.3f}" if abs(value) < 100 else f"{value:.0f}"
  return "-" if value is None else str(value)


def markdown_table(rows: list[dict], columns: Sequence[str]) -> str:
  lines = ["| " + " | ".join(columns) + " |",
           "| " + " | ".join("---" for _ in columns) + " |"]
  for row in rows:
    lines.append("| " + " | ".join(_fmt(row.get(c)) for c in columns) + " |")
  return "\n".join(lines)


def write_results(name: str, title: str, info: dict, rows: list[dict],
                  columns: Sequence[str], out_dir=None, notes: str = "") -> Path:
  """Writes ``<name>_<device>.json`` and ``.md``; prints the Markdown table."""
  out_dir = Path(out_dir) if out_dir else RESULTS
  out_dir.mkdir(parents=True, exist_ok=True)
  stem = f"{name}_{device_tag(info)}"
  (out_dir / f"{stem}.json").write_text(
      json.dumps(dict(title=title, info=info, rows=rows, notes=notes), indent=1,
                 default=str))
  header = (f"## {title}\n\nDevice: {info['device']} ({info['platform']}), "
            f"host {info['host_cpu']} x{info['host_cores']}; "
            f"jax {info['jax']}, jaxlib {info['jaxlib']}, Python {info['python']}"
            + (f", driver {info['driver']}" if info.get("driver") else "")
            + (f"; load average {info['load_average'][0]:.1f} at start"
               if "load_average" in info else "") + ".\n")
  text = header + ("\n" + notes + "\n" if notes else "") + "\n" + markdown_table(rows, columns) + "\n"
  (out_dir / f"{stem}.md").write_text(text)
  print(text, flush=True)
  return out_dir / f"{stem}.md"

"""Per-launch time of the staged adjoint's per-sample kernels, alone and in variants.

``kernel_times.py`` says where the value-and-grad spends its time; compiling the whole
program again to try a change to one kernel takes about 6 minutes on an H100's host.
This script takes the kernels out of the program instead: it traces
``fused._pallas_backward_staged`` for the paper's closed loop (float32, every rollout's
24 gains, K = 64) with ``fused._pallas_call`` recording each launch (its kernel, inputs
and outputs), builds real inputs (the parameter table, a segment's states and records
as the replay kernel writes them, unit-normal cotangents) and times
each per-sample kernel launched ``--launches`` times in one compiled loop, as the
program launches it. Variants: rollouts per program and warps (``--configs``), the
batch (``--batches``) and ``controller_forward``, the controller's own arithmetic
without its VJP (what the controller VJP kernel costs above its primal).

  python benchmarks/kernel_lab.py --batches 16384 65536 --configs 32x1 64x1 64x2

Rows are written as they finish (``--out-dir``, ``kernel_lab_<device>.jsonl`` and
``.md``); a kernel that fails to compile is reported and the rest go on.
"""

import argparse
import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import common  # pylint: disable=import-error

from asmc_jax.engines.fused import engine as fused, step as fused_step  # pylint: disable=wrong-import-order

PER_SAMPLE = ("finish_vjp_kernel", "rk4_vjp_kernel", "controller_vjp_kernel")


def settings(config, model, gains, block: int, num_warps: int, checkpoint_every: int,
             backend: str = "triton"):
  """The ``fused._Settings`` that ``simulate_fused`` builds for the staged_loop adjoint."""
  return fused._Settings(  # pylint: disable=protected-access
      config, model.num_joints, np.dtype(jnp.float32), block, num_warps, "loop", backend,
      checkpoint_every, fused_step.arm_type(model), fused_step.gain_fields(gains),
      "staged_loop")


def batch_columns(batch: int, robot: str) -> tuple:
  """(plant, model, gains, the inputs' float32 columns) of a paper batch."""
  plant, model, gains, fault, reference = common.paper_batch(batch, jnp.float32, robot=robot)
  zeros = jnp.zeros((batch, model.num_joints), jnp.float32)
  columns = jax.jit(jax.vmap(fused_step.columns))(plant, model, gains, fault, reference,
                                                   zeros, zeros)
  return plant, model, gains, {k: jnp.asarray(v, jnp.float32) for k, v in columns.items()}


def recorded_launches(s, columns, names) -> list:
  """[(kernel, input avals, output shapes, input roles)] of one trace of the staged
  backward. A role names the input that is the parameter table, a segment's k0, or the
  replay's states or record (by identity in the trace: states and record can have the
  same shape), else None."""
  launches, roles, alive = [], {}, []
  real = fused._pallas_call  # pylint: disable=protected-access

  def record(s_, kernel, inputs, outputs):
    del s_
    result = tuple(jnp.zeros(o, jnp.float32) for o in outputs)
    if kernel.__name__ == "replay_kernel":  # (table, start, k0) -> (states, record)
      tagged = zip(("table", "start", "k0", "states", "record"), list(inputs) + list(result))
      roles.update({id(x): role for role, x in tagged})
      alive.extend(list(inputs) + list(result))  # their ids stay theirs
    launches.append((kernel, [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in inputs],
                     [tuple(o) for o in outputs], [roles.get(id(x)) for x in inputs]))
    return result

  num_rows = fused_step.num_state_rows(s.n, s.dtype)
  batch = next(iter(columns.values())).shape[0]
  checkpoints = jax.ShapeDtypeStruct((s.num_segments, num_rows, batch), jnp.float32)
  ct_final = jax.ShapeDtypeStruct((num_rows, batch), jnp.float32)
  fused._pallas_call = record  # pylint: disable=protected-access
  try:
    jax.eval_shape(lambda c, k, f: fused._pallas_backward_staged(s, c, k, f, names),  # pylint: disable=protected-access
                   columns, checkpoints, ct_final)
  finally:
    fused._pallas_call = real  # pylint: disable=protected-access
  return launches


def segment_buffers(s, columns, replay) -> tuple:
  """(table, k0, states, record) of the last segment: its checkpoint from the XLA
  forward, then its K samples' states and records as the replay kernel writes them,
  computed by the same ``record`` in XLA."""
  _, avals, outputs, _ = replay
  table, index, _, padded = fused._table(columns, s.dtype, s.block)  # pylint: disable=protected-access
  xla = s._replace(backend="xla")
  _, _, checkpoints = jax.jit(functools.partial(
      fused._xla_forward_checkpointed, xla))(columns)  # pylint: disable=protected-access
  c = s.num_segments - 1
  start = fused._pad(checkpoints[c], avals[1].shape[:1], padded)  # pylint: disable=protected-access
  k0 = jnp.full((1, padded), c * s.checkpoint_every, jnp.int32)
  num_rows = fused_step.num_state_rows(s.n, s.dtype)

  @jax.jit
  def run(table, start, k0):
    record = fused._row_parts(xla, differentiable=False).record  # pylint: disable=protected-access
    get = lambda name: table[index[name], :]

    def sample(j, carry):
      rows, states, records = carry
      recorded, new = record(k0[0] + j, rows, get)
      states = states.at[j, :num_rows].set(jnp.stack(rows))
      records = records.at[j, :len(recorded)].set(jnp.stack(recorded))
      return new, states, records

    init = (tuple(start[r] for r in range(num_rows)),
            *(jnp.zeros(shape, s.dtype) for shape in outputs))
    return jax.lax.fori_loop(0, s.checkpoint_every, sample, init)[1:]

  states, record = run(table, start, k0)
  return table, k0, states, record


def concrete_inputs(avals, roles, buffers, key) -> list:
  """Inputs for a recorded launch: the table, k0, states and record where its roles say
  so, j as a placeholder (set per launch), unit-normal cotangents elsewhere."""
  table, k0, states, record = buffers
  known = dict(table=table, k0=k0, states=states, record=record)
  out = []
  for i, (aval, role) in enumerate(zip(avals, roles)):
    if role in known:
      out.append(known[role])
    elif aval.shape == (1,):
      out.append(None)
    else:
      out.append(jax.random.normal(jax.random.fold_in(key, i), aval.shape, aval.dtype))
  return out


def timed_loop(s, kernel, inputs, outputs, launches: int, K: int):
  """(compile s, per-launch µs): ``kernel`` launched ``launches`` times in one loop, sample
  j = K - 1 - (i mod K), the first output summed so no launch is dead."""
  slot = next(i for i, x in enumerate(inputs) if x is None)

  def body(i, acc):
    args = list(inputs)
    args[slot] = fused._scalar_input(K - 1 - i % K)  # pylint: disable=protected-access
    first = fused._pallas_call(s, kernel, args, outputs)[0]  # pylint: disable=protected-access
    return acc + first[0, 0]

  run = jax.jit(lambda: jax.lax.fori_loop(0, launches, body, jnp.float32(0)))
  start = time.perf_counter()
  compiled = run.lower().compile()
  compile_s = time.perf_counter() - start
  jax.block_until_ready(compiled())
  times = []
  for _ in range(3):
    start = time.perf_counter()
    jax.block_until_ready(compiled())
    times.append(time.perf_counter() - start)
  return compile_s, float(np.median(times)) / launches * 1e6


def controller_forward_kernel(s, index):
  """A kernel computing the controller part's primal at sample j (no VJP), writing its
  outputs: the controller VJP kernel's arithmetic without the reverse sweep."""
  num_rows = fused_step.num_state_rows(s.n, s.dtype)

  def kernel(table_ref, states_ref, k0_ref, j_ref, out_ref):
    controller = fused._row_parts(s, differentiable=False).controller  # pylint: disable=protected-access
    get = lambda name: table_ref[index[name], :]
    j = j_ref[0]
    rows = tuple(states_ref[j, r, :] for r in range(num_rows))
    values = sum((tuple(part) for part in controller(k0_ref[0, :] + j, rows, get)), ())
    for r, value in enumerate(values):
      out_ref[r, :] = value
  kernel.__name__ = "controller_forward"
  return kernel, 6 * s.n


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--batches", type=int, nargs="+", default=[16384])
  parser.add_argument("--configs", nargs="+", default=["32x1"],
                      help="rollouts per program x warps, e.g. 32x1 64x2")
  parser.add_argument("--kernels", nargs="+", default=list(PER_SAMPLE) + ["controller_forward"],
                      choices=list(PER_SAMPLE) + ["controller_forward"])
  parser.add_argument("--launches", type=int, default=256)
  parser.add_argument("--checkpoint-every", type=int, default=64)
  parser.add_argument("--robot", default="irb120", choices=common.ROBOTS)
  parser.add_argument("--horizon", type=float, default=4.0)
  parser.add_argument("--backend", default="triton", choices=("triton", "interpret"),
                      help="interpret: Pallas' interpreter (to try the script on a CPU)")
  parser.add_argument("--out-dir", default=str(common.RESULTS))
  args = parser.parse_args(argv)
  configs = []
  for text in args.configs:
    block, _, warps = text.partition("x")
    if not (block.isdigit() and warps.isdigit()):
      parser.error(f"--configs {text!r}: must be BLOCKxWARPS, e.g. 32x1")
    configs.append((int(block), int(warps)))

  info = common.device_info()
  config = common.paper_config(horizon=args.horizon)
  out = Path(args.out_dir)
  out.mkdir(parents=True, exist_ok=True)
  stem = out / f"kernel_lab_{common.device_tag(info)}"
  report = [f"## Per-sample kernels of the staged_loop adjoint, alone ({info.get('device')}, "
            f"{args.robot}, float32, every rollout's gains, K = {args.checkpoint_every}, "
            f"{args.launches} launches per loop)", "",
            "| kernel | batch | rollouts x warps per program | per launch [µs] | compile [s] |",
            "| --- | --- | --- | --- | --- |"]
  key = jax.random.PRNGKey(0)
  for batch in args.batches:
    plant, model, gains, columns = batch_columns(batch, args.robot)
    del plant
    names = tuple(sorted(name for name in columns
                         if any(name.startswith(f) for f in fused_step.gain_fields(gains))))
    base = settings(config, model, gains, configs[0][0], configs[0][1], args.checkpoint_every,
                    args.backend)
    launches = recorded_launches(base, columns, names)
    by_name = {launch[0].__name__: launch for launch in launches}
    buffers = segment_buffers(base, columns, by_name["replay_kernel"])
    _, index, _, _ = fused._table(columns, base.dtype, base.block)  # pylint: disable=protected-access
    forward, rows = controller_forward_kernel(base, index)
    _, controller_avals, _, controller_roles = by_name["controller_vjp_kernel"]
    by_name["controller_forward"] = (  # (table, states, k0, j), as the controller VJP's
        forward, controller_avals[:4],
        [(fused._next_pow2(rows), controller_avals[0].shape[-1])], controller_roles[:4])  # pylint: disable=protected-access
    for name in args.kernels:
      kernel, avals, outputs, roles = by_name[name]
      inputs = concrete_inputs(avals, roles, buffers, key)
      for block, warps in configs:
        s = base._replace(block=block, num_warps=warps)
        row = dict(kernel=name, batch=batch, block=block, num_warps=warps, info=info)
        try:
          row["compile_s"], row["per_launch_us"] = timed_loop(
              s, kernel, inputs, outputs, args.launches, args.checkpoint_every)
          line = (f"| {name} | {batch} | {block} x {warps} | {row['per_launch_us']:.1f} "
                  f"| {row['compile_s']:.1f} |")
        except Exception as error:  # pylint: disable=broad-except
          row["error"] = f"{type(error).__name__}: {str(error)[:300]}"
          line = f"| {name} | {batch} | {block} x {warps} | failed: {row['error'][:80]} | |"
        print(line, flush=True)
        report.append(line)
        with open(f"{stem}.jsonl", "a") as f:
          f.write(json.dumps(row) + "\n")
        Path(f"{stem}.md").write_text("\n".join(report) + "\n")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())

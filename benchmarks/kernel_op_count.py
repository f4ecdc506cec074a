"""Arithmetic per sample of the fused engine's GPU kernels, counted on any machine.

Traces the fused forward and its value-and-grad in each adjoint form with the
Triton backend (``jax.make_jaxpr``, no GPU needed), finds every ``pallas_call``
and counts, per rollout, the arithmetic operations of its kernel (elementwise
ops, scan bodies times their length, a ``cond``'s dearest branch) and how many
times the program launches it (the lengths of the XLA loops around it). Their
product over the horizon's samples is the kernel's arithmetic per sample; the
sum over a program, against the forward's, is the least run-time ratio that
program can reach if every kernel ran as efficiently as the forward.

Counts are of JAX primitives before XLA or Triton fuse them (a multiply-add is
two), so ratios mean more than absolute numbers; loads and stores of device
memory are counted apart.

  python benchmarks/kernel_op_count.py
"""

import argparse
import collections
import math
from typing import Iterator

import jax
import jax.numpy as jnp

import common  # pylint: disable=import-error
import kernel_ir_size  # pylint: disable=import-error

ARITHMETIC = frozenset({
    "add", "add_any", "sub", "mul", "div", "neg", "max", "min", "abs", "sign",
    "integer_pow", "pow", "square", "sqrt", "rsqrt", "exp", "exp2", "log", "log1p", "expm1",
    "sin", "cos", "tan", "tanh", "atan2", "logistic", "erf", "select_n", "clamp", "rem",
    "reduce_sum", "reduce_max", "reduce_min", "cumsum"})
TRANSCENDENTAL = frozenset({
    "sqrt", "rsqrt", "exp", "exp2", "log", "log1p", "expm1", "sin", "cos", "tan", "tanh",
    "atan2", "logistic", "erf", "pow"})
MEMORY = frozenset({"get", "swap", "load", "store", "masked_load", "masked_swap"})


def _sub_jaxprs(eqn) -> Iterator:
  for value in eqn.params.values():
    for item in value if isinstance(value, (tuple, list)) else (value,):
      if hasattr(item, "jaxpr") and hasattr(item.jaxpr, "eqns"):
        yield item.jaxpr
      elif hasattr(item, "eqns"):
        yield item


def op_counts(jaxpr, rows: int) -> collections.Counter:
  """Arithmetic, transcendental and memory operations of ``jaxpr`` per rollout.

  Args:
    jaxpr: a kernel's (open) jaxpr, whose arrays have ``rows`` rollouts in all.
    rows: rollouts per kernel program (the block), dividing each op's output size.
  Returns:
    Counter with ``arithmetic``, ``transcendental``, ``memory`` and ``while`` (while
    loops met, counted once each since their trip count is not static).
  """
  counts = collections.Counter()
  for eqn in jaxpr.eqns:
    name = eqn.primitive.name
    if name == "scan":
      for key, value in op_counts(eqn.params["jaxpr"].jaxpr, rows).items():
        counts[key] += value * eqn.params["length"]
    elif name == "cond":
      branches = [op_counts(b.jaxpr, rows) for b in eqn.params["branches"]]
      counts.update(max(branches, key=lambda c: c["arithmetic"]))
    elif name == "while":
      counts["while"] += 1
      counts.update(op_counts(eqn.params["body_jaxpr"].jaxpr, rows))
    elif any(True for _ in _sub_jaxprs(eqn)):
      for sub in _sub_jaxprs(eqn):
        counts.update(op_counts(sub, rows))
    else:
      size = sum(math.prod(v.aval.shape) for v in eqn.outvars if hasattr(v.aval, "shape"))
      per_rollout = size / rows
      if name in ARITHMETIC:
        counts["arithmetic"] += per_rollout
      if name in TRANSCENDENTAL:
        counts["transcendental"] += per_rollout
      if name in MEMORY:
        counts["memory"] += per_rollout
  return counts


def kernel_launches(jaxpr, launches: int = 1) -> Iterator[tuple]:
  """``(kernel function's name, kernel jaxpr, grid, launches)`` for each ``pallas_call``
  in ``jaxpr``, in order; launches is the product of the lengths of the scans around it
  (a while loop's body counts once)."""
  for eqn in jaxpr.eqns:
    if eqn.primitive.name == "pallas_call":
      kernel = eqn.params["jaxpr"]
      yield (kernel.debug_info.func_name, kernel, eqn.params["grid_mapping"].grid,
             launches)
    elif eqn.primitive.name == "scan":
      yield from kernel_launches(eqn.params["jaxpr"].jaxpr, launches * eqn.params["length"])
    else:
      for sub in _sub_jaxprs(eqn):
        yield from kernel_launches(sub, launches)


def _dce_counts(fn, *args) -> collections.Counter:
  """``op_counts`` of ``fn``'s jaxpr (one rollout) after dead-code elimination."""
  from jax._src.interpreters import partial_eval as pe  # pylint: disable=import-outside-toplevel
  jaxpr = jax.make_jaxpr(fn)(*args).jaxpr
  return op_counts(pe.dce_jaxpr(jaxpr, [True] * len(jaxpr.outvars))[0], 1)


def dynamics_vjp_rows(robot) -> list[dict]:
  """Arithmetic of the plant's forward dynamics and of its VJP, by JAX's reverse mode of
  ``forward_dynamics`` and through the RNEA (``forward_dynamics_adjoint``), with respect
  to the parameters and the state or to the state alone, on the fused engine's scalars."""
  from asmc_jax.model import chain
  from asmc_jax.engines.fused import step as fused_step  # pylint: disable=import-outside-toplevel
  from asmc_jax.dynamics import recursions  # pylint: disable=import-outside-toplevel
  from asmc_jax.dynamics.vectors import JointVector  # pylint: disable=import-outside-toplevel
  structure = fused_step.chain_structure(robot) if isinstance(robot, chain.SerialChain) else None
  columns = fused_step._arm_rows(robot, structure)  # pylint: disable=protected-access
  names = sorted(columns)
  n = robot.num_joints
  state = [JointVector(jnp.full((), 0.1 * (i + 1), jnp.float32) for i in range(n))] * 4
  values = [jnp.asarray(columns[name], jnp.float32) for name in names]

  def dynamics(fd):
    def f(values, q, qd, tau):
      by_name = dict(zip(names, values))
      read = lambda name: by_name[name.split(".", 1)[1]]
      arm = fused_step._arm(read, "plant", n,  # pylint: disable=protected-access
                            structure or fused_step.arm_type(robot))
      return fd(arm, q, qd, tau)
    return f

  rows = [dict(function="forward_dynamics", wrt="-",
               arithmetic=_dce_counts(dynamics(recursions.forward_dynamics), values,
                                      *state[:3])["arithmetic"])]
  for form, fd in [("JAX's reverse mode", recursions.forward_dynamics),
                   ("through the RNEA", recursions.forward_dynamics_adjoint)]:
    f = dynamics(fd)
    everything = lambda values, q, qd, tau, ct, f=f: jax.vjp(f, values, q, qd, tau)[1](ct)
    state_only = lambda values, q, qd, tau, ct, f=f: jax.vjp(
        lambda q, qd, tau: f(values, q, qd, tau), q, qd, tau)[1](ct)
    for wrt, vjp in [("parameters and state", everything), ("state", state_only)]:
      rows.append(dict(function=f"VJP, {form}", wrt=wrt,
                       arithmetic=_dce_counts(vjp, values, *state)["arithmetic"]))
  for row in rows:
    row["x_forward_dynamics"] = row["arithmetic"] / rows[0]["arithmetic"]
  return rows


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--robot", default="irb120")
  parser.add_argument("--checkpoint-every", type=int, default=4)
  parser.add_argument("--samples", type=int, default=16,
                      help="the horizon in samples (a multiple of --checkpoint-every)")
  parser.add_argument("--out-dir", default=str(common.RESULTS))
  args = parser.parse_args()
  if args.samples % args.checkpoint_every:
    raise SystemExit(f"--samples {args.samples} is not a multiple of --checkpoint-every "
                     f"{args.checkpoint_every}")
  batch = 128
  config = common.paper_config(horizon=args.samples * 1e-3)
  if config.num_steps != args.samples:
    raise SystemExit(f"the horizon gives {config.num_steps} samples, not {args.samples}")
  plant, model, gains, fault, reference = common.paper_batch(batch, jnp.float32,
                                                             robot=args.robot)
  inputs = (gains, plant, model, fault, reference)
  rows = []
  for program, fn, kernels in kernel_ir_size.fused_programs(config, args.checkpoint_every):
    found = kernel_launches(jax.make_jaxpr(fn)(*inputs).jaxpr)
    for kernel, jaxpr, grid, launches in kernel_ir_size.match_kernels(list(found), kernels):
      counts = op_counts(jaxpr, batch // math.prod(grid))
      rows.append(dict(
          program=program, kernel=kernel, launches_per_sample=launches / args.samples,
          arithmetic_per_launch=counts["arithmetic"],
          arithmetic_per_sample=counts["arithmetic"] * launches / args.samples,
          transcendental_per_sample=counts["transcendental"] * launches / args.samples,
          memory_per_sample=counts["memory"] * launches / args.samples,
          while_loops=counts["while"]))
    total = sum(r["arithmetic_per_sample"] for r in rows if r["program"] == program)
    rows.append(dict(program=program, kernel="all", arithmetic_per_sample=total))
  forward = rows[0]["arithmetic_per_sample"]
  for row in rows:
    row["x_forward"] = row["arithmetic_per_sample"] / forward
  common.write_results(
      f"kernel_op_count_{args.robot}", "Arithmetic per sample of the fused engine's kernels",
      common.device_info(), rows,
      ["program", "kernel", "launches_per_sample", "arithmetic_per_launch",
       "arithmetic_per_sample", "x_forward", "transcendental_per_sample",
       "memory_per_sample", "while_loops"],
      out_dir=args.out_dir,
      notes=f"Robot {args.robot}, float32, the paper's closed loop over {args.samples} "
            f"samples, K = {args.checkpoint_every}; per rollout. arithmetic: JAX's "
            "elementwise primitives in the kernel (a multiply-add counts two), scans times "
            "their length; per sample: per launch x launches / samples; memory: loads and "
            "stores of kernel refs; x_forward: over the forward kernel's arithmetic per "
            "sample.")
  common.write_results(
      f"dynamics_vjp_op_count_{args.robot}", "Arithmetic of the plant dynamics' VJP",
      common.device_info(), dynamics_vjp_rows(jax.tree.map(lambda x: x[0], plant)),
      ["function", "wrt", "arithmetic", "x_forward_dynamics"], out_dir=args.out_dir,
      notes=f"Robot {args.robot}, float32, one call on the fused engine's per-rollout "
            "scalars, after dead-code elimination; arithmetic as above.")


if __name__ == "__main__":
  main()

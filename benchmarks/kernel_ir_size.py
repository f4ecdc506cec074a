"""Size of the fused engine's GPU kernels, measured on any machine.

Lowers the fused forward and its value-and-grad (the adjoint as one kernel,
as ``backward_form="split"``'s replay and reverse kernels, and as
``backward_form="staged"``'s replay kernel and the VJPs of the step's parts:
``finish``, one RK4 stage's dynamics, the controller; ``"staged_loop"``'s, with
the four stages' VJPs as one kernel) for CUDA (Pallas' Triton
lowering, no GPU needed) and reports each Triton kernel's serialized IR (the
MLIR bytecode XLA hands to Triton, in the escaped form the StableHLO text
carries). Triton's compile time grows faster than linearly in kernel size,
so the ratio to the forward kernel (whose GPU compile is 100-175 s) says what
to expect of the backward kernel's before a GPU is at hand. The kernel's code
does not depend on the horizon or the batch beyond the grid, so a short
horizon and a small batch are used.

  python benchmarks/kernel_ir_size.py
"""

import argparse
import re
import time

import jax
import jax.numpy as jnp

import common  # pylint: disable=import-error
import fused_gradient  # pylint: disable=import-error

from asmc_jax.engines.fused import engine as fused  # pylint: disable=wrong-import-order


def triton_kernels(text: str) -> list[tuple[str, int]]:
  """``(name, size)`` of the Triton custom calls in ``text``, in the order the text
  holds them (not the program's): the kernel function's name and the length of its
  ``ir = "..."`` attribute, which the name follows."""
  kernels, start = [], 0
  while (start := text.find(' ir = "', start)) >= 0:
    end = start + len(' ir = "')
    while text[end] != '"':
      end += 2 if text[end] == "\\" else 1
    name = re.search(r'name = "(\w+)"', text[end:end + 200])
    kernels.append((name.group(1) if name else "?", end - start - len(' ir = "')))
    start = end
  return kernels


def match_kernels(found: list[tuple], expected: list[tuple[str, str]]) -> list[tuple]:
  """``(label, *rest)`` for each expected ``(kernel name, label)`` from ``found``'s
  ``(name, *rest)``, the found kernels of one name taken in their order."""
  left, out = list(found), []
  for name, label in expected:
    hit = next((k for k in left if k[0] == name), None)
    if hit is None:
      raise SystemExit(f"no Triton kernel {name!r} left among {[k[0] for k in left]}")
    left.remove(hit)
    out.append((label, *hit[1:]))
  if left:
    raise SystemExit(f"Triton kernels not expected: {[k[0] for k in left]}")
  return out


def fused_programs(config, checkpoint_every: int) -> list[tuple]:
  """``(program, fn, [(kernel name, label), ...])``: the fused forward and its
  value-and-grad in each adjoint form, Triton backend, ``fn(gains, plant, model,
  fault, reference)`` -> the summed tuning loss (and its gradients)."""

  def loss(gains, plant, model, fault, reference, backward_form="auto"):
    result = fused.simulate_fused(plant, model, gains, fault, reference, config=config,
                                  validate=False, backend="triton",
                                  checkpoint_every=checkpoint_every,
                                  backward_form=backward_form)
    return jnp.sum(fused_gradient.tuning_loss(result.metrics))

  def value_and_grad(backward_form):
    return jax.value_and_grad(lambda *a: loss(*a, backward_form=backward_form))

  checkpointing = ("kernel", "checkpointing forward")
  staged = [checkpointing, ("replay_kernel", "replay"), ("finish_vjp_kernel", "finish VJP")]
  return [("forward", loss, [("kernel", "forward")]),
          ("value-and-grad", value_and_grad("one_kernel"),
           [checkpointing, ("kernel", "backward")]),
          ("value-and-grad, split", value_and_grad("split"),
           [checkpointing, ("replay_kernel", "replay"), ("reverse_kernel", "reverse")]),
          ("value-and-grad, staged", value_and_grad("staged"),
           staged + [("stage_vjp_kernel", "RK4 stage VJP"),
                     ("controller_vjp_kernel", "controller VJP")]),
          ("value-and-grad, staged_loop", value_and_grad("staged_loop"),
           staged + [("rk4_vjp_kernel", "RK4 VJP (4 stages)"),
                     ("controller_vjp_kernel", "controller VJP")])]


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--robot", default="irb120")
  parser.add_argument("--checkpoint-every", type=int, default=4)
  parser.add_argument("--out-dir", default=str(common.RESULTS))
  args = parser.parse_args()
  config = common.paper_config(horizon=0.01)
  plant, model, gains, fault, reference = common.paper_batch(128, jnp.float32, robot=args.robot)
  inputs = (gains, plant, model, fault, reference)
  rows = []
  for program, fn, kernels in fused_programs(config, args.checkpoint_every):
    start = time.perf_counter()
    text = jax.jit(fn).trace(*inputs).lower(lowering_platforms=("cuda",)).as_text()
    lower_s = time.perf_counter() - start
    for kernel, size in match_kernels(triton_kernels(text), kernels):
      rows.append(dict(program=program, kernel=kernel, ir_kB=size / 1e3, lower_s=lower_s))
  for row in rows:
    row["x_forward"] = row["ir_kB"] / rows[0]["ir_kB"]
  common.write_results(
      f"kernel_ir_size_{args.robot}", "Triton IR of the fused engine's kernels",
      common.device_info(), rows, ["program", "kernel", "ir_kB", "x_forward", "lower_s"],
      out_dir=args.out_dir,
      notes=f"Robot {args.robot}, float32, the paper's closed loop; ir_kB: the kernel's "
            "serialized Triton IR as the lowered StableHLO text carries it (thousands of "
            "characters); x_forward: over the forward kernel's.")


if __name__ == "__main__":
  main()

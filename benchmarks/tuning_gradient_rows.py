"""How the rollouts share a tuning gradient: the size of each rollout's row.

For a tuning spec at its initial gains, this computes every training
rollout's own gradient d cost_b / d gains (the rows ``tuning.loss_and_grad``
sums) and prints, per rollout, |gains * row_b| (the derivative in log-gain
units, the measure of ``LossSpec.outlier_factor``), its ratio to the batch's
median, its cost and its largest dt max(psi_hat / a, alpha). The table shows
whether a few rollouts carry the clipped step.

Usage:
  python benchmarks/tuning_gradient_rows.py tuning/asmc_bounded.toml --batch 32
  python benchmarks/tuning_gradient_rows.py tuning/asmc_bounded.toml --batch 32 \\
      --out benchmarks/results/outlier_rows_cpu/gradient_rows_b32.md
"""

import argparse
import time

import jax
import numpy as np

from asmc_jax import tuning
from asmc_jax.tuning import loss as tuning_loss


def _rows(spec):
  run = tuning.run.prepare_run(spec)

  def one(gains, plant, fault):
    return tuning_loss.rollout_cost(gains, plant, fault, run.model, run.reference,
                                    run.normalizers, spec.rollout, spec.loss, run.q0)

  grads = jax.jit(jax.vmap(jax.value_and_grad(one, has_aux=True), in_axes=(None, 0, 0)))
  (costs, parts), rows = grads(run.init, run.train.plant, run.train.fault)
  sizes = np.asarray(tuning_loss.gradient_row_sizes(run.init, rows))
  return sizes, np.asarray(costs), np.asarray(parts.ratio).max(axis=-1)


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("config", help="tuning spec (TOML)")
  parser.add_argument("--batch", type=int, default=32, help="training rollouts")
  parser.add_argument("--show", type=int, default=8, help="largest rows listed")
  parser.add_argument("--out", default=None, help="also write the table to this file")
  args = parser.parse_args()
  spec = tuning.load_spec(args.config, overrides={"batch": {"train": args.batch,
                                                            "validation": 4}})
  started = time.perf_counter()
  sizes, costs, ratios = _rows(spec)
  median = np.median(sizes)
  lines = [f"# Gradient rows of {args.config} at its initial gains",
           "",
           f"{args.batch} training rollouts (seed {spec.seed}), horizon {spec.rollout.horizon} s, "
           f"{spec.dtype}, engine xla, {jax.devices()[0].device_kind}; "
           f"{time.perf_counter() - started:.0f} s with compile.",
           "",
           "| quantile | 10% | 50% | 90% | max |",
           "|---|---|---|---|---|",
           "| \\|gains * row\\| | " + " | ".join(
               f"{q:.3g}" for q in np.quantile(sizes, [0.1, 0.5, 0.9, 1.0])) + " |",
           "",
           f"Largest {args.show} rows:",
           "",
           "| rollout | \\|gains * row\\| | / median | cost | max dt psi_hat / a |",
           "|---|---|---|---|---|"]
  for b in np.argsort(sizes)[::-1][:args.show]:
    lines.append(f"| {b} | {sizes[b]:.3g} | {sizes[b] / median:.3g} | {costs[b]:.3g} | "
                 f"{ratios[b]:.3f} |")
  top = np.sort(sizes)[::-1]
  lines += ["", f"Share of the sum of row sizes held by the largest 2: "
            f"{top[:2].sum() / top.sum():.6f}"]
  text = "\n".join(lines)
  print(text)
  if args.out:
    with open(args.out, "w", encoding="utf-8") as f:
      f.write(text + "\n")


if __name__ == "__main__":
  main()

"""The plant dynamics' VJP inside a loop, JAX's reverse mode against the RNEA form.

Reduces the slowdown of ``forward_dynamics_adjoint`` in the fused adjoint as XLA
vector code on a CPU (``results/fused_gradient_xla_dynamics_vjp_cpu/``) to one
``fori_loop`` of four VJPs of the scalar dynamics (``dynamics.recursions``), as
``integrators.looped_rk4_adjoint_stages`` runs them. Cases: the robot as
Python-level constants (one robot for every rollout) or as per-rollout columns
(B,) (the fused engine's ``fused_step._arm``), and the VJP at one point or at a
point that changes with the loop index (as the RK4 stages do). Prints one
markdown table and writes it to ``results/dynamics_vjp_in_loop_<platform>_b<batch>.md``.

  python benchmarks/dynamics_vjp_in_loop.py [--batch 8] [--out-dir DIR]
"""

import argparse
import pathlib
import time

import jax
import jax.numpy as jnp

import asmc_jax
from asmc_jax.engines.fused import step as fused_step
from asmc_jax.dynamics import recursions
from asmc_jax.dynamics.arm import prepare
from asmc_jax.dynamics.vectors import JointVector

FORMS = {"JAX's reverse mode": recursions.forward_dynamics,
         "through the RNEA": recursions.forward_dynamics_adjoint}


def looped_vjps(dynamics, robot_as: str, point: str, batch: int):
  """jit of four VJPs of ``dynamics`` in a ``fori_loop``, and its arguments."""
  robot = asmc_jax.irb120(jnp.float32)
  columns = {f"plant.{k}": jnp.full((batch,), v, jnp.float32)
             for k, v in fused_step._arm_rows(robot).items()}
  q, qd, tau = (JointVector(tuple(x)) for x in
                0.1 * jax.random.normal(jax.random.PRNGKey(0), (3, 6, batch), jnp.float32))

  def run(q, qd, tau, columns):
    if robot_as == "columns":
      arm = fused_step._arm(lambda name: columns[name], "plant", 6)
    else:
      arm = prepare(robot)

    def body(i, ct):
      shift = 0.01 * i if point == "moving" else 0.0
      q_i = JointVector(tuple(x + shift for x in q))
      _, vjp = jax.vjp(lambda q, qd, tau: dynamics(arm, q, qd, tau), q_i, qd, tau)
      return JointVector(tuple(sum(parts) for parts in zip(*vjp(ct))))

    return jax.lax.fori_loop(0, 4, body, tau)

  return jax.jit(run), (q, qd, tau, columns)


def time_case(dynamics, robot_as, point, batch, repeats=5):
  fn, args = looped_vjps(dynamics, robot_as, point, batch)
  t0 = time.perf_counter()
  jax.block_until_ready(fn(*args))
  first = time.perf_counter() - t0
  t0 = time.perf_counter()
  for _ in range(repeats):
    out = fn(*args)
  jax.block_until_ready(out)
  return first, (time.perf_counter() - t0) / repeats


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch", type=int, default=8)
  parser.add_argument("--out-dir", type=pathlib.Path,
                      default=pathlib.Path(__file__).parent / "results")
  args = parser.parse_args()
  platform = jax.devices()[0].platform
  lines = [f"Four VJPs of the IRB 120's forward dynamics in a `fori_loop` (float32, batch "
           f"{args.batch}, {platform}, jax {jax.__version__}).", "",
           "| robot | point | dynamics' VJP | compile + first run [s] | run [ms] |",
           "| --- | --- | --- | --- | --- |"]
  print("\n".join(lines), flush=True)
  for robot_as, point in (("constants", "moving"), ("columns", "fixed"), ("columns", "moving")):
    for form, dynamics in FORMS.items():
      first, run = time_case(dynamics, robot_as, point, args.batch)
      lines.append(f"| {robot_as} | {point} | {form} | {first:.1f} | {run * 1e3:.2f} |")
      print(lines[-1], flush=True)
  out = args.out_dir / f"dynamics_vjp_in_loop_{platform}_b{args.batch}.md"
  out.write_text("\n".join(lines) + "\n")
  print(f"wrote {out}")


if __name__ == "__main__":
  main()

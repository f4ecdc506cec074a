"""Small dense linear algebra, unrolled for the fixed sizes of a 6-DOF arm.

Written as straight-line elementwise code so that, under ``vmap``, XLA fuses a
whole solve into a few kernels instead of calling a batched LAPACK routine.
"""

import jax
import jax.numpy as jnp


def cholesky_factor_entries(a) -> tuple:
  """The Cholesky factor L (a = L L^T) of ``a[i][j]``, j <= i, as (lower, inv_diag):
  ``lower[i][j]`` for j <= i and the n reciprocals 1 / L_jj."""
  n = len(a)
  lower = [[None] * n for _ in range(n)]
  inv_diag = [None] * n
  for j in range(n):
    d = a[j][j] - sum(lower[j][k] * lower[j][k] for k in range(j))
    inv_diag[j] = jax.lax.rsqrt(d)
    lower[j][j] = d * inv_diag[j]
    for i in range(j + 1, n):
      s = a[i][j] - sum(lower[i][k] * lower[j][k] for k in range(j))
      lower[i][j] = s * inv_diag[j]
  return lower, inv_diag


def cholesky_factored_solve(factor, b) -> list:
  """x with L L^T x = b, ``factor`` = ``cholesky_factor_entries(a)``: the n entries of x."""
  lower, inv_diag = factor
  n = len(b)
  y = [None] * n
  for i in range(n):
    y[i] = (b[i] - sum(lower[i][k] * y[k] for k in range(i))) * inv_diag[i]
  x = [None] * n
  for i in reversed(range(n)):
    x[i] = (y[i] - sum(lower[k][i] * x[k] for k in range(i + 1, n))) * inv_diag[i]
  return x


def cholesky_solve_entries(a, b) -> list:
  """``cholesky_solve`` on entries: ``a[i][j]`` for j <= i and ``b[i]``.

  The entries may be scalars or arrays of one shape (the fused kernel's
  per-rollout columns); only the lower triangle of ``a`` is read.

  Returns:
    the n entries of x.
  """
  return cholesky_factored_solve(cholesky_factor_entries(a), b)


def cholesky_solve(a: jax.Array, b: jax.Array) -> jax.Array:
  """Solves ``a x = b`` for a symmetric positive definite ``a``.

  Args:
    a: (n, n) symmetric positive definite matrix; only its lower triangle is
      read.
    b: (n,) right-hand side.

  Returns:
    x: (n,) the solution.
  """
  n = a.shape[-1]
  lower_triangle = [[a[i, j] for j in range(i + 1)] for i in range(n)]
  return jnp.stack(cholesky_solve_entries(lower_triangle, [b[i] for i in range(n)]))

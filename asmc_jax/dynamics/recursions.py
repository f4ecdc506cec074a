"""The recursive algorithms of eq. (1) on per-joint scalars.

``rnea`` (recursive Newton-Euler), ``crba`` (composite rigid body algorithm,
eq. (20)) and ``forward_dynamics`` (eq. (3), by an unrolled Cholesky solve)
take an ``Arm`` (``prepare``) and n per-joint scalars: the form one GPU
thread of the fused engine runs, one column per rollout. The array API of
``asmc_jax.dynamics`` is the same algorithms on (n,) arrays (tests hold the
two equal). The structure (6 joints, the first joint's structural zeros) is
unrolled at trace time. ``forward_dynamics_adjoint`` is ``forward_dynamics``
with its derivatives through the RNEA (what the fused engine's adjoint
differentiates).
"""

import functools

import jax
import jax.numpy as jnp

from asmc_jax.dynamics import linalg
from asmc_jax.dynamics.arm import Arm, armature_of, placements
from asmc_jax.dynamics.vectors import JointVector, add, cross, mat_vec, scale


def rnea(arm: Arm, joints, qd, qdd) -> list:
  """tau of eq. (1) by recursive Newton-Euler, as n scalars.

  Args:
    arm: the prepared robot.
    joints: ``placements(arm, q)``.
    qd, qdd: n joint rates and accelerations; ``qdd`` None is q'' = 0.
  """
  n = len(joints)
  zero = jnp.zeros_like(joints[0].cos)
  accel = joints[0].gravity_in_child(arm.gravity)
  omega = (zero, zero, qd[0])
  omega_dot = (zero, zero, zero if qdd is None else qdd[0])
  forces, moments = [], []
  for i in range(n):
    j = joints[i]
    if i:
      accel = j.to_child(add(add(accel, j.cross_offset(omega_dot)),
                             cross(omega, j.cross_offset(omega))))
      omega_in = j.to_child(omega)
      omega = (omega_in[0], omega_in[1], omega_in[2] + qd[i])
      turned = j.to_child(omega_dot)
      omega_dot = (turned[0] + omega_in[1] * qd[i], turned[1] - omega_in[0] * qd[i],
                   turned[2] if qdd is None else turned[2] + qdd[i])
    com, inertia = arm.com[i], arm.inertia[i]
    accel_com = add(add(accel, cross(omega_dot, com)), cross(omega, cross(omega, com)))
    force = scale(arm.mass[i], accel_com)
    moment = add(add(mat_vec(inertia, omega_dot), cross(omega, mat_vec(inertia, omega))),
                 cross(com, force))
    forces.append(force)
    moments.append(moment)
  tau = [None] * n
  force, moment = forces[-1], moments[-1]
  tau[-1] = moment[2]
  for i in reversed(range(n - 1)):
    j = joints[i + 1]
    child_force = j.to_parent(force)
    moment = add(add(moments[i], j.to_parent(moment)), j.offset_cross(child_force))
    force = add(forces[i], child_force)
    tau[i] = moment[2]
  armature = armature_of(arm)
  if armature is not None and qdd is not None:
    tau = [t if _is_zero(a) else t + a * acc for t, a, acc in zip(tau, armature, qdd)]
  return tau


def _is_zero(value) -> bool:
  """A Python-number 0 (a ``ChainStructure``'s folded entry): nothing to add."""
  return isinstance(value, (int, float)) and value == 0


def crba(arm: Arm, joints) -> list:
  """M(q) of eq. (20) by the composite rigid body algorithm: n x n nested list."""
  n = len(joints)
  comp_m, comp_h, comp_i = [None] * n, [None] * n, [None] * n
  first, about_origin = [], []
  for i in range(n):
    mass, com, inertia = arm.mass[i], arm.com[i], arm.inertia[i]
    first.append(scale(mass, com))
    x, y, z = com[0], com[1], com[2]
    sq = x * x + y * y + z * z
    skew_sq = (sq - x * x, sq - y * y, sq - z * z, -x * y, -x * z, -y * z)
    central = (inertia[0][0], inertia[1][1], inertia[2][2], inertia[0][1], inertia[0][2],
               inertia[1][2])
    about_origin.append(tuple(c + mass * s for c, s in zip(central, skew_sq)))
  comp_m[-1], comp_h[-1], comp_i[-1] = arm.mass[n - 1], first[-1], about_origin[-1]
  for i in reversed(range(n - 1)):
    j = joints[i + 1]
    m_c = comp_m[i + 1]
    h = j.to_parent(comp_h[i + 1])
    shift = j.inertia_shift(m_c, h)
    comp_m[i] = arm.mass[i] + m_c
    comp_h[i] = add(add(first[i], h), j.scaled_offset(m_c))
    turned = j.sym_to_parent(comp_i[i + 1])
    comp_i[i] = tuple(a + b + c for a, b, c in zip(about_origin[i], turned, shift))
  entries = [[None] * n for _ in range(n)]
  for i in range(n):
    _, _, zz, _, xz, yz = comp_i[i]
    moment = (xz, yz, zz)
    force = (-comp_h[i][1], comp_h[i][0], jnp.zeros_like(zz))
    entries[i][i] = zz
    for k in reversed(range(i)):
      j = joints[k + 1]
      force = j.to_parent(force)
      moment = add(j.to_parent(moment), j.offset_cross(force))
      entries[i][k] = entries[k][i] = moment[2]
  armature = armature_of(arm)
  if armature is not None:
    for i, a in enumerate(armature):
      if not _is_zero(a):
        entries[i][i] = entries[i][i] + a
  return entries


def _forward_dynamics_factored(arm: Arm, q, qd, tau):
  """``forward_dynamics`` and the Cholesky factor of M(q) it solved with."""
  joints = placements(arm, q)
  bias = rnea(arm, joints, qd, None)
  rhs = [t - b for t, b in zip(tau, bias)]
  factor = linalg.cholesky_factor_entries(crba(arm, joints))
  return JointVector(linalg.cholesky_factored_solve(factor, rhs)), factor


def forward_dynamics(arm: Arm, q, qd, tau) -> JointVector:
  """q'' = M^{-1}(tau - C q' - g), eq. (3), as n scalars."""
  return _forward_dynamics_factored(arm, q, qd, tau)[0]


def forward_dynamics_adjoint(arm: Arm, q, qd, tau) -> JointVector:
  """``forward_dynamics`` whose derivatives go through ``rnea``, not M^{-1}.

  q'' solves ID(x, q'') = tau, ID the inverse dynamics of eq. (1) (``rnea``)
  and x = (arm, q, q'); as dID/dq'' = M(q), dq'' = M^{-1} (dtau - dID/dx dx):
  one JVP of the RNEA at (x, q'') and a solve by the forward pass's Cholesky
  factor. Its transpose (reverse mode) is M^{-1} c for tau and -(dID/dx)^T of
  it for x, one VJP of the RNEA, instead of JAX's transpose of the CRBA, the
  factorization and the RNEA. The primal is ``forward_dynamics``' own (bitwise
  the same values). A ``custom_jvp`` (Pallas' Triton lowering takes it, not a
  ``custom_vjp``); inputs with zero tangents are left out of the RNEA's JVP.
  The arm's Python-number leaves (a ``ChainStructure``'s fixed entries) stay
  constants.
  """
  leaves, treedef = jax.tree.flatten(arm)
  is_fixed = lambda leaf: isinstance(leaf, (int, float))
  fixed = tuple((i, leaf) for i, leaf in enumerate(leaves) if is_fixed(leaf))
  traced = [leaf for leaf in leaves if not is_fixed(leaf)]
  return _forward_dynamics_adjoint((treedef, fixed), traced, q, qd, tau)


def _rebuild_arm(layout, traced):
  treedef, fixed = layout
  leaves, traced, fixed = [], list(traced), dict(fixed)
  for i in range(treedef.num_leaves):
    leaves.append(fixed[i] if i in fixed else traced.pop(0))
  return jax.tree.unflatten(treedef, leaves)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _forward_dynamics_adjoint(layout, traced, q, qd, tau):
  return forward_dynamics(_rebuild_arm(layout, traced), q, qd, tau)


def _is_zero(tangent) -> bool:
  return isinstance(tangent, jax.custom_derivatives.SymbolicZero)


def _tangent_leaves(primal, tangent) -> list:
  """``tangent``'s leaves, one per leaf of ``primal``, None where it is a symbolic zero."""
  count = len(jax.tree.leaves(primal))
  if _is_zero(tangent):
    return [None] * count
  return [None if _is_zero(t) else t for t in jax.tree.leaves(tangent, is_leaf=_is_zero)]


def _forward_dynamics_adjoint_jvp(layout, primals, tangents):
  traced, q, qd, tau = primals
  qdd, factor = _forward_dynamics_factored(_rebuild_arm(layout, traced), q, qd, tau)
  leaves, treedef = jax.tree.flatten((traced, q, qd))
  dots = sum((_tangent_leaves(p, t) for p, t in zip(primals[:3], tangents[:3])), [])
  moving = [i for i, dot in enumerate(dots) if dot is not None]

  def inverse_dynamics(*moved):
    args = list(leaves)
    for i, value in zip(moving, moved):
      args[i] = value
    traced, q, qd = jax.tree.unflatten(treedef, args)
    arm = _rebuild_arm(layout, traced)
    return rnea(arm, placements(arm, q), qd, qdd)

  rhs = [jnp.zeros_like(a) if dot is None else dot
         for a, dot in zip(qdd, _tangent_leaves(tau, tangents[3]))]
  if moving:  # the RNEA's JVP at q'' over the inputs that move
    _, d_id = jax.jvp(inverse_dynamics, tuple(leaves[i] for i in moving),
                      tuple(dots[i] for i in moving))
    rhs = [r - d for r, d in zip(rhs, d_id)]
  return qdd, JointVector(linalg.cholesky_factored_solve(factor, rhs))


_forward_dynamics_adjoint.defjvp(_forward_dynamics_adjoint_jvp, symbolic_zeros=True)

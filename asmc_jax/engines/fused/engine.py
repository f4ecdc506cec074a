"""The fused engine: whole rollouts as one GPU kernel, with a discrete adjoint.

Under ``jit(vmap(rollout))`` each control sample is a chain of 30-40 small
dependent GPU kernels (the 3 x 3 and 6 x 6 algebra of the recursions), so a
GPU waits on latency rather than computing. Here the whole scan runs inside
one Pallas (Triton) kernel: each GPU thread carries one closed loop through
all samples, running ``fused.step.step_fn``'s step (the same maths as
``engines.xla.rollout``, written as straight-line code on per-joint scalars).
Off the GPU the same step runs as XLA vector code on (B,) arrays
(``backend="xla"``).

Reverse mode (``jax.grad`` / ``vjp`` of any function of the metrics, with
respect to gains, faults, references, initial states and the plant's and the
model's parameters) is a discrete adjoint behind a ``custom_vjp``:

* forward: the step as above, the state (a flat tuple of S rows) stored
  every K samples: C = ceil(T / K) checkpoints, (C, S, B) in device memory;
* backward: segments from last to first; each re-runs its K samples from
  its checkpoint into a (K, S, B) buffer, then applies the VJP of the step
  (derived by JAX from the same straight-line code) from its last sample to
  its first, summing the inputs' cotangents. On a GPU the backward is one
  kernel (one thread per rollout), as the forward is; with
  ``backward_form="split"``, two kernels per segment (the replay, then the
  reverse), each smaller for Triton to compile; with
  ``backward_form="staged"``, a replay kernel per segment and, per sample,
  the VJPs of the step's parts (``fused.step.StepParts``) as kernels of their
  own: ``finish``, each RK4 stage's plant dynamics, the controller and fault.
  ``"staged_loop"`` runs the four RK4 stages' VJPs as a loop in one kernel
  instead (3 launches per sample instead of 6), and ``backward_form="auto"``
  picks it wherever the cut applies (RK4, ``stage_form="loop"``). The Pallas
  adjoints differentiate the plant's dynamics through the RNEA
  (``forward_dynamics_adjoint``) rather than through M(q)^{-1}; XLA vector
  code keeps JAX's own reverse mode.

Memory is O(B S (T / K + K)); K = ceil(sqrt(T)) by default
(``RolloutConfig.checkpoint_every``). Samples past T in the last segment are
identity steps. The cotangents computed are only those of the inputs being
differentiated (``custom_vjp`` with symbolic zeros), so a gradient with
respect to the gains alone carries 4n accumulators per thread. Non-smooth
metrics get JAX's subgradients: ``max_abs_error`` and ``max_abs_tau`` that of
``maximum`` at the sample attaining the max, ``iae`` sign(e); ``diverged``
and ``divergence_time`` have zero derivative. A diverged rollout's frozen
state passes no cotangent past its divergence.

Backends: the forward and the adjoint may run in different code forms. The
default (``"auto"``) on a GPU runs the forward as the Triton kernel for a
standard-DH arm of up to 6 joints and the adjoint as XLA vector code; the
Triton adjoints are asked for with ``backend="triton"``. Off a GPU both are
XLA vector code. Compile and run times of each form are in the docs'
results pages (``docs/results/benchmarks.md``).

A call pads its batch up to a bucket (``bucket_size``: powers of two, then
multiples of a chunk) and slices the results back, so callers whose B varies
compile once per bucket rather than once per B.

Limits: the pure-JAX plant, a ``Sinusoid`` reference, metrics only; the GPU
backward needs ``plant_substeps == 1`` (JAX's transpose of the sub-step loop
stacks residuals, which the Triton lowering rejects; ``"xla"`` takes any).
"""

import functools
import math
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from asmc_jax import validation
from asmc_jax.control import controllers
from asmc_jax.control import integrators
from asmc_jax.control import metrics as metrics_lib
from asmc_jax.dynamics import dh
from asmc_jax.dynamics.vectors import JointVector
from asmc_jax.engines import table
from asmc_jax.engines.config import BACKWARD_FORMS, FUSED_BACKENDS, RolloutConfig, RolloutResult
from asmc_jax.engines.fused import step as fused_step
from asmc_jax.model import chain as chain_lib
from asmc_jax.model import faults as faults_lib
from asmc_jax.model.robot import Robot
from asmc_jax.model.trajectory import Sinusoid

BACKENDS = tuple(b for b in FUSED_BACKENDS if b != "auto")  # the concrete code forms
DERIVATIVES = ("reverse", "forward")
STAGE_FORMS = fused_step.STAGE_FORMS


class _Settings(NamedTuple):
  """Static options of one fused batch (hashable)."""

  config: RolloutConfig
  n: int
  dtype: np.dtype
  block: int
  num_warps: int
  stage_form: str
  backend: str
  checkpoint_every: int
  kind: object = None  # fused_step.arm_type, or a fused_step.ChainStructure
  gains_given: tuple = fused_step.PAPER_GAIN_FIELDS  # fused_step.gain_fields
  backward_form: str = "one_kernel"  # one of BACKWARD_FORMS (Pallas backends only)
  adjoint_backend: str = ""  # the checkpointing forward's and the backward's; "": backend

  def for_adjoint(self) -> "_Settings":
    """These settings with the adjoint's backend in place of the forward's."""
    return self._replace(backend=self.adjoint_backend or self.backend)

  @property
  def num_segments(self) -> int:
    return -(-self.config.num_steps // self.checkpoint_every)


TRITON_FORWARD_MAX_JOINTS = 6  # standard-DH arms whose forward kernel is known to compile


def default_backend(model=None) -> str:
  """The forward's backend of ``"auto"``: ``"triton"`` on a GPU for a standard-DH
  ``Robot`` of at most ``TRITON_FORWARD_MAX_JOINTS`` joints (or when ``model`` is
  None), else ``"xla"``."""
  if jax.default_backend() != "gpu":
    return "xla"
  compiles = model is None or (isinstance(model, Robot)
                               and model.num_joints <= TRITON_FORWARD_MAX_JOINTS)
  return "triton" if compiles else "xla"


def resolve_backends(requested: str, model=None) -> tuple[str, str]:
  """(forward, adjoint) backends of ``simulate_fused(backend=requested)``.

  ``"auto"``: (``default_backend(model)``, ``"xla"``); any other choice runs both.
  """
  if requested == "auto":
    return default_backend(model), "xla"
  return requested, requested


def resolve_backward_form(requested: str, config: RolloutConfig, stage_form: str) -> str:
  """The Pallas adjoint's form for ``simulate_fused(backward_form=requested)``.

  ``"auto"``: ``"staged_loop"`` where the staged cut applies (``integrator="rk4"``,
  ``stage_form="loop"``, ``plant_substeps=1``), else ``"one_kernel"``; any other
  choice as given.
  """
  if requested != "auto":
    return requested
  return "staged_loop" if _staged_applies(config, stage_form) else "one_kernel"


STAGED_FORMS = ("staged", "staged_loop")


def _staged_applies(config: RolloutConfig, stage_form: str) -> bool:
  """Whether the staged adjoint's cut (at RK4's stages, one plant sub-step) fits."""
  return (config.integrator, stage_form, config.plant_substeps) == ("rk4", "loop", 1)


def _next_pow2(x: int) -> int:
  return 1 << max(0, (x - 1).bit_length())


def default_checkpoint_every(config: RolloutConfig) -> int:
  """K of the adjoint: ``config.checkpoint_every``, else ceil(sqrt(num_steps))."""
  return config.checkpoint_every or math.isqrt(config.num_steps - 1) + 1


# --- The step, as the engine runs it ---------------------------------------------


def _dynamics_adjoint(s: _Settings, differentiable: bool) -> bool:
  """Whether the adjoint differentiates the plant through the RNEA
  (``forward_dynamics_adjoint``): in the Pallas kernels, where it was measured
  faster; XLA vector code keeps JAX's own reverse mode of the dynamics."""
  return differentiable and s.backend != "xla"


def _step_options(s: _Settings, differentiable: bool) -> tuple:
  """The arguments of ``fused_step.step_fn`` and ``fused_step.step_parts`` for ``s``."""
  return (s.config, s.n, s.dtype, s.stage_form, differentiable, s.kind, s.gains_given,
          _dynamics_adjoint(s, differentiable))


def _step_and_init(s: _Settings, differentiable: bool = False):
  return fused_step.step_fn(*_step_options(s, differentiable))


def _masked_row_step(s: _Settings, differentiable: bool):
  """``step`` on rows; samples k >= T (the last segment's tail) leave the rows as they are."""
  step, _ = _step_and_init(s, differentiable)
  num_steps = s.config.num_steps

  def row_step(k, rows, get):
    new = fused_step.carry_to_rows(
        step(k, fused_step.carry_from_rows(rows, s.n, s.dtype), get), s.dtype)
    return _masked(num_steps, k, new, rows)

  return row_step


def _masked(num_steps: int, k, new, rows) -> tuple:
  """``new`` for samples k < T, ``rows`` (an identity step) past the horizon."""
  return tuple(jnp.where(k < num_steps, a, b) for a, b in zip(new, rows))


class _RowParts(NamedTuple):
  """``fused_step.StepParts`` on rows, as the staged adjoint's kernels use them.

  ``record(k, rows, get) -> (record, rows')``: the step, masked (rows with k >= T
  stay as they are), and its ``record``: the controlled rows (tau_c, e,
  psi_hat_next: 3n), tau_a (n), (q_next, qd_next) (2n) and RK4's stage inputs
  xs, vs (4n each), 14n values. ``finish(k, rows, controlled, integrated, get)``:
  the masked rows' after the plant step. ``controller(k, rows, get)``: (tau_c,
  tau_a, e, psi_hat_next, q, qd), n each. ``dynamics(get)``: the plant's
  ``forward_dynamics`` (``forward_dynamics_adjoint`` in a Pallas adjoint) as
  (q, qd, tau_a) -> qdd.
  """

  record: Callable
  finish: Callable
  controller: Callable
  dynamics: Callable


_RECORD = ("controlled", 3), ("tau_a", 1), ("integrated", 2), ("xs", 4), ("vs", 4)


def _record_offset(n: int, name: str) -> int:
  """First row of ``name`` in a ``_RowParts.record`` of n joints."""
  offset = 0
  for field, count in _RECORD:
    if field == name:
      return offset
    offset += count * n
  raise KeyError(name)


def _row_parts(s: _Settings, differentiable: bool) -> _RowParts:
  parts = fused_step.step_parts(*_step_options(s, differentiable))
  n, num_steps, h = s.n, s.config.num_steps, s.config.dt
  carry = lambda rows: fused_step.carry_from_rows(rows, n, s.dtype)

  def finish(k, rows, controlled, integrated, get):
    by_kind = (controlled[:n], controlled[n:2 * n], controlled[2 * n:])
    q_next, qd_next = JointVector(integrated[:n]), JointVector(integrated[n:])
    new = fused_step.carry_to_rows(
        parts.finish(k, carry(rows), by_kind, (q_next, qd_next), get), s.dtype)
    return _masked(num_steps, k, new, rows)

  def record(k, rows, get):
    controlled = parts.control(k, carry(rows), get)
    tau_a = parts.actuate(k, controlled[0], get)
    (q_next, qd_next), (xs, vs) = integrators.looped_rk4_stages(
        parts.plant_dynamics, parts.plant_arm(get), JointVector(rows[:n]),
        JointVector(rows[n:2 * n]), tau_a, h)
    controlled, integrated = sum(controlled, ()), tuple(q_next) + tuple(qd_next)
    flat = (controlled + tuple(tau_a) + integrated + sum((tuple(x) for x in xs), ())
            + sum((tuple(v) for v in vs), ()))
    return flat, finish(k, rows, controlled, integrated, get)

  def controller(k, rows, get):
    tau, error, psi_next = parts.control(k, carry(rows), get)
    tau_a = parts.actuate(k, tau, get)
    return tau, tuple(tau_a), error, psi_next, tuple(rows[:n]), tuple(rows[n:2 * n])

  def dynamics(get):
    plant = parts.plant_arm(get)
    return lambda q, qd, tau: parts.plant_dynamics(plant, q, qd, tau)

  return _RowParts(record, finish, controller, dynamics)


def _output_rows(s: _Settings, rows) -> list:
  return fused_step.outputs(fused_step.carry_from_rows(rows, s.n, s.dtype), s.n, s.dtype)


def _init_rows(s: _Settings, get) -> tuple:
  _, init = _step_and_init(s)
  return fused_step.carry_to_rows(init(get), s.dtype)


def _names_read(read_by, names, dtype) -> tuple:
  """The names in ``names`` (in order) whose columns ``read_by(get)`` reads."""
  seen = set()

  def get(name):
    seen.add(name)
    return jnp.zeros((1,), dtype)

  jax.eval_shape(lambda: (read_by(get), jnp.zeros(()))[1])
  return tuple(name for name in names if name in seen)


def _with_values(get, values):
  """``get`` with the columns in ``values`` read from there (the differentiated ones)."""
  return lambda name: values[name] if name in values else get(name)


def _step_vjp(s: _Settings, k, rows, ct_rows, get, names):
  """Cotangents (rows, {name: column}) of one masked step at ``rows``."""
  row_step = _masked_row_step(s, differentiable=True)
  values = {name: get(name) for name in names}

  def f(rows, values):
    return row_step(k, rows, _with_values(get, values))

  _, vjp = jax.vjp(f, tuple(rows), values)
  return vjp(tuple(ct_rows))


# --- Forward: the metrics, and optionally the checkpoints -----------------------


def _xla_forward(s: _Settings, columns):
  get = columns.__getitem__
  step, init = _step_and_init(s)
  carry = jax.lax.fori_loop(0, s.config.num_steps, lambda k, c: step(k, c, get), init(get))
  return jnp.stack(fused_step.outputs(carry, s.n, s.dtype))


def _xla_forward_checkpointed(s: _Settings, columns):
  get = columns.__getitem__
  row_step = _masked_row_step(s, differentiable=False)
  K = s.checkpoint_every

  def segment(rows, c):
    new = jax.lax.fori_loop(0, K, lambda j, r: row_step(c * K + j, r, get), rows)
    return new, jnp.stack(rows)

  final, checkpoints = jax.lax.scan(segment, _init_rows(s, get), jnp.arange(s.num_segments))
  return jnp.stack(_output_rows(s, final)), jnp.stack(final), checkpoints


def _xla_backward(s: _Settings, columns, checkpoints, ct_final, names):
  get = columns.__getitem__
  row_step = _masked_row_step(s, differentiable=False)
  K = s.checkpoint_every

  def segment(carry, c):
    ct_rows, ct_values = carry

    def replay(rows, j):
      return row_step(c * K + j, rows, get), jnp.stack(rows)

    _, states = jax.lax.scan(replay, tuple(checkpoints[c]), jnp.arange(K))

    def reverse(carry, j):
      ct_rows, ct_values = carry
      d_rows, d_values = _step_vjp(s, c * K + j, tuple(states[j]), ct_rows, get, names)
      return (d_rows, jax.tree.map(jnp.add, ct_values, d_values)), None

    return jax.lax.scan(reverse, (ct_rows, ct_values), jnp.arange(K), reverse=True)[0], None

  zeros = {name: jnp.zeros_like(columns[name]) for name in names}
  (ct_rows, ct_values), _ = jax.lax.scan(segment, (tuple(ct_final), zeros),
                                         jnp.arange(s.num_segments), reverse=True)
  return ct_rows, ct_values


# --- Pallas plumbing -------------------------------------------------------------


def _pad(x, shape, padded: int):
  """``x`` zero-padded to ``shape`` on its leading axes and to ``padded`` rollouts
  on its last by repeating rollout 0 (so padding rollouts stay finite)."""
  x = jnp.pad(x, [(0, size - dim) for size, dim in zip(shape, x.shape[:-1])] + [(0, 0)])
  return jnp.concatenate([x, jnp.repeat(x[..., :1], padded - x.shape[-1], axis=-1)], axis=-1)


def _table(columns, dtype, block: int):
  """The columns as one (rows, padded B) table, rows padded to a power of two."""
  names = sorted(columns)
  batch = columns[names[0]].shape[0]
  padded = -(-batch // block) * block
  table = jnp.stack([jnp.asarray(columns[name], dtype) for name in names])
  table = _pad(table, (_next_pow2(len(names)),), padded)
  return table, {name: r for r, name in enumerate(names)}, batch, padded


def _pallas_call(s: _Settings, kernel, inputs, outputs):
  """``pallas_call`` over (rows..., padded) arrays, blocks of ``s.block`` rollouts.

  ``inputs`` are arrays, ``outputs`` their (shape, dtype) pairs; every array's
  last axis is the rollouts, its leading axes taken whole, except 1-D inputs:
  scalars of every program (``_scalar_input``), taken whole.
  """
  from jax.experimental import pallas as pl  # pylint: disable=import-outside-toplevel

  def spec(shape):
    if len(shape) == 1:
      return pl.BlockSpec(tuple(shape), lambda i: (0,))
    lead = tuple(shape[:-1])
    return pl.BlockSpec(lead + (s.block,), lambda i: (0,) * len(lead) + (i,))

  padded = inputs[0].shape[-1]
  extra = {}
  if s.backend == "triton":
    from jax.experimental.pallas import triton as plgpu  # pylint: disable=import-outside-toplevel
    extra["compiler_params"] = plgpu.CompilerParams(num_warps=s.num_warps, num_stages=1)
  return pl.pallas_call(
      kernel,
      out_shape=tuple(jax.ShapeDtypeStruct(shape, s.dtype) for shape in outputs),
      grid=(padded // s.block,),
      in_specs=[spec(x.shape) for x in inputs],
      out_specs=tuple(spec(shape) for shape in outputs),
      interpret=s.backend == "interpret", **extra)(*inputs)


def _scalar_input(x) -> jax.Array:
  """An int32 scalar as a (1,) kernel input, which the kernel reads as ``ref[0]``."""
  return jnp.reshape(jnp.asarray(x, jnp.int32), (1,))


def _num_outputs(s: _Settings) -> int:
  return sum(s.n if joint_field else 1 for _, joint_field in fused_step.metric_fields(s.n, s.dtype))


def _pallas_forward(s: _Settings, columns):
  table, index, batch, padded = _table(columns, s.dtype, s.block)

  def kernel(table_ref, out_ref):
    get = lambda name: table_ref[index[name], :]
    step, init = _step_and_init(s)  # inside the kernel: its constants are the kernel's
    carry = jax.lax.fori_loop(0, s.config.num_steps, lambda k, c: step(k, c, get), init(get))
    for r, value in enumerate(fused_step.outputs(carry, s.n, s.dtype)):
      out_ref[r, :] = value

  (out,) = _pallas_call(s, kernel, [table], [(_next_pow2(_num_outputs(s)), padded)])
  return out[:_num_outputs(s), :batch]


def _pallas_forward_checkpointed(s: _Settings, columns):
  table, index, batch, padded = _table(columns, s.dtype, s.block)
  num_rows = fused_step.num_state_rows(s.n, s.dtype)
  K = s.checkpoint_every

  def kernel(table_ref, out_ref, final_ref, checkpoint_ref):
    get = lambda name: table_ref[index[name], :]
    row_step = _masked_row_step(s, differentiable=False)

    def segment(c, rows):
      for r, value in enumerate(rows):
        checkpoint_ref[c, r, :] = value
      return jax.lax.fori_loop(0, K, lambda j, rows: row_step(c * K + j, rows, get), rows)

    final = jax.lax.fori_loop(0, s.num_segments, segment, _init_rows(s, get))
    for r, value in enumerate(_output_rows(s, final)):
      out_ref[r, :] = value
    for r, value in enumerate(final):
      final_ref[r, :] = value

  state_rows = _next_pow2(num_rows)
  out, final, checkpoints = _pallas_call(
      s, kernel, [table], [(_next_pow2(_num_outputs(s)), padded), (state_rows, padded),
                           (_next_pow2(s.num_segments), state_rows, padded)])
  return (out[:_num_outputs(s), :batch], final[:num_rows, :batch],
          checkpoints[:s.num_segments, :num_rows, :batch])


def _pallas_backward(s: _Settings, columns, checkpoints, ct_final, names):
  if s.backward_form == "split":
    return _pallas_backward_split(s, columns, checkpoints, ct_final, names)
  if s.backward_form in STAGED_FORMS:
    return _pallas_backward_staged(s, columns, checkpoints, ct_final, names)
  table, index, batch, padded = _table(columns, s.dtype, s.block)
  num_rows = fused_step.num_state_rows(s.n, s.dtype)
  state_rows = _next_pow2(num_rows)
  K = s.checkpoint_every
  checkpoints = _pad(checkpoints, (_next_pow2(s.num_segments), state_rows), padded)
  ct_final = _pad(ct_final, (state_rows,), padded)

  def kernel(table_ref, checkpoint_ref, ct_final_ref, ct_rows_ref, ct_values_ref,
             replay_ref):
    get = lambda name: table_ref[index[name], :]

    def segment(i, carry):
      c = s.num_segments - 1 - i
      _replay_segment(s, c * K, tuple(checkpoint_ref[c, r, :] for r in range(num_rows)),
                      replay_ref, get)
      return _reverse_segment(s, c * K, replay_ref, carry, get, names)

    ct_rows = tuple(ct_final_ref[r, :] for r in range(num_rows))
    zeros = {name: jnp.zeros_like(ct_rows[0]) for name in names}
    ct_rows, ct_values = jax.lax.fori_loop(0, s.num_segments, segment, (ct_rows, zeros))
    _write_cotangents(ct_rows, ct_values, names, ct_rows_ref, ct_values_ref)

  ct_rows, ct_values, _ = _pallas_call(
      s, kernel, [table, checkpoints, ct_final],
      [(state_rows, padded), (_next_pow2(max(len(names), 1)), padded),
       (_next_pow2(K), state_rows, padded)])
  return (tuple(ct_rows[:num_rows, :batch]),
          {name: ct_values[r, :batch] for r, name in enumerate(names)})


def _replay_segment(s: _Settings, k0, rows, states_ref, get) -> None:
  """Samples k0 .. k0 + K - 1 from ``rows``, each state written to ``states_ref[j]``."""
  row_step = _masked_row_step(s, differentiable=False)

  def replay(j, rows):
    for r, value in enumerate(rows):
      states_ref[j, r, :] = value
    return row_step(k0 + j, rows, get)

  jax.lax.fori_loop(0, s.checkpoint_every, replay, rows)


def _reverse_segment(s: _Settings, k0, states_ref, carry, get, names):
  """The step's VJP from sample k0 + K - 1 down to k0 at the states of ``states_ref``,
  ``carry`` = (row cotangents, {name: summed cotangent}) in and out."""
  num_rows = fused_step.num_state_rows(s.n, s.dtype)
  K = s.checkpoint_every

  def reverse(i, carry):
    j = K - 1 - i
    ct_rows, ct_values = carry
    rows = tuple(states_ref[j, r, :] for r in range(num_rows))
    d_rows, d_values = _step_vjp(s, k0 + j, rows, ct_rows, get, names)
    return d_rows, {name: ct_values[name] + d_values[name] for name in names}

  return jax.lax.fori_loop(0, K, reverse, carry)


def _write_cotangents(ct_rows, ct_values, names, ct_rows_ref, ct_values_ref) -> None:
  for r, value in enumerate(ct_rows):
    ct_rows_ref[r, :] = value
  for r, name in enumerate(names):
    ct_values_ref[r, :] = ct_values[name]


def _pallas_backward_split(s: _Settings, columns, checkpoints, ct_final, names):
  """``_pallas_backward`` as two kernels per segment (``backward_form="split"``).

  An XLA loop over the segments, last to first, launches a replay kernel (the
  checkpointing forward's code: K samples from the segment's checkpoint into a
  (K, S, B) buffer) and then a reverse kernel (the step's VJP over the buffer),
  so that no kernel holds both; the cotangents pass between launches through
  device memory. Same values as the one-kernel form.
  """
  table, index, batch, padded = _table(columns, s.dtype, s.block)
  num_rows = fused_step.num_state_rows(s.n, s.dtype)
  state_rows = _next_pow2(num_rows)
  value_rows = _next_pow2(max(len(names), 1))
  K = s.checkpoint_every
  checkpoints = _pad(checkpoints, (s.num_segments, state_rows), padded)

  def replay_kernel(table_ref, start_ref, k0_ref, states_ref):
    get = lambda name: table_ref[index[name], :]
    _replay_segment(s, k0_ref[0, :], tuple(start_ref[r, :] for r in range(num_rows)),
                    states_ref, get)

  def reverse_kernel(table_ref, states_ref, k0_ref, ct_rows_in_ref, ct_values_in_ref,
                     ct_rows_ref, ct_values_ref):
    get = lambda name: table_ref[index[name], :]
    carry = (tuple(ct_rows_in_ref[r, :] for r in range(num_rows)),
             {name: ct_values_in_ref[r, :] for r, name in enumerate(names)})
    ct_rows, ct_values = _reverse_segment(s, k0_ref[0, :], states_ref, carry, get, names)
    _write_cotangents(ct_rows, ct_values, names, ct_rows_ref, ct_values_ref)

  def segment(i, carry):
    c = s.num_segments - 1 - i
    k0 = jnp.full((1, padded), c * K, jnp.int32)
    (states,) = _pallas_call(s, replay_kernel, [table, checkpoints[c], k0],
                             [(_next_pow2(K), state_rows, padded)])
    return _pallas_call(s, reverse_kernel, [table, states, k0, *carry],
                        [(state_rows, padded), (value_rows, padded)])

  carry = (_pad(ct_final, (state_rows,), padded), jnp.zeros((value_rows, padded), s.dtype))
  ct_rows, ct_values = jax.lax.fori_loop(0, s.num_segments, segment, carry)
  return (tuple(ct_rows[:num_rows, :batch]),
          {name: ct_values[r, :batch] for r, name in enumerate(names)})


def _pallas_backward_staged(s: _Settings, columns, checkpoints, ct_final, names):
  """``_pallas_backward`` with the step's VJP itself cut up (``backward_form="staged"``).

  Per segment (last to first) a replay kernel runs its K samples from the
  checkpoint, writing each sample's state and its ``_RowParts.record`` (the
  controlled rows, tau_a, the plant step's result and RK4's stage inputs) to
  device memory. Then, per sample from the last to the first, an XLA loop
  launches the VJP of ``finish`` (divergence check, freeze, metrics), then one
  kernel per RK4 stage, 3 to 0 (the VJP of the plant's dynamics at that
  stage's inputs, ``integrators.looped_rk4_adjoint_stage``), then the VJP of
  the controller and the fault; the cotangents pass between launches through
  device memory; each kernel reads sample j's rows of the segment's buffers in
  place (no per-sample copy). No kernel holds more than one part's VJP: 6 T + T / K
  launches. ``backward_form="staged_loop"``: the four stages in one kernel, a
  loop from 3 to 0 (``integrators.looped_rk4_adjoint_stages``) whose body is
  one stage's VJP, so the stage cotangents stay in registers and the
  parameters are read once: 3 T + T / K launches. The stage kernels
  differentiate only the columns the plant's dynamics read (none when only
  gains or the fault are), summing their cotangents apart. Needs RK4 with
  ``stage_form="loop"`` and ``plant_substeps == 1`` (``simulate_fused``
  checks). Same values as the one-kernel form.
  """
  n = s.n
  table, index, batch, padded = _table(columns, s.dtype, s.block)
  num_rows = fused_step.num_state_rows(n, s.dtype)
  num_record = sum(count for _, count in _RECORD) * n
  rows_of = lambda count: _next_pow2(max(count, 1))
  value_rows = rows_of(len(names))
  # The stage kernels differentiate only the columns the plant's dynamics read and sum
  # their cotangents apart (the finish and controller kernels sum the rest).
  dynamics = _row_parts(s, differentiable=True).dynamics
  plant_names = _names_read(dynamics, names, s.dtype)
  plant_rows = rows_of(len(plant_names))
  K = s.checkpoint_every
  checkpoints = _pad(checkpoints, (s.num_segments, rows_of(num_rows)), padded)
  read = lambda ref, count, first=0: tuple(ref[first + r, :] for r in range(count))
  # Sample j's rows of a segment's (K, rows, B) buffer, read in place.
  read_at = lambda ref, j, count, first=0: tuple(ref[j, first + r, :] for r in range(count))
  at = lambda name: _record_offset(n, name)

  def write(ref, values):
    for r, value in enumerate(values):
      ref[r, :] = value

  def add_values(ref, ct_values_in_ref, d_values):
    write(ref, [ct_values_in_ref[r, :] + d_values[name] for r, name in enumerate(names)])

  def replay_kernel(table_ref, start_ref, k0_ref, states_ref, record_ref):
    get = lambda name: table_ref[index[name], :]
    record = _row_parts(s, differentiable=False).record
    k0 = k0_ref[0, :]

    def replay(j, rows):
      recorded, new = record(k0 + j, rows, get)
      for r, value in enumerate(rows):
        states_ref[j, r, :] = value
      for r, value in enumerate(recorded):
        record_ref[j, r, :] = value
      return new

    jax.lax.fori_loop(0, K, replay, read(start_ref, num_rows))

  def finish_vjp_kernel(table_ref, states_ref, record_ref, k0_ref, j_ref, ct_next_ref,
                        ct_values_in_ref, ct_rows_ref, ct_controlled_ref, ct_integrated_ref,
                        ct_values_ref):
    get = lambda name: table_ref[index[name], :]
    finish = _row_parts(s, differentiable=True).finish
    j = j_ref[0]
    k = k0_ref[0, :] + j

    def f(rows, controlled, integrated, values):
      return finish(k, rows, controlled, integrated, _with_values(get, values))

    _, vjp = jax.vjp(f, read_at(states_ref, j, num_rows),
                     read_at(record_ref, j, 3 * n, at("controlled")),
                     read_at(record_ref, j, 2 * n, at("integrated")),
                     {name: get(name) for name in names})
    d_rows, d_controlled, d_integrated, d_values = vjp(read(ct_next_ref, num_rows))
    write(ct_rows_ref, d_rows)
    write(ct_controlled_ref, d_controlled)
    write(ct_integrated_ref, d_integrated)
    add_values(ct_values_ref, ct_values_in_ref, d_values)

  def plant_vjp(table_ref, record_ref, j, ct_integrated_ref):
    """The dynamics' VJP at a stage's inputs, and (ct_q_next, ct_qd_next)."""
    get = lambda name: table_ref[index[name], :]
    tau_a = JointVector(read_at(record_ref, j, n, at("tau_a")))

    def dynamics_vjp(x, v, ct_a):
      def f(values, x, v, tau):
        return dynamics(_with_values(get, values))(x, v, tau)
      _, vjp = jax.vjp(f, {name: get(name) for name in plant_names}, x, v, tau_a)
      return vjp(ct_a)

    cotangent = (JointVector(read(ct_integrated_ref, n)),
                 JointVector(read(ct_integrated_ref, n, n)))
    return dynamics_vjp, cotangent

  def plant_cotangents(refs):
    """The stage kernels' (ct_plant_in, outputs..., ct_plant) refs: no plant sums if
    no differentiated column is the plant's."""
    if plant_names:
      return refs[0], refs[1:-1], refs[-1]
    return None, refs, None

  def read_plant(ref):
    return {name: ref[r, :] for r, name in enumerate(plant_names)} if plant_names else {}

  def write_plant(ref, ct_plant):
    if plant_names:
      write(ref, [ct_plant[name] for name in plant_names])

  def stage_vjp_kernel(table_ref, record_ref, j_ref, stage_ref, ct_integrated_ref,
                       stage_carry_in_ref, *refs):
    ct_plant_in_ref, (stage_carry_ref,), ct_plant_ref = plant_cotangents(refs)
    j, stage = j_ref[0], stage_ref[0]
    dynamics_vjp, cotangent = plant_vjp(table_ref, record_ref, j, ct_integrated_ref)
    vector = lambda first: JointVector(read(stage_carry_in_ref, n, first * n))
    carry = (vector(0), vector(1), vector(2), vector(3), vector(4), read_plant(ct_plant_in_ref))
    stage_input = lambda name: JointVector(read_at(record_ref, j, n, at(name) + stage * n))
    *stage_carry, ct_plant = integrators.looped_rk4_adjoint_stage(
        stage, s.config.dt, dynamics_vjp, stage_input("xs"), stage_input("vs"), cotangent,
        tuple(carry))
    write(stage_carry_ref, sum((tuple(v) for v in stage_carry), ()))
    write_plant(ct_plant_ref, ct_plant)

  def rk4_vjp_kernel(table_ref, record_ref, j_ref, ct_integrated_ref, *refs):
    ct_plant_in_ref, (stage_carry_ref,), ct_plant_ref = plant_cotangents(refs)
    j = j_ref[0]
    dynamics_vjp, cotangent = plant_vjp(table_ref, record_ref, j, ct_integrated_ref)
    stages = lambda name: tuple(JointVector(read_at(record_ref, j, n, at(name) + stage * n))
                                for stage in range(4))
    *stage_carry, ct_plant = integrators.looped_rk4_adjoint_stages(
        s.config.dt, dynamics_vjp, stages("xs"), stages("vs"), cotangent, 0.0 * cotangent[0],
        read_plant(ct_plant_in_ref))
    write(stage_carry_ref, sum((tuple(v) for v in stage_carry), ()))
    write_plant(ct_plant_ref, ct_plant)

  def controller_vjp_kernel(table_ref, states_ref, k0_ref, j_ref, ct_controlled_ref,
                            stage_carry_ref, ct_rows_in_ref, ct_values_in_ref, ct_rows_ref,
                            ct_values_ref):
    get = lambda name: table_ref[index[name], :]
    controller = _row_parts(s, differentiable=True).controller
    j = j_ref[0]
    k = k0_ref[0, :] + j

    def f(rows, values):
      return controller(k, rows, _with_values(get, values))

    _, vjp = jax.vjp(f, read_at(states_ref, j, num_rows), {name: get(name) for name in names})
    cts = (read(ct_controlled_ref, n), read(stage_carry_ref, n, 4 * n),
           read(ct_controlled_ref, n, n), read(ct_controlled_ref, n, 2 * n),
           read(stage_carry_ref, n, 2 * n), read(stage_carry_ref, n, 3 * n))
    d_rows, d_values = vjp(cts)
    write(ct_rows_ref, [a + b for a, b in zip(read(ct_rows_in_ref, num_rows), d_rows)])
    add_values(ct_values_ref, ct_values_in_ref, d_values)

  def rows_block(x):
    return _pad(x, (rows_of(x.shape[0]),), padded)

  def stage_call(kernel, inputs, ct_plant):
    """A stage kernel's (stage_carry, ct_plant), the plant sums passed through it."""
    carry_rows = rows_of(5 * n)  # (ct_a, ct_v, ct_q, ct_qd, ct_tau_a) between stages
    if not plant_names:
      return _pallas_call(s, kernel, inputs, [(carry_rows, padded)])[0], ct_plant
    return tuple(_pallas_call(s, kernel, inputs + [ct_plant],
                              [(carry_rows, padded), (plant_rows, padded)]))

  def sample(states, record, k0, j, carry):
    """Sample j's VJP; the kernels read its rows of the segment's buffers in place."""
    ct_rows, ct_values, ct_plant = carry
    j = _scalar_input(j)
    ct_partial, ct_controlled, ct_integrated, ct_values = _pallas_call(
        s, finish_vjp_kernel, [table, states, record, k0, j, ct_rows, ct_values],
        [(rows_of(num_rows), padded), (rows_of(3 * n), padded), (rows_of(2 * n), padded),
         (value_rows, padded)])

    def stage(r, carry):
      stage_carry, ct_plant = carry
      return stage_call(stage_vjp_kernel, [table, record, j, _scalar_input(3 - r),
                                           ct_integrated, stage_carry], ct_plant)

    if s.backward_form == "staged_loop":
      stage_carry, ct_plant = stage_call(rk4_vjp_kernel, [table, record, j, ct_integrated],
                                         ct_plant)
    else:
      # Before stage 3: ct_q, ct_qd from the plant step, zeros elsewhere.
      zeros = jnp.zeros((n, padded), s.dtype)
      stage_carry = rows_block(jnp.concatenate([zeros, zeros, ct_integrated[:2 * n], zeros]))
      stage_carry, ct_plant = jax.lax.fori_loop(0, 4, stage, (stage_carry, ct_plant))
    ct_rows, ct_values = _pallas_call(
        s, controller_vjp_kernel,
        [table, states, k0, j, ct_controlled, stage_carry, ct_partial, ct_values],
        [(rows_of(num_rows), padded), (value_rows, padded)])
    return ct_rows, ct_values, ct_plant

  def segment(i, carry):
    c = s.num_segments - 1 - i
    k0 = jnp.full((1, padded), c * K, jnp.int32)
    states, record = _pallas_call(
        s, replay_kernel, [table, checkpoints[c], k0],
        [(_next_pow2(K), rows_of(num_rows), padded), (_next_pow2(K), rows_of(num_record),
                                                      padded)])
    return jax.lax.fori_loop(0, K, lambda i, carry: sample(states, record, k0, K - 1 - i,
                                                           carry), carry)

  carry = (_pad(ct_final, (rows_of(num_rows),), padded), jnp.zeros((value_rows, padded), s.dtype),
           jnp.zeros((plant_rows, padded), s.dtype))
  ct_rows, ct_values, ct_plant = jax.lax.fori_loop(0, s.num_segments, segment, carry)
  ct_values = {name: ct_values[r, :batch] for r, name in enumerate(names)}
  for r, name in enumerate(plant_names):
    ct_values[name] = ct_values[name] + ct_plant[r, :batch]
  return tuple(ct_rows[:num_rows, :batch]), ct_values


# --- The custom VJP --------------------------------------------------------------


def _forward(s: _Settings, columns):
  """(num_outputs, B) metric rows of a batch of rollouts."""
  if s.backend == "xla":
    return _xla_forward(s, columns)
  return _pallas_forward(s, columns)


_run = jax.custom_vjp(_forward, nondiff_argnums=(0,))


def _run_fwd(s: _Settings, columns):
  s = s.for_adjoint()
  values = {name: primal.value for name, primal in columns.items()}
  names = tuple(sorted(name for name, primal in columns.items() if primal.perturbed))
  checkpointed = (_xla_forward_checkpointed if s.backend == "xla"
                  else _pallas_forward_checkpointed)
  out, final, checkpoints = checkpointed(s, values)
  # The differentiated columns' names ride in the residual's tree structure.
  return out, (values, final, checkpoints, {name: None for name in names})


def _run_bwd(s: _Settings, residuals, ct_out):
  s = s.for_adjoint()
  values, final, checkpoints, differentiated = residuals
  names = tuple(differentiated)
  zeros = {name: jnp.zeros_like(v) for name, v in values.items()}
  if isinstance(ct_out, jax.custom_derivatives.SymbolicZero) or not names:
    return (zeros,)
  _, output_vjp = jax.vjp(lambda rows: jnp.stack(_output_rows(s, rows)), tuple(final))
  (ct_final,) = output_vjp(ct_out)
  backward = _xla_backward if s.backend == "xla" else _pallas_backward
  ct_rows, ct_values = backward(s, values, checkpoints, jnp.stack(ct_final), names)
  get = values.__getitem__

  def init_rows(chosen):
    return _init_rows(s, _with_values(get, chosen))

  _, init_vjp = jax.vjp(init_rows, {name: values[name] for name in names})
  (ct_init,) = init_vjp(tuple(ct_rows))
  for name in names:
    zeros[name] = ct_values[name] + ct_init[name]
  return (zeros,)


_run.defvjp(_run_fwd, _run_bwd, symbolic_zeros=True)


@functools.partial(jax.jit, static_argnames=("config", "block", "num_warps", "stage_form",
                                             "backend", "checkpoint_every", "structure",
                                             "backward_form", "derivatives",
                                             "adjoint_backend"))
def _fused_batch(plant, model, gains, fault, reference, q0, qd0, config, block, num_warps,
                 stage_form, backend, checkpoint_every=0, structure=None,
                 backward_form="one_kernel", derivatives="reverse", adjoint_backend=""):
  n = model.num_joints
  dtype = np.dtype(model.mass.dtype)
  columns = jax.vmap(functools.partial(fused_step.columns, structure=structure))(
      plant, model, gains, fault, reference, q0, qd0)
  columns = {name: jnp.asarray(value, dtype) for name, value in columns.items()}
  settings = _Settings(config, n, dtype, block, num_warps, stage_form, backend,
                       checkpoint_every or default_checkpoint_every(config),
                       structure or fused_step.arm_type(model), fused_step.gain_fields(gains),
                       backward_form, adjoint_backend)
  if derivatives == "forward":  # JAX's forward mode runs in the adjoint's code form
    return _unpack_metrics(_forward(settings.for_adjoint(), columns), n, dtype)
  return _unpack_metrics(_run(settings, columns), n, dtype)


def _unpack_metrics(out, n: int, dtype) -> metrics_lib.Metrics:
  fields, r = {}, 0
  for name, joint_field in fused_step.metric_fields(n, dtype):
    fields[name] = out[r:r + n].T if joint_field else out[r]
    r += n if joint_field else 1
  fields["diverged"] = fields["diverged"] > 0.5
  for name in metrics_lib.WORLD_METRICS:  # the ideal loop: never saturated
    fields[name] = jnp.zeros_like(fields["iae"])
  return metrics_lib.Metrics(**fields)


# --- Batch buckets ----------------------------------------------------------------

# Past this many rollouts a bucket grows by multiples of it (see ``bucket_size``).
DEFAULT_BATCH_BUCKET = {"triton": 16384, "interpret": 16384, "xla": 1024}


def bucket_size(batch: int, bucket: int, minimum: int = 1) -> int:
  """The batch a call with ``batch`` rollouts runs at: the next power of two
  (at least ``minimum``), or past ``bucket`` the next multiple of ``bucket``.

  The jitted engine compiles once per input shape, so a caller whose B varies
  from call to call pays a compile per B (minutes for the GPU kernel).
  Padding B up to a bucket caps that at one compile per bucket: at most
  log2(bucket) + 1 buckets up to ``bucket``, each at most twice its smallest
  B, then one per ``bucket`` rows, which waste fewer than ``bucket``
  rollouts. On a GPU the kernel's time is nearly flat until the GPU is full,
  so the GPU default bucket is 16 384 and ``minimum`` the block (a smaller batch is
  padded to one block anyway); on a CPU time grows with B, so that default
  is 1 024. ``bucket=0``: ``batch``, no padding.
  """
  if not bucket or not batch:
    return batch
  return max(min(_next_pow2(batch), -(-batch // bucket) * bucket), minimum)


@functools.partial(jax.jit, static_argnums=1)
def _pad_batch(tree, size: int):
  """Every leaf's leading axis B extended to ``size`` with copies of its last row
  (finite, as real rows are). The copies carry no cotangent: a gradient comes
  from the B real rows alone, whether a leaf was batched or broadcast."""

  def pad(x):
    tail = jnp.repeat(x[-1:], size - x.shape[0], axis=0)
    return jnp.concatenate([x, jax.lax.stop_gradient(tail)])

  return jax.tree.map(pad, tree)


@functools.partial(jax.jit, static_argnums=1)
def _take_batch(tree, batch: int):
  return jax.tree.map(lambda x: x[:batch], tree)


def simulate_fused(plant: Robot, model: Robot, gains: controllers.Gains,
                   fault: faults_lib.Fault, reference: Sinusoid,
                   config: RolloutConfig = RolloutConfig(record_every=0), q0=None, qd0=None,
                   block: int = 32, num_warps: int = 1,
                   stage_form: str = "loop",
                   backend: Optional[str] = None, validate: bool = True,
                   checkpoint_every: int = 0,
                   batch_bucket: Optional[int] = None,
                   backward_form: Optional[str] = None,
                   derivatives: str = "reverse") -> RolloutResult:
  """Batched rollouts (metrics only) as one GPU kernel; same results as ``simulate``.

  Differentiable: ``jax.grad`` of any function of the metrics runs the
  discrete adjoint of the module docstring (on the same backend).

  Args:
    plant, model, gains, fault, reference: as for ``simulate``, every leaf with a
      leading batch axis B (the same B for all); ``reference`` a ``Sinusoid``.
      The robots are ``Robot``s or ``SerialChain``s (a mixed pair runs as two
      chains).
    config: static options; needs ``plant="jax"`` and ``record_every=0``.
    q0, qd0: (B, n) initial states; zero by default.
    block: rollouts per GPU program (a power of two; ``"triton"`` and
      ``"interpret"`` only).
    num_warps: warps per program (``"triton"``).
    stage_form: the RK4 stages as a loop inside the kernel (``"loop"``: the
      dynamics compiled once) or written out (``"unrolled"``: four copies,
      no loop overhead, a far longer GPU compile).
    backend: ``"triton"``: one GPU thread per rollout (a Pallas kernel);
      ``"xla"``: the same straight-line step as ordinary XLA operations on
      (B,) arrays, one per per-joint scalar (fast on CPU); ``"interpret"``:
      the Pallas kernel in Pallas' interpreter (slow; checks the kernel's
      plumbing without a GPU); ``"auto"``: ``resolve_backends`` (on a GPU the
      Triton forward where it compiles, the adjoint and forward mode as XLA
      vector code; off a GPU ``"xla"``). None: ``config.fused_backend``.
    validate: check the inputs as ``simulate`` does (phi in [0, 1], positive
      alpha and a, finite parameters, shapes); False for traced inputs that
      were checked upstream (``asmc_jax.sweep.run``).
    checkpoint_every: K, the samples between the adjoint's checkpoints
      (reverse mode only); 0: ``config.checkpoint_every``, or ceil(sqrt(T))
      if that is 0.
    batch_bucket: run the batch padded to ``bucket_size(B, batch_bucket)``
      rollouts (copies of the last, which change neither the results nor the
      gradients of the B real ones), so calls whose B varies compile once per
      bucket; None: ``DEFAULT_BATCH_BUCKET[backend]``; 0: at B, a compile per
      B (for a caller whose own jit fixes B, where padding only adds work).
    backward_form: the GPU adjoint as one kernel (``"one_kernel"``), per
      segment a replay kernel and a reverse kernel (``"split"``: two smaller
      kernels for Triton to compile, 2 T / K launches), or a replay kernel per
      segment and per sample the VJPs of the step's parts (``"staged"``: 6 T + T / K
      launches, the smallest kernels; RK4 only), or the same with the four RK4
      stages' VJPs as a loop in one kernel (``"staged_loop"``: 3 T + T / K
      launches); same values. ``"auto"``:
      ``resolve_backward_form`` (``"staged_loop"`` where it applies, the
      fastest Triton adjoint measured). Pallas backends only (``"xla"``
      ignores it). None: ``config.backward_form``.
    derivatives: ``"reverse"``: the discrete adjoint (``grad``, ``vjp``);
      ``"forward"``: no adjoint, so that ``jax.jvp`` and ``jax.jacfwd`` work
      (JAX's forward mode of the same step, in the same kernel form: a
      tangent per direction, no checkpoints). Reverse mode of the
      ``"forward"`` form is JAX's own: it stores every sample (``"xla"``)
      or is refused (Pallas).

  Returns:
    ``RolloutResult`` with batched ``metrics`` and ``series=None``.
  """
  table.check("fused", plant=config.plant, record_every=config.record_every,
              reference=reference)
  if block < 1 or block & (block - 1):
    raise ValueError(f"block={block} must be a power of two")
  if backend is None:
    backend = config.fused_backend
  if backend not in FUSED_BACKENDS:
    raise ValueError(f"backend={backend!r} must be one of {list(FUSED_BACKENDS)}")
  if stage_form not in STAGE_FORMS:
    raise ValueError(f"stage_form={stage_form!r} must be one of {sorted(STAGE_FORMS)}")
  validation.check_int("checkpoint_every", checkpoint_every, minimum=0)
  backward_form = config.backward_form if backward_form is None else backward_form
  if backward_form not in BACKWARD_FORMS:
    raise ValueError(f"backward_form={backward_form!r} must be one of {list(BACKWARD_FORMS)}")
  if derivatives not in DERIVATIVES:
    raise ValueError(f"derivatives={derivatives!r} must be one of {list(DERIVATIVES)}")
  if validate:  # the types first: what follows reads their fields
    validation.check_robot("plant", plant)
    validation.check_robot("model", model)
    validation.check_gains(gains, model.num_joints)
  batch = gains.alpha.shape[0]
  if type(plant) is not type(model):  # one prepared form for the kernel's columns
    plant, model = dh.as_chain(plant), dh.as_chain(model)
  backend, adjoint_backend = resolve_backends(backend, model)
  backward_form = resolve_backward_form(backward_form, config, stage_form)
  if (backward_form in STAGED_FORMS and adjoint_backend != "xla"
      and not _staged_applies(config, stage_form)):
    raise ValueError(
        f"backward_form={backward_form!r} needs integrator='rk4', stage_form='loop' and "
        f"plant_substeps=1; got integrator={config.integrator!r}, "
        f"stage_form={stage_form!r}, plant_substeps={config.plant_substeps}")
  if batch_bucket is None:
    batch_bucket = DEFAULT_BATCH_BUCKET[backend]
  validation.check_int("batch_bucket", batch_bucket, minimum=0)
  n = model.num_joints
  dtype = model.mass.dtype
  q0 = jnp.zeros((batch, n), dtype) if q0 is None else q0
  qd0 = jnp.zeros((batch, n), dtype) if qd0 is None else qd0
  validation.check_float32_steps(config.num_steps, dtype,
                                 f"horizon={config.horizon} with dt={config.dt}")
  if validate:
    validation.check_rollout_inputs(plant, model, gains, fault, q0, qd0, reference)
    inputs = dict(plant=plant, model=model, gains=gains, fault=fault, reference=reference,
                  q0=q0, qd0=qd0)
    unbatched = sorted({name for name, tree in inputs.items() for leaf in jax.tree.leaves(tree)
                        if np.ndim(leaf) == 0 or np.shape(leaf)[0] != batch})
    if unbatched:
      raise ValueError(f"simulate_fused needs every input batched along a leading axis of "
                       f"B={batch} (that of gains.alpha); {', '.join(unbatched)} are not")
  structure = (fused_step.chain_structure(plant, model)
               if isinstance(model, chain_lib.SerialChain) else None)
  inputs = (plant, model, gains, fault, reference, q0, qd0)
  size = bucket_size(batch, batch_bucket, 1 if backend == "xla" else block)
  if size > batch:
    inputs = _pad_batch(inputs, size)
  metrics = _fused_batch(*inputs, config=config, block=block, num_warps=num_warps,
                         stage_form=stage_form, backend=backend,
                         checkpoint_every=checkpoint_every, structure=structure,
                         backward_form=backward_form, derivatives=derivatives,
                         adjoint_backend=adjoint_backend)
  if size > batch:
    metrics = _take_batch(metrics, batch)
  return RolloutResult(metrics=metrics, series=None)

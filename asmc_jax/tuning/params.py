"""The tuned parameters and the optimiser step.

The gains are optimised as unconstrained parameters theta, gain = exp(theta)
or softplus(theta), per joint or shared by all joints; ``make_step`` is the
jitted update: the chain rule through that map, clipping, Adam (or AdamW,
SGD) and the finite guard.
"""

from typing import Callable

import jax
import jax.numpy as jnp
import optax

from asmc_jax.control import controllers
from asmc_jax.tuning.spec import OptimizerSpec, ParamSpec, check_positive_start

Params = dict  # field name -> (n,) or (1,) unconstrained array


def _forward(transform: str, theta):
  return jnp.exp(theta) if transform == "log" else jax.nn.softplus(theta)


def _inverse(transform: str, gain):
  return jnp.log(gain) if transform == "log" else gain + jnp.log(-jnp.expm1(-gain))


def init_params(gains: controllers.Gains, spec: ParamSpec) -> Params:
  """Unconstrained parameters reproducing ``gains`` (shared fields: their mean).

  Raises:
    ValueError: a tuned gain is not > 0 (log / softplus need a positive start).
  """
  check_positive_start(gains, spec)
  params = {}
  for name in spec.tune:
    value = jnp.asarray(getattr(gains, name))
    if name in spec.shared:
      value = jnp.mean(value, keepdims=True)
    params[name] = _inverse(spec.transform, value)
  return params


def gains_from_params(params: Params, base: controllers.Gains,
                      spec: ParamSpec) -> controllers.Gains:
  """``base`` with the tuned fields replaced by transform(theta), broadcast to (n,)."""
  n = base.alpha.shape[-1]
  updates = {name: jnp.broadcast_to(_forward(spec.transform, theta), (n,))
             for name, theta in params.items()}
  return base._replace(**updates)


def global_norm(tree) -> jax.Array:
  """The global 2-norm of ``tree``; where the plain sum of squares overflows (a
  gradient of 1e20 in float32, near the sampled-loop limit), the same norm
  computed on the tree scaled by its largest |entry|."""
  plain = optax.tree_utils.tree_norm(tree)
  leaves = jax.tree.leaves(tree)
  largest = jnp.max(jnp.stack([jnp.max(jnp.abs(x)) for x in leaves]))
  safe = jnp.where(largest > 0, largest, 1.0)
  scaled = safe * optax.tree_utils.tree_norm(jax.tree.map(lambda x: x / safe, tree))
  return jnp.where(jnp.isfinite(plain), plain, scaled)


def clip_by_global_norm(max_norm: float) -> optax.GradientTransformation:
  """``optax.clip_by_global_norm`` with ``global_norm``: a finite gradient whose
  squared norm overflows is clipped to ``max_norm``, not scaled to zero."""

  def update(updates, state, params=None):
    del params
    norm = global_norm(updates)
    clip = lambda g: jnp.where(norm < max_norm, g, (g / norm.astype(g.dtype)) * max_norm)
    return jax.tree.map(clip, updates), state

  return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def make_optimizer(spec: OptimizerSpec) -> optax.GradientTransformation:
  """Global-norm clipping (``clip_by_global_norm``) followed by Adam / AdamW / SGD."""
  inner = {"adam": optax.adam, "adamw": optax.adamw, "sgd": optax.sgd}[spec.name]
  return optax.chain(clip_by_global_norm(spec.clip_norm), inner(spec.learning_rate))


def _all_finite(tree) -> jax.Array:
  leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
  return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def guarded_update(optimizer: optax.GradientTransformation, params: Params, opt_state,
                   loss: jax.Array, grads: Params):
  """One optimiser update, kept only if the loss, gradients and result are finite.

  A rejected step returns ``params`` and ``opt_state`` unchanged (the whole
  state is selected with ``jnp.where``), so a NaN never reaches Adam's moments.

  Returns:
    (params, opt_state, accepted (), grad_norm ()).
  """
  updates, new_state = optimizer.update(grads, opt_state, params)
  new_params = optax.apply_updates(params, updates)
  ok = jnp.isfinite(loss) & _all_finite(grads) & _all_finite(new_params)
  keep = lambda new, old: jnp.where(ok, new, old)
  return (jax.tree.map(keep, new_params, params), jax.tree.map(keep, new_state, opt_state),
          ok, global_norm(grads))


def make_step(optimizer: optax.GradientTransformation, base: controllers.Gains,
              spec: ParamSpec) -> Callable:
  """The jitted update ``(params, opt_state, loss, gains_grad) -> (params, opt_state, ok, |g|)``.

  ``gains_grad`` is d loss / d gains from ``loss_and_grad``; the chain rule
  through ``gains_from_params`` happens here.
  """
  @jax.jit
  def step(params, opt_state, loss, gains_grad):
    _, pullback = jax.vjp(lambda p: gains_from_params(p, base, spec), params)
    grads, = pullback(gains_grad)
    return guarded_update(optimizer, params, opt_state, loss, grads)
  return step

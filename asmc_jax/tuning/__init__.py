"""Gain tuning by gradient descent through the batched rollout (optax).

The tuner minimises a risk measure of per-rollout costs over a batch of
scenarios (a PDT fault, eq. (2), and a perturbed plant each):

  cost_b = w_ise I_b / I_0 + w_max S_b / S_0 + w_effort E_b / E_0
           + w_chatter V_b / V_0 + stability penalty_b + divergence penalty_b
  loss   = mean_b cost_b   or   CVaR_beta = mean of the worst ceil(beta B) costs

with the tracking terms I = sum_j int e_j^2 dt (whole horizon) and S = the
mean over joints of a smooth max |e_j| for t >= transient
(``metrics.soft_max_error``), the effort E = sum_j int tau_j^2 dt and the
chattering V = sum_j sum_k |tau_j[k] - tau_j[k-1]| (total variation of tau_c).
I_0, S_0, E_0, V_0 are the batch means for the initial gains, so the weights
are relative and the initial mean cost is the sum of the weights.

Tunable gains (``Gains`` fields alpha, boundary a, delta, psi0: k of
eq. (25) for SMC, psi_hat(0) of eq. (8) for ASMC, and for ASMC the bound
psi_max of the projected adaptive law) are optimised as
unconstrained parameters theta with gain = exp(theta) or softplus(theta), per
joint or one value shared by all joints.

Discrete-time limit: the controller is sampled every dt with the torque held,
so inside the boundary layer s[k+1] ~ (1 - dt psi / a) s[k]: the sampled loop
is unstable once psi / a dt > 2, long before the continuous one. A tuner that
pushed psi / a up would "win" on integration artefacts. The stability penalty

  w_stab sum_j relu(r_j - margin)^2 / margin^2,   r_j = dt max(psi_hat_j(T) / a_j, alpha_j)

(psi_hat is non-decreasing, with or without the bound, so its final value is
its maximum; a joint with a finite bound psi_max has r_j = dt max(psi_max_j / a_j,
alpha_j), the value psi_hat reaches on some plant, at some time: ``bounded_ratio``)
keeps the gains below ``margin`` (0.5 by default), ``half_dt_check`` re-evaluates tuned gains
with dt halved, and ``discrete_time_report`` flags gains past the margin.
Near the limit the derivative through the rollout itself explodes, so the
gradient is assembled per rollout: one with r above ``trust_ratio`` (1 by
default), with a non-finite gradient, or (``outlier_factor``) with a gradient
far above the batch's median contributes only its penalty's derivative at a
fixed trajectory (``_batch_loss_and_grad``).

Everything heavy is one of three jitted functions of the gains,
``loss_and_grad``, ``evaluate`` and (CMA-ES) ``population_loss``; each runs
the one ``rollout`` under ``vmap`` or the fused engine. The optimiser step
(chain rule through the reparameterisation, clipping, Adam, the finite guard)
is a fourth, small jitted function.

Objectives a researcher states directly are terms and options of the same
loss: the true max |e| (``max_error_weight``; with ``risk = "quantile"`` a
quantile of it), a smooth share of scenarios outside a tracking band
(``band_weight``), and budgets on the batch means of chattering and effort
(a penalty or an augmented Lagrangian). ``optimizer.name = "cmaes"`` runs the
gradient-free baseline, CMA-ES, on that same loss.

Modules, each knowing only those above it: ``spec`` (the problem and its
TOML reader), ``scenarios``, ``loss``, ``params`` (reparameterisation and
optimiser step), ``loop`` (``tune``, gradient steps), ``cma_es`` (the
gradient-free search), ``report`` (checks of tuned gains and the record of a
run).
"""

from asmc_jax.tuning.spec import (BUDGETED, CONSTRAINTS, CONTROLLERS, ENGINES,
                                  MAX_SCENARIOS, OPTIMIZERS, PAPER_PLANT_SCALE,
                                  PHI_DISTRIBUTIONS, RISKS, TRANSFORMS, TUNABLE, WEIGHTS,
                                  LossSpec, OptimizerSpec, ParamSpec, ScenarioSpec, TuneSpec,
                                  check_memory, check_spec, estimate_memory, load_spec,
                                  paper_gains, resolve_engine, spec_from_dict, spec_to_dict)
from asmc_jax.tuning.scenarios import Scenarios, paper_scenarios, sample_scenarios
from asmc_jax.tuning.loss import (LossAux, RolloutCost, Terms, batch_loss, bounded_ratio,
                                  budget_violation, constraint_term, cost_terms, evaluate, in_band_indicator,
                                  loss_and_grad, metrics_cost, normalizers_for,
                                  population_loss, risk_measure, rollout_cost,
                                  stability_penalty, stability_ratio, updated_multipliers)
from asmc_jax.tuning.loss import _batch_loss_and_grad, _direct_stability_ratio
from asmc_jax.tuning.params import (Params, gains_from_params, guarded_update, init_params,
                                    make_optimizer, make_step)
from asmc_jax.tuning.run import (Run, Setup, StepRecord, TuneResult, device_shardings,
                                 prepare_run, setup)
from asmc_jax.tuning.loop import tune
from asmc_jax.tuning.report import (Comparison, candidate_gains, compare,
                                    discrete_time_report, evaluate_paper_cases,
                                    half_dt_check, half_dt_config, run_metadata, run_report,
                                    step_log_line, summarize, tuned_gains_warnings)

__all__ = (
    "BUDGETED",
    "CONSTRAINTS",
    "CONTROLLERS",
    "ENGINES",
    "MAX_SCENARIOS",
    "OPTIMIZERS",
    "PAPER_PLANT_SCALE",
    "PHI_DISTRIBUTIONS",
    "RISKS",
    "TRANSFORMS",
    "TUNABLE",
    "WEIGHTS",
    "Comparison",
    "LossAux",
    "LossSpec",
    "OptimizerSpec",
    "ParamSpec",
    "Params",
    "RolloutCost",
    "Run",
    "ScenarioSpec",
    "Scenarios",
    "Setup",
    "StepRecord",
    "Terms",
    "TuneResult",
    "TuneSpec",
    "batch_loss",
    "bounded_ratio",
    "budget_violation",
    "candidate_gains",
    "check_memory",
    "check_spec",
    "compare",
    "constraint_term",
    "cost_terms",
    "device_shardings",
    "discrete_time_report",
    "estimate_memory",
    "evaluate",
    "evaluate_paper_cases",
    "gains_from_params",
    "guarded_update",
    "half_dt_check",
    "half_dt_config",
    "in_band_indicator",
    "init_params",
    "load_spec",
    "loss_and_grad",
    "make_optimizer",
    "make_step",
    "metrics_cost",
    "normalizers_for",
    "paper_gains",
    "paper_scenarios",
    "population_loss",
    "prepare_run",
    "resolve_engine",
    "risk_measure",
    "rollout_cost",
    "run_metadata",
    "run_report",
    "sample_scenarios",
    "setup",
    "spec_from_dict",
    "spec_to_dict",
    "stability_penalty",
    "stability_ratio",
    "step_log_line",
    "summarize",
    "tune",
    "tuned_gains_warnings",
    "updated_multipliers",
)

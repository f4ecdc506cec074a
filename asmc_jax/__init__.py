"""asmc-jax: a differentiable, batched simulator of sliding mode control of serial robots under actuator faults."""

from asmc_jax.controllers import ControllerState
from asmc_jax.controllers import ControlOutput
from asmc_jax.controllers import Gains
from asmc_jax.controllers import asmc_gains
from asmc_jax.controllers import smc_gains
from asmc_jax.dynamics import bias_forces
from asmc_jax.dynamics import coriolis_matrix
from asmc_jax.dynamics import forward_dynamics
from asmc_jax.dynamics import gravity_vector
from asmc_jax.dynamics import inverse_dynamics
from asmc_jax.dynamics import kinetic_energy
from asmc_jax.dynamics import link_frames
from asmc_jax.dynamics import mass_matrix
from asmc_jax.dynamics import potential_energy
from asmc_jax.dynamics import tool_position
from asmc_jax.faults import Fault
from asmc_jax.faults import PAPER_CASES
from asmc_jax.faults import healthy
from asmc_jax.faults import pdt
from asmc_jax.gains_io import load_gains
from asmc_jax.gains_io import save_gains
from asmc_jax.metrics import Metrics
from asmc_jax.metrics import masked_mean
from asmc_jax.mjcf import save_mjcf
from asmc_jax.mjcf import to_mjcf
from asmc_jax.robot import Robot
from asmc_jax.robot import irb120
from asmc_jax.robot import random_parameter_error
from asmc_jax.robot import random_parameter_errors
from asmc_jax.robot import scale_parameters
from asmc_jax.rollout import RolloutConfig
from asmc_jax.rollout import RolloutResult
from asmc_jax.rollout import Series
from asmc_jax.rollout import rollout
from asmc_jax.rollout import simulate
from asmc_jax.sweep import SweepSpec
from asmc_jax.sweep import load_results
from asmc_jax.sweep import load_spec as load_sweep_spec
from asmc_jax.sweep import run_sweep
from asmc_jax.sweep import summarize as summarize_sweep
from asmc_jax.trajectory import Sinusoid
from asmc_jax.trajectory import paper_reference

__version__ = "0.1.0"

__all__ = (
    "ControlOutput",
    "ControllerState",
    "Fault",
    "Gains",
    "Metrics",
    "PAPER_CASES",
    "Robot",
    "RolloutConfig",
    "RolloutResult",
    "Series",
    "Sinusoid",
    "SweepSpec",
    "asmc_gains",
    "bias_forces",
    "coriolis_matrix",
    "forward_dynamics",
    "gravity_vector",
    "healthy",
    "inverse_dynamics",
    "irb120",
    "kinetic_energy",
    "link_frames",
    "load_gains",
    "load_results",
    "load_sweep_spec",
    "masked_mean",
    "mass_matrix",
    "paper_reference",
    "pdt",
    "potential_energy",
    "random_parameter_error",
    "random_parameter_errors",
    "rollout",
    "run_sweep",
    "save_mjcf",
    "save_gains",
    "scale_parameters",
    "simulate",
    "smc_gains",
    "summarize_sweep",
    "to_mjcf",
    "tool_position",
)

"""asmc-jax: a differentiable, batched simulator of sliding mode control of serial robots under actuator faults."""

# The public names, imported on first use (PEP 562): ``import asmc_jax`` and
# ``asmc --help`` stay fast because JAX loads only when a name that needs it is
# used. Each entry is the module a name comes from, ``module:attribute`` where
# it is renamed. Add a public name here and to ``__all__``.
import importlib

_EXPORTS = {
    "configure": "asmc_jax.runtime",
    "Configuration": "asmc_jax.runtime",
    "ControllerState": "asmc_jax.control.controllers",
    "ControlOutput": "asmc_jax.control.controllers",
    "Gains": "asmc_jax.control.controllers",
    "asmc_gains": "asmc_jax.control.controllers",
    "smc_gains": "asmc_jax.control.controllers",
    "SerialChain": "asmc_jax.model.chain",
    "from_dh": "asmc_jax.dynamics.dh",
    "bias_forces": "asmc_jax.dynamics",
    "coriolis_matrix": "asmc_jax.dynamics",
    "forward_dynamics": "asmc_jax.dynamics",
    "gravity_vector": "asmc_jax.dynamics",
    "inverse_dynamics": "asmc_jax.dynamics",
    "kinetic_energy": "asmc_jax.dynamics",
    "link_frames": "asmc_jax.dynamics",
    "mass_matrix": "asmc_jax.dynamics",
    "potential_energy": "asmc_jax.dynamics",
    "tool_position": "asmc_jax.dynamics",
    "Fault": "asmc_jax.model.faults",
    "PAPER_CASES": "asmc_jax.model.faults",
    "healthy": "asmc_jax.model.faults",
    "pdt": "asmc_jax.model.faults",
    "LoadedRobot": "asmc_jax.io.loaders",
    "from_mjcf": "asmc_jax.io.loaders",
    "from_urdf": "asmc_jax.io.loaders",
    "load_robot": "asmc_jax.io.loaders",
    "load_gains": "asmc_jax.io.gains",
    "save_gains": "asmc_jax.io.gains",
    "Metrics": "asmc_jax.control.metrics",
    "masked_mean": "asmc_jax.control.metrics",
    "save_mjcf": "asmc_jax.io.mjcf",
    "to_mjcf": "asmc_jax.io.mjcf",
    "Robot": "asmc_jax.model.robot",
    "irb120": "asmc_jax.model.robot",
    "random_parameter_error": "asmc_jax.model.parameters",
    "random_parameter_errors": "asmc_jax.model.parameters",
    "scale_parameters": "asmc_jax.model.parameters",
    "RolloutConfig": "asmc_jax.engines.config",
    "RolloutResult": "asmc_jax.engines.config",
    "Series": "asmc_jax.engines.config",
    "rollout": "asmc_jax.engines.xla",
    "simulate": "asmc_jax.engines.simulate",
    "SweepSpec": "asmc_jax.sweep.spec",
    "load_results": "asmc_jax.sweep.store",
    "load_sweep_spec": "asmc_jax.sweep.api:load_spec",
    "run_sweep": "asmc_jax.sweep.api",
    "summarize_sweep": "asmc_jax.sweep.summary:summarize",
    "TuneSpec": "asmc_jax.tuning.spec",
    "TuneResult": "asmc_jax.tuning.run",
    "load_tune_spec": "asmc_jax.tuning.spec:load_spec",
    "tune": "asmc_jax.tuning.loop",
    "Sinusoid": "asmc_jax.model.trajectory",
    "paper_reference": "asmc_jax.model.trajectory",
    "range_reference": "asmc_jax.model.trajectory",
}

__version__ = "0.1.0"

__all__ = (
    "Configuration",
    "ControlOutput",
    "ControllerState",
    "Fault",
    "Gains",
    "Metrics",
    "PAPER_CASES",
    "LoadedRobot",
    "Robot",
    "SerialChain",
    "RolloutConfig",
    "RolloutResult",
    "Series",
    "Sinusoid",
    "SweepSpec",
    "TuneResult",
    "TuneSpec",
    "asmc_gains",
    "bias_forces",
    "configure",
    "coriolis_matrix",
    "forward_dynamics",
    "from_dh",
    "from_mjcf",
    "from_urdf",
    "gravity_vector",
    "healthy",
    "inverse_dynamics",
    "irb120",
    "kinetic_energy",
    "link_frames",
    "load_gains",
    "load_results",
    "load_robot",
    "load_sweep_spec",
    "load_tune_spec",
    "masked_mean",
    "mass_matrix",
    "paper_reference",
    "pdt",
    "potential_energy",
    "random_parameter_error",
    "random_parameter_errors",
    "range_reference",
    "rollout",
    "run_sweep",
    "save_gains",
    "save_mjcf",
    "scale_parameters",
    "simulate",
    "smc_gains",
    "summarize_sweep",
    "to_mjcf",
    "tool_position",
    "tune",
)


def __getattr__(name: str):
  if name not in _EXPORTS:
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
  module, _, attribute = _EXPORTS[name].partition(":")
  value = getattr(importlib.import_module(module), attribute or name)
  globals()[name] = value
  return value


def __dir__():
  return sorted(set(globals()) | set(_EXPORTS))

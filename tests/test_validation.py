"""Bad input raises ValueError at the API boundary, naming the bad value.

``simulate`` checks its arguments before anything is traced, so none of these
compiles a rollout; ``RolloutConfig`` checks its static options on creation.
"""

import jax.numpy as jnp
import pytest

import asmc_jax as aj

NAN = float("nan")


def _good():
  robot = aj.irb120()
  return dict(plant=aj.scale_parameters(robot, 1.1), model=robot,
              gains=aj.asmc_gains(), fault=aj.pdt(aj.PAPER_CASES["case1"]),
              reference=aj.paper_reference())


def _set(values, index, value):
  return jnp.asarray(values).at[index].set(value)


def _bad_phi(value):
  return lambda a: a.update(fault=a["fault"]._replace(phi=_set(a["fault"].phi, 2, value)))


def _bad_gain(field, value, index=0):
  def edit(a):
    gains = a["gains"]
    a.update(gains=gains._replace(**{field: _set(getattr(gains, field), index, value)}))
  return edit


def _bad_robot(which, field, value, index):
  def edit(a):
    robot = a[which]
    a.update({which: robot._replace(**{field: _set(getattr(robot, field), index, value)})})
  return edit


def _replace(which, **fields):
  return lambda a: a.update({which: a[which]._replace(**fields)})


def _batched_alpha(a):
  alpha = jnp.broadcast_to(a["gains"].alpha, (2, 6)).at[1, 3].set(0.0)
  a.update(gains=a["gains"]._replace(alpha=alpha))


SIMULATE_CASES = {
    "phi_above_one": (_bad_phi(1.2), ("fault.phi", "1.2", "[0.0, 1.0]")),
    "phi_negative": (_bad_phi(-0.1), ("fault.phi", "-0.1")),
    "phi_nan": (_bad_phi(NAN), ("fault.phi", "nan")),
    "phi_length_5": (_replace("fault", phi=jnp.full(5, 0.9)),
                     ("fault.phi", "(5,)", "6")),
    "onset_nan": (_replace("fault", onset=jnp.asarray(NAN)), ("fault.onset", "nan")),
    "gains_length_7": (_replace("gains", alpha=jnp.full(7, 15.0)),
                       ("gains.alpha", "(7,)", "6")),
    "alpha_zero": (_bad_gain("alpha", 0.0), ("gains.alpha", "0.0", "> 0")),
    "alpha_negative": (_bad_gain("alpha", -15.0), ("gains.alpha", "-15.0")),
    "alpha_batched_zero": (_batched_alpha, ("gains.alpha[1, 3]", "0.0")),
    "boundary_zero": (_bad_gain("boundary", 0.0, 4), ("gains.boundary[4]", "0.0")),
    "boundary_negative": (_bad_gain("boundary", -0.2), ("gains.boundary", "-0.2")),
    "delta_negative": (_bad_gain("delta", -300.0), ("gains.delta", "-300.0", ">= 0")),
    "psi0_negative": (_bad_gain("psi0", -1.0), ("gains.psi0", "-1.0")),
    "gain_nan": (_bad_gain("delta", NAN, 1), ("gains.delta[1]", "nan")),
    "plant_mass_nan": (_bad_robot("plant", "mass", NAN, 2), ("plant.mass[2]", "nan")),
    "model_inertia_inf": (_bad_robot("model", "inertia", jnp.inf, (1, 0, 0)),
                          ("model.inertia[1, 0, 0]", "inf")),
    "plant_com_nan": (_bad_robot("plant", "com", NAN, (3, 1)), ("plant.com[3, 1]", "nan")),
    "plant_dh_nan": (_bad_robot("plant", "dh_a", NAN, 1), ("plant.dh_a[1]", "nan")),
    "model_gravity_nan": (_replace("model", gravity=jnp.asarray(NAN)),
                          ("model.gravity", "nan")),
    "plant_mass_negative": (_bad_robot("plant", "mass", -1.0, 0), ("plant.mass[0]", "-1.0")),
    "model_com_shape": (_replace("model", com=jnp.zeros((6, 2))), ("model.com", "(6, 2)")),
    "q0_shape": (lambda a: a.update(q0=jnp.zeros(5)), ("q0", "(5,)")),
    "qd0_nan": (lambda a: a.update(qd0=jnp.full(6, NAN)), ("qd0", "nan")),
    "batch_sizes_disagree": (
        lambda a: a.update(fault=aj.pdt(jnp.full((3, 6), 0.9)),
                           gains=a["gains"]._replace(alpha=jnp.full((2, 6), 15.0))),
        ("batch sizes", "[2, 3]")),
    "two_batch_axes": (_replace("fault", phi=jnp.full((2, 3, 6), 0.9)),
                       ("fault", "(2, 3, 6)", "batch axes")),
}


@pytest.mark.parametrize("name", sorted(SIMULATE_CASES))
def test_simulate_rejects_bad_input(name):
  edit, fragments = SIMULATE_CASES[name]
  args = _good()
  edit(args)
  config = aj.RolloutConfig(horizon=0.01, transient=0.0, record_every=0)
  with pytest.raises(ValueError) as info:
    aj.simulate(args.pop("plant"), args.pop("model"), args.pop("gains"),
                args.pop("fault"), args.pop("reference"), config, **args)
  for fragment in fragments:
    assert fragment in str(info.value), (fragment, str(info.value))


CONFIG_CASES = {
    "dt_zero": (dict(dt=0.0), ("dt=0.0", "> 0")),
    "dt_negative": (dict(dt=-1e-3), ("dt=-0.001",)),
    "dt_nan": (dict(dt=NAN), ("dt=nan",)),
    "dt_above_horizon": (dict(dt=0.5, horizon=0.1), ("dt=0.5", "horizon=0.1")),
    "horizon_zero": (dict(horizon=0.0), ("horizon=0.0",)),
    "horizon_negative": (dict(horizon=-4.0), ("horizon=-4.0",)),
    "horizon_inf": (dict(horizon=float("inf")), ("horizon=inf",)),
    "integrator": (dict(integrator="euler"), ("integrator='euler'", "rk4")),
    "switching": (dict(switching="sgn"), ("switching='sgn'", "sat")),
    "plant": (dict(plant="mujoco"), ("plant='mujoco'", "jax")),
    "substeps_zero": (dict(plant_substeps=0), ("plant_substeps=0", ">= 1")),
    "substeps_float": (dict(plant_substeps=2.0), ("plant_substeps=2.0",)),
    "record_every_negative": (dict(record_every=-1), ("record_every=-1",)),
    "transient_nan": (dict(transient=NAN), ("transient=nan",)),
    "velocity_limit_zero": (dict(velocity_limit=0.0), ("velocity_limit=0.0",)),
}


@pytest.mark.parametrize("name", sorted(CONFIG_CASES))
def test_rollout_config_rejects_bad_option(name):
  options, fragments = CONFIG_CASES[name]
  with pytest.raises(ValueError) as info:
    aj.RolloutConfig(**options)
  for fragment in fragments:
    assert fragment in str(info.value), (fragment, str(info.value))


def test_good_input_passes_validation():
  """The baseline of the cases above is valid (so each case tests one defect)."""
  from asmc_jax import validation  # pylint: disable=import-outside-toplevel
  args = _good()
  validation.check_robot("plant", args["plant"])
  validation.check_robot("model", args["model"])
  validation.check_gains(args["gains"], 6)
  validation.check_fault(args["fault"], 6)
  validation.check_fault(aj.pdt(jnp.zeros(6)), 6)  # phi = 0 (free joints) is allowed
  validation.check_fault(aj.healthy(), 6)
  validation.check_gains(aj.smc_gains(), 6)

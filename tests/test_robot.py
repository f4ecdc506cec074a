"""The IRB 120 parameters (Table 1, eq. (23)) and the parameter-error helpers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax.model.robot import INERTIAL_FIELDS, KINEMATIC_FIELDS, PERTURBABLE_FIELDS

HALF_PI = np.pi / 2
# Table 1 of the paper, standard DH, and eq. (23) (kg, m, kg m^2), typed in here
# independently of ``irb120``.
TABLE1_D = [0.29, 0.0, 0.0, 0.302, 0.0, 0.072]
TABLE1_A = [0.0, 0.27, 0.07, 0.0, 0.0, 0.0]
TABLE1_ALPHA = [-HALF_PI, 0.0, -HALF_PI, HALF_PI, -HALF_PI, 0.0]
TABLE1_THETA_OFFSET = [0.0, -HALF_PI, 0.0, 0.0, 0.0, 0.0]  # theta_2 = q_2 - pi/2
EQ23_MASS = [4.248, 5.412, 4.077, 1.832, 0.755, 0.019]
EQ23_COM = [[0.0, 0.054, 0.0],
            [-0.169, 0.0, 0.0],
            [-0.012, 0.0, 0.023],
            [0.0, -0.007, 0.0],
            [0.0, 0.0, 0.0],
            [0.0, 0.0, -0.007]]
EQ23_INERTIA = [
    [[0.019699, 0.0, 0.0], [0.0, 0.014484, 0.0], [0.0, 0.0, 0.019952]],
    [[0.035942, 0.0, 0.0], [0.0, 0.083522, 0.0], [0.0, 0.0, 0.057569]],
    [[0.017562, 0.0, -0.001993], [0.0, 0.023140, 0.0], [-0.001993, 0.0, 0.011589]],
    [[0.007247, 0.0, 0.0], [0.0, 0.003919, 0.0], [0.0, 0.0, 0.005551]],
    [[0.001120, 0.0, 0.0], [0.0, 0.001227, 0.0], [0.0, 0.0, 0.000559]],
    [[2.347e-6, 0.0, 0.0], [0.0, 2.347e-6, 0.0], [0.0, 0.0, 4.123e-6]],
]
GRAVITY = 9.807
# The library writes eq. (23) as the paper does (values x 1e-3, x 1e-6); the
# product can land one ulp from the nearest double of the decimal value.
ROUNDING_RTOL = 2 * np.finfo(np.float64).eps
ERROR_SCALE = 0.1


def _assert_exact(actual, expected):
  np.testing.assert_allclose(np.asarray(actual), np.asarray(expected),
                             rtol=ROUNDING_RTOL, atol=0)


@pytest.fixture(scope="module")
def nominal():
  return aj.irb120()


def test_irb120_is_table1_and_eq23(nominal):
  np.testing.assert_array_equal(nominal.dh_d, TABLE1_D)
  np.testing.assert_array_equal(nominal.dh_a, TABLE1_A)
  np.testing.assert_array_equal(nominal.dh_alpha, TABLE1_ALPHA)
  np.testing.assert_array_equal(nominal.theta_offset, TABLE1_THETA_OFFSET)
  np.testing.assert_array_equal(nominal.mass, EQ23_MASS)
  _assert_exact(nominal.com, EQ23_COM)
  _assert_exact(nominal.inertia, EQ23_INERTIA)
  np.testing.assert_array_equal(nominal.gravity, GRAVITY)
  assert nominal.num_joints == 6


def test_irb120_shapes_and_dtypes():
  for dtype in (jnp.float32, jnp.float64):
    robot = aj.irb120(dtype)
    shapes = dict(dh_d=(6,), dh_a=(6,), dh_alpha=(6,), theta_offset=(6,), mass=(6,),
                  com=(6, 3), inertia=(6, 3, 3), gravity=())
    for name, shape in shapes.items():
      leaf = getattr(robot, name)
      assert leaf.shape == shape, name
      assert leaf.dtype == dtype, name
  assert aj.irb120().mass.dtype == jnp.float64  # x64 is on in the tests


def test_irb120_inertias_are_physical(nominal):
  inertia = np.asarray(nominal.inertia)
  np.testing.assert_array_equal(inertia, np.swapaxes(inertia, -1, -2))
  eig = np.linalg.eigvalsh(inertia)
  assert (eig > 0).all()
  # triangle inequality of principal moments
  assert (eig[:, 0] + eig[:, 1] >= eig[:, 2]).all()


def test_robot_is_a_pytree(nominal):
  leaves = jax.tree.leaves(nominal)
  assert len(leaves) == 8
  total = jax.jit(lambda r: jnp.sum(r.mass))(nominal)
  np.testing.assert_allclose(total, sum(EQ23_MASS), rtol=1e-15)


# --- scale_parameters -----------------------------------------------------------


def test_scale_parameters_scales_inertial_fields_only(nominal):
  plant = aj.scale_parameters(nominal, 1.1)
  np.testing.assert_allclose(plant.mass, np.multiply(EQ23_MASS, 1.1), rtol=ROUNDING_RTOL)
  _assert_exact(plant.com, np.multiply(EQ23_COM, 1.1))
  _assert_exact(plant.inertia, np.multiply(EQ23_INERTIA, 1.1))
  for name in ("dh_d", "dh_a", "dh_alpha", "theta_offset", "gravity"):
    np.testing.assert_array_equal(getattr(plant, name), getattr(nominal, name), name)


def test_scale_parameters_named_fields(nominal):
  scaled = aj.scale_parameters(nominal, 1.1, fields=KINEMATIC_FIELDS)
  _assert_exact(scaled.dh_d, np.multiply(TABLE1_D, 1.1))
  _assert_exact(scaled.dh_a, np.multiply(TABLE1_A, 1.1))
  for name in INERTIAL_FIELDS + ("dh_alpha", "theta_offset", "gravity"):
    np.testing.assert_array_equal(getattr(scaled, name), getattr(nominal, name), name)


def test_scale_parameters_is_differentiable_in_the_factor(nominal):
  grad = jax.grad(lambda f: jnp.sum(aj.scale_parameters(nominal, f).mass))(1.1)
  np.testing.assert_allclose(grad, sum(EQ23_MASS), rtol=1e-14)


@pytest.mark.parametrize("fields", [("masses",), ("mass", "gravity"), ("dh_alpha",)])
def test_unknown_field_raises(nominal, fields):
  bad = [f for f in fields if f not in PERTURBABLE_FIELDS]
  with pytest.raises(ValueError, match=bad[0]):
    aj.scale_parameters(nominal, 1.1, fields=fields)
  with pytest.raises(ValueError, match=bad[0]):
    aj.random_parameter_error(jax.random.key(0), nominal, 0.1, fields=fields)
  with pytest.raises(ValueError, match=bad[0]):
    aj.random_parameter_errors(jax.random.key(0), nominal, 0.1, 3, fields=fields)


# --- random parameter errors ----------------------------------------------------


def _relative_errors(perturbed, nominal, name):
  """(perturbed / nominal - 1) on the nonzero entries; zero entries must stay zero."""
  value, base = np.asarray(getattr(perturbed, name)), np.asarray(getattr(nominal, name))
  base = np.broadcast_to(base, value.shape)
  zero = base == 0
  np.testing.assert_array_equal(value[zero], 0.0, err_msg=name)
  return value[~zero] / base[~zero] - 1.0


def test_random_parameter_error_within_bounds(nominal):
  perturbed = aj.random_parameter_error(jax.random.key(3), nominal, ERROR_SCALE,
                                        fields=PERTURBABLE_FIELDS)
  for name in PERTURBABLE_FIELDS:
    errors = _relative_errors(perturbed, nominal, name)
    assert (np.abs(errors) <= ERROR_SCALE * (1 + 1e-12)).all(), name
    assert (errors != 0).all(), name  # every parameter is perturbed
  for name in ("dh_alpha", "theta_offset", "gravity"):
    np.testing.assert_array_equal(getattr(perturbed, name), getattr(nominal, name))


def test_random_parameter_error_defaults_to_inertial_fields(nominal):
  perturbed = aj.random_parameter_error(jax.random.key(3), nominal, ERROR_SCALE)
  for name in KINEMATIC_FIELDS + ("dh_alpha", "theta_offset", "gravity"):
    np.testing.assert_array_equal(getattr(perturbed, name), getattr(nominal, name))
  assert (_relative_errors(perturbed, nominal, "mass") != 0).all()


def test_random_inertia_error_is_one_factor_per_link(nominal):
  perturbed = aj.random_parameter_error(jax.random.key(4), nominal, ERROR_SCALE)
  for link in range(6):
    ratio = (np.asarray(perturbed.inertia[link])[nominal.inertia[link] != 0]
             / np.asarray(nominal.inertia[link])[nominal.inertia[link] != 0])
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-14)
  assert (np.linalg.eigvalsh(np.asarray(perturbed.inertia)) > 0).all()


def test_random_parameter_error_is_deterministic_per_key(nominal):
  a = aj.random_parameter_error(jax.random.key(5), nominal, ERROR_SCALE)
  b = aj.random_parameter_error(jax.random.key(5), nominal, ERROR_SCALE)
  c = aj.random_parameter_error(jax.random.key(6), nominal, ERROR_SCALE)
  for name in INERTIAL_FIELDS:
    np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(getattr(a, name), getattr(c, name)), name


def test_random_parameter_errors_batch(nominal):
  num = 64
  batch = aj.random_parameter_errors(jax.random.key(7), nominal, ERROR_SCALE, num,
                                     fields=PERTURBABLE_FIELDS)
  for name, leaf in batch._asdict().items():
    assert leaf.shape == (num,) + getattr(nominal, name).shape, name
  errors = np.concatenate([_relative_errors(batch, nominal, name)
                           for name in PERTURBABLE_FIELDS])
  assert np.abs(errors).max() <= ERROR_SCALE * (1 + 1e-12)
  assert np.abs(errors).max() > 0.9 * ERROR_SCALE  # the whole range is used
  assert abs(errors.mean()) < 0.1 * ERROR_SCALE  # and centred
  masses = np.asarray(batch.mass)
  assert len(np.unique(masses[:, 0])) == num  # samples differ
  again = aj.random_parameter_errors(jax.random.key(7), nominal, ERROR_SCALE, num,
                                     fields=PERTURBABLE_FIELDS)
  np.testing.assert_array_equal(again.mass, batch.mass)

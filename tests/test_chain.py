"""The general serial chain: its dynamics against the DH robot's, its two forms, its checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax import dynamics, validation
from asmc_jax.model import chain, paper, trajectory
from asmc_jax.engines.fused import step as fused_step
from asmc_jax.dynamics import recursions
from asmc_jax.dynamics.vectors import JointVector
from asmc_jax.model import parameters


@pytest.fixture(autouse=True)
def _x64():
  with jax.enable_x64(True):
    yield


def _random_rotation(rng) -> np.ndarray:
  q, r = np.linalg.qr(rng.normal(size=(3, 3)))
  q = q * np.sign(np.diag(r))
  return q if np.linalg.det(q) > 0 else -q


def random_chain(rng, n: int) -> chain.SerialChain:
  """A chain DH cannot express: dense rotations, offsets on every axis, a tilted first joint."""
  inertia = []
  for _ in range(n):
    rot = _random_rotation(rng)
    a, b, c = rng.uniform(0.005, 0.03, 3)  # second moments of a mass distribution
    moments = np.array([b + c, a + c, a + b])
    inertia.append(rot @ np.diag(moments) @ rot.T)
  return chain.chain(rotation=np.stack([_random_rotation(rng) for _ in range(n)]),
                     translation=rng.uniform(-0.3, 0.3, (n, 3)), mass=rng.uniform(0.5, 4.0, n),
                     com=rng.uniform(-0.2, 0.2, (n, 3)), inertia=np.stack(inertia),
                     gravity=9.81, tool_rotation=_random_rotation(rng),
                     tool_translation=rng.uniform(-0.1, 0.1, 3))


def _states(rng, n: int, count: int = 4):
  for _ in range(count):
    yield tuple(jnp.asarray(rng.uniform(-2.0, 2.0, n)) for _ in range(3))


def test_from_dh_has_the_dh_robots_dynamics_and_kinematics():
  rng = np.random.default_rng(0)
  robot = aj.irb120()
  arm = aj.from_dh(robot)
  for q, qd, qdd in _states(rng, 6):
    np.testing.assert_allclose(dynamics.mass_matrix(arm, q), dynamics.mass_matrix(robot, q),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(dynamics.inverse_dynamics(arm, q, qd, qdd),
                               dynamics.inverse_dynamics(robot, q, qd, qdd), rtol=0, atol=1e-11)
    np.testing.assert_allclose(dynamics.potential_energy(arm, q),
                               dynamics.potential_energy(robot, q), rtol=0, atol=1e-12)
    frames, dh_frames = dynamics.link_frames(arm, q), dynamics.link_frames(robot, q)
    np.testing.assert_allclose(frames[1], dh_frames[1], rtol=0, atol=1e-14)
    np.testing.assert_allclose(frames[0][-1], dh_frames[0][-1], rtol=0, atol=1e-14)


def test_chain_scaling_matches_the_dh_robots_plant():
  """A centroid error scales about the distal frame, so the chain of a DH plant is the DH plant."""
  robot = aj.irb120()
  scaled_chain = aj.scale_parameters(aj.from_dh(robot), paper.PLANT_SCALE)
  chain_of_scaled = aj.from_dh(aj.scale_parameters(robot, paper.PLANT_SCALE))
  assert jax.tree.structure(scaled_chain) == jax.tree.structure(chain_of_scaled)
  for a, b in zip(jax.tree.leaves(scaled_chain), jax.tree.leaves(chain_of_scaled)):
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
  assert chain.PERTURBABLE_FIELDS == parameters.perturbable_fields(scaled_chain)
  with pytest.raises(ValueError, match=r"\['dh_d'\].*SerialChain"):
    aj.scale_parameters(scaled_chain, 1.1, fields=("dh_d",))


@pytest.mark.parametrize("n", [2, 7])
def test_scalar_recursions_equal_the_array_api_on_a_general_chain(n):
  rng = np.random.default_rng(n)
  arm = random_chain(rng, n)
  prepared = dynamics.prepare(arm)
  assert isinstance(prepared, dynamics.ChainArm)
  for q, qd, qdd in _states(rng, n):
    joints = dynamics.placements(prepared, list(q))
    tau = jnp.stack(recursions.rnea(prepared, joints, list(qd), list(qdd)))
    np.testing.assert_allclose(tau, dynamics.inverse_dynamics(arm, q, qd, qdd), rtol=0,
                               atol=1e-11)
    np.testing.assert_allclose(jnp.array(recursions.crba(prepared, joints)),
                               dynamics.mass_matrix(arm, q), rtol=0, atol=1e-12)
    np.testing.assert_allclose(jnp.stack(recursions.forward_dynamics(prepared, list(q),
                                                                    list(qd), list(qdd))),
                               dynamics.forward_dynamics(arm, q, qd, qdd), rtol=1e-9, atol=1e-9)


def _scalar_forward_dynamics(robot, forward_dynamics):
  """(robot, q, qd, tau) -> q'' by ``forward_dynamics`` on the fused engine's form of the
  robot: scalars, and for a chain the entries its ``ChainStructure`` fixes as constants."""
  structure = fused_step.chain_structure(robot) if isinstance(robot, chain.SerialChain) else None
  kind = structure or fused_step.arm_type(robot)

  def f(robot, q, qd, tau):
    # pylint: disable=protected-access
    rows = fused_step._arm_rows(robot, structure)
    arm = fused_step._arm(lambda name: rows[name.split(".", 1)[1]], "plant", robot.num_joints,
                          kind)
    return jnp.stack(forward_dynamics(arm, JointVector(q), JointVector(qd), JointVector(tau)))

  return f


def _admissible_tangent(rng, robot):
  """A random perturbation of ``robot`` that keeps its inertias symmetric and a chain's
  rotations orthonormal (to first order): the derivative along it is unique."""
  def perturb(path, leaf):
    t = rng.normal(size=np.shape(leaf))
    name = jax.tree_util.keystr(path)
    if "inertia" in name:
      t = t + np.swapaxes(t, -1, -2)
    if "rotation" in name:  # R skew(w)
      w = rng.normal(size=np.shape(leaf)[:-2] + (3,))
      skew = np.zeros(np.shape(leaf))
      skew[..., 0, 1], skew[..., 0, 2], skew[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
      t = np.asarray(leaf) @ (skew - np.swapaxes(skew, -1, -2))
    return jnp.asarray(t, jnp.asarray(leaf).dtype)

  return jax.tree_util.tree_map_with_path(perturb, robot)


@pytest.mark.parametrize("robot", ["irb120", "irb120_chain", "random_chain"])
def test_forward_dynamics_adjoint_equals_reverse_mode_of_forward_dynamics(robot):
  """The VJP through the RNEA (M^{-1} c, then -(dID/dx)^T of it) is JAX's VJP of
  ``forward_dynamics`` for q, q' and tau at a random state, and gives the same
  derivative along random admissible changes of the robot's parameters
  (``_admissible_tangent``): the two differ only off symmetric inertias (the CRBA reads
  one triangle, the RNEA both) and off orthonormal rotations (cos^2 + sin^2 = 1), where
  a derivative is not defined."""
  rng = np.random.default_rng(5)
  robot = {"irb120": aj.irb120, "irb120_chain": lambda: aj.from_dh(aj.irb120()),
           "random_chain": lambda: random_chain(rng, 5)}[robot]()
  adjoint = _scalar_forward_dynamics(robot, recursions.forward_dynamics_adjoint)
  reference = _scalar_forward_dynamics(robot, recursions.forward_dynamics)
  n = robot.num_joints
  for q, qd, tau in _states(rng, n, count=1):
    ct = jnp.asarray(rng.normal(size=n))
    value, vjp = jax.vjp(adjoint, robot, q, qd, tau)
    expected_value, expected_vjp = jax.vjp(reference, robot, q, qd, tau)
    np.testing.assert_array_equal(value, expected_value)
    (ct_robot, *ct_state), (expected_robot, *expected_state) = vjp(ct), expected_vjp(ct)
    for a, b in zip(ct_state, expected_state):
      np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * float(jnp.max(jnp.abs(b))))
    for _ in range(2):
      t = _admissible_tangent(rng, robot)
      dot = lambda ct_robot: sum(float(jnp.vdot(a, b)) for a, b in
                                 zip(jax.tree.leaves(ct_robot), jax.tree.leaves(t)))
      directional = float(ct @ jax.jvp(lambda r: reference(r, q, qd, tau), (robot,), (t,))[1])
      assert directional != 0.0
      assert dot(ct_robot) == pytest.approx(directional, rel=1e-9)
      assert dot(expected_robot) == pytest.approx(directional, rel=1e-9)


def test_general_chain_dynamics_are_a_lagrangian_system():
  """M from the CRBA is the Hessian of the kinetic energy of the forward kinematics, and
  g the gradient of the potential: an independent check of the dense-rotation recursions."""
  rng = np.random.default_rng(3)
  arm = random_chain(rng, 4)
  q, qd, _ = next(_states(rng, 4))

  def kinetic(qd_):
    # 1/2 sum m v_c^2 + 1/2 w^T I w, each link's velocity by differentiating its pose.
    def poses(q_):
      rotation, position = dynamics.joint_transforms(arm, q_)
      rot, pos, out = jnp.eye(3), jnp.zeros(3), []
      for i in range(4):
        pos = pos + rot @ position[i]
        rot = rot @ rotation[i]
        out.append((rot, pos + rot @ arm.com[i]))
      return out
    rots_and_coms, tangents = jax.jvp(poses, (q,), (qd_,))
    energy = 0.0
    for i, ((rot, _), (rot_dot, com_dot)) in enumerate(zip(rots_and_coms, tangents)):
      skew = rot.T @ rot_dot
      omega = jnp.array([skew[2, 1], skew[0, 2], skew[1, 0]])
      energy += 0.5 * arm.mass[i] * com_dot @ com_dot + 0.5 * omega @ arm.inertia[i] @ omega
    return energy

  np.testing.assert_allclose(jax.hessian(kinetic)(qd), dynamics.mass_matrix(arm, q), rtol=1e-10,
                             atol=1e-12)
  np.testing.assert_allclose(jax.grad(lambda x: dynamics.potential_energy(arm, x))(q),
                             dynamics.gravity_vector(arm, q), rtol=1e-10, atol=1e-12)


def test_chain_checks_name_the_bad_value():
  arm = random_chain(np.random.default_rng(1), 3)
  validation.check_robot("plant", arm)
  with pytest.raises(ValueError, match=r"plant.rotation\[1\].*not a rotation matrix"):
    validation.check_robot("plant", arm._replace(rotation=arm.rotation.at[1, 0, 0].mul(1.5)))
  with pytest.raises(ValueError, match=r"plant.tool_rotation.*not a rotation"):
    validation.check_robot("plant", arm._replace(tool_rotation=-arm.tool_rotation))
  with pytest.raises(ValueError, match=r"plant.mass\[2\]"):
    validation.check_robot("plant", arm._replace(mass=arm.mass.at[2].set(-1.0)))
  with pytest.raises(ValueError, match=r"plant.com has shape \(3, 2\)"):
    validation.check_robot("plant", arm._replace(com=arm.com[:, :2]))


def test_range_reference_centres_each_joint_in_its_range():
  limits = np.array([[-1.0, 3.0], [-np.inf, np.inf], [0.0, 10.0]])
  ref = trajectory.range_reference(limits, fraction=0.5, max_amplitude=2.0)
  np.testing.assert_allclose(ref.offset, [1.0, 0.0, 5.0])
  np.testing.assert_allclose(ref.amplitude, [1.0, np.pi / 2, 2.0])  # unlimited: [-pi, pi]
  np.testing.assert_allclose(trajectory.start(ref), [1.0, 0.0, 5.0])
  wide = trajectory.range_reference(limits, unlimited_range=(-10.0, 14.0))
  np.testing.assert_allclose(wide.offset[1], 2.0)
  np.testing.assert_allclose(wide.amplitude[1], 3.0)  # 0.5 * 12, capped at eq. (24)'s 3 rad
  with pytest.raises(ValueError, match="unlimited_range"):
    trajectory.range_reference(limits, unlimited_range=(0.0, np.inf))
  with pytest.raises(ValueError, match="fraction=1.5"):
    trajectory.range_reference(limits, fraction=1.5)
  with pytest.raises(ValueError, match="lower < upper"):
    trajectory.range_reference([[1.0, -1.0]])


def test_case_phi_keeps_the_papers_pattern_for_other_arms():
  assert paper.case_phi("case2", 6) == paper.CASE_PHI["case2"]
  assert paper.case_phi("case2", 7) == (0.5, 0.8, 0.8, 0.5, 0.5, 0.5, 0.5)
  assert paper.case_phi("case1", 7) == (0.9,) * 7
  with pytest.raises(ValueError, match="case='case3'"):
    paper.case_phi("case3", 7)

"""The case study on the paper's arm and on others (``asmc_jax.studies.paper_case``)."""

import numpy as np
import pytest

import asmc_jax as aj
from asmc_jax.studies import paper_case as case_study
from asmc_jax.model import paper, trajectory

SHORT = aj.RolloutConfig(horizon=0.2, transient=0.1)  # compile-bound: 200 steps


def _table(n, error=1e-3):
  return [dict(case=case, controller=c, max_abs_error=[error] * n, rms_error=[error] * n,
               max_abs_tau=[1.0] * n, diverged=False)
          for c in case_study.CONTROLLERS for case in case_study.CASES]


def test_the_default_arm_is_the_paper_irb120_on_eq_24():
  arm = case_study.resolve_robot()
  assert arm.is_paper and arm.name == case_study.PAPER_ROBOT
  assert case_study.resolve_robot(aj.load_robot("irb120")).is_paper
  reference = case_study.reference_for(arm.joint_range)
  np.testing.assert_array_equal(reference.amplitude, paper.REFERENCE_AMPLITUDE)
  np.testing.assert_array_equal(trajectory.start(reference), np.zeros(6))
  # The paper's claims read as before, with no checked_on.
  claims = case_study.check_claims(_table(6))
  assert claims[2]["claim"].startswith("case 2: SMC loses tracking on joints 1, 4, 5, 6 ")
  assert all("checked_on" not in c for c in claims)


def test_another_arm_gets_its_range_reference_and_claims_checked_on_it():
  panda = aj.load_robot("panda")
  arm = case_study.resolve_robot(panda)
  assert not arm.is_paper and arm.joint_names == panda.joint_names
  reference = case_study.reference_for(arm.joint_range)
  np.testing.assert_allclose(reference.offset, panda.joint_range.mean(axis=1))
  claims = case_study.check_claims(_table(7, error=1.0), checked_on="panda")
  assert claims[2]["claim"].startswith("case 2: SMC loses tracking on joints 1, 4, 5, 6, 7 ")
  assert [(c["holds"], c["checked_on"]) for c in claims] == [
      (False, "panda"), (False, "panda"), (True, "panda"), (False, "panda")]


def test_panda_case_study_runs_end_to_end_with_seven_joints():
  panda = aj.load_robot("panda")
  study = case_study.run_case_study(SHORT, robot=panda)
  assert study.labels == tuple((case, c) for c in case_study.CONTROLLERS
                               for case in case_study.CASES)
  assert study.robot_name == "panda" and not study.is_paper
  assert all(len(r["max_abs_error"]) == 7 and np.isfinite(r["max_abs_error"]).all()
             for r in study.table)
  # q(0) = q_d(0), the middle of each range; case 2's phi per paper.case_phi.
  np.testing.assert_allclose(study.q0, panda.joint_range.mean(axis=1))
  np.testing.assert_allclose(study.result.series.q[:, 0], np.broadcast_to(study.q0, (6, 7)))
  case2 = study.labels.index(("case2", "ASMC"))
  np.testing.assert_allclose(study.result.series.tau_a[case2, 1] / study.result.series.tau_c[
      case2, 1], paper.case_phi("case2", 7), rtol=1e-9)
  table = case_study.format_table(study.table, SHORT.transient, "panda", study.joint_names)
  assert "max\\|e7\\|" in table and "7 panda_joint7" in table


def test_bad_robots_and_mismatched_gains_are_refused():
  with pytest.raises(ValueError, match="robot of type str"):
    case_study.resolve_robot("panda")
  panda = aj.load_robot("panda")
  with pytest.raises(ValueError, match="joint_range of shape"):
    case_study.resolve_robot(panda, joint_range=np.zeros((6, 2)))
  with pytest.raises(ValueError):  # the paper's six-joint gains on seven joints
    case_study.check_inputs(SHORT, {"ASMC": aj.asmc_gains()}, 0.1, panda)

"""The paper's closed loop written as a MuJoCo Warp (MJWarp) user would: a forward peer.

ASMC (eqs. (6), (8), (11), (27)), the PDT fault (eq. 2) and the plant stepped by MJWarp's
RK4 at the control period with the torque held, one MJWarp world per rollout:

* the controller's model, M_hat(q) and C_hat(q, q') q' + g_hat(q), is evaluated by MJWarp
  every sample on a second ``Model``/``Data`` pair (the nominal arm, shared by every world):
  ``kinematics``, ``com_pos``, ``crb`` (M_hat), ``com_vel``, ``rne`` (the bias), and
  ``mul_m`` for M_hat times the commanded acceleration;
* the control law and the fault are two small Warp kernels over (world, joint);
* the plant is ``mjw.step`` on a ``Model`` whose inertial fields are batched per world
  (``put_model(batch_sizes=...)``), ``qfrc_applied`` = tau_a, integrator RK4, contacts and
  constraints disabled by the model file and no constraint rows allocated
  (``make_data(nconmax=0, njmax=0)``);
* on a GPU one control sample (all of the above) is captured once in a CUDA graph
  (``wp.ScopedCapture``) and replayed, as MJWarp's own ``testspeed`` does; on a CPU it is
  launched kernel by kernel (MJWarp's development mode: slow, for checking only).

MJWarp computes in float32. ``LoopResult`` keeps the per-joint IAE, max |e| over
t >= transient and the final psi_hat, the metrics ``asmc_jax.engines.xla`` reports under the
same names, so that ``check_case2`` can hold the peer against the library's case study
before anything is timed.

  python benchmarks/mjwarp_peer.py --check           # the case-2 check (CPU or GPU)
  python benchmarks/mjwarp_peer.py --batches 16384   # throughput (a GPU)
"""

import argparse
import json
import sys
import time
from typing import NamedTuple

import jax
import numpy as np

import common
import asmc_jax as aj
from asmc_jax.studies import paper_case as case_study
from asmc_jax.io import mjcf
from asmc_jax.plants import mjx as mjx_plant
from asmc_jax.model import trajectory

import warp as wp  # noqa: E402  (after asmc_jax: jax owns the CPU threads first)
import mujoco_warp as mjw  # noqa: E402
from asmc_jax.model import paper

SWITCH_SAT, SWITCH_SIGN = 0, 1
wp.set_module_options({"enable_backward": False})


@wp.kernel
def _control_law(
    step: wp.array(dtype=int), dt: float, transient: float, switching: int,
    qpos: wp.array2d(dtype=float), qvel: wp.array2d(dtype=float),
    amplitude: wp.array2d(dtype=float), omega: wp.array2d(dtype=float),
    phase: wp.array2d(dtype=float), offset: wp.array2d(dtype=float),
    alpha: wp.array2d(dtype=float), boundary: wp.array2d(dtype=float),
    delta: wp.array2d(dtype=float),
    psi_hat: wp.array2d(dtype=float), accel: wp.array2d(dtype=float),
    iae: wp.array2d(dtype=float), max_abs_error: wp.array2d(dtype=float)):
  """Eqs. (6), (8), (11), (27) at sample k = step[0]: the commanded acceleration."""
  world, j = wp.tid()
  t = float(step[0]) * dt
  arg = omega[world, j] * t + phase[world, j]
  a, w = amplitude[world, j], omega[world, j]
  q_des = offset[world, j] + a * wp.sin(arg)
  qd_des = a * w * wp.cos(arg)
  qdd_des = -a * w * w * wp.sin(arg)
  error = q_des - qpos[world, j]
  error_rate = qd_des - qvel[world, j]
  surface = alpha[world, j] * error + error_rate  # eq. (6)
  switch = wp.sign(surface)
  if switching == SWITCH_SAT:
    switch = wp.clamp(surface / boundary[world, j], -1.0, 1.0)  # eq. (27)
  psi = psi_hat[world, j]
  accel[world, j] = qdd_des + alpha[world, j] * error_rate + psi * switch
  psi_hat[world, j] = psi + dt * delta[world, j] * wp.abs(surface)  # eq. (11)
  iae[world, j] = iae[world, j] + dt * wp.abs(error)
  if t >= transient:
    max_abs_error[world, j] = wp.max(max_abs_error[world, j], wp.abs(error))


@wp.kernel
def _apply_torque(
    step: wp.array(dtype=int), dt: float, mass_accel: wp.array2d(dtype=float),
    bias: wp.array2d(dtype=float), phi: wp.array2d(dtype=float),
    onset: wp.array(dtype=float), qfrc_applied: wp.array2d(dtype=float)):
  """tau_c = M_hat accel + C_hat q' + g_hat (eq. 8); tau_a = Phi(t) tau_c (eq. 2)."""
  world, j = wp.tid()
  tau = mass_accel[world, j] + bias[world, j]
  if float(step[0]) * dt >= onset[world]:
    tau = phi[world, j] * tau
  qfrc_applied[world, j] = tau


@wp.kernel
def _tick(step: wp.array(dtype=int)):
  step[0] = step[0] + 1


class LoopResult(NamedTuple):
  """Per-joint (B, n) metrics of a batch of closed loops, float64 copies."""

  iae: np.ndarray
  max_abs_error: np.ndarray
  final_psi_hat: np.ndarray


def _f32(x) -> np.ndarray:
  return np.ascontiguousarray(np.asarray(x, np.float32))


def plant_model(plants) -> mjw.Model:
  """An MJWarp ``Model`` with one set of inertial parameters per world.

  Args:
    plants: a batched ``Robot`` or ``SerialChain`` (leaves (B, ...)).

  Returns:
    the model of ``to_mjcf(plants[0])`` with the body fields of
    ``mjx_plant.PARAMETER_FIELDS`` batched over B worlds (one gravity for all).
  """
  batch = plants.mass.shape[0]
  first = jax.tree.map(lambda x: np.asarray(x[0], np.float64), plants)
  mjm = mjcf.to_mjmodel(first, actuators=False)
  fields, _ = jax.vmap(mjx_plant._parameter_fields)(  # pylint: disable=protected-access
      jax.tree.map(lambda x: jax.numpy.asarray(x, jax.numpy.float32), plants))
  if not np.all(np.asarray(plants.gravity) == np.asarray(plants.gravity).ravel()[0]):
    raise ValueError("the MJWarp peer's plants share one gravity (opt.gravity)")
  model = mjw.put_model(mjm, batch_sizes={name: batch for name in fields})
  vector = {"body_pos": wp.vec3, "body_ipos": wp.vec3, "body_inertia": wp.vec3,
            "body_quat": wp.quat, "body_iquat": wp.quat}
  for name, value in fields.items():
    setattr(model, name, wp.array(_f32(value), dtype=vector.get(name, float)))
  return model


class MjwarpLoop:
  """B closed loops (ASMC, RK4 plant, PDT fault) with MJWarp for the plant and the model.

  Args:
    plants: batched ``Robot``/``SerialChain`` (B, ...): the plant of each world.
    model: the controller's unbatched nominal ``Robot``/``SerialChain``.
    gains: ``Gains`` with (B, n) leaves (ASMC: psi0 is psi_hat(0)).
    fault: ``Fault`` with phi (B, n) and onset (B,).
    reference: ``Sinusoid`` with (B, n) leaves.
    config: dt, horizon, transient and switching ("sat" or "sign") are used.
    q0: (B, n) initial joint angles (q'(0) = 0), zeros by default.
  """

  def __init__(self, plants, model, gains, fault, reference, config: aj.RolloutConfig,
               q0=None):
    if config.switching not in ("sat", "sign"):
      raise ValueError(f"switching {config.switching!r}: the MJWarp peer has 'sat' and 'sign'")
    self.config = config
    self.batch, self.n = np.shape(gains.alpha)
    self.cuda = wp.get_device().is_cuda
    self.plant = plant_model(plants)
    nominal = jax.tree.map(lambda x: np.asarray(x, np.float64), model)
    mjm = mjcf.to_mjmodel(nominal, actuators=False)
    self.model = mjw.put_model(mjm)
    self.plant_data = mjw.make_data(mjm, nworld=self.batch, nconmax=0, njmax=0)
    self.model_data = mjw.make_data(mjm, nworld=self.batch, nconmax=0, njmax=0)
    bn = lambda x: wp.array(_f32(np.broadcast_to(x, (self.batch, self.n))), dtype=float)
    self.reference = [bn(x) for x in (reference.amplitude, reference.omega, reference.phase,
                                      reference.offset)]
    self.gains = [bn(x) for x in (gains.alpha, gains.boundary, gains.delta)]
    self.psi0 = _f32(np.broadcast_to(gains.psi0, (self.batch, self.n)))
    self.phi = bn(fault.phi)
    self.onset = wp.array(_f32(np.broadcast_to(fault.onset, (self.batch,))), dtype=float)
    self.q0 = _f32(np.zeros((self.batch, self.n)) if q0 is None else
                   np.broadcast_to(q0, (self.batch, self.n)))
    self.step = wp.zeros(1, dtype=int)
    self.psi_hat = wp.array(self.psi0, dtype=float)
    self.accel, self.mass_accel, self.iae, self.max_abs_error = (
        wp.zeros((self.batch, self.n), dtype=float) for _ in range(4))
    self.graph = None

  def reset(self) -> None:
    """Every world back to q = q0, q' = 0, psi_hat(0), k = 0, zero metrics."""
    self.plant_data.qpos.assign(self.q0)
    self.plant_data.qvel.zero_()
    self.plant_data.time.zero_()
    self.psi_hat.assign(self.psi0)
    for array in (self.step, self.iae, self.max_abs_error):
      array.zero_()

  def _sample(self) -> None:
    """One control sample of every world: the controller's model, the law, the plant step."""
    c = self.config
    dp, dc, mc = self.plant_data, self.model_data, self.model
    wp.copy(dc.qpos, dp.qpos)
    wp.copy(dc.qvel, dp.qvel)
    mjw.kinematics(mc, dc)
    mjw.com_pos(mc, dc)
    mjw.crb(mc, dc)  # M_hat(q)
    mjw.com_vel(mc, dc)
    mjw.rne(mc, dc)  # C_hat(q, q') q' + g_hat(q) in qfrc_bias
    dims = (self.batch, self.n)
    wp.launch(_control_law, dim=dims, inputs=[
        self.step, float(c.dt), float(c.transient),
        SWITCH_SAT if c.switching == "sat" else SWITCH_SIGN, dp.qpos, dp.qvel,
        *self.reference, *self.gains, self.psi_hat, self.accel, self.iae,
        self.max_abs_error])
    mjw.mul_m(mc, dc, self.mass_accel, self.accel)
    wp.launch(_apply_torque, dim=dims, inputs=[
        self.step, float(c.dt), self.mass_accel, dc.qfrc_bias, self.phi, self.onset,
        dp.qfrc_applied])
    mjw.step(self.plant, dp)
    wp.launch(_tick, dim=1, inputs=[self.step])

  def capture(self) -> None:
    """On a GPU: records one control sample as a CUDA graph (compiles every kernel first)."""
    self.reset()
    self._sample()  # loads the modules outside the capture
    wp.synchronize()
    if self.cuda:
      with wp.ScopedCapture() as capture:
        self._sample()
      self.graph = capture.graph

  def run(self) -> LoopResult:
    """The whole horizon from ``reset``; blocks until done."""
    self.reset()
    for _ in range(self.config.num_steps):
      if self.graph is not None:
        wp.capture_launch(self.graph)
      else:
        self._sample()
    wp.synchronize()
    return LoopResult(iae=self.iae.numpy().astype(np.float64),
                      max_abs_error=self.max_abs_error.numpy().astype(np.float64),
                      final_psi_hat=self.psi_hat.numpy().astype(np.float64))


def case2_inputs(batch: int = 1, horizon: float = 4.0):
  """The case study's ASMC case 2 (``run_case_study``'s plant, gains, fault, reference)."""
  dtype = np.float32
  model = aj.irb120(dtype)
  plant = aj.scale_parameters(model, 1.0 + paper.PLANT_ERROR)
  tile = lambda tree: jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (batch,)
                                                             + np.shape(x)), tree)
  n = model.num_joints
  gains = tile(aj.asmc_gains(num_joints=n, dtype=dtype))
  fault = aj.Fault(np.broadcast_to(np.asarray(paper.case_phi("case2", n), dtype), (batch, n)),
                   np.zeros(batch, dtype))
  reference = tile(aj.paper_reference(dtype))
  q0 = np.broadcast_to(np.asarray(trajectory.start(aj.paper_reference(dtype))), (batch, n))
  config = aj.RolloutConfig(horizon=horizon, transient=min(paper.TRANSIENT, horizon / 2))
  return tile(plant), model, gains, fault, reference, config, q0


def check_case2(horizon: float = 4.0) -> dict:
  """The peer's case-2 ASMC metrics against ``asmc_jax.run_case_study`` (float32 and float64).

  Returns:
    per-joint max |e| [mrad] and IAE of the peer and of the library, and the largest
    relative differences.
  """
  plants, model, gains, fault, reference, config, q0 = case2_inputs(1, horizon)
  loop = MjwarpLoop(plants, model, gains, fault, reference, config, q0=q0)
  loop.capture()
  peer = loop.run()
  row = dict(horizon=horizon, peer_max_abs_error_mrad=list(1e3 * peer.max_abs_error[0]),
             peer_iae=list(peer.iae[0]))
  labels_index = None
  for dtype in ("float32", "float64"):
    with jax.enable_x64(dtype == "float64"):
      study = case_study.run_case_study(config, dtype=dtype)
      if labels_index is None:
        labels_index = study.labels.index(("case2", "ASMC"))
      metrics = study.result.metrics
      lib_max = np.asarray(metrics.max_abs_error[labels_index], np.float64)
      lib_iae = np.asarray(metrics.iae[labels_index], np.float64)
    row[f"{dtype}_max_abs_error_mrad"] = list(1e3 * lib_max)
    row[f"{dtype}_iae"] = list(lib_iae)
    row[f"rel_diff_max_abs_error_vs_{dtype}"] = float(
        np.max(np.abs(peer.max_abs_error[0] - lib_max) / lib_max))
    row[f"rel_diff_iae_vs_{dtype}"] = float(np.max(np.abs(peer.iae[0] - lib_iae) / lib_iae))
  return row


def time_loop(batch: int, horizon: float, repeats: int, seed: int = 0
              ) -> tuple[dict, LoopResult]:
  """Robot-steps/s of the peer on ``common.paper_batch`` (+-10 % plants, case 2).

  Returns:
    the row (compile_s: model upload, kernel loading and graph capture; kernels
    that the check or an earlier run compiled come from Warp's kernel cache, so
    a cold first compile is longer; run_s: the median of ``repeats`` runs after
    a warm-up) and the last run's metrics.
  """
  plants, model, gains, fault, reference = common.paper_batch(batch, "float32", seed=seed)
  model = jax.tree.map(lambda x: x[0], model)
  config = common.paper_config(horizon=horizon)
  row = dict(impl="mjwarp", dtype="float32", batch=batch, steps=config.num_steps,
             device=str(wp.get_device()))
  start = time.perf_counter()
  loop = MjwarpLoop(plants, model, gains, fault, reference, config)
  loop.capture()
  row["compile_s"] = time.perf_counter() - start
  loop.run()  # warm-up
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    result = loop.run()
    times.append(time.perf_counter() - start)
  row["run_s"] = float(np.median(times))
  row["robot_steps_per_s"] = batch * config.num_steps / row["run_s"]
  row["iae_mean"] = float(np.mean(result.iae))
  row["cuda_graph"] = loop.graph is not None
  return row, result


def write_check(check: dict, out_dir=None, name: str = "mjwarp_check") -> None:
  """The case-2 check as a per-joint table (``<name>_<device>.md`` and ``.json``)."""
  rows = [dict(joint=j + 1, peer_mrad=check["peer_max_abs_error_mrad"][j],
               library_f32_mrad=check["float32_max_abs_error_mrad"][j],
               library_f64_mrad=check["float64_max_abs_error_mrad"][j],
               peer_iae=check["peer_iae"][j], library_f64_iae=check["float64_iae"][j])
          for j in range(len(check["peer_iae"]))]
  notes = (f"Case 2, ASMC, {check['horizon']} s (the case study: plant x 1.1, sat switching, "
           "RK4 at 1 ms); max |e| over t >= transient [mrad], IAE [rad s]. Largest relative "
           "differences of the peer (float32) from the library: max |e| "
           f"{check['rel_diff_max_abs_error_vs_float32']:.2g} (float32), "
           f"{check['rel_diff_max_abs_error_vs_float64']:.2g} (float64); IAE "
           f"{check['rel_diff_iae_vs_float32']:.2g} (float32), "
           f"{check['rel_diff_iae_vs_float64']:.2g} (float64).")
  common.write_results(name, "MJWarp peer against the case study", common.device_info(), rows,
                       list(rows[0]), out_dir=out_dir, notes=notes)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--check", action="store_true", help="the case-2 check only")
  parser.add_argument("--check-horizon", type=float, default=4.0)
  parser.add_argument("--batches", type=int, nargs="+", default=[1024])
  parser.add_argument("--horizon", type=float, default=4.0)
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--out-dir", default=None, help="default: benchmarks/results/")
  parser.add_argument("--name", default="mjwarp_peer")
  args = parser.parse_args(argv)
  wp.config.log_level = wp.LOG_WARNING
  wp.init()
  check = check_case2(args.check_horizon)
  write_check(check, args.out_dir)
  if not args.check:
    rows = []
    for batch in args.batches:
      rows.append(time_loop(batch, args.horizon, args.repeats)[0])
      print(json.dumps(rows[-1]), flush=True)
    common.write_results(args.name, "MJWarp closed-loop peer", common.device_info(), rows,
                         list(rows[0]), out_dir=args.out_dir,
                         notes="ASMC, RK4, dt = 1 ms, sat switching, case-2 fault, +-10 % "
                               "plants (common.paper_batch); float32 (MJWarp).")
  return 0


if __name__ == "__main__":
  sys.exit(main())

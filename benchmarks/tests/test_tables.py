"""The benchmark table scripts read stored results correctly."""

import json
import pytest

import gradient_table  # pylint: disable=import-error


def _write(path, rows):
  path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_gradient_table_divides_by_the_fastest_forward_of_the_same_robot_and_batch(tmp_path):
  info = dict(step="info", robot="irb120", device="GPU X")
  _write(tmp_path / "main.jsonl", [
      info,
      dict(step="grad", batch=8, backend="xla", median_s=6.0, robot_steps_per_s=1.0,
           compile_s=40.0, lower_s=4.0, peak_bytes=2e9, device="GPU X"),
      dict(step="forward", batch=8, backend="xla", median_s=1.5, robot_steps_per_s=4.0),
      dict(step="forward", batch=16, backend="xla", median_s=0.5, robot_steps_per_s=9.0),
      dict(step="check", batch=8, rel_alpha=dict(median=1e-7, p95=2e-5, max=3e-3)),
  ])
  _write(tmp_path / "kernel.jsonl", [
      info, dict(step="forward", batch=8, backend="triton", median_s=0.25,
                 robot_steps_per_s=32.0)])
  _write(tmp_path / "fused_gradient_warm.jsonl", [
      info, dict(step="grad_cached", batch=8, backend="xla", backward_form="staged",
                 median_s=3.0, robot_steps_per_s=2.0, startup_s=2.75,
                 programs_stored_before=1, programs_stored_after=1, loss=12.5,
                 grad_abs_sum=dict(alpha=0.25, delta=3.0))])
  for name, stored in (("retime", 1), ("first", 0)):  # warm or cold by the programs kept
    _write(tmp_path / f"{name}.jsonl", [
        info, dict(step="grad_cached", batch=8, backend="xla", backward_form="staged",
                   median_s=3.0, robot_steps_per_s=2.0, startup_s=1.5,
                   programs_stored_before=stored, programs_stored_after=1)])
  _write(tmp_path / "xla_gradient.jsonl", [
      info, dict(step="xla_grad", batch=8, checkpoint_every=64, median_s=12.5,
                 robot_steps_per_s=0.5, compile_s=30.0, lower_s=5.0)])
  rows = gradient_table.load_rows(tmp_path)
  table = gradient_table.throughput_table(rows).splitlines()
  grad = next(line for line in table if "value-and-grad, fused (xla)" in line)
  # 6.0 s against the Triton forward's 0.25 s at batch 8, not the batch-16 forward's 0.5 s.
  assert "| 24 |" in grad and "| 2.00 |" in grad and "main.jsonl" in grad
  assert "| 1.5 |" not in grad
  cached = next(line for line in table if "cached_jit" in line)
  assert "(xla, staged)" in cached and "| 12 |" in cached  # 3.0 s / 0.25 s
  xla_path = next(line for line in table if "XLA engine (K = 64)" in line)
  assert "| 50 |" in xla_path  # 12.5 s / 0.25 s
  assert "| 8 | alpha | 1e-07 | 2e-05 | 0.003 | main.jsonl |" in gradient_table.check_table(rows)
  startup = gradient_table.startup_table(rows).splitlines()
  assert any("| cold | 44.00 | - | main.jsonl |" in line for line in startup)
  assert any("| warm | 2.75 | 1 -> 1 | fused_gradient_warm.jsonl |" in line for line in startup)
  assert any("| cold | 35.00 | - | xla_gradient.jsonl |" in line for line in startup)
  assert any("| warm | 1.50 | 1 -> 1 | retime.jsonl |" in line for line in startup)
  assert any("| cold | 1.50 | 0 -> 1 | first.jsonl |" in line for line in startup)
  values = gradient_table.values_table(rows).splitlines()
  assert len(values) == 3  # only the row that recorded its loss and sums
  assert "| 8 | value-and-grad (cached_jit), fused (xla, staged) | 12.5 | alpha 0.25, delta 3 |" \
      in values[2]


def test_gradient_table_refuses_an_empty_folder(tmp_path, capsys):
  with pytest.raises(SystemExit) as error:
    gradient_table.main([str(tmp_path)])
  assert error.value.code != 0
  assert str(tmp_path) in capsys.readouterr().err


def test_kernel_op_count_weights_loops_and_launches():
  """Ops per rollout: a scan's body times its length, a cond's dearer branch; a kernel
  launched from an XLA loop counts once per trip."""
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  from jax.experimental import pallas as pl  # pylint: disable=import-outside-toplevel
  import kernel_op_count  # pylint: disable=import-error,import-outside-toplevel

  def body(x, _):
    return jnp.sin(x) * x + 1.0, None  # sin, mul, add

  def dearer(x):
    return jax.lax.cond(x[0] > 0, lambda y: y * y * y, lambda y: -y, x)  # 2 muls or 1 neg

  def f(x):
    return dearer(jax.lax.scan(body, x, None, length=5)[0])

  counts = kernel_op_count.op_counts(jax.make_jaxpr(f)(jnp.ones(8)).jaxpr, rows=8)
  assert counts["arithmetic"] == 5 * 3 + 2 and counts["transcendental"] == 5

  def kernel(x_ref, o_ref):
    o_ref[...] = x_ref[...] * 2.0

  def launched(x):
    step = lambda _, y: pl.pallas_call(kernel, out_shape=y, interpret=True)(y)
    return jax.lax.fori_loop(0, 7, step, x)

  found = list(kernel_op_count.kernel_launches(jax.make_jaxpr(launched)(jnp.ones(4)).jaxpr))
  assert [(name, launches) for name, _, _, launches in found] == [("kernel", 7)]
  assert kernel_op_count.op_counts(found[0][1], rows=4)["arithmetic"] == 1
  assert kernel_op_count.op_counts(found[0][1], rows=4)["memory"] == 2  # a load, a store


def test_fused_gradient_device_lock_times_no_run_beside_a_first_call(tmp_path):
  """First calls hold the lock together; a timed run waits until every one has ended."""
  import threading  # pylint: disable=import-outside-toplevel
  import fused_gradient  # pylint: disable=import-error,import-outside-toplevel
  lock = str(tmp_path / "device.lock")
  entered = threading.Event()

  def timed_run():
    with fused_gradient._device_alone(lock):  # pylint: disable=protected-access
      entered.set()

  with fused_gradient._device_alone(lock, shared=True):  # pylint: disable=protected-access
    with fused_gradient._device_alone(lock, shared=True):  # pylint: disable=protected-access
      pass  # a second first call does not wait for the first
    runner = threading.Thread(target=timed_run)
    runner.start()
    assert not entered.wait(0.5)
  assert entered.wait(10.0)
  runner.join()


def test_kernel_times_sums_device_stream_events_by_name():
  """Only complete events on a device's stream threads count, summed by kernel name."""
  import kernel_times  # pylint: disable=import-error,import-outside-toplevel
  meta = lambda kind, pid, name, tid=None: dict(ph="M", name=kind, pid=pid, tid=tid,
                                                args=dict(name=name))
  kernel = lambda name, pid, tid, dur: dict(ph="X", name=name, pid=pid, tid=tid, dur=dur)
  trace = dict(traceEvents=[
      meta("process_name", 1, "/host:CPU"), meta("thread_name", 1, "python", 10),
      meta("process_name", 2, "/device:GPU:0"), meta("thread_name", 2, "Stream #13(Compute)", 20),
      meta("thread_name", 2, "XLA Ops", 21),
      kernel("rk4_vjp_kernel", 2, 20, 30.0), kernel("rk4_vjp_kernel", 2, 20, 50.0),
      kernel("replay_kernel", 2, 20, 120.0),
      kernel("rk4_vjp_kernel", 2, 21, 80.0),  # the same launch on a derived line
      kernel("rk4_vjp_kernel", 1, 10, 999.0),  # host side
      dict(ph="i", name="replay_kernel", pid=2, tid=20)])
  times = kernel_times.device_kernel_times(trace)
  assert times == {"rk4_vjp_kernel": (2, 80.0), "replay_kernel": (1, 120.0)}
  table = kernel_times.kernel_table(times, wall_s=0.0004, samples=2).splitlines()
  assert table[2].startswith("| replay_kernel | 1 | 0.5 | 0.12 | 120.0 | 60.0% | 30.0% |")
  assert table[3].startswith("| rk4_vjp_kernel | 2 | 1 | 0.08 | 40.0 | 40.0% | 20.0% |")
  assert "/device:GPU:0 / XLA Ops" in kernel_times.trace_names(trace)


def test_kernel_times_efficiency_is_arithmetic_per_us_over_the_checkpointing_forwards():
  import kernel_times  # pylint: disable=import-error,import-outside-toplevel
  kernels = {"kernel": dict(count=1, total_us=400.0),             # 100 per sample, 1 µs
             "controller_vjp_kernel": dict(count=4, total_us=80.0),  # 50 per sample, 20 µs
             "loop_add_fusion": dict(count=4, total_us=4.0)}      # no op count: left out
  op_rows = [dict(kernel="checkpointing forward", arithmetic_per_sample=100.0),
             dict(kernel="controller VJP", arithmetic_per_sample=50.0),
             dict(kernel="replay", arithmetic_per_sample=100.0)]  # not timed: left out
  rows = kernel_times.efficiency_rows(kernels, samples=4, op_rows=op_rows)
  assert [r["kernel"] for r in rows] == ["kernel", "controller_vjp_kernel"]
  assert rows[0]["efficiency"] == pytest.approx(1.0)
  assert rows[1]["efficiency"] == pytest.approx((50.0 / 20.0) / (100.0 / 100.0))
  table = kernel_times.efficiency_table(rows).splitlines()
  assert table[3] == "| controller_vjp_kernel | 20.00 | 16.7% | 50 | 33.3% | 2.50 |"


def test_kernel_lab_inputs_are_the_programs_replay_records():
  """The lab records the staged adjoint's launches in the program's order, and its
  segment buffers (XLA) equal the replay kernel's (Pallas' interpreter) where written."""
  import jax  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel
  import common  # pylint: disable=import-error,import-outside-toplevel
  import kernel_lab  # pylint: disable=import-error,import-outside-toplevel
  from asmc_jax.engines.fused import engine as fused, step as fused_step  # pylint: disable=import-outside-toplevel

  config = common.paper_config(horizon=8e-3)
  _, model, gains, columns = kernel_lab.batch_columns(8, "irb120")
  names = tuple(sorted(n for n in columns
                       if any(n.startswith(f) for f in fused_step.gain_fields(gains))))
  s = kernel_lab.settings(config, model, gains, 8, 1, 4, backend="interpret")
  launches = kernel_lab.recorded_launches(s, columns, names)
  assert [launch[0].__name__ for launch in launches] == [
      "replay_kernel", "finish_vjp_kernel", "rk4_vjp_kernel", "controller_vjp_kernel"]
  # The buffers are told apart by identity (states and record have one shape here).
  roles = {launch[0].__name__: launch[3] for launch in launches}
  assert roles["finish_vjp_kernel"][:4] == ["table", "states", "record", "k0"]
  assert roles["rk4_vjp_kernel"][:2] == ["table", "record"]
  assert roles["controller_vjp_kernel"][:3] == ["table", "states", "k0"]
  assert not {"start", "table", "k0", "states", "record"} & set(
      roles["controller_vjp_kernel"][4:])  # the cotangents
  replay = launches[0]
  table, k0, states, record = kernel_lab.segment_buffers(s, columns, replay)
  assert int(k0[0, 0]) == 4
  _, _, checkpoints = jax.jit(lambda c: fused._xla_forward_checkpointed(  # pylint: disable=protected-access
      s._replace(backend="xla"), c))(columns)
  start = fused._pad(checkpoints[-1], replay[1][1].shape[:1], 8)  # pylint: disable=protected-access
  kernel_states, kernel_record = fused._pallas_call(s, replay[0], [table, start, k0],  # pylint: disable=protected-access
                                                    replay[2])
  inputs = kernel_lab.concrete_inputs(launches[1][1], launches[1][3],
                                      (table, k0, states, record), jax.random.PRNGKey(0))
  assert inputs[1] is states and inputs[2] is record and inputs[4] is None
  num_rows = fused_step.num_state_rows(s.n, s.dtype)
  num_record = sum(count for _, count in fused._RECORD) * s.n  # pylint: disable=protected-access
  np.testing.assert_allclose(states[:4, :num_rows], kernel_states[:4, :num_rows], rtol=1e-6)
  np.testing.assert_allclose(record[:4, :num_record], kernel_record[:4, :num_record],
                             rtol=1e-5, atol=1e-6)
  assert np.abs(np.asarray(record[:4, :num_record])).max() > 1.0  # torques, not zeros

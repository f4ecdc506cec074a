"""Figures of sweeps, Monte-Carlo runs, tuning and the case study (``asmc_jax.viz.plotting``)."""

import numpy as np
import pytest
from matplotlib.collections import QuadMesh
from matplotlib.figure import Figure

import asmc_jax as aj
from asmc_jax.viz import plotting


def _series(num=40, n=6):
  t = np.linspace(0.0, 2.0, num)
  wave = np.sin(np.pi * t)[:, None] * np.ones(n)
  return aj.Series(t=t, q=wave, qd=wave, q_desired=wave, error=1e-3 * wave,
                   surface=wave, tau_c=wave, tau_a=0.5 * wave, psi_hat=np.abs(wave))


def test_shared_log_norm_spans_every_array_and_skips_bad_values():
  norm = plotting.shared_log_norm(np.array([1e-3, np.nan]), np.array([[0.0, 2e-1], [np.inf, 1e-2]]))
  assert norm.vmin == pytest.approx(1e-3) and norm.vmax == pytest.approx(2e-1)


def test_degradation_heatmap_draws_the_grid_and_a_contour():
  x, y = np.linspace(0.2, 1, 5), np.linspace(0.3, 1, 4)
  values = 1e-3 / np.outer(y, x) ** 2  # crosses 0.005 rad inside the grid
  fig = Figure()
  ax = fig.subplots()
  mesh = plotting.degradation_heatmap(ax, x, y, values, threshold=0.005)
  assert isinstance(mesh, QuadMesh)
  assert mesh.get_array().shape == (4, 5)
  assert len(ax.collections) >= 2  # the mesh and the contour at 0.005 rad


def test_degradation_heatmap_rejects_mismatched_values():
  ax = Figure().subplots()
  with pytest.raises(ValueError, match="expected"):
    plotting.degradation_heatmap(ax, np.arange(3), np.arange(2), np.ones((3, 2)))


def test_paired_heatmaps_share_one_colour_scale():
  x, y = np.linspace(0.2, 1, 3), np.linspace(0.2, 1, 3)
  fig = plotting.paired_heatmaps_figure(
      x, y, {"SMC": np.full((3, 3), 1e-1), "ASMC": np.full((3, 3), 1e-3)}, "t", "x", "y")
  meshes = [c for ax in fig.axes[:2] for c in ax.collections if isinstance(c, QuadMesh)]
  assert len(meshes) == 2
  assert meshes[0].norm.vmin == meshes[1].norm.vmin == pytest.approx(1e-3)
  assert meshes[0].norm.vmax == meshes[1].norm.vmax == pytest.approx(1e-1)


def test_exceedance_share_counts_diverged_samples_as_exceeding():
  errors = np.array([[0.001, 0.01], [0.002, np.nan], [0.01, 0.001], [np.inf, 0.001]])
  np.testing.assert_allclose(plotting.exceedance_share(errors, 0.005), [0.5, 0.5])


def test_error_cdf_ends_at_the_share_of_finite_samples():
  ax = Figure().subplots()
  plotting.error_cdf(ax, {"SMC": np.array([1e-3, 2e-3, np.inf, 4e-3])})
  line = ax.lines[0]
  assert line.get_ydata()[-1] == pytest.approx(0.75)
  np.testing.assert_allclose(line.get_xdata(), [1e-3, 2e-3, 4e-3])


def test_distribution_and_failure_figures_build():
  rng = np.random.default_rng(0)
  errors = {"SMC": 10 ** rng.uniform(-3, -1, (50, 6)), "ASMC": 10 ** rng.uniform(-4, -2, (50, 6))}
  for fig in (plotting.error_distribution_figure(errors, "t"),
              plotting.joint_failure_figure(errors, "t"),
              plotting.psi_hat_growth_figure(rng.uniform(0, 50, (50, 6)), np.arange(10.0),
                                             rng.uniform(0, 50, (3, 10, 6)), "t")):
    assert isinstance(fig, Figure)
    fig.canvas.draw()


def test_joint_failure_bars_are_percentages():
  errors = np.array([[0.01, 0.0], [0.01, 0.0], [0.0, 0.0], [0.0, 0.0]])
  fig = plotting.joint_failure_figure({"SMC": errors}, "t", threshold=0.005)
  heights = [p.get_height() for p in fig.axes[0].patches]
  np.testing.assert_allclose(heights, [50.0, 0.0])


def test_tuning_figures_build():
  gains = {"paper": aj.asmc_gains(), "tuned": aj.asmc_gains(alpha=12.0, delta=500.0)}
  fig = plotting.gains_comparison_figure(gains, "gains")
  assert len(fig.axes) == 4
  fig = plotting.loss_curve_figure({"train": np.geomspace(1, 0.1, 10),
                                    "held out": (np.array([0, 5, 9]), np.array([1.0, 0.5, 0.2]))})
  assert [len(line.get_xdata()) for line in fig.axes[0].lines] == [10, 3]
  from asmc_jax import tuning  # pylint: disable=import-outside-toplevel
  Record = lambda step, loss, val_loss, accepted: tuning.StepRecord(
      step, loss, val_loss, accepted, 1.0, 0.1, 0.01, 0.0, 0.4)
  history = [Record(1, 2.0, 1.5, True), Record(2, 1.5, None, False), Record(3, 1.0, 0.8, True)]
  fig = plotting.tuning_history_figure(history, initial_val_loss=2.5)
  ax = fig.axes[0]
  assert [list(line.get_xdata()) for line in ax.lines[:2]] == [[1, 2, 3], [0, 1, 3]]
  assert len(ax.lines) == 3 and ax.get_yscale() == "log"  # the rejected step 2 is a red line


def test_sweep_curves_take_per_joint_values():
  fig = plotting.sweep_curves_figure(np.arange(4.0), {"SMC": np.ones((4, 6)), "ASMC": np.ones(4)},
                                     "t", "onset [s]")
  assert len(fig.axes[0].lines) == 6 + 1 + 1 + 1  # joints, SMC max, ASMC, threshold


def test_paper_figures_are_figs_2_to_11():
  labels = tuple((case, c) for c in ("SMC", "ASMC") for case in ("normal", "case1", "case2"))
  one = _series()
  batched = aj.Series(*(np.stack([leaf] * len(labels)) for leaf in one))
  figures = plotting.paper_figures(labels, batched)
  numbers = sorted(int(name[3:5]) for name in figures)
  assert numbers == list(range(2, 12))
  assert all(isinstance(f, Figure) for f in figures.values())


def test_error_scatter_marks_diverged_samples_at_the_top():
  fig = plotting.error_scatter_figure(np.array([0.3, 0.5, 0.9]),
                                      {"SMC": np.array([1e-2, np.inf, 1e-3])}, "t", "x")
  ax = fig.axes[0]
  drawn, diverged = ax.collections
  assert len(drawn.get_offsets()) == 2 and len(diverged.get_offsets()) == 1
  assert diverged.get_offsets()[0][1] > 1e-2


def test_save_png_draws_the_same_pixels_as_savefig(tmp_path):
  from PIL import Image  # pylint: disable=import-outside-toplevel

  plotting.warm_up()
  fig = plotting.errors_figure({"SMC": _series(), "ASMC": _series()}, "errors")
  plotting.save_png(fig, tmp_path / "fast.png", dpi=60)
  fig.savefig(tmp_path / "default.png", dpi=60)
  fast, default = (np.asarray(Image.open(tmp_path / f"{n}.png").convert("RGB"))
                   for n in ("fast", "default"))
  assert fast.shape == (450, 660, 3)
  np.testing.assert_array_equal(fast, default)


def test_heatmaps_take_dataarrays_and_label_them_from_their_attributes():
  import xarray as xr  # pylint: disable=import-outside-toplevel
  phi = np.linspace(0.1, 1.0, 4)
  values = np.outer(1.0 / phi, 1.0 / phi)[None] * np.array([1e-3, 4e-3])[:, None, None]
  attrs = lambda name: {"long_name": name, "units": "1"}
  data = xr.DataArray(
      values, dims=("controller", "phi_j", "phi_i"),
      coords={"controller": ["SMC", "ASMC"], "phi_j": ("phi_j", phi, attrs("phi_j")),
              "phi_i": ("phi_i", phi, attrs("phi_i"))},
      attrs={"long_name": "max |e|", "units": "rad"})
  fig = plotting.dataarray_heatmaps_figure(data, "test")
  axes = fig.axes
  assert [ax.get_title() for ax in axes[:2]] == ["SMC", "ASMC"]
  assert axes[0].get_xlabel() == "phi_i [1]" and axes[0].get_ylabel() == "phi_j [1]"
  assert axes[-1].get_ylabel() == "max |e| [rad]"  # the colour bar
  import matplotlib.figure  # pylint: disable=import-outside-toplevel
  ax = matplotlib.figure.Figure().subplots()
  mesh = plotting.dataarray_heatmap(ax, data.sel(controller="ASMC"))
  np.testing.assert_allclose(mesh.get_array().reshape(4, 4), values[1])
  with pytest.raises(ValueError, match="2-D DataArray"):
    plotting.dataarray_heatmap(ax, data)


def test_paper_figures_of_seven_joints_name_the_arm_and_its_joints():
  labels = tuple((case, c) for c in ("SMC", "ASMC") for case in ("normal", "case1", "case2"))
  one = _series(n=7)
  batched = aj.Series(*(np.stack([leaf] * len(labels)) for leaf in one))
  names = tuple(f"arm_joint{j + 1}" for j in range(7))
  figures = plotting.paper_figures(labels, batched, robot_name="arm", joint_names=names)
  errors = figures["fig09_case2_errors"]
  shown = [ax for ax in errors.axes if ax.get_visible()]
  assert [ax.get_title() for ax in shown] == list(names)  # 7 of the 4 x 2 panels
  assert [ax.get_xlabel() for ax in shown[-2:]] == ["time [s]"] * 2
  assert errors.get_size_inches()[1] == pytest.approx(4 * plotting.ROW_HEIGHT)
  assert errors._suptitle.get_text() == ("Fig. 9 on arm: tracking errors, case 2: 50% loss in "
                                         "actuators 1, 4, 5, 6, 7 and 20% in 2, 3")
  legend = plotting.adaptive_gains_figure(one, "psi", joint_names=names).axes[0].get_legend()
  assert [t.get_text() for t in legend.get_texts()] == list(names)
  # The paper's six joints: three full rows, no panel titles.
  six = plotting.errors_figure({"SMC": _series()}, "e")
  assert len(six.axes) == 6 and all(ax.get_visible() and not ax.get_title() for ax in six.axes)

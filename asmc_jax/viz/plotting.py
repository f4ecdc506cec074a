"""Figures shared by the CLI and the notebooks (matplotlib, no pyplot state).

Time-series figures take ``Series`` of single rollouts (leaves (T, n)) as
returned by ``simulate`` and indexed per rollout.
"""

from typing import Mapping, Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter

from asmc_jax.model import paper

JOINT_LABELS = tuple(f"joint {i}" for i in range(1, 7))
CONTROLLER_STYLES = {"SMC": dict(color="tab:blue"), "ASMC": dict(color="tab:red")}
ROW_HEIGHT = 2.5  # [in] per row of two joint panels (7.5 in for the paper's six joints)


def joint_labels(num_joints: int, joint_names=None) -> tuple[str, ...]:
  """Legend labels of n joints: ``joint_names`` if given, else "joint 1", "joint 2", ..."""
  if joint_names is None:
    return tuple(f"joint {i + 1}" for i in range(num_joints))
  if len(joint_names) != num_joints:
    raise ValueError(f"{len(joint_names)} joint names are not allowed for {num_joints} joints")
  return tuple(joint_names)


def _grid(num_joints: int, title: str, figsize=None, joint_names=None):
  """Two columns of ceil(n / 2) rows, one panel per joint (titled by ``joint_names``).

  An odd n leaves the last panel out; the last panel of each column gets the
  time axis. Returns the figure and the n joint axes.
  """
  # Fixed margins rather than layout="constrained": the solver measures every tick
  # label of every panel and is half the cost of writing the paper's figures.
  rows = int(np.ceil(num_joints / 2))
  figsize = figsize or (11, ROW_HEIGHT * max(rows, 1))
  fig = Figure(figsize=figsize)
  margin = round(0.525 / figsize[1], 6)  # 0.525 in for the title and the time axis
  fig.subplots_adjust(left=0.08, right=0.985, bottom=margin, top=round(1 - margin, 6),
                      hspace=0.35 if joint_names else 0.22, wspace=0.25)
  axes = fig.subplots(rows, 2, sharex=True, squeeze=False).ravel()
  fig.suptitle(title)
  for ax in axes[num_joints:]:
    ax.set_visible(False)
  axes = axes[:num_joints]
  for ax in axes[-2:]:
    ax.set_xlabel("time [s]")
    ax.xaxis.set_tick_params(labelbottom=True)
  if joint_names is not None:
    for ax, name in zip(axes, joint_labels(num_joints, joint_names)):
      ax.set_title(name, fontsize="small", pad=3)
  return fig, axes


def warm_up() -> None:
  """Loads the fonts, the mathtext parser and the Agg renderer (once per process).

  About half a second that the first figure would otherwise pay; ``asmc paper``
  spends it in a thread while JAX compiles the simulation.
  """
  fig = Figure(figsize=(2, 2))
  ax = fig.subplots()
  ax.plot([0.0, 1.0], [0.0, 1.0], label=r"$q$ SMC")
  ax.set_ylabel(r"$\hat\psi$ [rad/s$^2$] $e_1$ $\tau_1$ $\varphi$")
  ax.set_yscale("log")
  ax.legend()
  FigureCanvasAgg(fig).draw()


def save_png(fig: Figure, path, dpi: int = 100) -> None:
  """Writes ``fig`` as PNG (the Agg renderer) with fast (level 1) compression.

  Level 1 writes the paper's figures in about two thirds of the time of
  level 6 (Pillow's default), for files about 6% larger.
  """
  fig.savefig(path, dpi=dpi, format="png", pil_kwargs={"compress_level": 1})


def _style(name: str, index: int) -> dict:
  return CONTROLLER_STYLES.get(name, dict(color=f"C{index}"))


def responses_figure(series_by_controller: Mapping[str, object], title: str,
                     joint_names=None) -> Figure:
  """References q_d and responses q per joint (the paper's Figs. 2, 4, 8).

  ``joint_names`` (n,) title the panels (none by default).
  """
  first = next(iter(series_by_controller.values()))
  n = np.shape(first.q)[-1]
  fig, axes = _grid(n, title, joint_names=joint_names)
  t = np.asarray(first.t)
  for j, ax in enumerate(axes[:n]):
    ax.plot(t, np.asarray(first.q_desired)[:, j], "k--", lw=1.2, label="reference $q_d$")
    for i, (name, series) in enumerate(series_by_controller.items()):
      ax.plot(t, np.asarray(series.q)[:, j], lw=1.0, label=f"$q$ {name}", **_style(name, i))
    ax.set_ylabel(f"$q_{j + 1}$ [rad]")
    ax.grid(alpha=0.3)
  axes[0].legend(loc="upper right", fontsize="small")
  return fig


def errors_figure(series_by_controller: Mapping[str, object], title: str,
                  band: float = paper.TRACKING_BAND, joint_names=None) -> Figure:
  """Tracking errors e = q_d - q per joint (the paper's Figs. 3, 5, 9).

  The y range is the band of the paper's claims (+-5 ``band``) unless an
  error leaves it; a dotted line marks +-``band``. ``joint_names`` (n,)
  title the panels.
  """
  first = next(iter(series_by_controller.values()))
  n = np.shape(first.q)[-1]
  fig, axes = _grid(n, title, joint_names=joint_names)
  t = np.asarray(first.t)
  late = t >= 0.5
  for j, ax in enumerate(axes[:n]):
    peak = band
    for i, (name, series) in enumerate(series_by_controller.items()):
      e = np.asarray(series.error)[:, j]
      ax.plot(t, e, lw=0.9, label=f"$e$ {name}", **_style(name, i))
      if late.any():
        peak = max(peak, float(np.nanmax(np.abs(e[late]))))
    for sign in (-1, 1):
      ax.axhline(sign * band, color="0.4", ls=":", lw=0.8)
    ax.set_ylim(-1.15 * peak, 1.15 * peak)
    ax.set_ylabel(f"$e_{j + 1}$ [rad]")
    ax.grid(alpha=0.3)
  axes[0].legend(loc="upper right", fontsize="small")
  return fig


def torques_figure(series, title: str, joint_names=None) -> Figure:
  """Control torque tau_c and actuator torque tau_a per joint (Figs. 6, 7, 10, 11).

  ``joint_names`` (n,) title the panels.
  """
  n = np.shape(series.q)[-1]
  fig, axes = _grid(n, title, joint_names=joint_names)
  t = np.asarray(series.t)
  for j, ax in enumerate(axes[:n]):
    ax.plot(t, np.asarray(series.tau_c)[:, j], lw=1.0, color="tab:green",
            label=r"control $\tau_c$")
    ax.plot(t, np.asarray(series.tau_a)[:, j], lw=1.0, ls="--", color="tab:purple",
            label=r"actuator $\tau_a$")
    ax.set_ylabel(rf"$\tau_{j + 1}$ [N m]")
    ax.grid(alpha=0.3)
  axes[0].legend(loc="upper right", fontsize="small")
  return fig


def adaptive_gains_figure(series, title: str, joint_names=None) -> Figure:
  """Adaptive switching gains psi_hat per joint, eq. (11); the legend names the joints."""
  n = np.shape(series.q)[-1]
  labels = joint_labels(n, joint_names)
  fig = Figure(figsize=(7, 4))
  fig.subplots_adjust(left=0.1, right=0.98, bottom=0.12, top=0.92)  # see _grid
  ax = fig.subplots()
  t = np.asarray(series.t)
  for j in range(n):
    ax.plot(t, np.asarray(series.psi_hat)[:, j], lw=1.0, label=labels[j])
  ax.set_xlabel("time [s]")
  ax.set_ylabel(r"$\hat\psi$ [rad/s$^2$]")
  ax.set_title(title)
  ax.grid(alpha=0.3)
  ax.legend(fontsize="small", ncol=2)
  return fig


def max_error_bars_figure(table: Sequence[Mapping], title: str) -> Figure:
  """Bar chart of per-joint max |e| (t >= transient) for each case and controller.

  Args:
    table: rows with keys ``case``, ``controller`` and ``max_abs_error`` (n,).
    title: figure title.
  """
  cases = list(dict.fromkeys(row["case"] for row in table))
  controllers = list(dict.fromkeys(row["controller"] for row in table))
  fig = Figure(figsize=(11, 3.6))
  fig.subplots_adjust(left=0.09, right=0.99, bottom=0.15, top=0.84, wspace=0.27)  # see _grid
  axes = fig.subplots(1, len(cases), squeeze=False)[0]
  for ax, case in zip(axes, cases):
    rows = [r for r in table if r["case"] == case]
    n = len(rows[0]["max_abs_error"])
    width = 0.8 / len(controllers)
    for i, name in enumerate(controllers):
      row = next(r for r in rows if r["controller"] == name)
      ax.bar(np.arange(n) + i * width, row["max_abs_error"], width, label=name,
             **_style(name, i))
    ax.axhline(paper.TRACKING_BAND, color="0.3", ls=":", lw=1)
    ax.set_yscale("log")
    ax.set_xticks(np.arange(n) + 0.4 - width / 2, [str(j + 1) for j in range(n)])
    ax.set_xlabel("joint")
    ax.set_title(case)
    ax.grid(alpha=0.3, axis="y")
  axes[0].set_ylabel("max |e| for t ≥ 1 s [rad]")
  axes[0].legend(fontsize="small")
  fig.suptitle(title)
  return fig


# Sweeps, Monte-Carlo, tuning and the case study as a whole. Arrays are NumPy
# (or anything ``np.asarray`` takes); a non-finite value is a diverged rollout.

TRACKING_BAND = paper.TRACKING_BAND
GAIN_LABELS = {"alpha": r"$\alpha$ [1/s]", "boundary": "boundary $a$ [rad/s]",
               "psi0": r"$k$ / $\hat\psi(0)$ [rad/s$^2$]", "delta": r"$\delta$",
               "psi_max": r"bound $\psi_{max}$ [rad/s$^2$]"}


def _finite_positive(*arrays) -> np.ndarray:
  values = np.concatenate([np.ravel(np.asarray(a, float)) for a in arrays])
  return values[np.isfinite(values) & (values > 0)]


def shared_log_norm(*arrays) -> LogNorm:
  """One logarithmic colour scale over the positive finite values of all ``arrays``."""
  values = _finite_positive(*arrays)
  if values.size == 0:
    return LogNorm(1e-4, 1.0)
  low, high = float(values.min()), float(values.max())
  if high <= low * 1.01:
    low, high = low / 2, high * 2
  return LogNorm(low, high)


def _colormap(name):
  cmap = colormaps[name] if isinstance(name, str) else name
  return cmap.with_extremes(bad="0.6")


def degradation_heatmap(ax, x, y, values, norm=None, threshold=TRACKING_BAND,
                        cmap: str = "viridis", xlabel: str = "", ylabel: str = "",
                        title: str = ""):
  """Heatmap of a metric over a grid of two swept quantities, on ``ax``.

  Args:
    ax: matplotlib Axes.
    x: (nx,) values along the horizontal axis (e.g. phi_i).
    y: (ny,) values along the vertical axis (e.g. phi_j).
    values: (ny, nx) the metric, e.g. max |e| over the joints [rad]; NaN or inf
      (a diverged rollout) is drawn grey.
    norm: colour normalisation; a log scale over ``values`` if None.
    threshold: level of a white contour line (the paper's 0.005 rad); None
      for none.
    cmap, xlabel, ylabel, title: as in matplotlib.

  Returns:
    the QuadMesh, for a colour bar.
  """
  x, y = np.asarray(x, float), np.asarray(y, float)
  values = np.asarray(values, float)
  if values.shape != (y.size, x.size):
    raise ValueError(f"values has shape {values.shape}; expected (len(y), len(x)) = "
                     f"{(y.size, x.size)}")
  norm = shared_log_norm(values) if norm is None else norm
  bad = ~np.isfinite(values)
  shown = np.ma.masked_where(bad | (values <= 0), values)
  mesh = ax.pcolormesh(x, y, shown, norm=norm, cmap=_colormap(cmap), shading="nearest")
  finite = values[np.isfinite(values)]
  if (threshold is not None and x.size > 1 and y.size > 1 and finite.size
      and finite.min() < threshold < finite.max()):
    filled = np.where(bad, finite.max(), values)
    lines = ax.contour(x, y, filled, levels=[threshold], colors="white", linewidths=1.6)
    ax.clabel(lines, fmt={threshold: f"{threshold:g} rad"}, fontsize="small")
  ax.set_xlabel(xlabel)
  ax.set_ylabel(ylabel)
  ax.set_title(title)
  return mesh


def paired_heatmaps_figure(x, y, values_by_controller: Mapping[str, object], title: str,
                           xlabel: str, ylabel: str, colorbar_label: str = "max |e| [rad]",
                           threshold=TRACKING_BAND, figsize=None) -> Figure:
  """Heatmaps of one metric side by side, one per controller, on one log colour scale.

  Args:
    x: (nx,) horizontal grid; y: (ny,) vertical grid.
    values_by_controller: name -> (ny, nx) metric.
    title, xlabel, ylabel, colorbar_label: labels.
    threshold: contour level drawn on each panel (None for none).
    figsize: default 4.3 in per panel.

  Returns:
    the Figure.
  """
  names = list(values_by_controller)
  figsize = figsize or (4.3 * len(names) + 1.0, 3.8)
  fig = Figure(figsize=figsize, layout="constrained")
  axes = fig.subplots(1, len(names), sharey=True, squeeze=False)[0]
  norm = shared_log_norm(*values_by_controller.values())
  mesh = None
  for ax, name in zip(axes, names):
    mesh = degradation_heatmap(ax, x, y, values_by_controller[name], norm=norm,
                               threshold=threshold, xlabel=xlabel, title=name)
  axes[0].set_ylabel(ylabel)
  fig.colorbar(mesh, ax=list(axes), label=colorbar_label)
  fig.suptitle(title)
  return fig


def _coord_label(coord) -> str:
  """``long_name [units]`` of an xarray coordinate (its name if it has no attributes)."""
  name = coord.attrs.get("long_name", coord.name)
  units = coord.attrs.get("units")
  return f"{name} [{units}]" if units else str(name)


def dataarray_heatmap(ax, data, **kwargs):
  """``degradation_heatmap`` of a 2-D ``xarray.DataArray`` (e.g. a slice of a sweep store).

  Its dims are (y, x); the axes are labelled from the coordinates' ``long_name``
  and ``units`` (``kwargs`` override any argument of ``degradation_heatmap``).
  """
  if data.ndim != 2:
    raise ValueError(f"dataarray_heatmap needs a 2-D DataArray; got dims {data.dims}: "
                     "select or reduce the other dims first (e.g. .max('joint'))")
  y_dim, x_dim = data.dims
  kwargs.setdefault("xlabel", _coord_label(data[x_dim]))
  kwargs.setdefault("ylabel", _coord_label(data[y_dim]))
  return degradation_heatmap(ax, data[x_dim].values, data[y_dim].values, data.values,
                             **kwargs)


def dataarray_heatmaps_figure(data, title: str, by: str = "controller",
                              **kwargs) -> Figure:
  """``paired_heatmaps_figure`` of a 3-D ``xarray.DataArray``, one panel per value of ``by``.

  The other two dims are (y, x), labelled from their coordinates; the colour
  bar from the variable's ``long_name`` and ``units``.
  """
  if data.ndim != 3 or by not in data.dims:
    raise ValueError(f"dataarray_heatmaps_figure needs a 3-D DataArray with a {by!r} dim; "
                     f"got dims {data.dims}")
  data = data.transpose(by, ...)
  y_dim, x_dim = data.dims[1:]
  panels = {str(value): data.sel({by: value}).values for value in data[by].values}
  kwargs.setdefault("colorbar_label", _coord_label(data))
  return paired_heatmaps_figure(data[x_dim].values, data[y_dim].values, panels, title,
                                xlabel=_coord_label(data[x_dim]),
                                ylabel=_coord_label(data[y_dim]), **kwargs)


def sweep_curves_figure(x, curves: Mapping[str, object], title: str, xlabel: str,
                        ylabel: str = "max |e| [rad]", threshold=TRACKING_BAND,
                        log_y: bool = True) -> Figure:
  """A metric against one swept quantity, one line per controller.

  Args:
    x: (nx,) the swept values (e.g. the fault onset time).
    curves: name -> (nx,) metric, or (nx, n) per joint (drawn thin, with
      their max over joints thick).
    threshold: a dotted horizontal line (None for none).
  """
  fig = Figure(figsize=(6.5, 3.8), layout="constrained")
  ax = fig.subplots()
  x = np.asarray(x, float)
  for i, (name, values) in enumerate(curves.items()):
    values = np.asarray(values, float)
    style = _style(name, i)
    if values.ndim == 2:
      ax.plot(x, values, lw=0.6, alpha=0.35, color=style["color"])
      values = values.max(axis=1)
    ax.plot(x, values, lw=2.0, marker="o", ms=3, label=name, **style)
  if threshold is not None:
    ax.axhline(threshold, color="0.3", ls=":", lw=1)
  if log_y:
    ax.set_yscale("log")
  ax.set_xlabel(xlabel)
  ax.set_ylabel(ylabel)
  ax.set_title(title)
  ax.grid(alpha=0.3, which="both")
  ax.legend(fontsize="small")
  return fig


def error_cdf(ax, values_by_controller: Mapping[str, object], threshold=TRACKING_BAND,
              xlabel: str = "max |e| over the joints [rad]") -> None:
  """Empirical CDFs (log x) of one value per sample, one curve per controller.

  Non-finite values (diverged rollouts) count in the sample size but are not
  drawn, so such a curve ends below 1.
  """
  for i, (name, values) in enumerate(values_by_controller.items()):
    values = np.ravel(np.asarray(values, float))
    finite = np.sort(values[np.isfinite(values)])
    share = np.arange(1, finite.size + 1) / max(values.size, 1)
    ax.step(finite, share, where="post", lw=1.8, label=f"{name} (n={values.size})",
            **_style(name, i))
  if threshold is not None:
    ax.axvline(threshold, color="0.3", ls=":", lw=1)
  ax.set_xscale("log")
  ax.set_ylim(0, 1.02)
  ax.set_xlabel(xlabel)
  ax.set_ylabel("share of samples")
  ax.grid(alpha=0.3, which="both")
  ax.legend(fontsize="small", loc="lower right")


def _log10_formatter():
  return FuncFormatter(lambda v, _: f"$10^{{{v:g}}}$")


def joint_violins(ax, values_by_controller: Mapping[str, object], threshold=TRACKING_BAND,
                  ylabel: str = "max |e| [rad]") -> None:
  """Violins (log y) of a per-joint value, controllers side by side at each joint.

  Args:
    values_by_controller: name -> (S, n) per-sample, per-joint values; only
      finite positive values are drawn.
  """
  names = list(values_by_controller)
  width = 0.8 / len(names)
  n = np.shape(next(iter(values_by_controller.values())))[-1]
  for i, name in enumerate(names):
    values = np.asarray(values_by_controller[name], float)
    data, positions = [], []
    for j in range(n):
      column = values[:, j]
      column = column[np.isfinite(column) & (column > 0)]
      if column.size:
        data.append(np.log10(column))
        positions.append(j + (i - (len(names) - 1) / 2) * width)
    if not data:
      continue
    parts = ax.violinplot(data, positions=positions, widths=width * 0.95,
                          showmedians=True, showextrema=False)
    color = _style(name, i)["color"]
    for body in parts["bodies"]:
      body.set_facecolor(color)
      body.set_alpha(0.5)
    parts["cmedians"].set_color(color)
    ax.plot([], [], color=color, lw=6, alpha=0.5, label=name)
  if threshold is not None:
    ax.axhline(np.log10(threshold), color="0.3", ls=":", lw=1)
  ax.yaxis.set_major_formatter(_log10_formatter())
  ax.set_xticks(np.arange(n), [str(j + 1) for j in range(n)])
  ax.set_xlabel("joint")
  ax.set_ylabel(ylabel)
  ax.grid(alpha=0.3, axis="y")
  ax.legend(fontsize="small")


def error_distribution_figure(errors_by_controller: Mapping[str, object], title: str,
                              threshold=TRACKING_BAND) -> Figure:
  """CDF of the worst joint's max |e| and per-joint violins, per controller.

  Args:
    errors_by_controller: name -> (S, n) max |e| per sample and joint [rad];
      NaN or inf for a diverged sample.
  """
  fig = Figure(figsize=(12, 4), layout="constrained")
  left, right = fig.subplots(1, 2, width_ratios=(1, 1.4))
  worst = {name: np.asarray(v, float).max(axis=-1) for name, v in errors_by_controller.items()}
  error_cdf(left, worst, threshold)
  left.set_title("CDF of the worst joint")
  joint_violins(right, errors_by_controller, threshold)
  right.set_title("per joint")
  fig.suptitle(title)
  return fig


def exceedance_share(errors, threshold=TRACKING_BAND) -> np.ndarray:
  """(n,) share of samples whose max |e| on each joint exceeds ``threshold``.

  Args:
    errors: (S, n) max |e| per sample and joint; a non-finite value counts
      as exceeding.
  """
  errors = np.asarray(errors, float)
  return np.mean(~(errors <= threshold), axis=0)


def joint_failure_figure(errors_by_controller: Mapping[str, object], title: str,
                         threshold=TRACKING_BAND) -> Figure:
  """Bars of the share of samples in which each joint exceeds ``threshold``."""
  fig = Figure(figsize=(6.5, 3.6), layout="constrained")
  ax = fig.subplots()
  names = list(errors_by_controller)
  width = 0.8 / len(names)
  for i, name in enumerate(names):
    share = exceedance_share(errors_by_controller[name], threshold)
    x = np.arange(share.size) + (i - (len(names) - 1) / 2) * width
    ax.bar(x, 100 * share, width, label=name, **_style(name, i))
  n = np.shape(next(iter(errors_by_controller.values())))[-1]
  ax.set_xticks(np.arange(n), [str(j + 1) for j in range(n)])
  ax.set_xlabel("joint")
  ax.set_ylabel(f"samples with max |e| > {threshold:g} rad [%]")
  ax.set_ylim(0, 100)
  ax.set_title(title)
  ax.grid(alpha=0.3, axis="y")
  ax.legend(fontsize="small")
  return fig


def psi_hat_growth_figure(final_psi_hat, t, psi_hat_series, title: str) -> Figure:
  """Final adaptive gains over many rollouts, and psi_hat(t) of a few.

  Args:
    final_psi_hat: (S, n) psi_hat at the end of each rollout, eq. (11).
    t: (T,) sample times of ``psi_hat_series``.
    psi_hat_series: (k, T, n) psi_hat(t) of k rollouts.
  """
  final_psi_hat = np.asarray(final_psi_hat, float)
  series = np.asarray(psi_hat_series, float)
  n = final_psi_hat.shape[-1]
  fig = Figure(figsize=(12, 4), layout="constrained")
  left, right = fig.subplots(1, 2)
  data = [c[np.isfinite(c)] for c in final_psi_hat.T]
  parts = left.violinplot([d if d.size else [np.nan] for d in data],
                          positions=np.arange(n), showmedians=True, showextrema=True)
  for j, body in enumerate(parts["bodies"]):
    body.set_facecolor(f"C{j}")
    body.set_alpha(0.5)
  for key in ("cmins", "cmaxes", "cbars", "cmedians"):
    parts[key].set_color("0.3")
  left.set_xticks(np.arange(n), [str(j + 1) for j in range(n)])
  left.set_xlabel("joint")
  left.set_ylabel(r"final $\hat\psi$ [rad/s$^2$]")
  left.set_title(f"end of the horizon, {final_psi_hat.shape[0]} rollouts")
  left.grid(alpha=0.3, axis="y")
  t = np.asarray(t, float)
  for j in range(n):
    for k in range(series.shape[0]):
      right.plot(t, series[k, :, j], color=f"C{j}", lw=0.9, alpha=0.7,
                 label=joint_labels(n)[j] if k == 0 else None)
  right.set_xlabel("time [s]")
  right.set_ylabel(r"$\hat\psi$ [rad/s$^2$]")
  right.set_title(rf"$\hat\psi(t)$ of {series.shape[0]} rollouts")
  right.grid(alpha=0.3)
  right.legend(fontsize="small", ncol=2)
  fig.suptitle(title)
  return fig


def loss_curve_figure(losses: Mapping[str, object], title: str = "tuning loss",
                      log_y: bool = True) -> Figure:
  """Loss against optimisation step, one line per named curve (e.g. train, held out).

  Args:
    losses: name -> (steps,) values, or (steps_x, values) pairs for curves
      evaluated every few steps.
  """
  fig = Figure(figsize=(6.5, 3.8), layout="constrained")
  ax = fig.subplots()
  for i, (name, values) in enumerate(losses.items()):
    if isinstance(values, tuple) and len(values) == 2:
      steps, values = np.asarray(values[0]), np.asarray(values[1], float)
    else:
      values = np.asarray(values, float)
      steps = np.arange(values.size)
    ax.plot(steps, values, lw=1.5, marker="o" if values.size < 40 else None, ms=3,
            color=f"C{i}", label=name)
  if log_y:
    ax.set_yscale("log")
  ax.set_xlabel("step")
  ax.set_ylabel("loss")
  ax.set_title(title)
  ax.grid(alpha=0.3, which="both")
  ax.legend(fontsize="small")
  return fig


def tuning_history_figure(history: Sequence, initial_val_loss=None,
                          title: str = "tuning loss") -> Figure:
  """``loss_curve_figure`` of a tuning run: the training loss before each step, the
  validation loss after it (from step 0 with ``initial_val_loss``), rejected steps
  as red lines; a log scale unless a loss is <= 0.

  Args:
    history: ``tuning.StepRecord``s (``step``, ``loss``, ``val_loss``, ``accepted``).
  """
  val = [(r.step, r.val_loss) for r in history if r.val_loss is not None]
  if initial_val_loss is not None:
    val.insert(0, (0, initial_val_loss))
  curves = {"training (before the step)": ([r.step for r in history],
                                           [r.loss for r in history])}
  if val:
    curves["validation (after the step)"] = tuple(zip(*val))
  positive = all(r.loss > 0 for r in history) and all(v > 0 for _, v in val)
  fig = loss_curve_figure(curves, title, log_y=positive)
  ax = fig.axes[0]
  for r in history:
    if not r.accepted:
      ax.axvline(r.step, color="tab:red", alpha=0.3, lw=0.8)
  ax.set_xlabel("optimisation step")
  ax.set_ylabel("loss (risk of normalised costs)")
  return fig


def gains_comparison_figure(gains_by_name: Mapping[str, object], title: str,
                            fields=("alpha", "boundary", "psi0", "delta")) -> Figure:
  """Grouped bars of gain sets per joint, one panel per ``Gains`` field.

  Args:
    gains_by_name: name -> ``Gains`` (each leaf (n,)).
    fields: which ``Gains`` fields to draw.
  """
  fig = Figure(figsize=(3.2 * len(fields), 3.4), layout="constrained")
  axes = fig.subplots(1, len(fields), squeeze=False)[0]
  names = list(gains_by_name)
  width = 0.8 / len(names)
  for ax, field in zip(axes, fields):
    for i, name in enumerate(names):
      value = np.asarray(getattr(gains_by_name[name], field), float)
      x = np.arange(value.size) + (i - (len(names) - 1) / 2) * width
      ax.bar(x, value, width, color=f"C{i}", label=name)
    n = np.size(getattr(gains_by_name[names[0]], field))
    ax.set_xticks(np.arange(n), [str(j + 1) for j in range(n)])
    ax.set_xlabel("joint")
    ax.set_title(GAIN_LABELS.get(field, field))
    ax.grid(alpha=0.3, axis="y")
  axes[0].legend(fontsize="small")
  fig.suptitle(title)
  return fig


PAPER_FIGURES = paper.CASE_FIGURES
CASE_TITLES = paper.CASE_TITLES


def paper_figures(labels, series, robot_name=None, joint_names=None) -> dict[str, Figure]:
  """The paper's Figs. 2-11 from the six rollouts of the case study.

  Args:
    labels: (case, controller) of each batch entry, as in
      ``case_study.CaseStudy.labels``.
    series: batched ``Series`` (leading axis len(labels)).
    robot_name: for an arm other than the paper's: "Fig. 8 on <name>" in
      the titles, whose fault cases name the actuators of ``paper.case_phi``.
    joint_names: (n,) titles of the joint panels (none by default).

  Returns:
    file stem -> Figure, in the paper's order (e.g. ``"fig02_normal_responses"``).
  """
  index = {label: i for i, label in enumerate(labels)}
  pick = lambda i: type(series)(*(np.asarray(leaf)[i] for leaf in series))
  n = np.shape(series.q)[-1]
  on = "" if robot_name is None else f" on {robot_name}"
  figures = {}
  for case, (f_resp, f_err, f_smc, f_asmc) in PAPER_FIGURES.items():
    by_controller = {c: pick(index[(case, c)]) for c in ("SMC", "ASMC")}
    case_title = paper.case_title(case, n)
    figures[f"fig{f_resp:02d}_{case}_responses"] = responses_figure(
        by_controller, f"Fig. {f_resp}{on}: references and responses, {case_title}",
        joint_names=joint_names)
    figures[f"fig{f_err:02d}_{case}_errors"] = errors_figure(
        by_controller, f"Fig. {f_err}{on}: tracking errors, {case_title}",
        joint_names=joint_names)
    for number, name in ((f_smc, "SMC"), (f_asmc, "ASMC")):
      if number is not None:
        figures[f"fig{number:02d}_{case}_{name.lower()}_torques"] = torques_figure(
            by_controller[name],
            f"Fig. {number}{on}: control and actuator torque, {name}, {case_title}",
            joint_names=joint_names)
  return figures


def error_scatter_figure(x, values_by_controller: Mapping[str, object], title: str,
                         xlabel: str, ylabel: str = "max |e| over the joints [rad]",
                         threshold=TRACKING_BAND) -> Figure:
  """One point per sample: a metric (log y) against a property of the sample.

  Args:
    x: (S,) e.g. the smallest phi_i of each sample.
    values_by_controller: name -> (S,) metric; non-finite values (diverged)
      are drawn as crosses at the top of the axes.
  """
  fig = Figure(figsize=(6.5, 4), layout="constrained")
  ax = fig.subplots()
  x = np.asarray(x, float)
  top = max([float(v.max()) for v in map(_finite_positive, values_by_controller.values())
             if v.size] + [threshold or 1.0]) * 2
  for i, (name, values) in enumerate(values_by_controller.items()):
    values = np.asarray(values, float)
    good = np.isfinite(values)
    style = _style(name, i)
    ax.scatter(x[good], values[good], s=10, alpha=0.6, label=name, **style)
    if (~good).any():
      ax.scatter(x[~good], np.full((~good).sum(), top), marker="x", s=18,
                 label=f"{name} diverged", **style)
  if threshold is not None:
    ax.axhline(threshold, color="0.3", ls=":", lw=1)
  ax.set_yscale("log")
  ax.set_xlabel(xlabel)
  ax.set_ylabel(ylabel)
  ax.set_title(title)
  ax.grid(alpha=0.3, which="both")
  ax.legend(fontsize="small")
  return fig

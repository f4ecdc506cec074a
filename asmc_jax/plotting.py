"""Figures shared by the CLI and the notebooks (matplotlib, no pyplot state).

Time-series figures take ``Series`` of single rollouts (leaves (T, n)) as
returned by ``simulate`` and indexed per rollout.
"""

from typing import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

JOINT_LABELS = tuple(f"joint {i}" for i in range(1, 7))
CONTROLLER_STYLES = {"SMC": dict(color="tab:blue"), "ASMC": dict(color="tab:red")}


def _grid(num_joints: int, title: str, figsize=(11, 7.5)):
  fig = Figure(figsize=figsize, layout="constrained")
  axes = fig.subplots(int(np.ceil(num_joints / 2)), 2, sharex=True, squeeze=False).ravel()
  fig.suptitle(title)
  for ax in axes[-2:]:
    ax.set_xlabel("time [s]")
  return fig, axes


def _style(name: str, index: int) -> dict:
  return CONTROLLER_STYLES.get(name, dict(color=f"C{index}"))


def responses_figure(series_by_controller: Mapping[str, object], title: str) -> Figure:
  """References q_d and responses q per joint (the paper's Figs. 2, 4, 8)."""
  first = next(iter(series_by_controller.values()))
  n = np.shape(first.q)[-1]
  fig, axes = _grid(n, title)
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
                  band: float = 0.005) -> Figure:
  """Tracking errors e = q_d - q per joint (the paper's Figs. 3, 5, 9).

  The y range is the band of the paper's claims (+-5 ``band``) unless an
  error leaves it; a dotted line marks +-``band``.
  """
  first = next(iter(series_by_controller.values()))
  n = np.shape(first.q)[-1]
  fig, axes = _grid(n, title)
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


def torques_figure(series, title: str) -> Figure:
  """Control torque tau_c and actuator torque tau_a per joint (Figs. 6, 7, 10, 11)."""
  n = np.shape(series.q)[-1]
  fig, axes = _grid(n, title)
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


def adaptive_gains_figure(series, title: str) -> Figure:
  """Adaptive switching gains psi_hat per joint, eq. (11)."""
  n = np.shape(series.q)[-1]
  fig = Figure(figsize=(7, 4), layout="constrained")
  ax = fig.subplots()
  t = np.asarray(series.t)
  for j in range(n):
    ax.plot(t, np.asarray(series.psi_hat)[:, j], lw=1.0, label=JOINT_LABELS[j])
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
  fig = Figure(figsize=(11, 3.6), layout="constrained")
  axes = fig.subplots(1, len(cases), squeeze=False)[0]
  for ax, case in zip(axes, cases):
    rows = [r for r in table if r["case"] == case]
    n = len(rows[0]["max_abs_error"])
    width = 0.8 / len(controllers)
    for i, name in enumerate(controllers):
      row = next(r for r in rows if r["controller"] == name)
      ax.bar(np.arange(n) + i * width, row["max_abs_error"], width, label=name,
             **_style(name, i))
    ax.axhline(0.005, color="0.3", ls=":", lw=1)
    ax.set_yscale("log")
    ax.set_xticks(np.arange(n) + 0.4 - width / 2, [str(j + 1) for j in range(n)])
    ax.set_xlabel("joint")
    ax.set_title(case)
    ax.grid(alpha=0.3, axis="y")
  axes[0].set_ylabel("max |e| for t ≥ 1 s [rad]")
  axes[0].legend(fontsize="small")
  fig.suptitle(title)
  return fig

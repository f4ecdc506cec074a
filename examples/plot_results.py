"""Loading and plotting results: a sweep store opened with ``asmc_jax.load_results``.

  python examples/custom_sweep.py --out results/uniform_phi.zarr
  python examples/plot_results.py results/uniform_phi.zarr [--png results/uniform_phi.png]

Any store of ``asmc sweep`` works; the figure draws each controller's worst
joint against the first sweep axis, the dotted line the paper's 0.005 rad band.
"""

import argparse
import pathlib

import matplotlib

matplotlib.use("Agg")  # files only, no window

import matplotlib.pyplot as plt  # pylint: disable=wrong-import-position

import asmc_jax as aj  # pylint: disable=wrong-import-position


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("store", help="zarr folder written by asmc sweep or run_sweep")
  parser.add_argument("--png", default=None, help="output figure (default: STORE.png)")
  args = parser.parse_args()

  ds = aj.load_results(args.store)  # an xarray.Dataset labelled by the sweep's axes
  print(ds)
  worst = ds["max_abs_error"].max("joint").where(~ds["diverged"])
  axis = next(d for d in worst.dims if d != "controller")
  others = [d for d in worst.dims if d not in ("controller", axis)]
  if others:  # more axes: the worst case over them
    worst = worst.max(others)
  fig, ax = plt.subplots(figsize=(6, 3.6), layout="constrained")
  for controller in worst["controller"].values:
    worst.sel(controller=controller).plot(ax=ax, marker="o", label=str(controller).upper())
  ax.axhline(0.005, color="0.3", ls=":", lw=1)
  ax.set_yscale("log")
  ax.set_ylabel("worst joint max |e| [rad]")
  ax.set_title(ds.attrs.get("name", pathlib.Path(args.store).stem))
  ax.legend()
  png = args.png or str(pathlib.Path(args.store).with_suffix(".png"))
  fig.savefig(png, dpi=100)
  print(f"wrote {png}")


if __name__ == "__main__":
  main()

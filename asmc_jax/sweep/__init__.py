"""Robustness sweeps: thousands of fault vectors x plant errors x controllers.

A sweep is a TOML spec (``asmc_jax.sweep.spec``, its size limits in
``asmc_jax.sweep.size``) expanded into a grid of closed-loop rollouts
(``asmc_jax.sweep.plan``), run in sharded chunks of ``jit(vmap(rollout))``
(``asmc_jax.sweep.run``) and stored as a labelled ``xarray.Dataset`` in zarr,
one atomic commit per chunk (``asmc_jax.sweep.store``). The public entry
points (``asmc_jax.sweep.api``, ``asmc_jax.sweep.summary``):

```python
ds = run_sweep("sweeps/monte_carlo.toml", out="results/mc.zarr", quick=True)
ds = load_results("results/mc.zarr")
summarize(ds)["controllers"]["asmc"]["share_within"]
```

Every rollout is ``asmc_jax.engines.xla.rollout``; the sweep only chooses its
inputs. Aggregates leave diverged rollouts out (they count as not within
tolerance), so no NaN reaches a summary.
"""

from asmc_jax.sweep.api import SweepRun, execute, load_spec, run_sweep
from asmc_jax.sweep.spec import SweepSpec
from asmc_jax.sweep.store import load_results, store_progress
from asmc_jax.sweep.summary import format_summary, summarize, summary_json

__all__ = ("SweepRun", "SweepSpec", "execute", "format_summary", "load_results",
           "load_spec", "run_sweep", "store_progress", "summarize", "summary_json")

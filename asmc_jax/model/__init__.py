"""The robot, its faults, its reference and the world it runs in: parameter pytrees and
their constructors.

Nothing here imports JAX at package import: ``asmc_jax.model.paper`` (the paper's
numbers) is read by the command line before JAX loads.
"""

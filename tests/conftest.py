"""Test session setup: float64 everywhere unless a test asks for float32.

Enabling x64 here (not at import of the library) keeps the library's default
dtype JAX's own; tests that want float32 pass ``dtype=jnp.float32``.
"""

import jax

jax.config.update("jax_enable_x64", True)

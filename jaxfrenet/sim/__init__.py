"""Numerical kernels: pure jnp, batched by broadcasting, float32.  No flax modules, no config."""

"""The MJCF of the scene; shipped as package data (iil_jax.resources)."""

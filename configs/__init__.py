"""The method configs, one YAML file per method; shipped as package data (iil_jax.resources)."""

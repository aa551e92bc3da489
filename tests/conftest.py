"""Strict JAX settings for the whole suite: float64 and no implicit rank promotion."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
# The commands the suite runs as programs keep no compiled programs on disk (tests/test_cli_model.py
# tests the cache with a folder of its own).
os.environ["JAXFLEX_CACHE_DIR"] = ""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

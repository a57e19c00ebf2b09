"""Test configuration: float64 for accuracy checks, a persistent JAX compilation cache, headless GL."""

from __future__ import annotations

import os
import sys

if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import jax

jax.config.update("jax_enable_x64", True)
# Compiles dominate the suite's run time: share them across runs and processes.
jax.config.update(
    "jax_compilation_cache_dir",
    os.environ.get("JAXREORIENT_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "jaxreorient", "jax")),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

import hypothesis  # noqa: E402

hypothesis.settings.register_profile("ci", max_examples=60, deadline=None, derandomize=True)
hypothesis.settings.register_profile("dev", max_examples=60, deadline=None)
hypothesis.settings.load_profile("ci" if os.environ.get("CI") else "dev")

"""Process-wide JAX settings for the command line: a persistent compilation cache."""

from __future__ import annotations

import os


def enable_compilation_cache() -> None:
    """Cache compiled programs on disk so a second run skips the compile (override the folder with
    ``JAXREORIENT_JAX_CACHE``)."""
    import jax

    path = os.environ.get("JAXREORIENT_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "jaxreorient", "jax"))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

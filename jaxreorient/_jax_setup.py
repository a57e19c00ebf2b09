"""JAX settings: full float32 matmul precision at the public entry points, kernel forms chosen for
accelerators (short loops unrolled, small products fused), and (for the command line) a persistent
compilation cache."""

from __future__ import annotations

import functools
import os
from typing import Callable, TypeVar

F = TypeVar("F", bound=Callable)

MATMUL_PRECISION = "highest"
"""The matmul precision every public entry point traces under (``jax.default_matmul_precision``)."""


def full_precision(fn: F) -> F:
    """Run ``fn`` (a public entry point) under ``jax.default_matmul_precision("highest")``.

    On GPUs XLA otherwise computes float32 matmuls in TF32 (a 10-bit mantissa: visible
    forward-kinematics error, rotations that drift off SO(3), poses that fail the planner's own
    checks; ``docs/benchmarks.md``, GPU runs); on CPUs it changes nothing. The precision is part
    of JAX's trace context, so programs compiled under it are cached apart from any the caller
    compiles at another precision.
    """
    import jax

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with jax.default_matmul_precision(MATMUL_PRECISION):
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


UNROLL_SMALL_LOOPS: bool | None = None
"""Whether kernels unroll their short fixed-length loops (a few Gauss–Newton or Levenberg–Marquardt
steps); ``None``: on accelerators only. There every iteration of a compiled loop costs
kernel launches and a read of the loop predicate by the host, which dominated the latency of
batched RANSAC (``docs/benchmarks.md``, pose estimation on the GPU); on a CPU a loop costs little
and unrolling lengthens compiles. The results are the same either way. Read at trace time: set it
before the first call."""


def unroll_small_loops() -> bool:
    """:data:`UNROLL_SMALL_LOOPS`, or whether JAX's default backend is not the CPU."""
    if UNROLL_SMALL_LOOPS is not None:
        return UNROLL_SMALL_LOOPS
    import jax

    return jax.default_backend() != "cpu"


FUSED_SMALL_PRODUCTS: bool | None = None
"""Whether kernels write their 3-vector dot products and thin (N, 3) x (3, 3) products as
elementwise products and sums rather than ``dot_general``; ``None``: on accelerators only. On a
GPU XLA fuses those with their neighbours, while a batched matmul this small is a separate cuBLAS
call; on a CPU the matmul form is faster (``docs/benchmarks.md``, pose estimation on the GPU).
Read at trace time."""


def fused_small_products() -> bool:
    """:data:`FUSED_SMALL_PRODUCTS`, or whether JAX's default backend is not the CPU."""
    if FUSED_SMALL_PRODUCTS is not None:
        return FUSED_SMALL_PRODUCTS
    import jax

    return jax.default_backend() != "cpu"


FIXED_TRIP_LOOPS: bool = False
"""Whether iterative solvers that stop early (the IK's Levenberg–Marquardt) run a fixed number of
iterations instead, each a no-op once the problem is solved (off by default). On an accelerator a
loop whose trip count depends on the data reads its predicate back to the host every iteration;
a fixed trip count saves that, but a call then always pays every iteration, even one pose's. On an
H200 it made 10,000 poses through ``evaluate_poses`` 4% faster (``docs/benchmarks.md``), too little
to make it the default. The results are the same either way (tested). Read at trace time: set it
before the first call."""


def fixed_trip_loops() -> bool:
    """:data:`FIXED_TRIP_LOOPS`."""
    return bool(FIXED_TRIP_LOOPS)


def x64(enabled: bool):
    """Context manager pinning JAX's x64 flag (``jax.enable_x64``; older JAX: ``jax.experimental``)
    for what is traced and put on the device inside it; the caller's flag is restored after."""
    import jax

    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(enabled)
    from jax import experimental

    return experimental.enable_x64() if enabled else experimental.disable_x64()


def enable_compilation_cache() -> None:
    """Cache compiled programs on disk so a second run skips the compile (override the folder with
    ``JAXREORIENT_JAX_CACHE``)."""
    import jax

    path = os.environ.get("JAXREORIENT_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "jaxreorient", "jax"))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

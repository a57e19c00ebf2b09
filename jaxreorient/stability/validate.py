"""Host-side validation of what :func:`jaxreorient.stability.score` is given: the key or seed and
the placements (shapes, rigid poses through :func:`jaxreorient.geometry.check_rigid`, the standing
set, and that every pose rests on the table)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.geometry import check_rigid
from jaxreorient.stability.batching import pad_rows
from jaxreorient.stability.bounds import seat_heights
from jaxreorient.stability.model import Body
from jaxreorient.stability.types import Placements

__all__ = ["as_key", "check_placements"]


def as_key(key_or_seed: Any, B: int | None = None) -> jax.Array:
    """One ``jax.random`` key (), or with ``B`` also a batch of B typed keys (B,) (one per placement).

    Accepts an int seed, a typed key (), raw ``uint32`` key data (2,), or (with ``B``) typed keys (B,).
    Raises ``ValueError`` otherwise."""
    if B is not None and isinstance(key_or_seed, jax.Array) and key_or_seed.ndim == 1:
        if not jnp.issubdtype(key_or_seed.dtype, jax.dtypes.prng_key):
            raise ValueError(f"a batch of keys must be typed jax.random keys of shape ({B},), "
                             f"got dtype {key_or_seed.dtype}")
        if key_or_seed.shape != (B,):
            raise ValueError(f"a batch of keys must have one key per placement, shape ({B},); "
                             f"got {key_or_seed.shape}")
        return key_or_seed
    if isinstance(key_or_seed, (bool, np.bool_)):
        raise ValueError(f"key_or_seed must be an int seed or a jax.random key, got {key_or_seed!r}")
    if isinstance(key_or_seed, (int, np.integer)):
        return jax.random.key(int(key_or_seed))
    if isinstance(key_or_seed, jax.Array):
        if jnp.issubdtype(key_or_seed.dtype, jax.dtypes.prng_key) and key_or_seed.shape == ():
            return key_or_seed
        if key_or_seed.dtype == jnp.uint32 and key_or_seed.shape == (2,):
            return jax.random.wrap_key_data(key_or_seed)
    raise ValueError(f"key_or_seed must be an int seed or a single jax.random key, got {key_or_seed!r}")


def check_placements(placements: Placements, geo: Body, seat_tol_m: float):
    """Validate ``placements`` of the body ``geo`` (device arrays); ``seat_tol_m`` (metres) as in
    ``StabilityConfig.seat_tol_m``.

    Returns ``T`` (B, 4, 4) float64, ``cond`` (B,) int32, ``axes`` (M, 3) float64 and the unit
    grasp axis (3,). Raises ``ValueError`` naming the field and the placements at fault."""
    if not isinstance(placements, Placements):
        raise ValueError(f"placements must be a stability.Placements, got {type(placements).__name__}")
    shape = np.shape(placements.T_world_obj)
    if len(shape) != 3 or shape[1:] != (4, 4) or shape[0] < 1:
        raise ValueError(f"T_world_obj must have shape (B, 4, 4) with B >= 1, got {shape}")
    T = check_rigid(placements.T_world_obj, "T_world_obj", batch=True)
    axes = np.asarray(placements.standing_axes_obj, dtype=np.float64)
    if axes.ndim != 2 or axes.shape[1] != 3 or axes.shape[0] < 1:
        raise ValueError(f"standing_axes_obj must have shape (M, 3) with M >= 1, got {axes.shape}")
    if not np.all(np.isfinite(axes)) or np.abs(np.linalg.norm(axes, axis=1) - 1).max() > 1e-6:
        raise ValueError(f"standing_axes_obj rows must be finite unit vectors, got {axes.tolist()}")
    cond = np.asarray(placements.expected_condition)
    if cond.shape != (T.shape[0],):
        raise ValueError(f"expected_condition must have shape (B,) = ({T.shape[0]},), got {cond.shape}")
    if not np.issubdtype(cond.dtype, np.integer):
        raise ValueError(f"expected_condition must be integers, got dtype {cond.dtype}")
    bad = np.flatnonzero((cond < 0) | (cond >= axes.shape[0]))
    if bad.size:
        raise ValueError(
            f"expected_condition must lie in 0..{axes.shape[0] - 1}; placements {bad[:10].tolist()} "
            f"have {cond[bad[:10]].tolist()}"
        )
    g = np.asarray(placements.grasp_axis_obj, dtype=np.float64)
    if g.shape != (3,) or not np.all(np.isfinite(g)) or np.linalg.norm(g) < 1e-9:
        raise ValueError(f"grasp_axis_obj must be a finite non-zero (3,) vector, got {placements.grasp_axis_obj!r}")
    # Resting: the body's lowest point, or its bounding box's (a pose seated by the bbox, as
    # ObjectSpec.resting_pose does), touches the table; catches mid-air poses and frame mix-ups.
    lowest, box_lowest = (np.asarray(a)[: T.shape[0]] for a in seat_heights(jnp.asarray(pad_rows(T)), geo))
    bad = np.flatnonzero((lowest < -seat_tol_m) | ((np.abs(lowest) > seat_tol_m) & (np.abs(box_lowest) > seat_tol_m)))
    if bad.size:
        raise ValueError(
            f"placements must rest on the table (lowest point of the body or of its bounding box within "
            f"{seat_tol_m} m of z = 0); placements {bad[:10].tolist()} have their lowest point at "
            f"z = {np.round(lowest[bad[:10]], 4).tolist()} m"
        )
    return T, cond.astype(np.int32), axes, g / np.linalg.norm(g)

"""Closed-form geometry and energy bounds of the stability check, and the chunk-end decision they drive.

* Seating: the lowest world height of the body for a given up direction (exact for MuJoCo's
  primitive geoms, the negative support function), hence a pose's seat heights and the centre of
  mass (COM) height of a resting pose.
* Energy bounds: lower bounds of the COM height of resting poses over the cap of up directions of
  a standing condition (the pre-filter and :attr:`StabilityStatus.ENERGY_OUT`: contacts only
  dissipate energy, so a sample with less energy can never end in that condition) and over its
  rim (:attr:`StabilityStatus.ENERGY_IN`: a sample inside the cone with less energy can never
  leave it).
* The energy (potential plus kinetic, as a COM height) of free-body states, and :func:`decide`,
  the per-sample outcome at a chunk end that both physics backends share (numpy or JAX).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.geometry import matrix_from_quat_wxyz
from jaxreorient.stability.model import GEOM_BOX, GEOM_CAPSULE, GEOM_CYLINDER, GEOM_SPHERE, Body
from jaxreorient.stability.types import StabilityStatus

__all__ = [
    "lowest_z_obj",
    "com_height",
    "com_heights",
    "seat_heights",
    "cap_directions",
    "min_com_height_in_cap",
    "min_com_height_on_rim",
    "state_energy",
    "DecisionInputs",
    "decide",
]

_MAX_STATE = 1e10  # mjMAXVAL


# ---- geometry kernels (one pose) ----------------------------------------------------------------
def lowest_z_obj(up_obj: jax.Array, geo: Body) -> jax.Array:
    """Lowest world height of the body relative to the object origin, given the world up direction
    in the object frame ``up_obj`` (3,) (= row 2 of ``R_world_obj``); scalar metres. Exact for the
    primitives: the negative support function of each geom along ``up_obj``."""
    w = jnp.einsum("gji,j->gi", geo.R_obj_geom, up_obj)  # (G, 3) up in each geom's frame
    s = geo.geom_size
    wz = jnp.clip(jnp.abs(w[:, 2]), 0.0, 1.0)
    box = jnp.sum(jnp.abs(w) * s, axis=1)
    sphere = s[:, 0]
    capsule = s[:, 1] * wz + s[:, 0]
    cylinder = s[:, 1] * wz + s[:, 0] * jnp.sqrt(jnp.maximum(1.0 - wz * wz, 0.0))
    ell_sq = jnp.sum((w * s) ** 2, axis=1)
    ellipsoid = jnp.sqrt(jnp.where(ell_sq > 0, ell_sq, 1.0))
    t = geo.geom_type
    extent = jnp.select(
        [t == GEOM_BOX, t == GEOM_SPHERE, t == GEOM_CAPSULE, t == GEOM_CYLINDER],
        [box, sphere, capsule, cylinder],
        ellipsoid,
    )
    return jnp.min(geo.geom_pos_obj @ up_obj - extent)


def com_height(up_obj: jax.Array, geo: Body) -> jax.Array:
    """Height (metres) of the COM above the table when resting with world up = ``up_obj`` (3,)."""
    return up_obj @ geo.com_obj - lowest_z_obj(up_obj, geo)


com_heights = jax.jit(jax.vmap(com_height, in_axes=(0, None)))
"""Jitted batch of :func:`com_height`: up directions (N, 3) -> COM heights (N,) (metres)."""


def _seat_heights_one(T_world_obj: jax.Array, geo: Body):
    """World heights (metres) of the lowest body point and of the lowest corner of the body's
    axis-aligned bounding box in the object frame (what ``ObjectSpec.resting_pose`` seats) for one
    pose ``T_world_obj`` (4, 4)."""
    eye = jnp.eye(3, dtype=T_world_obj.dtype)
    lo = jax.vmap(lambda e: lowest_z_obj(e, geo))(eye)  # (3,) box [lo, hi] per object axis
    hi = -jax.vmap(lambda e: lowest_z_obj(-e, geo))(eye)
    up = T_world_obj[2, :3]
    box_lowest = jnp.sum(jnp.minimum(up * lo, up * hi))
    return T_world_obj[2, 3] + lowest_z_obj(up, geo), T_world_obj[2, 3] + box_lowest


seat_heights = jax.jit(jax.vmap(_seat_heights_one, in_axes=(0, None)))
"""Jitted: poses ``T_world_obj`` (N, 4, 4) -> world heights (metres) (N,) of the lowest body point
and (N,) of the lowest corner of the body's bounding box in the object frame."""


# ---- energy bounds of a standing condition ------------------------------------------------------
def cap_directions(axis_obj: np.ndarray, polar: np.ndarray, n_az: int) -> np.ndarray:
    """Unit directions (P * n_az, 3) at the polar angles ``polar`` (P,) (radians) from ``axis_obj``
    (3,), ``n_az`` evenly spaced azimuths each."""
    a = np.asarray(axis_obj, np.float64) / np.linalg.norm(axis_obj)
    e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    az = 2 * np.pi * np.arange(n_az) / n_az
    u = (np.cos(polar)[:, None, None] * a
         + np.sin(polar)[:, None, None] * (np.cos(az)[None, :, None] * e1 + np.sin(az)[None, :, None] * e2))
    return u.reshape(-1, 3)


def min_com_height_in_cap(axis_obj: np.ndarray, tol_rad: float, geo: Body, reach: float) -> float:
    """Lower bound (metres) of the COM height over all up directions within ``tol_rad`` of
    ``axis_obj`` (3,): a polar grid of the cap minus the Lipschitz bound of the grid's gaps
    (``reach``, metres: the farthest body point from the COM)."""
    n_ring, n_az = 8, 48
    u = cap_directions(axis_obj, tol_rad * np.arange(n_ring + 1) / n_ring, n_az)
    h = com_heights(jnp.asarray(u), geo)
    gap = tol_rad / (2 * n_ring) + np.sin(tol_rad) * np.pi / n_az  # farthest cap point from the grid
    return float(np.min(np.asarray(h))) - reach * gap


def min_com_height_on_rim(axis_obj: np.ndarray, tol_rad: float, geo: Body, reach: float) -> float:
    """Lower bound (metres) of the COM height over the up directions exactly ``tol_rad`` from
    ``axis_obj`` (3,), the rim that a sample must cross to leave the cap: a fine azimuth grid minus
    the Lipschitz bound of its gaps."""
    n_az = 192
    h = com_heights(jnp.asarray(cap_directions(axis_obj, np.array([tol_rad]), n_az)), geo)
    return float(np.min(np.asarray(h))) - reach * np.sin(tol_rad) * np.pi / n_az


# ---- energy of states and the chunk-end decision ------------------------------------------------
def state_energy(qpos, qvel, com_obj, I_obj, mass, gravity, xp=jnp):
    """Energy and up direction of free-body states, for numpy (C backend) and jax (MJX) alike.

    Args: ``qpos`` (N, 7) (position, quaternion wxyz), ``qvel`` (N, 6) (MuJoCo free joint: origin
    velocity in the world, angular velocity in the body frame), ``com_obj`` (3,), ``I_obj`` (3, 3)
    about the COM (kg m^2), ``mass`` (kg), ``gravity`` (m/s^2).

    Returns the energy (potential + kinetic) as a COM height (N,) (metres above z = 0) and the
    world up direction in the object frame ``up_obj`` (N, 3).
    """
    R = matrix_from_quat_wxyz(qpos[:, 3:7], xp)  # (N, 3, 3) R_world_obj
    w_obj = qvel[:, 3:6]
    v_com = qvel[:, :3] + xp.einsum("nij,nj->ni", R, xp.cross(w_obj, com_obj[None]))
    kinetic = 0.5 * mass * xp.sum(v_com * v_com, axis=1) + 0.5 * xp.einsum("ni,ij,nj->n", w_obj, I_obj, w_obj)
    z_com = qpos[:, 2] + R[:, 2] @ com_obj
    return z_com + kinetic / (mass * gravity), R[:, 2]


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class DecisionInputs:
    """Per-sample in-flight decision inputs (one row per simulated sample; see :func:`decide`)."""

    h_out: Any  # (N,) energy height below which the expected condition is out of reach (-inf: off)
    axes_obj: Any  # (M, 3) unit axes of the conditions of S
    h_keep: Any  # (M,) energy height below which a sample inside a condition's cone never leaves it (-inf: off)
    cos_tol: Any  # () cosine of the standing tolerance
    com_obj: Any  # (3,)
    I_obj: Any  # (3, 3)
    mass: Any  # ()
    gravity: Any  # ()

    def rows(self, idx, xp=np):
        """The inputs of the samples ``idx`` (only ``h_out`` is per sample)."""
        return dataclasses.replace(self, h_out=xp.asarray(self.h_out[idx]))


def _sane(x, xp=jnp):
    """(N, n) -> (N,) bool: finite and within MuJoCo's mjMAXVAL (1e10), beyond which MuJoCo
    itself calls a state unstable (with auto-reset off it keeps integrating huge values)."""
    with np.errstate(invalid="ignore"):
        return xp.all(xp.isfinite(x) & (xp.abs(x) < _MAX_STATE), axis=1)


def decide(qpos, qvel, v_max, w_max, lin, ang, dec: DecisionInputs, xp=jnp):
    """Outcome (N,) int8 (:class:`StabilityStatus`) of each sample at a chunk end: diverged, at
    rest, decided by energy, or still moving (:attr:`StabilityStatus.NOT_SETTLED`).

    ``qpos`` (N, 7), ``qvel`` (N, 6): the states at the chunk end; ``v_max``, ``w_max`` (N,): the
    largest origin (m/s) and angular (rad/s) speeds over the chunk; ``lin``, ``ang``: the rest
    tolerances; ``xp``: ``numpy`` or ``jax.numpy``."""
    finite = _sane(qpos, xp) & _sane(qvel, xp)
    rest = finite & (v_max < lin) & (w_max < ang)
    safe_q = xp.where(finite[:, None], qpos, xp.asarray([0, 0, 0, 1, 0, 0, 0], qpos.dtype))
    safe_v = xp.where(finite[:, None], qvel, xp.zeros((), qvel.dtype))
    e_h, up_obj = state_energy(safe_q, safe_v, dec.com_obj, dec.I_obj, dec.mass, dec.gravity, xp)
    # Trapped in some condition's cone (they do not overlap): it ends resting there, labelled by it.
    keep = finite & xp.any((up_obj @ dec.axes_obj.T >= dec.cos_tol) & (e_h[:, None] < dec.h_keep[None]), axis=1)
    out = finite & (e_h < dec.h_out)
    S = StabilityStatus
    return xp.select([~finite, rest, keep, out],
                     [int(S.DIVERGED), int(S.SETTLED), int(S.ENERGY_IN), int(S.ENERGY_OUT)],
                     int(S.NOT_SETTLED)).astype(xp.int8)

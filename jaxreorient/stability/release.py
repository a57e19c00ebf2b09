"""Release samples of placements, and the labels of final states.

For every placement K release samples are drawn (:class:`~jaxreorient.stability.ReleaseNoise`:
slip about the grasp axis, a small tilt, a release height and small velocities); a sample's
release pose is re-seated so that its lowest point sits at the sampled release height above the
table. At the other end, a final state is labelled *standing as predicted* when it is at rest and
the expected object axis lies within the tolerance of the world z axis.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.geometry import exp_so3, make_T, matrix_from_quat_wxyz, quat_wxyz_from_matrix
from jaxreorient.stability.batching import pad_rows
from jaxreorient.stability.bounds import lowest_z_obj
from jaxreorient.stability.model import Body, load_model
from jaxreorient.stability.types import Placements, ReleaseNoise, StabilityConfig
from jaxreorient.stability.validate import as_key, check_placements

__all__ = [
    "release_one",
    "release_batch",
    "standard_draws",
    "Released",
    "release_states",
    "label_one",
    "label_states",
]


# ---- release (one sample) and its batch wrapper -------------------------------------------------
def release_one(z: jax.Array, T_world_obj: jax.Array, grasp_axis_obj: jax.Array, noise: ReleaseNoise, geo: Body):
    """One release sample of one placement from its standard random draws ``z`` (11,): 10 normal
    (slip, tilt (3), COM velocity (3), angular velocity (3)) and 1 uniform in [0, 1) (height).

    Returns ``qpos`` (7,) (position, quaternion wxyz), ``qvel`` (6,) (MuJoCo free joint: body
    origin velocity in the world, angular velocity in the body frame), ``T_world_obj_release``
    (4, 4), and the release energy as a COM height ``energy_height_m`` () (potential + kinetic)/(m g).
    """
    R_place = T_world_obj[:3, :3]
    slip = noise.slip_std_rad * z[0]
    tilt_world = noise.tilt_std_rad * z[1:4]
    # Slip turns the object in the hand (object frame); tilt is the hand's own error (world frame).
    R = exp_so3(tilt_world) @ R_place @ exp_so3(slip * grasp_axis_obj)
    com_world_place = R_place @ geo.com_obj + T_world_obj[:3, 3]
    height = noise.height_max_m * z[10]
    # Rotations act about the COM (keeps xy); then re-seat the lowest point at the release height.
    t_xy = com_world_place[:2] - (R @ geo.com_obj)[:2]
    t_z = height - lowest_z_obj(R[2], geo)
    t = jnp.concatenate([t_xy, t_z[None]])
    v_com = noise.lin_vel_std_mps * z[4:7]
    w_world = noise.ang_vel_std_radps * z[7:10]
    v_origin = v_com + jnp.cross(w_world, -(R @ geo.com_obj))
    qpos = jnp.concatenate([t, quat_wxyz_from_matrix(R)])
    qvel = jnp.concatenate([v_origin, R.T @ w_world])
    I_world = R @ geo.I_obj @ R.T
    kinetic = 0.5 * geo.mass * (v_com @ v_com) + 0.5 * w_world @ I_world @ w_world
    energy_height = (R @ geo.com_obj)[2] + t_z + kinetic / (geo.mass * geo.gravity)
    return qpos, qvel, make_T(R, t), energy_height


@jax.jit
def release_batch(z, T_world_obj, grasp_axis_obj, noise, geo):
    """vmap of :func:`release_one` over B placements (``T_world_obj`` (B, 4, 4)) x K samples
    (``z`` (B, K, 11) standard draws): ``qpos`` (B, K, 7), ``qvel`` (B, K, 6), release poses
    (B, K, 4, 4) and energy heights (B, K) (metres)."""
    per_sample = jax.vmap(release_one, in_axes=(0, None, None, None, None))
    return jax.vmap(per_sample, in_axes=(0, 0, None, None, None))(z, T_world_obj, grasp_axis_obj, noise, geo)


def standard_draws(key: jax.Array, B: int, K: int) -> np.ndarray:
    """(B, K, 11) standard draws for :func:`release_one`, from numpy's PCG64 seeded with the
    key's data: same key, same draws, on every backend. Drawn on the host because a jitted
    threefry draw compiles slowly for every batch shape on a CPU.

    ``key`` is one key () for the whole batch, or one key per placement (B,): then each row's
    draws depend only on its own key, so a placement scores the same in any batch."""
    data = np.asarray(jax.random.key_data(key), dtype=np.uint64)
    if key.shape == ():
        rng = np.random.default_rng(data.ravel())
        return np.concatenate([rng.standard_normal((B, K, 10)), rng.random((B, K, 1))], axis=-1)
    out = np.empty((B, K, 11))
    for b in range(B):
        rng = np.random.default_rng(data[b].ravel())
        out[b, :, :10] = rng.standard_normal((K, 10))
        out[b, :, 10:] = rng.random((K, 1))
    return out


class Released(NamedTuple):
    """The model, the validated placements and their release samples (see :func:`release_states`)."""

    m: Any
    """``mujoco.MjModel``: a private copy with the config's solver settings."""
    geo_np: Body
    """The body's geometry, host arrays."""
    geo: Body
    """The same, device arrays."""
    reach: float
    """Metres: the farthest body point from the COM."""
    T: np.ndarray
    """(B, 4, 4) the validated placements."""
    cond: np.ndarray
    """(B,) int32: their expected conditions."""
    axes: np.ndarray
    """(M, 3) unit axes of S."""
    qpos: np.ndarray
    """(B, K, 7) release states: position (metres), quaternion wxyz."""
    qvel: np.ndarray
    """(B, K, 6) release velocities (MuJoCo free joint: origin m/s in the world, rad/s in the body frame)."""
    T_release: np.ndarray
    """(B, K, 4, 4) release poses."""
    energy_height: np.ndarray
    """(B, K) release energy (potential + kinetic) as a COM height (metres)."""


def release_states(model_xml_or_mjmodel: Any, placements: Placements, key_or_seed: Any, config: StabilityConfig,
                   body: str = "object") -> Released:
    """Load the model, validate the placements and draw the K release samples of each: the part of
    :func:`jaxreorient.stability.score` before physics (arguments as there), for peers that roll
    the same samples their own way. Raises ``ValueError`` as ``score`` does."""
    m, geo_np, reach = load_model(model_xml_or_mjmodel, body, config)
    geo = jax.tree_util.tree_map(jnp.asarray, geo_np)
    T, cond, axes, grasp_axis = check_placements(placements, geo, config.seat_tol_m)
    B, K = T.shape[0], config.samples
    key = as_key(key_or_seed, B)
    # The small jitted kernels see B padded to a bucket (fewer compiled shapes); rows >= B are dropped.
    qpos, qvel, T_release, energy_height = (np.asarray(a)[:B] for a in jax.device_get(release_batch(
        jnp.asarray(pad_rows(standard_draws(key, B, K))), jnp.asarray(pad_rows(T)), jnp.asarray(grasp_axis),
        config.noise, geo)))
    return Released(m, geo_np, geo, reach, T, cond, axes, qpos, qvel, T_release, energy_height)


# ---- labelling (one sample) ---------------------------------------------------------------------
def label_one(qpos: jax.Array, at_rest: jax.Array, expected: jax.Array, standing_axes_obj: jax.Array,
              standing_tol_rad: jax.Array):
    """Label one final state: ``qpos`` (7,), ``at_rest`` () bool, ``expected`` () int.

    Returns ``stable`` () bool and ``final_condition`` () int32 (-1: none). Non-finite states are
    never stable.
    """
    finite = jnp.all(jnp.isfinite(qpos))
    R = matrix_from_quat_wxyz(jnp.where(finite, qpos[3:], jnp.array([1.0, 0.0, 0.0, 0.0], qpos.dtype)))
    cos_up = standing_axes_obj @ R[2]  # (M,) cosine of each condition's axis with world z
    cos_tol = jnp.cos(standing_tol_rad)
    ok = finite & at_rest
    stable = ok & (cos_up[expected] >= cos_tol)
    best = jnp.argmax(cos_up)
    final_condition = jnp.where(ok & (cos_up[best] >= cos_tol), best, -1).astype(jnp.int32)
    return stable, final_condition


@jax.jit
def label_states(qpos, at_rest, expected, standing_axes_obj, standing_tol_rad):
    """Labels of (B, K) final states: ``qpos`` (B, K, 7) (position in metres, quaternion wxyz),
    ``at_rest`` (B, K) bool, ``expected`` (B,) int conditions, ``standing_axes_obj`` (M, 3),
    ``standing_tol_rad`` (radians).

    Returns ``stable`` (B, K) bool, ``final_condition`` (B, K) int32 (:func:`label_one`) and the
    final poses ``T_world_obj`` (B, K, 4, 4)."""
    per_sample = jax.vmap(label_one, in_axes=(0, 0, None, None, None))
    stable, final_condition = jax.vmap(per_sample, in_axes=(0, 0, 0, None, None))(
        qpos, at_rest, expected, standing_axes_obj, standing_tol_rad)
    return stable, final_condition, make_T(matrix_from_quat_wxyz(qpos[..., 3:]), qpos[..., :3])

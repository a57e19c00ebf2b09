"""Stability by physics: release candidate placements onto the table and score which ones end
standing as predicted (Algorithm 1's *Evaluate*, beyond the analytic standing-set check).

Each placement is a predicted object pose ``T_world_obj`` resting on the table (the plane z = 0)
and the index of the standing condition of ``S`` it is predicted to end in. For every placement
K release samples are drawn (:class:`ReleaseNoise`: slip about the grasp axis, a small tilt, a
release height and small velocities), each is rolled out for at most T steps, and a sample counts
as *standing as predicted* when, at rest, the expected object axis lies within the tolerance of
the world z axis. The score of a placement is the fraction of its K samples that do.

Two backends, one API and one set of semantics:

* ``"mjx"``: MuJoCo XLA, all samples in one ``lax.while_loop`` over chunks of steps that stops
  once every sample has settled (the default on a GPU/TPU).
* ``"mujoco"``: MuJoCo C ``mujoco.rollout`` on a thread pool, chunk by chunk, re-rolling only
  the samples still moving (the default on a CPU, where it is far faster than MJX).

Both backends receive the same release states (computed here in JAX), use the same solver
settings (:class:`StabilityConfig`), freeze a sample at the first chunk end at which it has been
at rest for the whole chunk (or its energy decides it, below), and label it with the same
function; only the physics differ.

The rollout model holds only the object, a free body whose frame is the object frame, and the
table as a plane at z = 0 (``sim.stability_model.stability_mjcf`` builds one for the simulated
objects). A sample's release pose is re-seated so that its lowest point sits at the sampled
release height above the table.

An analytic pre-filter decides, without simulation, samples that *cannot* end standing as
predicted: contacts only dissipate energy, so a sample whose release energy (potential plus
kinetic, as a centre-of-mass height) lies below the lowest centre-of-mass height of any resting
pose in the expected condition (minus a margin) is labelled unstable. It never labels a sample
stable; that takes physics.

The same bound decides samples *in flight* (``StabilityConfig.energy_stop``): at every chunk end a
moving sample whose energy has dropped below that height can never reach the expected condition
(:data:`STATUS_ENERGY_OUT`), and one that lies inside the expected condition's cone with less
energy than the lowest centre-of-mass height on the cone's rim can never leave it, so it ends
standing as predicted (:data:`STATUS_ENERGY_IN`). Both backends stop rolling such samples, which
spares the long tail of rocking and tumbling samples most of their steps.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import os
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.geometry import exp_so3

__all__ = [
    "ReleaseNoise",
    "StabilityConfig",
    "Placements",
    "StabilityResult",
    "score",
    "default_backend",
    "BACKENDS",
    "STATUS_SETTLED",
    "STATUS_PREFILTERED",
    "STATUS_NOT_SETTLED",
    "STATUS_DIVERGED",
    "STATUS_ENERGY_IN",
    "STATUS_ENERGY_OUT",
]

BACKENDS = ("mjx", "mujoco")

STATUS_SETTLED = 0
"""Simulated and at rest by the end (labelled by its final pose)."""
STATUS_PREFILTERED = 1
"""Decided unstable by the analytic energy bound; not simulated."""
STATUS_NOT_SETTLED = 2
"""Simulated for all T steps and still moving: labelled unstable."""
STATUS_DIVERGED = 3
"""The simulation state became non-finite: labelled unstable."""
STATUS_ENERGY_IN = 4
"""Decided in flight: inside the cone of a condition of S with too little energy (potential plus
kinetic) ever to cross its rim, so it ends resting in that condition, and is labelled by it
(stable when it is the expected one). Its final pose is its state when decided."""
STATUS_ENERGY_OUT = 5
"""Decided in flight: too little energy left ever to reach the expected condition; labelled unstable."""

# MuJoCo geom type codes (mjtGeom) the seating and energy bound handle in closed form.
_GEOM_SPHERE, _GEOM_CAPSULE, _GEOM_ELLIPSOID, _GEOM_CYLINDER, _GEOM_BOX = 2, 3, 4, 5, 6
_GEOM_PLANE = 0
_MAX_STATE = 1e10  # mjMAXVAL
_SUPPORTED_GEOMS = {_GEOM_SPHERE: "sphere", _GEOM_CAPSULE: "capsule", _GEOM_ELLIPSOID: "ellipsoid",
                    _GEOM_CYLINDER: "cylinder", _GEOM_BOX: "box"}


def _static(default: Any = dataclasses.MISSING, **kw: Any) -> Any:
    return dataclasses.field(default=default, metadata=dict(static=True), **kw)


# ---- configuration ------------------------------------------------------------------------------
@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class ReleaseNoise:
    """How a release deviates from the predicted placement (all traced: sweeping them never recompiles).

    Angles in radians, lengths in metres, speeds per second. Defaults model a careful release from
    an underactuated hand: a few degrees of slip and tilt, a few millimetres of drop.
    """

    slip_std_rad: float = float(np.deg2rad(3.0))
    """Std of the rotation about the grasp (handle) axis through the centre of mass: the hand's slip."""
    tilt_std_rad: float = float(np.deg2rad(1.5))
    """Std of each component of an extra world-frame rotation vector (isotropic small tilt)."""
    height_max_m: float = 0.005
    """Release height of the lowest point above the table, uniform in ``[0, height_max_m]``."""
    lin_vel_std_mps: float = 0.02
    """Std of each component of the centre of mass velocity at release (world frame)."""
    ang_vel_std_radps: float = 0.2
    """Std of each component of the angular velocity at release (world frame)."""

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"ReleaseNoise.{f.name} must be a finite number >= 0, got {v!r}")


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class StabilityConfig:
    """Settings of :func:`score`. Sizes and solver settings are static (they change the compiled
    program or the model); tolerances and noise are traced."""

    steps: int = _static(500)
    """T: the most physics steps a sample is rolled out for (a multiple of ``chunk_steps``)."""
    samples: int = _static(8)
    """K: release samples per placement (>= 1)."""
    chunk_steps: int = _static(25)
    """Steps between settled checks; a sample is at rest when its speeds stayed below the rest
    tolerances over a whole chunk (so a rocking object at a turning point does not count)."""
    timestep: float = _static(0.004)
    """Physics timestep (seconds), written into the model's option."""
    iterations: int = _static(4)
    """Constraint solver iterations (model option; 4 suffices for one body on a plane)."""
    ls_iterations: int = _static(8)
    """Line-search iterations of the solver (model option)."""
    eulerdamp: bool = _static(False)
    """Keep MuJoCo's implicit damping in the Euler integrator (off: faster in MJX, no joint damping here)."""
    prefilter: bool = _static(True)
    """Label samples that the energy bound proves cannot end as predicted without simulating them."""
    mjx_float64: bool = _static(False)
    """Run MJX in float64 (slow on accelerators); by default MJX runs in float32 whatever JAX's x64 flag."""
    mjx_min_batch: int = _static(256)
    """MJX pads the simulated samples to a bucket of at least this many (fewer compiled shapes)."""
    mjx_compact: bool = _static(True)
    """MJX: once at most a quarter of a batch is still moving, continue with only those in a
    smaller bucket (settled samples stop costing steps; one compile per bucket size)."""
    threads: int | None = _static(None)
    """Threads of the C rollout pool (None: all CPU cores)."""
    seat_tol_m: float = _static(0.02)
    """Host-side check (metres): a placement's lowest point, or the lowest corner of the body's
    bounding box, must lie within this of the table, and nothing deeper below it."""
    standing_tol_rad: float = float(np.deg2rad(5.0))
    """Angle (radians) within which the expected axis counts as vertical (ObjectSpec's default)."""
    rest_lin_vel_mps: float = 0.005
    """Speed of the body origin (m/s) below which, together with ``rest_ang_vel_radps``, a sample is at rest."""
    rest_ang_vel_radps: float = 0.05
    """Angular speed (rad/s) below which a sample is at rest."""
    energy_stop: bool = _static(True)
    """Decide moving samples at every chunk end by their energy (:data:`STATUS_ENERGY_IN`,
    :data:`STATUS_ENERGY_OUT`) and stop rolling them."""
    prefilter_margin_m: float = 0.005
    """Slack (metres of centre-of-mass height) of the energy bound: covers contact penetration
    and solver error, so the pre-filter stays conservative."""
    trap_margin_m: float = 0.001
    """Slack (metres of centre-of-mass height) of the in-cone energy test (:data:`STATUS_ENERGY_IN`):
    covers the energy stored in soft contacts (about 0.1 mm of penetration at rest here) and solver
    error; the rim's barrier is 2-10 mm for the simulated objects."""
    noise: ReleaseNoise = dataclasses.field(default_factory=ReleaseNoise)
    """The release noise model."""

    def validate(self) -> None:
        for name in ("steps", "samples", "chunk_steps", "iterations", "ls_iterations", "mjx_min_batch"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"StabilityConfig.{name} must be an integer >= 1, got {v!r}")
        if self.steps % self.chunk_steps:
            raise ValueError(
                f"StabilityConfig.steps ({self.steps}) must be a multiple of chunk_steps ({self.chunk_steps})"
            )
        if self.threads is not None and (not isinstance(self.threads, (int, np.integer)) or self.threads < 1):
            raise ValueError(f"StabilityConfig.threads must be None or an integer >= 1, got {self.threads!r}")
        for name in ("timestep", "rest_lin_vel_mps", "rest_ang_vel_radps", "seat_tol_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"StabilityConfig.{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.standing_tol_rad, (int, float)) and 0 < self.standing_tol_rad < np.pi / 2):
            raise ValueError(f"StabilityConfig.standing_tol_rad must lie in (0, pi/2), got {self.standing_tol_rad!r}")
        for name in ("prefilter_margin_m", "trap_margin_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"StabilityConfig.{name} must be finite and >= 0, got {v!r}")
        if not isinstance(self.noise, ReleaseNoise):
            raise ValueError(f"StabilityConfig.noise must be a ReleaseNoise, got {type(self.noise).__name__}")
        self.noise.validate()


# ---- inputs and outputs -------------------------------------------------------------------------
@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class Placements:
    """B candidate placements of one object (host arrays; validated by :func:`score`)."""

    T_world_obj: Any
    """(B, 4, 4) predicted resting poses of the object on the table (metres; table top z = 0)."""
    expected_condition: Any
    """(B,) int: index into ``standing_axes_obj`` of the condition each placement should end in."""
    standing_axes_obj: Any
    """(M, 3) unit object axes of the standing set S (``ObjectSpec.standing_axes_obj``)."""
    grasp_axis_obj: Any = (1.0, 0.0, 0.0)
    """(3,) the grasp (handle) axis in the object frame, the slip axis; x along the handle by default."""

    @classmethod
    def from_spec(cls, spec: Any, T_world_obj: Any, expected_condition: Any) -> "Placements":
        """Placements of the object described by ``spec`` (an :class:`jaxreorient.ObjectSpec`); the
        slip axis is the grasp frame's x axis (along the handle)."""
        return cls(
            T_world_obj=T_world_obj,
            expected_condition=expected_condition,
            standing_axes_obj=spec.standing_axes_obj,
            grasp_axis_obj=np.asarray(spec.T_obj_grasp)[:3, 0],
        )


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class StabilityResult:
    """Scores of B placements with K samples each (host numpy arrays)."""

    fraction: np.ndarray
    """(B,) float64: fraction of the K samples that ended standing as predicted."""
    stable: np.ndarray
    """(B, K) bool: sample ended at rest (or held in the expected cone by its energy,
    :data:`STATUS_ENERGY_IN`) with the expected axis within tolerance of world z."""
    final_condition: np.ndarray
    """(B, K) int32: the condition of S whose axis is closest to world z at rest, if within
    tolerance; -1 otherwise (moving, diverged, pre-filtered, decided by :data:`STATUS_ENERGY_OUT`,
    or in no condition of S)."""
    status: np.ndarray
    """(B, K) int8: one of the ``STATUS_*`` codes."""
    T_world_obj_release: np.ndarray
    """(B, K, 4, 4) the sampled release poses (metres)."""
    T_world_obj_final: np.ndarray
    """(B, K, 4, 4) final poses (the release pose where not simulated or diverged)."""
    settle_step: np.ndarray
    """(B, K) int32: step at whose chunk end the sample was found at rest; -1 if never."""
    n_decided_analytically: int = _static()
    """Placements whose K samples were all decided by the pre-filter (none simulated)."""
    n_samples_simulated: int = _static()
    """Samples that went to the physics backend."""
    steps_run: int = _static()
    """Physics steps of the longest-running sample (early termination stops before ``steps``)."""
    backend: str = _static()
    """The backend that ran: ``"mjx"`` or ``"mujoco"``."""
    batch_sizes: tuple[int, ...] = _static()
    """Samples stepped together: MJX, the padded batch of each stage; C, the samples rolled per chunk."""


def default_backend() -> str:
    """``"mjx"`` when JAX's default backend is an accelerator, else ``"mujoco"`` (faster on a CPU)."""
    return "mjx" if jax.default_backend() in ("gpu", "cuda", "rocm", "tpu") else "mujoco"


# ---- the model ----------------------------------------------------------------------------------
@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class _Body:
    """The rolled-out body as the release and labelling kernels need it (object frame, metres)."""

    geom_type: jax.Array  # (G,) int32 mjtGeom code
    geom_size: jax.Array  # (G, 3) MuJoCo half-sizes
    geom_pos_obj: jax.Array  # (G, 3)
    R_obj_geom: jax.Array  # (G, 3, 3)
    com_obj: jax.Array  # (3,) centre of mass
    mass: jax.Array  # () kg
    I_obj: jax.Array  # (3, 3) inertia about the COM, object axes (kg m^2)
    gravity: jax.Array  # () m/s^2, magnitude (along -z)


def _load_model(model_xml_or_mjmodel: Any, body: str, config: StabilityConfig):
    """A private copy of the model with the config's solver settings, the body's id and geometry."""
    import mujoco

    if isinstance(model_xml_or_mjmodel, str):
        try:
            m = mujoco.MjModel.from_xml_string(model_xml_or_mjmodel)
        except Exception as e:  # MuJoCo raises its own error type; name the cause
            raise ValueError(f"could not compile the stability model XML: {e}") from e
    elif isinstance(model_xml_or_mjmodel, mujoco.MjModel):
        m = copy.deepcopy(model_xml_or_mjmodel)  # the solver settings below must not touch the caller's
    else:
        raise ValueError(f"model must be MJCF text or a mujoco.MjModel, got {type(model_xml_or_mjmodel).__name__}")
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    if b < 0:
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(m.nbody)]
        raise ValueError(f"model has no body named {body!r}; bodies: {names}")
    if not (m.nq == 7 and m.nv == 6 and m.njnt == 1 and m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
            and m.jnt_bodyid[0] == b and m.body_parentid[b] == 0 and m.na == 0):
        raise ValueError(
            f"the stability model must hold only the object: one free body {body!r} on the world "
            f"(got nq={m.nq}, nv={m.nv}, njnt={m.njnt}, na={m.na})"
        )
    if np.any(m.body_parentid[1:] == b):
        raise ValueError(f"body {body!r} must have no child bodies (put all its geoms on the body)")
    # Only colliding geoms touch the table: visual-only geoms take no part in seating or energy.
    gids = np.flatnonzero((m.geom_bodyid == b) & ((m.geom_contype != 0) | (m.geom_conaffinity != 0)))
    if gids.size == 0:
        raise ValueError(f"body {body!r} has no colliding geoms")
    bad = [int(t) for t in m.geom_type[gids] if int(t) not in _SUPPORTED_GEOMS]
    if bad:
        raise ValueError(f"body {body!r} has geom types {bad}; supported: {sorted(_SUPPORTED_GEOMS.values())}")
    grav = np.asarray(m.opt.gravity, np.float64)
    if not (abs(grav[0]) < 1e-12 and abs(grav[1]) < 1e-12 and grav[2] < 0):
        raise ValueError(f"gravity must point along -z, got {grav.tolist()}")
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    world = np.flatnonzero((m.geom_bodyid == 0) & (m.geom_type == _GEOM_PLANE))
    on_table = [g for g in world if abs(d.geom_xpos[g, 2]) < 1e-9 and d.geom_xmat[g].reshape(3, 3)[2, 2] > 1 - 1e-9]
    if not on_table:
        raise ValueError("the stability model needs the table as a plane geom at z = 0 with normal +z")

    m.opt.timestep = config.timestep
    m.opt.iterations = config.iterations
    m.opt.ls_iterations = config.ls_iterations
    dsbl = mujoco.mjtDisableBit
    m.opt.disableflags = int(m.opt.disableflags) | int(dsbl.mjDSBL_AUTORESET)  # let divergence show as NaN
    if config.eulerdamp:
        m.opt.disableflags = int(m.opt.disableflags) & ~int(dsbl.mjDSBL_EULERDAMP)
    else:
        m.opt.disableflags = int(m.opt.disableflags) | int(dsbl.mjDSBL_EULERDAMP)

    R_obj_geom = np.zeros((gids.size, 3, 3))
    for i, g in enumerate(gids):
        mujoco.mju_quat2Mat(R_obj_geom[i].reshape(9), m.geom_quat[g])
    R_obj_inertial = np.zeros(9)
    mujoco.mju_quat2Mat(R_obj_inertial, m.body_iquat[b])
    R_obj_inertial = R_obj_inertial.reshape(3, 3)
    geo = _Body(
        geom_type=np.asarray(m.geom_type[gids], np.int32),
        geom_size=np.asarray(m.geom_size[gids], np.float64),
        geom_pos_obj=np.asarray(m.geom_pos[gids], np.float64),
        R_obj_geom=R_obj_geom,
        com_obj=np.asarray(m.body_ipos[b], np.float64),
        mass=np.float64(m.body_mass[b]),
        I_obj=R_obj_inertial @ np.diag(m.body_inertia[b]) @ R_obj_inertial.T,
        gravity=np.float64(-grav[2]),
    )
    # Lipschitz constant of the COM height over the up direction: farthest body point from the COM.
    reach = float(np.max(np.linalg.norm(geo.geom_pos_obj - geo.com_obj, axis=1) + m.geom_rbound[gids]))
    return m, geo, reach


# ---- geometry kernels (one pose) ----------------------------------------------------------------
def _lowest_z_obj(up_obj: jax.Array, geo: _Body) -> jax.Array:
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
        [t == _GEOM_BOX, t == _GEOM_SPHERE, t == _GEOM_CAPSULE, t == _GEOM_CYLINDER],
        [box, sphere, capsule, cylinder],
        ellipsoid,
    )
    return jnp.min(geo.geom_pos_obj @ up_obj - extent)


def _com_height(up_obj: jax.Array, geo: _Body) -> jax.Array:
    """Height (metres) of the COM above the table when resting with world up = ``up_obj`` (3,)."""
    return up_obj @ geo.com_obj - _lowest_z_obj(up_obj, geo)


_com_heights = jax.jit(jax.vmap(_com_height, in_axes=(0, None)))


def _seat_heights_one(T_world_obj: jax.Array, geo: _Body):
    """World heights (metres) of the lowest body point and of the lowest corner of the body's
    axis-aligned bounding box in the object frame (what ``ObjectSpec.resting_pose`` seats) for one
    pose ``T_world_obj`` (4, 4)."""
    eye = jnp.eye(3, dtype=T_world_obj.dtype)
    lo = jax.vmap(lambda e: _lowest_z_obj(e, geo))(eye)  # (3,) box [lo, hi] per object axis
    hi = -jax.vmap(lambda e: _lowest_z_obj(-e, geo))(eye)
    up = T_world_obj[2, :3]
    box_lowest = jnp.sum(jnp.minimum(up * lo, up * hi))
    return T_world_obj[2, 3] + _lowest_z_obj(up, geo), T_world_obj[2, 3] + box_lowest


_seat_heights = jax.jit(jax.vmap(_seat_heights_one, in_axes=(0, None)))


def _cap_directions(axis_obj: np.ndarray, polar: np.ndarray, n_az: int) -> np.ndarray:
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


def _min_com_height_in_cap(axis_obj: np.ndarray, tol_rad: float, geo: _Body, reach: float) -> float:
    """Lower bound (metres) of the COM height over all up directions within ``tol_rad`` of
    ``axis_obj`` (3,): a polar grid of the cap minus the Lipschitz bound of the grid's gaps."""
    n_ring, n_az = 8, 48
    u = _cap_directions(axis_obj, tol_rad * np.arange(n_ring + 1) / n_ring, n_az)
    h = _com_heights(jnp.asarray(u), geo)
    gap = tol_rad / (2 * n_ring) + np.sin(tol_rad) * np.pi / n_az  # farthest cap point from the grid
    return float(np.min(np.asarray(h))) - reach * gap


def _min_com_height_on_rim(axis_obj: np.ndarray, tol_rad: float, geo: _Body, reach: float) -> float:
    """Lower bound (metres) of the COM height over the up directions exactly ``tol_rad`` from
    ``axis_obj`` (3,), the rim that a sample must cross to leave the cap: a fine azimuth grid minus
    the Lipschitz bound of its gaps."""
    n_az = 192
    h = _com_heights(jnp.asarray(_cap_directions(axis_obj, np.array([tol_rad]), n_az)), geo)
    return float(np.min(np.asarray(h))) - reach * np.sin(tol_rad) * np.pi / n_az


def _state_energy(qpos, qvel, com_obj, I_obj, mass, gravity, xp=jnp):
    """Energy and up direction of free-body states, for numpy (C backend) and jax (MJX) alike.

    Args: ``qpos`` (N, 7) (position, quaternion wxyz), ``qvel`` (N, 6) (MuJoCo free joint: origin
    velocity in the world, angular velocity in the body frame), ``com_obj`` (3,), ``I_obj`` (3, 3)
    about the COM (kg m^2), ``mass`` (kg), ``gravity`` (m/s^2).

    Returns the energy (potential + kinetic) as a COM height (N,) (metres above z = 0) and the
    world up direction in the object frame ``up_obj`` (N, 3).
    """
    q = qpos[:, 3:7] / xp.linalg.norm(qpos[:, 3:7], axis=1, keepdims=True)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = xp.stack([
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)  # (N, 3, 3) R_world_obj
    w_obj = qvel[:, 3:6]
    v_com = qvel[:, :3] + xp.einsum("nij,nj->ni", R, xp.cross(w_obj, com_obj[None]))
    kinetic = 0.5 * mass * xp.sum(v_com * v_com, axis=1) + 0.5 * xp.einsum("ni,ij,nj->n", w_obj, I_obj, w_obj)
    z_com = qpos[:, 2] + R[:, 2] @ com_obj
    return z_com + kinetic / (mass * gravity), R[:, 2]


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class _Decide:
    """Per-sample in-flight decision inputs (one row per simulated sample; see :func:`_decide`)."""

    h_out: Any  # (N,) energy height below which the expected condition is out of reach (-inf: off)
    axes_obj: Any  # (M, 3) unit axes of the conditions of S
    h_keep: Any  # (M,) energy height below which a sample inside a condition's cone never leaves it (-inf: off)
    cos_tol: Any  # () cosine of the standing tolerance
    com_obj: Any  # (3,)
    I_obj: Any  # (3, 3)
    mass: Any  # ()
    gravity: Any  # ()

    def rows(self, idx, xp=np):
        return dataclasses.replace(self, h_out=xp.asarray(self.h_out[idx]))


def _decide(qpos, qvel, v_max, w_max, lin, ang, dec: _Decide, xp=jnp):
    """Outcome (N,) int8 of each sample at a chunk end: diverged, at rest, decided by energy, or
    still moving (:data:`STATUS_NOT_SETTLED`). ``v_max``, ``w_max`` (N,): the largest origin and
    angular speeds over the chunk; ``lin``, ``ang``: the rest tolerances."""
    finite = _sane(qpos, xp) & _sane(qvel, xp)
    rest = finite & (v_max < lin) & (w_max < ang)
    safe_q = xp.where(finite[:, None], qpos, xp.asarray([0, 0, 0, 1, 0, 0, 0], qpos.dtype))
    safe_v = xp.where(finite[:, None], qvel, xp.zeros((), qvel.dtype))
    e_h, up_obj = _state_energy(safe_q, safe_v, dec.com_obj, dec.I_obj, dec.mass, dec.gravity, xp)
    # Trapped in some condition's cone (they do not overlap): it ends resting there, labelled by it.
    keep = finite & xp.any((up_obj @ dec.axes_obj.T >= dec.cos_tol) & (e_h[:, None] < dec.h_keep[None]), axis=1)
    out = finite & (e_h < dec.h_out)
    return xp.select([~finite, rest, keep, out],
                     [STATUS_DIVERGED, STATUS_SETTLED, STATUS_ENERGY_IN, STATUS_ENERGY_OUT],
                     STATUS_NOT_SETTLED).astype(xp.int8)


def _quat_wxyz_from_R(R: jax.Array) -> jax.Array:
    """(3, 3) rotation -> (4,) unit quaternion wxyz (Shepperd: branch on the largest component)."""
    tr = jnp.trace(R)
    cands = jnp.stack([
        jnp.array([1.0 + tr, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]),
        jnp.array([R[2, 1] - R[1, 2], 1.0 + R[0, 0] - R[1, 1] - R[2, 2], R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]]),
        jnp.array([R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1.0 - R[0, 0] + R[1, 1] - R[2, 2], R[1, 2] + R[2, 1]]),
        jnp.array([R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1.0 - R[0, 0] - R[1, 1] + R[2, 2]]),
    ])
    k = jnp.argmax(jnp.array([tr, R[0, 0], R[1, 1], R[2, 2]]))
    q = cands[k]
    q = q / jnp.linalg.norm(q)
    return jnp.where(q[0] < 0, -q, q)


def _R_from_quat_wxyz(quat_wxyz: jax.Array) -> jax.Array:
    """(4,) quaternion wxyz (normalised here; zero -> identity) -> (3, 3) rotation."""
    n = jnp.linalg.norm(quat_wxyz)
    ok = n > 1e-12
    w, x, y, z = jnp.where(ok, quat_wxyz / jnp.where(ok, n, 1.0), jnp.array([1.0, 0.0, 0.0, 0.0], quat_wxyz.dtype))
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _make_T(R: jax.Array, t: jax.Array) -> jax.Array:
    return jnp.eye(4, dtype=R.dtype).at[:3, :3].set(R).at[:3, 3].set(t)


# ---- release (one sample) and its batch wrapper -------------------------------------------------
def _release_one(z: jax.Array, T_world_obj: jax.Array, grasp_axis_obj: jax.Array, noise: ReleaseNoise, geo: _Body):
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
    t_z = height - _lowest_z_obj(R[2], geo)
    t = jnp.concatenate([t_xy, t_z[None]])
    v_com = noise.lin_vel_std_mps * z[4:7]
    w_world = noise.ang_vel_std_radps * z[7:10]
    v_origin = v_com + jnp.cross(w_world, -(R @ geo.com_obj))
    qpos = jnp.concatenate([t, _quat_wxyz_from_R(R)])
    qvel = jnp.concatenate([v_origin, R.T @ w_world])
    I_world = R @ geo.I_obj @ R.T
    kinetic = 0.5 * geo.mass * (v_com @ v_com) + 0.5 * w_world @ I_world @ w_world
    energy_height = (R @ geo.com_obj)[2] + t_z + kinetic / (geo.mass * geo.gravity)
    return qpos, qvel, _make_T(R, t), energy_height


@jax.jit
def _release_batch(z, T_world_obj, grasp_axis_obj, noise, geo):
    """vmap of :func:`_release_one` over B placements (``T_world_obj`` (B, 4, 4)) x K samples
    (``z`` (B, K, 11) standard draws)."""
    per_sample = jax.vmap(_release_one, in_axes=(0, None, None, None, None))
    return jax.vmap(per_sample, in_axes=(0, 0, None, None, None))(z, T_world_obj, grasp_axis_obj, noise, geo)


def _standard_draws(key: jax.Array, B: int, K: int) -> np.ndarray:
    """(B, K, 11) standard draws for :func:`_release_one`, from numpy's PCG64 seeded with the
    key's data: same key, same draws, on every backend. Drawn on the host because a jitted
    threefry draw costs seconds of compile per batch shape on a CPU.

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


# ---- labelling (one sample) ---------------------------------------------------------------------
def _label_one(qpos: jax.Array, at_rest: jax.Array, expected: jax.Array, standing_axes_obj: jax.Array,
               standing_tol_rad: jax.Array):
    """Label one final state: ``qpos`` (7,), ``at_rest`` () bool, ``expected`` () int.

    Returns ``stable`` () bool and ``final_condition`` () int32 (-1: none). Non-finite states are
    never stable.
    """
    finite = jnp.all(jnp.isfinite(qpos))
    R = _R_from_quat_wxyz(jnp.where(finite, qpos[3:], jnp.array([1.0, 0.0, 0.0, 0.0], qpos.dtype)))
    cos_up = standing_axes_obj @ R[2]  # (M,) cosine of each condition's axis with world z
    cos_tol = jnp.cos(standing_tol_rad)
    ok = finite & at_rest
    stable = ok & (cos_up[expected] >= cos_tol)
    best = jnp.argmax(cos_up)
    final_condition = jnp.where(ok & (cos_up[best] >= cos_tol), best, -1).astype(jnp.int32)
    return stable, final_condition


def _pose_from_qpos(qpos: jax.Array) -> jax.Array:
    """(7,) free-joint qpos (position, quaternion wxyz) -> (4, 4) ``T_world_obj``."""
    return _make_T(_R_from_quat_wxyz(qpos[3:]), qpos[:3])


@jax.jit
def _label_batch(qpos, at_rest, expected, standing_axes_obj, standing_tol_rad):
    """vmap of :func:`_label_one` over (B, K) samples: ``qpos`` (B, K, 7), ``at_rest`` (B, K),
    ``expected`` (B,). Also returns the final poses ``T_world_obj`` (B, K, 4, 4)."""
    per_sample = jax.vmap(_label_one, in_axes=(0, 0, None, None, None))
    stable, final_condition = jax.vmap(per_sample, in_axes=(0, 0, 0, None, None))(
        qpos, at_rest, expected, standing_axes_obj, standing_tol_rad)
    return stable, final_condition, jax.vmap(jax.vmap(_pose_from_qpos))(qpos)


# ---- backend: MJX -------------------------------------------------------------------------------
def _mjx_chunk_one(mx, d, chunk_steps: int):
    """``chunk_steps`` MJX steps of one rollout; returns the new data and the largest origin speed
    (m/s) and angular speed (rad/s) seen over the chunk."""
    from mujoco import mjx

    def step(carry, _):
        d, v_max, w_max = carry
        d = mjx.step(mx, d)
        v_max = jnp.maximum(v_max, jnp.linalg.norm(d.qvel[:3]))
        w_max = jnp.maximum(w_max, jnp.linalg.norm(d.qvel[3:]))
        return (d, v_max, w_max), None

    zero = jnp.zeros((), d.qvel.dtype)
    (d, v_max, w_max), _ = jax.lax.scan(step, (d, zero, zero), None, length=chunk_steps)
    return d, v_max, w_max


@jax.jit
def _mjx_init(mx, qpos, qvel):
    """Batched MJX data (N,) from ``qpos`` (N, 7) and ``qvel`` (N, 6)."""
    from mujoco import mjx

    d0 = mjx.make_data(mx)
    return jax.vmap(lambda q, v: d0.replace(qpos=q, qvel=v))(qpos, qvel)


@functools.partial(jax.jit, static_argnames=("chunk_steps", "n_chunks"))
def _mjx_stage(mx, d, outcome, settle_step, chunk, rest_lin_vel, rest_ang_vel, dec, min_active, *,
               chunk_steps: int, n_chunks: int):
    """Roll the batch ``d`` (N,) chunk by chunk from chunk index ``chunk`` () until every sample is
    decided (:func:`_decide`), ``n_chunks`` chunks have run, or at most ``min_active`` () samples
    are still moving (the caller then compacts them into a smaller batch).

    ``outcome`` (N,) int8 (:data:`STATUS_NOT_SETTLED` while moving) and ``settle_step`` (N,) int32
    (-1: not yet) carry over between stages; returns them updated with ``d`` and the chunk index."""
    n = outcome.shape[0]
    step_chunk = jax.vmap(_mjx_chunk_one, in_axes=(None, 0, None))

    def cond(carry):
        i, _, outcome, _ = carry
        n_active = jnp.sum(outcome == STATUS_NOT_SETTLED)
        return (i < n_chunks) & (n_active > 0) & (n_active > min_active)

    def body(carry):
        i, d, outcome, settle_step = carry
        moving = outcome == STATUS_NOT_SETTLED
        d_new, v_max, w_max = step_chunk(mx, d, chunk_steps)
        new = _decide(d_new.qpos, d_new.qvel, v_max, w_max, rest_lin_vel, rest_ang_vel, dec)
        # Freeze decided samples, as the C backend stops rolling them: same semantics on both.
        d = jax.tree_util.tree_map(
            lambda old, nw: jnp.where(moving.reshape((n,) + (1,) * (nw.ndim - 1)), nw, old), d, d_new
        )
        resting = (new == STATUS_SETTLED) | (new == STATUS_ENERGY_IN)
        settle_step = jnp.where(moving & resting, (i + 1) * chunk_steps, settle_step)
        return i + 1, d, jnp.where(moving, new, outcome), settle_step

    chunk, d, outcome, settle_step = jax.lax.while_loop(cond, body, (chunk, d, outcome, settle_step))
    return d, outcome, settle_step, chunk


@functools.partial(jax.jit, static_argnames=("size",))
def _mjx_gather(d, rows, *, size: int):
    """The samples ``rows`` (size,) of the batch ``d``: a compacted batch of ``size``."""
    return jax.tree_util.tree_map(lambda x: x[rows], d)


def _sane(x, xp=jnp):
    """(N, n) -> (N,) bool: finite and within MuJoCo's mjMAXVAL (1e10), beyond which MuJoCo
    itself calls a state unstable (with auto-reset off it keeps integrating huge values)."""
    with np.errstate(invalid="ignore"):
        return xp.all(xp.isfinite(x) & (xp.abs(x) < _MAX_STATE), axis=1)


def _pad_rows(x: np.ndarray, min_rows: int = 8) -> np.ndarray:
    """``x`` (N, ...) padded to ``_bucket(N, min_rows)`` rows by repeating row 0 (a valid input)."""
    n = x.shape[0]
    return np.concatenate([x, np.repeat(x[:1], _bucket(n, min_rows) - n, axis=0)])


def _bucket(n: int, min_batch: int) -> int:
    """Padded batch size for ``n`` samples: at least ``min_batch``, at most 25% waste, few shapes."""
    n = max(n, min_batch)
    step = 1 << max(int(math.floor(math.log2(n))) - 2, 0)
    return -(-n // step) * step


def _x64(enabled: bool):
    """Context manager pinning JAX's x64 flag (``jax.enable_x64``; older JAX: ``jax.experimental``)."""
    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(enabled)
    from jax import experimental

    return experimental.enable_x64() if enabled else experimental.disable_x64()


def _run_mjx(m, qpos: np.ndarray, qvel: np.ndarray, dec: _Decide, config: StabilityConfig):
    """All N samples (``qpos`` (N, 7), ``qvel`` (N, 6), decision inputs ``dec``) in MJX batches
    padded to buckets; once at most a quarter of a batch is still moving, the moving samples
    continue in a smaller batch, so decided samples stop costing steps (as in the C backend) at the
    price of one compile per size. Returns final ``qpos`` (N, 7), ``outcome`` (N,) int8,
    ``settle_step`` (N,), the steps run and the batch sizes."""
    from mujoco import mjx

    n = qpos.shape[0]
    n_chunks = config.steps // config.chunk_steps
    dtype = np.float64 if config.mjx_float64 else np.float32
    qpos_f = qpos.astype(np.float64).copy()
    outcome_out = np.full(n, STATUS_NOT_SETTLED, np.int8)
    settle_out = np.full(n, -1, np.int32)
    sizes = []
    dec = dataclasses.replace(dec, **{f.name: np.asarray(getattr(dec, f.name), dtype) for f in dataclasses.fields(dec)})
    # MJX must trace with one float width throughout: pin x64 to the requested width.
    with _x64(config.mjx_float64):
        mx = mjx.put_model(m, impl="jax")
        size = _bucket(n, config.mjx_min_batch)
        # rows: which sample each batch row holds; padding rows repeat sample 0 and start decided.
        rows = np.concatenate([np.arange(n), np.zeros(size - n, np.int64)])
        d = _mjx_init(mx, jnp.asarray(qpos[rows].astype(dtype)), jnp.asarray(qvel[rows].astype(dtype)))
        real = np.arange(size) < n
        outcome = jnp.asarray(np.where(real, STATUS_NOT_SETTLED, STATUS_SETTLED).astype(np.int8))
        settle_step = jnp.full(size, -1, jnp.int32)
        chunk = jnp.int32(0)
        lin, ang = dtype(config.rest_lin_vel_mps), dtype(config.rest_ang_vel_radps)
        while True:
            sizes.append(size)
            can_shrink = config.mjx_compact and size > config.mjx_min_batch
            d, outcome, settle_step, chunk = _mjx_stage(
                mx, d, outcome, settle_step, chunk, lin, ang, dec.rows(rows, jnp),
                np.int32(size // 4 if can_shrink else 0), chunk_steps=config.chunk_steps, n_chunks=n_chunks)
            q_h, out_h, settle_h = (np.asarray(a) for a in jax.device_get((d.qpos, outcome, settle_step)))
            # Record the real rows (decided rows are frozen, so rewriting them later is harmless).
            qpos_f[rows[real]] = q_h[real]
            outcome_out[rows[real]] = out_h[real]
            settle_out[rows[real]] = settle_h[real]
            active = np.flatnonzero(real & (out_h == STATUS_NOT_SETTLED))
            if active.size == 0 or int(chunk) >= n_chunks:
                break
            size = _bucket(active.size, config.mjx_min_batch)
            sel = np.concatenate([active, np.repeat(active[:1], size - active.size)])
            d = _mjx_gather(d, jnp.asarray(sel), size=size)
            rows = rows[sel]
            real = np.arange(size) < active.size  # repeated rows start decided: out of the loop
            outcome = jnp.asarray(np.where(real, STATUS_NOT_SETTLED, STATUS_SETTLED).astype(np.int8))
            settle_step = jnp.full(size, -1, jnp.int32)
    return qpos_f, outcome_out, settle_out, int(chunk) * config.chunk_steps, tuple(sizes)


# ---- backend: MuJoCo C rollout ------------------------------------------------------------------
def _rollout_states(m, qpos: np.ndarray, qvel: np.ndarray):
    """``mujoco.rollout`` initial states (N, nstate) (mjSTATE_FULLPHYSICS) from ``qpos`` (N, 7) and
    ``qvel`` (N, 6), and the slices of qpos and qvel in a state row."""
    import mujoco

    spec = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d = mujoco.MjData(m)
    nstate = mujoco.mj_stateSize(m, spec)
    template = np.zeros(nstate)
    mujoco.mj_getState(m, d, template, spec)
    qpos_sl = slice(mujoco.mj_stateSize(m, int(mujoco.mjtState.mjSTATE_TIME)),
                    mujoco.mj_stateSize(m, int(mujoco.mjtState.mjSTATE_TIME | mujoco.mjtState.mjSTATE_QPOS)))
    qvel_sl = slice(qpos_sl.stop, qpos_sl.stop + m.nv)
    state = np.repeat(template[None], qpos.shape[0], axis=0)
    state[:, qpos_sl] = qpos
    state[:, qvel_sl] = qvel
    # The slices follow mjtState's documented order; check them once through MuJoCo's own getter.
    d.qpos[:], d.qvel[:] = qpos[0], qvel[0]
    check = np.zeros(nstate)
    mujoco.mj_getState(m, d, check, spec)
    if not np.array_equal(check, state[0]):
        raise RuntimeError("unexpected mjSTATE_FULLPHYSICS layout in this MuJoCo version")
    return state, qpos_sl, qvel_sl


def _run_mujoco(m, qpos: np.ndarray, qvel: np.ndarray, dec: _Decide, config: StabilityConfig):
    """All N samples (``qpos`` (N, 7), ``qvel`` (N, 6), decision inputs ``dec``) through
    ``mujoco.rollout`` on a thread pool, one chunk of steps at a time, re-rolling only the samples
    still moving. Returns final ``qpos`` (N, 7), ``outcome`` (N,) int8, ``settle_step`` (N,), steps
    run and samples per chunk."""
    import mujoco
    from mujoco import rollout

    n = qpos.shape[0]
    state, qpos_sl, qvel_sl = _rollout_states(m, qpos, qvel)
    qpos_f = qpos.astype(np.float64).copy()
    outcome = np.full(n, STATUS_NOT_SETTLED, np.int8)
    settle_step = np.full(n, -1, np.int32)
    active = np.arange(n)
    nthread = config.threads or os.cpu_count() or 1
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    steps_run = 0
    sizes = []
    with rollout.Rollout(nthread=nthread) as pool:
        for c in range(config.steps // config.chunk_steps):
            if active.size == 0:
                break
            sizes.append(int(active.size))
            traj, _ = pool.rollout(m, datas, state[active], nstep=config.chunk_steps)  # (n, chunk, nstate)
            steps_run = (c + 1) * config.chunk_steps
            end = traj[:, -1]
            vel = traj[:, :, qvel_sl]
            with np.errstate(invalid="ignore", over="ignore"):
                v_max = np.linalg.norm(vel[:, :, :3], axis=2).max(axis=1)
                w_max = np.linalg.norm(vel[:, :, 3:6], axis=2).max(axis=1)
                new = _decide(end[:, qpos_sl], end[:, qvel_sl], v_max, w_max, config.rest_lin_vel_mps,
                              config.rest_ang_vel_radps, dec.rows(active), np)
            state[active] = end
            qpos_f[active] = end[:, qpos_sl]
            outcome[active] = new
            settle_step[active[(new == STATUS_SETTLED) | (new == STATUS_ENERGY_IN)]] = steps_run
            active = active[new == STATUS_NOT_SETTLED]
    return qpos_f, outcome, settle_step, steps_run, tuple(sizes)


# ---- public entry -------------------------------------------------------------------------------
def _as_key(key_or_seed: Any, B: int | None = None) -> jax.Array:
    """One ``jax.random`` key (), or with ``B`` also a batch of B typed keys (B,) (one per placement)."""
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


def _check_placements(placements: Placements, geo: _Body, seat_tol_m: float):
    if not isinstance(placements, Placements):
        raise ValueError(f"placements must be a stability.Placements, got {type(placements).__name__}")
    T = np.asarray(placements.T_world_obj, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] < 1:
        raise ValueError(f"T_world_obj must have shape (B, 4, 4) with B >= 1, got {T.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(T), axis=(1, 2)))
    if bad.size:
        raise ValueError(f"T_world_obj contains NaN or inf at placements {bad[:10].tolist()}")
    R = T[:, :3, :3]
    orth = np.abs(np.einsum("bji,bjk->bik", R, R) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((orth > 1e-5) | (np.linalg.det(R) < 0) | (np.abs(T[:, 3] - [0, 0, 0, 1]).max(axis=1) > 1e-9))
    if bad.size:
        raise ValueError(
            f"T_world_obj must be rigid transforms (orthonormal rotation, det +1, last row [0, 0, 0, 1]); "
            f"placements {bad[:10].tolist()} are not (first: {T[bad[0]].tolist()})"
        )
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
    lowest, box_lowest = (np.asarray(a)[: T.shape[0]] for a in _seat_heights(jnp.asarray(_pad_rows(T)), geo))
    bad = np.flatnonzero((lowest < -seat_tol_m) | ((np.abs(lowest) > seat_tol_m) & (np.abs(box_lowest) > seat_tol_m)))
    if bad.size:
        raise ValueError(
            f"placements must rest on the table (lowest point of the body or of its bounding box within "
            f"{seat_tol_m} m of z = 0); placements {bad[:10].tolist()} have their lowest point at "
            f"z = {np.round(lowest[bad[:10]], 4).tolist()} m"
        )
    return T, cond.astype(np.int32), axes, g / np.linalg.norm(g)


class _Released(NamedTuple):
    """The model, the validated placements and their release samples (see :func:`_release`)."""

    m: Any  # mujoco.MjModel with the config's solver settings
    geo_np: _Body  # host arrays
    geo: _Body  # device arrays
    reach: float  # metres, farthest body point from the COM
    T: np.ndarray  # (B, 4, 4) placements
    cond: np.ndarray  # (B,) int32 expected conditions
    axes: np.ndarray  # (M, 3) unit axes of S
    qpos: np.ndarray  # (B, K, 7)
    qvel: np.ndarray  # (B, K, 6)
    T_release: np.ndarray  # (B, K, 4, 4)
    energy_height: np.ndarray  # (B, K) metres


def _release(model_xml_or_mjmodel: Any, placements: Placements, key_or_seed: Any, config: StabilityConfig,
             body: str) -> _Released:
    """Load the model, validate the placements and draw the K release samples of each: the part of
    :func:`score` before physics (also the benchmark's plain-rollout peer starts here)."""
    m, geo_np, reach = _load_model(model_xml_or_mjmodel, body, config)
    geo = jax.tree_util.tree_map(jnp.asarray, geo_np)
    T, cond, axes, grasp_axis = _check_placements(placements, geo, config.seat_tol_m)
    B, K = T.shape[0], config.samples
    key = _as_key(key_or_seed, B)
    # The small jitted kernels see B padded to a bucket (fewer compiled shapes); rows >= B are dropped.
    qpos, qvel, T_release, energy_height = (np.asarray(a)[:B] for a in jax.device_get(_release_batch(
        jnp.asarray(_pad_rows(_standard_draws(key, B, K))), jnp.asarray(_pad_rows(T)), jnp.asarray(grasp_axis),
        config.noise, geo)))
    return _Released(m, geo_np, geo, reach, T, cond, axes, qpos, qvel, T_release, energy_height)


def score(model_xml_or_mjmodel: Any, placements: Placements, key_or_seed: Any,
          config: StabilityConfig | None = None, backend: str | None = None, *,
          body: str = "object") -> StabilityResult:
    """Score B placements by releasing each K times onto the table and simulating.

    Args:
      model_xml_or_mjmodel: MJCF text or a ``mujoco.MjModel`` holding only the object (free body
        ``body``, frame = object frame, primitive geoms) and the table as a plane at z = 0.
      placements: :class:`Placements`: ``T_world_obj`` (B, 4, 4), ``expected_condition`` (B,),
        ``standing_axes_obj`` (M, 3), ``grasp_axis_obj`` (3,).
      key_or_seed: int seed or a ``jax.random`` key; same key, same release samples on both backends.
        Or B typed keys (B,), one per placement: a placement's samples then depend only on its key,
        so its score does not depend on which other placements share the call.
      config: :class:`StabilityConfig` (default: ``StabilityConfig()``).
      backend: ``"mjx"``, ``"mujoco"`` or None (:func:`default_backend`).
      body: name of the object's body in the model.

    Returns:
      :class:`StabilityResult` with per-placement ``fraction`` (B,) and per-sample labels and poses.

    Raises:
      ValueError: bad shapes, non-rigid or non-finite poses, poses off the table, bad config
        values (e.g. ``samples`` < 1), an unsuitable model, or an unknown backend.
    """
    config = StabilityConfig() if config is None else config
    if not isinstance(config, StabilityConfig):
        raise ValueError(f"config must be a StabilityConfig, got {type(config).__name__}")
    config.validate()
    backend = default_backend() if backend is None else backend
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
    r = _release(model_xml_or_mjmodel, placements, key_or_seed, config, body)
    m, geo_np, geo, reach, T, cond, axes = r.m, r.geo_np, r.geo, r.reach, r.T, r.cond, r.axes
    qpos, qvel, T_release, energy_height = r.qpos, r.qvel, r.T_release, r.energy_height
    B, K = T.shape[0], config.samples
    need_cap = config.prefilter or config.energy_stop
    h_cap = np.array([_min_com_height_in_cap(a, config.standing_tol_rad, geo, reach) for a in axes]) if need_cap \
        else np.full(len(axes), -np.inf)
    if config.prefilter:
        decided = energy_height < (h_cap[cond] - config.prefilter_margin_m)[:, None]  # (B, K)
    else:
        decided = np.zeros((B, K), bool)

    sim = np.flatnonzero(~decided.reshape(-1))
    qpos_final = np.asarray(qpos, np.float64).reshape(B * K, 7).copy()
    outcome = np.full(B * K, STATUS_NOT_SETTLED, np.int8)
    settle_step = np.full(B * K, -1, np.int32)
    steps_run, sizes = 0, ()
    if sim.size:
        if config.energy_stop:
            h_rim = np.array([_min_com_height_on_rim(a, config.standing_tol_rad, geo, reach) for a in axes])
            h_out, h_keep = h_cap[np.repeat(cond, K)[sim]] - config.prefilter_margin_m, h_rim - config.trap_margin_m
        else:
            h_out, h_keep = np.full(sim.size, -np.inf), np.full(len(axes), -np.inf)
        dec = _Decide(h_out=h_out, axes_obj=axes, h_keep=h_keep,
                      cos_tol=np.float64(np.cos(config.standing_tol_rad)), com_obj=geo_np.com_obj,
                      I_obj=geo_np.I_obj, mass=geo_np.mass, gravity=geo_np.gravity)
        run = _run_mjx if backend == "mjx" else _run_mujoco
        q_s, out_s, step_s, steps_run, sizes = run(
            m, qpos.reshape(B * K, 7)[sim].astype(np.float64), qvel.reshape(B * K, 6)[sim].astype(np.float64),
            dec, config)
        qpos_final[sim] = np.where((out_s == STATUS_DIVERGED)[:, None], qpos_final[sim], q_s)
        outcome[sim], settle_step[sim] = out_s, step_s
    at_rest = (outcome == STATUS_SETTLED) | (outcome == STATUS_ENERGY_IN)

    stable, final_condition, T_final = (np.asarray(a)[:B] for a in jax.device_get(_label_batch(
        jnp.asarray(_pad_rows(qpos_final.reshape(B, K, 7))), jnp.asarray(_pad_rows(at_rest.reshape(B, K))),
        jnp.asarray(_pad_rows(cond)), jnp.asarray(axes), config.standing_tol_rad)))
    status = outcome.copy()
    status[decided.reshape(-1)] = STATUS_PREFILTERED
    stable = np.asarray(stable, bool)
    return StabilityResult(
        fraction=stable.mean(axis=1).astype(np.float64),
        stable=stable,
        final_condition=np.asarray(final_condition, np.int32),
        status=status.reshape(B, K),
        T_world_obj_release=np.asarray(T_release, np.float64),
        T_world_obj_final=np.asarray(T_final, np.float64),
        settle_step=settle_step.reshape(B, K),
        n_decided_analytically=int(np.all(decided, axis=1).sum()),
        n_samples_simulated=int(sim.size),
        steps_run=int(steps_run),
        backend=backend,
        batch_sizes=sizes,
    )

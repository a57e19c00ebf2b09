"""The rollout model: load and check the MJCF (or ``mujoco.MjModel``) that the stability check
rolls out, apply the config's solver settings to a private copy, and extract the body's geometry
as the release, bound and labelling kernels need it (:class:`Body`).

The model holds only the object, a free body whose frame is the object frame, with primitive
colliding geoms, and the table as a plane at z = 0 (``sim.stability_model.stability_mjcf`` builds
one for the simulated objects).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from typing import Any

import jax
import numpy as np

from jaxreorient.stability.types import StabilityConfig

__all__ = [
    "GEOM_PLANE", "GEOM_SPHERE", "GEOM_CAPSULE", "GEOM_ELLIPSOID", "GEOM_CYLINDER", "GEOM_BOX",
    "SUPPORTED_GEOMS", "Body", "load_model",
]

# MuJoCo geom type codes (mjtGeom) the seating and energy bound handle in closed form.
GEOM_SPHERE, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_CYLINDER, GEOM_BOX = 2, 3, 4, 5, 6
GEOM_PLANE = 0
SUPPORTED_GEOMS = {GEOM_SPHERE: "sphere", GEOM_CAPSULE: "capsule", GEOM_ELLIPSOID: "ellipsoid",
                   GEOM_CYLINDER: "cylinder", GEOM_BOX: "box"}
"""mjtGeom code -> name of the body geom types the closed-form kernels handle."""


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class Body:
    """The rolled-out body as the release and labelling kernels need it (object frame, metres)."""

    geom_type: jax.Array  # (G,) int32 mjtGeom code
    geom_size: jax.Array  # (G, 3) MuJoCo half-sizes
    geom_pos_obj: jax.Array  # (G, 3)
    R_obj_geom: jax.Array  # (G, 3, 3)
    com_obj: jax.Array  # (3,) centre of mass
    mass: jax.Array  # () kg
    I_obj: jax.Array  # (3, 3) inertia about the COM, object axes (kg m^2)
    gravity: jax.Array  # () m/s^2, magnitude (along -z)


def load_model(model_xml_or_mjmodel: Any, body: str, config: StabilityConfig):
    """A private copy of the model with the config's solver settings, and the body's geometry.

    Args:
      model_xml_or_mjmodel: MJCF text or a ``mujoco.MjModel`` (never modified).
      body: name of the object's free body.
      config: the solver settings (``timestep``, ``iterations``, ``ls_iterations``, ``eulerdamp``).

    Returns:
      ``(m, geo, reach)``: the ``mujoco.MjModel`` copy, the body's :class:`Body` (host numpy
      arrays), and ``reach`` (metres), the farthest body point from the COM.

    Raises:
      ValueError: the XML does not compile, or the model is not one free body with supported
        colliding geoms above a table plane at z = 0 under gravity along -z.
    """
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
    bad = [int(t) for t in m.geom_type[gids] if int(t) not in SUPPORTED_GEOMS]
    if bad:
        raise ValueError(f"body {body!r} has geom types {bad}; supported: {sorted(SUPPORTED_GEOMS.values())}")
    grav = np.asarray(m.opt.gravity, np.float64)
    if not (abs(grav[0]) < 1e-12 and abs(grav[1]) < 1e-12 and grav[2] < 0):
        raise ValueError(f"gravity must point along -z, got {grav.tolist()}")
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    world = np.flatnonzero((m.geom_bodyid == 0) & (m.geom_type == GEOM_PLANE))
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
    geo = Body(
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

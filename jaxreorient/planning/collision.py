"""Collisions of the arm with the table and the object: sphere models of the links (in the spirit of
cuRobo's), read from the arm's own MJCF, checked in JAX along a plan's whole joint path.

*The model.* Every colliding geom (``contype`` or ``conaffinity`` non-zero) of the bodies below the
arm's base is covered by spheres fixed in the moving frame of the last joint above it
(:class:`ArmSpheres`): a sphere stays a sphere, a capsule or cylinder becomes a row of spheres along
its axis, a box a grid, any other geom a grid over its bounding box. Each sphere's radius covers its
part of the geom, so the spheres hold the whole geom (a conservative model); how far they reach
beyond it is bounded per sphere (``excess_m``: the geom's signed distance at the centre plus the
radius). Joints off the chain (a gripper's fingers) are swept over their ranges, so the spheres
cover every finger opening. Against the table a box is checked exactly, by its eight corners
(points of radius 0, carried like the spheres: a plane meets a convex body first at a vertex or a
rim), and a cylinder by the vertices of the polygons circumscribing its two rims (within 2 mm), not
by their spheres, which reach past the faces (6 mm past the Franka fingertips, 38 mm past a wrist
housing's flat end: a grasp of a thin object, whose fingertips and wrist come near the table,
would otherwise never pass). The spheres of the end-effector site's body and its descendants (the
gripper) are marked ``gripper``.

*The check* (:func:`path_clearance`): the plan's joint path from ``q_start`` through every waypoint
and back to ``q_start`` (the arm comes from and returns to it), each segment between waypoints in
``substeps`` linear steps in joint space and the two long transits (from ``q_start`` and back) in
``transit_substeps``, is checked against the table plane z = 0 (every sphere) and the object's
bounding box at its pose (the object as it lies before the grasp, carried with the hand from the
grasp to the place, as placed after). The gripper is exempt from the object's box from the approach
to the retreat, where it is at the handle by design (a handle lies inside its own box; the
simulation's grasp checks the fingers on the real geometry); its spheres meet the box everywhere
else, and the table everywhere.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.geometry import make_T
from jaxreorient.kinematics import Arm, fk_joint_frames

__all__ = ["ArmSpheres", "with_spheres", "sphere_centres", "clearances", "clearances_jit", "path_configs",
           "path_clearance"]

_SPHERE, _CAPSULE, _CYLINDER, _BOX = 2, 3, 5, 6  # mujoco.mjtGeom values (checked in the tests)
_HINGE_SAMPLE_RAD = 0.2  # largest step between samples of an off-chain hinge's range
_RIM_POINTS = 12  # a cylinder meets the table at a rim: points of the polygon circumscribing each rim
_FAR = 1e3  # metres: the clearance of a pair (point and table, or point and box) that is not checked


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ArmSpheres:
    """Spheres (S of them) covering the arm's colliding geoms, each fixed in one joint frame.

    Attributes:
      centres: (S, 3) centre in its frame, metres.
      radii: (S,) metres (0 for the corner and rim points of :attr:`table`).
      frame: (S,) int32: 0 the base frame, i + 1 joint i's moving frame (as :func:`fk_joint_frames`).
      gripper: (S,) bool: on the end-effector site's body or below it.
      table: (S,) bool: checked against the table (a box's corners and a cylinder's rim points are,
        their spheres are not; the spheres of spheres and capsules are).
      excess_m: (S,) how far the sphere reaches beyond its geom at most, metres (host information).
      geom_names: (S,) name (or ``geom<id>``) of the geom each sphere covers (static).
      num_points: the last ``num_points`` entries are the corner and rim points (static): they
        meet only the table (the spheres hold the geom they stand for, so they meet the object).
    """

    centres: jax.Array
    radii: jax.Array
    frame: jax.Array
    gripper: jax.Array
    table: jax.Array
    excess_m: jax.Array
    geom_names: tuple[str, ...] = dataclasses.field(metadata={"static": True})
    num_points: int = dataclasses.field(default=0, metadata={"static": True})

    @property
    def num_spheres(self) -> int:
        return int(self.radii.shape[0])

    @classmethod
    def from_mjcf(cls, xml_or_path: Any, arm: Arm, sphere_size_m: float = 0.0125) -> "ArmSpheres":
        """Cover the colliding geoms of ``arm``'s bodies in the MJCF model it was read from.

        Args:
          xml_or_path: MJCF text, a path to an MJCF file or a compiled ``mujoco.MjModel``: the model
            ``arm`` came from (:meth:`Arm.from_mjcf`).
          arm: the arm's kinematics (its base body and joints name the chain).
          sphere_size_m: largest half-size of the grid cells covering boxes, metres (smaller: more,
            tighter spheres).

        Raises:
          ValueError: the model lacks the arm's base or joints, a joint off the chain has no range,
            the arm has no colliding geom, or ``sphere_size_m`` is not positive.
        """
        import mujoco

        if not (np.isfinite(sphere_size_m) and sphere_size_m > 0):
            raise ValueError(f"sphere_size_m must be a positive number of metres, got {sphere_size_m!r}")
        model = _load_model(xml_or_path)
        base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, arm.base_body)
        if base < 0:
            raise ValueError(f"the model has no body {arm.base_body!r} (the arm's base)")
        chain = []
        for name in arm.joint_names:
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if j < 0:
                raise ValueError(f"the model has no joint {name!r} (a joint of the arm)")
            chain.append(j)
        site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, arm.ee_site)
        if site < 0:
            raise ValueError(f"the model has no site {arm.ee_site!r} (the arm's end effector)")
        ee_body = int(model.site_bodyid[site])
        frame_of_joint = {j: i + 1 for i, j in enumerate(chain)}

        def ancestors(b):  # b, its parent, ... up to (excluding) the base; None if not below the base
            out = []
            while b != base:
                if b == 0:
                    return None
                out.append(b)
                b = int(model.body_parentid[b])
            return out

        data = mujoco.MjData(model)
        q_arm = np.array([data.qpos[model.jnt_qposadr[j]] for j in chain])
        T_base_frames = _numpy_frames(arm, q_arm)  # (n + 1, 4, 4), the base first
        fields = ("centres", "radii", "excess", "frame", "gripper", "table", "name")
        spheres, pts = ({f: [] for f in fields} for _ in range(2))  # the points go last
        for b in range(1, model.nbody):
            path = ancestors(b)
            if path is None:
                continue
            geoms = [g for g in range(model.body_geomadr[b], model.body_geomadr[b] + model.body_geomnum[b])
                     if model.geom_contype[g] or model.geom_conaffinity[g]]
            if not geoms:
                continue
            frame, free = 0, []  # the frame the body is fixed in, and the joints off the chain above it
            for a in path:
                js = list(range(model.body_jntadr[a], model.body_jntadr[a] + model.body_jntnum[a]))
                on_chain = [j for j in js if j in frame_of_joint]
                free += [j for j in js if j not in frame_of_joint]
                if on_chain:
                    frame = frame_of_joint[on_chain[-1]]
                    break
            for j in free:
                if not model.jnt_limited[j] or model.jnt_type[j] not in (2, 3):
                    raise ValueError(f"joint {model.joint(j).name!r} moves arm geoms but is not on the chain: it "
                                     f"must be a hinge or slide with a range (to sweep the geoms over it)")
            steps = [np.ptp(model.jnt_range[j]) / (sphere_size_m if model.jnt_type[j] == 2 else _HINGE_SAMPLE_RAD)
                     for j in free]
            n_samples = int(np.ceil(max(steps, default=0.0))) + 1
            is_gripper = b == ee_body or ee_body in _ancestors(model, b)
            # Over a slide a point's height is linear: its lowest lies at an end of the stroke.
            slides_only = all(model.jnt_type[j] == 2 for j in free)
            for t in np.linspace(0.0, 1.0, n_samples) if free else [0.0]:
                d = mujoco.MjData(model)
                for j in free:
                    lo, hi = model.jnt_range[j]
                    d.qpos[model.jnt_qposadr[j]] = lo + t * (hi - lo)
                mujoco.mj_kinematics(model, d)
                T_world_base = _T(d.xpos[base], d.xmat[base])
                T_frame_world = np.linalg.inv(T_base_frames[frame]) @ np.linalg.inv(T_world_base)
                for g in geoms:
                    c_geom, r, ex, points = _cover(model, g, sphere_size_m)
                    T = T_frame_world @ _T(d.geom_xpos[g], d.geom_xmat[g])
                    # The spheres meet the table unless the geom's corners or rim points stand in for them.
                    spheres_on_table = len(points) == 0
                    if slides_only and 0.0 < t < 1.0:
                        points = points[:0]
                    name = model.geom(g).name or f"geom{g}"
                    for out, c, rr, ee, on_table in ((spheres, c_geom, r, ex, spheres_on_table),
                                                     (pts, points, np.zeros(len(points)), np.zeros(len(points)), True)):
                        k = len(rr)
                        if not k:
                            continue
                        for f, v in zip(fields, (c @ T[:3, :3].T + T[:3, 3], rr, ee, [frame] * k, [is_gripper] * k,
                                                 [on_table] * k, [name] * k)):
                            out[f].append(np.asarray(v))
        if not spheres["radii"]:
            raise ValueError(f"no colliding geom (contype or conaffinity non-zero) below the arm's base "
                             f"{arm.base_body!r}: there is nothing to check")
        col = {f: np.concatenate(spheres[f] + pts[f]) for f in fields}
        dtype = jnp.zeros(()).dtype
        return cls(centres=jnp.asarray(col["centres"], dtype), radii=jnp.asarray(col["radii"], dtype),
                   frame=jnp.asarray(col["frame"], jnp.int32), gripper=jnp.asarray(col["gripper"], bool),
                   table=jnp.asarray(col["table"], bool), excess_m=jnp.asarray(col["excess"], dtype),
                   geom_names=tuple(str(n) for n in col["name"]), num_points=sum(len(r) for r in pts["radii"]))


def _ancestors(model, b: int) -> list[int]:
    """Body ``b``'s ancestors up to the world (excluded)."""
    out = []
    while b != 0:
        b = int(model.body_parentid[b])
        if b:
            out.append(b)
    return out


def with_spheres(arm: Arm, xml_or_path: Any, sphere_size_m: float = 0.0125) -> Arm:
    """``arm`` with the sphere model of its colliding geoms (:meth:`ArmSpheres.from_mjcf`) attached:
    the planner then rejects plans whose arm touches the table or the object (``collision``)."""
    return dataclasses.replace(arm, spheres=ArmSpheres.from_mjcf(xml_or_path, arm, sphere_size_m))


def _load_model(xml_or_path):
    import mujoco

    if isinstance(xml_or_path, mujoco.MjModel):
        return xml_or_path
    try:
        if isinstance(xml_or_path, str) and xml_or_path.lstrip().startswith("<"):
            return mujoco.MjModel.from_xml_string(xml_or_path)
        return mujoco.MjModel.from_xml_path(os.fspath(xml_or_path))
    except (ValueError, TypeError) as exc:
        raise ValueError(f"the arm's MJCF does not load: {exc}") from None


def _T(xpos, xmat) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(xmat, np.float64).reshape(3, 3)
    T[:3, 3] = xpos
    return T


def _numpy_frames(arm: Arm, q: np.ndarray) -> np.ndarray:
    """(n + 1, 4, 4) the base and every joint's moving frame at q, as :func:`fk_joint_frames` (float64)."""
    out = [np.eye(4)]
    T = np.eye(4)
    for T_pj, slide, qi in zip(np.asarray(arm.T_prev_joint, np.float64), np.asarray(arm.is_slide), q):
        M = np.eye(4)
        if slide:
            M[2, 3] = qi
        else:
            M[:2, :2] = [[np.cos(qi), -np.sin(qi)], [np.sin(qi), np.cos(qi)]]
        T = T @ T_pj @ M
        out.append(T)
    return np.stack(out)


def _sdf(kind: int, size, p: np.ndarray) -> np.ndarray:
    """Signed distance (k,) of points p (k, 3) to a geom in its own frame (negative inside)."""
    def box2(d):  # d (k, m): |p| - half extents per axis
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)

    if kind == _SPHERE:
        return np.linalg.norm(p, axis=1) - size[0]
    if kind == _CAPSULE:
        z = np.clip(p[:, 2], -size[1], size[1])
        return np.linalg.norm(p - np.stack([0 * z, 0 * z, z], 1), axis=1) - size[0]
    if kind == _CYLINDER:
        return box2(np.stack([np.linalg.norm(p[:, :2], axis=1) - size[0], np.abs(p[:, 2]) - size[1]], 1))
    return box2(np.abs(p) - np.asarray(size[:3]))


def _cover(model, g: int, cell: float):
    """Spheres covering geom g in its own frame: centres (k, 3), radii (k,), excess (k,), and the
    points (m, 3) that meet the table in the spheres' stead: a box's 8 corners (also for any other
    geom, by its bounding box), a cylinder's rims as the vertices of the polygons circumscribing
    them (``_RIM_POINTS`` each: below the rim by at most ``radius * (1 / cos(pi / _RIM_POINTS) - 1)``,
    1.9 mm for a 55 mm housing, where a layer's sphere reaches 38 mm past a flat end); (0, 3) for
    spheres and capsules, whose spheres are tight."""
    kind, size = int(model.geom_type[g]), np.asarray(model.geom_size[g], np.float64)
    offset, points = np.zeros(3), np.zeros((0, 3))
    if kind == _SPHERE:
        c, r = np.zeros((1, 3)), np.array([size[0]])
    elif kind in (_CAPSULE, _CYLINDER):
        rad, h = size[0], size[1]
        if kind == _CAPSULE:  # centres on the segment, spaced at most half the radius
            n = int(np.ceil(2 * h / (0.5 * rad))) + 1 if h > 0 else 1
            z = np.linspace(-h, h, n)
            gap = (2 * h / (n - 1)) if n > 1 else 0.0
            r = np.full(n, np.hypot(rad, 0.5 * gap))
        else:  # layers of half-thickness at most half the radius, each held by one sphere
            a = 2 * np.pi * np.arange(_RIM_POINTS) / _RIM_POINTS
            ring = (rad / np.cos(np.pi / _RIM_POINTS)) * np.stack([np.cos(a), np.sin(a)], 1)
            points = np.concatenate([np.concatenate([ring, np.full((_RIM_POINTS, 1), zz)], 1) for zz in (-h, h)])
            n = int(np.ceil(h / (0.5 * rad)))
            c_half = h / n
            z = -h + c_half * (2 * np.arange(n) + 1)
            r = np.full(n, np.hypot(rad, c_half))
        c = np.stack([0 * z, 0 * z, z], 1)
    else:  # a box, or any other geom by its bounding box in the geom frame
        if kind != _BOX:
            offset, size = np.asarray(model.geom_aabb[g][:3], np.float64), np.asarray(model.geom_aabb[g][3:], np.float64)
            kind = _BOX
        n = np.maximum(1, np.ceil(size[:3] / cell - 1e-9)).astype(int)
        half = size[:3] / n
        axes = [-size[i] + half[i] * (2 * np.arange(n[i]) + 1) for i in range(3)]
        c = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        r = np.full(len(c), np.linalg.norm(half))
        points = np.stack(np.meshgrid(*[[-size[i], size[i]] for i in range(3)], indexing="ij"), -1).reshape(-1, 3)
    excess = _sdf(kind, size, c) + r
    return c + offset, r, np.maximum(excess, 0.0), points + offset


# --------------------------------------------------------------------------------------------
# JAX kernels
# --------------------------------------------------------------------------------------------


def sphere_centres(arm: Arm, q: jax.Array):
    """Sphere centres (S, 3) in the base frame for one q (n,), and the site pose R (3, 3), p (3,)."""
    R, p, R_ee, p_ee = fk_joint_frames(arm, q)
    R = jnp.concatenate([jnp.eye(3, dtype=q.dtype)[None], R])
    p = jnp.concatenate([jnp.zeros((1, 3), q.dtype), p])
    s = arm.spheres
    f = s.frame
    return p[f] + jnp.einsum("sij,sj->si", R[f], s.centres.astype(q.dtype)), R_ee, p_ee


def _box_distance(p_obj, size):
    """Distance (S,) of points (S, 3) in the object frame to the box [0, size]: 0 inside (NaN-free)."""
    d = p_obj - jnp.clip(p_obj, 0.0, size)
    sq = jnp.sum(d * d, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def clearances(arm: Arm, q, T_world_base, T_world_obj, bbox_size):
    """Each sphere's clearance (S,) to the table plane z = 0 and (S,) to the object's bounding box
    at ``T_world_obj`` (4, 4) (negative: it reaches that far into the table; into the box down to
    minus its radius; a point not checked against the table, :attr:`ArmSpheres.table`, has 1 km
    there), metres, for one configuration q (n,)."""
    c_base, _, _ = sphere_centres(arm, q)
    c_world = c_base @ T_world_base[:3, :3].T + T_world_base[:3, 3]
    r = arm.spheres.radii.astype(q.dtype)
    p_obj = (c_world - T_world_obj[:3, 3]) @ T_world_obj[:3, :3]
    is_point = jnp.arange(r.shape[0]) >= r.shape[0] - arm.spheres.num_points
    return (jnp.where(arm.spheres.table, c_world[:, 2] - r, _FAR),
            jnp.where(is_point, _FAR, _box_distance(p_obj, bbox_size) - r))


@jax.jit
def clearances_jit(arm: Arm, q, T_world_base, T_world_obj, bbox_size):
    """:func:`clearances` for a batch q (B, n), T_world_obj (B, 4, 4) -> (B, S), (B, S)."""
    return jax.vmap(lambda qq, T: clearances(arm, qq, T_world_base, T, bbox_size))(q, T_world_obj)


def path_configs(num_waypoints: int, substeps: int, transit_substeps: int | None = None):
    """The checked configurations of a path of W waypoints: segment (C,) and fraction (C,) along it
    (segment 0 from q_start to waypoint 0, segment i from waypoint i - 1 to i, segment W back to
    q_start; ``substeps`` steps per segment, ``transit_substeps`` (default ``substeps``) for
    segments 0 and W; the first configuration is q_start itself), numpy."""
    transit = substeps if transit_substeps is None else int(transit_substeps)
    counts = [transit] + [substeps] * (num_waypoints - 1) + [transit]
    seg = np.concatenate([[0]] + [np.full(n, i) for i, n in enumerate(counts)])
    t = np.concatenate([[0.0]] + [np.arange(1, n + 1) / n for n in counts])
    return seg, t


def path_clearance(arm: Arm, T_world_base, q_start, q, T_world_objs, T_obj_grasp, bbox_size, substeps: int,
                   transit_substeps: int | None = None):
    """Smallest clearances () along one plan, metres: of the arm's spheres to the table, of the
    gripper's to the table between the pregrasp and the retreat (where it is at the object, which
    lies on the table; left out of the first), and of the spheres to the object's box. Waypoints q (W, n)
    (pregrasp, grasp, ..., place, retreat), the object at T_world_objs (W, 4, 4), held from the grasp
    (waypoint 1) to the place (waypoint W - 2); ``substeps`` and ``transit_substeps`` as in
    :func:`path_configs`; see the module's docstring for which spheres meet which obstacle where."""
    W = q.shape[0]
    seg, t = path_configs(W, substeps, transit_substeps)
    nodes = jnp.concatenate([q_start[None].astype(q.dtype), q, q_start[None].astype(q.dtype)])
    tt = jnp.asarray(t, q.dtype)[:, None]
    q_cfg = nodes[seg] * (1 - tt) + nodes[np.minimum(seg + 1, W + 1)] * tt  # (C, n)
    held = (seg >= 2) & (seg <= W - 2)  # moving from the grasp to the place
    after = seg >= W - 1
    # The gripper meets the box only away from the handle: from q_start to the pregrasp and from the
    # retreat back (the pregrasp and retreat themselves included).
    gripper_checked = (seg == 0) | (seg == W) | ((seg == W - 1) & (t == 1))
    c_base, R_ee, p_ee = jax.vmap(lambda qq: sphere_centres(arm, qq))(q_cfg)  # (C, S, 3)
    T_world_ee = T_world_base @ make_T(R_ee, p_ee)
    T_carried = T_world_ee @ jnp.linalg.inv(T_obj_grasp)
    T_obj = jnp.where(held[:, None, None], T_carried,
                      jnp.where(after[:, None, None], T_world_objs[W - 2], T_world_objs[0]))
    c_world = c_base @ T_world_base[:3, :3].T + T_world_base[:3, 3]
    r = arm.spheres.radii.astype(q.dtype)
    z = jnp.where(arm.spheres.table, c_world[..., 2] - r, _FAR)  # (C, S)
    at_object = arm.spheres.gripper[None, :] & ~jnp.asarray(gripper_checked)[:, None]
    table, table_at_object = jnp.min(jnp.where(at_object, _FAR, z)), jnp.min(jnp.where(at_object, z, _FAR))
    # The object meets the spheres only: they hold the whole geom, which the points stand for.
    n = r.shape[0] - arm.spheres.num_points
    p_obj = jnp.einsum("csj,cji->csi", c_world[:, :n] - T_obj[:, None, :3, 3], T_obj[:, :3, :3])
    d_obj = jax.vmap(lambda pp: _box_distance(pp, bbox_size))(p_obj) - r[:n]
    checked = (~arm.spheres.gripper[:n])[None, :] | jnp.asarray(gripper_checked)[:, None]
    return table, table_at_object, jnp.min(jnp.where(checked, d_obj, _FAR))

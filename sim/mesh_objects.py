"""Objects from files in the simulated world: MJCF for a shape of :mod:`jaxreorient.objects`, the
drops that confirm its resting poses, and random drops that check its standing set.

A mesh object's MuJoCo body frame is its object frame (as for the built-in objects): the card's
shape is moved there before it is written. Visual meshes are textured OBJ files with their PNG
textures in the asset dict, drawn but not colliding (group 1); collision geoms are primitives or
convex meshes (their vertices inline), colliding but not drawn (group 3); the body's mass,
centre of mass and inertia are explicit.
"""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import mujoco
import numpy as np

from jaxreorient.geometry import quat_wxyz_from_matrix
from jaxreorient.objects import ObjectCard, ObjectShape
from jaxreorient.spec import rotation_taking
from sim.objects import SimObject

__all__ = ["sim_object_from_card", "load_card_object", "shape_body_xml", "shape_physics_xml", "stability_body_xml",
           "hull_points", "confirm_resting_poses", "drop_poses", "classify_up", "PHYSICS_OPTIONS", "STABILITY_HULL_POINTS",
           "STABILITY_SPHERE_M", "Dropper", "random_rotation", "primitive_shape"]

PHYSICS_OPTIONS = 'timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"'
"""The scene's solver options (:mod:`sim.scene`), used for the drops too."""


def sim_object_from_card(card: ObjectCard) -> SimObject:
    """The :class:`SimObject` of a card: its spec, and its shape read from the source in the object frame."""
    shape = card.load_shape()
    return SimObject(name=card.name, geoms=(), spec=card.spec(), friction=" ".join(f"{f:g}" for f in card.friction),
                     shape=shape, card=card)


def load_card_object(path: str | Path) -> SimObject:
    """:func:`sim_object_from_card` of the card file at ``path``."""
    return sim_object_from_card(ObjectCard.load(path))


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def _obj_bytes(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None) -> bytes:
    buf = io.StringIO()
    np.savetxt(buf, vertices, fmt="v %.9g %.9g %.9g")
    f = faces + 1
    if uv is not None:
        np.savetxt(buf, uv, fmt="vt %.7g %.7g")
        np.savetxt(buf, np.repeat(f, 2, axis=1), fmt="f %d/%d %d/%d %d/%d")
    else:
        np.savetxt(buf, f, fmt="f %d %d %d")
    return buf.getvalue().encode()


def _png(rgb: np.ndarray) -> bytes:
    ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()


def _inertial_xml(shape: ObjectShape) -> str:
    I = shape.inertia
    full = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
    return f'<inertial pos="{_fmt(shape.com)}" mass="{shape.mass_kg:.9g}" fullinertia="{_fmt(full)}"/>'


def _pose_attrs(T: np.ndarray) -> str:
    return f'pos="{_fmt(T[:3, 3])}" quat="{_fmt(quat_wxyz_from_matrix(T[:3, :3], xp=np))}"'


def shape_body_xml(shape: ObjectShape, prefix: str, friction: str, *, visual: bool = True,
                   collision_rgba: str = "0.5 0.5 0.5 0") -> tuple[list[str], list[str], dict[str, bytes]]:
    """The MJCF pieces of a shape as one body's contents: (asset lines, body lines, asset files).

    ``prefix`` keeps asset names apart; ``visual=False`` leaves out the visual meshes (a physics-only
    model, e.g. for :mod:`jaxreorient.stability`, which has no asset files)."""
    assets: dict[str, bytes] = {}
    asset_xml, body_xml = [], [_inertial_xml(shape)]
    if visual:
        for i, v in enumerate(shape.visuals):
            mesh = f"{prefix}vis{i}"
            assets[f"{mesh}.obj"] = _obj_bytes(v.vertices, v.faces, v.uv if v.texture is not None else None)
            asset_xml.append(f'<mesh name="{mesh}" file="{mesh}.obj" inertia="shell"/>')
            rgba = _fmt(v.rgba)
            if v.texture is not None and v.uv is not None:
                assets[f"{prefix}tex{i}.png"] = _png(v.texture)
                asset_xml.append(f'<texture name="{prefix}tex{i}" type="2d" file="{prefix}tex{i}.png"/>')
                asset_xml.append(f'<material name="{prefix}mat{i}" texture="{prefix}tex{i}" rgba="{rgba}" '
                                 'specular="0.1" shininess="0.1"/>')
            else:
                asset_xml.append(f'<material name="{prefix}mat{i}" rgba="{rgba}" specular="0.1" shininess="0.1"/>')
            body_xml.append(f'<geom name="{prefix}visual{i}" type="mesh" mesh="{mesh}" material="{prefix}mat{i}" '
                            'contype="0" conaffinity="0" group="1"/>')
    for i, g in enumerate(shape.collisions):
        common = f'name="{prefix}collision{i}" group="3" rgba="{collision_rgba}" friction="{friction}"'
        if g.type == "mesh":
            asset_xml.append(f'<mesh name="{prefix}col{i}" vertex="{_fmt(g.vertices)}"/>')
            body_xml.append(f'<geom {common} type="mesh" mesh="{prefix}col{i}" {_pose_attrs(g.T_shape_geom)}/>')
        else:
            body_xml.append(f'<geom {common} type="{g.type}" size="{_fmt(g.size)}" {_pose_attrs(g.T_shape_geom)}/>')
    return asset_xml, body_xml, assets


STABILITY_HULL_POINTS = 48
"""Most spheres that stand for one convex mesh in the stability model (:func:`stability_body_xml`)."""
STABILITY_SPHERE_M = 0.001
"""Radius (metres) of those spheres; each sits inside its vertex, touching the hull's surface there."""


def hull_points(vertices: np.ndarray, n: int = STABILITY_HULL_POINTS) -> np.ndarray:
    """At most ``n`` (P, 3) of a convex mesh's hull vertices, farthest-point sampled (the extremes first:
    the hull of the sample keeps the shape's resting faces up to the sampling's resolution)."""
    import trimesh

    v = np.asarray(trimesh.convex.convex_hull(np.asarray(vertices, np.float64)).vertices, np.float64)
    if len(v) <= n:
        return v
    c = v.mean(0)
    chosen = [int(np.argmax(np.linalg.norm(v - c, axis=1)))]
    dist = np.linalg.norm(v - v[chosen[0]], axis=1)
    while len(chosen) < n:
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(v - v[k], axis=1))
    return v[sorted(chosen)]


def stability_body_xml(shape: ObjectShape, friction: str) -> list[str]:
    """Body lines of the shape for :func:`sim.stability_model.stability_mjcf`: its explicit inertial,
    its primitive collision geoms, and each convex mesh as spheres of :data:`STABILITY_SPHERE_M` at
    (sampled) hull vertices, moved inwards by the radius."""
    lines = [_inertial_xml(shape)]
    k = 0
    for i, g in enumerate(shape.collisions):
        if g.type != "mesh":
            lines.append(f'<geom name="collision{i}" type="{g.type}" size="{_fmt(g.size)}" {_pose_attrs(g.T_shape_geom)} '
                         f'material="object" friction="{friction}"/>')
            continue
        p = hull_points(g.vertices @ g.T_shape_geom[:3, :3].T + g.T_shape_geom[:3, 3])
        c = p.mean(0)
        inward = c - p
        inward /= np.maximum(np.linalg.norm(inward, axis=1, keepdims=True), 1e-12)
        for q in p + STABILITY_SPHERE_M * inward:
            lines.append(f'<geom name="hull{k}" type="sphere" size="{STABILITY_SPHERE_M:g}" pos="{_fmt(q)}" '
                         f'material="object" friction="{friction}"/>')
            k += 1
    return lines


def shape_physics_xml(shape: ObjectShape, friction: str, body: str = "object", options: str = PHYSICS_OPTIONS) -> str:
    """MJCF text of the shape as a free body ``body`` (its frame the shape's) above the plane z = 0
    with the table's friction; no visual meshes, no asset files."""
    asset_xml, body_xml, _ = shape_body_xml(shape, "o_", friction, visual=False)
    assets, body_lines = "\n    ".join(asset_xml), "\n      ".join(body_xml)
    return f"""<mujoco model="drops">
  <compiler angle="radian" autolimits="true"/>
  <option {options}/>
  <asset>
    {assets}
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="0 0 0.05" friction="0.9 0.02 0.002"/>
    <body name="{body}">
      <freejoint name="object_free"/>
      {body_lines}
    </body>
  </worldbody>
</mujoco>
"""


def classify_up(R_world_obj: np.ndarray, axes_obj: np.ndarray, tol_rad: float) -> int:
    """Index of the axis of ``axes_obj`` (M, 3) that points up in ``R_world_obj`` (within ``tol_rad``),
    or -1 when none does."""
    up = np.asarray(R_world_obj)[2]  # the world's z in the object frame
    ang = np.arccos(np.clip(np.asarray(axes_obj) @ up, -1.0, 1.0))
    m = int(np.argmin(ang))
    return m if ang[m] <= tol_rad else -1


class Dropper:
    """One physics model of a shape on the plane, dropped from given orientations until it rests."""

    def __init__(self, shape: ObjectShape, friction: str):
        self.model = mujoco.MjModel.from_xml_string(shape_physics_xml(shape, friction))
        self.data = mujoco.MjData(self.model)
        self.points = shape.collision_points()

    def drop(self, R: np.ndarray, xy, height: float, max_time: float = 4.0) -> np.ndarray:
        """Release the object at orientation R, its lowest collision point ``height`` above the plane;
        returns ``R_world_obj`` once it has been still for 0.2 s (or after ``max_time``)."""
        return self.drop_pose(R, xy, height, max_time)[:3, :3]

    def drop_pose(self, R: np.ndarray, xy, height: float, max_time: float = 4.0) -> np.ndarray:
        """:meth:`drop`, returning the whole settled ``T_world_obj`` (4, 4) (the plane is z = 0)."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[:3] = [xy[0], xy[1], height - (self.points @ R.T)[:, 2].min()]
        d.qpos[3:7] = quat_wxyz_from_matrix(R, xp=np)
        mujoco.mj_forward(m, d)
        chunk, still = max(1, int(round(0.02 / m.opt.timestep))), 0.0
        while d.time < max_time:
            mujoco.mj_step(m, d, nstep=chunk)
            moving = np.linalg.norm(d.qvel[:3]) > 2e-3 or np.linalg.norm(d.qvel[3:6]) > 2e-2
            still = 0.0 if moving else still + chunk * m.opt.timestep
            if still >= 0.2:
                break
        T = np.eye(4)
        T[:3, :3] = d.xmat[1].reshape(3, 3)
        T[:3, 3] = d.xpos[1]
        return T


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    return R.reshape(3, 3)


def _yaw(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def confirm_resting_poses(shape: ObjectShape, up_axes: np.ndarray, *, drops: int = 4, tilt_deg: float = 3.0,
                          height_m: float = 0.003, tol_deg: float = 5.0, friction: str | None = None,
                          seed: int = 0) -> tuple[np.ndarray, int]:
    """Confirm resting poses by physics: ``drops`` times per pose, release the object in the scene's
    physics ``height_m`` above the table, tilted by up to ``tilt_deg`` from the pose at a random
    yaw, and see whether it comes to rest with ``up_axes[m]`` (M, 3) (the shape's frame) within
    ``tol_deg`` of up; ``friction`` (MuJoCo's string) defaults to the shape's. Returns (``rested``
    (M,) int, ``drops``): the :data:`jaxreorient.objects.derive.Confirm` protocol."""
    axes = np.asarray(up_axes, np.float64)
    dropper = Dropper(shape, friction if friction is not None else " ".join(f"{f:g}" for f in shape.friction))
    rng = np.random.default_rng(seed)
    rested = np.zeros(len(axes), int)
    tol = np.deg2rad(tol_deg)
    for m, a in enumerate(axes):
        R0 = rotation_taking(a, np.array([0.0, 0.0, 1.0]))
        for _ in range(int(drops)):
            axis = np.r_[rng.normal(size=2), 0.0]
            axis /= np.linalg.norm(axis)
            tilt = np.deg2rad(rng.uniform(0.0, tilt_deg))
            K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            R_tilt = np.eye(3) + np.sin(tilt) * K + (1 - np.cos(tilt)) * K @ K
            R = R_tilt @ _yaw(rng.uniform(-np.pi, np.pi)) @ R0
            R_end = dropper.drop(R, (0.0, 0.0), height_m)
            rested[m] += int(np.arccos(np.clip(R_end[2] @ a, -1, 1)) <= tol)
    return rested, int(drops)


def drop_poses(obj: SimObject, n: int, *, seed: int = 0, height_range_m=(0.01, 0.05)) -> dict:
    """Drop ``obj`` ``n`` times from uniformly random orientations (lowest collision point a random
    height in ``height_range_m`` above the table) in the scene's physics; count the resting poses
    by the condition of its standing set S whose axis points up (within the spec's tolerance).

    Returns a JSON-ready dict: ``drops``, ``in_S`` (share that rest in a pose of S), ``per_pose``
    (counts by name, ``"none"`` for the rest) and ``settings``. Built-in objects are dropped as
    their geoms.
    """
    shape = obj.shape if obj.shape is not None else primitive_shape(obj)
    dropper = Dropper(shape, obj.friction)
    rng = np.random.default_rng(seed)
    spec = obj.spec
    counts = {name: 0 for name in spec.standing_names}
    counts["none"] = 0
    for _ in range(int(n)):
        R = random_rotation(rng)
        R_end = dropper.drop(R, (0.0, 0.0), float(rng.uniform(*height_range_m)))
        m = classify_up(R_end, spec.standing_axes_obj, spec.standing_tol_rad)
        counts[spec.standing_names[m] if m >= 0 else "none"] += 1
    return {"object": obj.name, "drops": int(n), "in_S": 1.0 - counts["none"] / max(1, int(n)), "per_pose": counts,
            "settings": {"seed": int(seed), "height_range_m": list(height_range_m),
                         "tol_deg": float(np.degrees(spec.standing_tol_rad)), "physics": PHYSICS_OPTIONS}}


def primitive_shape(obj: SimObject) -> ObjectShape:
    """A built-in object's geoms as an :class:`ObjectShape` (collision primitives, mass properties)."""
    from jaxreorient.objects import CollisionGeom, VisualMesh, geom_triangles

    geoms, visuals, mass, first, second = [], [], 0.0, np.zeros(3), np.zeros((3, 3))
    for g in obj.geoms:
        if g.fromto is not None:
            p0, p1 = np.asarray(g.fromto[:3]), np.asarray(g.fromto[3:])
            pos, axis = 0.5 * (p0 + p1), (p1 - p0) / np.linalg.norm(p1 - p0)
            R = rotation_taking(np.array([0.0, 0.0, 1.0]), axis)
            size = (g.size[0], 0.5 * float(np.linalg.norm(p1 - p0)))
        else:
            pos, R, size = np.asarray(g.pos), np.eye(3), tuple(g.size)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, pos
        geoms.append(CollisionGeom(g.type, T, size=tuple(float(s) for s in size)))
        tri = geom_triangles(g.type, size).reshape(-1, 3) @ R.T + pos
        visuals.append(VisualMesh(tri, np.arange(len(tri), dtype=np.int32).reshape(-1, 3)))
        # Solid primitives' inertia about their centres (MuJoCo's formulas), moved to the body frame.
        I = _primitive_inertia(g.type, size, g.mass)
        mass += g.mass
        first += g.mass * pos
        second += R @ I @ R.T + g.mass * (pos @ pos * np.eye(3) - np.outer(pos, pos))
    com = first / mass
    inertia = second - mass * (com @ com * np.eye(3) - np.outer(com, com))
    return ObjectShape(obj.name, "mjcf", tuple(visuals), tuple(geoms), mass, com, inertia)


def _primitive_inertia(type_: str, size, mass: float) -> np.ndarray:
    s = np.asarray(size, float)
    if type_ == "box":
        a, b, c = 2 * s[:3]
        return mass / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    if type_ in ("cylinder", "capsule"):  # a capsule as its cylinder (close enough for drops)
        r, h = s[0], 2 * s[1]
        ix = mass * (3 * r * r + h * h) / 12.0
        return np.diag([ix, ix, 0.5 * mass * r * r])
    r = s[0]
    return np.eye(3) * 0.4 * mass * r * r

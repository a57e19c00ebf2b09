"""The paper's six objects, built from MuJoCo primitives in their object frames.

Each object's body frame *is* its object frame (`docs/design.md`): origin at the bounding-box corner,
x along the handle (horizontal in the nominal pose), z up in the nominal pose. Geoms are placed
so that the bounding box is exactly ``[0, sx] x [0, sy] x [0, sz]`` and every resting pose listed
in the standing set ``S`` rests on a face of that box (so the analytic resting pose of
:meth:`jaxreorient.ObjectSpec.resting_pose` is the physical one).
"""

from __future__ import annotations

import dataclasses
import zlib
from typing import Any

import numpy as np

from jaxreorient.spec import ObjectSpec

__all__ = ["Geom", "SimObject", "OBJECT_NAMES", "DEFAULT_OBJECT", "make_object", "pose_from_nominal", "NOMINAL_XY", "NOMINAL_YAW"]

# Where nominal poses stand on the table (world frame; the arm base is at the origin facing +x).
NOMINAL_XY = np.array([0.52, 0.0])
NOMINAL_YAW = float(np.deg2rad(60.0))


@dataclasses.dataclass(frozen=True)
class Geom:
    """One primitive of an object, in the object frame (metres, MuJoCo conventions)."""

    name: str
    type: str  # "box" | "cylinder" | "capsule"
    mass: float  # kg
    size: tuple[float, ...] = ()  # MuJoCo half-sizes (box: 3, cylinder/capsule: radius, half-length)
    pos: tuple[float, float, float] | None = None
    fromto: tuple[float, ...] | None = None  # cylinders/capsules given by their end points

    def xml(self, material: str, friction: str) -> str:
        attrs = [f'name="{self.name}"', f'type="{self.type}"', f'mass="{self.mass}"', f'material="{material}"',
                 f'friction="{friction}"']
        if self.fromto is not None:
            attrs.append('fromto="' + " ".join(f"{v:.6g}" for v in self.fromto) + '"')
            attrs.append(f'size="{self.size[0]:.6g}"')
        else:
            attrs.append('size="' + " ".join(f"{v:.6g}" for v in self.size) + '"')
            attrs.append('pos="' + " ".join(f"{v:.6g}" for v in self.pos) + '"')
        return "<geom " + " ".join(attrs) + "/>"


def _box(name: str, lo, hi, mass: float) -> Geom:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return Geom(name, "box", mass, size=tuple(0.5 * (hi - lo)), pos=tuple(0.5 * (hi + lo)))


def _cyl(name: str, p0, p1, radius: float, mass: float) -> Geom:
    return Geom(name, "cylinder", mass, size=(radius,), fromto=tuple(p0) + tuple(p1))


def _grasp_top_down(origin_obj) -> np.ndarray:
    """G_f at ``origin_obj`` on top of a handle along x: x along the handle, y pointing down into it."""
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # RotX(-90 deg)
    T[:3, 3] = origin_obj
    return T


@dataclasses.dataclass(frozen=True)
class SimObject:
    """A simulated object: its geoms (object frame), physical properties and the :class:`ObjectSpec`.

    A built-in object is made of primitive ``geoms``; an object from a file (an object card,
    :mod:`sim.mesh_objects`) has no ``geoms`` but a ``shape`` (:class:`jaxreorient.objects.ObjectShape`
    in the object frame: textured visual meshes, collision geoms, mass properties) and its ``card``.
    """

    name: str
    geoms: tuple[Geom, ...]
    spec: ObjectSpec
    friction: str = "0.9 0.02 0.002"
    rgba_hint: tuple[float, float, float] = (0.8, 0.8, 0.8)
    shape: Any = None
    """:class:`jaxreorient.objects.ObjectShape` in the object frame, for an object from a file."""
    card: Any = None
    """:class:`jaxreorient.objects.ObjectCard` it was made from, for an object from a file."""

    @property
    def mass(self) -> float:
        if self.shape is not None:
            return float(self.shape.mass_kg)
        return float(sum(g.mass for g in self.geoms))

    def triangles_obj(self) -> np.ndarray:
        """(T, 3, 3) the object's surface as triangles in the object frame (metres): a file's visual
        meshes, or the built-in primitives triangulated (for the ``"mesh"`` back-projection)."""
        if self.shape is not None:
            return self.shape.triangles
        from jaxreorient.objects import geom_triangles
        from jaxreorient.spec import rotation_taking

        out = []
        for g in self.geoms:
            if g.fromto is not None:
                p0, p1 = np.asarray(g.fromto[:3], float), np.asarray(g.fromto[3:], float)
                R = rotation_taking(np.array([0.0, 0.0, 1.0]), p1 - p0)
                tri = geom_triangles(g.type, (g.size[0], 0.5 * np.linalg.norm(p1 - p0)), sections=96)
                out.append(tri @ R.T + 0.5 * (p0 + p1))
            else:
                out.append(geom_triangles(g.type, g.size) + np.asarray(g.pos, float))
        return np.concatenate(out)

    def texture_seed(self, geom_index: int) -> int:
        """Deterministic per-geom texture seed, stable across Python runs (no ``hash()``)."""
        return zlib.crc32(f"{self.name}/{self.geoms[geom_index].name}".encode())


def _spec(name, size, grasp_origin, axes, names, handle_depth, nominal_yaw=NOMINAL_YAW) -> ObjectSpec:
    size = np.asarray(size, float)
    c, s = np.cos(nominal_yaw), np.sin(nominal_yaw)
    T_nom = np.eye(4)
    T_nom[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T_nom[:2, 3] = NOMINAL_XY - T_nom[:2, :2] @ (0.5 * size[:2])
    return ObjectSpec(
        name=name,
        bbox_size=size,
        T_obj_grasp=_grasp_top_down(grasp_origin),
        standing_axes_obj=np.asarray(axes, float),
        standing_names=tuple(names),
        T_world_obj_nominal=T_nom,
        handle_depth_m=handle_depth,
    )


def _juice_box() -> SimObject:
    size = (0.095, 0.065, 0.20)
    geoms = (
        _box("carton", (0, 0, 0), (0.095, 0.065, 0.18), 0.30),
        _cyl("cap", (0.07, 0.0325, 0.18), (0.07, 0.0325, 0.20), 0.013, 0.01),
    )
    spec = _spec("juice_box", size, (0.0475, 0.0325, 0.18),
                 [[0, 0, 1], [0, 1, 0], [0, -1, 0]], ["upright", "on_front", "on_back"], 0.09)
    return SimObject("juice_box", geoms, spec)


def _chair() -> SimObject:
    # A toy chair: seat, four legs, back posts, back panel and the top rail (the handle).
    size = (0.12, 0.12, 0.18)
    leg, seat_lo, seat_hi = 0.012, 0.07, 0.085
    geoms = [
        _box("seat", (0, 0, seat_lo), (0.12, 0.12, seat_hi), 0.06),
        _box("leg_fl", (0, 0, 0), (leg, leg, seat_lo), 0.008),
        _box("leg_fr", (0.12 - leg, 0, 0), (0.12, leg, seat_lo), 0.008),
        _box("leg_bl", (0, 0.12 - leg, 0), (leg, 0.12, seat_lo), 0.008),
        _box("leg_br", (0.12 - leg, 0.12 - leg, 0), (0.12, 0.12, seat_lo), 0.008),
        _box("post_l", (0, 0.12 - leg, seat_hi), (leg, 0.12, 0.16), 0.006),
        _box("post_r", (0.12 - leg, 0.12 - leg, seat_hi), (0.12, 0.12, 0.16), 0.006),
        _box("back", (leg, 0.12 - 0.008, 0.10), (0.12 - leg, 0.12, 0.15), 0.01),
        _box("rail", (0, 0.12 - 0.016, 0.16), (0.12, 0.12, 0.18), 0.012),
    ]
    spec = _spec("chair", size, (0.06, 0.112, 0.18), [[0, 0, 1], [0, -1, 0]], ["upright", "on_back"], 0.01)
    return SimObject("chair", tuple(geoms), spec)


def _clothes_stand() -> SimObject:
    # Lower part of a clothes stand: crossed feet, the column, and a cross bar on top (the handle).
    size = (0.30, 0.30, 0.24)
    geoms = (
        _box("foot_x", (0, 0.135, 0), (0.30, 0.165, 0.02), 0.20),
        _box("foot_y", (0.135, 0, 0), (0.165, 0.30, 0.02), 0.20),
        _cyl("column", (0.15, 0.15, 0.02), (0.15, 0.15, 0.22), 0.016, 0.10),
        _box("bar", (0.09, 0.14, 0.22), (0.21, 0.16, 0.24), 0.04),
    )
    spec = _spec("clothes_stand", size, (0.15, 0.15, 0.24), [[0, 0, 1]], ["upright"], 0.01)
    return SimObject("clothes_stand", geoms, spec)


def _drill() -> SimObject:
    # Battery pack (heavy, the support face), pistol grip, barrel (the handle, on top) and chuck.
    size = (0.22, 0.07, 0.22)
    geoms = (
        _box("battery", (0, 0, 0), (0.11, 0.07, 0.05), 0.50),
        _box("grip", (0.03, 0.015, 0.05), (0.075, 0.055, 0.15), 0.15),
        _box("barrel", (0, 0, 0.15), (0.18, 0.07, 0.22), 0.40),
        _cyl("chuck", (0.18, 0.035, 0.185), (0.22, 0.035, 0.185), 0.018, 0.10),
    )
    spec = _spec("drill", size, (0.07, 0.035, 0.22), [[0, 0, 1], [0, 1, 0], [0, -1, 0]],
                 ["upright", "on_right", "on_left"], 0.035)
    return SimObject("drill", geoms, spec)


def _hammer() -> SimObject:
    # Lying flat: head and rubber grip are equally thick, so it rests on both; the grip is the handle.
    size = (0.30, 0.10, 0.03)
    geoms = (
        _box("head", (0.27, 0, 0), (0.30, 0.10, 0.03), 0.45),
        _cyl("shaft", (0.10, 0.05, 0.015), (0.27, 0.05, 0.015), 0.011, 0.08),
        _box("grip", (0, 0.035, 0), (0.10, 0.065, 0.03), 0.10),
    )
    spec = _spec("hammer", size, (0.06, 0.05, 0.03), [[0, 0, 1], [0, 0, -1]], ["face_up", "face_down"], 0.015)
    return SimObject("hammer", geoms, spec)


def _watering_can() -> SimObject:
    # Body, spout, and a carrying handle across the top (along x) on two posts.
    size = (0.24, 0.14, 0.22)
    r = 0.07
    geoms = (
        _cyl("body", (r, r, 0), (r, r, 0.16), r, 0.35),
        _cyl("spout", (0.125, r, 0.05), (0.23, r, 0.15), 0.01, 0.03),
        _box("post_a", (0.02, r - 0.01, 0.16), (0.04, r + 0.01, 0.20), 0.01),
        _box("post_b", (0.10, r - 0.01, 0.16), (0.12, r + 0.01, 0.20), 0.01),
        _box("handle", (0.01, r - 0.01, 0.20), (0.13, r + 0.01, 0.22), 0.02),
    )
    spec = _spec("watering_can", size, (0.07, r, 0.22), [[0, 0, 1]], ["upright"], 0.01)
    return SimObject("watering_can", geoms, spec)


_BUILDERS = {
    "juice_box": _juice_box,
    "chair": _chair,
    "clothes_stand": _clothes_stand,
    "drill": _drill,
    "hammer": _hammer,
    "watering_can": _watering_can,
}
OBJECT_NAMES: tuple[str, ...] = tuple(_BUILDERS)
DEFAULT_OBJECT = "drill"


def pose_from_nominal(spec: ObjectSpec, rpy_deg, xy=None) -> np.ndarray:
    """(4, 4) the object turned by ``rpy_deg`` (roll, pitch, yaw about its own axes) from the nominal,
    its lowest bounding-box corner on the table, its box centre above ``xy`` (default: the nominal's)."""
    from jaxreorient.geometry import rpy_to_matrix

    rpy = np.asarray(rpy_deg, float)
    if rpy.shape != (3,) or not np.all(np.isfinite(rpy)):
        raise ValueError(f"rpy_deg must be 3 finite angles, got {rpy_deg!r}")
    R_nom = spec.T_world_obj_nominal[:3, :3]
    R = R_nom @ np.asarray(rpy_to_matrix(np.deg2rad(rpy)), float)
    if xy is None:
        xy = (spec.T_world_obj_nominal[:3, :3] @ (0.5 * spec.bbox_size) + spec.T_world_obj_nominal[:3, 3])[:2]
    T = np.eye(4)
    T[:3, :3] = R
    T[:2, 3] = np.asarray(xy, float) - (R @ (0.5 * spec.bbox_size))[:2]
    T[2, 3] = -(spec.bbox_corners_obj() @ R.T)[:, 2].min()
    return T


def make_object(name: str) -> SimObject:
    """The simulated object called ``name`` (one of :data:`OBJECT_NAMES`)."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown object name {name!r}; choose one of {', '.join(OBJECT_NAMES)}")
    return _BUILDERS[name]()

"""What the algorithm needs of an object, derived from its shape: resting poses, object frame, G_f.

- **Resting poses**: the stable poses of the collision geometry's convex hull with the true centre
  of mass (trimesh's ``compute_stable_poses``, quasi-static probabilities), each named by the file
  axis that points up (``"+z_up"``; ``"tilted_k"`` when none is within 10 degrees). A caller
  confirms them by physics (``confirm``, e.g. ``sim.mesh_objects.confirm_resting_poses``): only
  poses the object was seen to come to rest in are kept.
- **Object frame** (``docs/design.md``): z up in the nominal pose; x along the handle (given: G_f's
  x axis) or the longer side of the footprint's smallest enclosing rectangle; y = z x x; the
  origin at the bounding box's lowest corner, so the box is ``[0, sx] x [0, sy] x [0, sz]``.
- **G_f**: given in the file frame, or a top-down grasp across the narrowest horizontal width
  (the object frame's y) at the top centre, where a vertical ray meets the mesh; the handle depth
  is half the mesh's chord along the approach.

Library code: it never imports the simulated world; physics comes in through ``confirm``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from jaxreorient.geometry import check_rigid
from jaxreorient.objects.shape import ObjectShape
from jaxreorient.perception.raycast import cast_rays_mesh

__all__ = ["RestingPose", "Gripper", "stable_poses", "object_frame", "top_down_grasp", "grasp_handle_depth",
           "grasp_width", "Confirm"]

Confirm = Callable[[ObjectShape, np.ndarray], tuple[np.ndarray, int]]
"""``confirm(shape, up_axes)`` -> (``rested`` (M,) int, ``drops`` int): how many of ``drops``
physics drops near resting pose m (``up_axes`` (M, 3) in the shape's frame, pointing up) came to
rest in it."""


@dataclasses.dataclass(frozen=True)
class RestingPose:
    """One stable pose of the object on a plane."""

    name: str
    """E.g. ``"+z_up"`` (the file's +z axis points up), ``"tilted_0"``."""
    up: np.ndarray
    """(3,) unit vector in the shape's frame that points up when the object rests in this pose."""
    probability: float
    """Quasi-static probability of landing in it (trimesh), in [0, 1]."""


@dataclasses.dataclass(frozen=True)
class Gripper:
    """The hand, as far as the fit of a grasp goes (defaults: the Franka hand of ``sim/arm.py``)."""

    max_opening_m: float = 0.08
    """Widest opening between the fingers, metres."""
    finger_depth_m: float = 0.03
    """How far below the grasp point the fingers close on the object, metres."""
    finger_width_m: float = 0.02
    """Width of a finger pad along the handle, metres."""


def _axis_name(up: np.ndarray, taken: set[str], k: int) -> tuple[str, int]:
    i = int(np.argmax(np.abs(up)))
    if abs(up[i]) >= np.cos(np.deg2rad(10.0)):
        name = f"{'+' if up[i] > 0 else '-'}{'xyz'[i]}_up"
        if name not in taken:
            return name, k
    while f"tilted_{k}" in taken:
        k += 1
    return f"tilted_{k}", k + 1


def stable_poses(shape: ObjectShape, *, min_probability: float = 0.0, merge_deg: float = 2.0,
                 max_poses: int = 24) -> tuple[RestingPose, ...]:
    """The stable resting poses of ``shape``'s collision hull with its centre of mass, most probable
    first (poses whose up axes lie within ``merge_deg`` degrees are one, their probabilities summed;
    at most ``max_poses``, each at least ``min_probability``).

    Raises:
      ValueError: no pose is stable (the message names the source file).
    """
    import trimesh

    hull = trimesh.convex.convex_hull(shape.collision_points())
    try:
        transforms, probs = trimesh.poses.compute_stable_poses(hull, center_mass=shape.com, sigma=0.0, n_samples=1,
                                                               threshold=0.0)
    except Exception as exc:
        raise ValueError(f"{shape.source}: the stable poses cannot be computed ({type(exc).__name__}: {exc})") from None
    ups, ps = [], []
    for T, p in zip(transforms, probs):
        up = np.asarray(T[:3, :3], np.float64).T @ np.array([0.0, 0.0, 1.0])
        up /= np.linalg.norm(up)
        for j, u in enumerate(ups):
            if np.degrees(np.arccos(np.clip(u @ up, -1, 1))) < merge_deg:
                ps[j] += float(p)
                break
        else:
            ups.append(up)
            ps.append(float(p))
    order = np.argsort(-np.asarray(ps), kind="stable")
    out, taken, k = [], set(), 0
    for j in order[:max_poses]:
        if ps[j] < min_probability:
            continue
        name, k = _axis_name(ups[j], taken, k)
        taken.add(name)
        out.append(RestingPose(name, ups[j], ps[j]))
    if not out:
        raise ValueError(f"{shape.source}: the object has no stable resting pose")
    return tuple(out)


def object_frame(shape: ObjectShape, up: np.ndarray, x_hint=None) -> tuple[np.ndarray, np.ndarray]:
    """``T_obj_shape`` (4, 4) and the bounding box ``bbox_size`` (3,) metres of the object frame whose
    z is ``up`` (3,) (the nominal pose's up axis, in the shape's frame) and whose x is ``x_hint``
    made horizontal, or the longer side of the footprint's smallest enclosing rectangle. The box
    holds the visual and the collision geometry."""
    import trimesh

    z = np.asarray(up, np.float64)
    z = z / np.linalg.norm(z)
    pts = np.concatenate([shape.visual_points(), shape.collision_points()])
    if x_hint is not None:
        x = np.asarray(x_hint, np.float64)
        x = x - (x @ z) * z
        if np.linalg.norm(x) < 1e-6:
            raise ValueError("the grasp's x axis (the handle) is vertical in the nominal pose; it must be horizontal")
        x /= np.linalg.norm(x)
    else:
        e1 = np.cross(z, np.eye(3)[int(np.argmin(np.abs(z)))])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(z, e1)
        hull2 = trimesh.convex.convex_hull(pts).vertices
        flat = np.stack([hull2 @ e1, hull2 @ e2], -1)
        T2, extents = trimesh.bounds.oriented_bounds_2D(flat)
        row = np.asarray(T2[int(np.argmax(extents)), :2], np.float64)
        x = row[0] * e1 + row[1] * e2
        x /= np.linalg.norm(x)
        if x[int(np.argmax(np.abs(x)))] < 0:
            x = -x
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: the object axes in the shape's frame
    p = pts @ R.T
    lo, hi = p.min(0), p.max(0)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -lo
    return T, hi - lo


def _chord(triangles: np.ndarray, origin: np.ndarray, direction: np.ndarray, reach: float):
    """Entry and exit ray parameters of the line ``origin + s direction`` through the mesh (from
    ``s = -reach`` forwards and from ``s = +reach`` backwards), or None where it misses."""
    o = np.stack([origin - reach * direction, origin + reach * direction])
    d = np.stack([direction, -direction])
    hit, t = cast_rays_mesh(o, d, triangles)
    hit, t = np.asarray(hit), np.asarray(t, np.float64)
    if not hit.all():
        return None
    return t[0] - reach, reach - t[1]


def grasp_width(points_obj: np.ndarray, T_obj_grasp: np.ndarray, gripper: Gripper = Gripper()) -> float:
    """Width (metres) of the object between the fingers of grasp ``T_obj_grasp``: the extent along the
    grasp's z (the closing direction) of the points (P, 3) within the finger depth beyond the grasp
    origin along y and a finger pad's width along x."""
    R, o = T_obj_grasp[:3, :3], T_obj_grasp[:3, 3]
    q = (points_obj - o) @ R  # grasp-frame coordinates
    sel = (q[:, 1] >= -1e-3) & (q[:, 1] <= gripper.finger_depth_m) & (np.abs(q[:, 0]) <= 0.5 * gripper.finger_width_m)
    if sel.sum() < 2:
        sel = (q[:, 1] >= -1e-3) & (q[:, 1] <= gripper.finger_depth_m)
    if sel.sum() < 2:
        return 0.0
    return float(q[sel, 2].max() - q[sel, 2].min())


def grasp_handle_depth(triangles_obj: np.ndarray, T_obj_grasp: np.ndarray, reach: float = 1.0) -> float:
    """Distance (metres) from G_f's origin along its y (the approach) to the middle of the mesh's chord
    on that line: ``ObjectSpec.handle_depth_m``. 0 where the line misses the mesh."""
    o, y = T_obj_grasp[:3, 3], T_obj_grasp[:3, 1]
    c = _chord(triangles_obj, o, y, reach)
    if c is None:
        return 0.0
    return max(0.0, 0.5 * (c[0] + c[1]))


def top_down_grasp(triangles_obj: np.ndarray, bbox_size: np.ndarray, centre_xy=None) -> np.ndarray:
    """G_f (4, 4) in the object frame: from above at the top centre (where the vertical line through
    the box's centre, or ``centre_xy``, first meets the mesh), x along the object's x (the longest
    horizontal extent), y pointing down, the fingers closing along the object's y (the narrowest
    width). Raises ``ValueError`` when no vertical line there meets the mesh."""
    size = np.asarray(bbox_size, np.float64)
    cx, cy = (0.5 * size[:2]) if centre_xy is None else np.asarray(centre_xy, np.float64)
    down = np.array([0.0, 0.0, -1.0])
    c = _chord(triangles_obj, np.array([cx, cy, 0.5 * size[2]]), down, float(size[2]) + 1.0)
    if c is None:
        raise ValueError("no surface under the top centre of the bounding box for a top-down grasp; give G_f")
    z_top = 0.5 * size[2] - c[0]
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # x: x, y: -z, z: y
    T[:3, 3] = [cx, cy, z_top]
    return check_rigid(T, "T_obj_grasp")

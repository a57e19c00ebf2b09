"""Training views for the feature database, rendered in the simulated world (paper VI-B protocol:
every resting pose of S, turned about the table normal in fixed yaw steps and, with
``handle_step_deg``, also turned about the object's handle axis in fixed steps)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from jaxreorient.geometry import exp_so3_np

from jaxreorient.perception.database import DatabaseView
from sim.world import SimWorld

__all__ = ["HANDLE_RANGE_DEG", "HANDLE_YAW_STEP_DEG", "database_view_poses", "render_database_views"]

HANDLE_RANGE_DEG = 60.0
"""Default largest turn about the handle axis of the handle views, degrees, each way."""
HANDLE_YAW_STEP_DEG = 30.0
"""Default step of the headings (about the table normal) at which the handle views are taken, degrees."""


def _steps(step_deg: float, name: str) -> int:
    if not (0.0 < step_deg <= 360.0):
        raise ValueError(f"{name} must lie in (0, 360], got {step_deg!r}")
    return round(360.0 / step_deg)


def _handle_turned(spec, condition: int, yaw: float, roll: float) -> np.ndarray:
    """(4, 4) resting pose ``condition`` at heading ``yaw`` turned by ``roll`` (radians) about the
    object's x axis (the handle), its lowest box corner on the table, its box centre where the
    resting pose has it."""
    T_rest = spec.resting_pose(condition, yaw=yaw)
    c, s = np.cos(roll), np.sin(roll)
    R = T_rest[:3, :3] @ np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    centre = 0.5 * spec.bbox_size
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = T_rest[:3, :3] @ centre + T_rest[:3, 3] - R @ centre
    T[2, 3] -= (spec.bbox_corners_obj() @ R.T + T[:3, 3])[:, 2].min()
    return T


def database_view_poses(world: SimWorld, yaw_step_deg: float = 5.0, conditions=None, *,
                        handle_step_deg: float | None = None, handle_range_deg: float = HANDLE_RANGE_DEG,
                        handle_yaw_step_deg: float = HANDLE_YAW_STEP_DEG,
                        rest_poses=()) -> list[tuple[int, float, np.ndarray]]:
    """``(condition, yaw, T_world_obj)`` for every view; the first is the nominal pose itself.

    Every resting pose of S turned about the table normal in ``yaw_step_deg`` steps; with
    ``handle_step_deg`` (the paper's protocol, Sec. VI-B: 5), besides those, every resting pose at
    headings ``handle_yaw_step_deg`` apart turned about its handle axis (object x) by every
    multiple of ``handle_step_deg`` up to ``handle_range_deg`` each way (0 excluded: those views
    are among the yaw steps). A handle view keeps the condition and heading it was turned from.
    ``rest_poses`` (:class:`sim.rest_poses.RestPose`, the physical resting poses S leaves out): each
    turned about the table normal in ``yaw_step_deg`` steps as well, the box centre above the
    nominal's; the k-th one's views have condition ``len(S) + k`` (not a condition of S: views that
    share it are neighbours, as triangulation needs).
    """
    n = _steps(yaw_step_deg, "yaw_step_deg")
    spec = world.spec
    conds = range(len(spec.standing_names)) if conditions is None else list(conditions)
    rolls: list[float] = []
    if handle_step_deg is not None:
        _steps(handle_step_deg, "handle_step_deg")
        if not (0.0 < handle_range_deg <= 180.0):
            raise ValueError(f"handle_range_deg must lie in (0, 180], got {handle_range_deg!r}")
        k = int(np.floor(handle_range_deg / handle_step_deg + 1e-9))
        rolls = [sign * j * handle_step_deg for j in range(1, k + 1) for sign in (1, -1)]
        rolls = [r for r in rolls if r > -180.0 + 1e-9]  # +180 and -180 are one turn
    n_handle = _steps(handle_yaw_step_deg, "handle_yaw_step_deg") if rolls else 0
    out = []
    for m in conds:
        for k in range(n):
            yaw = np.deg2rad(k * yaw_step_deg)
            out.append((int(m), float(yaw), spec.resting_pose(m, yaw=yaw)))
        for k in range(n_handle):
            yaw = float(np.deg2rad(k * handle_yaw_step_deg))
            out.extend((int(m), yaw, _handle_turned(spec, m, yaw, np.deg2rad(r))) for r in rolls)
    centre_obj = 0.5 * spec.bbox_size
    centre_xy = (spec.T_world_obj_nominal[:3, :3] @ centre_obj + spec.T_world_obj_nominal[:3, 3])[:2]
    for j, rest in enumerate(rest_poses):
        for k in range(n):
            yaw = np.deg2rad(k * yaw_step_deg)
            T = np.eye(4)
            T[:3, :3] = exp_so3_np(np.array([0.0, 0.0, yaw])) @ rest.T_world_obj[:3, :3]
            T[:2, 3] = centre_xy - (T[:3, :3] @ centre_obj)[:2]
            # Turning about the normal keeps it resting as physics left it; a pose whose bounding box
            # reaches below the table (an L-shaped chair leaning on its seat and back) is lifted until
            # the box clears it: the world refuses such a pose, and a view needs a known pose, not
            # a physical one (the camera sees it a few centimetres higher).
            T[2, 3] = rest.T_world_obj[2, 3]
            T[2, 3] -= min(0.0, float((spec.bbox_corners_obj() @ T[:3, :3].T)[:, 2].min() + T[2, 3]))
            out.append((len(spec.standing_names) + j, float(yaw), T))
    if not out or out[0][0] != 0:
        out.insert(0, (0, 0.0, spec.T_world_obj_nominal))
    np.testing.assert_allclose(out[0][2], spec.T_world_obj_nominal, atol=1e-9)
    return out


def render_database_views(world: SimWorld, poses, depth: bool = True) -> Iterator[DatabaseView]:
    """Render one :class:`DatabaseView` per ``(condition, yaw, T_world_obj)`` (physics not stepped)."""
    for condition, yaw, T_world_obj in poses:
        world.set_object_pose(T_world_obj)
        frame = world.render(depth=depth, segmentation=True)
        T_cam_obj = np.linalg.inv(frame.T_world_cam) @ T_world_obj
        yield DatabaseView(rgb=frame.rgb, T_cam_obj=T_cam_obj, condition=condition, yaw=yaw,
                           mask=frame.object_mask, depth=frame.depth)

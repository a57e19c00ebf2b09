"""Training views for the feature database, rendered in the simulated world (paper VI-B protocol:
every resting pose of S, turned about the table normal in fixed yaw steps)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from jaxreorient.perception.database import DatabaseView
from sim.world import SimWorld

__all__ = ["database_view_poses", "render_database_views"]


def database_view_poses(world: SimWorld, yaw_step_deg: float = 5.0, conditions=None) -> list[tuple[int, float, np.ndarray]]:
    """``(condition, yaw, T_world_obj)`` for every view; the first is the nominal pose itself."""
    if not (0.0 < yaw_step_deg <= 360.0):
        raise ValueError(f"yaw_step_deg must lie in (0, 360], got {yaw_step_deg!r}")
    spec = world.spec
    conds = range(len(spec.standing_names)) if conditions is None else list(conditions)
    out = []
    n = int(round(360.0 / yaw_step_deg))
    for m in conds:
        for k in range(n):
            yaw = np.deg2rad(k * yaw_step_deg)
            out.append((int(m), float(yaw), spec.resting_pose(m, yaw=yaw)))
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

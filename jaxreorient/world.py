"""The protocol between the library and a world (simulated or real).

``jaxreorient`` never imports ``sim``; a lab with a real robot implements :class:`World` for it.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Frame", "World"]


@dataclasses.dataclass(frozen=True)
class Frame:
    """One camera frame (host-side numpy arrays)."""

    rgb: np.ndarray
    """(H, W, 3) uint8 colour image."""
    K: np.ndarray
    """(3, 3) pinhole intrinsics, OpenCV convention (x right, y down, pixel centres at integers)."""
    T_world_cam: np.ndarray
    """(4, 4) camera pose in the world, OpenCV camera axes (z forward)."""
    depth: np.ndarray | None = None
    """(H, W) float32 metric depth along the optical axis (metres), if the sensor gives it."""
    object_mask: np.ndarray | None = None
    """(H, W) bool, pixels of the object (ground truth; simulation only)."""
    geom_ids: np.ndarray | None = None
    """(H, W) int32 per-pixel geometry id, -1 for background (simulation only)."""
    time: float = 0.0
    """Seconds since the world's clock started."""


@runtime_checkable
class World(Protocol):
    """What the reorientation loop needs from a world."""

    def render(self) -> Frame:
        """Capture a frame from the head camera."""
        ...

    def execute(self, plan, spec) -> dict:
        """Run a :class:`jaxreorient.planning.Plan` (joint waypoints, phases, the grasp frame it uses)
        and report ``{"ok": bool, "reason": str | None, "lost": bool, ...}``: ``ok`` is False when the
        execution did not go as planned, ``lost`` (read only where ``ok`` is False; taken as True when
        absent) when the object can no longer be reached, e.g. it left the table: the episode ends.
        Otherwise the loop takes a new image and re-plans from where the object is."""
        ...

    def object_pose(self) -> np.ndarray:
        """(4, 4) ground-truth ``T_world_obj``; only tests and metrics may call it (a real robot
        without ground truth simply leaves it out)."""
        ...

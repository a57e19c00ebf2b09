"""Camera conventions: the one place where MuJoCo's camera frame becomes OpenCV's.

MuJoCo cameras look along their -z axis with y up; OpenCV cameras look along +z with y down
(x right in both). Pixel centres are at integer coordinates, so the principal point of a
W x H image with a centred optical axis is ((W - 1) / 2, (H - 1) / 2).
"""

from __future__ import annotations

import numpy as np

__all__ = ["R_MJCAM_CVCAM", "T_world_cvcam_from_mujoco", "intrinsics_from_fovy", "look_at_xyaxes"]

# Columns: the OpenCV camera axes expressed in the MuJoCo camera frame.
R_MJCAM_CVCAM = np.diag([1.0, -1.0, -1.0])


def T_world_cvcam_from_mujoco(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """(4, 4) ``T_world_cam`` in the OpenCV convention from MuJoCo's ``data.cam_xpos`` (3,) and
    ``data.cam_xmat`` (9,) or (3, 3) (the MuJoCo camera frame in world coordinates)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3) @ R_MJCAM_CVCAM
    T[:3, 3] = np.asarray(cam_xpos, dtype=np.float64)
    return T


def intrinsics_from_fovy(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """(3, 3) pinhole ``K`` of a MuJoCo camera with vertical field of view ``fovy_deg`` rendered at
    ``width`` x ``height`` pixels (square pixels, centred principal point)."""
    if not (0.0 < fovy_deg < 180.0):
        raise ValueError(f"fovy_deg must lie in (0, 180), got {fovy_deg!r}")
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    f = 0.5 * height / np.tan(0.5 * np.deg2rad(fovy_deg))
    return np.array([[f, 0.0, 0.5 * (width - 1)], [0.0, f, 0.5 * (height - 1)], [0.0, 0.0, 1.0]])


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(6,) MuJoCo ``xyaxes`` of a camera at ``pos`` looking at ``target`` (world frame, metres)."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    x = np.cross(forward, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("camera forward direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    y = np.cross(-forward, x)
    return np.concatenate([x, y])

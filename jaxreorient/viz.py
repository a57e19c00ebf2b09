"""Drawing on camera frames (OpenCV): an object's bounding box and frame axes projected with ``K``."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["project_points", "draw_box_and_axes"]

_BOX_EDGES = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]


def project_points(K: np.ndarray, T_cam_obj: np.ndarray, points_obj: np.ndarray) -> np.ndarray:
    """(N, 3) object-frame points -> (N, 2) pixels (OpenCV pinhole, no distortion)."""
    p_cam = np.asarray(points_obj, float) @ np.asarray(T_cam_obj)[:3, :3].T + np.asarray(T_cam_obj)[:3, 3]
    z = np.where(np.abs(p_cam[:, 2]) < 1e-9, 1e-9, p_cam[:, 2])
    uv = p_cam[:, :2] / z[:, None]
    return uv * np.diag(K)[:2] + K[:2, 2]


def draw_box_and_axes(
    rgb: np.ndarray,
    K: np.ndarray,
    T_cam_obj: np.ndarray,
    bbox_size: np.ndarray,
    colour: tuple[int, int, int] = (255, 255, 0),
    axis_length: float | None = None,
    thickness: int = 2,
) -> np.ndarray:
    """A copy of ``rgb`` (H, W, 3) uint8 with the box ``[0, size]^3`` and the object axes (x red,
    y green, z blue) drawn at ``T_cam_obj`` (4, 4)."""
    out = np.ascontiguousarray(rgb.copy())
    size = np.asarray(bbox_size, float)
    corners = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], float) * size
    px = project_points(K, T_cam_obj, corners)
    for a, b in _BOX_EDGES:
        cv2.line(out, tuple(np.round(px[a]).astype(int)), tuple(np.round(px[b]).astype(int)), colour, thickness, cv2.LINE_AA)
    L = float(axis_length if axis_length is not None else 0.6 * size.max())
    axes = project_points(K, T_cam_obj, np.array([[0, 0, 0], [L, 0, 0], [0, L, 0], [0, 0, L]], float))
    o = tuple(np.round(axes[0]).astype(int))
    for i, c in enumerate([(255, 0, 0), (0, 200, 0), (0, 0, 255)]):
        cv2.arrowedLine(out, o, tuple(np.round(axes[i + 1]).astype(int)), c, thickness + 1, cv2.LINE_AA, tipLength=0.15)
    return out

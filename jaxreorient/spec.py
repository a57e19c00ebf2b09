"""What the algorithm knows of an object: its bounding box, grasp frame, standing set and nominal pose.

The object frame (``docs/design.md``) has its origin at a corner of the bounding box, x along the
handle (horizontal in the nominal pose), z along the table normal in the nominal pose and
y = z x x, so the bounding box is ``[0, sx] x [0, sy] x [0, sz]`` in the object frame.

The paper's standing set ``S`` is a list of conditions "object axis ``a`` is parallel to the
table normal": each is stored as the unit vector ``a`` in the object frame that points up when
the object rests in that pose. Condition 0 is the support face of the nominal pose.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np

from jaxreorient.geometry import check_rigid

__all__ = ["ObjectSpec", "FORMAT_VERSION", "rotation_taking"]

FORMAT_VERSION = 1

# Triangulation of the unit box [0, 1]^3 into 12 outward-facing triangles (two per face).
_BOX_CORNERS_UNIT = np.array(
    [[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.float64
)
_BOX_TRIANGLES = np.array(
    [
        [0, 2, 3], [0, 3, 1],  # z = 0 (bottom), normal -z
        [4, 5, 7], [4, 7, 6],  # z = 1 (top), normal +z
        [0, 1, 5], [0, 5, 4],  # y = 0, normal -y
        [2, 6, 7], [2, 7, 3],  # y = 1, normal +y
        [0, 4, 6], [0, 6, 2],  # x = 0, normal -x
        [1, 3, 7], [1, 7, 5],  # x = 1, normal +x
    ],
    dtype=np.int64,
)


def rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) with ``R @ a = b`` for unit vectors a, b (numpy, host side)."""
    a = np.asarray(a, np.float64) / np.linalg.norm(a)
    b = np.asarray(b, np.float64) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:  # antiparallel: half turn about any axis orthogonal to a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """An object as the reorientation algorithm sees it (host-side, validated at construction)."""

    name: str
    """Object name, e.g. ``"drill"``."""
    bbox_size: np.ndarray
    """(3,) metres: edge lengths of the bounding box ``[0, sx] x [0, sy] x [0, sz]`` (object frame)."""
    T_obj_grasp: np.ndarray
    """(4, 4) the grasp frame G_f in the object frame: origin on the handle surface, x along the
    handle, y pointing into the handle (the approach direction of the hand)."""
    standing_axes_obj: np.ndarray
    """(M, 3) unit vectors in the object frame; condition m of S holds when axis m points along
    the table normal. Row 0 is the nominal support face."""
    standing_names: tuple[str, ...]
    """(M,) a short name per standing condition, e.g. ``("upright", "on_back")``."""
    T_world_obj_nominal: np.ndarray
    """(4, 4) the nominal pose on the table (world frame, table top at z = 0)."""
    standing_tol_rad: float = float(np.deg2rad(5.0))
    """Angle (radians) within which an axis counts as parallel to the table normal."""
    handle_depth_m: float = 0.02
    """Distance (metres) from G_f's origin along its y axis to the handle's centre line: about the
    handle's half thickness. Alternative grasps turn G_f about that line (:meth:`grasps_around_handle`)."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"ObjectSpec.name must be a non-empty string, got {self.name!r}")
        size = np.asarray(self.bbox_size, dtype=np.float64)
        if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
            raise ValueError(f"bbox_size must be 3 positive finite lengths, got {self.bbox_size!r}")
        object.__setattr__(self, "bbox_size", size)
        object.__setattr__(self, "T_obj_grasp", check_rigid(self.T_obj_grasp, "T_obj_grasp"))
        object.__setattr__(
            self, "T_world_obj_nominal", check_rigid(self.T_world_obj_nominal, "T_world_obj_nominal")
        )
        axes = np.asarray(self.standing_axes_obj, dtype=np.float64)
        if axes.ndim != 2 or axes.shape[1] != 3 or axes.shape[0] == 0:
            raise ValueError(
                f"standing_axes_obj must have shape (M, 3) with M >= 1 (S may not be empty), got {axes.shape}"
            )
        if not np.all(np.isfinite(axes)) or np.abs(np.linalg.norm(axes, axis=1) - 1).max() > 1e-6:
            raise ValueError(f"standing_axes_obj rows must be finite unit vectors, got {axes.tolist()}")
        object.__setattr__(self, "standing_axes_obj", axes)
        names = tuple(self.standing_names)
        if len(names) != axes.shape[0]:
            raise ValueError(f"standing_names has {len(names)} entries for {axes.shape[0]} standing axes")
        object.__setattr__(self, "standing_names", names)
        if not (0 < float(self.standing_tol_rad) < np.pi / 2):
            raise ValueError(f"standing_tol_rad must lie in (0, pi/2), got {self.standing_tol_rad!r}")
        object.__setattr__(self, "standing_tol_rad", float(self.standing_tol_rad))
        if not (np.isfinite(self.handle_depth_m) and self.handle_depth_m >= 0):
            raise ValueError(f"handle_depth_m must be finite and >= 0, got {self.handle_depth_m!r}")
        object.__setattr__(self, "handle_depth_m", float(self.handle_depth_m))
        up = self.T_world_obj_nominal[:3, :3] @ axes[0]
        if np.degrees(np.arccos(np.clip(up[2], -1, 1))) > 1e-3:
            raise ValueError(f"{self.name}: the nominal pose must stand on condition 0 ({names[0]})")

    # ---- geometry --------------------------------------------------------------------------------
    def bbox_corners_obj(self) -> np.ndarray:
        """(8, 3) bounding-box corners in the object frame (metres); corner i has bits (x, y, z) of i."""
        return _BOX_CORNERS_UNIT * self.bbox_size

    def bbox_triangles_obj(self) -> np.ndarray:
        """(12, 3, 3) the bounding box as 12 outward-facing triangles (vertices in the object frame)."""
        return self.bbox_corners_obj()[_BOX_TRIANGLES]

    def resting_rotation(self, condition: int, yaw: float = 0.0) -> np.ndarray:
        """(3, 3) ``R_world_obj`` of resting pose ``condition`` of S, turned by ``yaw`` (radians) about
        the table normal. Yaw 0 is the nominal's heading for condition 0 and the smallest tilt away
        from the nominal for the others."""
        m = self._check_condition(condition)
        R_nom = self.T_world_obj_nominal[:3, :3]
        up_now = R_nom @ self.standing_axes_obj[m]
        R_tilt = rotation_taking(up_now, np.array([0.0, 0.0, 1.0]))
        c, s = np.cos(yaw), np.sin(yaw)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return Rz @ R_tilt @ R_nom

    def resting_pose(self, condition: int, yaw: float = 0.0, xy: Any = None) -> np.ndarray:
        """(4, 4) ``T_world_obj`` resting in ``condition`` with the lowest bounding-box point on the
        table (z = 0) and the box centre above ``xy`` (2,) metres (default: the nominal's)."""
        R = self.resting_rotation(condition, yaw)
        centre_obj = 0.5 * self.bbox_size
        if xy is None:
            xy = (self.T_world_obj_nominal[:3, :3] @ centre_obj + self.T_world_obj_nominal[:3, 3])[:2]
        xy = np.asarray(xy, dtype=np.float64)
        if xy.shape != (2,) or not np.all(np.isfinite(xy)):
            raise ValueError(f"xy must be 2 finite numbers, got {xy!r}")
        corners_world = self.bbox_corners_obj() @ R.T
        t = np.zeros(3)
        t[:2] = xy - R[:2] @ centre_obj
        t[2] = -corners_world[:, 2].min()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = t
        return T

    def grasps_around_handle(self, angles_rad) -> np.ndarray:
        """(G, 4, 4) grasp frames turned about the handle's centre line (G_f's x axis, ``handle_depth_m``
        inside the surface) by each angle, each with its origin where the new approach ray from the
        centre line leaves the bounding box. Angle 0 gives G_f itself (origin moved to the box surface
        only if G_f lies off it)."""
        out = []
        R_g, o = self.T_obj_grasp[:3, :3], self.T_obj_grasp[:3, 3]
        centre = o + self.handle_depth_m * R_g[:, 1]
        for phi in np.atleast_1d(np.asarray(angles_rad, np.float64)):
            c, s = np.cos(phi), np.sin(phi)
            R = R_g @ np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
            if abs(phi) < 1e-12:
                origin = o
            else:
                d = -R[:, 1]  # from the centre line out towards the approaching hand
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = np.where(d > 1e-12, (self.bbox_size - centre) / d, np.where(d < -1e-12, -centre / d, np.inf))
                origin = centre + float(np.min(t)) * d
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = origin
            out.append(T)
        return np.stack(out)

    def _check_condition(self, condition: int) -> int:
        m = int(condition)
        if not 0 <= m < len(self.standing_names):
            raise ValueError(
                f"{self.name}: standing condition {condition!r} out of range 0..{len(self.standing_names) - 1}"
            )
        return m

    # ---- serialisation (JSON, never pickle) -----------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict with a format version."""
        return {
            "format_version": FORMAT_VERSION,
            "name": self.name,
            "bbox_size": self.bbox_size.tolist(),
            "T_obj_grasp": self.T_obj_grasp.tolist(),
            "standing_axes_obj": self.standing_axes_obj.tolist(),
            "standing_names": list(self.standing_names),
            "T_world_obj_nominal": self.T_world_obj_nominal.tolist(),
            "standing_tol_rad": self.standing_tol_rad,
            "handle_depth_m": self.handle_depth_m,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ObjectSpec":
        """Inverse of :meth:`to_dict`; raises ``ValueError`` on a missing key or a wrong version."""
        if not isinstance(d, dict):
            raise ValueError(f"ObjectSpec.from_dict expects a dict, got {type(d).__name__}")
        version = d.get("format_version")
        if version != FORMAT_VERSION:
            raise ValueError(f"ObjectSpec format_version {version!r} is not supported (expected {FORMAT_VERSION})")
        keys = ["name", "bbox_size", "T_obj_grasp", "standing_axes_obj", "standing_names", "T_world_obj_nominal"]
        missing = [k for k in keys if k not in d]
        if missing:
            raise ValueError(f"ObjectSpec dict lacks keys {missing}")
        return cls(
            name=d["name"],
            bbox_size=np.asarray(d["bbox_size"], dtype=np.float64),
            T_obj_grasp=np.asarray(d["T_obj_grasp"], dtype=np.float64),
            standing_axes_obj=np.asarray(d["standing_axes_obj"], dtype=np.float64),
            standing_names=tuple(d["standing_names"]),
            T_world_obj_nominal=np.asarray(d["T_world_obj_nominal"], dtype=np.float64),
            standing_tol_rad=float(d.get("standing_tol_rad", np.deg2rad(5.0))),
            handle_depth_m=float(d.get("handle_depth_m", 0.02)),
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_json(cls, text: str) -> "ObjectSpec":
        return cls.from_dict(json.loads(text))

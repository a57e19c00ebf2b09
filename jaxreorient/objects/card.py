"""Object cards: a small versioned JSON file per object, so that the derivation runs once.

A card records where the object comes from (the file, its SHA-256, scale, collision mode, body),
its physical properties (mass, friction), the transform from the file frame to the object frame,
the bounding box, the standing set S (every resting pose confirmed by physics, with its name, up
axis and the quasi-static probability), the nominal pose (a pose of S by name, a yaw and a place
on the table) and G_f. :meth:`ObjectCard.spec` turns it into an :class:`~jaxreorient.ObjectSpec`.

A user may edit a card: rename or drop poses of S, pick another nominal pose or yaw, change the
mass, friction or G_f. The object frame stays the one derived for the nominal pose at ``add``
time (z up there); derive again (``derive_card``) to move it. Loading a card never runs code;
another format version raises ``ValueError``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from jaxreorient._files import replace_atomically
from jaxreorient.geometry import check_rigid
from jaxreorient.objects.derive import (Confirm, Gripper, grasp_handle_depth, grasp_width, object_frame,
                                        stable_poses, top_down_grasp)
from jaxreorient.objects.shape import COLLISION_MODES, ObjectShape, file_sha256, load_shape
from jaxreorient.spec import ObjectSpec, rotation_taking

__all__ = ["ObjectCard", "StandingPose", "derive_card", "CARD_FORMAT", "CARD_VERSION", "CARD_SUFFIX"]

CARD_FORMAT = "jaxreorient.object_card"
CARD_VERSION = 1
CARD_SUFFIX = ".json"


@dataclasses.dataclass(frozen=True)
class StandingPose:
    """One condition of S on a card."""

    name: str
    """E.g. ``"+z_up"`` (the file's +z axis up) or a name the user chose."""
    axis_obj: np.ndarray
    """(3,) unit vector in the object frame that points up in this pose."""
    probability: float = 0.0
    """Quasi-static probability of landing in it (trimesh), for information."""
    rested: int = 0
    """Physics drops near this pose that came to rest in it (of ``drops``)."""
    drops: int = 0
    """Physics drops made to confirm it."""


_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*")


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"object name must be letters, digits and '_.+-' (not first: '.+-'), got {name!r}")
    return name


@dataclasses.dataclass(frozen=True)
class ObjectCard:
    """Everything the pipeline needs of an object from a file (see the module docstring)."""

    name: str
    """Object name (the spec's, the databases')."""
    source: str
    """The object's file: absolute, or relative to the card's folder."""
    source_sha256: str
    """SHA-256 of the file's bytes when the card was made (a changed file is refused)."""
    kind: str
    """``"mjcf"`` or ``"mesh"``."""
    scale: float
    """Metres per file unit."""
    mass_kg: float
    """The object's mass, kg."""
    friction: tuple[float, float, float]
    """MuJoCo friction (sliding, torsional, rolling)."""
    collision: str
    """One of :data:`jaxreorient.objects.COLLISION_MODES`."""
    T_obj_file: np.ndarray
    """(4, 4) maps points in the file frame (after scale) to the object frame."""
    bbox_size: np.ndarray
    """(3,) metres, the bounding box in the object frame."""
    standing: tuple[StandingPose, ...]
    """S: every resting pose kept."""
    nominal: str
    """Name of the nominal pose (one of ``standing``)."""
    nominal_yaw_rad: float
    """Heading of the nominal pose about the table normal, radians (world frame)."""
    nominal_xy_m: tuple[float, float]
    """Where the nominal pose's box centre stands on the table, metres (world frame)."""
    T_obj_grasp: np.ndarray
    """(4, 4) G_f in the object frame."""
    handle_depth_m: float
    """:attr:`ObjectSpec.handle_depth_m`."""
    density_kg_m3: float | None = None
    """The uniform density asked for when the card was made (None: the file's masses or the mass)."""
    body: str | None = None
    """The MJCF body that is the object (None: found by the loader)."""
    standing_tol_deg: float = 5.0
    """:attr:`ObjectSpec.standing_tol_rad`, degrees."""
    com_obj: np.ndarray | None = None
    """(3,) the centre of mass in the object frame, metres (for information; read from the file)."""
    derivation: dict = dataclasses.field(default_factory=dict)
    """How the card was derived (candidate poses, drops, gripper), for information."""
    path: str | None = dataclasses.field(default=None, compare=False)
    """Where the card was read from (not written)."""

    def __post_init__(self) -> None:
        _check_name(self.name)
        if self.kind not in ("mjcf", "mesh"):
            raise ValueError(f"card {self.name}: kind must be 'mjcf' or 'mesh', got {self.kind!r}")
        if self.collision not in COLLISION_MODES:
            raise ValueError(f"card {self.name}: collision must be one of {COLLISION_MODES}, got {self.collision!r}")
        for field in ("scale", "mass_kg"):
            v = getattr(self, field)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"card {self.name}: {field} must be a positive number, got {v!r}")
        fr = tuple(float(v) for v in self.friction)
        if len(fr) != 3 or not all(np.isfinite(v) and v >= 0 for v in fr):
            raise ValueError(f"card {self.name}: friction must be 3 numbers >= 0, got {self.friction!r}")
        object.__setattr__(self, "friction", fr)
        object.__setattr__(self, "T_obj_file", check_rigid(self.T_obj_file, "T_obj_file"))
        object.__setattr__(self, "T_obj_grasp", check_rigid(self.T_obj_grasp, "T_obj_grasp"))
        size = np.asarray(self.bbox_size, np.float64)
        if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
            raise ValueError(f"card {self.name}: bbox_size must be 3 positive lengths, got {self.bbox_size!r}")
        object.__setattr__(self, "bbox_size", size)
        if not self.standing:
            raise ValueError(f"card {self.name}: the standing set is empty")
        names = [s.name for s in self.standing]
        if len(set(names)) != len(names):
            raise ValueError(f"card {self.name}: standing pose names repeat: {names}")
        if self.nominal not in names:
            raise ValueError(f"card {self.name}: the nominal pose {self.nominal!r} is not in the standing set {names}")
        xy = tuple(float(v) for v in self.nominal_xy_m)
        if len(xy) != 2 or not all(np.isfinite(xy)) or not np.isfinite(self.nominal_yaw_rad):
            raise ValueError(f"card {self.name}: nominal_xy_m must be 2 numbers and nominal_yaw_rad finite")
        object.__setattr__(self, "nominal_xy_m", xy)
        object.__setattr__(self, "nominal_yaw_rad", float(self.nominal_yaw_rad))
        if self.density_kg_m3 is not None and not (np.isfinite(self.density_kg_m3) and self.density_kg_m3 > 0):
            raise ValueError(f"card {self.name}: density_kg_m3 must be positive or null, got {self.density_kg_m3!r}")

    # ---- what the pipeline uses ------------------------------------------------------------------
    def spec(self) -> ObjectSpec:
        """The :class:`ObjectSpec`: S with the nominal pose first, the nominal pose on the table."""
        order = sorted(range(len(self.standing)), key=lambda i: self.standing[i].name != self.nominal)
        axes = np.stack([self.standing[i].axis_obj for i in order])
        R_tilt = rotation_taking(axes[0], np.array([0.0, 0.0, 1.0]))
        c, s = np.cos(self.nominal_yaw_rad), np.sin(self.nominal_yaw_rad)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R_tilt
        centre = 0.5 * self.bbox_size
        corners = (np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], float) * self.bbox_size) @ R.T
        T = np.eye(4)
        T[:3, :3] = R
        T[:2, 3] = np.asarray(self.nominal_xy_m) - (R @ centre)[:2]
        T[2, 3] = -corners[:, 2].min()
        return ObjectSpec(name=self.name, bbox_size=self.bbox_size, T_obj_grasp=self.T_obj_grasp,
                          standing_axes_obj=axes, standing_names=tuple(self.standing[i].name for i in order),
                          T_world_obj_nominal=T, standing_tol_rad=float(np.deg2rad(self.standing_tol_deg)),
                          handle_depth_m=self.handle_depth_m)

    def source_path(self) -> Path:
        """The object's file, a relative ``source`` taken from the card's folder."""
        p = Path(self.source)
        if not p.is_absolute() and self.path is not None:
            p = Path(self.path).parent / p
        return p

    def load_shape(self, check_source: bool = True) -> ObjectShape:
        """The object read from its file again, in the object frame (metres).

        Raises:
          ValueError: the file is gone, unreadable, or (``check_source``) changed since the card
            was made.
        """
        src = self.source_path()
        if not src.is_file():
            raise ValueError(f"card {self.name}: its source file {src} does not exist")
        if check_source and file_sha256(src) != self.source_sha256:
            raise ValueError(f"card {self.name}: {src} changed since the card was made (SHA-256 differs); "
                             "add the object again")
        shape = load_shape(src, scale=self.scale, density_kg_m3=self.density_kg_m3, friction=self.friction,
                           collision=self.collision, body=self.body)
        return shape.with_mass(self.mass_kg).transformed(self.T_obj_file)

    def T_file_obj(self) -> np.ndarray:
        """(4, 4) maps object-frame points to the file frame (results back in the file's frame)."""
        return np.linalg.inv(self.T_obj_file)

    def digest(self) -> str:
        """A short hash of everything the card says (for cache keys: an edited card is another object)."""
        return hashlib.sha1(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:12]

    # ---- files -----------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict with the format and its version."""
        return {
            "format": CARD_FORMAT,
            "format_version": CARD_VERSION,
            "name": self.name,
            "source": {"path": self.source, "sha256": self.source_sha256, "kind": self.kind, "scale": self.scale,
                       "collision": self.collision, "body": self.body},
            "mass_kg": self.mass_kg,
            "density_kg_m3": self.density_kg_m3,
            "friction": list(self.friction),
            "T_obj_file": self.T_obj_file.tolist(),
            "bbox_size_m": self.bbox_size.tolist(),
            "com_obj_m": None if self.com_obj is None else np.asarray(self.com_obj, float).tolist(),
            "standing_tol_deg": self.standing_tol_deg,
            "standing": [{"name": s.name, "axis_obj": np.asarray(s.axis_obj, float).tolist(),
                          "probability": s.probability, "rested": s.rested, "drops": s.drops} for s in self.standing],
            "nominal": {"pose": self.nominal, "yaw_deg": float(np.degrees(self.nominal_yaw_rad)),
                        "xy_m": list(self.nominal_xy_m)},
            "T_obj_grasp": self.T_obj_grasp.tolist(),
            "handle_depth_m": self.handle_depth_m,
            "derivation": self.derivation,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], path: str | None = None) -> "ObjectCard":
        """Inverse of :meth:`to_dict`; ``ValueError`` naming ``path`` on a wrong format, version or key."""
        where = path or "object card"
        if not isinstance(d, dict) or d.get("format") != CARD_FORMAT:
            raise ValueError(f"{where}: not a jaxreorient object card (format "
                             f"{d.get('format') if isinstance(d, dict) else type(d).__name__!r})")
        if d.get("format_version") != CARD_VERSION:
            raise ValueError(f"{where}: object card format version {d.get('format_version')!r} is not supported "
                             f"(this jaxreorient reads version {CARD_VERSION})")
        try:
            src = d["source"]
            standing = tuple(
                StandingPose(str(s["name"]), _unit(s["axis_obj"], f"{where}: standing pose {s.get('name')!r}"),
                             float(s.get("probability", 0.0)), int(s.get("rested", 0)), int(s.get("drops", 0)))
                for s in d["standing"])
            nominal = d["nominal"]
            return cls(
                name=d["name"], source=str(src["path"]), source_sha256=str(src["sha256"]), kind=src["kind"],
                scale=float(src["scale"]), collision=src["collision"], body=src.get("body"),
                mass_kg=float(d["mass_kg"]), density_kg_m3=d.get("density_kg_m3"),
                friction=tuple(d["friction"]), T_obj_file=np.asarray(d["T_obj_file"], float),
                bbox_size=np.asarray(d["bbox_size_m"], float), standing=standing, nominal=str(nominal["pose"]),
                nominal_yaw_rad=float(np.deg2rad(float(nominal["yaw_deg"]))), nominal_xy_m=tuple(nominal["xy_m"]),
                T_obj_grasp=np.asarray(d["T_obj_grasp"], float), handle_depth_m=float(d["handle_depth_m"]),
                standing_tol_deg=float(d.get("standing_tol_deg", 5.0)),
                com_obj=None if d.get("com_obj_m") is None else np.asarray(d["com_obj_m"], float),
                derivation=dict(d.get("derivation") or {}), path=path)
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{where}: malformed object card (missing or bad {exc})") from None
        except ValueError as exc:
            if str(exc).startswith(where):
                raise
            raise ValueError(f"{where}: {exc}") from None

    def save(self, path: str | os.PathLike) -> Path:
        """Write the card (JSON) to ``path``; returns the path."""
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(self.to_dict(), indent=1) + "\n"
        return replace_atomically(path, lambda fh: fh.write(text.encode()))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ObjectCard":
        """Read a card written by :meth:`save` (``ValueError`` naming the file when it is not one)."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ValueError(f"{path}: cannot read the object card ({exc.strerror or exc})") from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not a JSON file ({exc})") from None
        return cls.from_dict(d, path=str(path))


def _unit(v, where: str) -> np.ndarray:
    a = np.asarray(v, np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-9:
        raise ValueError(f"{where}: axis must be 3 finite numbers, not all zero, got {v!r}")
    return a / np.linalg.norm(a)


def derive_card(source: str | os.PathLike, name: str, *, scale: float = 1.0, mass_kg: float | None = None,
                density_kg_m3: float | None = None, friction=None, collision: str = "auto", body: str | None = None,
                nominal: str | int | None = None, nominal_yaw_rad: float = 0.0, nominal_xy_m=(0.0, 0.0),
                T_file_grasp=None, gripper: Gripper = Gripper(), confirm: Confirm | None = None,
                min_probability: float = 0.0, standing_tol_deg: float = 5.0, min_rest_fraction: float = 0.75,
                shape: ObjectShape | None = None) -> ObjectCard:
    """Derive an object's card from its file.

    Args:
      source: the MJCF or mesh file (see :func:`jaxreorient.objects.load_shape`).
      name: the object's name.
      scale, mass_kg, density_kg_m3, friction, collision, body: as :func:`load_shape`.
      nominal: the nominal pose, a name of :func:`stable_poses` (e.g. ``"+z_up"``) or an index into
        the confirmed poses, most probable first; None: the most probable confirmed pose.
      nominal_yaw_rad: the nominal pose's heading about the table normal (world frame), radians.
      nominal_xy_m: (2,) where its box centre stands on the table, metres (world frame).
      T_file_grasp: (4, 4) G_f in the file frame (after scale; x along the handle, y the approach);
        None: a top-down grasp (:func:`top_down_grasp`).
      gripper: the hand whose opening the grasp must fit.
      confirm: physics for the resting poses (:data:`Confirm`); None keeps every stable pose
        unconfirmed (``rested`` and ``drops`` 0 on the card).
      min_probability: poses less likely than this are not considered.
      standing_tol_deg: the spec's standing tolerance, degrees.
      min_rest_fraction: a pose is kept when at least this share of its drops rest in it.
      shape: the object already loaded from ``source`` with these options (saves reading it again).

    Raises:
      ValueError: the file cannot be read, the object has no stable pose (none confirmed), the
        nominal pose is unknown, or the grasp does not fit the gripper; the message names the file.
    """
    _check_name(name)
    source = Path(source)
    if shape is None:
        shape = load_shape(source, scale=scale, mass_kg=mass_kg, density_kg_m3=density_kg_m3, friction=friction,
                           collision=collision, body=body)
    poses = stable_poses(shape, min_probability=min_probability)
    rested, drops = np.zeros(len(poses), int), 0
    if confirm is not None:
        rested, drops = confirm(shape, np.stack([p.up for p in poses]))
        rested = np.asarray(rested, int)
        kept = [i for i in range(len(poses)) if rested[i] >= max(1, min_rest_fraction * drops)]
    else:
        kept = list(range(len(poses)))
    candidates = [{"name": p.name, "up_file": p.up.tolist(), "probability": round(p.probability, 6),
                   "rested": int(rested[i]), "drops": int(drops), "kept": i in kept} for i, p in enumerate(poses)]
    if not kept:
        raise ValueError(f"{source}: the object has no stable pose: none of the {len(poses)} resting poses of its "
                         f"convex hull held in physics ({', '.join(p.name for p in poses)})")
    if nominal is None:
        nom = kept[0]
    elif isinstance(nominal, (int, np.integer)) or (isinstance(nominal, str) and nominal.isdigit()):
        k = int(nominal)
        if not 0 <= k < len(kept):
            raise ValueError(f"{source}: nominal pose index {k} out of range 0..{len(kept) - 1} "
                             f"({', '.join(poses[i].name for i in kept)})")
        nom = kept[k]
    else:
        names = [poses[i].name for i in kept]
        if nominal not in names:
            dropped = [p.name for i, p in enumerate(poses) if i not in kept]
            raise ValueError(f"{source}: no stable pose named {nominal!r}; the poses are {', '.join(names)}"
                             + (f" (not held in physics: {', '.join(dropped)})" if dropped and nominal in dropped
                                else ""))
        nom = kept[names.index(nominal)]
    T_file_grasp_ = None if T_file_grasp is None else check_rigid(T_file_grasp, "T_file_grasp")
    x_hint = None if T_file_grasp_ is None else T_file_grasp_[:3, 0]
    T_obj_file, bbox = object_frame(shape, poses[nom].up, x_hint)
    shape_obj = shape.transformed(T_obj_file)
    tri = shape_obj.triangles
    if T_file_grasp_ is None:
        T_obj_grasp = top_down_grasp(tri, bbox)
    else:
        T_obj_grasp = T_obj_file @ T_file_grasp_
    depth = grasp_handle_depth(tri, T_obj_grasp, reach=float(np.linalg.norm(bbox)) + 1.0)
    width = grasp_width(shape_obj.visual_points(), T_obj_grasp, gripper)
    if width > gripper.max_opening_m:
        raise ValueError(f"{source}: the object does not fit the gripper: {1000 * width:.0f} mm across the grasp "
                         f"(G_f's z), the hand opens {1000 * gripper.max_opening_m:.0f} mm")
    R = T_obj_file[:3, :3]
    standing = tuple(StandingPose(poses[i].name, R @ poses[i].up, round(poses[i].probability, 6), int(rested[i]),
                                  int(drops)) for i in kept)
    try:
        src_text = str(source.resolve())
    except OSError:
        src_text = str(source)
    card = ObjectCard(
        name=name, source=src_text, source_sha256=file_sha256(source), kind=shape.kind, scale=float(scale),
        mass_kg=float(shape.mass_kg), friction=shape.friction, collision=collision, T_obj_file=T_obj_file,
        bbox_size=bbox, standing=standing, nominal=poses[nom].name, nominal_yaw_rad=float(nominal_yaw_rad),
        nominal_xy_m=tuple(float(v) for v in nominal_xy_m), T_obj_grasp=T_obj_grasp, handle_depth_m=depth,
        density_kg_m3=density_kg_m3, body=body, standing_tol_deg=standing_tol_deg, com_obj=shape_obj.com,
        derivation={"candidates": candidates, "grasp": "given" if T_file_grasp_ is not None else "top_down",
                    "grasp_width_m": round(width, 5), "gripper": dataclasses.asdict(gripper),
                    "triangles": shape.num_triangles, "textured": shape.textured, "notes": list(shape.notes)})
    card.spec()  # validated now, not at first use
    return card

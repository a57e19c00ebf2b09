"""Photos with known poses: the views file, and :class:`DatabaseView` s loaded from it.

A views file is JSON (paths relative to the file's folder; metres throughout)::

    {"format": "jaxreorient.views", "format_version": 1,
     "object": "juice_box",                              # poses in the project's object frame, or
     "model": {"path": "mug.ply", "unit_m": 0.001},      # poses in this mesh's frame
     "depth_unit_m": 0.001,                              # metres per depth-image unit
     "nominal_view": 0,                                  # optional: the view showing the nominal pose
     "views": [{"image": "rgb/000.png",
                "K": [fx, fy, cx, cy],                   # or [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
                "T_cam_obj": [[...], [...], [...], [0, 0, 0, 1]],   # the object's pose, metres
                "mask": "mask/000.png",                  # optional, object pixels non-zero
                "depth": "depth/000.png"}]}              # optional, uint16 or float depth

``"object"`` names an object the project knows (the caller resolves it); ``"model"`` gives its
mesh, from which the object frame is derived (:func:`jaxreorient.datasets.model_frame`) and the poses
are converted into it. A view without a mask takes its features inside the object's projected
silhouette (the mesh's, else the bounding box's).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from jaxreorient.geometry import check_rigid
from jaxreorient.perception.database import DatabaseView
from jaxreorient.perception.estimator import check_camera_matrix
from jaxreorient.spec import ObjectSpec

__all__ = [
    "VIEWS_FORMAT",
    "VIEWS_VERSION",
    "ViewEntry",
    "ViewSet",
    "check_entries",
    "check_pose",
    "database_views",
    "image_size",
    "parse_K",
    "read_depth",
    "read_mask",
    "read_rgb",
    "read_views_file",
    "silhouette_mask",
]

VIEWS_FORMAT = "jaxreorient.views"
VIEWS_VERSION = 1


@dataclasses.dataclass(frozen=True)
class ViewEntry:
    """One photo with its known pose (checked: the files exist, K and the pose are valid)."""

    index: int
    """Position in its list (error messages name it)."""
    image: Path
    """The colour (or grey) image."""
    K: np.ndarray
    """(3, 3) intrinsics, pixels."""
    T_cam_frame: np.ndarray
    """(4, 4) the pose of the frame the poses are given in (object or model frame), metres."""
    mask: Path | None = None
    """Object pixels (non-zero), or None."""
    depth: Path | None = None
    """Depth image, or None."""
    depth_unit_m: float | None = None
    """Metres per depth-image unit."""
    source: str = ""
    """Where the entry comes from, for messages (``"views.json: views[3]"``)."""
    im_id: int | None = None
    """Dataset image id (BOP), if any."""


@dataclasses.dataclass(frozen=True)
class ViewSet:
    """The contents of a views file."""

    path: Path
    entries: tuple[ViewEntry, ...]
    object_name: str | None
    """``"object"``: a name the caller resolves (poses in the object frame); None with a model."""
    model_path: Path | None
    """``"model"``'s mesh file (poses in its frame), or None."""
    model_unit_m: float
    nominal_view: int


def parse_K(value, where: str) -> np.ndarray:
    """``[fx, fy, cx, cy]`` or a 3x3 nested list -> (3, 3) float64, or ValueError naming ``where``."""
    try:
        a = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: K must be [fx, fy, cx, cy] or a 3x3 matrix of numbers, got {value!r}") from None
    if a.shape == (4,):
        fx, fy, cx, cy = a
        a = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif a.shape == (9,):
        a = a.reshape(3, 3)
    if a.shape != (3, 3):
        raise ValueError(f"{where}: K must be [fx, fy, cx, cy] or a 3x3 matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: K is not finite ({a.tolist()})")
    try:
        return check_camera_matrix(a)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


def check_pose(value, where: str) -> np.ndarray:
    """A (4, 4) rigid transform (nested list or 16 numbers) or ValueError naming ``where``."""
    try:
        T = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: T_cam_obj must be a 4x4 matrix of numbers") from None
    if T.shape == (16,):
        T = T.reshape(4, 4)
    try:
        return check_rigid(T, "T_cam_obj")
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


def _existing(folder: Path, rel, where: str, what: str) -> Path:
    if not isinstance(rel, str) or not rel:
        raise ValueError(f"{where}: {what} must be a file path (relative to the views file), got {rel!r}")
    p = Path(rel) if Path(rel).is_absolute() else folder / rel
    if not p.is_file():
        raise ValueError(f"{where}: {what} file {p} does not exist")
    return p


def read_views_file(path: str | os.PathLike) -> ViewSet:
    """Read and check a views file: every entry's files exist, its K is a finite pinhole matrix and
    its pose is rigid (:func:`jaxreorient.geometry.check_rigid`); image sizes are checked as the
    views are loaded (:func:`database_views`).

    Raises:
      ValueError: one line naming the file and the entry (``views[i]``) and what is wrong.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such views file")
    try:
        d = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a JSON views file ({e})") from None
    if not isinstance(d, dict) or d.get("format") != VIEWS_FORMAT:
        raise ValueError(f"{path}: not a views file (expected \"format\": \"{VIEWS_FORMAT}\")")
    if d.get("format_version") != VIEWS_VERSION:
        raise ValueError(f"{path}: views file version {d.get('format_version')!r} is not supported (this jaxreorient "
                         f"reads version {VIEWS_VERSION})")
    folder = path.parent
    if ("object" in d) == ("model" in d):
        raise ValueError(f"{path}: give exactly one of \"object\" (a known object; poses in its object frame) and "
                         f"\"model\" (its mesh; poses in the mesh's frame)")
    model_path, unit, name = None, 1.0, None
    if "model" in d:
        m = d["model"]
        if not isinstance(m, dict):
            raise ValueError(f"{path}: \"model\" must be {{\"path\": ..., \"unit_m\": ...}}")
        model_path = _existing(folder, m.get("path"), f"{path}: model", "the mesh")
        unit = m.get("unit_m", 1.0)
        if not (isinstance(unit, (int, float)) and np.isfinite(unit) and unit > 0):
            raise ValueError(f"{path}: model unit_m must be a positive number of metres per mesh unit, got {unit!r}")
    else:
        name = d["object"]
        if not isinstance(name, str) or not name:
            raise ValueError(f"{path}: \"object\" must be an object's name or card file, got {name!r}")
    depth_unit = d.get("depth_unit_m")
    views = d.get("views")
    if not isinstance(views, list) or not views:
        raise ValueError(f"{path}: \"views\" must be a non-empty list of views")
    entries = []
    for i, v in enumerate(views):
        where = f"{path}: views[{i}]"
        if not isinstance(v, dict):
            raise ValueError(f"{where}: must be an object with image, K, T_cam_obj")
        unknown = sorted(set(v) - {"image", "K", "T_cam_obj", "mask", "depth"})
        if unknown:
            raise ValueError(f"{where}: unknown keys {', '.join(unknown)}")
        for key in ("image", "K", "T_cam_obj"):
            if key not in v:
                raise ValueError(f"{where}: missing {key!r}")
        depth = _existing(folder, v["depth"], where, "depth") if v.get("depth") is not None else None
        if depth is not None and not (isinstance(depth_unit, (int, float)) and np.isfinite(depth_unit)
                                      and depth_unit > 0):
            raise ValueError(f"{path}: views with depth need \"depth_unit_m\" (metres per depth unit, e.g. 0.001), "
                             f"got {depth_unit!r}")
        entries.append(ViewEntry(
            index=i, image=_existing(folder, v["image"], where, "image"), K=parse_K(v["K"], where),
            T_cam_frame=check_pose(v["T_cam_obj"], where),
            mask=_existing(folder, v["mask"], where, "mask") if v.get("mask") is not None else None,
            depth=depth, depth_unit_m=float(depth_unit) if depth is not None else None, source=where))
    nominal = d.get("nominal_view", 0)
    if not isinstance(nominal, int) or not 0 <= nominal < len(entries):
        raise ValueError(f"{path}: nominal_view must be an index 0..{len(entries) - 1}, got {nominal!r}")
    return ViewSet(path=path, entries=tuple(entries), object_name=name, model_path=model_path,
                   model_unit_m=float(unit), nominal_view=nominal)


# ---- images ---------------------------------------------------------------------------------------
def image_size(path: Path, where: str) -> tuple[int, int]:
    """(width, height) of an image file from its header, or ValueError naming ``where``."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, UnidentifiedImageError) as e:
        raise ValueError(f"{where}: {path} is not a readable image ({e})") from None


def read_rgb(path: Path, where: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB (grey images are expanded), or ValueError naming ``where``."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{where}: {path} is not a readable image")
    if img.dtype == np.uint16:  # 16-bit photos (e.g. BOP's gray/ TIFFs): to 8 bits
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8:
        raise ValueError(f"{where}: {path} has {img.dtype} pixels; expected an 8-bit image")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_mask(path: Path, size: tuple[int, int], where: str) -> np.ndarray:
    """(H, W) bool, non-zero pixels, checked against the image's ``size`` (W, H)."""
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise ValueError(f"{where}: mask {path} is not a readable image")
    if (m.shape[1], m.shape[0]) != tuple(size):
        raise ValueError(f"{where}: mask {path} is {m.shape[1]}x{m.shape[0]}, its image is {size[0]}x{size[1]}")
    return (m if m.ndim == 2 else m.max(axis=2)) > 0


def read_depth(path: Path, unit_m: float, size: tuple[int, int], where: str) -> np.ndarray:
    """(H, W) float32 metres (0 where the sensor has none), checked against ``size`` (W, H)."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.ndim != 2:
        raise ValueError(f"{where}: depth {path} is not a one-channel image")
    if (d.shape[1], d.shape[0]) != tuple(size):
        raise ValueError(f"{where}: depth {path} is {d.shape[1]}x{d.shape[0]}, its image is {size[0]}x{size[1]}")
    out = d.astype(np.float32) * np.float32(unit_m)
    return np.where(np.isfinite(out), out, 0.0).astype(np.float32)


def silhouette_mask(triangles: np.ndarray, K: np.ndarray, T_cam_frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) bool, the pixels covered by ``triangles`` (T, 3, 3), metres in the pose's frame, seen at
    ``T_cam_frame`` (4, 4) with ``K``; triangles behind the camera are skipped."""
    W, H = size
    p = triangles.reshape(-1, 3) @ T_cam_frame[:3, :3].T + T_cam_frame[:3, 3]
    z = p[:, 2].reshape(-1, 3)
    front = (z > 1e-6).all(axis=1)
    uv = (p[:, :2] / np.maximum(p[:, 2:], 1e-6)) * np.diag(K)[:2] + K[:2, 2]
    polys = np.round(uv.reshape(-1, 3, 2)[front] * 4).astype(np.int32)  # 2 bits of sub-pixel precision
    mask = np.zeros((H, W), np.uint8)
    # One triangle at a time: fillPoly given many polygons fills their overlaps by the even-odd rule.
    for tri in polys:
        cv2.fillConvexPoly(mask, tri, 1, lineType=cv2.LINE_8, shift=2)
    return mask.astype(bool)


def check_entries(entries: Sequence[ViewEntry], need_depth: bool = False) -> tuple[int, int]:
    """Check every entry's files before any is loaded: images of one size, masks and depth images of
    their image's size (from the files' headers), depth where ``need_depth``. Returns (W, H).

    Raises:
      ValueError: naming the entry and the file.
    """
    if not entries:
        raise ValueError("no views (the selection is empty)")
    size0 = None
    for e in entries:
        size = image_size(e.image, e.source)
        if size0 is None:
            size0 = size
        elif size != size0:
            raise ValueError(f"{e.source}: image {e.image} is {size[0]}x{size[1]}, the first view's is "
                             f"{size0[0]}x{size0[1]}; one database takes images of one size")
        for what, p in (("mask", e.mask), ("depth", e.depth)):
            if p is not None and image_size(p, e.source) != size:
                w, h = image_size(p, e.source)
                raise ValueError(f"{e.source}: {what} {p} is {w}x{h}, its image is {size[0]}x{size[1]}")
        if need_depth and e.depth is None:
            raise ValueError(f"{e.source}: no depth image, needed for backproject='depth'")
    return size0


def database_views(entries: Sequence[ViewEntry], spec: ObjectSpec, T_obj_frame: np.ndarray | None = None,
                   triangles_frame: np.ndarray | None = None, *, need_depth: bool = False) -> Iterator[DatabaseView]:
    """Load each entry as a :class:`DatabaseView` in the object frame (lazily: one image in memory).

    Args:
      entries: the views (:func:`read_views_file`, :func:`jaxreorient.datasets.bop_images`).
      spec: the object.
      T_obj_frame: (4, 4) maps the frame the poses are given in to the object frame (a model's
        :attr:`~jaxreorient.datasets.ModelFrame.T_obj_model`); None: they are in the object frame.
      triangles_frame: (T, 3, 3) the object's mesh in the poses' frame (metres): a view without a
        mask takes its features inside the mesh's silhouette; None: inside the bounding box's.
      need_depth: every view must have a depth image (``backproject="depth"``).

    Raises:
      ValueError: naming the entry: an unreadable image, a mask or depth of another size than
        its image, a missing depth image where one is needed, images of different sizes.
    """
    T_frame_obj = np.eye(4) if T_obj_frame is None else np.linalg.inv(check_rigid(T_obj_frame, "T_obj_frame"))
    tri = triangles_frame
    if tri is None:
        tri = spec.bbox_triangles_obj() @ T_frame_obj[:3, :3].T + T_frame_obj[:3, 3]
    size = check_entries(entries, need_depth)
    for e in entries:
        rgb = read_rgb(e.image, e.source)
        if (rgb.shape[1], rgb.shape[0]) != size:  # a header that lied
            raise ValueError(f"{e.source}: image {e.image} decodes to {rgb.shape[1]}x{rgb.shape[0]}, not {size[0]}x{size[1]}")
        mask = read_mask(e.mask, size, e.source) if e.mask is not None else silhouette_mask(tri, e.K, e.T_cam_frame,
                                                                                             size)
        depth = read_depth(e.depth, e.depth_unit_m, size, e.source) if e.depth is not None else None
        yield DatabaseView(rgb=rgb, T_cam_obj=e.T_cam_frame @ T_frame_obj, mask=mask, depth=depth, K=e.K)

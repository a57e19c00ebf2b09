"""The multi-view feature database (paper IV-B, training): ORB features of the object rendered from
known poses, each keypoint back-projected to a 3-D point in the object frame.

Files are ``.npz`` archives loaded with ``allow_pickle=False``: arrays plus one JSON metadata
string (format version, object spec, camera, parameters). Loading someone else's file never
runs code, and a truncated, corrupted or foreign file raises a ``ValueError`` naming the file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile
import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import jax.numpy as jnp
import numpy as np

from jaxreorient._files import replace_atomically
from jaxreorient.perception.features import OrbConfig, detect_orb
from jaxreorient.perception.raycast import (
    MESH_CHUNK_TRIANGLES,
    backproject_depth,
    backproject_to_box,
    backproject_to_mesh,
)
from jaxreorient.perception.triangulate import (
    TriangulateConfig,
    triangulate_view_keypoints,
)
from jaxreorient.spec import ObjectSpec

__all__ = [
    "BACKPROJECT_METHODS",
    "DATABASE_FORMAT",
    "DATABASE_VERSION",
    "Database",
    "DatabaseView",
    "build_database",
    "build_databases",
    "rebackproject_to_box",
    "rebackproject_to_mesh",
    "retriangulate",
]

DATABASE_FORMAT = "jaxreorient.database"
DATABASE_VERSION = 1
BACKPROJECT_METHODS = ("bbox", "depth", "triangulate", "mesh")

_ARRAYS = {
    # name: (dtype, trailing shape)
    "descriptors": (np.uint8, (32,)),
    "points_px": (np.float32, (2,)),
    "points_obj": (np.float32, (3,)),
    "view_index": (np.int32, ()),
}
_VIEW_ARRAYS = {"T_cam_obj_views": (np.float64, (4, 4)), "view_condition": (np.int32, ()), "view_yaw": (np.float64, ())}
_ZIP_MAGIC = b"PK\x03\x04"  # every .npz archive starts with a zip local file header


@dataclasses.dataclass(frozen=True)
class DatabaseView:
    """One training image of the object with its known pose."""

    rgb: np.ndarray
    """(H, W, 3) uint8 image."""
    T_cam_obj: np.ndarray
    """(4, 4) the object's pose in the camera frame."""
    condition: int = 0
    """Index of the standing condition of S the object rests in."""
    yaw: float = 0.0
    """Yaw about the table normal (radians) relative to the condition's canonical heading."""
    mask: np.ndarray | None = None
    """(H, W) bool, where the object is (features are taken only there; the paper's 'features
    extracted from the object')."""
    depth: np.ndarray | None = None
    """(H, W) float32 metric depth, needed for depth back-projection."""
    K: np.ndarray | None = None
    """(3, 3) this view's intrinsics when they differ from the database's ``K`` (photos of
    several cameras or zoom settings); None: the database's."""


@dataclasses.dataclass(frozen=True)
class Database:
    """Descriptors and 2-D/3-D points of every view, and what they were made with."""

    descriptors: np.ndarray
    """(D, 32) uint8 ORB descriptors."""
    points_px: np.ndarray
    """(D, 2) float32 keypoint pixels in their view."""
    points_obj: np.ndarray
    """(D, 3) float32 back-projected 3-D points in the object frame (metres)."""
    view_index: np.ndarray
    """(D,) int32 the view each entry comes from."""
    T_cam_obj_views: np.ndarray
    """(V, 4, 4) pose of the object in the camera frame for each view."""
    view_condition: np.ndarray
    """(V,) int32 standing condition of each view."""
    view_yaw: np.ndarray
    """(V,) float64 yaw of each view (radians)."""
    nominal_view: int
    """Index of the view that shows the nominal pose (its rotation is the paper's R_CN)."""
    spec: ObjectSpec
    """The object the database describes."""
    K: np.ndarray
    """(3, 3) intrinsics of the training camera."""
    image_size: tuple[int, int]
    """(width, height) of the training images, pixels."""
    backproject: str
    """``"bbox"`` (paper: Möller–Trumbore onto the bounding box), ``"depth"`` (the rendered depth),
    ``"triangulate"`` (matched across neighbouring views and triangulated; no depth sensor) or
    ``"mesh"`` (Möller–Trumbore onto the object's own triangle mesh)."""
    params: dict[str, Any]
    """Build parameters (ORB settings, yaw step, ...), JSON-serialisable."""

    def __post_init__(self) -> None:
        D = len(self.descriptors)
        for name, (dtype, trail) in _ARRAYS.items():
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.dtype != dtype or a.shape != (D, *trail):
                raise ValueError(f"Database.{name} must be {dtype.__name__} of shape {(D, *trail)}, got "
                                 f"{getattr(a, 'dtype', type(a))} {getattr(a, 'shape', '')}")
        V = len(self.T_cam_obj_views)
        for name, (dtype, trail) in _VIEW_ARRAYS.items():
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.shape != (V, *trail):
                raise ValueError(f"Database.{name} must have shape {(V, *trail)}, got {getattr(a, 'shape', '')}")
        if V == 0:
            raise ValueError("Database has no views")
        if D and (self.view_index.min() < 0 or self.view_index.max() >= V):
            raise ValueError(f"Database.view_index out of range 0..{V - 1}")
        if not 0 <= int(self.nominal_view) < V:
            raise ValueError(f"nominal_view {self.nominal_view} out of range 0..{V - 1}")
        if self.backproject not in BACKPROJECT_METHODS:
            raise ValueError(f"backproject must be one of {BACKPROJECT_METHODS}, got {self.backproject!r}")
        if not (np.all(np.isfinite(self.points_obj)) and np.all(np.isfinite(self.points_px))):
            raise ValueError("Database points contain NaN or inf")

    @property
    def T_obj_model(self) -> np.ndarray:
        """(4, 4) maps points of the frame the object's model (a dataset's mesh, metres) is given
        in to the object frame (``params["T_obj_model"]``, written by builders from such data);
        the identity for objects defined in the object frame. A pose in the model's frame is
        ``T_cam_model = T_cam_obj @ T_obj_model``."""
        T = self.params.get("T_obj_model")
        return np.eye(4) if T is None else np.asarray(T, np.float64)

    @property
    def R_cam_nominal(self) -> np.ndarray:
        """(3, 3) the paper's R_CN: the nominal pose's rotation in the training camera frame."""
        return self.T_cam_obj_views[self.nominal_view][:3, :3]

    def __len__(self) -> int:
        return len(self.descriptors)

    # ---- files -------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write the database to exactly ``path`` (an ``.npz`` archive whatever the name says),
        through a temporary file renamed into place; returns the path written."""
        path = Path(path)
        meta = {
            "format": DATABASE_FORMAT,
            "format_version": DATABASE_VERSION,
            "object": self.spec.name,
            "spec": self.spec.to_dict(),
            "K": np.asarray(self.K).tolist(),
            "image_size": list(self.image_size),
            "backproject": self.backproject,
            "nominal_view": int(self.nominal_view),
            "params": self.params,
        }
        arrays = {name: getattr(self, name) for name in (*_ARRAYS, *_VIEW_ARRAYS)}
        # Never a half-written database under the final name, nor two processes in one file.
        return replace_atomically(path, lambda fh: np.savez_compressed(fh, meta=np.array(json.dumps(meta)), **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike, expected_object: str | None = None) -> Database:
        """Read a database written by :meth:`save`, checking format, version, shapes and object.

        Raises:
          FileNotFoundError: ``path`` does not exist.
          ValueError: naming the file: ``"<path>: not a jaxreorient database (...)"`` for anything
            that is not one (random bytes, another ``.npy``/``.npz`` or zip file, Python objects,
            which are never loaded), ``"<path>: truncated or corrupted database file (...)"``
            for a damaged one, or a version, object or contents mismatch.
        """
        path = Path(path)
        if path.is_dir():
            raise ValueError(f"{path}: is a directory, not a jaxreorient database file")
        try:
            # Our own handle: np.load leaks its file when the archive is truncated.
            with open(path, "rb") as fh:
                magic = fh.read(len(_ZIP_MAGIC))
                if magic != _ZIP_MAGIC:
                    what = "an empty file" if not magic else "not an .npz archive"
                    raise ValueError(f"{path}: not a jaxreorient database ({what})")
                fh.seek(0)
                with np.load(fh, allow_pickle=False) as z:
                    files = set(z.files)
                    missing = sorted({"meta", *_ARRAYS, *_VIEW_ARRAYS} - files)
                    if missing:
                        raise ValueError(f"{path}: not a jaxreorient database (missing {', '.join(missing)})")
                    meta_array = z["meta"]
                    if meta_array.dtype.kind != "U" or meta_array.shape != ():
                        raise ValueError(f"{path}: not a jaxreorient database (its meta entry is not one string)")
                    meta = json.loads(str(meta_array[()]))
                    arrays = {name: z[name] for name in (*_ARRAYS, *_VIEW_ARRAYS)}
        except FileNotFoundError:
            raise
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, KeyError, json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: truncated or corrupted database file ({type(e).__name__}: {e})") from e
        except ValueError as e:
            if str(e).startswith(str(path)):
                raise
            if "allow_pickle" in str(e) or "pickle" in str(e):
                # numpy's message advises unsafe loading; a database never holds Python objects.
                raise ValueError(f"{path}: not a jaxreorient database (it holds Python objects, which are never "
                                 "loaded)") from None
            raise ValueError(f"{path}: truncated or corrupted database file ({e})") from e
        if not isinstance(meta, dict) or meta.get("format") != DATABASE_FORMAT:
            raise ValueError(f"{path}: not a jaxreorient database (format {meta.get('format') if isinstance(meta, dict) else meta!r})")
        if meta.get("format_version") != DATABASE_VERSION:
            raise ValueError(f"{path}: database format version {meta.get('format_version')!r} is not supported "
                             f"(this jaxreorient reads version {DATABASE_VERSION})")
        if expected_object is not None and meta.get("object") != expected_object:
            raise ValueError(f"{path}: database is for object {meta.get('object')!r}, not {expected_object!r}")
        try:
            return cls(
                descriptors=arrays["descriptors"], points_px=arrays["points_px"], points_obj=arrays["points_obj"],
                view_index=arrays["view_index"], T_cam_obj_views=arrays["T_cam_obj_views"],
                view_condition=arrays["view_condition"], view_yaw=arrays["view_yaw"],
                nominal_view=int(meta["nominal_view"]), spec=ObjectSpec.from_dict(meta["spec"]),
                K=np.asarray(meta["K"], np.float64), image_size=tuple(int(v) for v in meta["image_size"]),
                backproject=meta["backproject"], params=dict(meta.get("params", {})),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: inconsistent database contents ({e})") from e


def rebackproject_to_box(db: Database) -> Database:
    """The same keypoints and descriptors back-projected onto the bounding box instead (the paper's
    method), from the stored 2-D points and view poses; entries whose ray misses the box are dropped.
    Lets one rendering pass give both a depth and a bounding-box database."""
    triangles = jnp.asarray(db.spec.bbox_triangles_obj())
    return _rebackproject(db, lambda px, T, n_pad: _box_points(px, db.K, T, triangles, n_pad), "bbox", {})


def rebackproject_to_mesh(db: Database, triangles_obj, chunk: int = MESH_CHUNK_TRIANGLES) -> Database:
    """The same keypoints and descriptors back-projected onto the object's triangle mesh
    ``triangles_obj`` (T, 3, 3) metres in the object frame (:func:`backproject_to_mesh`), from the
    stored 2-D points and view poses; entries whose ray misses the mesh are dropped. Lets one
    rendering pass give a depth, a bounding-box and a mesh database."""
    triangles = _mesh_triangles(triangles_obj)
    return _rebackproject(db, lambda px, T, n_pad: _mesh_points(px, db.K, T, triangles, n_pad, chunk), "mesh",
                          {"mesh_triangles": int(triangles.shape[0])})


def _rebackproject(db: Database, view_points, method: str, params: dict) -> Database:
    """``db`` with its stored pixels back-projected again, view by view, by ``view_points(points_px
    (n, 2), T_cam_obj (4, 4), n_pad) -> ((n, 3) points, (n,) hits)``; misses are dropped."""
    _check_one_camera(db, method)
    keep, points = np.zeros(len(db), bool), np.zeros((len(db), 3), np.float32)
    n_pad = max(1, int(np.bincount(db.view_index).max())) if len(db) else 1
    for v, T in enumerate(db.T_cam_obj_views):
        sel = np.flatnonzero(db.view_index == v)
        if len(sel):
            points[sel], keep[sel] = view_points(db.points_px[sel], T, n_pad)
    return dataclasses.replace(
        db, descriptors=db.descriptors[keep], points_px=db.points_px[keep], points_obj=points[keep],
        view_index=db.view_index[keep], backproject=method,
        params={**db.params, "derived_from": db.backproject, **params},
    )


def _check_one_camera(db: Database, method: str) -> None:
    if db.params.get("per_view_K"):
        raise ValueError(f"the database's views were taken with several cameras (their K are not stored); build "
                         f"it again with backproject={method!r} instead of re-back-projecting it")


def _mesh_triangles(triangles_obj) -> jnp.ndarray:
    tri = np.asarray(triangles_obj, np.float64) if triangles_obj is not None else None
    if tri is None or tri.ndim != 3 or tri.shape[1:] != (3, 3) or len(tri) < 1 or not np.all(np.isfinite(tri)):
        raise ValueError("triangles_obj must be a finite (T, 3, 3) array of the object's triangles (object frame, "
                         f"metres) for backproject='mesh', got {None if tri is None else tri.shape}")
    return jnp.asarray(tri)


def _mesh_points(points_px: np.ndarray, K: np.ndarray, T_cam_obj: np.ndarray, triangles, n_pad: int, chunk: int):
    """Möller–Trumbore back-projection onto the mesh of (n, 2) pixels padded to ``n_pad`` rows;
    returns (n, 3) float32 points and (n,) bool hits."""
    n = len(points_px)
    p, ok = backproject_to_mesh(_padded_px(points_px, n_pad), jnp.asarray(K), jnp.asarray(T_cam_obj), triangles,
                                chunk=chunk)
    return np.asarray(p)[:n].astype(np.float32), np.asarray(ok, bool)[:n]


def _padded_px(points_px: np.ndarray, n_pad: int) -> jnp.ndarray:
    """(n, 2) pixels padded with NaN rows to at least ``n_pad`` (one compiled back-projection for
    every view; NaN rows come back as misses)."""
    n = len(points_px)
    padded = np.full((max(n, n_pad), 2), np.nan, np.float32)
    padded[:n] = points_px
    return jnp.asarray(padded)


def _box_points(points_px: np.ndarray, K: np.ndarray, T_cam_obj: np.ndarray, triangles, n_pad: int):
    """Möller–Trumbore back-projection of (n, 2) pixels padded to ``n_pad`` rows; returns (n, 3)
    float32 points and (n,) bool hits."""
    n = len(points_px)
    p, ok = backproject_to_box(_padded_px(points_px, n_pad), jnp.asarray(K), jnp.asarray(T_cam_obj), triangles)
    return np.asarray(p)[:n].astype(np.float32), np.asarray(ok, bool)[:n]


def _triangulated(points_px, descriptors, T_cam_obj_views, view_condition, K, spec: ObjectSpec,
                  config: TriangulateConfig, n_pad: int, images=None, progress=None):
    """Per view, (N_v, 3) float32 triangulated points and (N_v,) bool keep mask; keypoints that
    cannot be triangulated are dropped or, with ``config.fallback == "bbox"``, projected onto the box."""
    points, ok, _ = triangulate_view_keypoints(points_px, descriptors, T_cam_obj_views, view_condition, K,
                                               spec.bbox_size, config, images=images, progress=progress)
    if config.fallback == "bbox":
        triangles = jnp.asarray(spec.bbox_triangles_obj())
        for v in range(len(points)):
            miss = ~ok[v]
            if miss.any():
                p_box, hit = _box_points(points_px[v][miss], K, T_cam_obj_views[v], triangles, n_pad)
                points[v][miss] = p_box
                ok[v][miss] = hit
    return points, ok


def retriangulate(db: Database, config: TriangulateConfig = TriangulateConfig(), progress=None) -> Database:
    """The same keypoints and descriptors with 3-D points triangulated across neighbouring views
    (:mod:`jaxreorient.perception.triangulate`) instead; entries that cannot be triangulated are
    dropped (or back-projected onto the box, per ``config.fallback``). Without the view images the
    matches are not refined to sub-pixel, so the points are less accurate than those of
    ``build_database(..., backproject="triangulate")``; use :func:`build_databases` to get every
    method from one rendering pass."""
    _check_one_camera(db, "triangulate")
    V = len(db.T_cam_obj_views)
    order = np.argsort(db.view_index, kind="stable")
    starts = np.searchsorted(db.view_index[order], np.arange(V + 1))
    entries = [order[starts[v]:starts[v + 1]] for v in range(V)]
    n_pad = max(1, max(len(e) for e in entries))
    points, ok = _triangulated([db.points_px[e] for e in entries], [db.descriptors[e] for e in entries],
                               db.T_cam_obj_views, db.view_condition, db.K, db.spec, config, n_pad, progress=progress)
    keep_idx = np.concatenate([e[k] for e, k in zip(entries, ok)]) if V else np.zeros(0, np.int64)
    pts = np.concatenate([p[k] for p, k in zip(points, ok)]) if V else np.zeros((0, 3), np.float32)
    return dataclasses.replace(
        db, descriptors=db.descriptors[keep_idx], points_px=db.points_px[keep_idx], points_obj=pts.astype(np.float32),
        view_index=db.view_index[keep_idx], backproject="triangulate",
        params={**db.params, "derived_from": db.backproject, "triangulate": dataclasses.asdict(config)},
    )


def build_database(
    views: Iterable[DatabaseView],
    spec: ObjectSpec,
    K: np.ndarray | None,
    *,
    nominal_view: int = 0,
    backproject: str = "bbox",
    orb: OrbConfig = OrbConfig(),
    triangulate: TriangulateConfig = TriangulateConfig(),
    params: dict[str, Any] | None = None,
    progress: Any = None,
    triangles_obj: Any = None,
) -> Database:
    """Extract ORB features from every view and back-project them into the object frame.

    Args:
      views: the training views (any iterable; consumed once, so a generator that renders on
        demand keeps memory flat; ``"triangulate"`` keeps each view's grey image until the end).
      spec: the object.
      K: (3, 3) intrinsics of the views' camera (a view's own ``K``, when set, overrides it);
        None: every view brings its own and the first one's is the database's.
      nominal_view: index of the view showing the nominal pose.
      backproject: ``"bbox"`` (Möller–Trumbore onto the 12 triangles of the bounding box, as in the
        paper), ``"depth"`` (the 3-D surface point from the view's depth image) or
        ``"triangulate"`` (each view's keypoints matched to its neighbouring views' under the
        epipolar constraint of the known poses, refined to sub-pixel and triangulated; needs no depth)
        or ``"mesh"`` (Möller–Trumbore onto the object's own triangles, ``triangles_obj``).
      orb: ORB settings.
      triangulate: matching and triangulation settings for ``backproject="triangulate"``.
      params: extra build parameters to record in the file.
      progress: an optional callable ``progress(n)`` called after each view (e.g. ``tqdm.update``);
        with ``"triangulate"`` it is called twice per view (features, then triangulation).
      triangles_obj: (T, 3, 3) the object's triangles in the object frame (metres), needed for
        ``"mesh"`` (any T: they are tested in chunks).

    Returns:
      The :class:`Database`; keypoints whose ray misses the box (or whose depth is invalid, or that
      cannot be triangulated, unless ``triangulate.fallback == "bbox"``) are dropped.
    """
    if backproject not in BACKPROJECT_METHODS:
        raise ValueError(f"backproject must be one of {BACKPROJECT_METHODS}, got {backproject!r}")
    return build_databases(views, spec, K, methods=(backproject,), nominal_view=nominal_view, orb=orb,
                           triangulate=triangulate, params=params, progress=progress,
                           triangles_obj=triangles_obj)[backproject]


def build_databases(
    views: Iterable[DatabaseView],
    spec: ObjectSpec,
    K: np.ndarray | None,
    *,
    methods=("bbox", "depth", "triangulate"),
    nominal_view: int = 0,
    orb: OrbConfig = OrbConfig(),
    triangulate: TriangulateConfig = TriangulateConfig(),
    params: dict[str, Any] | None = None,
    progress: Any = None,
    triangles_obj: Any = None,
) -> dict[str, Database]:
    """:func:`build_database` for several back-projection methods from one pass over the views:
    the same ORB keypoints and descriptors, one :class:`Database` per method in ``methods``
    (``"mesh"`` needs ``triangles_obj``)."""
    methods = tuple(methods)
    if not methods or any(m not in BACKPROJECT_METHODS for m in methods) or len(set(methods)) != len(methods):
        raise ValueError(f"methods must be distinct entries of {BACKPROJECT_METHODS}, got {methods!r}")
    if not isinstance(triangulate, TriangulateConfig):
        raise ValueError(f"triangulate must be a TriangulateConfig, got {type(triangulate).__name__}")
    def check_K(K, where):
        K = np.asarray(K, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"{where} must be a finite (3, 3) matrix, got {K.shape}")
        return K

    K = None if K is None else check_K(K, "K")
    triangles = jnp.asarray(spec.bbox_triangles_obj())
    mesh_triangles = _mesh_triangles(triangles_obj) if "mesh" in methods else None
    n_pad = int(orb.num_features)
    keypoints, descs, grays, poses, conds, yaws = [], [], [], [], [], []
    per_view_K = False
    per_method = {m: ([], []) for m in methods if m != "triangulate"}  # method: (points_obj, keep) per view
    size = None
    for v, view in enumerate(views):
        rgb = np.asarray(view.rgb)
        if size is None:
            size = (rgb.shape[1], rgb.shape[0])
        elif (rgb.shape[1], rgb.shape[0]) != size:
            raise ValueError(f"view {v} is {rgb.shape[1]}x{rgb.shape[0]}, earlier views are {size[0]}x{size[1]}")
        T = np.asarray(view.T_cam_obj, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"view {v}: T_cam_obj must be a finite (4, 4) matrix")
        K_v = K if view.K is None else check_K(view.K, f"view {v}: K")
        if K_v is None:
            raise ValueError(f"view {v} has no K and no database K was given")
        if K is None:
            K = K_v
        per_view_K |= not np.allclose(K_v, K, rtol=0, atol=1e-9)
        if "triangulate" in methods and not np.allclose(K_v, K, rtol=0, atol=1e-6):
            raise ValueError(f"view {v}: its K differs from the first view's; backproject='triangulate' needs "
                             "one camera for every view")
        points_px, descriptors = detect_orb(rgb, orb, view.mask)
        n = len(points_px)
        for m, (pts, keep) in per_method.items():
            p, ok = np.zeros((n, 3), np.float32), np.zeros(n, bool)
            if n and m == "bbox":
                p, ok = _box_points(points_px, K_v, T, triangles, n_pad)
            elif n and m == "mesh":
                p, ok = _mesh_points(points_px, K_v, T, mesh_triangles, n_pad, MESH_CHUNK_TRIANGLES)
            elif n and m == "depth":
                if view.depth is None:
                    raise ValueError(f"view {v} has no depth image, needed for backproject='depth'")
                pj, okj = backproject_depth(_padded_px(points_px, n_pad), jnp.asarray(view.depth), jnp.asarray(K_v),
                                            jnp.asarray(T))
                p, ok = np.asarray(pj)[:n].astype(np.float32), np.asarray(okj, bool)[:n]
            pts.append(p)
            keep.append(ok)
        if "triangulate" in methods and triangulate.refine:
            grays.append(rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        keypoints.append(points_px)
        descs.append(descriptors)
        poses.append(T)
        conds.append(int(view.condition))
        yaws.append(float(view.yaw))
        if progress is not None:
            progress(1)
    if not poses:
        raise ValueError("build_database got no views")
    poses_arr, conds_arr = np.stack(poses), np.asarray(conds, np.int32)
    if "triangulate" in methods:
        per_method["triangulate"] = _triangulated(keypoints, descs, poses_arr, conds_arr, K, spec, triangulate, n_pad,
                                                  images=grays if triangulate.refine else None, progress=progress)

    def cat(parts, shape, dtype):
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype)

    out = {}
    for m in methods:
        pts, keep = per_method[m]
        extra = {"triangulate": dataclasses.asdict(triangulate)} if m == "triangulate" else {}
        if m == "mesh":
            extra = {"mesh_triangles": int(mesh_triangles.shape[0])}
        out[m] = Database(
            descriptors=cat([d[k] for d, k in zip(descs, keep)], (0, 32), np.uint8),
            points_px=cat([q[k] for q, k in zip(keypoints, keep)], (0, 2), np.float32),
            points_obj=cat([q[k] for q, k in zip(pts, keep)], (0, 3), np.float32),
            view_index=cat([np.full(int(k.sum()), v, np.int32) for v, k in enumerate(keep)], (0,), np.int32),
            T_cam_obj_views=poses_arr, view_condition=conds_arr, view_yaw=np.asarray(yaws),
            nominal_view=int(nominal_view), spec=spec, K=K, image_size=size, backproject=m,
            params={**dataclasses.asdict(orb), **extra, **(params or {}), **({"per_view_K": True} if per_view_K else {})},
        )
    return out

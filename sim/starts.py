"""Arbitrary start poses of an object on the table, for the experiments that evaluate many of them.

Three kinds (:data:`START_KINDS`):

* ``"drops"``: the object released from a uniformly random orientation, its bounding box's lowest
  corner 1 to 5 cm above the table, and left to settle by MuJoCo (the scene's solver options and
  friction: :class:`sim.mesh_objects.Dropper`, the drop of ``scripts/object_drops.py``), then
  moved sideways so that its box centre lies above ``xy`` (a flat table: a translation keeps it at
  rest). The settled pose is physical, not boxed: an irregular object's bounding box may reach
  below the table top (a tilted drill rests on its geoms, not on its box).
  Drop ``i`` of seed ``s`` depends on ``(s, i)`` only, so the first ``k`` of ``n`` drops are the
  drops of ``n = k``. A drop may rest in a pose that is not in S (that is what a table does).
* ``"rest"``: a resting pose of S (uniformly chosen) at a uniformly random yaw.
* ``"uniform"``: a uniformly random rotation lowered onto the table without settling: a stress
  test of poses no table holds (a drill balanced on an edge), not a start a robot meets.

Settled drops are cached on disk (one ``.npz`` per object, seed and count, written atomically)
when the caller gives a cache folder, so that a sweep started again does not drop again.
"""

from __future__ import annotations

import io
import json
import os
import sys
from pathlib import Path

import numpy as np

from jaxreorient.geometry import matrix_to_rpy

__all__ = ["START_KINDS", "DROP_HEIGHT_RANGE_M", "DROP_MAX_TIME_S", "DROPS_VERSION", "start_poses", "settled_drops", "drop_starts",
           "rpy_from_nominal_deg"]

START_KINDS: tuple[str, ...] = ("drops", "rest", "uniform")
"""The kinds of :func:`start_poses`; ``uniform`` is the stress test."""
DROP_HEIGHT_RANGE_M = (0.01, 0.05)
"""A drop's lowest collision point starts this high above the table (uniform), metres."""
DROP_MAX_TIME_S = 20.0
"""A drop ends once the object has been still for 0.2 s, or after this many simulated seconds (a
watering can spinning on its rim takes up to about 12 s)."""
DROPS_VERSION = 1
"""Enters the cache key: bump it when the drop's physics or its random stream changes."""


def _box_centre_xy(spec, T_world_obj: np.ndarray) -> np.ndarray:
    return (T_world_obj[:3, :3] @ (0.5 * spec.bbox_size) + T_world_obj[:3, 3])[:2]


def _compute_drops(obj, n: int, seed: int, progress: bool) -> np.ndarray:
    """(n, 2, 4, 4) per drop its release pose and its settled pose, as the dropper makes them (body
    origin released above the table's origin)."""
    from tqdm import tqdm

    from sim.mesh_objects import Dropper, primitive_shape, random_rotation

    shape = obj.shape if obj.shape is not None else primitive_shape(obj)
    dropper = Dropper(shape, obj.friction)
    corners = obj.spec.bbox_corners_obj()
    out = np.zeros((n, 2, 4, 4))
    for i in tqdm(range(n), desc=f"drops {obj.name}", unit="drop", disable=not progress, leave=False):
        rng = np.random.default_rng([int(seed), i])
        R = random_rotation(rng)
        # The bounding box's lowest corner starts this high (the world accepts a pose by its box).
        z0 = float(rng.uniform(*DROP_HEIGHT_RANGE_M)) - (corners @ R.T)[:, 2].min()
        out[i, 0] = np.eye(4)
        out[i, 0, :3, :3], out[i, 0, 2, 3] = R, z0
        out[i, 1] = dropper.drop_pose(R, (0.0, 0.0), z0 + (dropper.points @ R.T)[:, 2].min(), max_time=DROP_MAX_TIME_S)
    return out


def _cache_meta(cache_key: str, n: int, seed: int) -> dict:
    from sim.mesh_objects import PHYSICS_OPTIONS

    return {"object": cache_key, "n": int(n), "seed": int(seed), "version": DROPS_VERSION,
            "height_range_m": list(DROP_HEIGHT_RANGE_M), "max_time_s": DROP_MAX_TIME_S, "physics": PHYSICS_OPTIONS}


def _read_cache(path: Path, meta: dict) -> np.ndarray | None:
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            found = json.loads(str(z["meta"]))
            T = np.array(z["T_release_settled"], np.float64)
    except FileNotFoundError:
        return None
    except Exception as exc:  # noqa: BLE001 - a truncated or foreign file is recomputed, said in one line
        print(f"jaxreorient: {path} is unreadable ({type(exc).__name__}); dropping again", file=sys.stderr)
        return None
    if found != meta or T.shape != (meta["n"], 2, 4, 4) or not np.all(np.isfinite(T)):
        print(f"jaxreorient: {path} holds other drops; dropping again", file=sys.stderr)
        return None
    return T


def _write_cache(path: Path, meta: dict, T: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez(buf, meta=np.array(json.dumps(meta, sort_keys=True)), T_release_settled=T)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(buf.getvalue())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def settled_drops(obj, n: int, seed: int, *, cache_folder: str | os.PathLike | None = None,
                  cache_key: str | None = None, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The object dropped ``n`` times (seed ``seed``) and settled by MuJoCo: ``T_release`` (n, 4, 4)
    where each drop starts (the box's lowest corner 1 to 5 cm above the table, at rest) and
    ``T_settled`` (n, 4, 4) where it comes to rest, as the dropper makes them (plane z = 0, the
    body released above the origin; :func:`drop_starts` moves them).

    ``cache_folder``: read the drops from ``<cache_folder>/<cache_key>-seed<seed>-n<n>-v<version>.npz``
    when it holds them, else drop and write it there (atomically); ``cache_key`` names the object
    in the file name (default ``obj.name``; give a card's digest so an edited card drops again).
    """
    n, seed = int(n), int(seed)
    if n < 0:
        raise ValueError(f"the number of drops must be >= 0, got {n}")
    if n == 0:
        return np.zeros((0, 4, 4)), np.zeros((0, 4, 4))
    if cache_folder is None:
        T = _compute_drops(obj, n, seed, progress)
    else:
        key = cache_key if cache_key is not None else obj.name
        meta = _cache_meta(key, n, seed)
        path = Path(cache_folder) / f"{key}-seed{seed}-n{n}-v{DROPS_VERSION}.npz"
        T = _read_cache(path, meta)
        if T is None:
            T = _compute_drops(obj, n, seed, progress)
            _write_cache(path, meta, T)
    return T[:, 0].copy(), T[:, 1].copy()


def _centres(spec, n: int, xy) -> np.ndarray:
    centre = _box_centre_xy(spec, spec.T_world_obj_nominal) if xy is None else np.asarray(xy, np.float64)
    if centre.shape == (2,):
        centre = np.broadcast_to(centre, (n, 2))
    if centre.shape != (n, 2) or not np.all(np.isfinite(centre)):
        raise ValueError(f"xy must be 2 finite numbers or ({n}, 2) of them, got shape {centre.shape}")
    return centre


def drop_starts(obj, n: int, seed: int, *, xy=None, cache_folder: str | os.PathLike | None = None,
                cache_key: str | None = None, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """:func:`settled_drops` moved sideways so that each settled pose's box centre lies above
    ``xy`` ((2,) or (n, 2) metres; default: the nominal pose's), the release pose by the same
    offset: ``(T_release, T_settled)``, each (n, 4, 4) ``T_world_obj``. A world that releases the
    object at ``T_release[i]`` and settles it repeats drop ``i`` in its own physics."""
    n = int(n)
    T_release, T_settled = settled_drops(obj, n, seed, cache_folder=cache_folder, cache_key=cache_key,
                                         progress=progress)
    offset = _centres(obj.spec, n, xy) - np.stack([_box_centre_xy(obj.spec, T) for T in T_settled]).reshape(n, 2)
    T_release[:, :2, 3] += offset
    T_settled[:, :2, 3] += offset
    return T_release, T_settled


def rpy_from_nominal_deg(spec, T_world_obj: np.ndarray) -> np.ndarray:
    """(n, 3) the (roll, pitch, yaw) from nominal (object axes, degrees) of poses ``T_world_obj``
    (n, 4, 4): the inverse of :func:`sim.objects.pose_from_nominal`'s rotation."""
    R_nom = spec.T_world_obj_nominal[:3, :3]
    R = np.asarray(T_world_obj, np.float64)[:, :3, :3]
    return np.degrees(np.asarray(matrix_to_rpy(np.einsum("ji,njk->nik", R_nom, R)), np.float64)).reshape(-1, 3)


def start_poses(obj, n: int, seed: int, kind: str = "drops", *, xy=None, cache_folder: str | os.PathLike | None = None,
                cache_key: str | None = None, progress: bool = False) -> np.ndarray:
    """(n, 4, 4) ``T_world_obj``: ``n`` arbitrary start poses of ``obj`` (a :class:`sim.objects.SimObject`)
    of ``kind`` (:data:`START_KINDS`) from ``seed``, resting on the table (z = 0) with the box centre
    above ``xy`` ((2,) or (n, 2) metres; default: the nominal pose's). ``cache_folder``, ``cache_key``
    and ``progress``: the drops' (:func:`settled_drops`).

    Raises:
      ValueError: an unknown ``kind``, a negative ``n`` or ``xy`` of another shape.
    """
    from sim.objects import pose_from_nominal

    if kind not in START_KINDS:
        raise ValueError(f"start kind must be one of {', '.join(START_KINDS)}, got {kind!r}")
    n = int(n)
    if n < 0:
        raise ValueError(f"the number of start poses must be >= 0, got {n}")
    spec = obj.spec
    centre = _centres(spec, n, xy)
    if kind == "drops":
        return drop_starts(obj, n, seed, xy=centre, cache_folder=cache_folder, cache_key=cache_key,
                           progress=progress)[1]
    rng = np.random.default_rng([int(seed), START_KINDS.index(kind)])
    if kind == "rest":
        m = rng.integers(len(spec.standing_names), size=n)
        yaw = rng.uniform(-np.pi, np.pi, size=n)
        return np.stack([spec.resting_pose(int(m[i]), float(yaw[i]), xy=centre[i]) for i in range(n)]) if n else \
            np.zeros((0, 4, 4))
    # Uniform rotations in Z-Y-X angles: yaw and roll uniform, sin(pitch) uniform (the Haar
    # measure is cos(pitch) d(yaw) d(pitch) d(roll)).
    u = rng.random((n, 3))
    rpy = np.stack([360.0 * u[:, 2] - 180.0, np.degrees(np.arcsin(2.0 * u[:, 1] - 1.0)), 360.0 * u[:, 0] - 180.0], 1)
    return np.stack([pose_from_nominal(spec, rpy[i], xy=centre[i]) for i in range(n)]) if n else np.zeros((0, 4, 4))

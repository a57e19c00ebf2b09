"""What the experiments share: the cached feature databases (rendered in the simulated world, built by
the library). The arm and poses set from nominal come from :mod:`sim.arm` and :mod:`sim.objects`."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
from pathlib import Path

from tqdm import tqdm

from experiments.files import cache_dir
from jaxreorient.perception.database import (
    BACKPROJECT_METHODS,
    Database,
    build_database,
)
from jaxreorient.perception.triangulate import TriangulateConfig
from sim.scene import CameraConfig
from sim.views import database_view_poses, render_database_views
from sim.world import SimWorld

__all__ = ["database_path", "get_database", "load_database_file", "warm_up"]


REST_VIEW_DROPS = 100
"""Drops from which a database with ``rest_views`` learns the resting poses beyond S."""
REST_VIEW_SEED = 2_000_003
"""Their seed: not one a run's starts use (those count from 0), so a trial never meets its own drop
in the database."""


def database_path(object_name: str, size: int, yaw_step_deg: float, backproject: str, num_features: int,
                  triangulate: TriangulateConfig | None = None, handle_step_deg: float | None = None,
                  rest_views: bool = False) -> Path:
    """The cache file of a database: the key holds every build setting, the back-projection method
    and, for ``"triangulate"``, its settings (a changed setting never loads a stale file)."""
    # float(): 10 and 10.0 are one setting (json would spell them differently).
    key = [object_name, int(size), float(yaw_step_deg), backproject, int(num_features), 1]
    if backproject == "triangulate":
        key.append(dataclasses.asdict(triangulate if triangulate is not None else TriangulateConfig()))
    if handle_step_deg is not None:  # absent from the key otherwise: earlier cache files stay valid
        key.append({"handle_step_deg": float(handle_step_deg)})
    if rest_views:
        key.append({"rest_views": REST_VIEW_DROPS})
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]
    return cache_dir() / "db" / f"{object_name}-{size}px-{yaw_step_deg:g}deg-{backproject}-{digest}.npz"


def get_database(object_name, camera: CameraConfig, yaw_step_deg: float = 5.0, backproject: str = "bbox",
                 num_features: int = 1000, path: str | os.PathLike | None = None, rebuild: bool = False,
                 progress: bool = True, triangulate: TriangulateConfig | None = None,
                 handle_step_deg: float | None = None, db_file: str | os.PathLike | None = None,
                 rest_views: bool = False) -> Database:
    """Load the object's database from the cache, or render and build it (with a progress bar).

    ``object_name``: a built-in name, a registered card's name or a card file
    (:func:`experiments.objects.resolve_object`); a card's digest enters the cache key.
    ``backproject``: ``"bbox"`` (the paper's), ``"depth"``, ``"triangulate"`` (no depth sensor;
    ``triangulate`` holds its settings, the defaults when None) or ``"mesh"`` (the object's own
    triangles). ``handle_step_deg``: views also turned about the handle axis
    (:func:`sim.views.database_view_poses`). ``rest_views``: views also of the physical resting
    poses that S leaves out (:func:`sim.rest_poses.rest_poses_beyond_s`, learnt from
    :data:`REST_VIEW_DROPS` drops of their own seed, never a trial's), so that an object dropped
    anywhere is recognised. ``db_file``: read this database file (a command's
    ``--db``) instead, never build or overwrite it (:func:`load_database_file`).

    A cached file that cannot be used (corrupt, truncated, foreign, another format version) is
    rebuilt, with one line on stderr saying why; ``rebuild=True`` rebuilds it in any case. A file
    given as ``path`` that cannot be used raises the loader's ``ValueError`` instead (it may not
    be ours to overwrite), unless ``rebuild``."""
    from jaxreorient.perception.features import OrbConfig

    if backproject not in BACKPROJECT_METHODS:
        raise ValueError(f"backproject must be one of {BACKPROJECT_METHODS}, got {backproject!r}")
    from experiments.objects import object_key, resolve_object

    tri = triangulate if triangulate is not None else TriangulateConfig()
    obj = resolve_object(object_name)
    if db_file is not None:
        return load_database_file(db_file, obj.name, (camera.width, camera.height))
    cached = path is None
    path = Path(path) if path is not None else database_path(object_key(obj), camera.width, yaw_step_deg, backproject,
                                                               num_features, tri, handle_step_deg, rest_views)
    if path.exists() and not rebuild:
        try:
            return Database.load(path, expected_object=obj.name)
        except ValueError as e:
            if not cached:
                raise
            reason = " ".join(str(e).split())  # one line
            print(f"jaxreorient: {reason}; rebuilding the cached database", file=sys.stderr, flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    object_name = obj.name
    with SimWorld(obj, camera=camera) as world:
        rests = ()
        if rest_views:
            from sim.rest_poses import rest_poses_beyond_s

            rests = rest_poses_beyond_s(obj, REST_VIEW_DROPS, REST_VIEW_SEED, cache_folder=cache_dir() / "starts",
                                        cache_key=object_key(obj), progress=progress)
        poses = database_view_poses(world, yaw_step_deg=yaw_step_deg, handle_step_deg=handle_step_deg,
                                    rest_poses=rests)
        passes = 2 if backproject == "triangulate" else 1  # features, then triangulation
        with tqdm(total=passes * len(poses), desc=f"database {object_name}", disable=not progress, unit="view") as bar:
            db = build_database(render_database_views(world, poses, depth=(backproject == "depth")), world.spec,
                                world.K, backproject=backproject, orb=OrbConfig(num_features=num_features),
                                triangulate=tri, params={"yaw_step_deg": yaw_step_deg, "image_px": camera.width,
                                                         "handle_step_deg": handle_step_deg,
                                                         "rest_views": len(rests)},
                                progress=bar.update,
                                triangles_obj=obj.triangles_obj() if backproject == "mesh" else None)
    db.save(path)
    return db


def load_database_file(path: str | os.PathLike, object_name: str | None = None,
                       image_size: tuple[int, int] | None = None) -> Database:
    """A command's ``--db FILE``: the database read from exactly ``path``, checked to describe
    ``object_name`` and, in the simulated world, to be taken at the camera's ``image_size``
    (width, height): its nominal view is the goal only for the camera it was taken with.

    Raises:
      ValueError: one line naming the file: missing, not a database, another format version,
        another object or image size."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--db {path}: no such database file")
    db = Database.load(path, expected_object=object_name)
    if image_size is not None and tuple(db.image_size) != tuple(image_size):
        raise ValueError(f"--db {path}: its views are {db.image_size[0]}x{db.image_size[1]} px, this run's camera "
                         f"{image_size[0]}x{image_size[1]}; pass --size {db.image_size[0]} (the database's nominal view "
                         f"is the goal only for the camera it was taken with)")
    return db


def warm_up(world, estimator, arm, spec, planner) -> dict[str, float]:
    """One estimate of the world's current frame and one plan from it, before an experiment's
    timed steps: the first calls compile (seconds), so the times an experiment reports after this
    are steady-state. Returns the first calls' times, ``{"estimate": ms, "plan": ms}``; the world
    is left as it was (rendering does not move it)."""
    import time

    import jax

    from jaxreorient.planning import plan_reorientation
    from sim.arm import PANDA_HOME

    frame = world.render()
    t0 = time.perf_counter()
    est = estimator.estimate(frame.rgb, frame.K)
    t_est = time.perf_counter()
    T = frame.T_world_cam @ est.T_cam_obj if est.ok else world.object_pose()
    plan_reorientation(arm, spec, T, jax.random.key(0), planner, q_start=PANDA_HOME)
    return {"estimate": 1e3 * (t_est - t0), "plan": 1e3 * (time.perf_counter() - t_est)}

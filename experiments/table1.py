"""``jaxreorient table1``: the paper's Table I (pose estimation error) reproduced in simulation.

Protocol (paper VI-C): each object (all but the clothes stand) is put in its nominal pose and then
turned to five known positions P1-P5, given as the expected (roll, pitch, yaw) from nominal; the
estimator's (roll, pitch, yaw) of ``R_CN^T R_CE`` is compared with the expected values. Each trial
adds sensor noise (pixel noise) and moves the object a little on the table.

The database is rendered at yaws every ``yaw_step_deg`` from nominal, and the paper's positions lie
on or near them (P2's 50 degrees on a 5 or 10 degree grid exactly, P1 and P3 within 2.5 degrees):
a test image there meets a training view of itself. So each trial turns its position by a random
yaw offset, uniform over one step (``yaw_offset="random"``, the default; ``"none"`` is the
paper's positions as printed), and the expected yaw turns with it: the test poses fall anywhere
between the database's yaws. A trial without an estimate is a failure and is counted: the
``found_rate`` beside every mean, and beside the mean over the found estimates the mean with a
failure counted as the largest error an angle can have (180 degrees on each axis). Every back-projection
method is evaluated on the same keypoints of the same rendered training views: ``depth`` (the
rendered depth image), ``bbox`` (the paper's Möller–Trumbore onto the bounding box) and
``triangulate`` (matched across neighbouring views and triangulated from the known poses; no
depth sensor), and with the same test images.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
from tqdm import tqdm

from experiments.files import write_json
from experiments.paper import PAPER_TABLE1, TABLE1_OBJECTS, TABLE1_POSITIONS_DEG
from jaxreorient.geometry import matrix_to_rpy
from jaxreorient.perception.database import build_databases, rebackproject_to_box, rebackproject_to_mesh
from jaxreorient.perception.estimator import PoseEstimator
from jaxreorient.perception.triangulate import TriangulateConfig
from sim.objects import pose_from_nominal
from sim.scene import CameraConfig
from sim.views import database_view_poses, render_database_views
from sim.world import SimWorld

__all__ = ["POSITIONS_DEG", "METHODS", "DEFAULT_METHODS", "YAW_OFFSETS", "FAILURE_ERROR_DEG", "run_table1",
           "format_table1", "object_databases", "error_model_from_table1_json"]

POSITIONS_DEG = TABLE1_POSITIONS_DEG
"""The protocol's positions P1-P5: the paper's expected (roll, pitch, yaw) from nominal, degrees."""
METHODS = ("bbox", "depth", "triangulate", "mesh")
"""Every back-projection Table I can compare; ``mesh`` is Möller–Trumbore onto the object's own triangles."""
DEFAULT_METHODS = ("bbox", "depth", "triangulate")
YAW_OFFSETS = ("random", "none")
"""``random``: each trial's position turned by a yaw uniform in [-step/2, step/2) (off the database's
yaws); ``none``: the paper's positions as printed."""
FAILURE_ERROR_DEG = 180.0
"""The error a failed estimate counts as, per axis, in the means with failures: the largest error a
wrapped angle can have."""


def _nanmean(a, axis=None):
    """Mean over finite entries; NaN (without a warning) where there are none."""
    a = np.asarray(a, float)
    ok = np.isfinite(a)
    n = ok.sum(axis=axis)
    s = np.where(ok, a, 0.0).sum(axis=axis)
    return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def _wrap_deg(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def _paper_mean(key: str, objects) -> float | None:
    """The paper's mean over the objects it measured (None: it measured none of them)."""
    vals = [np.mean(PAPER_TABLE1[o][key]) for o in objects if o in PAPER_TABLE1]
    return float(np.mean(vals)) if vals else None


def object_databases(world: SimWorld, yaw_step_deg: float, methods=DEFAULT_METHODS,
                     triangulate: TriangulateConfig = TriangulateConfig(), progress: bool = True,
                     handle_step_deg: float | None = 5.0) -> dict:
    """One database per method from one rendering pass: the depth database, then the same
    keypoints back-projected onto the box and triangulated across views. ``handle_step_deg``: the
    paper's views turned about the handle axis too (:func:`sim.views.database_view_poses`); None: yaw only."""
    poses = database_view_poses(world, yaw_step_deg=yaw_step_deg, handle_step_deg=handle_step_deg)
    name = world.spec.name
    built = ("depth", "triangulate") if "triangulate" in methods else ("depth",)
    with tqdm(total=len(built) * len(poses), desc=f"{name}: databases", disable=not progress, unit="view") as bar:
        dbs = build_databases(render_database_views(world, poses), world.spec, world.K, methods=built,
                              triangulate=triangulate, progress=bar.update, params={"yaw_step_deg": yaw_step_deg})
    # The paper's bounding-box points from the depth database's keypoints, as before.
    dbs["bbox"] = rebackproject_to_box(dbs["depth"])
    if "mesh" in methods:  # and onto the object's own triangles
        dbs["mesh"] = rebackproject_to_mesh(dbs["depth"], world.obj.triangles_obj())
    return {m: dbs[m] for m in methods}


def run_table1(objects=TABLE1_OBJECTS, trials: int = 5, size: int = 1024, yaw_step_deg: float = 5.0,
               noise_px: float = 3.0, shift_m: float = 0.02, seed: int = 0, json_out: str | None = None,
               progress: bool = True, methods=DEFAULT_METHODS, triangulate: TriangulateConfig = TriangulateConfig(),
               databases=None, yaw_offset: str = "random", command: str | None = None,
               handle_step_deg: float | None = 5.0) -> dict:
    """Run the protocol; returns (and optionally writes) the JSON-ready result.

    ``databases``: optional callable ``databases(world) -> {method: Database}`` replacing
    :func:`object_databases` (e.g. to reuse databases built earlier). ``yaw_offset``:
    :data:`YAW_OFFSETS`. ``command``: the command line, recorded in the result."""
    from experiments.objects import resolve_object

    for o in objects:  # the paper's objects, or any other (built-in, registered card, card file)
        resolve_object(o)
    methods = tuple(methods)
    if not methods or any(m not in METHODS for m in methods):
        raise ValueError(f"methods must be a non-empty subset of {METHODS}, got {methods}")
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if yaw_offset not in YAW_OFFSETS:
        raise ValueError(f"yaw_offset must be one of {', '.join(YAW_OFFSETS)}, got {yaw_offset!r}")
    camera = CameraConfig(width=size, height=size)
    rng = np.random.default_rng(seed)
    results: dict = {"command": command, "methods": {},
                     "settings": {"trials": trials, "size_px": size, "yaw_step_deg": yaw_step_deg, "noise_px": noise_px,
                                  "shift_m": shift_m, "seed": seed, "yaw_offset": yaw_offset,
                                  "yaw_offset_range_deg": [-0.5 * yaw_step_deg, 0.5 * yaw_step_deg]
                                  if yaw_offset == "random" else [0.0, 0.0],
                                  "failure_error_deg": FAILURE_ERROR_DEG, "handle_step_deg": handle_step_deg}}
    if "triangulate" in methods:
        results["settings"]["triangulate"] = dataclasses.asdict(triangulate)
    errors = {m: {} for m in methods}
    estimates = {m: {} for m in methods}
    timings = {m: [] for m in methods}
    db_sizes = {m: {} for m in methods}
    offsets_deg = {}
    for name in objects:
        with SimWorld(resolve_object(name), camera=camera) as world:
            if databases is not None:
                dbs = databases(world)
            else:
                dbs = object_databases(world, yaw_step_deg, methods, triangulate, progress, handle_step_deg)
            ests = {m: PoseEstimator(dbs[m]) for m in methods}
            R_CN = dbs[methods[0]].R_cam_nominal
            offsets_deg[name] = np.zeros((5, trials))
            for m in methods:
                errors[m][name] = np.zeros((5, trials, 3))
                estimates[m][name] = np.zeros((5, trials, 3))
                db_sizes[m][name] = len(dbs[m])
            for p, (pname, rpy) in enumerate(tqdm(POSITIONS_DEG.items(), desc=f"{name}: positions",
                                                  disable=not progress, leave=False)):
                for k in range(trials):
                    spec = world.spec
                    if yaw_offset == "random":
                        offsets_deg[name][p, k] = rng.uniform(-0.5 * yaw_step_deg, 0.5 * yaw_step_deg)
                    rpy_k = np.asarray(rpy, float) + [0.0, 0.0, offsets_deg[name][p, k]]
                    xy = (spec.T_world_obj_nominal[:3, :3] @ (0.5 * spec.bbox_size) + spec.T_world_obj_nominal[:3, 3])[:2]
                    T = pose_from_nominal(world.spec, rpy_k, xy=xy + rng.uniform(-shift_m, shift_m, 2))
                    world.set_object_pose(T)
                    frame = world.render(depth=False, segmentation=False)
                    img = np.clip(frame.rgb + rng.normal(0.0, noise_px, frame.rgb.shape), 0, 255).astype(np.uint8)
                    for m, est in ests.items():
                        r = est.estimate(img, frame.K)
                        timings[m].append(r.timings_ms["total"])
                        if r.ok:
                            A_est = np.degrees(np.asarray(matrix_to_rpy(R_CN.T @ r.R)))
                        else:
                            A_est = np.full(3, np.nan)
                        estimates[m][name][p, k] = A_est
                        errors[m][name][p, k] = np.abs(_wrap_deg(A_est - rpy_k))
    for m in methods:
        rows = {}
        for name in objects:
            e = errors[m][name]
            found = np.isfinite(e).all(axis=2)
            e_fail = np.nan_to_num(e, nan=FAILURE_ERROR_DEG)
            rows[name] = {
                # The errors are against each trial's own expected yaw (its offset included); the
                # mean estimate sits beside the mean expected pose of the same trials.
                "estimated_rpy_deg": {pn: _nanmean(estimates[m][name][p], axis=0).round(2).tolist()
                                      for p, pn in enumerate(POSITIONS_DEG)},
                "expected_rpy_deg": {pn: (np.asarray(rpy) + [0.0, 0.0, offsets_deg[name][p].mean()]).round(2).tolist()
                                     for p, (pn, rpy) in enumerate(POSITIONS_DEG.items())},
                "yaw_offset_deg_per_trial": {pn: offsets_deg[name][p].round(3).tolist()
                                             for p, pn in enumerate(POSITIONS_DEG)},
                "mean_abs_err_rpy_deg_p1_p3": _nanmean(e[:3].reshape(-1, 3), axis=0).round(3).tolist(),
                "mean_abs_err_rpy_deg_p4_p5": _nanmean(e[3:].reshape(-1, 3), axis=0).round(3).tolist(),
                "found_rate_p1_p3": float(found[:3].mean()), "found_rate_p4_p5": float(found[3:].mean()),
                "mean_abs_err_rpy_deg_p1_p3_failures_counted": e_fail[:3].reshape(-1, 3).mean(axis=0).round(3).tolist(),
                "mean_abs_err_rpy_deg_p4_p5_failures_counted": e_fail[3:].reshape(-1, 3).mean(axis=0).round(3).tolist(),
                "found_rate": float(found.mean()),
                "database_entries": int(db_sizes[m][name]),
                # Per trial: one wrong pose dominates a mean over a few trials, so keep them all.
                "max_abs_err_deg_per_trial": {pn: np.nan_to_num(e[p].max(axis=1), nan=180.0).round(2).tolist()
                                              for p, pn in enumerate(POSITIONS_DEG)},
            }
        all_e = np.stack([errors[m][n] for n in objects])  # (O, 5, T, 3)
        all_found = np.isfinite(all_e).all(axis=-1)
        all_fail = np.nan_to_num(all_e, nan=FAILURE_ERROR_DEG)
        results["methods"][m] = {
            "mean_abs_err_deg_p1_p3": float(_nanmean(all_e[:, :3])),
            "mean_abs_err_deg_p4_p5": float(_nanmean(all_e[:, 3:])),
            "found_rate_p1_p3": float(all_found[:, :3].mean()), "found_rate_p4_p5": float(all_found[:, 3:].mean()),
            "mean_abs_err_deg_p1_p3_failures_counted": float(all_fail[:, :3].mean()),
            "mean_abs_err_deg_p4_p5_failures_counted": float(all_fail[:, 3:].mean()),
            "found_rate": float(all_found.mean()),
            "median_ms_per_frame": float(np.median(timings[m])),
            "objects": rows,
        }
        results[m] = results["methods"][m]  # the keys: results["bbox"], results["depth"], ...
    results["paper"] = {"mean_abs_err_deg_p1_p3": _paper_mean("p1_p3", objects),
                        "mean_abs_err_deg_p4_p5": _paper_mean("p4_p5", objects), "objects": PAPER_TABLE1}
    if json_out:
        write_json(json_out, results)
    return results


def format_table1(results: dict) -> str:
    """The paper's Table I layout, ours (one column per method) beside the paper's."""
    methods = list(results["methods"])
    objects = list(results["methods"][methods[0]]["objects"])
    w = 18

    def f(v):
        return "n/a" if v is None else "(" + ", ".join(f"{x:4.1f}" for x in v) + ")"

    def g(v):
        return f"{'n/a':>{w}}" if v is None else f"{v:>{w}.2f}"

    lines = ["Average absolute error (roll, pitch, yaw) in degrees: P1->P3 | P4->P5"]
    head = [f"{'paper':>{w}}"] + [f"{'ours ' + m:>{w}}" for m in methods]
    lines.append(f"{'object':<14} " + " ".join(head) + "   " + " ".join(head))
    for o in objects:
        left = [f"{f(PAPER_TABLE1.get(o, {}).get('p1_p3')):>{w}}"] + [
            f"{f(results['methods'][m]['objects'][o]['mean_abs_err_rpy_deg_p1_p3']):>{w}}" for m in methods]
        right = [f"{f(PAPER_TABLE1.get(o, {}).get('p4_p5')):>{w}}"] + [
            f"{f(results['methods'][m]['objects'][o]['mean_abs_err_rpy_deg_p4_p5']):>{w}}" for m in methods]
        lines.append(f"{o:<14} " + " ".join(left) + "   " + " ".join(right))
    pa = results["paper"]
    left = [g(pa['mean_abs_err_deg_p1_p3'])] + [f"{results['methods'][m]['mean_abs_err_deg_p1_p3']:>{w}.2f}"
                                                           for m in methods]
    right = [g(pa['mean_abs_err_deg_p4_p5'])] + [f"{results['methods'][m]['mean_abs_err_deg_p4_p5']:>{w}.2f}"
                                                            for m in methods]
    lines.append(f"{'mean':<14} " + " ".join(left) + "   " + " ".join(right))
    r = results["methods"]

    def row(label, key, fmt):
        cells = {half: [f"{'n/a':>{w}}"] + [f"{fmt(r[m].get(key.format(half))):>{w}}" for m in methods]
                 for half in ("p1_p3", "p4_p5")}
        return f"{label:<14} " + " ".join(cells["p1_p3"]) + "   " + " ".join(cells["p4_p5"])

    def pct(v):
        return "n/a" if v is None else f"{100 * v:.0f}%"

    def deg(v):
        return "n/a" if v is None else f"{v:.2f}"

    # The paper gives no found rate and counts no failures ("n/a" in its column).
    lines.append(row("found", "found_rate_{}", pct))
    lines.append(row("mean,fail=180", "mean_abs_err_deg_{}_failures_counted", deg))
    offset = results.get("settings", {}).get("yaw_offset", "none")
    lines.append("positions: " + ("each trial turned by a random yaw offset within one database step (off the "
                                  "database's yaws)" if offset == "random" else "the paper's, as printed") +
                 f"; a failed estimate counts {FAILURE_ERROR_DEG:g} degrees per axis in 'mean,fail=180'")
    lines.append("found: " + ", ".join(f"{m} {results['methods'][m]['found_rate']:.0%}" for m in methods)
                 + "; median time per frame: "
                 + ", ".join(f"{m} {results['methods'][m]['median_ms_per_frame']:.1f} ms" for m in methods))
    return "\n".join(lines)


_TABLE1_MEAN_KEYS = ("mean_abs_err_rpy_deg_p1_p3", "mean_abs_err_rpy_deg_p4_p5")


def error_model_from_table1_json(path: str | os.PathLike, method: str = "bbox"):
    """An :class:`jaxreorient.ErrorModel` fitted to a Table I result, the JSON that
    ``jaxreorient table1 --json`` writes: the per-object mean absolute (roll, pitch, yaw) errors of
    back-projection ``method`` over P1-P3 and over P4-P5 (two rows per object), fitted by
    :meth:`~jaxreorient.ErrorModel.from_mean_abs_errors` (``std = sqrt(pi / 2) * mean|error|`` per
    axis, averaged over the rows). No position error.

    Raises:
      ValueError: the file cannot be read, is not JSON, is not a Table I result of ``method``, or
        holds non-finite means (an object never found); the message names the file.
    """
    from jaxreorient.evaluation import ErrorModel

    try:
        with open(path) as f:
            d = json.load(f)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the Table I result ({exc.strerror or exc})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not a JSON file ({exc})") from None
    if not isinstance(d, dict) or not isinstance(d.get("methods"), dict):
        found = f"keys {sorted(d)}" if isinstance(d, dict) else f"a JSON {type(d).__name__}"
        raise ValueError(f"{path}: not a Table I result of 'jaxreorient table1 --json' (expected a JSON object "
                         f"with key 'methods', found {found})")
    if method not in d["methods"]:
        raise ValueError(f"{path}: the Table I result has no method {method!r} (it has {sorted(d['methods'])})")
    try:
        rows = d["methods"][method]["objects"]
        means = [row[k] for row in rows.values() for k in _TABLE1_MEAN_KEYS]
    except (KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"{path}: not a Table I result of method {method!r} (missing or malformed {exc})") from None
    try:
        return ErrorModel.from_mean_abs_errors(np.asarray(means, np.float64))
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{path}: the mean absolute errors of method {method!r} do not fit an error model "
                         f"({exc})") from None

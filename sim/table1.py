"""``jaxreorient table1``: the paper's Table I (pose estimation error) reproduced in simulation.

Protocol (paper VI-C): each object (all but the clothes stand) is put in its nominal pose and then
turned to five known positions P1-P5, given as the expected (roll, pitch, yaw) from nominal; the
estimator's (roll, pitch, yaw) of ``R_CN^T R_CE`` is compared with the expected values. Each trial
adds sensor noise (pixel noise) and moves the object a little on the table. Both back-projection
methods are evaluated from the same rendered training views.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from jaxreorient.geometry import matrix_to_rpy
from jaxreorient.perception.database import build_database, rebackproject_to_box
from jaxreorient.perception.estimator import PoseEstimator
from sim.experiments import pose_from_nominal
from sim.scene import CameraConfig
from sim.views import database_view_poses, render_database_views
from sim.world import SimWorld

__all__ = ["POSITIONS_DEG", "PAPER_TABLE1", "run_table1"]

POSITIONS_DEG = {"P1": (0.0, 0.0, 22.5), "P2": (0.0, 0.0, 50.0), "P3": (0.0, 0.0, 75.5),
                 "P4": (30.0, 0.0, 30.0), "P5": (60.0, 0.0, 30.0)}
TABLE1_OBJECTS = ("juice_box", "chair", "drill", "hammer", "watering_can")
# The paper's Table I: estimated (roll, pitch, yaw) per position, and the average absolute errors.
PAPER_TABLE1 = {
    "juice_box": {"est": [(3.1, 5.3, 28.7), (1.5, 2.5, 53.3), (2.2, 3.5, 72.2), (24.3, 4.6, 36.7), (69.1, 6.3, 35.1)],
                  "p1_p3": (2.3, 3.8, 3.3), "p4_p5": (7.4, 5.5, 5.9)},
    "chair": {"est": [(6.2, 3.2, 23.1), (3.2, 4.6, 55.7), (3.6, 5.1, 71.8), (22.6, 5.3, 38.5), (67.1, 4.7, 37.2)],
              "p1_p3": (3.3, 3.2, 3.0), "p4_p5": (7.3, 5.0, 7.9)},
    "drill": {"est": [(6.1, 3.3, 31.0), (3.2, 0.3, 44.5), (5.6, 0.8, 78.0), (36.5, 3.5, 33.4), (53.4, 1.8, 21.6)],
              "p1_p3": (5.0, 1.5, 4.5), "p4_p5": (6.6, 2.7, 5.9)},
    "hammer": {"est": [(4.3, 6.1, 31.1), (2.6, 0.8, 47.6), (4.2, 3.9, 69.2), (38.5, 6.7, 25.7), (53.2, 5.1, 22.6)],
               "p1_p3": (3.7, 3.6, 4.8), "p4_p5": (7.7, 5.9, 5.9)},
    "watering_can": {"est": [(7.2, 4.2, 33.6), (2.4, 5.4, 56.7), (3.5, 4.3, 81.1), (34.5, 2.3, 37.3), (66.4, 2.1, 36.4)],
                     "p1_p3": (4.4, 4.6, 6.8), "p4_p5": (5.5, 2.2, 6.9)},
}


def _nanmean(a, axis=None):
    """Mean over finite entries; NaN (without a warning) where there are none."""
    a = np.asarray(a, float)
    ok = np.isfinite(a)
    n = ok.sum(axis=axis)
    s = np.where(ok, a, 0.0).sum(axis=axis)
    return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def _wrap_deg(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def _paper_mean(key: str, objects) -> float:
    return float(np.mean([np.mean(PAPER_TABLE1[o][key]) for o in objects if o in PAPER_TABLE1]))


def run_table1(objects=TABLE1_OBJECTS, trials: int = 5, size: int = 1024, yaw_step_deg: float = 5.0,
               noise_px: float = 3.0, shift_m: float = 0.02, seed: int = 0, json_out: str | None = None,
               progress: bool = True) -> dict:
    """Run the protocol; returns (and optionally writes) the JSON-ready result."""
    for o in objects:
        if o not in PAPER_TABLE1:
            raise ValueError(f"unknown Table I object {o!r}; choose from {', '.join(TABLE1_OBJECTS)}")
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    camera = CameraConfig(width=size, height=size)
    rng = np.random.default_rng(seed)
    results: dict = {"methods": {}, "settings": {"trials": trials, "size_px": size, "yaw_step_deg": yaw_step_deg,
                                                "noise_px": noise_px, "shift_m": shift_m, "seed": seed}}
    errors = {m: {} for m in ("bbox", "depth")}
    estimates = {m: {} for m in ("bbox", "depth")}
    timings = {m: [] for m in ("bbox", "depth")}
    for name in objects:
        with SimWorld(name, camera=camera) as world:
            poses = database_view_poses(world, yaw_step_deg=yaw_step_deg)
            with tqdm(total=len(poses), desc=f"{name}: database", disable=not progress, unit="view") as bar:
                db_depth = build_database(render_database_views(world, poses), world.spec, world.K, backproject="depth",
                                          progress=bar.update, params={"yaw_step_deg": yaw_step_deg})
            dbs = {"depth": db_depth, "bbox": rebackproject_to_box(db_depth)}
            ests = {m: PoseEstimator(db) for m, db in dbs.items()}
            R_CN = db_depth.R_cam_nominal
            for m in dbs:
                errors[m][name] = np.zeros((5, trials, 3))
                estimates[m][name] = np.zeros((5, trials, 3))
            for p, (pname, rpy) in enumerate(tqdm(POSITIONS_DEG.items(), desc=f"{name}: positions",
                                                  disable=not progress, leave=False)):
                for k in range(trials):
                    spec = world.spec
                    xy = (spec.T_world_obj_nominal[:3, :3] @ (0.5 * spec.bbox_size) + spec.T_world_obj_nominal[:3, 3])[:2]
                    T = pose_from_nominal(world.spec, rpy, xy=xy + rng.uniform(-shift_m, shift_m, 2))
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
                        errors[m][name][p, k] = np.abs(_wrap_deg(A_est - np.asarray(rpy)))
    for m in ("bbox", "depth"):
        rows = {}
        for name in objects:
            e = errors[m][name]
            found = np.isfinite(e).all(axis=2)
            rows[name] = {
                "estimated_rpy_deg": {pn: _nanmean(estimates[m][name][p], axis=0).round(2).tolist()
                                      for p, pn in enumerate(POSITIONS_DEG)},
                "mean_abs_err_rpy_deg_p1_p3": _nanmean(e[:3].reshape(-1, 3), axis=0).round(3).tolist(),
                "mean_abs_err_rpy_deg_p4_p5": _nanmean(e[3:].reshape(-1, 3), axis=0).round(3).tolist(),
                "found_rate": float(found.mean()),
            }
        all_e = np.stack([errors[m][n] for n in objects])  # (O, 5, T, 3)
        results["methods"][m] = {
            "mean_abs_err_deg_p1_p3": float(_nanmean(all_e[:, :3])),
            "mean_abs_err_deg_p4_p5": float(_nanmean(all_e[:, 3:])),
            "found_rate": float(np.isfinite(all_e).all(axis=-1).mean()),
            "median_ms_per_frame": float(np.median(timings[m])),
            "objects": rows,
        }
        results[m] = results["methods"][m]  # the keys: results["bbox"], results["depth"]
    results["paper"] = {"mean_abs_err_deg_p1_p3": _paper_mean("p1_p3", objects),
                        "mean_abs_err_deg_p4_p5": _paper_mean("p4_p5", objects), "objects": PAPER_TABLE1}
    if json_out:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(json.dumps(results, indent=1))
    return results


def format_table1(results: dict) -> str:
    """The paper's Table I layout, ours beside the paper's."""
    lines = []
    objects = list(results["methods"]["bbox"]["objects"])
    lines.append("Average absolute error (roll, pitch, yaw) in degrees: P1->P3 | P4->P5")
    lines.append(f"{'object':<14} {'paper P1-P3':>18} {'ours bbox':>18} {'ours depth':>18}   "
                 f"{'paper P4-P5':>18} {'ours bbox':>18} {'ours depth':>18}")

    def f(v):
        return "(" + ", ".join(f"{x:4.1f}" for x in v) + ")"

    for o in objects:
        b, d, p = results["methods"]["bbox"]["objects"][o], results["methods"]["depth"]["objects"][o], PAPER_TABLE1[o]
        lines.append(f"{o:<14} {f(p['p1_p3']):>18} {f(b['mean_abs_err_rpy_deg_p1_p3']):>18} "
                     f"{f(d['mean_abs_err_rpy_deg_p1_p3']):>18}   {f(p['p4_p5']):>18} "
                     f"{f(b['mean_abs_err_rpy_deg_p4_p5']):>18} {f(d['mean_abs_err_rpy_deg_p4_p5']):>18}")
    pa = results["paper"]
    lines.append(f"{'mean':<14} {pa['mean_abs_err_deg_p1_p3']:>18.2f} {results['bbox']['mean_abs_err_deg_p1_p3']:>18.2f} "
                 f"{results['depth']['mean_abs_err_deg_p1_p3']:>18.2f}   {pa['mean_abs_err_deg_p4_p5']:>18.2f} "
                 f"{results['bbox']['mean_abs_err_deg_p4_p5']:>18.2f} {results['depth']['mean_abs_err_deg_p4_p5']:>18.2f}")
    lines.append(f"found: bbox {results['bbox']['found_rate']:.0%}, depth {results['depth']['found_rate']:.0%}; "
                 f"median time per frame: bbox {results['bbox']['median_ms_per_frame']:.1f} ms, "
                 f"depth {results['depth']['median_ms_per_frame']:.1f} ms")
    return "\n".join(lines)

"""``jaxreorient demo``: one full vision-in-the-loop reorientation in the simulated world, with a step
table on the terminal, an MCAP log (Foxglove) and a filmstrip like the paper's Fig. 6."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np

from experiments.common import get_database
from experiments.options import planner_config
from jaxreorient.logging_mcap import EpisodeMcapWriter
from jaxreorient.loop import EpisodeConfig, run_episode
from jaxreorient.perception.estimator import PoseEstimator
from jaxreorient.viz import draw_box_and_axes
from sim.arm import PANDA_HOME, default_arm
from sim.objects import pose_from_nominal
from sim.scene import CameraConfig
from sim.world import SimWorld

__all__ = ["run_demo", "filmstrip"]

FILM_COLUMNS = (("detect", "detect"), ("grasp", "grasp"), ("rotate", "lift and rotate"), ("place", "lower"),
                ("settled", "release"))


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.rectangle(out, (0, 0), (out.shape[1], 26), (255, 255, 255), -1)
    cv2.putText(out, text, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (20, 20, 20), 1, cv2.LINE_AA)
    return out


def filmstrip(rows: list[list[tuple[str, np.ndarray | None]]], tile: int = 256) -> np.ndarray:
    """Stack rows of labelled (H, W, 3) images into one RGB image; missing images are left grey."""
    grid = []
    for row in rows:
        tiles = []
        for label, img in row:
            t = np.full((tile, tile, 3), 200, np.uint8) if img is None else cv2.resize(img, (tile, tile), interpolation=cv2.INTER_AREA)
            tiles.append(_label(t, label))
        while len(tiles) < len(FILM_COLUMNS):
            tiles.append(np.full((tile, tile, 3), 255, np.uint8))
        grid.append(np.hstack(tiles))
    return np.vstack(grid)


def _start_pose(world: SimWorld, seed: int, rpy_deg, condition, yaw_deg) -> np.ndarray:
    spec = world.spec
    if rpy_deg is not None:
        return pose_from_nominal(spec, rpy_deg)
    rng = np.random.default_rng(seed)
    n = len(spec.standing_names)
    if condition is None:
        condition = 0  # upright, far off in yaw: several re-grasps, each re-planned from a new image
    if not 0 <= condition < n:
        raise SystemExit(f"jaxreorient: --condition must lie in 0..{n - 1} for {spec.name} ({', '.join(spec.standing_names)})")
    yaw = np.deg2rad(yaw_deg) if yaw_deg is not None else rng.uniform(np.deg2rad(100), np.deg2rad(170)) * rng.choice([-1, 1])
    return spec.resting_pose(condition, yaw=float(yaw))


def run_demo(object_name: str, out: Path, size: int = 640, seed: int = 0, rpy_deg=None, condition=None,
             yaw_deg=None, yaw_step_deg: float = 10.0, max_steps: int = 6, evaluate: str = "analytic",
             physics_samples: int = 8, physics_threshold: float = 0.9) -> int:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    camera = CameraConfig(width=size, height=size)
    db = get_database(object_name, camera, yaw_step_deg=yaw_step_deg)
    print(f"database: {len(db.T_cam_obj_views)} views, {len(db)} features ({time.perf_counter() - t0:.1f} s)")
    arm = default_arm()
    from experiments.objects import resolve_object

    with SimWorld(resolve_object(object_name), camera=camera, seed=seed) as world:
        world.record_phases = ("grasp", f"rotate_{EpisodeConfig().planner.rotation_steps}", "place", "settled")
        spec = world.spec
        T0 = _start_pose(world, seed, rpy_deg, condition, yaw_deg)
        world.reset(T0)
        world.settle()
        rows: list[list[tuple[str, np.ndarray | None]]] = []
        mcap_path = out / "episode.mcap"
        print(f"{'step':>4} {'found':>5} {'est err':>8} {'to goal':>8} {'A (roll, pitch, yaw) deg':>27} "
              f"{'plan':>16} {'est ms':>7} {'plan ms':>8}  outcome")

        def on_step(rec, frame):
            A = "" if rec.A_deg is None else "(" + ", ".join(f"{a:6.1f}" for a in rec.A_deg) + ")"
            plan = "" if rec.plan is None else f"{rec.plan['axis']} {rec.plan['angle_deg']:+.1f}"
            est = "" if rec.est_err_deg is None else f"{rec.est_err_deg:.2f}"
            goal = "" if rec.goal_err_true_deg is None else f"{rec.goal_err_true_deg:.1f}"
            print(f"{rec.step:>4} {str(rec.found):>5} {est:>8} {goal:>8} {A:>27} {plan:>16} "
                  f"{rec.timings_ms.get('estimate', 0):7.1f} {rec.timings_ms.get('plan', 0):8.1f}  {rec.outcome}"
                  + (f" ({rec.reason})" if rec.reason and rec.outcome != "executed" else ""))
            detect = frame.rgb
            if rec.T_world_obj_est is not None:
                T_cam_obj = np.linalg.inv(frame.T_world_cam) @ rec.T_world_obj_est
                detect = draw_box_and_axes(frame.rgb, frame.K, T_cam_obj, spec.bbox_size)
            row = [(f"step {rec.step}: detect", detect)]
            pics = (rec.execution or {}).get("pictures", {})
            for key, label in FILM_COLUMNS[1:]:
                k = key if key != "rotate" else f"rotate_{EpisodeConfig().planner.rotation_steps}"
                if k in pics:
                    row.append((label if key != "rotate" else f"{label} ({plan})", pics[k]))
            rows.append(row)

        with EpisodeMcapWriter(mcap_path, spec, metadata={"object": object_name, "seed": str(seed)}) as writer:
            config = EpisodeConfig(max_steps=max_steps, planner=planner_config(
                object_name, evaluate, physics_samples, physics_threshold, slip_deg=np.degrees(world.slip.rot_std_rad)))
            res = run_episode(world, PoseEstimator(db), arm, spec, config,
                              q_home=PANDA_HOME, logger=writer, on_step=on_step)
        strip = filmstrip(rows)
        cv2.imwrite(str(out / "filmstrip.png"), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
        (out / "episode.json").write_text(json.dumps({"object": object_name, "seed": seed, "start_T_world_obj": T0.tolist(),
                                                      **res.to_dict()}, indent=1, default=_json_default))
    verdict = "SUCCESS" if res.success else "FAILURE"
    print(f"{verdict}: {res.reason}; {res.num_regrasps} re-grasp(s); final error to nominal "
          f"{res.final_goal_err_deg:.2f} deg; {time.perf_counter() - t0:.1f} s in all")
    print(f"  wrote {out / 'filmstrip.png'} (one row per step: detect, grasp, lift and rotate, lower, release)")
    print(f"  wrote {mcap_path} (open in Foxglove) and {out / 'episode.json'}")
    return 0


def _json_default(o):
    if isinstance(o, np.ndarray):
        return None if o.ndim == 3 else o.tolist()  # pictures are not repeated in the JSON
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")

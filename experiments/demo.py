"""``jaxreorient demo``: one full vision-in-the-loop reorientation in the simulated world, with a step
table on the terminal, an MCAP log (Foxglove) and a filmstrip like the paper's Fig. 6."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from experiments.common import get_database, warm_up
from experiments.errors import CommandFailed
from experiments.files import RunFolder, write_json
from experiments.options import planner_config
from jaxreorient.logging_mcap import EpisodeMcapWriter, SceneModel
from jaxreorient.loop import EpisodeConfig, run_episode
from jaxreorient.perception.estimator import PoseEstimator
from jaxreorient.viz import draw_box_and_axes
from sim.arm import BASE_BODY, PANDA_HOME, default_arm
from sim.execution import SlipModel
from sim.objects import pose_from_nominal
from sim.scene import OBJECT_BODY, CameraConfig
from sim.world import SimWorld

__all__ = ["filmstrip", "run_demo"]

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
    if condition is None:
        condition = 0  # upright, far off in yaw: several re-grasps, each re-planned from a new image
    yaw = np.deg2rad(yaw_deg) if yaw_deg is not None else rng.uniform(np.deg2rad(100), np.deg2rad(170)) * rng.choice([-1, 1])
    return spec.resting_pose(condition, yaw=float(yaw))


RUN_MARKER = ".jaxreorient-demo"
"""A file in every demo output folder: a later run may replace that folder, and no other."""


def run_demo(object_name: str, out: Path, size: int = 640, seed: int = 0, rpy_deg=None, condition=None,
             yaw_deg=None, yaw_step_deg: float = 10.0, max_steps: int = 6, evaluate: str = "analytic",
             physics_samples: int = 8, physics_threshold: float = 0.9, live: bool = False,
             rebuild: bool = False, db_file: str | None = None) -> int:
    """One episode; its filmstrip, MCAP log and JSON go to ``out`` when it succeeds. The run writes
    into a temporary folder beside ``out``: a failed run is kept as ``<out>-failed-<time>`` (its
    log beside its reason) and ``out`` keeps the earlier run; a killed run leaves ``out`` as it was.

    Raises:
      ValueError: bad settings, before anything is written; CommandFailed: the episode failed.
    """
    t0 = time.perf_counter()
    camera = CameraConfig(width=size, height=size)
    # Every setting is checked before anything is written or rendered.
    from experiments.objects import resolve_object

    spec = resolve_object(object_name).spec
    if condition is not None and not 0 <= condition < len(spec.standing_names):
        raise ValueError(f"--condition must lie in 0..{len(spec.standing_names) - 1} for {spec.name} "
                         f"({', '.join(spec.standing_names)})")
    planner = planner_config(object_name, evaluate, physics_samples, physics_threshold,
                             slip_deg=float(np.degrees(SlipModel().rot_std_rad)))
    config = EpisodeConfig(max_steps=max_steps, planner=planner)
    run = RunFolder(out, "--out", RUN_MARKER)
    try:
        db = get_database(object_name, camera, yaw_step_deg=yaw_step_deg, rebuild=rebuild, db_file=db_file)
        print(f"database: {len(db.T_cam_obj_views)} views, {len(db)} features ({time.perf_counter() - t0:.1f} s)")
        if len(db) == 0:
            raise CommandFailed(f"the {size} px database of {object_name} has no features; a larger --size "
                                f"gives the views some texture to detect")
        arm = default_arm()
        res, T0, rows, first = _episode(run.path, object_name, db, arm, camera, config, seed, rpy_deg, condition,
                                        yaw_deg, live)
    except BaseException as exc:
        (run.path / "reason.txt").write_text(f"{type(exc).__name__}: {exc}\n")
        failed = run.keep_failed()
        if isinstance(exc, (ValueError, CommandFailed)):
            raise type(exc)(f"{exc} (the partial run is kept in {failed})") from None
        raise
    verdict = "SUCCESS" if res.success else "FAILURE"
    print(f"{verdict}: {res.reason}; {res.num_regrasps} re-grasp(s); final error to nominal "
          + (f"{res.final_goal_err_deg:.2f} deg" if res.final_goal_err_deg is not None else "unknown")
          + f"; {time.perf_counter() - t0:.1f} s in all")
    print(f"  first calls (compiling): estimation {first['estimate']:.0f} ms, planning {first['plan']:.0f} ms; "
          f"the step times above are after them")
    if not res.success:
        (run.path / "reason.txt").write_text(f"episode failed: {res.reason}\n")
        failed = run.keep_failed()
        raise CommandFailed(f"the episode failed ({res.reason}); its log and pictures are in {failed}, {out} is "
                            f"left as it was")
    final = run.commit()
    print(f"  wrote {final / 'filmstrip.png'} (one row per step: detect, grasp, lift and rotate, lower, release)")
    print(f"  wrote {final / 'episode.mcap'} (open in Foxglove) and {final / 'episode.json'}")
    return 0


def _episode(folder: Path, object_name, db, arm, camera, config, seed, rpy_deg, condition, yaw_deg, live=False):
    """The episode, its files written into ``folder``: (result, start pose, filmstrip rows, the
    first calls' times in ms)."""
    (folder / RUN_MARKER).write_text("jaxreorient demo output\n")
    from experiments.objects import resolve_object

    with SimWorld(resolve_object(object_name), camera=camera, seed=seed) as world:
        world.record_phases = ("grasp", f"rotate_{config.planner.rotation_steps}", "place", "settled")
        world.record_trajectory, world.image_rate_hz = True, LOG_IMAGE_RATE_HZ  # the arm and camera in the log
        spec = world.spec
        T0 = _start_pose(world, seed, rpy_deg, condition, yaw_deg)
        world.reset(T0)
        world.settle()
        estimator = PoseEstimator(db)
        first = warm_up(world, estimator, arm, spec, config.planner)
        rows: list[list[tuple[str, np.ndarray | None]]] = []
        print(f"{'step':>4} {'found':>5} {'est err':>8} {'to goal':>8} {'A (roll, pitch, yaw) deg':>27} "
              f"{'plan':>16} {'est ms':>7} {'plan ms':>8}  outcome")

        def on_step(rec, frame):
            A = "" if rec.A_deg is None else "(" + ", ".join(f"{a:6.1f}" for a in rec.A_deg) + ")"
            plan = "" if rec.plan is None else f"{rec.plan['axis']} {rec.plan['angle_deg']:+.1f}"
            est = "" if rec.est_err_deg is None else f"{rec.est_err_deg:.2f}"
            goal = "" if rec.goal_err_true_deg is None else f"{rec.goal_err_true_deg:.1f}"
            print(f"{rec.step:>4} {rec.found!s:>5} {est:>8} {goal:>8} {A:>27} {plan:>16} "
                  f"{rec.timings_ms.get('estimate', 0):7.1f} {rec.timings_ms.get('plan', 0):8.1f}  {rec.outcome}"
                  + (f" ({rec.reason})" if rec.reason and rec.outcome != "executed" else ""))
            detect = frame.rgb
            if rec.T_world_obj_est is not None:
                T_cam_obj = np.linalg.inv(frame.T_world_cam) @ rec.T_world_obj_est
                detect = draw_box_and_axes(frame.rgb, frame.K, T_cam_obj, spec.bbox_size)
            row = [(f"step {rec.step}: detect", detect)]
            pics = (rec.execution or {}).get("pictures", {})
            for key, label in FILM_COLUMNS[1:]:
                k = key if key != "rotate" else f"rotate_{config.planner.rotation_steps}"
                if k in pics:
                    row.append((label if key != "rotate" else f"{label} ({plan})", pics[k]))
            rows.append(row)

        scene = SceneModel(world.model, BASE_BODY, object_body=OBJECT_BODY)  # its joints: trajectory_joint_names
        with EpisodeMcapWriter(folder / "episode.mcap", spec, scene=scene, q_start=world.joint_positions(),
                               live_port=LIVE_PORT if live else None,
                               metadata={"object": object_name, "seed": str(seed)}) as writer:
            if live:
                print(f"live: connect Foxglove to ws://127.0.0.1:{writer.live_port} while the episode runs")
            res = run_episode(world, estimator, arm, spec, config, q_home=PANDA_HOME, logger=writer, on_step=on_step)
        cv2.imwrite(str(folder / "filmstrip.png"), cv2.cvtColor(filmstrip(rows), cv2.COLOR_RGB2BGR))
        write_json(folder / "episode.json", {"object": object_name, "seed": seed, "start_T_world_obj": T0.tolist(),
                                             "first_calls_ms": first, **_without_motion(res.to_dict())}, default=_json_default)
    return res, T0, rows, first


LOG_IMAGE_RATE_HZ = 2.0
"""Camera images per simulated second in the MCAP log while the arm moves."""
LIVE_PORT = 8765
"""Port of ``--live``'s WebSocket server (Foxglove's default)."""


def _without_motion(summary: dict) -> dict:
    """The episode's JSON without the per-control-step trajectories and images (they are in the log)."""
    for step in summary["steps"]:
        if step.get("execution"):
            step["execution"] = {k: v for k, v in step["execution"].items() if k not in ("trajectory", "images")}
    return summary


def _json_default(o):
    if isinstance(o, np.ndarray):
        return None if o.ndim == 3 else o.tolist()  # pictures are not repeated in the JSON
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")

"""The gated weld against a friction-only grasp: Case 1 episodes each way, success rates side by side.

    python scripts/grasp_models.py [--objects drill,hammer,...] [--trials 8] [--seed 0]
                                   [--est-rot-deg 2] [--est-trans-mm 4] [--json OUT]

Each trial stands the object on its support face at a random yaw (Table II's Case 1 start) and runs
the loop (:func:`jaxreorient.loop.run_episode`) with the collision-checked planner, once with the
world's ``GraspModel(mode="gated_weld")`` (the object welded to the hand only where both fingers
close on the handle) and once with ``GraspModel(mode="friction")`` (no weld: the fingers' squeeze and
friction alone hold it), the same starts and seeds for both. The vision is replaced by the true pose
perturbed by a Gaussian error (``--est-rot-deg`` about a random axis, ``--est-trans-mm`` per axis,
a fresh draw every step) so that only the grasp differs and a run takes minutes; a pose off by
millimetres is what makes fingers miss a handle.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from tqdm import tqdm

from experiments.files import write_json
from experiments.machine import cpu_info
from jaxreorient.loop import EpisodeConfig, run_episode
from jaxreorient.perception.estimator import EstimateResult
from jaxreorient.perception.ransac import PoseStatus
from scipy.spatial.transform import Rotation
from sim.arm import PANDA_HOME, default_arm
from sim.execution import GRASP_MODES, GraspModel
from sim.objects import OBJECT_NAMES
from sim.scene import CameraConfig
from sim.world import SimWorld


class NoisyTruth:
    """Stands in for the pose estimator: the world's true pose with a fresh Gaussian error each call."""

    def __init__(self, world, rng: np.random.Generator, rot_deg: float, trans_mm: float):
        self.world, self.rng, self.rot_deg, self.trans_mm = world, rng, rot_deg, trans_mm
        R_cn = world.T_world_cam[:3, :3].T @ world.spec.T_world_obj_nominal[:3, :3]
        self.database = type("NominalView", (), {"R_cam_nominal": R_cn})

    def estimate(self, rgb, K):
        T = self.world.object_pose()
        axis = self.rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        T[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(np.deg2rad(self.rng.normal(0, self.rot_deg)) * axis).as_matrix()
        T[:3, 3] += self.rng.normal(0, 1e-3 * self.trans_mm, size=3)
        return EstimateResult(T_cam_obj=np.linalg.inv(self.world.T_world_cam) @ T, ok=True, status=PoseStatus.OK,
                              num_keypoints=0, num_matches=0, num_inliers=0, timings_ms={"total": 0.0})


def run(objects, trials: int, seed: int, rot_deg: float, trans_mm: float, max_steps: int = 4) -> dict:
    arm = default_arm()
    cam = CameraConfig(width=64, height=64)  # the loop renders each step; nothing looks at it here
    out = {"objects": {}}
    bar = tqdm(total=len(objects) * trials * len(GRASP_MODES), desc="episodes", file=sys.stderr)
    for name in objects:
        per = {}
        for mode in GRASP_MODES:
            rows = []
            with SimWorld(name, camera=cam, seed=seed, grasp=GraspModel(mode=mode)) as world:
                for t in range(trials):
                    rng = np.random.default_rng([seed, t])
                    yaw = float(rng.uniform(-np.pi, np.pi))
                    yaw = float(np.sign(yaw) * max(abs(yaw), np.deg2rad(15)))
                    world.rng = np.random.default_rng([seed, t, 1])
                    world.reset(world.spec.resting_pose(0, yaw=yaw))
                    res = run_episode(world, NoisyTruth(world, rng, rot_deg, trans_mm), arm, world.spec,
                                      EpisodeConfig(max_steps=max_steps, seed=seed + t), q_home=PANDA_HOME)
                    outcomes = [str(s.outcome) for s in res.steps]
                    rows.append({"success": bool(res.success), "outcomes": outcomes,
                                 "grasps_missed": outcomes.count("grasp_missed"), "collision": "collision" in outcomes,
                                 "dropped": outcomes.count("execution_failed"),
                                 "final_goal_err_deg": res.final_goal_err_deg})
                    bar.update()
            per[mode] = {"success": float(np.mean([r["success"] for r in rows])),
                         "grasps_missed": int(sum(r["grasps_missed"] for r in rows)),
                         "episodes_with_collision": int(sum(r["collision"] for r in rows)),
                         "executions_failed": int(sum(r["dropped"] for r in rows)), "trials": rows}
        out["objects"][name] = per
    bar.close()
    for mode in GRASP_MODES:
        out[mode] = float(np.mean([t["success"] for o in out["objects"].values() for t in o[mode]["trials"]]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default=",".join(OBJECT_NAMES))
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--est-rot-deg", type=float, default=2.0)
    ap.add_argument("--est-trans-mm", type=float, default=4.0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    objects = [o for o in args.objects.split(",") if o]
    bad = [o for o in objects if o not in OBJECT_NAMES]
    if bad or args.trials < 1 or args.est_rot_deg < 0 or args.est_trans_mm < 0:
        print(f"error: objects must be among {', '.join(OBJECT_NAMES)} (got {bad}), trials >= 1 and errors >= 0",
              file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    res = run(objects, args.trials, args.seed, args.est_rot_deg, args.est_trans_mm)
    res |= {"command": "python scripts/grasp_models.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "settings": vars(args), "machine": cpu_info(), "wall_s": time.perf_counter() - t0}
    print(f"{'object':15s} " + " ".join(f"{m:>24s}" for m in GRASP_MODES))
    for name, per in res["objects"].items():
        print(f"{name:15s} " + " ".join(f"{100 * per[m]['success']:5.0f} % (missed {per[m]['grasps_missed']:2d}, "
                                        f"coll {per[m]['episodes_with_collision']:2d})" for m in GRASP_MODES))
    print(f"{'all':15s} " + " ".join(f"{100 * res[m]:5.0f} %{'':17s}" for m in GRASP_MODES))
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Table II's Case 2 per start pose: for each object and each resting pose of S but the support
face, ``--trials`` episodes from that pose at random headings (the table2 command's settings: 640 px
camera, 10-degree database, 2-degree grasp slip, 6 re-grasps), the outcome of each.

    python scripts/object_case2_by_pose.py --objects hope_butter,hope_orange_juice,hope_popcorn --trials 3 \
        --json docs/results/objects_case2_by_start_pose.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    from experiments.common import get_database
    from experiments.objects import resolve_object
    from experiments.options import planner_config
    from jaxreorient.loop import EpisodeConfig, Goal, run_episode
    from jaxreorient.perception.estimator import PoseEstimator
    from experiments.files import write_json
    from experiments.machine import machine_info
    from sim.arm import PANDA_HOME, default_arm
    from sim.execution import SlipModel
    from sim.scene import CameraConfig
    from sim.world import SimWorld

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", required=True)
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    out = {"machine": machine_info(), "settings": {"trials": args.trials, "seed": args.seed, "size_px": 640,
                                                  "yaw_step_deg": 10.0, "slip_deg": 2.0, "max_steps": 6},
           "objects": {}}
    arm = default_arm()
    cam = CameraConfig(width=640, height=640)
    for name in args.objects.split(","):
        obj = resolve_object(name)
        est = PoseEstimator(get_database(name, cam, yaw_step_deg=10.0, progress=False))
        rng = np.random.default_rng(args.seed)
        rows = {}
        with SimWorld(obj, camera=cam, seed=args.seed, slip=SlipModel(rot_std_rad=float(np.deg2rad(2.0)))) as world:
            spec = obj.spec
            for m in range(1, len(spec.standing_names)):
                runs = []
                for _ in range(args.trials):
                    world.reset(spec.resting_pose(m, yaw=float(rng.uniform(-np.pi, np.pi))))
                    world.settle()
                    res = run_episode(world, est, arm, spec, EpisodeConfig(
                        goal=Goal.SUPPORT_FACE, max_steps=6, seed=int(rng.integers(1 << 30)),
                        planner=planner_config(name)), q_home=PANDA_HOME)
                    runs.append({"success": bool(res.success), "outcome": str(res.steps[-1].outcome),
                                 "plans": [str(s.plan.get("kind")) for s in res.steps if s.plan]})
                rows[spec.standing_names[m]] = runs
                print(f"{name} from {spec.standing_names[m]}: {sum(r['success'] for r in runs)}/{len(runs)} "
                      f"({', '.join(r['outcome'] for r in runs)})", flush=True)
        out["objects"][name] = rows
    if args.json:
        print(f"wrote {write_json(args.json, out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

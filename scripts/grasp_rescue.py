"""How many poses without a plan for G_f get one from the grasps around the handle (beyond the paper).

    python scripts/grasp_rescue.py [--objects drill,hammer,...] [--poses 64] [--seed 0] [--json OUT]

Random start poses: half upright at a random yaw, half at a random rotation from nominal (resting
on the table by their bounding box). For each object, plans with G_f alone (the paper's Algorithm
1) and with G_f then the alternatives of ``PlannerConfig.alternative_grasps_deg``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", default="juice_box,chair,clothes_stand,drill,hammer,watering_can")
    ap.add_argument("--poses", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    import jax

    from jaxreorient._jax_setup import enable_compilation_cache
    from jaxreorient.planning import PlannerConfig, plan_reorientation_batch
    from sim.arm import PANDA_HOME, default_arm
    from sim.objects import make_object, pose_from_nominal

    enable_compilation_cache()
    arm = default_arm()
    rng = np.random.default_rng(args.seed)
    cfg = PlannerConfig()
    paper = dataclasses.replace(cfg, alternative_grasps_deg=())
    rows = {}
    for name in args.objects.split(","):
        spec = make_object(name).spec
        T, R = [], []
        for i in range(args.poses):
            rpy = (0.0, 0.0, rng.uniform(-180, 180)) if i % 2 == 0 else rng.uniform([-180, -90, -180], [180, 90, 180])
            Ti = pose_from_nominal(spec, rpy)
            T.append(Ti)
            R.append(Ti[:3, :3].T @ spec.T_world_obj_nominal[:3, :3])
        T, R = np.stack(T), np.stack(R)
        key = jax.random.key(args.seed)
        base = plan_reorientation_batch(arm, spec, T, R, key, paper, q_start=PANDA_HOME)
        ours = plan_reorientation_batch(arm, spec, T, R, key, cfg, q_start=PANDA_HOME)
        assert np.all(ours["found"][base["found"]]), "an alternative grasp must never lose a G_f plan"
        planless = ~base["found"]
        rescued = planless & ours["found"]
        rows[name] = {"poses": args.poses, "planned_with_G_f": int(base["found"].sum()),
                      "planless_with_G_f": int(planless.sum()), "rescued": int(rescued.sum()),
                      "planned_with_alternatives": int(ours["found"].sum()),
                      "rescued_by_grasp": np.bincount(ours["grasp_index"][rescued], minlength=len(cfg.grasps(spec))).tolist()}
        print(name, rows[name])
    total_planless = sum(r["planless_with_G_f"] for r in rows.values())
    total_rescued = sum(r["rescued"] for r in rows.values())
    summary = {"objects": rows, "planless_with_G_f": total_planless, "rescued": total_rescued,
               "alternative_grasps_deg": list(cfg.alternative_grasps_deg)}
    print(f"rescued {total_rescued} of {total_planless} poses that have no plan with G_f")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(summary, fh, indent=1)


if __name__ == "__main__":
    main()

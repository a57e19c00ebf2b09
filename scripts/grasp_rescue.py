"""How many poses without a plan for G_f get one from other grasps on the handle (beyond the paper).

    python scripts/grasp_rescue.py [--objects drill,hammer,...] [--poses 32] [--seed 0]
                                   [--families random,resting] [--no-search]
                                   [--search-starts N] [--search-steps N] [--json OUT]

Pose families (per object, ``--poses`` each):

* ``random``: half upright at a random yaw, half at a uniformly random rotation from nominal, both
  resting on the table by their bounding box at the nominal position (the original set).
* ``resting``: resting on a random condition of the standing set S at a random yaw, at a random
  place of the workspace (0.30-0.75 m from the arm's base, bearing within 1.2 rad of straight
  ahead): the starts where the arm's reach, not the standing set, decides.

Each pose is planned with G_f alone (the paper's Algorithm 1), then with G_f, the discrete
alternatives of ``PlannerConfig.alternative_grasps_deg`` and, where those have no plan either, the
continuous gradient search along and around the handle (``PlannerConfig.grasp_search``). A pose
only a grasp can rescue must have some candidate that ends standing in S ("searchable"): the others
need a plan of more than one step, which no grasp gives. The run checks that every pose G_f plans
keeps exactly G_f's plan.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

# The handle of each simulated object (the geom the hand closes on): the search's offset range is
# that geom's extent along G_f's x axis, less half the hand's finger width on each side.
HANDLE_GEOM = {"juice_box": "carton", "chair": "rail", "clothes_stand": "bar", "drill": "barrel",
               "hammer": "grip", "watering_can": "handle"}
FINGER_HALF_WIDTH_M = 0.01


def offset_range(obj) -> tuple[float, float]:
    """(lo, hi) offsets along G_f's x axis (metres) that keep the fingers on the handle geom."""
    from jaxreorient.planning import object_offset_range

    geom = next(g for g in obj.geoms if g.name == HANDLE_GEOM[obj.name])
    x_grasp = obj.spec.T_obj_grasp[0, 3]
    lo = geom.pos[0] - geom.size[0] - x_grasp + FINGER_HALF_WIDTH_M
    hi = geom.pos[0] + geom.size[0] - x_grasp - FINGER_HALF_WIDTH_M
    box_lo, box_hi = object_offset_range(obj.spec)
    return max(lo, box_lo), min(hi, box_hi)


def poses(spec, family: str, n: int, rng: np.random.Generator):
    from sim.objects import pose_from_nominal

    T = []
    for i in range(n):
        if family == "random":
            rpy = (0.0, 0.0, rng.uniform(-180, 180)) if i % 2 == 0 else rng.uniform([-180, -90, -180], [180, 90, 180])
            T.append(pose_from_nominal(spec, rpy))
        else:
            cond = int(rng.integers(len(spec.standing_names)))
            r, bearing = rng.uniform(0.30, 0.75), rng.uniform(-1.2, 1.2)
            T.append(spec.resting_pose(cond, rng.uniform(-np.pi, np.pi), xy=(r * np.cos(bearing), r * np.sin(bearing))))
    return np.stack(T)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", default="juice_box,chair,clothes_stand,drill,hammer,watering_can")
    ap.add_argument("--poses", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--families", default="random,resting")
    ap.add_argument("--no-search", action="store_true", help="discrete alternatives only")
    ap.add_argument("--search-starts", type=int, default=None, help="GraspSearchConfig.num_starts (default: its default)")
    ap.add_argument("--search-steps", type=int, default=None,
                    help="GraspSearchConfig.steps (default: its default; 1 evaluates the starts only, no descent)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    families = args.families.split(",")
    if not set(families) <= {"random", "resting"} or args.poses < 1:
        ap.error(f"--families must be from random,resting and --poses >= 1, got {args.families!r}, {args.poses}")
    import jax

    from jaxreorient import enable_compilation_cache
    from jaxreorient.planning import GraspSearchConfig
    from jaxreorient.planning import PlannerConfig, plan_reorientation_batch
    from jaxreorient.planning.kernel import some_candidate_stands
    from sim.arm import PANDA_HOME, default_arm
    from sim.objects import make_object

    enable_compilation_cache()
    arm = default_arm()
    cfg = PlannerConfig()
    paper = dataclasses.replace(cfg, alternative_grasps_deg=())
    G = 1 + len(cfg.alternative_grasps_deg)
    sizes = {k: v for k, v in (("num_starts", args.search_starts), ("steps", args.search_steps)) if v is not None}
    search_cfg = dataclasses.asdict(GraspSearchConfig(**sizes))
    search_cfg.pop("offset_range_m")  # per object, below
    out = {"command": "python scripts/grasp_rescue.py " + " ".join(sys.argv[1:]), "seed": args.seed,
           "alternative_grasps_deg": list(cfg.alternative_grasps_deg),
           "grasp_search": None if args.no_search else search_cfg, "finger_half_width_m": FINGER_HALF_WIDTH_M,
           "families": {}}
    for family in families:
        rng = np.random.default_rng(args.seed)  # "random" with seed 0 is the original set
        rows = {}
        for name in args.objects.split(","):
            obj = make_object(name)
            spec = obj.spec
            gs = GraspSearchConfig(offset_range_m=offset_range(obj), **sizes)
            ours_cfg = cfg if args.no_search else dataclasses.replace(cfg, grasp_search=gs)
            T = poses(spec, family, args.poses, rng)
            key = jax.random.key(args.seed)
            base = plan_reorientation_batch(arm, spec, T, key, paper, q_start=PANDA_HOME)
            t0 = time.perf_counter()
            ours = plan_reorientation_batch(arm, spec, T, key, ours_cfg, q_start=PANDA_HOME)
            seconds = time.perf_counter() - t0
            kept = base["found"]
            assert np.all(ours["grasp_index"][kept] == 0), "a pose G_f plans must keep G_f"
            for k in ("level", "axis", "angle"):
                assert np.array_equal(ours[k][kept], base[k][kept]), f"G_f's chosen {k} changed"
            planless = ~base["found"]
            stands = some_candidate_stands(base["failure"])  # (P,): some candidate ends standing in S
            discrete = planless & ours["found"] & (ours["grasp_index"] < G)
            searched = planless & ours["found"] & (ours["grasp_index"] == G)
            left = planless & ~ours["found"]
            rows[name] = {
                "poses": args.poses, "planned_with_G_f": int(base["found"].sum()), "planless_with_G_f": int(planless.sum()),
                "rescued_by_alternatives": int(discrete.sum()), "rescued_by_search": int(searched.sum()),
                "searchable_after_alternatives": int((planless & ~discrete & stands).sum()),
                "still_planless": int(left.sum()), "still_planless_searchable": int((left & stands).sum()),
                "rescued_by_grasp": np.bincount(ours["grasp_index"][planless & ours["found"]], minlength=G + 1).tolist(),
                "search_grasp_params": ours["grasp_params"][searched].round(4).tolist(),
                "offset_range_m": list(gs.offset_range_m), "planner_seconds": round(seconds, 2),
            }
            print(family, name, rows[name], flush=True)
        total = {k: sum(r[k] for r in rows.values()) for k in ("planless_with_G_f", "rescued_by_alternatives",
                                                                 "searchable_after_alternatives", "rescued_by_search",
                                                                 "still_planless", "still_planless_searchable")}
        out["families"][family] = {"objects": rows, **total}
        print(f"{family}: of {total['planless_with_G_f']} poses without a plan for G_f, the alternatives rescue "
              f"{total['rescued_by_alternatives']} and the gradient search {total['rescued_by_search']} more "
              f"(of {total['searchable_after_alternatives']} left with a candidate that stands in S); "
              f"{total['still_planless']} stay without ({total['still_planless_searchable']} of them with a candidate "
              f"that stands in S)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()

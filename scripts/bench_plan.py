"""Planner latency and throughput: the vectorised Algorithm 1 beside the sequential reference, in one process.

    python scripts/bench_plan.py [--object drill] [--poses 64] [--batch 256] [--repeats 5] [--one-core]
                                 [--search-poses 0] [--transit-substeps N] [--json OUT]

(a) Latency of one pose (all axes x halving levels at once, after compile) vs the sequential
    reference loop (one jitted candidate at a time, as Algorithm 1 is written): both compiled by one
    warm-up call, then per pose the best of ``--repeats`` calls each, the median over the poses. The
    ratio includes the planner's pruning: the reference solves the IK of every candidate it tries,
    the vectorised planner only of those that pass the cheap analytic checks first.
(b) Throughput of ``plan_reorientation_batch`` on a batch of random poses (poses per second).
(c) With ``--search-poses K``: latency of the continuous grasp search (``search_grasp``, default
    ``GraspSearchConfig``) after compile, on K poses resting on a random face of S at a random yaw
    and place of the workspace (the search runs whether or not G_f has a plan there).
(d) With ``--physics-samples K``: latency of one pose with Evaluate by physics (K rollouts of every
    kinematically feasible candidate, ``PlannerConfig.physics``; MuJoCo C on a CPU, MJX on an
    accelerator) beside the analytic latency of (a), on the same poses, median after compile.
``--one-core`` restricts XLA and the process to one CPU core (set before JAX starts);
``--transit-substeps N`` sets ``PlannerConfig.collision_transit_substeps`` (the cost of the
transits' collision check: ``docs/results/collisions.md``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="drill")
    ap.add_argument("--poses", type=int, default=32, help="poses for the latency comparison")
    ap.add_argument("--batch", type=int, default=256, help="batch size for the throughput run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--one-core", action="store_true")
    ap.add_argument("--search-poses", type=int, default=0, help="poses for the grasp-search latency (0: skip)")
    ap.add_argument("--physics-samples", type=int, default=0, help="K for the physics-Evaluate latency (0: skip)")
    ap.add_argument("--transit-substeps", type=int, default=None,
                    help="PlannerConfig.collision_transit_substeps (default: the config's)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.transit_substeps is not None and args.transit_substeps < 1:
        ap.error(f"--transit-substeps must be >= 1, got {args.transit_substeps}")
    if args.one_core:
        os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false"
        if hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    import jax
    import numpy as np
    from tqdm import tqdm

    from jaxreorient import enable_compilation_cache
    from experiments.machine import machine_info
    from jaxreorient.planning import PlannerConfig, plan_reorientation, plan_reorientation_batch, plan_reorientation_reference
    from sim.arm import PANDA_HOME, default_arm
    from sim.objects import make_object, pose_from_nominal

    enable_compilation_cache()
    arm = default_arm()
    spec = make_object(args.object).spec
    cfg = PlannerConfig() if args.transit_substeps is None else PlannerConfig(
        collision_transit_substeps=args.transit_substeps)
    rng = np.random.default_rng(0)

    def random_pose():
        if rng.random() < 0.5:
            rpy = (0.0, 0.0, rng.uniform(-180, 180))
        else:
            rpy = rng.uniform([-180, -90, -180], [180, 90, 180])
        T = pose_from_nominal(spec, rpy)
        return T

    poses = [random_pose() for _ in range(args.poses)]
    key = jax.random.key(0)
    plan_reorientation(arm, spec, poses[0], key, cfg, q_start=PANDA_HOME)  # compile
    plan_reorientation_reference(arm, spec, poses[0], key, cfg, q_start=PANDA_HOME)
    lat_vec, lat_ref, agree = [], [], 0
    for T in tqdm(poses, desc="latency"):
        tv = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = plan_reorientation(arm, spec, T, key, cfg, q_start=PANDA_HOME)
            tv.append(time.perf_counter() - t0)
        tr = []
        for _ in range(args.repeats):  # the same repeats as ours (best of them)
            t0 = time.perf_counter()
            ref = plan_reorientation_reference(arm, spec, T, key, cfg, q_start=PANDA_HOME)
            tr.append(time.perf_counter() - t0)
        lat_ref.append(min(tr))
        lat_vec.append(min(tv))
        agree += int((res.plan is None and ref is None) or
                     (res.plan is not None and ref is not None and (res.plan.axis, res.plan.angle) == ref))
    B = args.batch
    batch = [random_pose() for _ in range(B)]
    Tb = np.stack(batch)
    plan_reorientation_batch(arm, spec, Tb, key, cfg, q_start=PANDA_HOME)  # compile
    tb = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        out = plan_reorientation_batch(arm, spec, Tb, key, cfg, q_start=PANDA_HOME)
        tb.append(time.perf_counter() - t0)
    res = {
        "command": "python scripts/bench_plan.py " + " ".join(sys.argv[1:]),
        **machine_info(), "one_core": bool(args.one_core), "object": args.object, "repeats": args.repeats,
        "collision_transit_substeps": int(cfg.collision_transit_substeps),
        "arm_collision_points": int(arm.spheres.num_spheres),
        "timing": "both sides: one warm-up call, then per pose the best of the repeats; median over the poses",
        "latency_ms_median_vectorised": 1e3 * float(np.median(lat_vec)),
        "latency_ms_median_sequential_reference": 1e3 * float(np.median(lat_ref)),
        "speedup_vs_sequential": float(np.median(lat_ref) / np.median(lat_vec)),
        "selections_agree": f"{agree}/{len(poses)}",
        "batch": B, "batch_seconds": float(np.min(tb)), "poses_per_second": float(B / np.min(tb)),
        "found_rate": float(np.mean(out["found"])),
    }
    if args.search_poses > 0:
        from jaxreorient.planning import GraspSearchConfig, search_grasp

        scfg = dataclasses.replace(cfg, grasp_search=GraspSearchConfig())
        resting = []
        for _ in range(args.search_poses):
            r, bearing = rng.uniform(0.30, 0.75), rng.uniform(-1.2, 1.2)
            T = spec.resting_pose(int(rng.integers(len(spec.standing_names))), rng.uniform(-np.pi, np.pi),
                                  xy=(r * np.cos(bearing), r * np.sin(bearing)))
            resting.append(T)
        search_grasp(arm, spec, resting[0], key, scfg, q_start=PANDA_HOME)  # compile
        ts, found = [], 0
        for T in tqdm(resting, desc="grasp search"):
            t0 = time.perf_counter()
            out = search_grasp(arm, spec, T, key, scfg, q_start=PANDA_HOME)
            ts.append(time.perf_counter() - t0)
            found += out.plan is not None
        res |= {"search_poses": len(resting), "search_latency_ms_median": 1e3 * float(np.median(ts)),
                "search_found": found}
    if args.physics_samples > 0:
        from experiments.options import planner_config

        pcfg = planner_config(args.object, "physics", args.physics_samples, base=cfg)
        plan_reorientation(arm, spec, poses[0], key, pcfg, q_start=PANDA_HOME)  # compile
        lat_phys, lat_an, found = [], [], 0
        for T in tqdm(poses, desc="physics latency"):
            tp, ta = [], []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                out = plan_reorientation(arm, spec, T, key, pcfg, q_start=PANDA_HOME)
                tp.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                plan_reorientation(arm, spec, T, key, cfg, q_start=PANDA_HOME)
                ta.append(time.perf_counter() - t0)
            lat_phys.append(min(tp))
            lat_an.append(min(ta))
            found += out.plan is not None
        res |= {"physics_samples": args.physics_samples,
                "physics_latency_ms_median": 1e3 * float(np.median(lat_phys)),
                "physics_latency_ms_p90": 1e3 * float(np.percentile(lat_phys, 90)),
                "analytic_latency_ms_median_same_poses": 1e3 * float(np.median(lat_an)),
                "physics_over_analytic_latency": float(np.median(lat_phys) / np.median(lat_an)),
                "physics_found": f"{found}/{len(poses)}"}
    print(json.dumps(res, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=1)


if __name__ == "__main__":
    sys.exit(main())

"""How many Levenberg-Marquardt iterations the waypoints of a batch evaluation's candidates take,
and what that means for lanes that run in lock step (a GPU's, or a vmapped call's).

    python scripts/ik_iterations.py [--object drill] [--poses 300] [--json OUT]

Runs :func:`jaxreorient.evaluation.evaluate_poses` (max 3 steps, starts as ``jaxreorient sweep``
draws them), keeps the (pose, candidate) lanes its compacted search solved, and re-solves every
lane's path waypoint by waypoint with the IK's own loop (``kinematics._solve_target``, its
seeds and stop rule: polished or ``max_iters``), counting iterations. It prints, over all lanes:

* iterations per waypoint (mean, max) and where paths first miss a waypoint;
* the sequential iterations one call of all these lanes needs, for waypoints 1.. (the
  warm-started path) in three forms: a scan over waypoints with an IK loop in each (every
  waypoint as long as its slowest lane: the form before session 14), one loop per path that
  moves on as soon as a waypoint is done (a lane's own sum: ``kinematics.ik_along_path``), and
  that loop stopping at a path's first miss (what Generate runs now);
* the work (iterations x seeds, summed over lanes) with and without the stop.

CPU only is fine (it counts iterations, it does not time them).
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="drill")
    ap.add_argument("--poses", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.poses < 1:
        ap.error("--poses must be >= 1")
    if sys.platform.startswith("linux"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    from experiments.sweep import start_poses
    from jaxreorient import kinematics as K
    from jaxreorient.evaluation import evaluate as E
    from jaxreorient.evaluation import evaluate_poses
    from jaxreorient.planning import PlannerConfig
    from jaxreorient.planning.kernel import candidate_key, ee_waypoints, object_waypoints
    from sim.arm import PANDA_HOME, default_arm
    from sim.objects import make_object

    arm, spec, config = default_arm(), make_object(args.object).spec, PlannerConfig()
    _, _, T = start_poses(args.object, args.poses, args.seed, "drops")
    calls = []
    solve = E._candidates_many

    def spy(arm_, geom, T_wb, T0, lv, ax, th, key, q0, p, static):
        calls.append((geom, T_wb, np.asarray(T0), np.asarray(lv), np.asarray(ax), np.asarray(th),
                      jax.random.key_data(key), q0, p, static))
        return solve(arm_, geom, T_wb, T0, lv, ax, th, key, q0, p, static=static)

    E._candidates_many = spy
    E.ONE_LANE_PER_CALL = False  # the same lanes, fewer calls to keep
    try:
        evaluate_poses(arm, spec, T, config, jax.random.key(args.seed), chunk_size=args.poses, max_steps=3,
                       q_start=PANDA_HOME)
    finally:
        E._candidates_many = solve

    def count(T_target, seeds, cfg):
        """The IK's own loop on one target: its iterations, the chosen q and whether it is ok."""
        q_all, e, _, cost, polished, it = K._solve_target(arm, T_target, seeds, cfg)
        best, ok, _, _ = K._choose_seed(e, cost, polished, cfg)
        return it, q_all[best], ok

    def lane(T0, lv, ax, th, kd, geom, T_wb, q0, p, static):
        _, _, k, path_seeds, ik = static[:5]
        T_objs, _, _ = object_waypoints(T0, geom, ax, th, p, k)
        T_b = jnp.linalg.inv(T_wb) @ ee_waypoints(T_objs, geom, p["approach_m"])
        keys = jax.random.split(candidate_key(jax.random.wrap_key_data(kd), lv, ax), T_b.shape[0])
        ik_path = dataclasses.replace(ik, num_seeds=path_seeds)
        its, oks, q = [], [], q0
        for w in range(T_b.shape[0]):
            cfg = ik if w == 0 else ik_path
            seeds = jnp.concatenate([K._warm_seed(arm, q)[None], K._random_seeds(arm, keys[w], cfg.num_seeds)])
            it, q, ok = count(T_b[w], seeds, cfg)
            its.append(it)
            oks.append(ok)
        return jnp.stack(its), jnp.stack(oks)

    its, oks = [], []
    for geom, T_wb, T0, lv, ax, th, kd, q0, p, static in tqdm(calls, desc="re-solving lanes", unit="call"):
        f = jax.jit(jax.vmap(lambda a, b, c, d, e: lane(a, b, c, d, e, geom, T_wb, q0, p, static)))
        it, ok = jax.device_get(f(T0, lv, ax, th, kd))
        its.append(it)
        oks.append(ok)
    it, ok = np.concatenate(its).astype(np.int64), np.concatenate(oks)
    W = it.shape[1]
    first_miss = np.where(~ok.all(axis=1), np.argmin(ok, axis=1), W)
    solved_upto = np.arange(W)[None] <= first_miss[:, None]
    it_stop = np.where(solved_upto, it, 0)
    ik = config.ik
    seeds = np.array([ik.num_seeds + 1] + [config.ik_path_seeds + 1] * (W - 1))
    out = {
        "object": args.object, "poses": args.poses, "lanes": int(it.shape[0]), "waypoints": W,
        "max_iterations_per_waypoint": ik.max_iters + 1,
        "iterations_mean_by_waypoint": it.mean(axis=0).round(2).tolist(),
        "iterations_max_by_waypoint": it.max(axis=0).tolist(),
        "share_first_miss_at_waypoint": [float(np.mean(first_miss == w)) for w in range(W)],
        "share_all_waypoints_ok": float(np.mean(first_miss == W)),
        "path_sequential_iterations": {
            "scan_of_waypoint_loops": int(it[:, 1:].max(axis=0).sum()),
            "one_loop_per_path": int(it[:, 1:].sum(axis=1).max()),
            "one_loop_per_path_stop_at_first_miss": int(it_stop[:, 1:].sum(axis=1).max()),
            "stop_at_first_miss_percentiles_50_90_99": np.percentile(it_stop[:, 1:].sum(axis=1), [50, 90, 99]).tolist(),
        },
        "first_waypoint_sequential_iterations": int(it[:, 0].max()),
        "work_seed_iterations": {"full_paths": int((it * seeds).sum()), "stop_at_first_miss": int((it_stop * seeds).sum())},
    }
    print(json.dumps(out, indent=1))
    if args.json:
        from experiments.files import write_json

        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())

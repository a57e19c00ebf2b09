"""Batch evaluation throughput: ``evaluate_poses`` beside the per-pose sequential loop, in one process.

    python scripts/bench_evaluate.py [--object drill] [--poses 24] [--chunk 256] [--max-steps 3]
                                     [--sequential N] [--repeats 1] [--stages] [--x64] [--json OUT]
                                     [--ik-loop while|fixed] [--rounds auto|all|one] [--max-lanes N]
                                     [--host-profile N]

(a) Poses per second through :func:`jaxreorient.evaluation.evaluate_poses`: every start pose
    (half upright, half arbitrary of kind ``--starts``, as ``jaxreorient sweep`` draws them) iterated with Algorithm 1
    to the nominal pose (or no plan, or ``--max-steps``), in chunks sharded over all local
    devices. Timed after a warm-up run that compiles; median of ``--repeats``.
(b) The peer: the same loop one pose at a time with ``plan_reorientation`` (what a user without
    the batch evaluator writes; the tests' reference), on the first ``--sequential`` poses (all),
    each repeat right after the batch's (interleaved, so both see the same machine load). Its
    per-pose results (steps, outcome, first plan, G_f's failure table, final pose) are compared
    with the batch's: ``identical_to_sequential``.
(c) ``--stages``: where the batch's time goes (``jaxreorient.evaluation.evaluate.profile_stages``):
    the planner's inputs, the analytic pass (halving ladder, object waypoints, lift and standing
    checks of every candidate), the IK rounds of the compacted lazy search (calls, lanes), the
    host's bookkeeping (the rest), and compilation (JAX's compile events of the first run). The IK
    rounds are split further by timing, on the lanes of one round, the first waypoint's IK alone,
    the whole path's IK (first + warm-started ones) and the whole candidate (path + checks).

Runs unchanged on a GPU (or several: ``--chunk`` must be a multiple of the device count; use
chunks of 1024 or more there).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _split_candidate(arm, spec, config, T, key) -> dict:
    """Median times of one candidate (the first admissible one of the first poses, one lane per
    call as the CPU runs them, or all lanes at once elsewhere): its first waypoint's IK alone, its
    path's IK (first + warm-started), the whole Generate + Evaluate (path + checks)."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxreorient.planning.inputs import prepare_inputs
    from jaxreorient.planning.kernel import ObjectGeometry, candidate, candidate_key, ee_waypoints, \
        object_waypoints, solve_path
    from sim.arm import PANDA_HOME

    inputs = prepare_inputs(arm, spec, T, None, None, PANDA_HOME, config)
    static = config.static()
    _, _, k, path_seeds, ik = static[:5]
    geom = ObjectGeometry.from_spec(spec, inputs.T_world_obj.dtype)
    p, q0, T_wb = inputs.p, inputs.q_start, inputs.T_world_base
    lanes = min(8, len(T))
    axis = jnp.asarray(np.abs(inputs.A[:lanes]).argmax(axis=1), jnp.int32)
    angle = jnp.asarray(inputs.A[np.arange(lanes), np.asarray(axis)], q0.dtype)
    keys = jax.vmap(lambda i: candidate_key(jax.random.fold_in(key, i), 0, 0))(jnp.arange(lanes))

    def targets(T0, ax, th):
        T_objs, _, _ = object_waypoints(T0, geom, ax, th, p, k)
        return jnp.linalg.inv(T_wb) @ ee_waypoints(T_objs, geom, p["approach_m"])

    def first(T0, ax, th, kk):
        return arm.ik(targets(T0, ax, th)[0], jax.random.split(kk, 1)[0], ik, q_init=q0).q

    def path(T0, ax, th, kk):
        return solve_path(arm, targets(T0, ax, th), kk, q0, ik, path_seeds)[0]

    def whole(T0, ax, th, kk):
        return candidate(arm, geom, T_wb, T0, ax, th, kk, q0, p, static)[0]

    one_lane = jax.devices()[0].platform == "cpu"
    out = {"lanes": lanes, "one_lane_per_call": one_lane}
    for name, fn in (("first_waypoint_ik", first), ("path_ik", path), ("candidate", whole)):
        f = jax.jit(jax.vmap(fn))
        T0 = inputs.T_world_obj[:lanes]
        calls = [(T0[i:i + 1], axis[i:i + 1], angle[i:i + 1], keys[i:i + 1]) for i in range(lanes)] if one_lane \
            else [(T0, axis, angle, keys)]
        jax.block_until_ready([f(*c) for c in calls])
        ts = []
        for _ in range(5):
            t0 = time.perf_counter()
            jax.block_until_ready([f(*c) for c in calls])
            ts.append(time.perf_counter() - t0)
        out[name + "_s"] = float(np.median(ts))
    whole_s = max(out["candidate_s"], 1e-12)
    out["first_waypoint_ik_fraction"] = min(1.0, out["first_waypoint_ik_s"] / whole_s)
    out["warm_started_path_ik_fraction"] = max(0.0, out["path_ik_s"] - out["first_waypoint_ik_s"]) / whole_s
    out["checks_fraction"] = max(0.0, 1.0 - out["first_waypoint_ik_fraction"] - out["warm_started_path_ik_fraction"])
    return out


def _host_profile(run, top: int) -> dict:
    """One more run of ``run`` under cProfile: its wall time and its ``top`` functions by own time
    (file names without their folders, so no machine's paths go into the JSON)."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.runcall(run)
    wall = time.perf_counter() - t0
    stats = pstats.Stats(prof).stats
    rows = sorted(stats.items(), key=lambda kv: kv[1][2], reverse=True)[:top]
    return {"wall_s": wall, "functions": [
        {"function": f"{os.path.basename(fn)}:{line}({name})", "calls": int(nc), "own_s": float(tt), "cumulative_s": float(ct)}
        for (fn, line, name), (_, nc, tt, ct, _) in rows]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="drill")
    ap.add_argument("--poses", type=int, default=24, help="start poses for the batch evaluation")
    ap.add_argument("--chunk", type=int, default=256, help="poses per chunk (a multiple of the device count)")
    ap.add_argument("--max-steps", type=int, default=3, help="re-grasps per pose before giving up")
    ap.add_argument("--sequential", type=int, default=None, help="poses for the per-pose loop (default: all; 0: skip it)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--starts", choices=("drops", "rest", "uniform"), default="drops",
                    help="the arbitrary half of the start poses (as jaxreorient sweep's --starts)")
    ap.add_argument("--x64", action="store_true", help="float64 (default: JAX's float32)")
    ap.add_argument("--stability", choices=["none", "mjx", "mujoco", "auto"], default="none",
                    help="score each first plan's placement by physics (auto: the platform's default backend)")
    ap.add_argument("--stability-samples", type=int, default=4, help="K release samples per placement")
    ap.add_argument("--stages", action="store_true", help="time the batch per stage (see above)")
    ap.add_argument("--ik-loop", choices=("fixed", "while"), default="while",
                    help="the IK's LM loop: early stop (the default) or a fixed trip count (_jax_setup.FIXED_TRIP_LOOPS)")
    ap.add_argument("--rounds", choices=("auto", "all", "one"), default="auto",
                    help="lazy-search rounds per call: all at once or one by one (auto: all on accelerators)")
    ap.add_argument("--max-lanes", type=int, default=None,
                    help="largest IK call on an accelerator, per device (default: evaluate.ACCELERATOR_MAX_LANES)")
    ap.add_argument("--host-profile", type=int, default=0, metavar="N",
                    help="profile one more batch run with cProfile and keep its N costliest functions")
    ap.add_argument("--json", default=None, help="write the numbers as JSON here")
    args = ap.parse_args()
    args.sequential = args.poses if args.sequential is None else args.sequential
    if args.poses < 1 or args.chunk < 1 or args.max_steps < 1 or args.repeats < 1 or args.sequential < 0:
        ap.error("--poses, --chunk, --max-steps and --repeats must be >= 1, --sequential >= 0")
    if args.max_lanes is not None and args.max_lanes < 1:
        ap.error(f"--max-lanes must be >= 1, got {args.max_lanes}")
    if sys.platform.startswith("linux"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    import faulthandler

    faulthandler.enable()  # a crash in a compiled program still says where the Python side was
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    from experiments.sweep import start_poses
    from jaxreorient import enable_compilation_cache
    from experiments.machine import machine_info
    from jaxreorient.evaluation import Outcome, evaluate_poses, pose_key
    from jaxreorient.evaluation.evaluate import profile_stages
    from jaxreorient.geometry import geodesic_angle
    from jaxreorient.planning import PlannerConfig, plan_reorientation
    from sim.arm import PANDA_HOME, default_arm
    from sim.objects import make_object

    from jaxreorient import _jax_setup
    from jaxreorient.evaluation import evaluate as evaluate_module

    _jax_setup.FIXED_TRIP_LOOPS = args.ik_loop == "fixed"
    evaluate_module.ALL_ROUNDS_AT_ONCE = {"auto": None, "all": True, "one": False}[args.rounds]
    if args.max_lanes is not None:
        evaluate_module.ACCELERATOR_MAX_LANES = args.max_lanes
    enable_compilation_cache()
    arm, spec, config = default_arm(), make_object(args.object).spec, PlannerConfig()
    check = None
    if args.stability != "none":
        from jaxreorient.evaluation import StabilityCheck
        from jaxreorient.stability import StabilityConfig
        from sim.stability_model import STABILITY_BODY, stability_mjcf

        check = StabilityCheck(model_xml=stability_mjcf(args.object), body=STABILITY_BODY,
                               config=StabilityConfig(samples=args.stability_samples),
                               backend=None if args.stability == "auto" else args.stability)
    _, _, T = start_poses(args.object, args.poses, args.seed, args.starts)
    key = jax.random.key(args.seed)

    def batch():
        return evaluate_poses(arm, spec, T, config, key, chunk_size=args.chunk, max_steps=args.max_steps,
                              q_start=PANDA_HOME, stability=check)

    R_nom = spec.T_world_obj_nominal[:3, :3]

    def sequential(i: int) -> dict:
        """The loop the batch vectorises, one pose and one plan_reorientation call at a time."""
        Ti, steps, outcome, first = T[i], 0, Outcome.STEP_LIMIT, None
        for step in range(args.max_steps + 1):
            if float(geodesic_angle(Ti[:3, :3], R_nom)) < config.search.eps_rad:
                outcome = Outcome.REACHED
                break
            if step == args.max_steps:
                break
            r = plan_reorientation(arm, spec, Ti, pose_key(key, i, step), config, q_start=PANDA_HOME)
            first = r if step == 0 else first
            if r.plan is None:
                outcome = Outcome.NO_PLAN
                break
            Ti, steps = r.plan.T_world_obj_final, steps + 1
        plan = None if first is None else first.plan
        return {"steps": steps, "outcome": int(outcome), "found": plan is not None,
                "axis": -1 if plan is None else plan.axis, "level": -1 if plan is None else plan.level,
                "grasp_index": -1 if plan is None else plan.grasp_index,
                "failure_table": None if first is None else np.asarray(first.table.failure), "T_final": Ti}

    def mismatches(res, i: int, s: dict) -> list[str]:
        """The fields where pose i of the batch differs from the loop's (the final pose to 1e-5:
        the batch carries its poses re-orthonormalised in float64, the loop the float32 ones)."""
        bad = [k for k in ("steps", "outcome", "found", "axis", "level", "grasp_index")
               if getattr(res, k)[i] != s[k]]
        if not np.allclose(res.T_world_obj_final[i], s["T_final"], atol=1e-5):
            bad.append("T_world_obj_final")
        if s["failure_table"] is not None and not np.array_equal(res.failure_table[i], s["failure_table"]):
            bad.append("failure_table")
        return bad

    compile_s = {"s": 0.0}

    def on_event(name, secs, **_):
        if name.startswith("/jax/core/compile/"):
            compile_s["s"] += secs

    jax.monitoring.register_event_duration_secs_listener(on_event)
    t0 = time.perf_counter()
    print("first run (compiles)...", file=sys.stderr, flush=True)
    res = batch()  # compiles
    first_s = time.perf_counter() - t0
    print(f"first run {first_s:.1f} s", file=sys.stderr, flush=True)
    first_compile_s = compile_s["s"]
    n = min(args.sequential, args.poses)
    if n:
        sequential(0)  # compiles
    times, seq_times, stage_runs = [], [], []
    for _ in range(args.repeats):
        with profile_stages() as st:
            t0 = time.perf_counter()
            res = batch()
            times.append(time.perf_counter() - t0)
        print(f"batch {times[-1]:.2f} s", file=sys.stderr, flush=True)
        stage_runs.append((st, times[-1]))
        if n:
            t0 = time.perf_counter()
            seq = [sequential(i) for i in range(n)]
            seq_times.append(time.perf_counter() - t0)
    batch_s = float(np.median(times))
    host_profile = _host_profile(batch, args.host_profile) if args.host_profile > 0 else None

    out = {
        "device": str(jax.devices()[0].device_kind), "platform": jax.devices()[0].platform,
        "devices": jax.local_device_count(), "dtype": "float64" if args.x64 else "float32", "object": args.object,
        "starts": args.starts, "poses": args.poses, "chunk": args.chunk, "max_steps": args.max_steps,
        "repeats": args.repeats, "first_run_s_with_compile": first_s, "compile_s_first_run": first_compile_s,
        "batch_s": batch_s, "batch_s_all": times, "poses_per_s": args.poses / batch_s,
        "success_rate": float(res.success.mean()), "mean_steps": float(res.steps.mean()),
        "stability": args.stability, "stability_samples": args.stability_samples if check else None,
        "mean_stable_fraction": float(res.stable_fraction[res.stable_fraction >= 0].mean()) if check else None,
        "ik_loop": args.ik_loop, "rounds": args.rounds, "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "machine": machine_info(),
    }
    if n:
        seq_s = float(np.median(seq_times))
        out.update({"sequential_poses": n, "sequential_s": seq_s, "sequential_s_all": seq_times,
                    "sequential_poses_per_s": n / seq_s, "speedup_vs_sequential": (args.poses / batch_s) / (n / seq_s),
                    "identical_to_sequential": not any(mismatches(res, i, s) for i, s in enumerate(seq)),
                    # The plan of every step (all but G_f's failure table of the first step).
                    "identical_plans": not any(set(mismatches(res, i, s)) - {"failure_table"}
                                               for i, s in enumerate(seq)),
                    "mismatches": {int(i): m for i, s in enumerate(seq) if (m := mismatches(res, i, s))},
                    "sequential_steps_agree": bool(np.array_equal([s["steps"] for s in seq], res.steps[:n]))})
    if args.stages:
        st, total = stage_runs[int(np.argsort(times)[len(times) // 2])]  # the median run's stages
        stages = {name: {"s": st.seconds[name], "calls": st.calls[name], "lanes": st.lanes[name]}
                  for name in st.seconds}
        stages["host_bookkeeping"] = {"s": total - sum(st.seconds.values())}
        stages["compile_first_run"] = {"s": first_compile_s}
        out["stages"] = stages
        out["ik_round_split"] = _split_candidate(arm, spec, config, T, key)
        if "ik_rounds" in stages:
            split = out["ik_round_split"]
            for part in ("first_waypoint_ik", "warm_started_path_ik", "checks"):
                stages[f"ik_rounds.{part}"] = {"s": stages["ik_rounds"]["s"] * split[part + "_fraction"]}
    if host_profile is not None:
        out["host_profile"] = host_profile
    print(json.dumps(out, indent=1))
    if args.json:
        from experiments.files import write_json

        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    rc = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # Skip interpreter teardown: on the H100, with MJX programs loaded, the process sat for over
    # 40 s after writing its results before exiting.
    os._exit(rc)

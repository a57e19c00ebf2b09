"""Batch evaluation throughput: ``evaluate_poses`` beside the per-pose sequential loop, in one process.

    python scripts/bench_evaluate.py [--object drill] [--poses 24] [--chunk 8] [--max-steps 3]
                                     [--sequential N] [--repeats 1] [--x64] [--json OUT]

(a) Poses per second through :func:`jaxreorient.evaluation.evaluate_poses`: every start pose
    (half upright, half arbitrary of kind ``--starts``, as ``jaxreorient sweep`` draws them) iterated with Algorithm 1
    to the nominal pose (or no plan, or ``--max-steps``), in chunks sharded over all local
    devices. Timed after a warm-up run that compiles; best of ``--repeats``.
(b) The peer: the same loop one pose at a time with ``plan_reorientation`` (what a user without
    the batch evaluator writes; the tests' reference), on the first ``--sequential`` poses (all).

Runs unchanged on a GPU (or several: ``--chunk`` must be a multiple of the device count; use
chunks of 1024 or more there).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="drill")
    ap.add_argument("--poses", type=int, default=24, help="start poses for the batch evaluation")
    ap.add_argument("--chunk", type=int, default=8, help="poses per compiled call (a multiple of the device count)")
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
    ap.add_argument("--json", default=None, help="write the numbers as JSON here")
    args = ap.parse_args()
    args.sequential = args.poses if args.sequential is None else args.sequential
    if args.poses < 1 or args.chunk < 1 or args.max_steps < 1 or args.repeats < 1 or args.sequential < 0:
        ap.error("--poses, --chunk, --max-steps and --repeats must be >= 1, --sequential >= 0")
    if sys.platform.startswith("linux"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    from experiments.sweep import start_poses
    from jaxreorient import enable_compilation_cache
    from jaxreorient.evaluation import evaluate_poses, pose_key
    from jaxreorient.geometry import geodesic_angle
    from jaxreorient.planning import PlannerConfig, plan_reorientation
    from sim.arm import PANDA_HOME, default_arm
    from sim.objects import make_object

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

    t0 = time.perf_counter()
    res = batch()  # compiles
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        res = batch()
        times.append(time.perf_counter() - t0)
    batch_s = min(times)

    out = {
        "device": str(jax.devices()[0].device_kind), "platform": jax.devices()[0].platform,
        "devices": jax.local_device_count(), "dtype": "float64" if args.x64 else "float32", "object": args.object,
        "starts": args.starts, "poses": args.poses, "chunk": args.chunk, "max_steps": args.max_steps,
        "first_run_s_with_compile": first_s, "batch_s": batch_s, "poses_per_s": args.poses / batch_s,
        "success_rate": float(res.success.mean()), "mean_steps": float(res.steps.mean()),
        "stability": args.stability, "stability_samples": args.stability_samples if check else None,
        "mean_stable_fraction": float(res.stable_fraction[res.stable_fraction >= 0].mean()) if check else None,
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }

    if args.sequential:
        R_nom = spec.T_world_obj_nominal[:3, :3]

        def sequential(i: int) -> int:
            Ti, steps = T[i], 0
            for step in range(args.max_steps + 1):
                if float(geodesic_angle(Ti[:3, :3], R_nom)) < config.search.eps_rad or step == args.max_steps:
                    break
                r = plan_reorientation(arm, spec, Ti, pose_key(key, i, step), config, q_start=PANDA_HOME)
                if r.plan is None:
                    break
                Ti, steps = r.plan.T_world_obj_final, steps + 1
            return steps

        n = min(args.sequential, args.poses)
        sequential(0)  # compiles
        t0 = time.perf_counter()
        seq_steps = [sequential(i) for i in range(n)]
        seq_s = time.perf_counter() - t0
        out.update({"sequential_poses": n, "sequential_s": seq_s, "sequential_poses_per_s": n / seq_s,
                    "speedup_vs_sequential": (args.poses / batch_s) / (n / seq_s),
                    "sequential_steps_agree": bool(np.array_equal(seq_steps, res.steps[:n]))})
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    rc = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # Skip interpreter teardown: on the H100, with MJX programs loaded, the process sat for over
    # 40 s after writing its results before exiting.
    os._exit(rc)

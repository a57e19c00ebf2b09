"""What Evaluate by physics buys over the analytic standing set, over many random start poses.

    python scripts/physics_evaluate.py [--object drill] [--poses 2000] [--samples 8] [--threshold 0.9]
                                       [--slip-deg 5] [--chunk 1] [--max-steps 3] [--per-call 1,2,0]
                                       [--no-score] [--json OUT]

Start poses are physical (``--starts``): resting poses of S at random yaws (``rest``, the default)
or drops settled by MuJoCo (``drops``), at random positions in the arm's workspace; ``uniform``
rotations lowered onto the table unsettled are the stress test (``experiments.sweep.arbitrary_starts``,
the sampler the sweep uses).
Both runs go through :func:`jaxreorient.evaluation.evaluate_poses` (Algorithm 1 iterated on its
own predicted outcome, max ``--max-steps`` re-grasps), in one process:

(a) analytic Evaluate (the paper's check of S); each first plan's placement is then scored by the
    same physics (K rollouts with the same release noise, fresh samples), which says how often
    the analytic S accepts a placement that physics rejects;
(b) Evaluate by physics (``PlannerConfig(physics=PhysicsEvaluate(...))``): each pose's kinematically
    feasible candidates rolled out in trial order until one passes (the compacted search of
    ``evaluate_poses``; the same choice as rolling out all of them), once per value of
    ``--per-call`` (``PhysicsEvaluate.candidates_per_call``: a pose's candidates per call of the
    backend; 0 all feasible ones at once; 1 the default).

It prints, per mode, the first-plan rate, the success rate (the predicted outcome chain reaching
the nominal), the success rate with the first placement confirmed by physics, poses per second
(planning alone, after a compile; the scoring of first placements runs apart) and the ratio of the
two runs' times, and per run the time and calls of the rollouts (``physics``) and of the IK rounds
(``jaxreorient.evaluation.evaluate.profile_stages``), and per rollout call (``rollout_calls`` in the
JSON) the placements, the samples simulated, the steps its last moving sample ran, the backend's
batch sizes, the samples MJX handed to MuJoCo C and the wall time; with ``--json`` it writes them with the command, the
platform, the device and the CPU model and flags.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="drill")
    ap.add_argument("--poses", type=int, default=2000)
    ap.add_argument("--samples", type=int, default=8, help="K rollouts per candidate (and per scored placement)")
    ap.add_argument("--threshold", type=float, default=0.9, help="share of the K rollouts that must stand")
    ap.add_argument("--slip-deg", type=float, default=5.0, help="std of the release slip about the handle, degrees")
    ap.add_argument("--chunk", type=int, default=None, help="poses per compiled call (default: the evaluator's)")
    ap.add_argument("--max-steps", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--starts", choices=("rest", "drops", "uniform"), default="rest",
                    help="start poses: resting poses of S at random yaws, settled drops, or the uniform stress test")
    ap.add_argument("--backend", choices=["auto", "mjx", "mujoco"], default="auto")
    ap.add_argument("--per-call", default="1",
                    help="comma-separated candidates per call of the physics to time, e.g. 1,2,0 (0: all feasible "
                         "at once; 1: PhysicsEvaluate's default)")
    ap.add_argument("--no-score", action="store_true",
                    help="skip the run that scores each first placement by physics (timing only)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.poses < 1 or args.samples < 1 or not 0 <= args.threshold <= 1 or args.max_steps < 1:
        ap.error("--poses, --samples and --max-steps must be >= 1, --threshold in [0, 1]")
    try:
        per_calls = [int(v) for v in args.per_call.split(",")]
    except ValueError:
        ap.error(f"--per-call must be comma-separated integers >= 0, got {args.per_call!r}")
    if min(per_calls) < 0 or len(set(per_calls)) != len(per_calls):
        ap.error(f"--per-call must be distinct integers >= 0, got {args.per_call!r}")
    if sys.platform.startswith("linux"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    import dataclasses

    import jax
    import numpy as np

    from experiments.options import planner_config
    from experiments.sweep import arbitrary_starts
    from experiments.machine import machine_info
    from jaxreorient import enable_compilation_cache
    from jaxreorient.evaluation import StabilityCheck, evaluate_poses
    from jaxreorient.evaluation.evaluate import profile_stages
    from sim.arm import PANDA_HOME, default_arm
    from sim.objects import make_object
    from sim.stability_model import STABILITY_BODY, stability_mjcf

    enable_compilation_cache()
    spec = make_object(args.object).spec
    rng = np.random.default_rng(args.seed)
    r, bearing = rng.uniform(0.35, 0.70, args.poses), rng.uniform(-1.0, 1.0, args.poses)
    T = arbitrary_starts(args.object, args.poses, args.seed, args.starts,
                         xy=np.stack([r * np.cos(bearing), r * np.sin(bearing)], axis=1), progress=True)
    arm = default_arm()
    physics_cfg = planner_config(args.object, "physics", args.samples, args.threshold, slip_deg=args.slip_deg)
    backend = None if args.backend == "auto" else args.backend
    physics_cfg = dataclasses.replace(physics_cfg, physics=dataclasses.replace(physics_cfg.physics, backend=backend))
    analytic_cfg = dataclasses.replace(physics_cfg, physics=None)
    stab = physics_cfg.physics.stability_config(spec.standing_tol_rad)
    check = StabilityCheck(model_xml=stability_mjcf(args.object), config=stab, backend=backend, body=STABILITY_BODY)
    key = jax.random.key(args.seed)
    kw = dict(max_steps=args.max_steps, chunk_size=args.chunk, q_start=PANDA_HOME)

    out = {"command": "python scripts/physics_evaluate.py " + " ".join(sys.argv[1:]), "object": args.object,
           "starts": args.starts, "poses": args.poses, "samples": args.samples, "threshold": args.threshold, "slip_deg": args.slip_deg,
           "max_steps": args.max_steps, **machine_info()}
    runs = {}
    modes = [("analytic", analytic_cfg)] + [
        ("physics" if k == 1 else f"physics_per_call_{k}",
         dataclasses.replace(physics_cfg, physics=dataclasses.replace(physics_cfg.physics, candidates_per_call=k)))
        for k in per_calls]
    # Every stability.score call of the timed runs, wrapped where the planner looks it up: its
    # placements, the samples it simulated, the steps its last moving sample ran (the steps in
    # sequence that a batched backend pays for), its batch sizes, the samples MJX handed to C
    # (StabilityConfig.mjx_tail_to_c) and its wall time.
    from jaxreorient import stability as stability_module

    score = stability_module.score
    trace: list[dict] | None = None

    def traced_score(*a, **k):
        t0 = time.perf_counter()
        res = score(*a, **k)
        if trace is not None:
            trace.append({"placements": int(res.fraction.shape[0]), "samples_simulated": res.n_samples_simulated,
                          "steps_run": res.steps_run, "batch_sizes": list(res.batch_sizes),
                          "samples_finished_on_c": res.n_samples_finished_on_c,
                          "s": time.perf_counter() - t0})
        return res

    stability_module.score = traced_score
    for mode, cfg in modes:
        # Compiles every shape the timed run meets: its chunks and the compacted search's rounds (one
        # pose compiled none of the chunk's programs, whose compile then fell in the timed run).
        t0 = time.perf_counter()
        evaluate_poses(arm, spec, T, cfg, key, **kw)
        print(f"{mode}: warm-up (compiles) {time.perf_counter() - t0:.1f} s", flush=True)
        trace = []
        with profile_stages() as st:
            t0 = time.perf_counter()
            evaluate_poses(arm, spec, T, cfg, key, **kw)  # timed: planning alone
            seconds = time.perf_counter() - t0
        rollouts, trace = trace, None
        stages = {name: {"s": st.seconds[name], "calls": st.calls[name], "lanes": st.lanes[name]} for name in st.seconds}
        if rollouts:
            stages["physics"]["rollout_calls"] = rollouts
            steps = [c["steps_run"] for c in rollouts]
            print(f"{mode}: {len(rollouts)} rollout calls, {sum(c['samples_simulated'] for c in rollouts)} samples "
                  f"simulated, steps of the last sample per call: median {np.median(steps):.0f}, max {max(steps)} "
                  f"(of {stab.steps}), {sum(steps)} in sequence", flush=True)
        print(f"{mode}: timed run {seconds:.2f} s; " + ", ".join(
            f"{name} {v['s']:.2f} s in {v['calls']} calls ({v['lanes']} lanes)" for name, v in stages.items()), flush=True)
        if args.no_score:
            runs[mode] = {"seconds": seconds, "poses_per_second": args.poses / seconds, "stages": stages}
            continue
        # Again with each first placement scored by physics (fresh samples): what physics says of it.
        res = evaluate_poses(arm, spec, T, cfg, key, stability=check, **kw)
        found = res.found
        stood = found & (res.stable_fraction >= args.threshold)
        runs[mode] = {
            "seconds": seconds, "poses_per_second": args.poses / seconds, "stages": stages,
            "first_plan_rate": float(found.mean()), "success_rate": float(res.success.mean()),
            "first_placement_rejected_by_physics": float((found & ~stood).sum() / max(found.sum(), 1)),
            "success_rate_first_placement_confirmed": float((res.success & (stood | ~found)).mean()),
            "mean_steps_success": float(res.steps[res.success].mean()) if res.success.any() else None,
        }
        print(f"{mode:>8}: {seconds:7.1f} s ({args.poses / seconds:7.1f} poses/s); first plan "
              f"{100 * found.mean():.1f}%; success {100 * res.success.mean():.1f}%; first placement rejected by "
              f"physics {100 * runs[mode]['first_placement_rejected_by_physics']:.1f}% of the plans; success with "
              f"it confirmed {100 * runs[mode]['success_rate_first_placement_confirmed']:.1f}%")
    out["runs"] = runs
    physics_modes = [m for m, _ in modes[1:]]
    # The first physics run's ratio under the key earlier JSONs have; every run's in the other.
    out["physics_over_analytic_time"] = runs[physics_modes[0]]["seconds"] / runs["analytic"]["seconds"]
    out["physics_over_analytic_time_by_run"] = {m: runs[m]["seconds"] / runs["analytic"]["seconds"] for m in physics_modes}
    for m, ratio in out["physics_over_analytic_time_by_run"].items():
        print(f"{m} / analytic time: {ratio:.2f}x on {out['device']} "
              f"({out['cpu_model']}, AVX-512: {out['avx512f']})")
    if args.json:
        from experiments.files import write_json

        write_json(args.json, out)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    rc = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # Skip interpreter teardown, as bench_evaluate.py does (with MJX programs loaded it hung on the H100).
    os._exit(rc)

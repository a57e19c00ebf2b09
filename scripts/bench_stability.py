"""Benchmark: placements scored per second by ``jaxreorient.stability.score``, MJX vs MuJoCo C.

Both backends score the same placements with the same release samples, side by side in one
process: MJX on JAX's default device (a GPU where there is one) and MuJoCo C ``rollout`` on all
CPU cores. The placement set is mixed like a planner's candidates: a quarter resting on a face
of S as predicted, a quarter resting in another condition than predicted (what the analytic
pre-filter can decide), half tilted at random by up to 60 degrees from a resting pose.

    python scripts/bench_stability.py --placements 32768 --samples 4 --json out/bench_stability.json

Prints placements/s of each backend, their ratio (MJX / C) and the label agreement; with
``--mjx-tail 0,256`` MJX runs once per ``StabilityConfig.mjx_tail_to_c`` value (0: MJX to the end),
each with its ratio to C and the samples it handed to C. With
``--plain`` it also times the plain peer the issue names: MuJoCo C ``rollout`` of every sample for
all T steps in one call (no pre-filter, no early stop), on all cores, and prints MJX's ratio to it. On a machine
without OpenCV (which ``sim`` needs for textures), export the model and spec first with
``--export-inputs DIR`` and pass ``--inputs DIR`` there: then only ``jaxreorient`` is imported.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

from jaxreorient import stability  # noqa: E402
from jaxreorient.stability.c_backend import rollout_states  # noqa: E402
from jaxreorient.stability.release import label_states, release_states  # noqa: E402
from jaxreorient.geometry import exp_so3_np  # noqa: E402
from jaxreorient import enable_compilation_cache  # noqa: E402
from jaxreorient.spec import ObjectSpec  # noqa: E402

BODY = "object"  # sim.stability_model.STABILITY_BODY (not imported: see --inputs)


def load_inputs(name: str, inputs: str | None) -> tuple[str, ObjectSpec]:
    """The stability MJCF and the ObjectSpec of ``name``: from ``sim``, or files exported to ``inputs``."""
    if inputs is None:
        from sim.objects import make_object
        from sim.stability_model import stability_mjcf

        return stability_mjcf(name), make_object(name).spec
    with open(os.path.join(inputs, f"{name}.xml")) as f:
        xml = f.read()
    with open(os.path.join(inputs, f"{name}.spec.json")) as f:
        spec = ObjectSpec.from_json(f.read())
    return xml, spec


def mixed_placements(spec: ObjectSpec, n: int, seed: int) -> stability.Placements:
    """``n`` placements of the object: resting as predicted, resting otherwise, random tilts."""
    rng = np.random.default_rng(seed)
    M = len(spec.standing_names)
    T = np.zeros((n, 4, 4))
    cond = rng.integers(0, M, n)
    corners = spec.bbox_corners_obj()
    for i in range(n):
        yaw = rng.uniform(-np.pi, np.pi)
        kind = i % 4
        if kind == 0:
            T[i] = spec.resting_pose(cond[i], yaw=yaw)
        elif kind == 1:
            T[i] = spec.resting_pose((cond[i] + 1) % M, yaw=yaw)
        else:
            axis = np.r_[rng.normal(size=2), 0.0]
            tilt = exp_so3_np(axis / np.linalg.norm(axis) * np.deg2rad(rng.uniform(0, 60)))
            R = tilt @ spec.resting_rotation(cond[i], yaw=yaw)
            T[i] = np.eye(4)
            T[i, :3, :3] = R
            T[i, :2, 3] = spec.T_world_obj_nominal[:2, 3]
            T[i, 2, 3] = -(corners @ R.T)[:, 2].min()
    return stability.Placements.from_spec(spec, T, cond)


def plain_rollout(xml: str, placements: stability.Placements, config: stability.StabilityConfig, seed: int = 0):
    """The plain peer: the same release samples as :func:`stability.score`, every one rolled for all
    T steps by MuJoCo C ``rollout`` on all cores (in chunks, so that the trajectories fit in memory;
    nothing pre-filtered, nothing stopped early), then labelled by the same rule (at rest over the
    last chunk, expected axis within the tolerance of vertical). Returns labels (B, K) and seconds."""
    import jax.numpy as jnp
    import mujoco
    from mujoco import rollout

    r = release_states(xml, placements, seed, config, BODY)
    B, K = r.T.shape[0], config.samples
    state, qpos_sl, qvel_sl = rollout_states(r.m, r.qpos.reshape(-1, 7), r.qvel.reshape(-1, 6))
    nthread = config.threads or os.cpu_count() or 1
    datas = [mujoco.MjData(r.m) for _ in range(nthread)]
    t0 = time.perf_counter()
    with rollout.Rollout(nthread=nthread) as pool:
        for _ in range(config.steps // config.chunk_steps):
            traj, _ = pool.rollout(r.m, datas, state, nstep=config.chunk_steps)
            state = traj[:, -1]
    seconds = time.perf_counter() - t0
    vel = traj[:, :, qvel_sl]
    with np.errstate(invalid="ignore", over="ignore"):
        rest = ((np.linalg.norm(vel[:, :, :3], axis=2).max(axis=1) < config.rest_lin_vel_mps)
                & (np.linalg.norm(vel[:, :, 3:], axis=2).max(axis=1) < config.rest_ang_vel_radps))
    stable, _, _ = label_states(jnp.asarray(state[:, qpos_sl].reshape(B, K, 7)), jnp.asarray(rest.reshape(B, K)),
                                jnp.asarray(r.cond), jnp.asarray(r.axes), config.standing_tol_rad)
    return np.asarray(stable), seconds


def time_backend(xml, placements, config, backend, repeats):
    """Best wall time (s) of ``repeats`` calls after one warm-up call (which compiles MJX)."""
    t0 = time.perf_counter()
    res = stability.score(xml, placements, 0, config, backend, body=BODY)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = stability.score(xml, placements, 0, config, backend, body=BODY)
        times.append(time.perf_counter() - t0)
    return res, first, min(times)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="juice_box", help="one of sim.objects.OBJECT_NAMES")
    ap.add_argument("--placements", type=int, default=32768)
    ap.add_argument("--samples", type=int, default=4, help="K release samples per placement")
    ap.add_argument("--steps", type=int, default=500, help="T, the most steps per sample")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="C rollout threads (default: all cores)")
    ap.add_argument("--no-prefilter", action="store_true")
    ap.add_argument("--no-energy-stop", action="store_true", help="roll samples until at rest (or T)")
    ap.add_argument("--plain", action="store_true", help="also time the plain C rollout of every sample for T steps")
    ap.add_argument("--mjx-tail", default=None,
                    help="comma-separated StabilityConfig.mjx_tail_to_c values to time MJX with, e.g. 0,256 (rows "
                         "mjx_tail0, mjx_tail256; default: only the config's default, row mjx)")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--inputs", default=None, help="read <object>.xml and <object>.spec.json from here, not sim")
    ap.add_argument("--export-inputs", default=None, help="write those two files here and exit")
    args = ap.parse_args(argv)
    enable_compilation_cache()

    xml, spec = load_inputs(args.object, args.inputs)
    if args.export_inputs:
        os.makedirs(args.export_inputs, exist_ok=True)
        with open(os.path.join(args.export_inputs, f"{args.object}.xml"), "w") as f:
            f.write(xml)
        with open(os.path.join(args.export_inputs, f"{args.object}.spec.json"), "w") as f:
            f.write(spec.to_json())
        return {}
    placements = mixed_placements(spec, args.placements, seed=0)
    config = stability.StabilityConfig(samples=args.samples, steps=args.steps, threads=args.threads,
                                       prefilter=not args.no_prefilter, energy_stop=not args.no_energy_stop)
    tails = None
    if args.mjx_tail is not None:
        try:
            tails = [int(v) for v in args.mjx_tail.split(",")]
        except ValueError:
            ap.error(f"--mjx-tail must be comma-separated integers >= 0, got {args.mjx_tail!r}")
        if min(tails) < 0:
            ap.error(f"--mjx-tail must be comma-separated integers >= 0, got {args.mjx_tail!r}")
    runs = [("mujoco", "mujoco", config)] + (
        [("mjx", "mjx", config)] if tails is None else
        [(f"mjx_tail{t}", "mjx", dataclasses.replace(config, mjx_tail_to_c=t)) for t in tails])
    rows = {}
    for row, backend, cfg in runs:
        res, first, best = time_backend(xml, placements, cfg, backend, args.repeats)
        rows[row] = dict(
            seconds=best, first_call_seconds=first, placements_per_s=args.placements / best,
            steps_run=res.steps_run, samples_simulated=res.n_samples_simulated,
            placements_decided_analytically=res.n_decided_analytically, mean_fraction=float(res.fraction.mean()),
            mjx_tail_to_c=cfg.mjx_tail_to_c if backend == "mjx" else None,
            samples_finished_on_c=res.n_samples_finished_on_c, batch_sizes=list(res.batch_sizes),
            device=str(jax.devices()[0]) if backend == "mjx" else f"{platform.processor() or 'cpu'} x "
                                                                   f"{args.threads or os.cpu_count()} threads",
        )
        rows[row]["_stable"] = res.stable
        print(f"{row:12s} {rows[row]['placements_per_s']:12.1f} placements/s  ({best:.3f} s best of "
              f"{args.repeats}; first call {first:.2f} s; {res.n_samples_simulated} samples simulated, "
              f"{res.n_decided_analytically} placements decided analytically, steps run {res.steps_run}, "
              f"{res.n_samples_finished_on_c} samples finished on C)", flush=True)
    stable = {k: v.pop("_stable") for k, v in rows.items()}
    mjx_rows = [r for r, b, _ in runs if b == "mjx"]
    ratio_by_row = {r: rows[r]["placements_per_s"] / rows["mujoco"]["placements_per_s"] for r in mjx_rows}
    agree_by_row = {r: float((stable["mujoco"] == stable[r]).mean()) for r in mjx_rows}
    for r in mjx_rows:
        print(f"ratio {r} / C: {ratio_by_row[r]:.2f}x   label agreement: {100 * agree_by_row[r]:.2f}%   "
              f"(jax {jax.__version__} on {jax.default_backend()}, {os.cpu_count()} CPU cores)")
    out = dict(
        object=args.object, placements=args.placements, samples=args.samples, steps=args.steps,
        prefilter=not args.no_prefilter, energy_stop=not args.no_energy_stop, cpu_count=os.cpu_count(),
        jax_backend=jax.default_backend(), jax_version=jax.__version__, ratio_mjx_over_c=ratio_by_row[mjx_rows[0]],
        label_agreement=agree_by_row[mjx_rows[0]], backends=rows,
        ratio_over_c_by_row=ratio_by_row, label_agreement_by_row=agree_by_row,
    )
    if args.plain:
        stable["mujoco_plain"], sec = plain_rollout(xml, placements, config)
        rows["mujoco_plain"] = dict(seconds=sec, placements_per_s=args.placements / sec, steps_run=args.steps,
                                    samples_simulated=args.placements * args.samples,
                                    device=rows["mujoco"]["device"])
        print(f"plain C {rows['mujoco_plain']['placements_per_s']:12.1f} placements/s  ({sec:.3f} s, every sample "
              f"{args.steps} steps)")
        ratio_plain = rows[mjx_rows[0]]["placements_per_s"] / rows["mujoco_plain"]["placements_per_s"]
        agree_plain = float((stable["mujoco_plain"] == stable[mjx_rows[0]]).mean())
        print(f"ratio MJX / plain C rollout: {ratio_plain:.2f}x   label agreement with it: {100 * agree_plain:.2f}% "
              f"(it labels samples still moving at T unstable)")
        out |= dict(ratio_mjx_over_plain_c=ratio_plain, label_agreement_plain=agree_plain)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return out


if __name__ == "__main__":
    main()

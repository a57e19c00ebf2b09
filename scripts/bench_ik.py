"""Inverse kinematics speed and success: ours beside pytorch-kinematics, in one process.

    python scripts/bench_ik.py [--device auto|cpu|gpu] [--batches 1,100,1000,10000] [--repeats 5]
                               [--budget-s 20] [--json OUT]

Both solvers get the same arm (the default Panda, ``sim.arm.arm_mjcf()``, parsed from the same MJCF
by each library), the same targets (MuJoCo FK of random in-limit configurations), float32, and the
same success criterion, checked by MuJoCo C in float64 on the one q each returns per target:
position error <= 1 mm, rotation error <= 0.5 deg, every joint inside its limits (to 1e-6, float32
rounding). Ours: ``Arm.ik`` with ``IKConfig(num_seeds, max_iters)``. Theirs: ``PseudoInverseIK``
with ``num_retries`` seeds, ``max_iterations``, early stopping once any retry converged, joint limits
enforced (its defaults otherwise); per target the first converged retry, else the one of least error.
Times are the median of up to ``--repeats`` calls (fewer once ``--budget-s`` is spent), after a
warm-up call (ours: the compile, reported as "first call").
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from experiments.machine import cpu_info  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", choices=["auto", "cpu", "gpu"], default="auto",
                    help="auto: the GPU when JAX and PyTorch both see one, else the CPU")
    ap.add_argument("--batches", default="1,100,1000,10000")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--budget-s", type=float, default=20.0, help="stop repeating a case once this much time is spent")
    ap.add_argument("--seeds", type=int, default=None, help="our num_seeds (default: IKConfig's)")
    ap.add_argument("--iters", type=int, default=None, help="our max_iters (default: IKConfig's)")
    ap.add_argument("--pk-retries", type=int, default=16)
    ap.add_argument("--pk-iters", type=int, default=50)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: all cores)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.device == "cpu":
        os.environ["JAX_PLATFORMS"] = "cpu"

    import dataclasses

    import jax
    import mujoco
    import pytorch_kinematics as pk
    import pytorch_kinematics.mjcf
    import torch

    from jaxreorient import enable_compilation_cache
    from jaxreorient.kinematics import Arm, IKConfig
    from sim import arm as sim_arm

    enable_compilation_cache()
    if args.threads:
        torch.set_num_threads(args.threads)
    gpu = args.device != "cpu" and jax.default_backend() == "gpu" and torch.cuda.is_available()
    if args.device == "gpu" and not gpu:
        raise SystemExit("--device gpu: JAX or PyTorch sees no GPU")
    tdev = torch.device("cuda" if gpu else "cpu")
    batches = [int(b) for b in args.batches.split(",")]
    xml = sim_arm.arm_mjcf()
    limits = sim_arm.PANDA_LIMITS

    # ---- targets: MuJoCo FK of random in-limit configurations; the same evaluator for both
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    site = model.site(sim_arm.EE_SITE).id

    def fk_mujoco(q: np.ndarray) -> np.ndarray:
        T = np.tile(np.eye(4), (len(q), 1, 1))
        for i, qi in enumerate(q):
            data.qpos[:7] = qi
            mujoco.mj_kinematics(model, data)
            T[i, :3, :3] = data.site_xmat[site].reshape(3, 3)
            T[i, :3, 3] = data.site_xpos[site]
        return T

    def success(q: np.ndarray, T_target: np.ndarray) -> np.ndarray:
        q = np.asarray(q, np.float64)
        T = fk_mujoco(q)
        pos = np.linalg.norm(T[:, :3, 3] - T_target[:, :3, 3], axis=-1)
        cos = (np.einsum("nij,nij->n", T[:, :3, :3], T_target[:, :3, :3]) - 1.0) / 2.0
        rot = np.arccos(np.clip(cos, -1.0, 1.0))
        inside = np.all((q >= limits[:, 0] - 1e-6) & (q <= limits[:, 1] + 1e-6), axis=-1)
        return (pos <= 1e-3) & (rot <= np.deg2rad(0.5)) & inside

    rng = np.random.default_rng(0)
    T_pool = fk_mujoco(rng.uniform(limits[:, 0], limits[:, 1], size=(max(batches), 7)))

    def timed(fn, n_max):
        times, out = [], None
        spent = 0.0
        while len(times) < n_max and (not times or spent < args.budget_s):
            t0 = time.perf_counter()
            out = fn()
            times.append(time.perf_counter() - t0)
            spent += times[-1]
        return statistics.median(times), len(times), out

    # ---- ours
    arm = Arm.from_mjcf(xml, sim_arm.BASE_BODY, sim_arm.EE_SITE)
    config = IKConfig()
    config = dataclasses.replace(config, **{k: v for k, v in (("num_seeds", args.seeds), ("max_iters", args.iters))
                                            if v is not None})
    key = jax.random.key(0)

    # ---- theirs
    # pytorch-kinematics 0.10 looks MuJoCo's numpy-int joint types up in a dict keyed by MuJoCo
    # enums, which MuJoCo 4 no longer matches (KeyError): key the same mapping by numpy ints.
    pk.mjcf.JOINT_TYPE_MAP = {np.int32(int(k)): v for k, v in pk.mjcf.JOINT_TYPE_MAP.items()}
    chain = pk.build_serial_chain_from_mjcf(xml, sim_arm.EE_SITE, sim_arm.BASE_BODY).to(device=tdev)
    torch.manual_seed(0)
    pk_ik = pk.PseudoInverseIK(
        chain, pos_tolerance=1e-3, rot_tolerance=float(np.deg2rad(0.5)), num_retries=args.pk_retries,
        joint_limits=torch.tensor(limits, dtype=torch.float32, device=tdev), max_iterations=args.pk_iters,
        early_stopping_any_converged=True,
    )

    def pk_solve(T_t):
        sol = pk_ik.solve(pk.Transform3d(matrix=T_t))
        err = sol.err_pos + sol.err_rot
        best = torch.where(sol.converged.any(1), sol.converged.float().argmax(1), err.argmin(1))
        q = sol.solutions[torch.arange(len(best), device=tdev), best]
        if gpu:
            torch.cuda.synchronize()
        return q

    device_name = torch.cuda.get_device_name(0) if gpu else cpu_info()["cpu_model"]
    out = {
        "device": "gpu" if gpu else "cpu", "device_name": device_name, "jax_device": str(jax.devices()[0]), **cpu_info(),
        "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
        "versions": {"jax": jax.__version__, "torch": torch.__version__, "mujoco": mujoco.__version__,
                     "python": platform.python_version()},
        "ours": {"num_seeds": config.num_seeds, "max_iters": config.max_iters, "dtype": str(arm.q_limits.dtype)},
        "pk": {"num_retries": args.pk_retries, "max_iterations": args.pk_iters, "early_stopping_any_converged": True,
               "dtype": str(chain.dtype)},
        "command": " ".join(sys.argv),
        "results": [],
    }
    print(f"device: {out['device']} ({device_name}); jax {jax.__version__} on {out['jax_device']}, torch "
          f"{torch.__version__} ({out['torch_threads']} threads)")
    print(f"ours: num_seeds={config.num_seeds} max_iters={config.max_iters}; pytorch-kinematics: "
          f"num_retries={args.pk_retries} max_iterations={args.pk_iters}")
    header = (f"{'batch':>6} | {'ours ms':>9} {'ok %':>7} {'first call s':>12} | {'pk ms':>10} {'ok %':>7} | "
              f"{'pk/ours':>7}")
    print(header)
    print("-" * len(header))
    pk_warm = False
    for B in batches:
        T_np = T_pool[:B]
        T_j = jax.device_put(T_np.astype(np.float32))
        t0 = time.perf_counter()
        jax.block_until_ready(arm.ik(T_j, key, config))  # compile
        first = time.perf_counter() - t0
        t_ours, n_ours, res = timed(lambda T=T_j: jax.block_until_ready(arm.ik(T, key, config)), args.repeats)
        ok_ours = success(np.asarray(res.q), T_np)

        T_t = torch.tensor(T_np, dtype=torch.float32, device=tdev)
        if not pk_warm or gpu:  # CUDA context / kernels; on the CPU warming once is enough
            pk_solve(T_t[: 1 if not gpu else B])
            pk_warm = True
        t_pk, n_pk, q_pk = timed(lambda T=T_t: pk_solve(T), args.repeats)
        ok_pk = success(q_pk.cpu().numpy(), T_np)
        row = {"batch": B, "ours_ms": 1e3 * t_ours, "ours_runs": n_ours, "ours_success": float(ok_ours.mean()),
               "ours_first_call_s": first, "ours_reported_ok": float(np.mean(np.asarray(res.ok))),
               "pk_ms": 1e3 * t_pk, "pk_runs": n_pk, "pk_success": float(ok_pk.mean()), "speedup": t_pk / t_ours}
        out["results"].append(row)
        print(f"{B:>6} | {row['ours_ms']:>9.2f} {100 * row['ours_success']:>7.2f} {first:>12.1f} | "
              f"{row['pk_ms']:>10.2f} {100 * row['pk_success']:>7.2f} | {row['speedup']:>6.1f}x", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()

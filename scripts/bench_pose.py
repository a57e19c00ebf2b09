"""Pose estimation speed, ours beside OpenCV and PoseLib in one process.

    python scripts/bench_pose.py [--object drill] [--size 1024] [--frames 10] [--batches 1,64,1024]
                                 [--ransac-batch 32] [--solvers epnp,p3p] [--stages] [--skip-frames]
                                 [--one-core] [--baseline] [--matchers] [--json OUT]

(a) Per frame on rendered images: ORB + matching + our jitted RANSAC-EPnP, against ORB + the same
    matching + ``cv2.solvePnPRansac`` (EPnP, 1000 iterations, 2.5 px, 0.95), both single-threaded.
    Stage times (ORB, matching, RANSAC) are medians over the frames. On each frame's
    correspondences, the RANSAC alone of each, interleaved (the order rotating per frame): ours
    (``EstimatorConfig().ransac``: RANSAC + refit through the estimator's own call,
    ``PoseEstimator._ransac``: numpy arrays into one jitted program, the result back; the key made
    beforehand), ours with the other minimal solver (``ours_epnp``
    or ``ours_p3p``), ``cv2.solvePnPRansac`` and PoseLib's ``estimate_absolute_pose`` (LO-RANSAC
    with its P3P and a final bundle adjustment; ``poselib_options``), each with its median
    rotation error against the true pose, and the hypotheses ours drew per frame; each is called
    ``--ransac-repeats`` times per frame in turns and the frame's time is the median of those.
    ``--matchers`` times the coarse-to-fine matchers alone: the JAX one with 32- and with 64-bit
    popcount words (``EstimatorConfig.match_word_bits``; whether their matches are the same, and
    which width the CPU gets by default) and OpenCV's. ``--baseline`` also times, in
    the same process on the same frames, the estimator as it was before the ROI crop, the JAX
    matcher, the second attempt and the LM refinement (``EstimatorConfig(matcher="opencv",
    roi="none", retry_min_inliers=0, ransac=RansacConfig())``). ``--one-core`` pins the process to one CPU core and every library to
    one thread (set before JAX starts).
(b) Batched RANSAC-EPnP over B sets of 500 synthetic correspondences (40% outliers, 1 px noise)
    in one call (for each ``RansacConfig.minimal_solver`` in ``--solvers`` and each
    ``RansacConfig.batch`` in ``--ransac-batch``, hypotheses per round), against
    ``cv2.solvePnPRansac`` on every set with ``SOLVEPNP_EPNP`` (the paper's) and ``SOLVEPNP_P3P``:
    a plain loop on one thread (timed on up to 64 sets, extrapolated), and the same calls spread
    over all CPU cores by a thread pool (OpenCV releases the GIL), timed on all B sets; ratios
    against each; PoseLib's ``estimate_absolute_pose`` in the same plain loop. Ours is also timed
    as one program (``single_program=True``), the hypothesis loop alone, and, with ``--stages``,
    every stage alone.
PoseLib gets the paper's settings as OpenCV does: 2.5 px (PoseLib takes the threshold in pixels
with a camera dict ``{"model": "PINHOLE", "params": [fx, fy, cx, cy]}``), at most 1000
iterations, success probability 0.95 (its own defaults: 1000 to 100,000 iterations at 0.9999).
It is skipped, and said so, where ``poselib`` is not installed (``pip install poselib``; in the
``test`` extra). The CPU's model and flags (AVX-512, AVX2) go into the JSON (``machine``).
Runs on whatever JAX's default device is (GPU when present).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np


def synthetic_sets(rng, B: int, N: int = 500, outliers: float = 0.4):
    from scipy.spatial.transform import Rotation

    K = np.array([[1400.0, 0, 511.5], [0, 1400.0, 511.5], [0, 0, 1]])
    R = Rotation.random(B, random_state=int(rng.integers(1 << 31))).as_matrix()
    t = np.stack([rng.uniform(-0.1, 0.1, B), rng.uniform(-0.1, 0.1, B), rng.uniform(0.7, 1.2, B)], axis=1)
    pts = rng.uniform(-0.1, 0.1, (B, N, 3))
    cam = np.einsum("bij,bnj->bni", R, pts) + t[:, None]
    px = cam[..., :2] / cam[..., 2:] * 1400.0 + 511.5 + rng.normal(0, 1.0, (B, N, 2))
    bad = rng.random((B, N)) < outliers
    px[bad] = rng.uniform(0, 1024, (int(bad.sum()), 2))
    return pts, px, K, R, t


POSELIB_RANSAC = {"max_reproj_error": 2.5, "max_iterations": 1000, "min_iterations": 0, "success_prob": 0.95}
"""PoseLib's RANSAC options: the paper's settings, as OpenCV gets them."""


def poselib_solver():
    """``solve(points_obj (N, 3), points_px (N, 2), K (3, 3)) -> R (3, 3) or None``, or None
    without PoseLib."""
    try:
        import poselib
    except ImportError:
        return None

    def solve(points_obj, points_px, K):
        camera = {"model": "PINHOLE", "width": int(2 * K[0, 2] + 1), "height": int(2 * K[1, 2] + 1),
                  "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]}
        pose, info = poselib.estimate_absolute_pose(np.asarray(points_px, np.float64),
                                                    np.asarray(points_obj, np.float64), camera, POSELIB_RANSAC, {})
        return np.asarray(pose.R) if info["num_inliers"] > 0 else None

    return solve


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default="drill")
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--yaw-step-deg", type=float, default=10.0)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--orb-features", type=int, default=None,
                    help="(a): OrbConfig.num_features of the estimator timed (default: EstimatorConfig()'s)")
    ap.add_argument("--batches", default="1,64,1024")
    ap.add_argument("--ransac-batch", default="32", help="RansacConfig.batch values to time (comma-separated)")
    ap.add_argument("--solvers", default="epnp,p3p", help="RansacConfig.minimal_solver values to time")
    ap.add_argument("--stages", action="store_true", help="(b): also time each stage of ransac_epnp alone")
    ap.add_argument("--skip-frames", action="store_true", help="only the batched part (b)")
    ap.add_argument("--one-core", action="store_true", help="pin to one CPU core, one thread per library")
    ap.add_argument("--baseline", action="store_true", help="also time the estimator's earlier configuration")
    ap.add_argument("--matchers", action="store_true",
                    help="(a): also time the coarse-to-fine matchers alone on each frame's descriptors, interleaved: "
                         "the JAX popcount program (matcher='jax') and FLANN LSH votes + OpenCV's BFMatcher "
                         "(matcher='opencv'), with whether their matches agree")
    ap.add_argument("--ransac-repeats", type=int, default=5,
                    help="(a): calls of each RANSAC per frame, in turns; the frame's time is their median")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.orb_features is not None and args.orb_features < 1:
        ap.error(f"--orb-features must be >= 1, got {args.orb_features}")
    if args.one_core:
        # Before JAX is imported: XLA reads its flags once.
        core = sorted(os.sched_getaffinity(0))[0]
        os.sched_setaffinity(0, {core})
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false"
                                   " intra_op_parallelism_threads=1").strip()
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = "1"

    import cv2
    import jax
    import jax.numpy as jnp

    from experiments.machine import machine_info
    from jaxreorient import enable_compilation_cache
    from jaxreorient.geometry import geodesic_angle
    from jaxreorient.perception.ransac import RansacConfig, ransac_epnp

    enable_compilation_cache()
    if args.one_core:
        cv2.setNumThreads(1)
    # The command line as run, the output file by name only (no path of the machine in the record).
    argv = [os.path.basename(a) if a == args.json else a for a in sys.argv[1:]]
    out = {"argv": argv, "device": str(jax.devices()[0]), "cv2_threads_default": cv2.getNumThreads(), "one_core": args.one_core,
           "cpu_affinity": sorted(os.sched_getaffinity(0)), "load_average_start": os.getloadavg(),
           "machine": machine_info(), "poselib_options": POSELIB_RANSAC,
           # Instruction sets the libraries were told to leave out (emulating a CPU without them):
           # XLA's --xla_cpu_max_isa and OpenCV's OPENCV_CPU_DISABLE; empty when none.
           "isa_limits": {k: os.environ.get(k, "") for k in ("XLA_FLAGS", "OPENCV_CPU_DISABLE")},
           # What OpenCV dispatches to: "?" marks a feature it was told to leave out (it warns of a
           # name it does not know, e.g. AVX512_SKX for AVX512-SKX, and ignores it).
           "opencv_cpu_features": cv2.getCPUFeaturesLine()}
    pl_solve = poselib_solver()
    if pl_solve is None:
        print("poselib is not installed (pip install poselib): PoseLib is skipped")
    else:
        import poselib

        out["poselib_version"] = poselib.__version__
    rng = np.random.default_rng(0)

    if not args.skip_frames:
        from jaxreorient.perception.estimator import EstimatorConfig, PoseEstimator
        from jaxreorient.perception.features import OrbConfig
        from experiments.common import get_database
        from sim.scene import CameraConfig
        from sim.world import SimWorld

        cam = CameraConfig(width=args.size, height=args.size)
        est_config = EstimatorConfig() if args.orb_features is None else EstimatorConfig(
            orb=OrbConfig(num_features=args.orb_features))
        db = get_database(args.object, cam, yaw_step_deg=args.yaw_step_deg)
        cv2.setNumThreads(1)
        with SimWorld(args.object, camera=cam) as world:
            frames = []
            for i in range(args.frames + 1):
                m = i % len(world.spec.standing_names)
                T = world.spec.resting_pose(m, yaw=float(rng.uniform(-np.pi, np.pi)))
                world.set_object_pose(T)
                f = world.render(depth=False, segmentation=False)
                frames.append((f, np.linalg.inv(f.T_world_cam) @ T))

        def run(est, with_opencv: bool):
            est.estimate(frames[0][0].rgb, frames[0][0].K)  # compile
            ours, theirs, err_ours, err_cv, stages = [], [], [], [], []
            for f, T_true in frames[1:]:
                t0 = time.perf_counter()
                r = est.estimate(f.rgb, f.K)
                ours.append(time.perf_counter() - t0)
                stages.append([r.timings_ms[k] for k in ("orb", "match", "ransac")])
                err_ours.append(np.degrees(float(geodesic_angle(r.R, T_true[:3, :3]))) if r.ok else np.nan)
                if not with_opencv:
                    continue
                # The same ORB + matching, then OpenCV's RANSAC-EPnP.
                t0 = time.perf_counter()
                px, obj, mask, *_ = est.correspondences(f.rgb)
                ok, rvec, tvec, _ = cv2.solvePnPRansac(obj[mask], px[mask], f.K, None, iterationsCount=1000,
                                                       reprojectionError=2.5, confidence=0.95, flags=cv2.SOLVEPNP_EPNP)
                theirs.append(time.perf_counter() - t0)
                err_cv.append(np.degrees(float(geodesic_angle(cv2.Rodrigues(rvec)[0], T_true[:3, :3]))) if ok else np.nan)
                ransac_alone(est, px, obj, mask, f.K, T_true, len(ours))
            res = {
                "ours_ms_median": 1e3 * float(np.median(ours)),
                "stage_ms_median": dict(zip(("orb", "match", "ransac"), np.median(stages, axis=0).round(3).tolist())),
                "ours_err_deg_median": float(np.nanmedian(err_ours)), "ours_err_deg_max": float(np.nanmax(err_ours)),
                "ours_failures": int(np.isnan(err_ours).sum()),
            }
            if with_opencv:
                res.update({"opencv_ms_median": 1e3 * float(np.median(theirs)),
                            "ratio_opencv_over_ours": float(np.median(theirs) / np.median(ours)),
                            "opencv_err_deg_median": float(np.nanmedian(err_cv))})
                alone = {}
                for name, (ts, es) in ransac_runs.items():
                    alone[name] = {"ms_median": 1e3 * float(np.median(ts)), "err_deg_median": float(np.nanmedian(es)),
                                   "err_deg_max": float(np.nanmax(es)), "failures": int(np.isnan(es).sum())}
                for name in alone:
                    alone[name]["ratio_over_ours"] = alone[name]["ms_median"] / alone["ours"]["ms_median"]
                alone["ours"]["minimal_solver"] = est.config.ransac.minimal_solver
                alone["ours_hypotheses"] = {k: [v[f] for f in sorted(v)] for k, v in hypotheses.items()}
                res["ransac_alone"] = alone
            return res

        ransac_runs: dict[str, tuple[list, list]] = {}
        hypotheses: dict[str, dict[int, int]] = {}  # ours: hypotheses drawn, by minimal solver and frame
        ransac_estimators: dict = {}  # RansacConfig -> a PoseEstimator with it (the same database)

        def ransac_alone(est, px, obj, mask, K, T_true, i):
            """Ours, OpenCV's and PoseLib's RANSAC on the same correspondences, in turns (the order
            rotates with the frame so none is always first after the frame's ORB)."""
            key = jax.random.split(jax.random.key(i), 1)  # made before the clock starts, as OpenCV's seed is
            frame = [{"obj": obj, "px": px, "mask": mask}]

            def ours(cfg):
                """The estimator's own RANSAC call (``PoseEstimator._ransac``: arrays in, one program, the
                result back on the host)."""
                if cfg not in ransac_estimators:
                    ransac_estimators[cfg] = PoseEstimator(est.database, dataclasses.replace(est.config, ransac=cfg))
                r = ransac_estimators[cfg]._ransac(frame, K, key)
                hypotheses.setdefault(cfg.minimal_solver, {})[i] = int(r.num_hypotheses[0])
                return np.asarray(r.R[0], np.float64) if bool(r.ok[0]) else None

            def opencv():
                ok, rvec, _, _ = cv2.solvePnPRansac(obj[mask], px[mask], K, None, iterationsCount=1000,
                                                    reprojectionError=2.5, confidence=0.95, flags=cv2.SOLVEPNP_EPNP)
                return cv2.Rodrigues(rvec)[0] if ok else None

            cfg = est.config.ransac
            other = "epnp" if cfg.minimal_solver == "p3p" else "p3p"
            cfg_other = dataclasses.replace(cfg, minimal_solver=other)
            solvers = {"ours": lambda: ours(cfg), f"ours_{other}": lambda: ours(cfg_other), "opencv": opencv}
            if pl_solve is not None:
                solvers["poselib"] = lambda: pl_solve(obj[mask], px[mask], K)
            if not ransac_runs:
                ours(cfg), ours(cfg_other)  # compile
                hypotheses.clear()
            names = list(solvers)
            per_frame = {name: [] for name in names}
            for rep in range(args.ransac_repeats):  # in turns: each call follows another library's
                j = i + rep
                for name in names[j % len(names):] + names[:j % len(names)]:
                    t0 = time.perf_counter()
                    R_est = solvers[name]()
                    per_frame[name].append(time.perf_counter() - t0)
            for name in names:
                ts, es = ransac_runs.setdefault(name, ([], []))
                ts.append(float(np.median(per_frame[name])))  # the same key or seed each time: the same pose
                es.append(np.degrees(float(geodesic_angle(R_est, T_true[:3, :3]))) if (R_est := solvers[name]()) is not None
                          else np.nan)

        est = PoseEstimator(db, est_config)
        out["per_frame"] = {"object": args.object, "size_px": args.size, "frames": args.frames,
                            "database_entries": len(db), "orb_features": est_config.orb.num_features,
                            "match_word_bits": est._word_bits, **run(est, True)}
        print("per frame:", out["per_frame"])
        if args.matchers:
            # The JAX matcher with each word width of its popcounts, and OpenCV's.
            ests = {"jax32": PoseEstimator(db, EstimatorConfig(match_word_bits=32)),
                    "jax64": PoseEstimator(db, EstimatorConfig(match_word_bits=64)),
                    "opencv": PoseEstimator(db, EstimatorConfig(matcher="opencv"))}
            times, agree, same_words = {k: [] for k in ests}, [], []
            for j, (f, _) in enumerate(frames):
                _, desc, _, _ = ests["jax32"]._detect(f.rgb)
                got = {}
                names = list(ests)
                for name in names[j % 3:] + names[:j % 3]:
                    ests[name]._match(desc)  # warm (compiles the JAX program once)
                    t0 = time.perf_counter()
                    got[name] = ests[name]._match(desc)
                    times[name].append(time.perf_counter() - t0)
                agree.append(len(np.intersect1d(got["jax32"][0], got["opencv"][0])) / max(1, len(got["jax32"][0])))
                same_words.append(all(np.array_equal(a, b) for a, b in zip(got["jax32"], got["jax64"])))
            auto = est._word_bits
            out["matchers"] = {**{f"{k}_ms_median": 1e3 * float(np.median(v)) for k, v in times.items()},
                               "jax_ms_median": 1e3 * float(np.median(times[f"jax{auto}"])),
                               "word_bits_chosen": auto,
                               "jax32_over_jax64": float(np.median(times["jax32"]) / np.median(times["jax64"])),
                               "words_same_matches": bool(all(same_words)),
                               "query_overlap_median": float(np.median(agree))}
            print("matchers:", out["matchers"])
        if args.baseline:
            before = EstimatorConfig(matcher="opencv", roi="none", retry_min_inliers=0, ransac=RansacConfig())
            out["per_frame_baseline_config"] = run(PoseEstimator(db, before), False)
            print("per frame, earlier configuration:", out["per_frame_baseline_config"])
        cv2.setNumThreads(-1)

    from concurrent.futures import ThreadPoolExecutor

    from jaxreorient.perception import ransac as ransac_mod

    cv_flags = {"epnp": cv2.SOLVEPNP_EPNP, "p3p": cv2.SOLVEPNP_P3P}

    def cv_solve(points_obj, points_px, K, flag):
        """``cv2.solvePnPRansac`` with the paper's settings on one set -> R (3, 3)."""
        _, rvec, _, _ = cv2.solvePnPRansac(points_obj, points_px, K, None, iterationsCount=1000,
                                           reprojectionError=2.5, confidence=0.95, flags=flag)
        return cv2.Rodrigues(rvec)[0]

    def consensus_only(args_j, keys, cfg):
        """The hypothesis loop alone (no final fits), as ransac_epnp runs it."""
        P, uv, K = args_j
        return ransac_mod.consensus_batch(
            P, uv, K, keys, jnp.ones(P.shape[:2], bool), cfg.inlier_px, cfg.confidence, cfg.min_correspondences,
            max_iters=cfg.max_iters, minimal_solver=cfg.minimal_solver, sample_size=cfg.samples, batch=cfg.batch)

    def stage_times(args_j, keys, cfg):
        """Seconds per stage of ``ransac_epnp`` (the steps of ``ransac._ransac_flat``, each timed to
        completion): the hypothesis loop, the EPnP fit on its inliers, each re-fit, the status."""
        P, uv, K = args_j
        epnp_mod = sys.modules["jaxreorient.perception.epnp"]
        t = {}
        t["consensus"], c = timed(lambda: consensus_only(args_j, keys, cfg))
        w = c.best_inliers.astype(P.dtype)
        t["fit"], (R1, t1, _) = timed(lambda: epnp_mod.epnp_batch(c.P, c.uv, K, w))
        for i in range(cfg.refits):
            t[f"rescore_{i}"], w = timed(lambda: ransac_mod.rescore_batch(c.P, c.uv, K, c.valid, R1, t1,
                                                                           cfg.inlier_px))
            t[f"refit_{i}"], (R1, t1, _) = timed(lambda: epnp_mod.epnp_batch(c.P, c.uv, K, w.astype(P.dtype)))
        t["finalize"], _ = timed(lambda: ransac_mod.finalize_batch(c, R1, t1, cfg.inlier_px, cfg.min_correspondences))
        return t

    def timed(fn, repeats=3):
        jax.block_until_ready(fn())  # compile
        best, res = np.inf, None
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = jax.block_until_ready(fn())
            best = min(best, time.perf_counter() - t0)
        return best, res

    n_workers = len(os.sched_getaffinity(0))
    pool = ThreadPoolExecutor(n_workers)
    solvers = args.solvers.split(",")
    out["batched"] = []
    for B in (int(b) for b in args.batches.split(",")):
        pts, px, K, R, t = synthetic_sets(rng, B)
        keys = jax.random.split(jax.random.key(1), B)
        args_j = (jnp.asarray(pts, jnp.float32), jnp.asarray(px, jnp.float32), jnp.asarray(K, jnp.float32))
        row = {"B": B, "opencv_pool_threads": n_workers, "opencv": {}, "ours": {}}
        for name, flag in cv_flags.items():
            n_cv = min(B, 64)
            t0 = time.perf_counter()
            [cv_solve(pts[b], px[b], K, flag) for b in range(n_cv)]
            t_loop = (time.perf_counter() - t0) * B / n_cv  # extrapolated from n_cv calls
            t0 = time.perf_counter()
            cv_R_all = list(pool.map(cv_solve, pts, px, [K] * B, [flag] * B))
            t_pool = time.perf_counter() - t0
            e_cv = np.degrees(np.asarray(geodesic_angle(np.stack(cv_R_all), R)))
            row["opencv"][name] = {"loop_s": t_loop, "loop_calls_timed": n_cv, "pool_s": t_pool,
                                   "err_deg_median": float(np.median(e_cv))}
        if pl_solve is not None:
            n_pl = min(B, 64)
            t0 = time.perf_counter()
            pl_R = [pl_solve(pts[b], px[b], K) for b in range(n_pl)]
            t_pl = (time.perf_counter() - t0) * B / n_pl
            e_pl = [np.degrees(float(geodesic_angle(r, R[b]))) if r is not None else np.nan for b, r in enumerate(pl_R)]
            row["poselib"] = {"loop_s": t_pl, "loop_calls_timed": n_pl, "err_deg_median": float(np.nanmedian(e_pl)),
                              "failures": int(np.isnan(e_pl).sum())}
        for solver in solvers:
            by_batch = {}
            for hb in (int(x) for x in args.ransac_batch.split(",")):
                cfg = RansacConfig(batch=hb, minimal_solver=solver)
                by_batch[hb] = timed(lambda: ransac_epnp(*args_j, keys, cfg))
            best_hb = min(by_batch, key=lambda k: by_batch[k][0])
            t_ours, res = by_batch[best_hb]
            cfg = RansacConfig(batch=best_hb, minimal_solver=solver)
            t_consensus, _ = timed(lambda: consensus_only(args_j, keys, cfg))
            t_single, _ = timed(lambda: ransac_epnp(*args_j, keys, cfg, single_program=True))
            stages = stage_times(args_j, keys, cfg) if args.stages else None
            e_ours = np.degrees(np.asarray(geodesic_angle(np.asarray(res.R, np.float64), R)))
            row["ours"][solver] = {
                "s": t_ours, "ransac_batch": best_hb, "s_by_ransac_batch": {str(k): v[0] for k, v in by_batch.items()},
                "consensus_s": t_consensus, "single_program_s": t_single, "stages_s": stages,
                "err_deg_median": float(np.median(e_ours)),
                "hypotheses_mean": float(np.mean(res.num_hypotheses)), "hypotheses_max": int(np.max(res.num_hypotheses)),
                "ratio_opencv_loop": {k: v["loop_s"] / t_ours for k, v in row["opencv"].items()},
                "ratio_opencv_pool": {k: v["pool_s"] / t_ours for k, v in row["opencv"].items()},
                "ratio_poselib_loop": row["poselib"]["loop_s"] / t_ours if "poselib" in row else None}
        out["batched"].append(row)
        print(json.dumps(row))
    out["load_average_end"] = os.getloadavg()
    print(json.dumps(out, indent=1))
    if args.json:
        from experiments.files import write_json

        write_json(args.json, out)


if __name__ == "__main__":
    main()

"""The single-frame RANSAC path (one problem, unbatched, early termination) against OpenCV's
``solvePnPRansac``, and its stopping rule: it ends early on an easy set, runs to ``max_iters`` on a
hard one, honours ``confidence``, and gives the batched path's result for the same key.

Run by ``tests/test_ransac_single_frame.py`` in a process of its own (see there why).

float32, as users run; small sets of N = 120 correspondences and one configuration (the pose
estimator's) per minimal solver, so the tests share three compiled programs and each case runs in
milliseconds."""

from __future__ import annotations

import dataclasses

import cv2
import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxreorient.perception import RansacConfig, ransac_epnp
from jaxreorient.perception.estimator import EstimatorConfig

K = np.array([[800.0, 0.0, 319.5], [0.0, 800.0, 239.5], [0.0, 0.0, 1.0]])
IMAGE = (640, 480)


def scene(seed: int, n: int, outlier_frac: float, noise_px: float = 0.5):
    """``n`` points in a 0.2 m box at 0.6-0.9 m, seen by ``K``; a fraction ``outlier_frac`` of
    them (exactly) moved to uniform pixels at least 20 px from their true projection."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(0.6, 0.9)])
    P = rng.uniform(-0.1, 0.1, (n, 3))
    X = P @ R.T + t
    uv_true = X[:, :2] / X[:, 2:] * 800.0 + [319.5, 239.5]
    uv = uv_true + rng.normal(0.0, noise_px, (n, 2))
    outlier = np.zeros(n, bool)
    outlier[rng.choice(n, int(round(outlier_frac * n)), replace=False)] = True
    for i in np.flatnonzero(outlier):
        while True:
            p = rng.uniform([0, 0], IMAGE)
            if np.linalg.norm(p - uv_true[i]) > 20.0:
                uv[i] = p
                break
    return P, uv, R, t, ~outlier


def rot_err_deg(R_a, R_b) -> float:
    c = (np.trace(np.asarray(R_a, np.float64).T @ np.asarray(R_b, np.float64)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def ours(P, uv, key, cfg):
    """One problem through the single-frame program (B = 1, unbatched)."""
    return ransac_epnp(P.astype(np.float32), uv.astype(np.float32), K.astype(np.float32), key, cfg,
                       single_program=True)


N = 120


def config(solver: str = "p3p", **kw) -> RansacConfig:
    """The pose estimator's RANSAC (``EstimatorConfig().ransac``: P3P hypotheses, LM from the best
    one and again on the re-scored inliers), or with EPnP hypotheses and EPnP on the consensus set
    (then LM); ``kw``: traced fields only (they do not recompile)."""
    if solver == "p3p":
        return dataclasses.replace(EstimatorConfig().ransac, **kw)
    return RansacConfig(refits=0, refine=True, refine_iters=5, minimal_solver=solver, **kw)


@pytest.mark.parametrize("solver", ["p3p", "epnp"])
@pytest.mark.parametrize("outlier_frac", [0.1, 0.3, 0.5])
def test_single_frame_matches_opencv_solvepnpransac(solver, outlier_frac):
    """Over 6 seeds per outlier ratio: ours (early-terminating, LM-refined; "p3p" as the pose
    estimator runs it, "epnp" with EPnP hypotheses and fit) and ``cv2.solvePnPRansac`` (EPnP, 2.5 px, 1000 iterations, 0.95) find the same
    inlier set (Jaccard >= 0.9; points near the 2.5 px edge may go either way), ours contains
    >= 95% of the true inliers and no true outlier, both poses are within 1 deg of the truth and
    within 1 deg of each other, and ours is no worse than OpenCV's on the median over the seeds."""
    cfg = config(solver)
    errs, errs_cv = [], []
    for seed in range(6):
        P, uv, R, t, inlier_true = scene(100 * seed + int(outlier_frac * 10), N, outlier_frac)
        est = ours(P, uv, jax.random.key(seed), cfg)
        assert bool(est.ok) and int(est.num_hypotheses) < cfg.max_iters
        inl = np.asarray(est.inliers)
        ok, rvec, tvec, inl_cv = cv2.solvePnPRansac(P, uv, K, None, iterationsCount=1000, reprojectionError=2.5,
                                                    confidence=0.95, flags=cv2.SOLVEPNP_EPNP)
        assert ok
        cv_mask = np.zeros(len(P), bool)
        cv_mask[inl_cv.ravel()] = True
        jaccard = (inl & cv_mask).sum() / (inl | cv_mask).sum()
        assert jaccard >= 0.9, (seed, jaccard)
        assert (inl & inlier_true).sum() >= 0.95 * inlier_true.sum(), seed
        assert not np.any(inl & ~inlier_true), seed
        R_cv = cv2.Rodrigues(rvec)[0]
        errs.append(rot_err_deg(est.R, R))
        errs_cv.append(rot_err_deg(R_cv, R))
        assert errs[-1] < 1.0 and errs_cv[-1] < 1.0 and rot_err_deg(est.R, R_cv) < 1.0, seed
        np.testing.assert_allclose(np.asarray(est.t), t, atol=0.01)
    assert np.median(errs) <= np.median(errs_cv) + 0.02, (errs, errs_cv)


def test_stops_early_on_an_easy_set_and_runs_to_max_iters_on_a_hard_one():
    """10% outliers: the standard rule (0.95 confidence, inlier ratio ~0.9, 4-point samples) needs
    a handful of hypotheses, so one round of ``batch`` is drawn, far below ``max_iters``. 85%
    outliers: the rule asks for ~6,000, so all ``max_iters`` (1000) are drawn, and the outputs
    stay finite whatever the status."""
    cfg = config()
    P, uv, *_ = scene(1, N, 0.1)
    easy = ours(P, uv, jax.random.key(0), cfg)
    assert bool(easy.ok) and int(easy.num_hypotheses) == cfg.batch < cfg.max_iters
    P, uv, *_ = scene(2, N, 0.85)
    hard = ours(P, uv, jax.random.key(0), cfg)
    assert int(hard.num_hypotheses) == cfg.max_iters
    assert all(np.all(np.isfinite(np.asarray(x, np.float64))) for x in jax.tree_util.tree_leaves(hard))


def test_confidence_is_honoured():
    """On one 50%-outlier set, over 8 keys: per key the draws are the same stream and the best
    ratio after a round does not depend on the confidence, so 0.999 never stops before 0.5, and
    overall draws more; both at most ``max_iters``. (``confidence`` is traced: no recompile.)"""
    P, uv, *_ = scene(3, N, 0.5)
    lo = [int(ours(P, uv, jax.random.key(k), config(confidence=0.5)).num_hypotheses) for k in range(8)]
    hi = [int(ours(P, uv, jax.random.key(k), config(confidence=0.999)).num_hypotheses) for k in range(8)]
    assert np.all(np.asarray(hi) <= 1000) and np.all(np.asarray(hi) >= np.asarray(lo)) and sum(hi) > sum(lo)


def test_single_frame_equals_the_batched_path_and_is_deterministic():
    """The unbatched single-frame program, the vmapped one (the same problem in a batch of 3, with
    the same key) and the staged one give the same inliers and hypothesis count and poses equal
    to float32 rounding; a second call with the same key gives identical arrays."""
    cfg = config()
    sets = [scene(10 + i, N, 0.3) for i in range(3)]
    keys = jax.random.split(jax.random.key(7), 3)
    P = np.stack([s[0] for s in sets]).astype(np.float32)
    uv = np.stack([s[1] for s in sets]).astype(np.float32)
    batched = ransac_epnp(P, uv, K.astype(np.float32), keys, cfg, single_program=True)
    staged = ransac_epnp(P, uv, K.astype(np.float32), keys, cfg)  # the stages shared with epnp/refine_pose
    np.testing.assert_array_equal(np.asarray(staged.inliers), np.asarray(batched.inliers))
    np.testing.assert_allclose(np.asarray(staged.R), np.asarray(batched.R), atol=2e-5)
    for i in range(3):
        one = ours(sets[i][0], sets[i][1], keys[i], cfg)
        np.testing.assert_array_equal(np.asarray(one.inliers), np.asarray(batched.inliers[i]))
        assert int(one.num_hypotheses) == int(batched.num_hypotheses[i])
        np.testing.assert_allclose(np.asarray(one.R), np.asarray(batched.R[i]), atol=2e-5)
        np.testing.assert_allclose(np.asarray(one.t), np.asarray(batched.t[i]), atol=2e-5)
        again = ours(sets[i][0], sets[i][1], keys[i], cfg)
        for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(again)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

"""Pose-estimation kernels against independent references: EPnP and RANSAC against OpenCV's
``solvePnP``/``solvePnPRansac``, Möller–Trumbore back-projection against ``mujoco.mj_ray``,
bilinear depth sampling against scipy.

Compiles dominate on CPU, so every call uses one of a few fixed shapes: correspondences padded
to ``NPAD`` slots; EPnP batches of 1 or ``B_SEEDS`` problems, RANSAC batches of ``B_SEEDS`` (its
unbatched path runs in the float32 subprocess); rays in sets of ``N_RAYS``.
Print the accuracy table with ``python -m pytest tests/test_perception_kernels.py -k hundred -s``.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import textwrap

import cv2
import jax
import mujoco
import numpy as np
import pytest
import scipy.ndimage
from hypothesis import assume, given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from jaxreorient.perception import (
    PoseEstimate,
    PoseStatus,
    RansacConfig,
    backproject_depth,
    backproject_to_box,
    epnp,
    p3p,
    ransac_epnp,
    ray_triangle,
    refine_pose,
)
from jaxreorient.perception.epnp import epnp_single
from jaxreorient.perception.ransac import consensus_batch
from jaxreorient.spec import ObjectSpec

# float64: these tests compare against OpenCV's float64 solvers at tight tolerances (its float32 tests cast their inputs).
pytestmark = pytest.mark.float64

K = np.array([[1600.0, 0.0, 511.5], [0.0, 1600.0, 511.5], [0.0, 0.0, 1.0]])  # 1024 x 1024 camera
IMAGE = 1024
NPAD = 128  # correspondence slots in every EPnP / RANSAC call
B_SEEDS = 100  # problems in the batched RANSAC call (and in the batched EPnP test)
N_RAYS = 1024
ROT_TOL_DEG = 0.01
T_TOL_M = 1e-4


# ---------------------------------------------------------------------------------------------
# Synthetic scenes.


def rot_err_deg(R_a, R_b) -> np.ndarray:
    """Angle (degrees) of R_a^T R_b for (..., 3, 3) stacks, accurate near zero."""
    R_rel = np.swapaxes(np.asarray(R_a, np.float64), -1, -2) @ np.asarray(R_b, np.float64)
    return np.degrees(Rotation.from_matrix(R_rel.reshape(-1, 3, 3)).magnitude()).reshape(R_rel.shape[:-2])


def project(P, R, t):
    X = P @ R.T + t
    return X[:, :2] / X[:, 2:] * K[0, 0] + K[0, 2]


def make_scene(rng, n, *, planar=False, noise_px=0.0, outlier_frac=0.0, R=None, t_centre=None):
    """``n`` correspondences of points in a box ``[0, size]^3`` (object frame) seen by ``K``,
    scattered over ``NPAD`` slots (the rest masked out and filled with junk)."""
    size = rng.uniform(0.1, 0.3, 3)
    while R is None:
        R = Rotation.random(random_state=rng).as_matrix()
        if planar and abs(R[2, 2]) < 0.4:  # keep the z = 0 face from being seen edge-on
            R = None
    if t_centre is None:
        t_centre = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.7, 1.3)])
    t = t_centre - R @ (size / 2)
    P = rng.uniform(0, 1, (n, 3)) * size
    if planar:
        P[:, 2] = 0.0
    uv = project(P, R, t) + rng.normal(0.0, noise_px, (n, 2))
    n_out = int(round(outlier_frac * n))
    outlier = np.zeros(n, bool)
    outlier[rng.permutation(n)[:n_out]] = True
    uv[outlier] = rng.uniform(0, IMAGE - 1, (n_out, 2))
    slots = np.sort(rng.permutation(NPAD)[:n])
    P_pad = rng.normal(0, 5, (NPAD, 3))  # junk in the padding: it must be ignored
    uv_pad = rng.normal(0, 5000, (NPAD, 2))
    P_pad[slots], uv_pad[slots] = P, uv
    mask = np.zeros(NPAD, bool)
    mask[slots] = True
    inlier_pad = np.zeros(NPAD, bool)
    inlier_pad[slots] = ~outlier
    return dict(R=R, t=t, P=P, uv=uv, P_pad=P_pad, uv_pad=uv_pad, mask=mask, inlier_pad=inlier_pad)


def cv_pose(rvec, tvec):
    return cv2.Rodrigues(rvec)[0], np.asarray(tvec, np.float64).ravel()


def cv_epnp(s):
    ok, rvec, tvec = cv2.solvePnP(s["P"], s["uv"], K, None, flags=cv2.SOLVEPNP_EPNP)
    assert ok
    return cv_pose(rvec, tvec)


def cv_ransac(s):
    ok, rvec, tvec, _ = cv2.solvePnPRansac(
        s["P"], s["uv"], K, None, iterationsCount=1000, reprojectionError=2.5, confidence=0.95, flags=cv2.SOLVEPNP_EPNP
    )
    assert ok
    return cv_pose(rvec, tvec)


def assert_pose_close(R, t, R_ref, t_ref, what):
    e_R, e_t = float(rot_err_deg(R, R_ref)), float(np.abs(np.asarray(t) - t_ref).max())
    assert e_R <= ROT_TOL_DEG and e_t <= T_TOL_M, f"{what}: {e_R:.2e} deg, {e_t:.2e} m"


def epnp_weights(s):
    return s["mask"].astype(np.float64)


# ---------------------------------------------------------------------------------------------
# EPnP.


@pytest.mark.parametrize("batch_shape", [(), (4, 25)])
def test_epnp_noise_free_matches_opencv_and_truth(batch_shape):
    rng = np.random.default_rng(len(batch_shape))
    n_problems = int(np.prod(batch_shape))
    scenes = [make_scene(rng, int(rng.integers(8, NPAD + 1))) for _ in range(n_problems)]
    stack = lambda k: np.stack([s[k] for s in scenes]).reshape(*batch_shape, *scenes[0][k].shape)
    res = epnp(stack("P_pad"), stack("uv_pad"), K, stack("mask").astype(np.float64))
    R, t = res[:2]
    assert np.all(np.asarray(res.status) == PoseStatus.OK) and np.all(np.asarray(res.ok))
    assert R.shape == (*batch_shape, 3, 3) and t.shape == (*batch_shape, 3)
    R, t = np.asarray(R).reshape(-1, 3, 3), np.asarray(t).reshape(-1, 3)
    for i, s in enumerate(scenes):
        R_cv, t_cv = cv_epnp(s)
        assert_pose_close(R[i], t[i], s["R"], s["t"], f"ours vs truth, problem {i}")
        assert_pose_close(R[i], t[i], R_cv, t_cv, f"ours vs OpenCV, problem {i}")
        assert abs(np.linalg.det(R[i]) - 1.0) < 1e-9


@given(
    rotvec=st.tuples(*[st.floats(-np.pi, np.pi)] * 3),
    centre=st.tuples(st.floats(-0.15, 0.15), st.floats(-0.15, 0.15), st.floats(0.5, 2.0)),
    n=st.integers(8, NPAD),
    seed=st.integers(0, 2**31 - 1),
)
def test_epnp_random_poses_hypothesis(rotvec, centre, n, seed):
    s = make_scene(
        np.random.default_rng(seed), n, R=Rotation.from_rotvec(rotvec).as_matrix(), t_centre=np.array(centre)
    )
    R, t, status, _ = epnp(s["P_pad"], s["uv_pad"], K, epnp_weights(s))
    assert int(status) == PoseStatus.OK
    assert_pose_close(R, t, s["R"], s["t"], "ours vs truth")
    R_cv, t_cv = cv_epnp(s)
    assert_pose_close(R, t, R_cv, t_cv, "ours vs OpenCV")


@pytest.mark.parametrize("planar", [False, True])
@pytest.mark.parametrize("seed", range(3))
def test_minimal_sample_two_beta_epnp_recovers_the_pose(seed, planar):
    """RANSAC's 5-point hypotheses solve only EPnP's two-beta system: on noise-free samples it
    gives the true pose, as OpenCV's EPnP does on the same five points (non-planar; OpenCV's EPnP
    has no planar case), and as our full solve with every approximation does."""
    import jax.numpy as jnp

    solve = jax.jit(epnp_single, static_argnames=("both_layouts", "two_betas_only"))
    rng = np.random.default_rng(300 + seed)
    for _ in range(8):
        sc = make_scene(rng, 5, planar=planar)
        args = (jnp.asarray(sc["P"]), jnp.asarray(sc["uv"]), jnp.asarray(K), jnp.ones(5))
        R2, t2, _ = solve(*args, both_layouts=False, two_betas_only=True)
        assert_pose_close(R2, t2, sc["R"], sc["t"], "two-beta vs truth")
        R4, t4, _ = solve(*args, both_layouts=False)
        assert_pose_close(R2, t2, R4, t4, "two-beta vs every approximation")
        if not planar:
            ok, rvec, tvec = cv2.solvePnP(sc["P"], sc["uv"], K, None, flags=cv2.SOLVEPNP_EPNP)
            assert ok
            assert_pose_close(R2, t2, *cv_pose(rvec, tvec), "two-beta vs OpenCV EPnP")


def test_accelerator_kernel_forms_give_the_same_poses(monkeypatch):
    """On accelerators EPnP's Gauss–Newton, pivot and LM loops are unrolled (a loop iteration
    there costs a host round trip) and P3P's and the projection's small products are written as
    fusible products and sums. Forced here on the CPU: the programs have no loop, P3P no matmul,
    and the poses are those of the CPU forms."""
    from jaxreorient import _jax_setup
    from jaxreorient.perception.epnp import refine_single
    from jaxreorient.perception.p3p import _p3p_px_single
    s = make_scene(np.random.default_rng(21), 40, noise_px=1.0)
    args = (s["P_pad"], s["uv_pad"], K, epnp_weights(s))
    tri = (s["P"][:3], s["uv"][:3], K)
    results = {}
    for accel in (False, True):
        monkeypatch.setattr(_jax_setup, "UNROLL_SMALL_LOOPS", accel)
        monkeypatch.setattr(_jax_setup, "FUSED_SMALL_PRODUCTS", accel)
        # Fresh functions, so nothing comes from the jit cache of the other form.
        solve = jax.jit(lambda P, uv, K_, w: epnp_single(P, uv, K_, w))
        refine = jax.jit(lambda R, t, P, uv, K_, w: refine_single(R, t, P, uv, K_, w, 5))
        solve3 = jax.jit(lambda P, uv, K_: _p3p_px_single(P, uv, K_))
        for fn, a in ((solve, args), (refine, (s["R"], s["t"], *args))):
            assert ("stablehlo.while" in fn.lower(*a).as_text()) != accel
        assert ("dot_general" in str(jax.make_jaxpr(solve3)(*tri))) != accel
        R, t, _ = solve(*args)
        results[accel] = (R, t, *refine(R, t, *args), *solve3(*tri))
    for a, b in zip(results[False], results[True]):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-10)


@pytest.mark.parametrize("seed", range(4))
def test_epnp_planar_box_face(seed):
    """Coplanar points (one face of the box): the planar layout must solve them exactly. OpenCV's
    EPnP has no planar case (it often fails here), so its IPPE solver is the reference."""
    s = make_scene(np.random.default_rng(100 + seed), int(np.random.default_rng(seed).integers(8, NPAD)), planar=True)
    R, t, status, _ = epnp(s["P_pad"], s["uv_pad"], K, epnp_weights(s))
    assert int(status) == PoseStatus.OK  # planar is not degenerate
    assert_pose_close(R, t, s["R"], s["t"], "ours vs truth")
    ok, rvec, tvec = cv2.solvePnP(s["P"], s["uv"], K, None, flags=cv2.SOLVEPNP_IPPE)
    assert ok
    assert_pose_close(R, t, *cv_pose(rvec, tvec), "ours vs OpenCV IPPE")


def test_epnp_weights_ignore_padding_and_non_finite_rows():
    s = make_scene(np.random.default_rng(7), 40, noise_px=1.0)
    R_a, t_a, status_a, _ = epnp(s["P_pad"], s["uv_pad"], K, epnp_weights(s))
    P, uv = s["P_pad"].copy(), s["uv_pad"].copy()
    P[~s["mask"]] = np.nan  # NaN in masked-out rows and inf in their pixels change nothing
    uv[~s["mask"]] = np.inf
    R_b, t_b, status_b, _ = epnp(P, uv, K, s["mask"])
    np.testing.assert_allclose(R_a, R_b, atol=1e-12)
    np.testing.assert_allclose(t_a, t_b, atol=1e-12)
    assert int(status_a) == int(status_b) == PoseStatus.OK  # masked-out junk is not reported


def _epnp_case(name, rng):
    """One EPnP problem of 40 noisy correspondences in NPAD slots, spoiled as ``name`` says;
    returns (P, uv, weights, expected status)."""
    s = make_scene(rng, 40, noise_px=0.5)
    P, uv, w = s["P_pad"].copy(), s["uv_pad"].copy(), s["mask"].astype(np.float64)
    valid = np.flatnonzero(s["mask"])
    expected = PoseStatus.OK
    if name == "nan_point":
        P[valid[3], 1] = np.nan
        expected = PoseStatus.NON_FINITE_INPUT
    elif name == "inf_pixel":
        uv[valid[5], 0] = np.inf
        expected = PoseStatus.NON_FINITE_INPUT
    elif name == "nan_weight":
        w[valid[2]] = np.nan
        expected = PoseStatus.NON_FINITE_INPUT
    elif name == "three":
        w[valid[3:]] = 0.0
        expected = PoseStatus.TOO_FEW_CORRESPONDENCES
    elif name == "none":
        w[:] = 0.0
        expected = PoseStatus.TOO_FEW_CORRESPONDENCES
    elif name == "coincident":
        P[valid] = np.array([0.1, 0.2, 0.05])
        uv[valid] = project(P[valid], s["R"], s["t"])
        expected = PoseStatus.DEGENERATE
    elif name == "coincident_pixels":
        uv[valid] = np.array([400.25, 611.5])
        expected = PoseStatus.DEGENERATE
    elif name == "collinear":
        a = rng.uniform(0, 1, (len(valid), 1))
        P[valid] = np.array([0.1, 0.0, 0.05]) + a * np.array([0.0, 0.2, 0.1])
        uv[valid] = project(P[valid], s["R"], s["t"])
        expected = PoseStatus.DEGENERATE
    elif name != "good":
        raise AssertionError(name)
    return P, uv, w, expected, s


_EPNP_CASES = ["good", "nan_point", "inf_pixel", "nan_weight", "three", "none", "coincident", "coincident_pixels",
               "collinear"]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_epnp_bad_input_is_a_status(dtype):
    """NaN/inf in a row not masked out, fewer than 4 valid rows, coincident or collinear points:
    a PoseStatus for each problem of one batch (also inside jit), finite outputs, and the good
    problem solved as OpenCV solves it. float32 inputs compute in float32 (float64 ones in the
    suite's precision)."""
    rng = np.random.default_rng(31)
    cases = [_epnp_case(name, rng) for name in _EPNP_CASES]
    P = np.stack([c[0] for c in cases]).astype(dtype)
    uv = np.stack([c[1] for c in cases]).astype(dtype)
    w = np.stack([c[2] for c in cases]).astype(dtype)
    res = epnp(P, uv, K.astype(dtype), w)
    expected = [int(c[3]) for c in cases]
    np.testing.assert_array_equal(np.asarray(res.status), expected)
    np.testing.assert_array_equal(np.asarray(res.ok), [e == PoseStatus.OK for e in expected])
    assert all(np.all(np.isfinite(np.asarray(x, np.float64))) for x in res[:2])
    np.testing.assert_allclose(np.linalg.det(np.asarray(res.R, np.float64)), 1.0, atol=1e-5)
    tol_deg = 0.05 if np.asarray(res.R).dtype == np.float32 else 1e-6
    good = cases[0][4]
    ok, rvec, tvec = cv2.solvePnP(good["P"], good["uv"], K, None, flags=cv2.SOLVEPNP_EPNP)
    assert ok and float(rot_err_deg(res.R[0], cv_pose(rvec, tvec)[0])) < max(tol_deg, 0.05)
    # NON_FINITE_INPUT still solves from the finite rows: the pose with the bad row masked out.
    w_masked = w[1].copy()
    w_masked[~np.all(np.isfinite(P[1]), -1)] = 0.0
    R_masked = np.asarray(epnp(P[1], uv[1], K.astype(dtype), w_masked).R)
    assert float(rot_err_deg(res.R[1], R_masked)) < max(tol_deg, 1e-3)
    # Inside jit (traced input, nothing can raise) the statuses are the same.
    jitted = jax.jit(lambda P_, uv_, w_: epnp(P_, uv_, K.astype(dtype), w_).status)
    np.testing.assert_array_equal(np.asarray(jitted(P, uv, w)), expected)


def test_epnp_non_finite_K_raises_outside_jit_and_is_a_status_inside():
    s = make_scene(np.random.default_rng(4), 30)
    K_bad = K.copy()
    K_bad[0, 2] = np.nan
    with pytest.raises(ValueError) as info:
        epnp(s["P"], s["uv"], K_bad)
    assert str(info.value).startswith("K contains NaN or inf: [[1600.0, 0.0, nan]")
    status = jax.jit(lambda K_: epnp(s["P"], s["uv"], K_).status)(K_bad)
    assert int(status) == PoseStatus.NON_FINITE_INPUT


# ---------------------------------------------------------------------------------------------
# RANSAC.


# Every RANSAC call here is a batch of B_SEEDS problems (flat or as (4, 25)): one compiled
# program serves them all; the unbatched path runs in the float32 subprocess below.


def _stack(scenes, key, shape=(B_SEEDS,)):
    return np.stack([s[key] for s in scenes]).reshape(*shape, *scenes[0][key].shape)


@pytest.mark.parametrize("solver", ["epnp", "p3p"])
def test_ransac_noise_free_with_outliers_matches_opencv(solver):
    """100 noise-free scenes with 30% outliers, every fourth on one box face (coplanar), as a
    (4, 25) batch: exact poses and exactly the true inliers, with either minimal solver; OpenCV
    agrees where its EPnP has no planar blind spot (the non-planar scenes)."""
    rng = np.random.default_rng(200)
    scenes = [
        make_scene(rng, int(rng.integers(40, NPAD + 1)), planar=i % 4 == 0, outlier_frac=0.3) for i in range(B_SEEDS)
    ]
    shape = (4, 25)
    est = ransac_epnp(
        _stack(scenes, "P_pad", shape), _stack(scenes, "uv_pad", shape), K, jax.random.key(0),
        RansacConfig(minimal_solver=solver), mask=_stack(scenes, "mask", shape),
    )
    assert est.R.shape == (*shape, 3, 3) and est.status.shape == shape
    assert np.all(np.asarray(est.ok))
    R, t = np.asarray(est.R).reshape(-1, 3, 3), np.asarray(est.t).reshape(-1, 3)
    inliers = np.asarray(est.inliers).reshape(B_SEEDS, NPAD)
    for i, s in enumerate(scenes):
        assert_pose_close(R[i], t[i], s["R"], s["t"], f"ours vs truth, scene {i}")
        np.testing.assert_array_equal(inliers[i], s["inlier_pad"])
        if i % 4:
            R_cv, t_cv = cv_ransac(s)
            assert_pose_close(R_cv, t_cv, s["R"], s["t"], f"OpenCV vs truth, scene {i}")
            assert_pose_close(R[i], t[i], R_cv, t_cv, f"ours vs OpenCV, scene {i}")
    assert np.all(np.asarray(est.num_inliers).ravel() == _stack(scenes, "inlier_pad").sum(-1))
    assert np.all(np.asarray(est.rms_px) < 1e-6)


# ---------------------------------------------------------------------------------------------
# P3P (Lambda Twist) against OpenCV's solveP3P.


def _triples(rng, n):
    """``n`` noise-free triples of points in a box seen by ``K``: (n, 3, 3), (n, 3, 2), R, t."""
    scenes = [make_scene(rng, 3) for _ in range(n)]
    return (np.stack([s["P"] for s in scenes]), np.stack([s["uv"] for s in scenes]),
            np.stack([s["R"] for s in scenes]), np.stack([s["t"] for s in scenes]))


def _matches(R, t, valid, R_ref, t_ref):
    """Whether one valid slot of ours is (R_ref, t_ref) within the pose tolerances."""
    e_R = rot_err_deg(R, np.broadcast_to(R_ref, R.shape))
    e_t = np.abs(t - t_ref).max(-1)
    return bool(np.any(valid & (e_R <= ROT_TOL_DEG) & (e_t <= T_TOL_M)))


@pytest.mark.parametrize("batch_shape", [(), (3, 40)])
def test_p3p_noise_free_matches_opencv_and_truth(batch_shape):
    """Every solution of ``cv2.solveP3P`` (Gao's method) is one of ours and the true pose always
    is; we find as many solutions as OpenCV (a double root at the edge may split or merge, so 1 in
    100 triples may differ in count)."""
    rng = np.random.default_rng(40 + len(batch_shape))
    n = int(np.prod(batch_shape))
    P, uv, R_true, t_true = _triples(rng, n)
    R, t, valid = p3p(P.reshape(*batch_shape, 3, 3), uv.reshape(*batch_shape, 3, 2), K)
    assert R.shape == (*batch_shape, 4, 3, 3) and t.shape == (*batch_shape, 4, 3) and valid.shape == (*batch_shape, 4)
    R, t, valid = np.asarray(R).reshape(n, 4, 3, 3), np.asarray(t).reshape(n, 4, 3), np.asarray(valid).reshape(n, 4)
    count_differs = 0
    for i in range(n):
        assert _matches(R[i], t[i], valid[i], R_true[i], t_true[i]), f"truth not found, triple {i}"
        n_cv, rvecs, tvecs = cv2.solveP3P(P[i], uv[i], K, None, flags=cv2.SOLVEPNP_P3P)
        for rv, tv in zip(rvecs, tvecs):
            assert _matches(R[i], t[i], valid[i], *cv_pose(rv, tv)), f"OpenCV solution missing, triple {i}"
        count_differs += int(valid[i].sum() != n_cv)
        good = valid[i]
        np.testing.assert_allclose(np.linalg.det(R[i][good]), 1.0, atol=1e-9)
    assert count_differs <= n // 100, count_differs


@given(
    rotvec=st.tuples(*[st.floats(-np.pi, np.pi)] * 3),
    centre=st.tuples(st.floats(-0.15, 0.15), st.floats(-0.15, 0.15), st.floats(0.5, 2.0)),
    seed=st.integers(0, 2**31 - 1),
)
def test_p3p_random_poses_hypothesis(rotvec, centre, seed):
    s = make_scene(np.random.default_rng(seed), 3, R=Rotation.from_rotvec(rotvec).as_matrix(),
                   t_centre=np.array(centre))
    d1, d2 = s["P"][1] - s["P"][0], s["P"][2] - s["P"][0]
    # Nearly collinear triples determine no pose (the solver reports them invalid).
    assume(np.linalg.norm(np.cross(d1, d2)) > 0.05 * np.linalg.norm(d1) * np.linalg.norm(d2))
    R, t, valid = p3p(s["P"], s["uv"], K)
    assert _matches(np.asarray(R), np.asarray(t), np.asarray(valid), s["R"], s["t"])


def test_p3p_float32_recovers_the_pose_in_nearly_every_triple():
    """In float32 (the GPU's precision) the true pose is among the solutions, to 0.05 degrees and
    0.1 mm, in at least 99% of 2000 random triples (the rest are ill-conditioned: points nearly
    collinear, or seen almost edge-on); every valid solution is orthonormal to 1e5 float32 eps."""
    rng = np.random.default_rng(77)
    P, uv, R_true, t_true = _triples(rng, 2000)
    R, t, valid = p3p(P.astype(np.float32), uv.astype(np.float32), K.astype(np.float32))
    assert R.dtype == np.float32
    R, t, valid = np.asarray(R, np.float64), np.asarray(t, np.float64), np.asarray(valid)
    e_R = rot_err_deg(R, np.broadcast_to(R_true[:, None], R.shape))
    e_t = np.abs(t - t_true[:, None]).max(-1)
    found = np.any(valid & (e_R <= 0.05) & (e_t <= 1e-4), axis=-1)
    assert found.mean() >= 0.99, found.mean()  # 0.996 here
    RtR = np.swapaxes(R, -1, -2) @ R
    assert np.all(np.abs(RtR - np.eye(3))[valid] < 1e5 * np.finfo(np.float32).eps)
    assert np.all(np.linalg.det(R[valid]) > 0)


def test_p3p_bad_input_has_no_valid_solution_and_no_nan():
    rng = np.random.default_rng(3)
    s = make_scene(rng, 3)
    P, uv = np.stack([s["P"]] * 4), np.stack([s["uv"]] * 4)
    P[0] = np.array([0.0, 0.0, 0.0]) + np.linspace(0, 1, 3)[:, None] * np.array([0.1, 0.2, 0.05])  # collinear
    P[0, 2] += 1e-12  # and not exactly: the ill-conditioned solve must not pass for a pose
    P[1] = 0.1  # coincident
    P[2, 1, 0] = np.nan
    uv[3, 2, 1] = np.inf
    R, t, valid = p3p(P, uv, K)
    assert not np.any(np.asarray(valid))
    assert np.all(np.isfinite(np.asarray(R))) and np.all(np.isfinite(np.asarray(t)))
    for bad in ((P[:, :2], uv[:, :2]), (P, uv[:, :, :1]), (P[..., :2], uv)):
        with pytest.raises(ValueError):
            p3p(*bad, K)


def _hundred_seeds():
    rng = np.random.default_rng(12345)
    return [
        make_scene(rng, int(rng.integers(60, NPAD + 1)), noise_px=1.0, outlier_frac=float(rng.uniform(0.3, 0.5)))
        for _ in range(B_SEEDS)
    ]


def test_ransac_hundred_seeds_noisy_no_worse_than_opencv():
    """1 px noise, 30-50% outliers, 100 seeds in one batched call (mask pads each set to NPAD).

    Both our default (EPnP on the inliers plus one re-fit on the re-scored inliers) and the
    LM-refined estimate must be at least as accurate as OpenCV with the same settings."""
    scenes = _hundred_seeds()
    R_true = _stack(scenes, "R")
    err_cv = np.array([float(rot_err_deg(cv_ransac(s)[0], s["R"])) for s in scenes])
    rows = [("OpenCV solvePnPRansac (EPnP)", err_cv)]
    for solver, refine in (("epnp", False), ("epnp", True), ("p3p", False)):
        est = ransac_epnp(
            _stack(scenes, "P_pad"), _stack(scenes, "uv_pad"), K, jax.random.key(0),
            RansacConfig(refine=refine, minimal_solver=solver), mask=_stack(scenes, "mask"),
        )
        if solver == "epnp" and not refine:
            compiled = consensus_batch._cache_size()
        assert np.all(np.asarray(est.ok))
        err = rot_err_deg(est.R, R_true)
        true_inl, got = _stack(scenes, "inlier_pad"), np.asarray(est.inliers)
        assert (got & true_inl).sum() / true_inl.sum() > 0.93  # 2.5 px keeps 95.6% of 1 px noise
        assert (got & ~true_inl).sum() / got.sum() < 0.01
        assert not np.any(got & ~_stack(scenes, "mask"))
        rows.append((f"ours, {solver}, refine={refine}", err))
        assert np.median(err) <= np.median(err_cv), (solver, refine, np.median(err), np.median(err_cv))
        if solver == "epnp":
            assert consensus_batch._cache_size() == compiled  # refinement settings don't recompile the loop
    print("\nrotation error over 100 seeds (deg): median / 90th percentile / max")
    for name, e in rows:
        print(f"  {name:32s} {np.median(e):.4f} / {np.percentile(e, 90):.4f} / {e.max():.4f}")


def _bad_case(name, rng):
    s = make_scene(rng, 60, noise_px=0.5)
    P, uv, mask = s["P_pad"].copy(), s["uv_pad"].copy(), s["mask"].copy()
    valid = np.flatnonzero(mask)
    if name == "too_few":
        mask[valid[11:]] = False  # 11 < min_correspondences = 12
        expected = PoseStatus.TOO_FEW_CORRESPONDENCES
    elif name == "none":
        mask[:] = False
        expected = PoseStatus.TOO_FEW_CORRESPONDENCES
    elif name == "collinear":
        a = rng.uniform(0, 1, (len(valid), 1))
        P[valid] = np.array([0.1, 0.0, 0.05]) + a * np.array([0.0, 0.2, 0.1])
        uv[valid] = project(P[valid], s["R"], s["t"])
        expected = PoseStatus.DEGENERATE
    elif name == "coincident":
        P[valid] = np.array([0.1, 0.1, 0.1])
        uv[valid] = project(P[valid], s["R"], s["t"])
        expected = PoseStatus.DEGENERATE
    elif name == "nan_point":
        P[valid[3], 1] = np.nan
        expected = PoseStatus.NON_FINITE_INPUT
    elif name == "inf_pixel":
        uv[valid[5], 0] = np.inf
        expected = PoseStatus.NON_FINITE_INPUT
    elif name == "no_consensus":  # 14 valid, 11 consistent: RANSAC finds them, 11 < 12
        mask[valid[14:]] = False
        uv[valid[11:14]] += 50.0
        expected = PoseStatus.NO_CONSENSUS
    else:
        raise AssertionError(name)
    return P, uv, mask, expected


_BAD = ["too_few", "none", "collinear", "coincident", "nan_point", "inf_pixel", "no_consensus"]


@pytest.mark.parametrize("solver", ["epnp", "p3p"])
def test_ransac_bad_input_in_a_batch_is_a_status_and_problems_are_independent(solver):
    """Fewer than 12 correspondences, collinear or coincident points, NaN/inf and no consensus in
    one batch with good problems: each bad one gets its status and finite outputs, the good
    ones are unaffected, and a problem's result does not depend on its batch position."""
    rng = np.random.default_rng(9)
    bad = [_bad_case(name, rng) for name in _BAD]
    clean = make_scene(rng, 50)  # all inliers: the confidence rule stops after one round
    good = [make_scene(rng, 70, noise_px=1.0, outlier_frac=0.3) for _ in range(B_SEEDS - len(bad) - 1)]
    P = np.stack([b[0] for b in bad] + [g["P_pad"] for g in [clean] + good])
    uv = np.stack([b[1] for b in bad] + [g["uv_pad"] for g in [clean] + good])
    mask = np.stack([b[2] for b in bad] + [g["mask"] for g in [clean] + good])
    keys = jax.random.split(jax.random.key(5), B_SEEDS)
    cfg = RansacConfig(minimal_solver=solver)
    est = ransac_epnp(P, uv, K, keys, cfg, mask=mask)
    status, nb = np.asarray(est.status), len(bad)
    np.testing.assert_array_equal(status[:nb], [b[3] for b in bad])
    assert np.all(status[nb:] == PoseStatus.OK) and not np.any(np.asarray(est.ok)[:nb])
    for leaf in jax.tree_util.tree_leaves(est):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    np.testing.assert_allclose(np.linalg.det(np.asarray(est.R)), 1.0, atol=1e-9)
    assert rot_err_deg(est.R[nb], clean["R"]) < 1e-6
    assert np.max(rot_err_deg(np.asarray(est.R)[nb + 1 :], np.stack([g["R"] for g in good]))) < 1.0
    hyps = np.asarray(est.num_hypotheses)
    assert hyps[nb] == cfg.batch  # w = 1: one round
    assert np.all(hyps[:4] == 0)  # too few / degenerate: no sampling at all
    assert np.all(hyps <= cfg.max_iters) and np.all((hyps % cfg.batch == 0) | (hyps == cfg.max_iters))
    # Reversed batch order (keys travel with their problems): the same results.
    rev = ransac_epnp(P[::-1], uv[::-1], K, keys[::-1], cfg, mask=mask[::-1])
    np.testing.assert_array_equal(np.asarray(rev.status)[::-1], status)
    np.testing.assert_allclose(np.asarray(rev.R)[::-1][nb:], np.asarray(est.R)[nb:], atol=1e-10)
    np.testing.assert_array_equal(np.asarray(rev.inliers)[::-1], np.asarray(est.inliers))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_ransac_coincident_points_are_degenerate_in_either_precision(dtype):
    """Coincident object points (or pixels) are DEGENERATE, not NO_CONSENSUS, also where the
    centroid's rounding leaves spreads of rounding noise (float32): 100 random coincident sets."""
    rng = np.random.default_rng(77)
    P = np.zeros((B_SEEDS, NPAD, 3))
    uv = np.zeros((B_SEEDS, NPAD, 2))
    mask = np.zeros((B_SEEDS, NPAD), bool)
    for i in range(B_SEEDS):
        n = int(rng.integers(12, NPAD + 1))
        mask[i, :n] = True
        P[i] = rng.uniform(-0.3, 0.3, 3) + [0.0, 0.0, 0.8]
        uv[i] = rng.uniform(0, IMAGE - 1, 2)
        if i % 2:  # coincident objects points seen at scattered pixels, or scattered points at one pixel
            uv[i, :n] = rng.uniform(0, IMAGE - 1, (n, 2))
        elif i % 4 == 0:
            P[i, :n] = rng.normal(0, 0.1, (n, 3)) + [0.0, 0.0, 1.0]
    est = ransac_epnp(P.astype(dtype), uv.astype(dtype), K.astype(dtype), jax.random.key(3), mask=mask)
    assert np.all(np.asarray(est.status) == PoseStatus.DEGENERATE), np.asarray(est.status)
    assert np.all(np.asarray(est.num_hypotheses) == 0)
    assert all(np.all(np.isfinite(np.asarray(x, np.float64))) for x in jax.tree_util.tree_leaves(est))


@pytest.mark.parametrize(
    "confidence, ratio, expected",
    [(0.95, 0.5, 95), (0.95, 0.9, 4), (0.99, 0.7, 26), (0.95, 1.0, 0), (0.95, 0.0, 1000), (0.95, 0.2, 1000)],
)
def test_stopping_rule_is_the_standard_formula(confidence, ratio, expected):
    """k = log(1 - confidence) / log(1 - w^s), rounded up, capped at max_iters (s = 5)."""
    from jaxreorient.perception.ransac import _needed_hypotheses as needed

    k = float(needed(np.float64(confidence), np.float64(ratio), 5, 1000))
    with np.errstate(divide="ignore"):
        ref = np.log(1 - confidence) / np.log1p(-(ratio**5)) if 0 < ratio < 1 else (0.0 if ratio == 1 else np.inf)
    assert k == min(np.ceil(ref), 1000) == expected


def _sq_reproj(R, t, s):
    return float(np.sum((project(s["P"], np.asarray(R), np.asarray(t)) - s["uv"]) ** 2))


def test_refine_pose_matches_opencv_refine_lm():
    """Batched LM from perturbed starts against OpenCV's solvePnPRefineLM from the same starts:
    the same minimum (at least as low a cost, poses within 1e-4 deg / 1e-6 m)."""
    rng = np.random.default_rng(13)
    scenes = [make_scene(rng, int(rng.integers(20, NPAD + 1)), noise_px=1.0) for _ in range(B_SEEDS)]
    R0 = np.stack([s["R"] @ Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix() for s in scenes])
    t0 = np.stack([s["t"] + rng.normal(0, 0.005, 3) for s in scenes])
    stack = lambda k: np.stack([s[k] for s in scenes])
    R, t = refine_pose(R0, t0, stack("P_pad"), stack("uv_pad"), K, stack("mask"), iters=10)
    for i in range(0, B_SEEDS, 10):
        s = scenes[i]
        rvec, tvec = cv2.solvePnPRefineLM(s["P"], s["uv"], K, None, cv2.Rodrigues(R0[i])[0], t0[i].reshape(3, 1).copy())
        R_cv, t_cv = cv_pose(rvec, tvec)
        assert _sq_reproj(R[i], t[i], s) <= _sq_reproj(R_cv, t_cv, s) * (1 + 1e-9)
        assert float(rot_err_deg(R[i], R_cv)) < 1e-4 and np.abs(np.asarray(t[i]) - t_cv).max() < 1e-6


def test_pose_estimate_and_config_are_pytrees_and_config_validates():
    est = PoseEstimate(*[np.zeros(1)] * 8)
    leaves, treedef = jax.tree_util.tree_flatten(est)
    assert isinstance(jax.tree_util.tree_unflatten(treedef, leaves), PoseEstimate) and len(leaves) == 8
    with pytest.raises(dataclasses.FrozenInstanceError, match="cannot assign to field 'ok'"):
        est.ok = False  # frozen
    # Thresholds are leaves (traced: sweeping them reuses the compiled program), sizes are static.
    cfg = RansacConfig(inlier_px=3.0)
    assert jax.tree_util.tree_leaves(cfg) == [3.0, 0.95, 12]
    assert jax.tree_util.tree_structure(cfg) == jax.tree_util.tree_structure(RansacConfig(confidence=0.5))
    assert jax.tree_util.tree_structure(cfg) != jax.tree_util.tree_structure(RansacConfig(batch=8))
    bad_configs = (
        dict(inlier_px=-1.0), dict(confidence=1.0), dict(max_iters=0), dict(sample_size=3), dict(batch=2.5),
        dict(refits=-1), dict(refine=1), dict(min_correspondences=3), dict(minimal_solver="P3P"),
        dict(minimal_solver="p3p", sample_size=3), dict(fit="LM"), dict(fit="lm", refits=1),
        dict(fit="lm", refits=0, refine_iters=0),
    )
    for bad in bad_configs:
        with pytest.raises(ValueError):
            RansacConfig(**bad)
    assert RansacConfig().samples == 5 and RansacConfig(minimal_solver="p3p").samples == 4
    assert dataclasses.replace(RansacConfig(minimal_solver="p3p"), minimal_solver="epnp").samples == 5
    assert RansacConfig(minimal_solver="p3p", sample_size=6).samples == 6


@pytest.mark.parametrize(
    "call",
    [
        lambda P, uv, m: ransac_epnp(P[:, :2], uv, K, jax.random.key(0), mask=m),
        lambda P, uv, m: ransac_epnp(P, uv[:-1], K, jax.random.key(0), mask=m),
        lambda P, uv, m: ransac_epnp(P, uv, K[:2], jax.random.key(0), mask=m),
        lambda P, uv, m: ransac_epnp(P, uv, K, jax.random.key(0), mask=m[:-1]),
        lambda P, uv, m: ransac_epnp(P, uv, K, jax.random.key(0), mask=m.astype(float)),
        lambda P, uv, m: ransac_epnp(P, uv, K, 0, mask=m),
        lambda P, uv, m: ransac_epnp(P, uv, K, jax.random.key(0), config={"max_iters": 10}),
        lambda P, uv, m: ransac_epnp(P, uv, -K, jax.random.key(0), mask=m),
        lambda P, uv, m: epnp(P[0], uv, K),
        lambda P, uv, m: epnp(P, uv, K, weights=m[None]),
        lambda P, uv, m: backproject_to_box(uv, K, np.eye(4), np.zeros((12, 3))),
        lambda P, uv, m: backproject_to_box(uv, K[None], np.eye(4), np.zeros((12, 3, 3))),
        lambda P, uv, m: backproject_depth(uv, np.ones(5), K, np.eye(4)),
        lambda P, uv, m: backproject_depth(uv, np.ones((5, 5)), K, np.eye(4), interpolation="cubic"),
    ],
)
def test_wrong_shapes_raise_value_error(call):
    s = make_scene(np.random.default_rng(0), 20)
    with pytest.raises(ValueError):
        call(s["P_pad"], s["uv_pad"], s["mask"])


# ---------------------------------------------------------------------------------------------
# Back-projection against mujoco.mj_ray.


def _box_scene(rng):
    """A box ``[0, size]^3`` (object frame) in front of an OpenCV camera at the MuJoCo world
    origin (the world frame is the camera frame here); returns sizes, T_cam_obj and a model."""
    size = rng.uniform(0.05, 0.3, 3)
    R = Rotation.random(random_state=rng).as_matrix()
    centre = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 1.0)])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, centre - R @ (size / 2)
    quat_wxyz = Rotation.from_matrix(R).as_quat()[[3, 0, 1, 2]]
    xml = f"""<mujoco><worldbody><geom type="box" size="{' '.join(map(str, size / 2))}"
      pos="{' '.join(map(str, centre))}" quat="{' '.join(map(str, quat_wxyz))}"/></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return size, T, model, data


def _mj_ray(model, data, direction):
    geomid = np.zeros(1, np.int32)
    d = np.asarray(direction, np.float64)
    return mujoco.mj_ray(model, data, np.zeros(3), d / np.linalg.norm(d), None, 1, -1, geomid)


def _spec(size):
    return ObjectSpec(
        name="box",
        bbox_size=size,
        T_obj_grasp=np.eye(4),
        standing_axes_obj=np.array([[0.0, 0.0, 1.0]]),
        standing_names=("upright",),
        T_world_obj_nominal=np.eye(4),
    )


@pytest.mark.parametrize("seed", range(3))
def test_backproject_to_box_matches_mj_ray(seed):
    rng = np.random.default_rng(500 + seed)
    size, T_cam_obj, model, data = _box_scene(rng)
    corners = _spec(size).bbox_corners_obj()
    px = project(corners, T_cam_obj[:3, :3], T_cam_obj[:3, 3])
    lo, hi = px.min(0), px.max(0)
    margin = 0.25 * (hi - lo)
    g = int(np.sqrt(N_RAYS))
    uu, vv = np.meshgrid(
        np.linspace(lo[0] - margin[0], hi[0] + margin[0], g), np.linspace(lo[1] - margin[1], hi[1] + margin[1], g)
    )
    points_px = np.stack([uu.ravel(), vv.ravel()], -1) + rng.uniform(-0.5, 0.5, (N_RAYS, 2))
    points_obj, hit = backproject_to_box(points_px, K, T_cam_obj, _spec(size).bbox_triangles_obj())
    points_obj, hit = np.asarray(points_obj), np.asarray(hit)
    dirs = np.concatenate([(points_px - K[:2, 2]) / K[0, 0], np.ones((N_RAYS, 1))], -1)
    dist_mj = np.array([_mj_ray(model, data, d) for d in dirs])
    hit_mj = dist_mj >= 0
    assert 0.2 < hit_mj.mean() < 0.9  # both hits and misses are exercised
    np.testing.assert_array_equal(hit, hit_mj)
    p_cam = points_obj[hit] @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    np.testing.assert_allclose(np.linalg.norm(p_cam, axis=-1), dist_mj[hit], atol=1e-6)
    unit = dirs[hit] / np.linalg.norm(dirs[hit], axis=-1, keepdims=True)
    np.testing.assert_allclose(p_cam, unit * dist_mj[hit][:, None], atol=1e-6)
    assert np.all(points_obj[~hit] == 0.0) and np.all(np.isfinite(points_obj))
    # Hits lie on the box surface: inside [0, size] and on one of its faces.
    p = points_obj[hit]
    assert np.all(p >= -1e-9) and np.all(p <= size + 1e-9)
    assert np.all(np.min(np.minimum(np.abs(p), np.abs(p - size)), axis=-1) < 1e-9)


def test_ray_triangle_kernel_edge_cases():
    tri = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]])
    cases = [  # direction from the origin, expected hit, expected t (units of |direction|)
        ([0.2, 0.2, 1.0], True, 1.0),  # inside
        ([0.0, 0.0, 2.0], True, 0.5),  # through a vertex
        ([0.5, 0.5, 1.0], True, 1.0),  # on the hypotenuse edge
        ([0.6, 0.6, 1.0], False, 0.0),  # outside
        ([0.2, 0.2, -1.0], False, 0.0),  # triangle behind the ray
        ([1.0, 0.0, 0.0], False, 0.0),  # parallel to the plane
        ([np.nan, 0.0, 1.0], False, 0.0),  # non-finite
    ]
    dirs = np.array([c[0] for c in cases])
    hit, t = jax.jit(jax.vmap(ray_triangle, in_axes=(None, 0, None)))(np.zeros(3), dirs, tri)
    np.testing.assert_array_equal(np.asarray(hit), [c[1] for c in cases])
    np.testing.assert_allclose(np.asarray(t), [c[2] for c in cases], atol=1e-12)


def _depth_image(model, data, K_small, T_cam_obj, shape):
    H, W = shape
    depth = np.zeros(shape)
    for r in range(H):
        for c in range(W):
            d = np.array([(c - K_small[0, 2]) / K_small[0, 0], (r - K_small[1, 2]) / K_small[1, 1], 1.0])
            dist = _mj_ray(model, data, d)
            depth[r, c] = dist / np.linalg.norm(d) if dist >= 0 else 0.0  # z-depth; 0 = background
    return depth


def test_backproject_depth_nearest_and_bilinear():
    rng = np.random.default_rng(600)
    size, T_cam_obj, model, data = _box_scene(rng)
    K_small = np.array([[90.0, 0.0, 31.5], [0.0, 90.0, 23.5], [0.0, 0.0, 1.0]])  # 64 x 48
    depth = _depth_image(model, data, K_small, T_cam_obj, (48, 64))
    assert 0.05 < (depth > 0).mean() < 0.95
    # Nearest at pixel centres: exactly mj_ray's hits (via backproject_to_box, checked above).
    rc = np.stack(np.meshgrid(np.arange(48), np.arange(64), indexing="ij"), -1).reshape(-1, 2)
    rc = rc[rng.choice(len(rc), N_RAYS, replace=False)]
    centres = rc[:, ::-1].astype(np.float64)
    pts, valid = backproject_depth(centres, depth, K_small, T_cam_obj)
    pts, valid = np.asarray(pts), np.asarray(valid)
    np.testing.assert_array_equal(valid, depth[rc[:, 0], rc[:, 1]] > 0)
    ref_obj, ref_hit = backproject_to_box(centres, K_small, T_cam_obj, _spec(size).bbox_triangles_obj())
    np.testing.assert_array_equal(np.asarray(ref_hit), valid)
    np.testing.assert_allclose(pts[valid], np.asarray(ref_obj)[valid], atol=1e-6)
    # Off-centre (< 0.5 px): the depth of the nearest pixel along the ray through the point itself.
    jittered = centres + rng.uniform(-0.49, 0.49, (N_RAYS, 2))
    pts, valid = backproject_depth(jittered, depth, K_small, T_cam_obj)
    z = depth[rc[:, 0], rc[:, 1]]
    ray = np.concatenate([(jittered - K_small[:2, 2]) / K_small[0, 0], np.ones((N_RAYS, 1))], -1)
    ref = (ray * z[:, None] - T_cam_obj[:3, 3]) @ T_cam_obj[:3, :3]
    np.testing.assert_array_equal(np.asarray(valid), z > 0)
    np.testing.assert_allclose(np.asarray(pts)[z > 0], ref[z > 0], atol=1e-12)
    # Bilinear against scipy's order-1 interpolation, where all four neighbours are valid.
    points_px = rng.uniform([0, 0], [63, 47], (N_RAYS, 2))
    pts, valid = backproject_depth(points_px, depth, K_small, T_cam_obj, interpolation="bilinear")
    pts, valid = np.asarray(pts), np.asarray(valid)
    c0, r0 = np.floor(points_px[:, 0]).astype(int), np.floor(points_px[:, 1]).astype(int)
    c1, r1 = np.minimum(c0 + 1, 63), np.minimum(r0 + 1, 47)
    all4 = (depth[r0, c0] > 0) & (depth[r0, c1] > 0) & (depth[r1, c0] > 0) & (depth[r1, c1] > 0)
    np.testing.assert_array_equal(valid, all4)
    z = scipy.ndimage.map_coordinates(depth, [points_px[:, 1], points_px[:, 0]], order=1)
    ray = np.concatenate([(points_px - K_small[:2, 2]) / K_small[0, 0], np.ones((N_RAYS, 1))], -1)
    ref = (ray * z[:, None] - T_cam_obj[:3, 3]) @ T_cam_obj[:3, :3]
    np.testing.assert_allclose(pts[valid], ref[valid], atol=1e-9)
    # Outside the image, NaN pixels (placed among valid ones, same compiled shape): invalid, zeros.
    odd = points_px.copy()
    odd[:4] = [[-1.0, 5.0], [64.2, 3.0], [np.nan, 2.0], [10.0, 1e9]]
    for interpolation in ("nearest", "bilinear"):
        p, v = backproject_depth(odd, depth, K_small, T_cam_obj, interpolation=interpolation)
        assert not np.any(np.asarray(v)[:4]) and np.all(np.asarray(p)[:4] == 0.0)
        assert np.all(np.isfinite(np.asarray(p)))
    far = float(np.median(depth[depth > 0]))
    p, v = backproject_depth(points_px, depth, K_small, T_cam_obj, max_depth=far)
    d_nearest = depth[np.floor(points_px[:, 1] + 0.5).astype(int), np.floor(points_px[:, 0] + 0.5).astype(int)]
    np.testing.assert_array_equal(np.asarray(v), (d_nearest > 0) & (d_nearest <= far))


# ---------------------------------------------------------------------------------------------
# float32.


_FLOAT32_SCRIPT = textwrap.dedent(
    """
    import numpy as np, jax
    assert not jax.config.jax_enable_x64
    from jaxreorient.perception import PoseStatus, RansacConfig, backproject_to_box, epnp, ransac_epnp
    from scipy.spatial.transform import Rotation
    K = np.array([[1600.0, 0, 511.5], [0, 1600.0, 511.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    R = Rotation.random(random_state=rng).as_matrix()
    t = np.array([0.02, -0.03, 0.9]) - R @ np.full(3, 0.1)
    P = rng.uniform(0, 0.2, (128, 3))
    X = P @ R.T + t
    uv = X[:, :2] / X[:, 2:] * 1600 + 511.5 + rng.normal(0, 1.0, (128, 2))
    uv[:40] = rng.uniform(0, 1023, (40, 2))
    mask = np.arange(128) < 110
    rot_err = lambda Ra: np.degrees(Rotation.from_matrix(R.T @ np.asarray(Ra, np.float64)).magnitude())
    R_e, t_e, status_e, _ = epnp(P, uv, K, np.arange(128) >= 40)  # the shape RANSAC's final fit compiles
    assert int(status_e) == PoseStatus.OK
    assert R_e.dtype == np.float32 and rot_err(R_e) < 0.5, rot_err(R_e)
    est = ransac_epnp(P, uv, K, jax.random.key(0), mask=mask)
    assert bool(est.ok) and rot_err(est.R) < 0.5, (PoseStatus(int(est.status)), rot_err(est.R))
    assert est.R.shape == (3, 3) and est.inliers.shape == (128,)  # the unbatched path
    est3 = ransac_epnp(P, uv, K, jax.random.key(0), RansacConfig(minimal_solver="p3p"), mask=mask)
    assert bool(est3.ok) and rot_err(est3.R) < 0.5, (PoseStatus(int(est3.status)), rot_err(est3.R))
    few = np.arange(128) < 60  # 20 inliers among 60: w^5 = 0.004 needs ~3400 hypotheses
    greedy = ransac_epnp(P, uv, K, jax.random.key(1), RansacConfig(confidence=1 - 1e-6), mask=few)
    assert int(greedy.num_hypotheses) == 1000 and bool(greedy.ok), greedy  # capped at max_iters
    P_bad, uv_bad = P.copy(), uv.copy()
    P_bad[50, 1], uv_bad[60, 0] = np.nan, np.inf
    bad = ransac_epnp(P_bad, uv_bad, K, jax.random.key(0), mask=mask)
    assert int(bad.status) == PoseStatus.NON_FINITE_INPUT
    assert all(np.all(np.isfinite(np.asarray(x, np.float64))) for x in jax.tree_util.tree_leaves(bad))
    line = np.stack([np.linspace(0, 0.2, 128)] * 3, -1)
    col = ransac_epnp(line, uv, K, jax.random.key(0), mask=mask)
    assert int(col.status) == PoseStatus.DEGENERATE and np.all(np.isfinite(np.asarray(col.R)))
    tri = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], np.float64) * 0.2
    T = np.eye(4); T[:3, 3] = [-0.05, -0.05, 0.8]
    p, hit = backproject_to_box(np.array([[511.5, 511.5], [0.0, 0.0], [np.nan, 1.0]]), K, T, tri)
    assert bool(hit[0]) and not bool(hit[1]) and not bool(hit[2]) and np.all(np.isfinite(p))
    print("float32 ok", rot_err(est.R))
    """
)


@pytest.fixture(scope="module", autouse=True)
def _float32_subprocess(request):
    """Start the float32 check when this module's first test runs, so its compiles overlap ours
    (x64 is process-wide, hence a subprocess); ``test_float32_runs_without_nan`` collects it."""
    if not any(item.name == "test_float32_runs_without_nan" for item in request.session.items):
        yield None
        return
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    proc = subprocess.Popen(
        [sys.executable, "-c", _FLOAT32_SCRIPT], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    yield proc
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


def test_float32_runs_without_nan(_float32_subprocess):
    """With x64 off (JAX's default, and the library's outside tests), EPnP, RANSAC and the
    back-projection stay finite and accurate (the script above, run in a subprocess)."""
    out, err = _float32_subprocess.communicate(timeout=300)
    assert _float32_subprocess.returncode == 0, err[-3000:]
    assert "float32 ok" in out

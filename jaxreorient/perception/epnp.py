"""EPnP (Lepetit, Moreno-Noguer, Fua, IJCV 2009) in JAX, and a Levenberg–Marquardt pose refinement.

The algorithm follows OpenCV's ``modules/calib3d/src/epnp.cpp`` step for step (control points
from the centroid and PCA, barycentric coordinates, the 2N x 12 matrix ``M``, the null space of
``M^T M``, the linearised beta approximations, five Gauss–Newton steps on the betas, the lowest
mean reprojection error wins), with three additions:

* the paper's planar case: three control points, a 2N x 9 ``M`` and three distance constraints.
  :func:`epnp` solves both the general and the planar layout and the lower reprojection error
  chooses, so no planarity threshold decides; RANSAC's minimal samples solve one layout,
  picked by their flatness (one solve instead of two);
* the paper's N = 1 closed-form beta (OpenCV keeps only its three linearisations);
* per-correspondence weights (a 0/1 mask pads a problem to a fixed N).

Everything is NaN-free: degenerate input (too few or coincident points, zero weights) yields a
finite, meaningless pose. :func:`epnp` says so in its result's ``status`` (a :class:`PoseStatus`,
also inside ``jit``); the kernels leave the status to their callers (RANSAC computes its own).

Besides the public entry points, the kernels that :mod:`jaxreorient.perception.p3p`,
:mod:`~jaxreorient.perception.ransac` and :mod:`~jaxreorient.perception.triangulate` build on are
public here (:func:`epnp_single`, :func:`epnp_batch`, :func:`refine_single`, :func:`refine_batch`,
:func:`pixel_errors`, :func:`camera_coords`, :func:`squared_pixel_errors`, :func:`mean_pixel_error`,
:func:`normalise_pixels`, :func:`tiny_divisor`) together with the input checks
(:func:`check_correspondences`, :func:`check_intrinsics`, :func:`float_dtype`); the package face
:mod:`jaxreorient.perception` exports only the entry points.
"""

from __future__ import annotations

import enum
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient import _jax_setup
from jaxreorient._jax_setup import full_precision
from jaxreorient.geometry import exp_so3, project_orthonormal

__all__ = [
    "PoseStatus",
    "EpnpResult",
    "epnp",
    "project_points",
    "refine_pose",
    "check_correspondences",
    "check_intrinsic_values",
    "check_intrinsics",
    "float_dtype",
    "epnp_single",
    "epnp_batch",
    "refine_batch",
    "refine_single",
    "pixel_errors",
    "camera_coords",
    "mean_pixel_error",
    "squared_pixel_errors",
    "normalise_pixels",
    "tiny_divisor",
    "is_degenerate",
    "input_status",
    "MIN_EPNP_CORRESPONDENCES",
]


class PoseStatus(enum.IntEnum):
    """Outcome of a pose estimate (``EpnpResult.status``, ``PoseEstimate.status``; int32 inside
    programs). When several apply, the one reported is, first to last: NON_FINITE_INPUT,
    TOO_FEW_CORRESPONDENCES, DEGENERATE, NO_CONSENSUS."""

    OK = 0
    """A determined pose (RANSAC: supported by at least ``min_correspondences`` inliers)."""
    TOO_FEW_CORRESPONDENCES = 1
    """Fewer valid correspondences than the solver needs (:func:`epnp`: 4; RANSAC:
    ``min_correspondences``, and at least ``sample_size``)."""
    DEGENERATE = 2
    """The valid object points (or their pixels) are coincident or collinear: pose not determined
    (RANSAC draws no hypotheses)."""
    NO_CONSENSUS = 3
    """RANSAC only: the final pose has fewer than ``min_correspondences`` inliers."""
    NON_FINITE_INPUT = 4
    """A correspondence not masked out (mask true, weight not 0), a weight, or ``K`` holds NaN or
    inf (the pose uses the finite rows)."""


MIN_EPNP_CORRESPONDENCES = 4
"""Fewest valid correspondences for which :func:`epnp` reports a determined pose."""


class EpnpResult(NamedTuple):
    """What :func:`epnp` returns (a host-side record of arrays; every field has the batch shape
    ``...`` first). ``R, t = result[:2]`` gives the pose alone."""

    R: jax.Array
    """(..., 3, 3) ``R_cam_obj``, a proper rotation, always finite."""
    t: jax.Array
    """(..., 3) ``t_cam_obj`` metres, always finite."""
    status: jax.Array
    """(...,) int32 :class:`PoseStatus` code: OK, NON_FINITE_INPUT, TOO_FEW_CORRESPONDENCES or
    DEGENERATE. Where it is not OK the pose is arbitrary (NON_FINITE_INPUT: solved from the finite
    rows alone)."""
    ok: jax.Array
    """(...,) bool: ``status == PoseStatus.OK``."""

# Control-point pairs whose distances constrain the betas, and the products beta_a beta_b in
# OpenCV's column order [B11 B12 B22 B13 B23 B33 B14 B24 B34 B44] of L.
_PAIRS_A = np.array([0, 0, 0, 1, 1, 2], np.int32)
_PAIRS_B = np.array([1, 2, 3, 2, 3, 3], np.int32)
_MONOMIALS = [(a, b) for b in range(4) for a in range(b + 1)]
_MONO_A = np.array([a for a, _ in _MONOMIALS], np.int32)
_MONO_B = np.array([b for _, b in _MONOMIALS], np.int32)
_MONO_FACTOR = np.where(_MONO_A == _MONO_B, 1.0, 2.0)
# The planar layout drops control point 3: only pairs (0,1), (0,2), (1,2) and three betas remain.
_PLANAR_PAIRS = np.array([1.0, 1.0, 0.0, 1.0, 0.0, 0.0])
_PLANAR_BETAS = np.array([1.0, 1.0, 1.0, 0.0])
_GAUSS_NEWTON_STEPS = 5  # as OpenCV's epnp::gauss_newton


def tiny_divisor(dtype) -> float:
    """The smallest magnitude the kernels divide by for a float ``dtype``: the square root of its
    smallest normal number (about 1e-154 in float64, 1e-19 in float32), so a quotient or a square
    stays finite; denominators below it are clamped to it."""
    return float(np.finfo(dtype).tiny) ** 0.5


def _cholesky_solve(A: jax.Array, b: jax.Array) -> jax.Array:
    """Solve ``A x = b`` for a small symmetric positive-definite (n, n) ``A`` by an unrolled
    Cholesky factorisation (scalar arithmetic XLA fuses into a few kernels: cheaper on a CPU than
    a LAPACK call or a loop over pivots for n = 6); pivots are clamped positive, so the result
    stays finite."""
    n = A.shape[-1]
    tiny = tiny_divisor(A.dtype)
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = jnp.sqrt(jnp.maximum(A[j, j] - sum(L[j][k] * L[j][k] for k in range(j)), tiny))
        L[j][j] = d
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / d
    y = []
    for i in range(n):
        y.append((b[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return jnp.stack(x)


def _solve_ls(A: jax.Array, b: jax.Array) -> jax.Array:
    """Least squares ``min |A x - b|`` for a small (m, n) ``A`` through ridge-damped normal
    equations; the damping (relative to the trace) keeps a rank-deficient ``A`` finite and gives
    all-zero columns a zero solution."""
    AtA = A.T @ A
    eps = jnp.finfo(A.dtype).eps
    ridge = eps * jnp.trace(AtA) + tiny_divisor(A.dtype)
    x = _cholesky_solve(AtA + ridge * jnp.eye(A.shape[1], dtype=A.dtype), A.T @ b)
    return jnp.where(jnp.isfinite(x), x, 0.0)


def _intrinsics(K: jax.Array):
    fx, fy = K[0, 0], K[1, 1]
    fx = jnp.where(jnp.abs(fx) > 0, fx, 1.0)
    fy = jnp.where(jnp.abs(fy) > 0, fy, 1.0)
    return fx, fy, K[0, 1], K[0, 2], K[1, 2]


def normalise_pixels(points_px: jax.Array, K: jax.Array) -> jax.Array:
    """(N, 2) pixels -> (N, 2) normalised image coordinates (unitless), the first two entries
    of ``K^-1 [u, v, 1]`` for the (3, 3) intrinsics ``K`` (skew allowed; a zero focal length is
    replaced by 1, so the result stays finite). A kernel: traceable, no validation."""
    fx, fy, skew, cx, cy = _intrinsics(K)
    y = (points_px[:, 1] - cy) / fy
    x = (points_px[:, 0] - cx - skew * y) / fx
    return jnp.stack([x, y], axis=-1)


def _project(points_obj: jax.Array, R: jax.Array, t: jax.Array, K: jax.Array):
    """Pinhole projection of (N, 3) points; returns (N, 2) pixels and (N,) camera depths. Depths
    below a tiny positive floor are clamped for the division, so points behind the camera land
    far away (large error) instead of producing inf."""
    if _jax_setup.fused_small_products():
        # RANSAC scores thousands of hypotheses at once; on a GPU a batched matmul this thin is a
        # separate cuBLAS call that XLA cannot fuse with the division and distance that follow.
        X_cam = jnp.sum(points_obj[:, None, :] * R[None, :, :], axis=-1) + t
    else:
        X_cam = points_obj @ R.T + t
    z = X_cam[:, 2]
    z_safe = jnp.maximum(z, tiny_divisor(z.dtype))
    x, y = X_cam[:, 0] / z_safe, X_cam[:, 1] / z_safe
    u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
    v = K[1, 1] * y + K[1, 2]
    return jnp.stack([u, v], axis=-1), z


def project_points(points_obj: jax.Array, R_cam_obj: jax.Array, t_cam_obj: jax.Array, K: jax.Array) -> jax.Array:
    """Project object points into the image (OpenCV pinhole, no distortion). A kernel: call it
    inside your own jit/vmap.

    Args:
      points_obj: (N, 3) metres, object frame.
      R_cam_obj: (3, 3), t_cam_obj: (3,) metres: the object's pose in the camera.
      K: (3, 3) intrinsics.

    Returns:
      (N, 2) pixels. Points at or behind the camera centre get a finite, far-away position.
    """
    return _project(points_obj, R_cam_obj, t_cam_obj, K)[0]


def pixel_errors(points_obj, points_px, R, t, K):
    """Reprojection errors of one pose (a kernel: traceable, vmap it for many).

    Args:
      points_obj: (N, 3) metres, object frame; points_px: (N, 2) pixels.
      R: (3, 3), t: (3,) metres: the object's pose in the camera. K: (3, 3) intrinsics.

    Returns:
      (N,) Euclidean reprojection errors in pixels (zero-safe norm; a non-finite one becomes a
      huge finite value) and (N,) camera depths in metres (non-positive: at or behind the camera,
      where the error is large but finite).
    """
    proj, z = _project(points_obj, R, t, K)
    d = proj - points_px
    sq = jnp.sum(d * d, axis=-1)
    return jnp.sqrt(jnp.where(jnp.isfinite(sq), sq, jnp.finfo(sq.dtype).max)), z


def camera_coords(points_obj, R, t):
    """The (N,) x, y, z camera coordinates of (N, 3) object points under ``R`` (3, 3), ``t`` (3,),
    as three elementwise sums (a kernel). Unlike ``points_obj @ R.T``, a thin product that a CPU
    runs as a separate library call, these fuse with whatever follows (the projection, a
    threshold, a sum), on every backend: 8-9x faster for RANSAC's scoring on a CPU
    (``docs/benchmarks.md``, single frame)."""
    P0, P1, P2 = points_obj[..., 0], points_obj[..., 1], points_obj[..., 2]
    return [R[i, 0] * P0 + R[i, 1] * P1 + R[i, 2] * P2 + t[i] for i in range(3)]


def squared_pixel_errors(points_obj, points_px, R, t, K):
    """(N,) squared reprojection errors (pixels^2) of one pose (a kernel): the squares of
    :func:`pixel_errors`, elementwise (:func:`camera_coords`); a non-finite one becomes the dtype's
    largest value."""
    X, Y, Z = camera_coords(points_obj, R, t)
    z = jnp.maximum(Z, tiny_divisor(Z.dtype))
    x, y = X / z, Y / z
    du = K[0, 0] * x + K[0, 1] * y + K[0, 2] - points_px[:, 0]
    dv = K[1, 1] * y + K[1, 2] - points_px[:, 1]
    sq = du * du + dv * dv
    return jnp.where(jnp.isfinite(sq), sq, jnp.finfo(sq.dtype).max)


def mean_pixel_error(points_obj, points_px, R, t, K, w, W_safe):
    """Weighted mean Euclidean reprojection error (pixels) of one pose (a kernel): (N, 3) metres,
    (N, 2) pixels, R (3, 3), t (3,) metres, K (3, 3), weights w (N,) summing to ``W_safe`` -> ().
    The value of :func:`pixel_errors` averaged, elementwise (:func:`camera_coords`)."""
    err = jnp.sqrt(squared_pixel_errors(points_obj, points_px, R, t, K))
    return (err @ w) / W_safe  # a dot: XLA's CPU reductions over N are slower


# ----------------------------------------------------------------------------------------------
# The kernel: one EPnP problem.


def _betas_linearised_sqrt(b: jax.Array) -> jax.Array:
    """OpenCV's find_betas_approx_1: ``b = [B11, B1k...]`` -> ``beta1 = sqrt|B11|``,
    ``beta_k = B1k / beta1`` with the sign of B11 absorbed."""
    sgn = jnp.where(b[0] < 0, -1.0, 1.0)
    beta0 = jnp.sqrt(jnp.abs(b[0]))
    beta0_safe = jnp.where(beta0 > 0, beta0, 1.0)
    rest = jnp.where(beta0 > 0, sgn * b[1:] / beta0_safe, 0.0)
    return jnp.concatenate([beta0[None], rest])


def _betas_two(b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """OpenCV's find_betas_approx_2 on ``b = [B11, B12, B22, ...]`` -> (beta1, beta2)."""
    sgn = jnp.where(b[0] < 0, -1.0, 1.0)
    beta0 = jnp.sqrt(jnp.abs(b[0]))
    beta1 = jnp.sqrt(jnp.maximum(sgn * b[2], 0.0))
    beta0 = jnp.where(b[1] < 0, -beta0, beta0)
    return beta0, beta1


def _initial_betas(L, rho, dv0, pair_w, beta_w) -> jax.Array:
    """(4, 4) starting betas, one row per approximation: N = 1 (the paper's closed form) and
    OpenCV's three linearisations (approx_1: [B11 B12 B13 B14], approx_2: [B11 B12 B22],
    approx_3: [B11 B12 B22 B13 B23]). ``L`` (6, 10) and ``rho`` (6,) have their unused pairs
    zeroed by ``pair_w``; ``beta_w`` zeroes beta 4 in the planar layout, which turns approx_1 into
    the planar N = 3 linearisation [B11 B12 B13] and makes approx_2 the exact planar N = 2."""
    zero = jnp.zeros((), L.dtype)
    # N = 1: beta = sum |v_i - v_j| |c_i - c_j| / sum |v_i - v_j|^2 (paper, Sec. 3.3).
    norm_dv0 = jnp.sqrt(jnp.sum(dv0 * dv0, axis=-1)) * pair_w
    den = jnp.sum(norm_dv0 * norm_dv0)
    beta_1 = jnp.sum(norm_dv0 * jnp.sqrt(jnp.maximum(rho, 0.0))) / jnp.where(den > 0, den, 1.0)
    n1 = jnp.stack([beta_1, zero, zero, zero])
    # One batched least-squares solve for the three linearisations, unused columns zeroed (the
    # ridge gives them a zero solution): [B11 B12 B13 B14], [B11 B12 B22], [B11 B12 B22 B13 B23].
    z6 = jnp.zeros_like(rho)
    systems = jnp.stack(
        [
            jnp.stack([L[:, 0], L[:, 1], L[:, 3], L[:, 6] * beta_w[3], z6], axis=-1),
            jnp.stack([L[:, 0], L[:, 1], L[:, 2], z6, z6], axis=-1),
            L[:, :5],
        ]
    )
    b4, b3, b5 = jax.vmap(_solve_ls, in_axes=(0, None))(systems, rho)
    n4 = _betas_linearised_sqrt(b4[:4]) * beta_w
    b0, b1 = _betas_two(b3)
    n2 = jnp.stack([b0, b1, zero, zero])
    b0, b1 = _betas_two(b5)
    b2 = jnp.where(jnp.abs(b0) > 0, b5[3] / jnp.where(jnp.abs(b0) > 0, b0, 1.0), 0.0)
    n3 = jnp.stack([b0, b1, b2, zero])
    return jnp.stack([n1, n4, n2, n3])


def _gauss_newton_betas(betas, dv, rho, pair_w, beta_w):
    """OpenCV's epnp::gauss_newton: minimise sum_p (|sum_k beta_k dv_kp|^2 - rho_p)^2 over the
    betas, five steps. ``dv`` (4, 6, 3) null-vector control-point differences, ``rho`` (6,)."""

    def step(_, b):
        diff = jnp.einsum("k,kpd->pd", b, dv)  # (6, 3) camera-frame control-point differences
        r = (rho - jnp.sum(diff * diff, axis=-1)) * pair_w
        J = 2.0 * jnp.einsum("kpd,pd->pk", dv, diff) * pair_w[:, None] * beta_w
        return b + _solve_ls(J, r) * beta_w

    return jax.lax.fori_loop(0, _GAUSS_NEWTON_STEPS, step, betas, unroll=_jax_setup.unroll_small_loops())


def _layout(planar, P, xy, w, W, c0, axes, scales, points_px, K, two_betas_only: bool = False):
    """Candidate poses of one control-point layout: four control points (general) or, when
    ``planar`` (a traced bool), the paper's three in the plane of the two main axes.

    Both layouts share one 12-column ``M``: in the planar one the fourth control point has zero
    barycentric weight everywhere, and a penalty on its three columns keeps it out of the four
    smallest eigenvectors, which are then exactly those of the planar 2N x 9 problem.

    ``two_betas_only`` (static): only the two-beta solution (OpenCV's approx_2), for minimal
    5-point samples, whose null space is exactly two-dimensional, so the other approximations
    (which use eigenvectors outside it) add cost and no accuracy.

    Returns (A, 3, 3) rotations, (A, 3) translations and (A,) weighted mean pixel errors, one per
    beta approximation (A = 4, or 1 with ``two_betas_only``).
    """
    dtype = P.dtype
    pair_w = jnp.where(planar, jnp.asarray(_PLANAR_PAIRS, dtype), 1.0)
    beta_w = jnp.where(planar, jnp.asarray(_PLANAR_BETAS, dtype), 1.0)
    c_obj = jnp.concatenate([c0[None], c0[None] + (axes * scales).T], axis=0)  # (4, 3)
    a_rest = ((P - c0) @ axes) / scales  # (N, 3): CC^-1 in closed form, the axes are orthonormal
    a_rest = a_rest * beta_w[1:]
    alphas = jnp.concatenate([1.0 - jnp.sum(a_rest, axis=-1, keepdims=True), a_rest], axis=-1)
    alphas = jnp.where(w[:, None] > 0, alphas, 0.0)

    # Each correspondence gives two rows of M: alpha_j * [1, 0, -x] and alpha_j * [0, 1, -y], so
    # M^T M = sum_n w_n (alpha_n alpha_n^T) kron Q_n with Q_n = [[1, 0, -x], [0, 1, -y], [-x, -y,
    # x^2 + y^2]]: four weighted sums of alpha alpha^T (one (4, N) x (N, 16) product) instead of
    # the 2N x 12 matrix M (which dominated EPnP's time on N points on a CPU).
    x, y = xy[:, 0], xy[:, 1]
    n = P.shape[0]
    q = jnp.stack([w, w * x, w * y, w * (x * x + y * y)])  # (4, N)
    qa = (q[:, None, :] * alphas.T[None, :, :]).reshape(16, n)  # [(q, j), n], n contiguous
    S1, Sx, Sy, Sr = (qa @ alphas).reshape(4, 4, 4)
    Z4 = jnp.zeros_like(S1)
    blocks = jnp.stack([jnp.stack([S1, Z4, -Sx]), jnp.stack([Z4, S1, -Sy]), jnp.stack([-Sx, -Sy, Sr])])
    MtM = blocks.transpose(2, 0, 3, 1).reshape(12, 12)  # [(j, a), (k, b)] = sum w a_j a_k Q[a, b]
    penalty = jnp.where(planar, 2.0 * jnp.trace(MtM) + 1.0, 0.0)
    MtM = MtM + penalty * jnp.diag(jnp.repeat(1.0 - beta_w, 3))
    _, evecs = jnp.linalg.eigh(MtM)  # ascending: the first columns span the null space
    V = evecs[:, :4].T.reshape(4, 4, 3)

    dv = V[:, _PAIRS_A] - V[:, _PAIRS_B]  # (4, 6, 3)
    d_obj = c_obj[_PAIRS_A] - c_obj[_PAIRS_B]
    rho = jnp.sum(d_obj * d_obj, axis=-1) * pair_w
    dots = jnp.einsum("apd,bpd->pab", dv, dv)  # (6, 4, 4)
    L = dots[:, _MONO_A, _MONO_B] * jnp.asarray(_MONO_FACTOR, dtype) * pair_w[:, None]  # (6, 10)

    if two_betas_only:
        b0, b1 = _betas_two(_solve_ls(jnp.stack([L[:, 0], L[:, 1], L[:, 2]], axis=-1), rho))
        zero = jnp.zeros((), dtype)
        betas0 = jnp.stack([b0, b1, zero, zero])[None]
    else:
        betas0 = _initial_betas(L, rho, dv[0], pair_w, beta_w)
    refine_betas = jax.vmap(_gauss_newton_betas, in_axes=(0, None, None, None, None))
    betas = refine_betas(betas0, dv, rho, pair_w, beta_w)
    W_safe = jnp.where(W > 0, W, 1.0)
    # The camera points are linear in the control points, p_cam = alphas @ c_cam, so the sums the
    # pose needs are sums over the alphas, taken once for all beta solutions.
    D = jnp.where(w[:, None] > 0, P - c0, 0.0)
    w_alpha = w @ alphas  # (4,) sum_n w_n alpha_n
    G = alphas.T @ (w[:, None] * D)  # (4, 3) sum_n w_n alpha_n (P_n - c0)^T
    w_D = w @ D  # (3,) zero up to rounding (c0 is the weighted centroid)

    def pose(b):
        c_cam = jnp.einsum("k,kcd->cd", b, V)  # (4, 3) control points in the camera
        # The null space fixes c_cam up to sign: take the one that puts the points in front.
        c_cam = jnp.where(w_alpha @ c_cam[:, 2] < 0, -c_cam, c_cam)
        pc0 = (w_alpha @ c_cam) / W_safe
        H = c_cam.T @ G - pc0[:, None] * w_D[None, :]  # sum_n w_n (p_cam_n - pc0) (P_n - c0)^T
        R = project_orthonormal(H)  # Kabsch: argmax_R tr(R^T H) over SO(3)
        t = pc0 - R @ c0
        return R, t, mean_pixel_error(P, points_px, R, t, K, w, W_safe)

    return jax.vmap(pose)(betas)


# Minimal samples flatter than this (smallest over largest principal spread) use the planar layout.
_SAMPLE_PLANAR_RATIO = 1e-2


def epnp_single(points_obj, points_px, K, weights, both_layouts: bool = True, two_betas_only: bool = False):
    """One EPnP problem, the kernel of :func:`epnp` (traceable, no validation: vmap it).

    Args:
      points_obj: (N, 3) metres, object frame; points_px: (N, 2) pixels; K: (3, 3) intrinsics.
      weights: (N,) non-negative weights (0 for padding); rows with NaN/inf are ignored.
      both_layouts: static. Solve the general and the planar layout and keep the lower error;
        otherwise (RANSAC's minimal samples: one solve instead of two) pick the layout by the
        points' flatness.
      two_betas_only: static. Only the two-beta solution (OpenCV's approx_2), for 5-point
        samples, whose null space is exactly two-dimensional.

    Returns:
      ``R`` (3, 3), ``t`` (3,) metres (object to camera) and the weighted mean pixel error (); for
      an unsolvable problem the identity, zero and the dtype's largest value. Always finite.
    """
    dtype = points_obj.dtype
    finite = (
        jnp.all(jnp.isfinite(points_obj), -1) & jnp.all(jnp.isfinite(points_px), -1) & jnp.isfinite(weights)
    )
    w = jnp.where(finite, jnp.maximum(weights, 0.0), 0.0).astype(dtype)
    P = jnp.where(finite[:, None], points_obj, 0.0)
    uv = jnp.where(finite[:, None], points_px, 0.0)
    K = jnp.where(jnp.isfinite(K), K, jnp.eye(3, dtype=dtype))
    xy = normalise_pixels(uv, K)

    W = jnp.sum(w)
    W_safe = jnp.where(W > 0, W, 1.0)
    c0 = jnp.sum(w[:, None] * P, axis=0) / W_safe  # weighted centroid: control point 0
    D = jnp.where(w[:, None] > 0, P - c0, 0.0)
    cov = jnp.einsum("n,ni,nj->ij", w, D, D) / W_safe
    evals, evecs = jnp.linalg.eigh(cov)
    evals, axes = evals[::-1], evecs[:, ::-1]  # principal axes, largest spread first
    scales = jnp.sqrt(jnp.maximum(evals, 0.0))
    # A flat direction (planar, collinear or coincident points) still needs a distinct control
    # point so the barycentric coordinates stay finite; the planar branch does not use it.
    floor = jnp.maximum(1e-4 * scales[0], tiny_divisor(dtype))
    scales = jnp.maximum(scales, floor)

    if both_layouts:
        # Both layouts; the reprojection error, not a planarity threshold, chooses.
        layouts = jax.vmap(_layout, in_axes=(0,) + (None,) * 9)
        Rs, ts, errs = layouts(jnp.array([False, True]), P, xy, w, W, c0, axes, scales, uv, K)
        Rs, ts, errs = Rs.reshape(-1, 3, 3), ts.reshape(-1, 3), errs.reshape(-1)
    else:
        planar = jnp.sqrt(jnp.maximum(evals[2], 0.0)) <= _SAMPLE_PLANAR_RATIO * scales[0]
        Rs, ts, errs = _layout(planar, P, xy, w, W, c0, axes, scales, uv, K, two_betas_only)
    ok = jnp.isfinite(errs) & jnp.all(jnp.isfinite(Rs), (-2, -1)) & jnp.all(jnp.isfinite(ts), -1)
    errs = jnp.where(ok, errs, jnp.inf)
    onehot = jnp.arange(errs.shape[0]) == jnp.argmin(errs)
    R = jnp.sum(jnp.where(onehot[:, None, None], Rs, 0.0), axis=0)
    t = jnp.sum(jnp.where(onehot[:, None], ts, 0.0), axis=0)
    err = jnp.min(errs)
    good = jnp.any(onehot & ok)
    R = jnp.where(good, R, jnp.eye(3, dtype=dtype))
    t = jnp.where(good, t, jnp.zeros(3, dtype))
    return R, t, jnp.where(good, err, jnp.finfo(dtype).max)


def is_degenerate(points: jax.Array, w: jax.Array) -> jax.Array:
    """Whether the (N, d) ``points`` with weights ``w`` (N,) (0: unused) are coincident or collinear
    (a kernel: traceable, vmap it): their second principal spread is below 1e-4 of the first (or
    below sqrt(8 eps) of it where that is larger: 1e-3 in float32), or at the rounding level of
    their coordinates (64 eps times their largest magnitude), which catches coincident points whose
    spreads are rounding noise. No points counts as degenerate."""
    dtype = points.dtype
    used = w > 0
    W = jnp.sum(jnp.where(used, w, 0.0))
    c = jnp.sum(jnp.where(used[:, None], w[:, None] * points, 0.0), axis=0) / jnp.maximum(W, tiny_divisor(dtype))
    D = jnp.where(used[:, None], points - c, 0.0)
    cov = jnp.einsum("n,ni,nj->ij", jnp.where(used, w, 0.0), D, D) / jnp.maximum(W, tiny_divisor(dtype))
    s = jnp.sqrt(jnp.maximum(jnp.linalg.eigvalsh(cov)[::-1], 0.0))
    scale = jnp.max(jnp.where(used[:, None], jnp.abs(points), 0.0))
    noise = 64.0 * jnp.finfo(dtype).eps * scale + tiny_divisor(dtype)
    # The covariance's entries are rounded to eps times its largest eigenvalue, so a spread under
    # sqrt(eps) of the first is rounding: in float32 collinear points gave 2e-4 on one CPU, and
    # under 1e-4 on another.
    relative = max(1e-4, float(np.sqrt(8.0 * jnp.finfo(dtype).eps)))
    return (s[1] <= relative * s[0]) | (s[1] <= noise)


def input_status(points_obj, points_px, K, weights, min_count) -> jax.Array:
    """The :class:`PoseStatus` (int32) that the input alone decides, for one problem (a kernel:
    traceable, vmap it): NON_FINITE_INPUT where a weight, a row of non-zero weight, or ``K``
    holds NaN or inf; else TOO_FEW_CORRESPONDENCES below ``min_count`` finite rows of positive weight;
    else DEGENERATE when those rows' object points or pixels are coincident or collinear
    (:func:`is_degenerate`); else OK.

    Args:
      points_obj: (N, 3) metres; points_px: (N, 2) pixels; K: (3, 3); weights: (N,) (0: unused).
      min_count: () fewest valid rows (traced or static).
    """
    dtype = points_obj.dtype
    weights = weights.astype(dtype)
    finite_rows = jnp.all(jnp.isfinite(points_obj), -1) & jnp.all(jnp.isfinite(points_px), -1)
    K_finite = jnp.all(jnp.isfinite(K))
    non_finite = jnp.any((weights != 0) & ~finite_rows) | ~jnp.all(jnp.isfinite(weights)) | ~K_finite
    valid = (weights > 0) & jnp.isfinite(weights) & finite_rows
    wv = valid.astype(dtype)
    P = jnp.where(valid[:, None], points_obj, 0.0)
    xy = normalise_pixels(jnp.where(valid[:, None], points_px, 0.0), jnp.where(K_finite, K, jnp.eye(3, dtype=dtype)))
    too_few = jnp.sum(valid, dtype=jnp.int32) < jnp.asarray(min_count, jnp.int32)
    degenerate = is_degenerate(P, wv) | is_degenerate(xy, wv)
    status = jnp.where(degenerate, jnp.int32(PoseStatus.DEGENERATE), jnp.int32(PoseStatus.OK))
    status = jnp.where(too_few, jnp.int32(PoseStatus.TOO_FEW_CORRESPONDENCES), status)
    return jnp.where(non_finite, jnp.int32(PoseStatus.NON_FINITE_INPUT), status)


@jax.jit
def _input_status_batch(points_obj, points_px, K, weights):
    return jax.vmap(input_status, in_axes=(0, 0, None, 0, None))(
        points_obj, points_px, K, weights, MIN_EPNP_CORRESPONDENCES
    )


@jax.jit
def epnp_batch(points_obj, points_px, K, weights):
    """:func:`epnp_single` (both layouts) over a batch, jit-compiled: (B, N, 3) metres, (B, N, 2)
    pixels, (3, 3) shared ``K``, (B, N) weights -> R (B, 3, 3), t (B, 3) metres, mean pixel errors
    (B,). No validation (that is :func:`epnp`'s)."""
    return jax.vmap(epnp_single, in_axes=(0, 0, None, 0))(points_obj, points_px, K, weights)


# ----------------------------------------------------------------------------------------------
# Levenberg–Marquardt on the reprojection error.


_LM_STEP_TOL = 1e-6
"""Levenberg–Marquardt stops once a step moves the rotation by at most this many radians and
the translation by at most this fraction of its length (converged: Gauss–Newton's next step
would be far smaller still)."""


def refine_single(R, t, points_obj, points_px, K, weights, iters: int):
    """LM over (rotation increment omega, translation) with R <- exp(omega) R. Steps that do not
    lower the weighted squared pixel error are rejected (damping x10), accepted ones relax it; at
    most ``iters`` steps, fewer once a step is below :data:`_LM_STEP_TOL` (on a CPU a
    ``while_loop`` ends there; on accelerators the unrolled steps after it change nothing, so the
    result is the same). The normal equations are summed from elementwise Jacobian rows (no
    2N x 6 matrix product through a library call)."""
    dtype = points_obj.dtype
    finite = (
        jnp.all(jnp.isfinite(points_obj), -1) & jnp.all(jnp.isfinite(points_px), -1) & jnp.isfinite(weights)
    )
    w = jnp.where(finite, jnp.maximum(weights, 0.0), 0.0).astype(dtype)
    P = jnp.where(finite[:, None], points_obj, 0.0)
    uv = jnp.where(finite[:, None], points_px, 0.0)
    fx, fy, skew, cx, cy = K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]
    tiny = tiny_divisor(dtype)

    def residuals(R0, t0):
        X, Y, Z = camera_coords(P, R0, t0)
        front = Z > tiny
        iz = 1.0 / jnp.maximum(Z, tiny)  # behind the camera: far away, large but finite
        x, y = X * iz, Y * iz
        return fx * x + skew * y + cx - uv[:, 0], fy * y + cy - uv[:, 1], x, y, iz, front

    def cost(R0, t0):
        ru, rv = residuals(R0, t0)[:2]
        # where, not a product: a zero-weight row's residual may overflow (junk padding).
        c = jnp.sum(jnp.where(w > 0, w * (ru * ru + rv * rv), 0.0))
        return jnp.where(jnp.isfinite(c), c, jnp.inf)

    def normal_equations(R0, t0):
        """J^T W J (6, 6) and J^T W r (6,) at zero for X = exp(omega) R0 P + t0 + dt."""
        ru, rv, x, y, iz, front = residuals(R0, t0)
        Xr = camera_coords(P, R0, jnp.zeros(3, dtype))  # dX/domega = -[X_rot]x, dX/ddt = I
        # Points at or behind the camera (clamped in the projection) contribute no gradient.
        iz = jnp.where(front, iz, 0.0)
        zero = jnp.zeros_like(iz)
        du = [fx * iz, skew * iz, -(fx * x + skew * y) * iz]  # d u / d X
        dv = [zero, fy * iz, -fy * y * iz]

        def rows(a):  # d residual / d (omega, dt): (X_rot x a, a)
            return [Xr[1] * a[2] - Xr[2] * a[1], Xr[2] * a[0] - Xr[0] * a[2], Xr[0] * a[1] - Xr[1] * a[0], *a]

        J = jnp.concatenate([jnp.stack(rows(du)), jnp.stack(rows(dv))], axis=1)  # (6, 2N)
        use = jnp.concatenate([w > 0, w > 0])
        J = jnp.where(use[None, :], J, 0.0)
        r = jnp.where(use & jnp.isfinite(jnp.concatenate([ru, rv])), jnp.concatenate([ru, rv]), 0.0)
        Jw = J * jnp.concatenate([w, w])[None, :]
        return Jw @ J.T, Jw @ r

    def step(state):
        R0, t0, lam, c0, done = state
        JtJ, g = normal_equations(R0, t0)
        A = JtJ + lam * jnp.diag(jnp.diag(JtJ)) + tiny * jnp.eye(6, dtype=dtype)
        dx = -_cholesky_solve(A, g)
        dx = jnp.where(jnp.all(jnp.isfinite(dx)), dx, 0.0)
        R1, t1 = exp_so3(dx[:3]) @ R0, t0 + dx[3:]
        c1 = cost(R1, t1)
        accept = (c1 < c0) & ~done
        lam = jnp.clip(jnp.where(accept, lam * 0.1, lam * 10.0), 1e-12, 1e12)
        small = (jnp.max(jnp.abs(dx[:3])) <= _LM_STEP_TOL) & (
            jnp.max(jnp.abs(dx[3:])) <= _LM_STEP_TOL * jnp.sqrt(jnp.sum(t0 * t0)))
        return (jnp.where(accept, R1, R0), jnp.where(accept, t1, t0), jnp.where(done, state[2], lam),
                jnp.where(accept, c1, c0), done | small)

    state = (R, t, jnp.asarray(1e-3, dtype), cost(R, t), jnp.bool_(False))
    if _jax_setup.unroll_small_loops() and iters <= 16:
        for _ in range(iters):
            state = step(state)
    else:
        state = jax.lax.while_loop(lambda s: (s[5] < iters) & ~s[4], lambda s: (*step(s[:5]), s[5] + 1),
                                   (*state, jnp.int32(0)))
    R, t = state[0], state[1]
    return project_orthonormal(R), t


@functools.partial(jax.jit, static_argnames=("iters",))
def refine_batch(R, t, points_obj, points_px, K, weights, iters):
    """Levenberg–Marquardt pose refinement over a batch, jit-compiled, the core of
    :func:`refine_pose` without its validation: R (B, 3, 3), t (B, 3) metres, points_obj
    (B, N, 3) metres, points_px (B, N, 2) pixels, (3, 3) shared ``K``, weights (B, N), ``iters``
    (static) -> refined R (B, 3, 3) (orthonormalised), t (B, 3)."""
    return jax.vmap(refine_single, in_axes=(0, 0, 0, 0, None, 0, None))(
        R, t, points_obj, points_px, K, weights, iters
    )


# ----------------------------------------------------------------------------------------------
# Public entry points: validate in Python, then call the jitted batch core.


def _concrete(x) -> np.ndarray | None:
    """``x`` as a float64 numpy array, or None while it is being traced."""
    try:
        return np.asarray(x, dtype=np.float64)
    except jax.errors.TracerArrayConversionError:
        return None


def check_intrinsic_values(K: np.ndarray) -> None:
    """Raise a ``ValueError`` unless the (3, 3) float64 ``K`` is a finite pinhole matrix: upper
    triangular, positive focal lengths, last row [0, 0, 1] (numpy only: no device transfer, which
    costs a per-frame caller noticeable time)."""
    if not np.all(np.isfinite(K)):
        raise ValueError(f"K contains NaN or inf: {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or np.any(K[1, 0] != 0) or np.any(K[2] != [0, 0, 1]):
        raise ValueError(
            f"K must be upper-triangular with positive focal lengths and last row [0, 0, 1], got {K.tolist()}"
        )


def check_intrinsics(K) -> jax.Array:
    """Validate a (3, 3) pinhole ``K`` (shape always; values when concrete) and return it as an array."""
    K_given = K
    K = jnp.asarray(K)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    if not jnp.issubdtype(K.dtype, jnp.number) or jnp.issubdtype(K.dtype, jnp.complexfloating):
        raise ValueError(f"K must be real-valued, got dtype {K.dtype}")
    Kn = _concrete(K_given)  # the given values, not rounded to JAX's default precision
    if Kn is not None:
        check_intrinsic_values(Kn)
    return K


def check_correspondences(points_obj, points_px, weights=None, weights_name: str = "weights"):
    """Validate (..., N, 3) object points, (..., N, 2) pixels and optional (..., N) weights.

    Returns the three as arrays (weights defaulting to ones) and the batch shape.
    """
    points_obj = jnp.asarray(points_obj)
    points_px = jnp.asarray(points_px)
    for name, a in (("points_obj", points_obj), ("points_px", points_px)):
        if not jnp.issubdtype(a.dtype, jnp.number) or jnp.issubdtype(a.dtype, jnp.complexfloating):
            raise ValueError(f"{name} must be real-valued, got dtype {a.dtype}")
    if points_obj.ndim < 2 or points_obj.shape[-1] != 3:
        raise ValueError(f"points_obj must have shape (..., N, 3), got {points_obj.shape}")
    if points_px.shape != points_obj.shape[:-1] + (2,):
        raise ValueError(
            f"points_px must have shape {points_obj.shape[:-1] + (2,)} to match points_obj "
            f"{points_obj.shape}, got {points_px.shape}"
        )
    if 0 in points_obj.shape[:-1]:
        raise ValueError(f"need at least one problem and one correspondence slot, got points_obj {points_obj.shape}")
    if weights is None:
        weights = jnp.ones(points_obj.shape[:-1], dtype=bool)
    weights = jnp.asarray(weights)
    if weights.shape != points_obj.shape[:-1]:
        raise ValueError(
            f"{weights_name} must have shape {points_obj.shape[:-1]} to match points_obj, got {weights.shape}"
        )
    if not (jnp.issubdtype(weights.dtype, jnp.number) or weights.dtype == jnp.bool_):
        raise ValueError(f"{weights_name} must be bool or numeric, got dtype {weights.dtype}")
    return points_obj, points_px, weights, points_obj.shape[:-2]


def float_dtype(*arrays):
    """The floating dtype the kernels compute in for these arrays: their common result type with
    Python ``float`` (the widest float among them; JAX's default float if none is floating)."""
    return jnp.result_type(float, *[a.dtype for a in arrays])


@full_precision
def epnp(points_obj, points_px, K, weights=None) -> EpnpResult:
    """EPnP pose from 2-D/3-D correspondences (jit-compiled; one compile per shape).

    Args:
      points_obj: (..., N, 3) metres, points in the object frame. At least 4 valid rows, not
        coincident or collinear, for a determined pose; non-planar minimal samples work best with
        N >= 6.
      points_px: (..., N, 2) pixels, OpenCV convention (pixel centres at integer coordinates).
      K: (3, 3) intrinsics (shared by the batch).
      weights: (..., N) non-negative weights, or a bool/0-1 mask for padded slots; ``None`` means
        all ones. Rows with weight 0 are ignored; rows holding NaN/inf are left out of the solve
        too, but unless masked out (weight 0) they make the status NON_FINITE_INPUT.

    Returns:
      :class:`EpnpResult` ``(R, t, status, ok)``: ``R`` (..., 3, 3) ``R_cam_obj``, a proper
      rotation, and ``t`` (..., 3) ``t_cam_obj`` metres, mapping object points into the camera
      (``x_cam = R x_obj + t``), always finite; ``status`` (...,) :class:`PoseStatus` and ``ok``.
      Bad input is a status, never an exception, also inside ``jit``: NON_FINITE_INPUT (a row not
      masked out holds NaN or inf), TOO_FEW_CORRESPONDENCES (fewer than 4 valid rows), DEGENERATE
      (the valid object points or their pixels are coincident or collinear); the pose is then
      arbitrary (for NON_FINITE_INPUT, the solve of the finite rows).

    Raises:
      ValueError: wrong shapes or dtypes, or a concrete ``K`` that is not a finite pinhole matrix.
    """
    points_obj, points_px, weights, batch = check_correspondences(points_obj, points_px, weights)
    K = check_intrinsics(K)
    dtype = float_dtype(points_obj, points_px, K)
    n = points_obj.shape[-2]
    flat = (
        points_obj.astype(dtype).reshape(-1, n, 3),
        points_px.astype(dtype).reshape(-1, n, 2),
        K.astype(dtype),
        weights.astype(dtype).reshape(-1, n),
    )
    R, t, _ = epnp_batch(*flat)
    status = _input_status_batch(*flat).reshape(batch)
    return EpnpResult(R.reshape(*batch, 3, 3), t.reshape(*batch, 3), status, status == PoseStatus.OK)


def refine_pose(R_cam_obj, t_cam_obj, points_obj, points_px, K, weights=None, iters: int = 10):
    """Levenberg–Marquardt refinement of a pose on the squared reprojection error (jit-compiled).

    Args:
      R_cam_obj: (..., 3, 3) initial rotation; t_cam_obj: (..., 3) initial translation (metres).
      points_obj: (..., N, 3) metres; points_px: (..., N, 2) pixels; K: (3, 3).
      weights: (..., N) per-correspondence weights or 0/1 inlier mask (``None``: all ones).
      iters: most LM iterations (static); fewer once a step moves the pose by under 1e-6 (radians,
        and that fraction of ``|t|``).

    Returns:
      Refined ``(R_cam_obj (..., 3, 3), t_cam_obj (..., 3))``; never worse in weighted squared
      error than the initial pose (rejected steps leave it unchanged), always finite.
    """
    points_obj, points_px, weights, batch = check_correspondences(points_obj, points_px, weights)
    K = check_intrinsics(K)
    R_cam_obj, t_cam_obj = jnp.asarray(R_cam_obj), jnp.asarray(t_cam_obj)
    if R_cam_obj.shape != (*batch, 3, 3) or t_cam_obj.shape != (*batch, 3):
        raise ValueError(
            f"R_cam_obj and t_cam_obj must have shapes {(*batch, 3, 3)} and {(*batch, 3)}, "
            f"got {R_cam_obj.shape} and {t_cam_obj.shape}"
        )
    if not isinstance(iters, int) or iters < 0:
        raise ValueError(f"iters must be a non-negative int, got {iters!r}")
    dtype = float_dtype(points_obj, points_px, K, R_cam_obj, t_cam_obj)
    n = points_obj.shape[-2]
    R, t = refine_batch(
        R_cam_obj.astype(dtype).reshape(-1, 3, 3),
        t_cam_obj.astype(dtype).reshape(-1, 3),
        points_obj.astype(dtype).reshape(-1, n, 3),
        points_px.astype(dtype).reshape(-1, n, 2),
        K.astype(dtype),
        weights.astype(dtype).reshape(-1, n),
        iters,
    )
    return R.reshape(*batch, 3, 3), t.reshape(*batch, 3)

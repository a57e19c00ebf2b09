"""Lambda Twist P3P (Persson and Nordberg, ECCV 2018) in JAX: the pose from three 2-D/3-D pairs.

A minimal solver for RANSAC hypotheses (``RansacConfig(minimal_solver="p3p")``) that is nothing
but arithmetic: no eigendecomposition, SVD or linear solve from a library, no loop with a
data-dependent length, so a batch of thousands of samples compiles to a few fused elementwise
kernels on an accelerator (EPnP's minimal solve needs two small eigendecompositions and an SVD per
sample). Three correspondences give up to four poses; the caller picks one with further points.

The steps follow the paper: the three distance constraints on the depths ``lambda_i`` as two
quadratic forms ``D1``, ``D2``; a real root ``gamma`` of the cubic ``det(D1 + gamma D2) = 0``
(closed form, one Newton step) makes ``D0 = D1 + gamma D2`` a degenerate conic, a pair of planes
through the origin, found from its two non-zero eigenvalues (the third is known to be zero); each
plane gives a quadratic in the ratio of two depths; five Newton steps on the three original
constraints polish the depths; the rotation follows from the difference vectors in closed form.
The formulation with ``b_ij = y_i . y_j`` and the choice of which depth to eliminate (by the larger
plane coefficient) follow the corrections in PoseLib's implementation (V. Larsson).

:func:`p3p_single` (the kernel on bearing vectors) and :func:`pixel_bearings` are public for
RANSAC's hypothesis loop (:mod:`jaxreorient.perception.ransac`), which calls them on points it has
already sanitised.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxreorient import _jax_setup
from jaxreorient._jax_setup import full_precision
from jaxreorient.perception.epnp import (
    check_correspondences,
    check_intrinsics,
    float_dtype,
    normalise_pixels,
    tiny_divisor,
)

__all__ = ["p3p", "p3p_single", "pixel_bearings"]

_REFINE_STEPS = 5
# R = Y X^-1 is a rotation only to rounding; beyond this many eps off orthonormal it is garbage
# from an ill-conditioned triple, not a pose.
_ORTHONORMAL_TOL = 1e5


def _safe_div(a, b):
    """a / b with b = 0 (or subnormal) replaced by a tiny number of the same sign: finite."""
    tiny = jnp.asarray(tiny_divisor(jnp.result_type(a, b)), jnp.result_type(a, b))
    return a / jnp.where(jnp.abs(b) > tiny, b, jnp.where(b < 0, -tiny, tiny))


def _vdot(a, b):
    """Dot product over the last axis: products and sums on accelerators (no ``dot_general``, so
    XLA fuses it with its neighbours; :func:`jaxreorient._jax_setup.fused_small_products`)."""
    if _jax_setup.fused_small_products():
        return jnp.sum(a * b, axis=-1)
    return jnp.einsum("...i,...i->...", a, b)


def _matmul3(A, B):
    """(..., 3, 3) @ (..., 3, 3), in the form :func:`_vdot` chooses."""
    if _jax_setup.fused_small_products():
        return jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)
    return A @ B


def _matvec(M, v):
    """(..., 3, 3) @ (..., 3), in the form :func:`_vdot` chooses."""
    if _jax_setup.fused_small_products():
        return jnp.sum(M * v[..., None, :], axis=-1)
    return jnp.einsum("...ij,...j->...i", M, v)


def _det3(M):
    """Determinant of (..., 3, 3)."""
    return jnp.sum(M[..., 0, :] * jnp.cross(M[..., 1, :], M[..., 2, :]), axis=-1)


def _cofactor3(M):
    """Cofactor matrix of (..., 3, 3): ``C[i, j] = (-1)^(i+j) minor(i, j)``, ``adj = C^T``."""
    r0, r1, r2 = M[..., 0, :], M[..., 1, :], M[..., 2, :]
    return jnp.stack([jnp.cross(r1, r2), jnp.cross(r2, r0), jnp.cross(r0, r1)], axis=-2)


def _cubic_real_root(c2, c1, c0):
    """One real root of ``g^3 + c2 g^2 + c1 g + c0`` (Cardano with one real root, else the largest
    of three by the trigonometric form), then one Newton step."""
    a = c1 - c2 * c2 / 3.0
    b = (2.0 * c2 * c2 * c2 - 9.0 * c2 * c1) / 27.0 + c0
    disc = b * b / 4.0 + a * a * a / 27.0
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    g_one = jnp.cbrt(-0.5 * b + sq) + jnp.cbrt(-0.5 * b - sq)
    # disc <= 0 implies a <= 0; a == 0 there only for a triple root (b == 0 too).
    a_neg = jnp.minimum(a, -jnp.finfo(jnp.result_type(a)).tiny)
    arg = jnp.clip(1.5 * b / a_neg * jnp.sqrt(-3.0 / a_neg), -1.0, 1.0)
    g_three = 2.0 * jnp.sqrt(-a_neg / 3.0) * jnp.cos(jnp.arccos(arg) / 3.0)
    g = jnp.where(disc > 0, g_one, g_three) - c2 / 3.0
    f = ((g + c2) * g + c1) * g + c0
    df = (3.0 * g + 2.0 * c2) * g + c1
    step = _safe_div(f, df)
    return jnp.where(jnp.isfinite(step), g - step, g)


def _sym_eigvec(M, sig):
    """Unit eigenvector of the symmetric (3, 3) ``M`` for its eigenvalue ``sig``: the longest cross
    product of two rows of ``M - sig I`` (orthogonal to the row space, whatever its rank-2 rows)."""
    A = M - sig * jnp.eye(3, dtype=M.dtype)
    cands = jnp.stack([jnp.cross(A[0], A[1]), jnp.cross(A[0], A[2]), jnp.cross(A[1], A[2])])
    n2 = jnp.sum(cands * cands, axis=-1)
    v = cands[jnp.argmax(n2)]
    return v * jax.lax.rsqrt(jnp.maximum(jnp.max(n2), jnp.finfo(M.dtype).tiny))


def _refine_depths(lam, y, a):
    """Newton steps on the three constraints ``|l_i y_i - l_j y_j|^2 = a_ij`` (pairs 12, 13, 23)
    for the depths ``lam`` (3,), unit rays ``y`` (3, 3) rows. The residuals are formed from the
    difference vectors, not from ``l_i^2 + l_j^2 - 2 b_ij l_i l_j``, whose cancellation (rays a
    few degrees apart: ``b_ij`` near 1) costs float32 most of its digits. Non-finite steps are
    skipped. Steps are not required to lower the residual: from a rough float32 start that held
    Newton back and lost the true pose more often (``docs/benchmarks.md``, pose estimation on the
    GPU, P3P's checks); a step that ends far off (near a singular Jacobian) gives depths or a
    rotation the caller's checks reject."""
    pairs = ((0, 1), (0, 2), (1, 2))

    def residuals(lam):
        d = [lam[i] * y[i] - lam[j] * y[j] for i, j in pairs]  # (3,) each
        return d, jnp.stack([_vdot(dk, dk) for dk in d]) - jnp.stack(a)

    def step(_, lam):
        d, r = residuals(lam)
        zero = jnp.zeros_like(lam[0])
        # d r_ij / d l_i = 2 y_i . d_ij, d r_ij / d l_j = -2 y_j . d_ij.
        J = 2.0 * jnp.stack([
            jnp.stack([_vdot(y[0], d[0]), -_vdot(y[1], d[0]), zero]),
            jnp.stack([_vdot(y[0], d[1]), zero, -_vdot(y[2], d[1])]),
            jnp.stack([zero, _vdot(y[1], d[2]), -_vdot(y[2], d[2])]),
        ])
        delta = _matvec(jnp.swapaxes(_cofactor3(J), -1, -2), r)  # adj(J) r; divided by det(J) below
        new = lam - _safe_div(delta, _det3(J))
        return jnp.where(jnp.all(jnp.isfinite(new)), new, lam)

    return jax.lax.fori_loop(0, _REFINE_STEPS, step, lam, unroll=True)


def p3p_single(points_obj, bearings):
    """Lambda Twist for one triple (a kernel: traceable, no finiteness checks; vmap it).

    Args:
      points_obj: (3, 3) object points, metres, one per row.
      bearings: (3, 3) unit bearing vectors in the camera frame, one per row
        (:func:`pixel_bearings`).

    Returns:
      ``R`` (4, 3, 3), ``t`` (4, 3) metres and ``valid`` (4,) bool: up to four poses with
      ``lambda_i y_i = R X_i + t`` at positive depths ``lambda_i``. Invalid slots hold the identity
      and zero (always finite).
    """
    dtype = points_obj.dtype
    X0, X1, X2 = points_obj[0], points_obj[1], points_obj[2]
    y = bearings
    dX12, dX13, dX23 = X0 - X1, X0 - X2, X1 - X2
    a12, a13, a23 = jnp.sum(dX12 * dX12), jnp.sum(dX13 * dX13), jnp.sum(dX23 * dX23)
    b12, b13, b23 = _vdot(y[0], y[1]), _vdot(y[0], y[2]), _vdot(y[1], y[2])
    zero = jnp.zeros((), dtype)

    # Homogeneous forms lam^T D lam = 0 from pairs of the constraints (a23 * eq12 - a12 * eq23 and
    # a23 * eq13 - a13 * eq23).
    D1 = jnp.array([[a23, -a23 * b12, zero], [-a23 * b12, a23 - a12, a12 * b23], [zero, a12 * b23, -a12]])
    D2 = jnp.array([[a23, zero, -a23 * b13], [zero, -a13, a13 * b23], [-a23 * b13, a13 * b23, a23 - a13]])
    # det(D1 + g D2) = c3 g^3 + c2 g^2 + c1 g + c0: c1 = <D2, cof(D1)>, c2 = <D1, cof(D2)>.
    c3 = _det3(D2)
    c2 = jnp.sum(D1 * _cofactor3(D2))
    c1 = jnp.sum(D2 * _cofactor3(D1))
    c0 = _det3(D1)
    gamma = _cubic_real_root(_safe_div(c2, c3), _safe_div(c1, c3), _safe_div(c0, c3))
    D0 = D1 + gamma * D2

    # D0 has eigenvalues (sig1, sig2, 0); sig1 sig2 < 0 for a real plane pair.
    p1 = -jnp.trace(D0)
    p0 = D0[0, 0] * D0[1, 1] + D0[0, 0] * D0[2, 2] + D0[1, 1] * D0[2, 2] - D0[0, 1] ** 2 - D0[0, 2] ** 2 - D0[1, 2] ** 2
    disc = jnp.sqrt(jnp.maximum(0.25 * p1 * p1 - p0, 0.0))
    s_a, s_b = -0.5 * p1 + disc, -0.5 * p1 - disc
    sig1 = jnp.where(jnp.abs(s_a) >= jnp.abs(s_b), s_a, s_b)
    sig2 = jnp.where(jnp.abs(s_a) >= jnp.abs(s_b), s_b, s_a)
    e1, e2 = _sym_eigvec(D0, sig1), _sym_eigvec(D0, sig2)
    ratio = -_safe_div(sig2, sig1)
    planes_ok = ratio >= 0.0
    s = jnp.sqrt(jnp.maximum(ratio, 0.0))

    def depth_pairs(sign):
        """The two solutions on the plane u . lam = 0, u = e1 - sign s e2: (2, 3) depths, (2,) ok."""
        u = e1 - sign * s * e2
        switch = jnp.abs(u[0]) < jnp.abs(u[1])
        # lam1 = w0 lam2 + w1 lam3 (tau = lam3 / lam2), or, when u[0] is the smaller, lam2 = w0 lam1
        # + w1 lam3 (tau = lam3 / lam1); substituted into a13 eq12 - a12 eq13, resp. a13 eq23 - a23 eq13.
        w0 = jnp.where(switch, -_safe_div(u[0], u[1]), -_safe_div(u[1], u[0]))
        w1 = jnp.where(switch, -_safe_div(u[2], u[1]), -_safe_div(u[2], u[0]))
        qa = jnp.where(switch, -a13 * w1 * w1 + 2.0 * a13 * b23 * w1 - a13 + a23,
                       (a13 - a12) * w1 * w1 + 2.0 * a12 * b13 * w1 - a12)
        qb = jnp.where(switch, 2.0 * a13 * b23 * w0 - 2.0 * a23 * b13 - 2.0 * a13 * w0 * w1,
                       -2.0 * a13 * b12 * w1 + 2.0 * a12 * b13 * w0 - 2.0 * w0 * w1 * (a12 - a13))
        qc = jnp.where(switch, -a13 * w0 * w0 + a23, (a13 - a12) * w0 * w0 - 2.0 * a13 * b12 * w0 + a13)
        qdisc = qb * qb - 4.0 * qa * qc
        # A double root comes out slightly negative in rounding: accept it within a relative margin.
        real = qdisc >= -1e3 * jnp.finfo(dtype).eps * (qb * qb + jnp.abs(4.0 * qa * qc))
        q = -0.5 * (qb + jnp.where(qb >= 0, 1.0, -1.0) * jnp.sqrt(jnp.maximum(qdisc, 0.0)))
        taus = jnp.stack([_safe_div(q, qa), _safe_div(qc, q)])

        def depths(tau):
            b_first = jnp.where(switch, b13, b23)
            a_first = jnp.where(switch, a13, a23)
            l_first = jnp.sqrt(jnp.maximum(_safe_div(a_first, tau * (tau - 2.0 * b_first) + 1.0), 0.0))
            l3 = tau * l_first
            l_other = w0 * l_first + w1 * l3
            lam = jnp.where(switch, jnp.stack([l_first, l_other, l3]), jnp.stack([l_other, l_first, l3]))
            return lam, (tau > 0) & (l_other >= 0) & (l_first > 0)

        lams, ok = jax.vmap(depths)(taus)
        return lams, ok & real & planes_ok

    lam_p, ok_p = depth_pairs(1.0)
    lam_n, ok_n = depth_pairs(-1.0)
    lams = jnp.concatenate([lam_p, lam_n])  # (4, 3)
    valid = jnp.concatenate([ok_p, ok_n])
    lams = jax.vmap(_refine_depths, in_axes=(0, None, None))(lams, y, (a12, a13, a23))

    # R [dX12 dX13 dX12 x dX13] = [v1 v2 v1 x v2], v1 = l1 y1 - l2 y2, v2 = l1 y1 - l3 y3.
    Xm = jnp.stack([dX12, dX13, jnp.cross(dX12, dX13)], axis=-1)
    det_X = _det3(Xm)
    X_inv = _cofactor3(Xm).T / jnp.where(det_X != 0, det_X, 1.0)

    def pose(lam):
        v1 = lam[0] * y[0] - lam[1] * y[1]
        v2 = lam[0] * y[0] - lam[2] * y[2]
        Y = jnp.stack([v1, v2, jnp.cross(v1, v2)], axis=-1)
        R = _matmul3(Y, X_inv)
        return R, lam[0] * y[0] - _matvec(R, X0)

    Rs, ts = jax.vmap(pose)(lams)
    eps = jnp.finfo(dtype).eps
    # det_X = |dX12 x dX13|^2 = a12 a13 sin^2(angle at X0): nearly collinear points (sin^2 below
    # 1e3 eps: 0.6 deg in float32) determine no pose, and their R = Y X^-1 is huge.
    determined = det_X > 1e3 * eps * a12 * a13
    RtR = jnp.sum(Rs[:, :, :, None] * Rs[:, :, None, :], axis=1)  # (4, 3, 3) R^T R
    orthonormal = jnp.max(jnp.abs(RtR - jnp.eye(3, dtype=dtype)), axis=(-2, -1)) < _ORTHONORMAL_TOL * eps
    finite = jnp.all(jnp.isfinite(Rs), axis=(-2, -1)) & jnp.all(jnp.isfinite(ts), axis=-1)
    in_front = jnp.all(lams > 0, axis=-1)  # checked again: refinement moves the depths
    valid = valid & finite & determined & orthonormal & in_front
    Rs = jnp.where(valid[:, None, None], Rs, jnp.eye(3, dtype=dtype))
    ts = jnp.where(valid[:, None], ts, 0.0)
    return Rs, ts, valid


def pixel_bearings(points_px, K):
    """(N, 2) pixels and (3, 3) intrinsics -> (N, 3) unit rays (bearing vectors) in the camera
    frame, ``K^-1 [u, v, 1]`` normalised (a kernel: traceable, no validation)."""
    xy = normalise_pixels(points_px, K)
    ray = jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], axis=-1)
    return ray * jax.lax.rsqrt(jnp.sum(ray * ray, axis=-1, keepdims=True))


def _p3p_px_single(points_obj, points_px, K):
    """One triple from pixels: (3, 3), (3, 2), (3, 3) -> R (4, 3, 3), t (4, 3), valid (4,)."""
    finite = jnp.all(jnp.isfinite(points_obj)) & jnp.all(jnp.isfinite(points_px)) & jnp.all(jnp.isfinite(K))
    P = jnp.where(finite, points_obj, 0.0)
    K = jnp.where(jnp.isfinite(K), K, jnp.eye(3, dtype=K.dtype))
    Rs, ts, valid = p3p_single(P, pixel_bearings(jnp.where(finite, points_px, 0.0), K))
    return Rs, ts, valid & finite


@jax.jit
def _p3p_batch(points_obj, points_px, K):
    return jax.vmap(_p3p_px_single, in_axes=(0, 0, None))(points_obj, points_px, K)


@full_precision
def p3p(points_obj, points_px, K):
    """All poses that map three object points onto three pixels (Lambda Twist; jit-compiled).

    Args:
      points_obj: (..., 3, 3) metres: three points (rows) in the object frame, not collinear.
      points_px: (..., 3, 2) pixels (OpenCV convention).
      K: (3, 3) intrinsics (shared by the batch).

    Returns:
      ``R_cam_obj`` (..., 4, 3, 3), ``t_cam_obj`` (..., 4, 3) metres and ``valid`` (..., 4) bool:
      up to four solutions with the points in front of the camera (``x_cam = R x_obj + t``), in no
      particular order; invalid slots hold the identity and zero. Degenerate or non-finite input
      gives no valid slot, never NaN.
    """
    points_obj, points_px, _, batch = check_correspondences(points_obj, points_px)
    if points_obj.shape[-2] != 3:
        raise ValueError(f"p3p takes exactly three correspondences, got points_obj {points_obj.shape}")
    K = check_intrinsics(K)
    dtype = float_dtype(points_obj, points_px, K)
    R, t, valid = _p3p_batch(
        points_obj.astype(dtype).reshape(-1, 3, 3), points_px.astype(dtype).reshape(-1, 3, 2), K.astype(dtype)
    )
    return R.reshape(*batch, 4, 3, 3), t.reshape(*batch, 4, 3), valid.reshape(*batch, 4)

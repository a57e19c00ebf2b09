"""Rotations and rigid transforms in JAX.

Conventions (``docs/design.md``):

* ``T_a_b`` (..., 4, 4) maps points in frame b to frame a; ``R_a_b`` (..., 3, 3) likewise.
* Roll, pitch, yaw: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, the intrinsic Z-Y'-X'' sequence
  (scipy ``Rotation.from_euler("ZYX", [yaw, pitch, roll])``). Angles in radians, ordered
  ``(roll, pitch, yaw)`` in arrays.
* Quaternions are ``wxyz`` (MuJoCo's order), and the name says so.
* Every JAX function accepts arbitrary leading batch dimensions and is NaN-free in value and
  gradient at its singular points (zero angle, gimbal lock) by the double-``where`` pattern.

The host-side validators :func:`check_rotation` and :func:`check_rigid` are the library's one
check of user-given rotations and poses: every public entry point calls them outside jit, and
they raise ``ValueError`` naming the argument.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "rot_x",
    "rot_y",
    "rot_z",
    "rpy_to_matrix",
    "matrix_to_rpy",
    "geodesic_angle",
    "exp_so3",
    "log_so3",
    "skew",
    "make_T",
    "quat_wxyz_from_matrix",
    "matrix_from_quat_wxyz",
    "check_rotation",
    "check_rigid",
    "check_rpy",
    "is_traced",
    "invert_T",
    "transform_points",
    "project_orthonormal",
    "project_orthonormal_np",
    "exp_so3_np",
]


def _safe_norm(v: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm whose gradient at zero is zero instead of NaN."""
    sq = jnp.sum(v * v, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _safe_atan2(y: jax.Array, x: jax.Array) -> jax.Array:
    """``atan2`` that returns 0 with a zero gradient at (0, 0) instead of a NaN gradient."""
    zero = (y == 0) & (x == 0)
    return jnp.where(zero, 0.0, jnp.arctan2(jnp.where(zero, 0.0, y), jnp.where(zero, 1.0, x)))


def rot_x(angle: jax.Array) -> jax.Array:
    """Rotation about x. ``angle`` (...,) radians -> (..., 3, 3)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape(*jnp.shape(c), 3, 3)


def rot_y(angle: jax.Array) -> jax.Array:
    """Rotation about y. ``angle`` (...,) radians -> (..., 3, 3)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(*jnp.shape(c), 3, 3)


def rot_z(angle: jax.Array) -> jax.Array:
    """Rotation about z. ``angle`` (...,) radians -> (..., 3, 3)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(*jnp.shape(c), 3, 3)


def is_traced(x) -> bool:
    """True while ``x`` is a JAX tracer (inside ``jit``, ``vmap``, ``grad``...), where values cannot
    be checked; the public functions here validate only concrete input."""
    return isinstance(x, jax.core.Tracer)


def check_rpy(rpy, name: str = "rpy") -> np.ndarray:
    """``rpy`` as float64 ``(..., 3)`` finite angles (radians), or a ``ValueError`` naming ``name``."""
    a = np.asarray(rpy, dtype=np.float64) if _numeric(rpy) else None
    if a is None:
        raise ValueError(f"{name} must be (..., 3) (roll, pitch, yaw) angles in radians, got {rpy!r}")
    if a.ndim < 1 or a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3) (roll, pitch, yaw), got {a.shape}")
    bad = ~np.all(np.isfinite(a), axis=-1)
    if np.any(bad):
        raise ValueError(f"{name} contains NaN or inf{_where(bad)}: angles must be finite radians")
    return a


def rpy_to_matrix(rpy: jax.Array) -> jax.Array:
    """Roll, pitch, yaw to a rotation matrix.

    Args:
      rpy: (..., 3) ``(roll, pitch, yaw)`` in radians.

    Returns:
      (..., 3, 3) ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

    Raises:
      ValueError: concrete (not traced) ``rpy`` of the wrong shape or with NaN or inf
        (:func:`check_rpy`); traced input is not checked.
    """
    if not is_traced(rpy):
        check_rpy(rpy, "rpy")
    rpy = jnp.asarray(rpy)
    return rot_z(rpy[..., 2]) @ rot_y(rpy[..., 1]) @ rot_x(rpy[..., 0])


def matrix_to_rpy(R: jax.Array) -> jax.Array:
    """Rotation matrix to ``(roll, pitch, yaw)``, the inverse of :func:`rpy_to_matrix`.

    Pitch lies in [-pi/2, pi/2], roll and yaw in [-pi, pi]. At gimbal lock (pitch = +-pi/2)
    roll is set to zero and yaw carries the whole rotation about the vertical, as scipy
    does. Roll is always recovered from the matrix with yaw already removed, so
    ``rpy_to_matrix(matrix_to_rpy(R)) == R`` to rounding even arbitrarily close to the lock.

    Args:
      R: (..., 3, 3) rotation matrices.

    Returns:
      (..., 3) angles in radians.

    Raises:
      ValueError: concrete (not traced) ``R`` that is not a stack of rotation matrices
        (:func:`check_rotation`); traced input is not checked.
    """
    if not is_traced(R):
        check_rotation(R, "R", batch=True)
    R = jnp.asarray(R)
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20 = R[..., 2, 0]
    cos_pitch = jnp.hypot(r00, r10)
    locked = cos_pitch < 10 * jnp.finfo(R.dtype).eps
    yaw = jnp.where(locked, _safe_atan2(-r01, r11), _safe_atan2(r10, r00))
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    # M = Rz(yaw)^T R = Ry(pitch) Rx(roll): read pitch and roll off M consistently with yaw.
    pitch = _safe_atan2(-r20, cy * r00 + sy * r10)
    roll = _safe_atan2(sy * r02 - cy * r12, cy * r11 - sy * r01)
    return jnp.stack([roll, pitch, yaw], axis=-1)


def skew(v: jax.Array) -> jax.Array:
    """(..., 3) -> (..., 3, 3) cross-product matrix, ``skew(a) @ b == cross(a, b)``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([o, -z, y, z, o, -x, -y, x, o], axis=-1).reshape(*jnp.shape(x), 3, 3)


def _vee_antisym(R: jax.Array) -> jax.Array:
    """(..., 3, 3) -> (..., 3): the axial vector of ``R - R^T`` (= 2 sin(theta) axis)."""
    return jnp.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )


def geodesic_angle(R_a: jax.Array, R_b: jax.Array) -> jax.Array:
    """Angle of the relative rotation ``R_a^T R_b``, in radians in [0, pi].

    Uses ``atan2(sin, cos)`` rather than ``arccos`` so it is accurate near 0 and pi and its
    gradient is finite everywhere (zero at identity).

    Args:
      R_a, R_b: (..., 3, 3) rotation matrices (broadcastable).

    Returns:
      (...,) angles.
    """
    R_rel = jnp.swapaxes(R_a, -1, -2) @ R_b
    cos = 0.5 * (jnp.trace(R_rel, axis1=-2, axis2=-1) - 1.0)
    sin = 0.5 * _safe_norm(_vee_antisym(R_rel))
    return jnp.arctan2(sin, cos)


def exp_so3(omega: jax.Array) -> jax.Array:
    """Rodrigues' formula. ``omega`` (..., 3) axis * angle (radians) -> (..., 3, 3)."""
    omega = jnp.asarray(omega)
    theta_sq = jnp.sum(omega * omega, axis=-1)
    small = theta_sq < 1e-8
    theta_sq_safe = jnp.where(small, 1.0, theta_sq)
    theta = jnp.sqrt(theta_sq_safe)
    a = jnp.where(small, 1.0 - theta_sq / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta_sq / 24.0, (1.0 - jnp.cos(theta)) / theta_sq_safe)
    K = skew(omega)
    eye = jnp.eye(3, dtype=omega.dtype)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def log_so3(R: jax.Array) -> jax.Array:
    """Inverse of :func:`exp_so3`: (..., 3, 3) -> (..., 3) rotation vector, angle in [0, pi].

    Near pi the axis comes from the symmetric part of ``R`` (the antisymmetric part vanishes
    there), with its sign fixed by the antisymmetric part.
    """
    R = jnp.asarray(R)
    cos = jnp.clip(0.5 * (jnp.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    v = _vee_antisym(R)  # 2 sin(theta) axis
    sin = 0.5 * _safe_norm(v)
    theta = jnp.arctan2(sin, cos)

    # Regular branch: axis * theta = v * theta / (2 sin theta).
    small = theta < 1e-4
    sin_safe = jnp.where(small, 1.0, sin)
    scale = jnp.where(small, 0.5 + theta * theta / 12.0, 0.5 * theta / sin_safe)
    omega_regular = scale[..., None] * v

    # Near-pi branch: R + I = 2 a a^T (1 - cos) + ... ; take the largest column.
    near_pi = cos < -0.9
    B = 0.5 * (R + jnp.swapaxes(R, -1, -2)) - cos[..., None, None] * jnp.eye(3, dtype=R.dtype)
    # B = (1 - cos) a a^T: pick the column with the largest diagonal entry.
    diag = jnp.diagonal(B, axis1=-2, axis2=-1)
    k = jnp.argmax(diag, axis=-1)
    col = jnp.take_along_axis(B, k[..., None, None].repeat(3, axis=-1), axis=-2)[..., 0, :]
    col_norm = _safe_norm(col)
    axis = col / jnp.where(col_norm > 0, col_norm, 1.0)[..., None]
    sign = jnp.where(jnp.sum(axis * v, axis=-1) < 0, -1.0, 1.0)
    omega_pi = (sign * theta)[..., None] * axis
    return jnp.where(near_pi[..., None], omega_pi, omega_regular)


def make_T(R: jax.Array, t: jax.Array) -> jax.Array:
    """(..., 3, 3) rotation and (..., 3) translation -> (..., 4, 4) homogeneous transform."""
    R = jnp.asarray(R)
    t = jnp.asarray(t, dtype=R.dtype)
    batch = jnp.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    top = jnp.concatenate(
        [jnp.broadcast_to(R, (*batch, 3, 3)), jnp.broadcast_to(t, (*batch, 3))[..., None]], axis=-1
    )
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=R.dtype), (*batch, 1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def invert_T(T_a_b: jax.Array) -> jax.Array:
    """(..., 4, 4) ``T_a_b`` -> ``T_b_a``, using the rotation's transpose."""
    R = T_a_b[..., :3, :3]
    t = T_a_b[..., :3, 3]
    R_inv = jnp.swapaxes(R, -1, -2)
    return make_T(R_inv, -jnp.einsum("...ij,...j->...i", R_inv, t))


def transform_points(T_a_b: jax.Array, points_b: jax.Array) -> jax.Array:
    """Apply ``T_a_b`` (..., 4, 4) to points (..., N, 3) in frame b; returns (..., N, 3) in a."""
    return jnp.einsum("...ij,...nj->...ni", T_a_b[..., :3, :3], points_b) + T_a_b[..., None, :3, 3]


def project_orthonormal(M: jax.Array) -> jax.Array:
    """Nearest rotation (det +1) to each (..., 3, 3) matrix: ``argmax_R tr(R^T M)`` over SO(3)
    (Kabsch with the reflection correction), by Horn's quaternion method: the unit quaternion is
    the top eigenvector of a symmetric 4 x 4 matrix built from ``M``. Equal to the SVD solution
    ``U diag(1, 1, det(U V^T)) V^T``, and faster on a GPU for large batches, where a batched 4 x 4
    ``eigh`` is cheaper than a batched 3 x 3 SVD (``docs/benchmarks.md``, pose estimation on the
    GPU); the result is orthonormal to rounding whatever ``M``. Non-finite ``M`` gives NaN."""
    S = jnp.swapaxes(M, -1, -2)  # S_ij = sum b_i a_j for M = sum a b^T, R b ~ a
    xx, xy, xz = S[..., 0, 0], S[..., 0, 1], S[..., 0, 2]
    yx, yy, yz = S[..., 1, 0], S[..., 1, 1], S[..., 1, 2]
    zx, zy, zz = S[..., 2, 0], S[..., 2, 1], S[..., 2, 2]
    N = jnp.stack([
        jnp.stack([xx + yy + zz, yz - zy, zx - xz, xy - yx], -1),
        jnp.stack([yz - zy, xx - yy - zz, xy + yx, zx + xz], -1),
        jnp.stack([zx - xz, xy + yx, -xx + yy - zz, yz + zy], -1),
        jnp.stack([xy - yx, zx + xz, yz + zy, -xx - yy + zz], -1),
    ], -2)
    _, evecs = jnp.linalg.eigh(N)
    q = evecs[..., :, 3]  # (w, x, y, z) of the largest eigenvalue
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
    ], -2)


def exp_so3_np(omega: np.ndarray) -> np.ndarray:
    """Host (numpy, float64) twin of :func:`exp_so3` for one rotation vector: Rodrigues' formula,
    ``omega`` (3,) = unit axis * angle (radians) -> (3, 3)."""
    omega = np.asarray(omega, np.float64)
    if omega.shape != (3,) or not np.all(np.isfinite(omega)):
        raise ValueError(f"omega must be a finite (3,) rotation vector, got {omega!r}")
    theta = float(np.linalg.norm(omega))
    if theta < 1e-12:
        return np.eye(3)
    k = omega / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * K @ K


def project_orthonormal_np(M: np.ndarray) -> np.ndarray:
    """Host (numpy, float64) twin of :func:`project_orthonormal`: the nearest rotation (det +1) to
    each (..., 3, 3) matrix, by SVD. For host code that receives float32 device results."""
    U, _, Vt = np.linalg.svd(np.asarray(M, np.float64))
    U[..., :, 2] *= np.where(np.linalg.det(U @ Vt) < 0, -1.0, 1.0)[..., None]
    return U @ Vt


def quat_wxyz_from_matrix(R, xp=jnp):
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of rotations ``R`` (..., 3, 3) -> (..., 4).

    Shepperd's method: of the four candidate forms, the one dividing by the largest quaternion
    magnitude, so it stays accurate near 180 degrees. ``xp`` is ``jax.numpy`` (traceable) or
    ``numpy`` (host code, float64)."""
    R = xp.asarray(R)
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    cands = xp.stack([
        xp.stack([1.0 + tr, r21 - r12, r02 - r20, r10 - r01], -1),
        xp.stack([r21 - r12, 1.0 + r00 - r11 - r22, r01 + r10, r02 + r20], -1),
        xp.stack([r02 - r20, r01 + r10, 1.0 - r00 + r11 - r22, r12 + r21], -1),
        xp.stack([r10 - r01, r02 + r20, r12 + r21, 1.0 - r00 - r11 + r22], -1),
    ], -2)  # (..., 4 candidates, 4)
    k = xp.argmax(xp.stack([tr, r00, r11, r22], -1), axis=-1)
    q = xp.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
    return xp.where(q[..., :1] < 0, -q, q)


def matrix_from_quat_wxyz(quat_wxyz, xp=jnp):
    """Rotations (..., 3, 3) of quaternions ``(w, x, y, z)`` (..., 4), normalised here (a zero
    quaternion gives the identity, so the function is NaN-free). ``xp`` as in
    :func:`quat_wxyz_from_matrix`."""
    q = xp.asarray(quat_wxyz)
    n = xp.linalg.norm(q, axis=-1, keepdims=True)
    ok = n > 1e-12
    identity = xp.asarray([1.0, 0.0, 0.0, 0.0], dtype=q.dtype)
    q = xp.where(ok, q / xp.where(ok, n, 1.0), identity)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.stack([
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


ROTATION_ATOL = 1e-5
"""Default tolerance of :func:`check_rotation` on ``|R^T R - I|``: loose enough for rotations that
come from float32 solves (estimates, plans), tight enough to refuse a scaled or sheared matrix."""


def check_rotation(R, name: str, *, batch: bool = False, atol: float = ROTATION_ATOL) -> np.ndarray:
    """``R`` as float64 rotation(s), or a ``ValueError`` naming ``name`` and what is wrong.

    Args:
      R: (3, 3), or (..., 3, 3) with ``batch``.
      name: the argument's name, as the caller's user knows it.
      atol: largest accepted ``|R^T R - I|`` entry; the determinant must be positive.
    """
    R = np.asarray(R, dtype=np.float64) if _numeric(R) else None
    if R is None:
        raise ValueError(f"{name} must be a (3, 3) rotation matrix of numbers")
    if (R.shape[-2:] != (3, 3) or R.ndim < 2) if batch else R.shape != (3, 3):
        raise ValueError(f"{name} must have shape {'(..., 3, 3)' if batch else '(3, 3)'}, got {R.shape}")
    bad = ~np.all(np.isfinite(R), axis=(-2, -1))
    if np.any(bad):
        raise ValueError(f"{name} contains NaN or inf{_where(bad)}")
    if R.size:
        err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-2, -1))
        det = np.linalg.det(R)
        wrong = (err > atol) | (det <= 0)
        if np.any(wrong):
            i = tuple(int(j) for j in np.argwhere(wrong)[0]) if R.ndim > 2 else ()
            where = f" at {list(i)}" if i else ""
            raise ValueError(f"{name} is not a rotation matrix{where} (|R^T R - I| = {float(err[i]):.2e}, "
                             f"det {float(det[i]):.3g}; a rotation has |R^T R - I| <= {atol:g} and det +1)")
    return R


def check_rigid(T, name: str, *, batch: bool = False, atol: float = ROTATION_ATOL) -> np.ndarray:
    """``T`` as float64 rigid transform(s) (rotation block with det +1, last row ``0 0 0 1``), or a
    ``ValueError`` naming ``name`` and what is wrong.

    Args:
      T: (4, 4), or (..., 4, 4) with ``batch``.
      name: the argument's name.
      atol: as in :func:`check_rotation`, also the tolerance on the last row.
    """
    T = np.asarray(T, dtype=np.float64) if _numeric(T) else None
    if T is None:
        raise ValueError(f"{name} must be a (4, 4) rigid transform of numbers")
    if (T.shape[-2:] != (4, 4) or T.ndim < 2) if batch else T.shape != (4, 4):
        raise ValueError(f"{name} must have shape {'(..., 4, 4)' if batch else '(4, 4)'}, got {T.shape}")
    bad = ~np.all(np.isfinite(T), axis=(-2, -1))
    if np.any(bad):
        raise ValueError(f"{name} contains NaN or inf{_where(bad)}")
    if T.size:
        row_err = np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=-1)
        if np.any(row_err > atol):
            i = tuple(int(j) for j in np.argwhere(row_err > atol)[0])
            raise ValueError(f"{name} is not rigid{' at ' + str(list(i)) if i else ''}: its last row is "
                             f"{T[i + (3,)].tolist()}, expected [0, 0, 0, 1]")
    check_rotation(T[..., :3, :3], f"{name}[..., :3, :3]" if batch else f"{name}[:3, :3]", batch=True, atol=atol)
    return T


def _where(bad: np.ndarray) -> str:
    """Where in a batch the ``bad`` mask (batch shape) is set, for a message ("" unbatched)."""
    if bad.ndim == 0:
        return ""
    idx = np.argwhere(bad)[:10]
    listed = idx[:, 0].tolist() if bad.ndim == 1 else idx.tolist()
    return f" at {'index' if len(listed) == 1 else 'indices'} {listed[0] if len(listed) == 1 else listed}"


def _numeric(x) -> bool:
    try:
        a = np.asarray(x)
    except (TypeError, ValueError):
        return False
    return a.dtype.kind in "biuf"

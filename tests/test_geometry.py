"""Rotation helpers against scipy's Rotation (an independent implementation)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from jaxreorient import geometry as G

# float64: these tests compare against scipy's float64 rotations at 1e-9 and tighter.
pytestmark = pytest.mark.float64

BATCH_SHAPES = [(), (1,), (3, 2)]


def _random_rpy(rng: np.random.Generator, shape) -> np.ndarray:
    lo = [-np.pi, -np.pi / 2, -np.pi]
    hi = [np.pi, np.pi / 2, np.pi]
    return rng.uniform(lo, hi, size=(*shape, 3))


def _scipy_matrix(rpy: np.ndarray) -> np.ndarray:
    flat = rpy.reshape(-1, 3)
    return Rotation.from_euler("ZYX", flat[:, ::-1]).as_matrix().reshape(*rpy.shape[:-1], 3, 3)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_rpy_to_matrix_matches_scipy(seed, shape):
    rpy = _random_rpy(np.random.default_rng(seed), shape)
    np.testing.assert_allclose(np.asarray(G.rpy_to_matrix(rpy)), _scipy_matrix(rpy), atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matrix_to_rpy_matches_scipy_away_from_lock(seed):
    R = Rotation.random(500, random_state=seed).as_matrix()
    ours = np.asarray(G.matrix_to_rpy(R))
    theirs = Rotation.from_matrix(R).as_euler("ZYX")[:, ::-1]
    keep = np.abs(ours[:, 1]) < np.pi / 2 - 1e-3
    diff = np.angle(np.exp(1j * (ours - theirs)))
    assert np.abs(diff[keep]).max() < 1e-9
    np.testing.assert_allclose(np.asarray(G.rpy_to_matrix(ours)), R, atol=1e-12)


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_gimbal_lock_matches_scipy_convention(pitch):
    rng = np.random.default_rng(3)
    rpy = np.stack([rng.uniform(-np.pi, np.pi, 50), np.full(50, pitch), rng.uniform(-np.pi, np.pi, 50)], axis=1)
    R = _scipy_matrix(rpy)
    ours = np.asarray(G.matrix_to_rpy(R))
    assert np.all(np.isfinite(ours))
    with pytest.warns(UserWarning, match="Gimbal lock"):
        theirs = Rotation.from_matrix(R).as_euler("ZYX")[:, ::-1]
    np.testing.assert_allclose(ours[:, 0], 0.0, atol=1e-9)  # roll set to zero, as scipy does
    np.testing.assert_allclose(np.angle(np.exp(1j * (ours - theirs))), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(G.rpy_to_matrix(ours)), R, atol=1e-12)


@given(
    st.floats(-np.pi, np.pi),
    st.sampled_from([np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-7, -np.pi / 2 + 1e-9, 0.0]),
    st.floats(-np.pi, np.pi),
)
def test_rpy_roundtrip_near_lock(roll, pitch, yaw):
    R = _scipy_matrix(np.array([roll, pitch, yaw]))
    back = np.asarray(G.matrix_to_rpy(R))
    assert np.all(np.isfinite(back))
    np.testing.assert_allclose(np.asarray(G.rpy_to_matrix(back)), R, atol=1e-9)


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_geodesic_angle_matches_scipy(shape):
    rng = np.random.default_rng(4)
    Ra = _scipy_matrix(_random_rpy(rng, shape))
    Rb = _scipy_matrix(_random_rpy(rng, shape))
    ours = np.asarray(G.geodesic_angle(Ra, Rb))
    rel = np.swapaxes(Ra, -1, -2) @ Rb
    theirs = Rotation.from_matrix(rel.reshape(-1, 3, 3)).magnitude().reshape(shape)
    np.testing.assert_allclose(ours, theirs, atol=1e-9)


def test_geodesic_angle_extremes_and_gradients_finite():
    eye = jnp.eye(3)
    assert float(G.geodesic_angle(eye, eye)) == 0.0
    half_turn = jnp.diag(jnp.array([1.0, -1.0, -1.0]))
    np.testing.assert_allclose(float(G.geodesic_angle(eye, half_turn)), np.pi, atol=1e-12)
    tiny = G.rpy_to_matrix(jnp.array([1e-9, 0.0, 0.0]))
    np.testing.assert_allclose(float(G.geodesic_angle(eye, tiny)), 1e-9, rtol=1e-6)
    # Gradients exactly at the singular points (identity; gimbal lock) stay finite.
    g = jax.grad(lambda rpy: G.geodesic_angle(eye, G.rpy_to_matrix(rpy)))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))
    locked = G.rpy_to_matrix(jnp.array([0.0, np.pi / 2, 0.3]))
    g = jax.grad(lambda R: jnp.sum(G.matrix_to_rpy(R)))(locked)
    assert np.all(np.isfinite(np.asarray(g)))
    g = jax.grad(lambda w: jnp.sum(G.log_so3(G.exp_so3(w))))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("seed", [0, 1])
def test_exp_log_match_scipy(seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(300, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0, np.pi, size=(300, 1))
    angle[:3] = [[0.0], [np.pi], [np.pi - 1e-9]]
    w = axis * angle
    np.testing.assert_allclose(np.asarray(G.exp_so3(w)), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    # The host twin, one rotation vector at a time.
    np.testing.assert_allclose(np.stack([G.exp_so3_np(v) for v in w]), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    for bad in (np.zeros(2), np.array([0.0, np.nan, 1.0])):
        with pytest.raises(ValueError, match="finite \\(3,\\) rotation vector"):
            G.exp_so3_np(bad)
    R = Rotation.from_rotvec(w).as_matrix()
    back = np.array(G.log_so3(R))
    np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), R, atol=1e-8)
    assert np.all(np.linalg.norm(back, axis=1) <= np.pi + 1e-9)


def test_transforms_compose_and_invert():
    rng = np.random.default_rng(5)
    R = Rotation.random(4, random_state=5).as_matrix()
    t = rng.normal(size=(4, 3))
    T = G.make_T(R, t)
    np.testing.assert_allclose(np.asarray(T @ G.invert_T(T)), np.broadcast_to(np.eye(4), (4, 4, 4)), atol=1e-12)
    p = rng.normal(size=(4, 7, 3))
    np.testing.assert_allclose(np.asarray(G.transform_points(T, p)), np.einsum("bij,bnj->bni", R, p) + t[:, None], atol=1e-12)
    noisy = R + 1e-3 * rng.normal(size=R.shape)
    Rp = np.asarray(G.project_orthonormal(noisy))
    np.testing.assert_allclose(np.swapaxes(Rp, -1, -2) @ Rp, np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-12)
    assert np.all(np.linalg.det(Rp) > 0)
    # The host twin gives the same rotations, also for a reflection (det -1) in the batch.
    noisy[0] = -noisy[0]
    np.testing.assert_allclose(G.project_orthonormal_np(noisy), np.asarray(G.project_orthonormal(noisy)), atol=1e-12)
    assert np.all(np.linalg.det(G.project_orthonormal_np(noisy)) > 0)


@pytest.mark.parametrize("shape", [(), (500,), (5, 40)])
def test_project_orthonormal_is_the_svd_kabsch_solution(shape):
    """Horn's quaternion route against numpy's SVD with the reflection correction on arbitrary
    matrices (half of them with det < 0), in float64 and float32; always a proper rotation."""
    rng = np.random.default_rng(len(shape))
    M = rng.normal(size=(*shape, 3, 3))
    ref = G.project_orthonormal_np(M)
    np.testing.assert_allclose(np.asarray(G.project_orthonormal(M)), ref, atol=1e-10)
    R32 = np.asarray(G.project_orthonormal(M.astype(np.float32)), np.float64)
    assert np.quantile(np.abs(R32 - ref), 0.99) < 1e-5
    np.testing.assert_allclose(np.swapaxes(R32, -1, -2) @ R32, np.broadcast_to(np.eye(3), R32.shape), atol=1e-5)
    assert np.all(np.linalg.det(R32) > 0)
    zero = np.asarray(G.project_orthonormal(np.zeros((3, 3))))  # no preferred rotation: still one
    np.testing.assert_allclose(zero.T @ zero, np.eye(3), atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Validation of concrete input (outside jit); traced input is not checked. These run in the
# precision the suite is set to (float32 or float64) and compare against scipy where numbers are
# involved.


def _not_rotation():
    return 2.0 * np.eye(3)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: G.rpy_to_matrix([np.nan, 0.0, 0.0]), "rpy contains NaN or inf: angles must be finite radians"),
        (lambda: G.rpy_to_matrix(np.array([[0.0, 0.0, 0.0], [0.0, np.inf, 0.0]])),
         "rpy contains NaN or inf at index 1: angles must be finite radians"),
        (lambda: G.rpy_to_matrix([0.1, 0.2]), "rpy must have shape (..., 3) (roll, pitch, yaw), got (2,)"),
        (lambda: G.rpy_to_matrix("roll"), "rpy must be (..., 3) (roll, pitch, yaw) angles in radians, got 'roll'"),
        (lambda: G.matrix_to_rpy(_not_rotation()),
         "R is not a rotation matrix (|R^T R - I| = 3.00e+00, det 8; a rotation has |R^T R - I| <= 1e-05 and det +1)"),
        (lambda: G.matrix_to_rpy(np.diag([1.0, 1.0, -1.0])),
         "R is not a rotation matrix (|R^T R - I| = 0.00e+00, det -1; a rotation has |R^T R - I| <= 1e-05 and det +1)"),
        (lambda: G.matrix_to_rpy(np.full((3, 3), np.nan)), "R contains NaN or inf"),
        (lambda: G.matrix_to_rpy(np.eye(4)), "R must have shape (..., 3, 3), got (4, 4)"),
    ],
)
def test_rpy_helpers_refuse_bad_concrete_input(call, message):
    with pytest.raises(ValueError) as info:
        call()
    assert str(info.value) == message


def test_rpy_helpers_accept_float32_rotations_and_skip_tracers():
    R = Rotation.from_euler("ZYX", [0.3, -0.2, 1.1]).as_matrix()
    # A rotation rounded to float32 is a rotation to the validator's tolerance.
    rpy = np.asarray(G.matrix_to_rpy(R.astype(np.float32)), np.float64)
    np.testing.assert_allclose(rpy, [1.1, -0.2, 0.3], atol=1e-6)
    np.testing.assert_allclose(np.asarray(G.rpy_to_matrix(jnp.asarray(rpy)), np.float64), R, atol=1e-6)
    # Traced input is not validated (no ValueError inside jit, however bad the value).
    out = jax.jit(G.matrix_to_rpy)(jnp.asarray(_not_rotation()))
    assert out.shape == (3,)
    assert jax.jit(G.rpy_to_matrix)(jnp.zeros(3)).shape == (3, 3)
    # Gradients still flow (grad traces its argument).
    g = jax.grad(lambda a: G.rpy_to_matrix(a)[0, 1])(jnp.asarray([0.1, 0.2, 0.3]))
    assert np.all(np.isfinite(np.asarray(g)))

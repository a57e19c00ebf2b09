"""Algorithm 1: the vectorised selection against the sequential reference."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxreorient.algorithm1 import (
    SearchConfig,
    algorithm1_reference,
    candidate_angles,
    num_levels,
    reorientation_delta,
    select_plan,
)
from jaxreorient.geometry import rpy_to_matrix


def _feasibility_oracle(seed: int, p_feasible: float):
    """A deterministic, arbitrary feasibility function of (axis, angle) shared by both versions."""

    def f(axis: int, angle: float) -> bool:
        h = np.random.default_rng([seed, axis, int(np.round(abs(angle) * 1e6)), int(angle > 0)])
        return bool(h.random() < p_feasible)

    return f




@pytest.mark.float64  # the reference halves Python floats: bit-equal angles need float64 on both sides
def test_vectorised_selection_equals_sequential_reference_on_500_cases():
    rng = np.random.default_rng(0)
    orders = [(0, 1, 2), (2, 0, 1), (2, 1, 0), (1, 2)]
    selects = {}
    mismatches = []
    for case in range(500):
        cfg = SearchConfig(
            eps_rad=float(np.deg2rad(rng.choice([1.0, 2.5, 5.0, 10.0]))),
            halving=float(rng.choice([0.5, 0.6, 0.75, 0.3])),
            axis_order=orders[case % len(orders)],
            max_levels=24,
        )
        A = rng.uniform([-np.pi, -np.pi / 2, -np.pi], [np.pi, np.pi / 2, np.pi])
        if case % 7 == 0:
            A[rng.integers(3)] = 0.0
        oracle = _feasibility_oracle(case, p_feasible=float(rng.choice([0.02, 0.1, 0.3, 0.8])))
        expected = algorithm1_reference(A, oracle, cfg)
        angles, valid = candidate_angles(jnp.asarray(A), cfg)
        angles_np = np.asarray(angles)
        feasible = np.array([[oracle(i, angles_np[l, i]) for i in range(3)] for l in range(cfg.max_levels)])
        key = (cfg.axis_order,)
        if key not in selects:
            selects[key] = jax.jit(lambda f, v, o=cfg.axis_order: select_plan(f, v, o))
        found, level, axis = (np.asarray(x) for x in selects[key](jnp.asarray(feasible), valid))
        got = (int(axis), float(angles_np[level, axis])) if found else None
        if got != expected:
            mismatches.append((case, expected, got))
    assert not mismatches, f"{len(mismatches)} mismatches, first: {mismatches[:3]}"


def test_levels_and_validity():
    cfg = SearchConfig(eps_rad=np.deg2rad(5.0), halving=0.5)
    A = jnp.deg2rad(jnp.array([0.0, 3.0, 80.0]))
    angles, valid = candidate_angles(A, cfg)
    assert num_levels(np.deg2rad(80.0), cfg.eps_rad, 0.5) == 4  # 80, 40, 20, 10 > 5; 5 is not > 5
    np.testing.assert_array_equal(np.asarray(valid)[:, 2], [True] * 4 + [False] * (cfg.max_levels - 4))
    assert not np.asarray(valid)[:, :2].any()  # roll 0 and pitch 3 deg are already within eps
    np.testing.assert_allclose(np.degrees(np.asarray(angles)[3, 2]), 10.0)


@pytest.mark.float64  # against the float64 product R_CN R_EN^T at 1e-12
def test_reorientation_delta_inverts_the_offset():
    rng = np.random.default_rng(1)
    R_CN = Rotation.random(random_state=2).as_matrix()
    for _ in range(20):
        rpy = rng.uniform([-np.pi, -1.4, -np.pi], [np.pi, 1.4, np.pi])
        R_EN_true = np.asarray(rpy_to_matrix(rpy))
        R_CE = R_CN @ R_EN_true.T  # so that R_CE @ R_EN = R_CN
        R_EN, A = reorientation_delta(jnp.asarray(R_CE), jnp.asarray(R_CN))
        np.testing.assert_allclose(np.asarray(R_EN), R_EN_true, atol=1e-12)
        np.testing.assert_allclose(np.asarray(A), rpy, atol=1e-9)
        # Turning the object about its own axes by R_EN reaches the nominal: R_CE R_EN = R_CN.
        np.testing.assert_allclose(R_CE @ np.asarray(R_EN), R_CN, atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(eps_rad=0.0), "eps must be positive"),
        (dict(eps_rad=-1.0), "eps must be positive"),
        (dict(halving=1.0), r"halving factor must lie in \(0, 1\)"),
        (dict(halving=0.0), r"halving factor must lie in \(0, 1\)"),
        (dict(axis_order=(0, 0)), "axis_order"),
        (dict(axis_order=(3,)), "axis_order"),
        (dict(eps_rad=1e-6, halving=0.9, max_levels=12), "raise max_levels"),
    ],
)
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SearchConfig(**kwargs)


@pytest.mark.parametrize(
    "R_CE, R_CN, message",
    [
        (2.0 * np.eye(3), np.eye(3),
         "R_CE is not a rotation matrix (|R^T R - I| = 3.00e+00, det 8; a rotation has |R^T R - I| <= 1e-05 and det +1)"),
        (np.eye(3), np.diag([1.0, -1.0, 1.0]),
         "R_CN is not a rotation matrix (|R^T R - I| = 0.00e+00, det -1; a rotation has |R^T R - I| <= 1e-05 and det +1)"),
        (np.full((3, 3), np.nan), np.eye(3), "R_CE contains NaN or inf"),
        (np.stack([np.eye(3), np.full((3, 3), np.inf)]), np.eye(3), "R_CE contains NaN or inf at index 1"),
        (np.eye(3)[:2], np.eye(3), "R_CE must have shape (..., 3, 3), got (2, 3)"),
        (np.stack([np.eye(3)] * 2), np.stack([np.eye(3)] * 3), "R_CE (2, 3, 3) and R_CN (3, 3, 3) do not broadcast"),
    ],
)
def test_reorientation_delta_refuses_bad_rotations(R_CE, R_CN, message):
    with pytest.raises(ValueError) as info:
        reorientation_delta(R_CE, R_CN)
    assert str(info.value) == message


def test_reorientation_delta_in_the_suite_precision_and_under_jit():
    """Against scipy, in whatever precision the suite runs (float32 or float64); inside jit no
    validation runs (traced input)."""
    R_CN = Rotation.from_euler("ZYX", [0.4, 0.3, -0.2]).as_matrix()
    R_CE = Rotation.from_euler("ZYX", [-1.0, 0.1, 0.5]).as_matrix()
    R_EN, A = reorientation_delta(R_CE, R_CN)
    R_ref = R_CE.T @ R_CN
    np.testing.assert_allclose(np.asarray(R_EN, np.float64), R_ref, atol=1e-6)
    np.testing.assert_allclose(np.asarray(A, np.float64), Rotation.from_matrix(R_ref).as_euler("ZYX")[::-1], atol=1e-5)
    R_EN_j, A_j = jax.jit(reorientation_delta)(jnp.asarray(R_CE), jnp.asarray(R_CN))
    np.testing.assert_allclose(np.asarray(A_j), np.asarray(A), atol=1e-6)

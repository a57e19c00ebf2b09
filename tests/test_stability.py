"""Stability by physics (issue 5): placements released onto the table, scored by MuJoCo C and MJX.

MJX on this CPU is slow to compile (10-50 s per model and batch size), so the MJX tests share
one object and its two batch sizes: same placement count, K and config sizes; only traced
values (poses, noise) change between calls.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxreorient import stability as st
from jaxreorient.stability import bounds
from jaxreorient.stability.model import load_model
from sim.objects import make_object
from sim.stability_model import STABILITY_BODY, stability_mjcf

Status = st.StabilityStatus

SEEDS = [0, 1, 2]
# Small but long enough for a 45 degree tilt to fall and settle (1.6 s at 4 ms).
CFG = st.StabilityConfig(samples=4, steps=400)


def _seated(spec, R_world_obj: np.ndarray, xy=(0.5, 0.0)) -> np.ndarray:
    """(4, 4) pose with rotation ``R_world_obj`` whose lowest bounding-box corner touches z = 0."""
    T = np.eye(4)
    T[:3, :3] = R_world_obj
    corners = spec.bbox_corners_obj() @ R_world_obj.T
    T[:2, 3] = np.asarray(xy) - (R_world_obj @ (0.5 * spec.bbox_size))[:2]
    T[2, 3] = -corners[:, 2].min()
    return T


def _rot(axis: str, deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


def _score(name, T, cond, seed, config=CFG, backend="mujoco"):
    spec = make_object(name).spec
    placements = st.Placements.from_spec(spec, np.asarray(T), np.asarray(cond))
    return st.score(stability_mjcf(name), placements, seed, config, backend, body=STABILITY_BODY)


def _check_finite(res: st.StabilityResult, B: int, K: int) -> None:
    assert res.fraction.shape == (B,) and res.stable.shape == (B, K) and res.status.shape == (B, K)
    assert res.T_world_obj_final.shape == (B, K, 4, 4) and res.T_world_obj_release.shape == (B, K, 4, 4)
    for a in (res.fraction, res.T_world_obj_final, res.T_world_obj_release):
        assert np.all(np.isfinite(a))
    np.testing.assert_allclose(res.fraction, res.stable.mean(axis=1))


# ---- physics outcomes (MuJoCo C) ----------------------------------------------------------------
@pytest.mark.parametrize("seed", SEEDS)
def test_resting_faces_are_stable(seed):
    rng = np.random.default_rng(seed)
    spec = make_object("juice_box").spec
    M = len(spec.standing_names)
    T = [spec.resting_pose(m, yaw=rng.uniform(-np.pi, np.pi), xy=rng.uniform(-0.3, 0.3, 2)) for m in range(M)]
    res = _score("juice_box", T, np.arange(M), seed)
    _check_finite(res, M, CFG.samples)
    np.testing.assert_array_equal(res.fraction, 1.0)
    np.testing.assert_array_equal(res.final_condition, np.repeat(np.arange(M)[:, None], CFG.samples, axis=1))
    # At rest, or held in the expected cone by too little energy to leave it: stopped early either way.
    assert np.all((res.status == Status.SETTLED) | (res.status == Status.ENERGY_IN))
    # Early termination: resting placements settle long before T.
    assert 0 < res.steps_run < CFG.steps
    assert np.all((res.settle_step > 0) & (res.settle_step <= res.steps_run))
    # They come to rest where they were released (small slip/tilt noise, a few mm of drop).
    assert np.abs(res.T_world_obj_final[..., :2, 3] - res.T_world_obj_release[..., :2, 3]).max() < 0.02


@pytest.mark.parametrize("seed", SEEDS)
def test_edge_and_corner_balanced_fall(seed):
    spec = make_object("juice_box").spec
    R0 = spec.resting_rotation(0, yaw=0.7 * seed)
    on_edge = _seated(spec, _rot("x", 45.0) @ R0)
    on_corner = _seated(spec, _rot("y", 35.0) @ _rot("x", 45.0) @ R0)
    res = _score("juice_box", [on_edge, on_corner], [0, 0], seed)
    _check_finite(res, 2, CFG.samples)
    np.testing.assert_array_equal(res.fraction, 0.0)
    assert np.all(res.final_condition != 0)


@pytest.mark.parametrize("seed", SEEDS)
def test_hammer_face_up_is_stable(seed):
    spec = make_object("hammer").spec
    T = [spec.resting_pose(0, yaw=0.5 * seed), spec.resting_pose(1, yaw=-0.5 * seed)]
    res = _score("hammer", T, [0, 1], seed)
    np.testing.assert_array_equal(res.fraction, 1.0)
    np.testing.assert_array_equal(res.final_condition, [[0] * CFG.samples, [1] * CFG.samples])
    # Predicted face up while lying face down: it stays face down, so it is not standing as predicted.
    res = _score("hammer", T[1:], [0], seed)
    np.testing.assert_array_equal(res.fraction, 0.0)
    np.testing.assert_array_equal(res.final_condition, [[1] * CFG.samples])


@pytest.mark.parametrize("seed", SEEDS)
def test_prefilter_is_conservative_and_only_a_shortcut(seed):
    rng = np.random.default_rng(100 + seed)
    for name in ("juice_box", "drill"):
        spec = make_object(name).spec
        M = len(spec.standing_names)
        R = Rotation.random(24, random_state=rng).as_matrix()
        T = [_seated(spec, r, rng.uniform(-0.2, 0.2, 2)) for r in R]
        T += [spec.resting_pose(m) for m in range(M)]
        cond = np.concatenate([rng.integers(0, M, 24), (np.arange(M) + 1) % M])
        fast = _score(name, T, cond, seed)
        full = _score(name, T, cond, seed, dataclasses.replace(CFG, prefilter=False))
        decided = fast.status == Status.PREFILTERED
        assert decided.any() and not decided.all()
        assert not full.stable[decided].any()  # physics agrees with every analytic decision
        # Same release states, same deterministic physics for the rest.
        np.testing.assert_array_equal(fast.T_world_obj_release, full.T_world_obj_release)
        np.testing.assert_array_equal(fast.stable, full.stable)
        assert fast.n_samples_simulated == (~decided).sum()
        assert fast.n_decided_analytically == decided.all(axis=1).sum()
        assert full.n_decided_analytically == 0 and np.all(full.status != Status.PREFILTERED)


@pytest.mark.parametrize("seed", SEEDS)
def test_energy_stop_is_only_a_shortcut(seed):
    """Deciding samples in flight by their energy gives the labels of rolling every sample until it
    rests, and rolls far fewer sample-chunks. The full rollout runs 5x longer: at T a few slow
    rockers are still moving (labelled unstable), yet they come to rest standing as the energy
    bound says."""
    rng = np.random.default_rng(200 + seed)
    for name in ("juice_box", "drill"):
        T, cond = _mixed_set(name, rng, 32)
        fast = _score(name, T, cond, seed)
        full = _score(name, T, cond, seed, dataclasses.replace(CFG, energy_stop=False, steps=5 * CFG.steps))
        assert not np.isin(full.status, [Status.ENERGY_IN, Status.ENERGY_OUT]).any()
        by_energy = np.isin(fast.status, [Status.ENERGY_IN, Status.ENERGY_OUT])
        assert by_energy.mean() > 0.5, np.unique(fast.status, return_counts=True)
        np.testing.assert_array_equal(fast.stable, full.stable, err_msg=name)
        # Samples held in a cone end in that condition, as the full rollout finds.
        held = (fast.status == Status.ENERGY_IN) & (full.status == Status.SETTLED)
        assert held.sum() > 0
        np.testing.assert_array_equal(fast.final_condition[held], full.final_condition[held])
        assert sum(fast.batch_sizes) < 0.7 * sum(full.batch_sizes), (fast.batch_sizes, full.batch_sizes)
        _check_finite(fast, len(cond), CFG.samples)


@pytest.mark.parametrize("seed", SEEDS)
def test_state_energy_matches_mujoco(seed):
    """Energy (as a COM height) and up direction of free-body states, numpy and jax, against
    MuJoCo's own potential and kinetic energy (mjENBL_ENERGY) and body rotation."""
    import mujoco

    m, geo, _ = load_model(stability_mjcf("drill"), STABILITY_BODY, CFG)
    m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_ENERGY)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    n = 6
    qpos = np.concatenate([rng.uniform(-0.5, 0.5, (n, 3)), Rotation.random(n, random_state=rng).as_quat()[:, [3, 0, 1, 2]]], 1)
    qvel = rng.normal(0, 1.0, (n, 6))
    want_e, want_up = np.zeros(n), np.zeros((n, 3))
    for i in range(n):
        d.qpos[:], d.qvel[:] = qpos[i], qvel[i]
        mujoco.mj_forward(m, d)
        want_e[i] = (d.energy[0] + d.energy[1]) / (geo.mass * geo.gravity)
        want_up[i] = d.xmat[1].reshape(3, 3)[2]
    for xp in (np, jax.numpy):
        e, up = bounds.state_energy(xp.asarray(qpos), xp.asarray(qvel), xp.asarray(geo.com_obj),
                                    xp.asarray(geo.I_obj), geo.mass, geo.gravity, xp)
        np.testing.assert_allclose(np.asarray(e), want_e, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(up), want_up, atol=1e-6)


def test_rim_bound_is_a_lower_bound():
    """The rim's COM-height bound lies below the COM height of every rim direction (checked on a
    much finer grid) and within 1 mm of their minimum; the cap's bound likewise."""
    for name in ("juice_box", "hammer"):
        spec = make_object(name).spec
        m, geo_np, reach = load_model(stability_mjcf(name), STABILITY_BODY, CFG)
        geo = jax.tree_util.tree_map(jax.numpy.asarray, geo_np)
        tol = CFG.standing_tol_rad
        for a in np.asarray(spec.standing_axes_obj):
            rim = np.asarray(bounds.com_heights(
                jax.numpy.asarray(bounds.cap_directions(a, np.array([tol]), 4096)), geo))
            bound = bounds.min_com_height_on_rim(a, tol, geo, reach)
            assert bound <= rim.min() < bound + 1e-3
            cap = np.asarray(bounds.com_heights(jax.numpy.asarray(
                bounds.cap_directions(a, np.linspace(0, tol, 33), 1024)), geo))
            assert bounds.min_com_height_in_cap(a, tol, geo, reach) <= cap.min()
            assert rim.min() > cap.min() + 1e-3  # a real barrier: the rim is above the cap's floor


def test_same_key_same_result():
    spec = make_object("drill").spec
    T = [spec.resting_pose(0), _seated(spec, _rot("x", 40.0) @ spec.resting_rotation(0))]
    a = _score("drill", T, [0, 0], 7)
    b = _score("drill", T, [0, 0], jax.random.key(7))
    c = _score("drill", T, [0, 0], 8)
    np.testing.assert_array_equal(a.T_world_obj_final, b.T_world_obj_final)
    np.testing.assert_array_equal(a.stable, b.stable)
    assert not np.array_equal(a.T_world_obj_release, c.T_world_obj_release)


@pytest.mark.parametrize("seed", SEEDS)
def test_per_placement_keys_score_independently_of_the_batch(seed):
    # One key per placement: each placement scores as it does alone with its key, so callers that
    # chunk their placements (evaluate_poses) get results that do not depend on the chunking.
    spec = make_object("drill").spec
    T = [spec.resting_pose(0), _seated(spec, _rot("x", 40.0) @ spec.resting_rotation(0)),
         _seated(spec, _rot("y", 20.0) @ spec.resting_rotation(0))]
    keys = jax.random.split(jax.random.key(seed), len(T))
    batch = _score("drill", T, [0, 0, 0], keys)
    for b in range(len(T)):
        alone = _score("drill", T[b : b + 1], [0], keys[b : b + 1])
        np.testing.assert_array_equal(alone.T_world_obj_release[0], batch.T_world_obj_release[b])
        np.testing.assert_allclose(alone.T_world_obj_final[0], batch.T_world_obj_final[b], atol=1e-9)
        np.testing.assert_array_equal(alone.stable[0], batch.stable[b])
    # Different keys, different samples.
    other = _score("drill", T, [0, 0, 0], jax.random.split(jax.random.key(seed + 100), len(T)))
    assert not np.any(np.all(other.T_world_obj_release == batch.T_world_obj_release, axis=(-2, -1)))


def test_noise_model_is_used():
    spec = make_object("hammer").spec
    quiet = dataclasses.replace(CFG, noise=st.ReleaseNoise(0.0, 0.0, 0.0, 0.0, 0.0))
    res = _score("hammer", [spec.resting_pose(0)], [0], 3, quiet)
    # No noise: every release is the placement itself, re-seated on the table.
    for k in range(CFG.samples):
        np.testing.assert_allclose(res.T_world_obj_release[0, k], spec.resting_pose(0), atol=1e-9)
    loud = dataclasses.replace(CFG, noise=st.ReleaseNoise(slip_std_rad=0.2, height_max_m=0.01))
    res = _score("hammer", [spec.resting_pose(0)], [0], 3, loud)
    R = res.T_world_obj_release[0, :, :3, :3]
    assert np.all(np.abs(R[:, 2, 2]) < np.cos(0.01))  # slip about the handle axis tilts the face
    # Each release is re-seated: its lowest point (by MuJoCo's kinematics) lies in [0, height_max].
    lowest = [_lowest_point_mujoco("hammer", T) for T in res.T_world_obj_release[0]]
    assert np.all((np.array(lowest) > -1e-6) & (np.array(lowest) < 0.01 + 1e-6)), lowest
    assert np.ptp(lowest) > 1e-3


def _lowest_point_mujoco(name: str, T_world_obj: np.ndarray) -> float:
    """Lowest world z (metres) of the object's boxes (corners) and cylinders (dense rim points)."""
    import mujoco

    m = mujoco.MjModel.from_xml_string(stability_mjcf(name))
    d = mujoco.MjData(m)
    d.qpos[:3] = T_world_obj[:3, 3]
    d.qpos[3:] = Rotation.from_matrix(T_world_obj[:3, :3]).as_quat(scalar_first=True)
    mujoco.mj_kinematics(m, d)
    zs = []
    for g in range(1, m.ngeom):
        R, p, s = d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g], m.geom_size[g]
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            signs = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)]) * 2 - 1
            local = signs * s
        else:
            a = np.linspace(0, 2 * np.pi, 1441)
            rim = np.stack([s[0] * np.cos(a), s[0] * np.sin(a), np.zeros_like(a)], axis=1)
            local = np.concatenate([rim + [0, 0, s[1]], rim - [0, 0, s[1]]])
        zs.append((local @ R.T + p)[:, 2].min())
    return float(min(zs))


def test_divergence_is_labelled_unstable_never_nan():
    spec = make_object("juice_box").spec
    wild = dataclasses.replace(CFG, noise=st.ReleaseNoise(lin_vel_std_mps=1e12, ang_vel_std_radps=1e12))
    res = _score("juice_box", [spec.resting_pose(0)], [0], 0, wild)
    _check_finite(res, 1, CFG.samples)
    assert np.all(res.status == Status.DIVERGED) and not res.stable.any()
    assert np.all(res.final_condition == -1)


# ---- MJX against MuJoCo C -----------------------------------------------------------------------
def _mixed_set(name: str, rng: np.random.Generator, n: int = 16):
    """n placements: resting faces (clearly stable), resting in another condition than predicted
    (clearly not), and random tilts of up to 60 degrees (either)."""
    spec = make_object(name).spec
    M = len(spec.standing_names)
    T, cond = [], []
    for i in range(n):
        kind = i % 4
        m = int(rng.integers(M))
        yaw = rng.uniform(-np.pi, np.pi)
        if kind == 0:
            T.append(spec.resting_pose(m, yaw=yaw))
        elif kind == 1:
            T.append(spec.resting_pose((m + 1) % M, yaw=yaw))
        else:
            axis = np.r_[rng.normal(size=2), 0.0]
            tilt = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.deg2rad(rng.uniform(0, 60))).as_matrix()
            T.append(_seated(spec, tilt @ spec.resting_rotation(m, yaw=yaw)))
        cond.append(m)
    return T, cond


# One object in MJX: each model is its own compile (10-50 s on this CPU), and compaction adds a
# second batch size (128 samples, then 32); the other objects are covered by the C tests above.
MJX_CFG = st.StabilityConfig(samples=4, steps=400, prefilter=False, mjx_min_batch=32, mjx_tail_to_c=0)
MJX_OBJECT, MJX_PLACEMENTS = "drill", 32


@pytest.mark.parametrize("seed", SEEDS)
def test_backends_agree_on_labels(seed):
    """Both backends on 32 drill placements x K=4 (the drill has borderline tip-overs)."""
    T, cond = _mixed_set(MJX_OBJECT, np.random.default_rng(seed), MJX_PLACEMENTS)
    c = _score(MJX_OBJECT, T, cond, seed, MJX_CFG, "mujoco")
    j = _score(MJX_OBJECT, T, cond, seed, MJX_CFG, "mjx")
    assert c.backend == "mujoco" and j.backend == "mjx"
    _check_finite(j, len(cond), MJX_CFG.samples)
    np.testing.assert_array_equal(c.T_world_obj_release, j.T_world_obj_release)
    # Clearly decided placements: resting faces stand, other resting conditions do not, on both.
    for res in (c, j):
        np.testing.assert_array_equal(res.fraction[0::4], 1.0, err_msg=res.backend)
        np.testing.assert_array_equal(res.fraction[1::4], 0.0, err_msg=res.backend)
    agree = (c.stable == j.stable).mean()
    assert agree >= 0.99, f"backends agree on {agree:.1%} of {c.stable.size} labels"
    # Where both settled with the same label, they settled in the same condition of S.
    resting = (Status.SETTLED, Status.ENERGY_IN)
    both = np.isin(c.status, resting) & np.isin(j.status, resting) & (c.stable == j.stable)
    assert both.mean() > 0.75  # the rest: decided unstable by energy (or not settled) on one side
    np.testing.assert_array_equal(c.final_condition[both], j.final_condition[both])
    # Early termination in both; MJX went on with only the moving samples in a smaller batch.
    assert c.batch_sizes[0] == 128 and list(c.batch_sizes) == sorted(c.batch_sizes, reverse=True)
    assert j.batch_sizes[:2] == (128, 32), j.batch_sizes
    assert c.steps_run <= MJX_CFG.steps and j.steps_run <= MJX_CFG.steps


@pytest.mark.parametrize("seed", SEEDS)
def test_mjx_hands_its_last_moving_samples_to_c(seed):
    """With ``mjx_tail_to_c``, MJX runs the bulk and MuJoCo C finishes the last moving samples from
    MJX's state; with no more samples than that, the call is C's own, result for result."""
    T, cond = _mixed_set(MJX_OBJECT, np.random.default_rng(seed), MJX_PLACEMENTS)
    c = _score(MJX_OBJECT, T, cond, seed, MJX_CFG, "mujoco")
    j = _score(MJX_OBJECT, T, cond, seed, MJX_CFG, "mjx")
    n = c.n_samples_simulated
    hybrid = _score(MJX_OBJECT, T, cond, seed, dataclasses.replace(MJX_CFG, mjx_tail_to_c=32), "mjx")
    _check_finite(hybrid, len(cond), MJX_CFG.samples)
    assert 0 < hybrid.n_samples_finished_on_c <= 32 and j.n_samples_finished_on_c == 0
    assert hybrid.batch_sizes[0] == 128 and hybrid.batch_sizes[1] <= 32, hybrid.batch_sizes  # MJX's stage, then C
    for ref in (c, j):  # as MJX and C agree with each other (test_backends_agree_on_labels)
        assert (hybrid.stable == ref.stable).mean() >= 0.99
    settled = hybrid.settle_step >= 0
    assert np.all(hybrid.settle_step[settled] % MJX_CFG.chunk_steps == 0)
    assert hybrid.settle_step.max() <= hybrid.steps_run <= MJX_CFG.steps
    # The samples MJX decided before the hand-off are MJX's own.
    early = (j.settle_step >= 0) & (j.settle_step <= MJX_CFG.chunk_steps)
    np.testing.assert_array_equal(hybrid.status[early], j.status[early])
    # No more samples than the threshold: all on C, exactly the C backend's result.
    all_c = _score(MJX_OBJECT, T, cond, seed, dataclasses.replace(MJX_CFG, mjx_tail_to_c=n), "mjx")
    assert all_c.n_samples_finished_on_c == n
    for field in ("stable", "status", "settle_step", "T_world_obj_final"):
        np.testing.assert_array_equal(getattr(all_c, field), getattr(c, field), err_msg=field)
    with pytest.raises(ValueError, match="mjx_tail_to_c must be an integer >= 0"):
        _score(MJX_OBJECT, T, cond, seed, dataclasses.replace(MJX_CFG, mjx_tail_to_c=-1), "mjx")


def test_mjx_early_termination_and_divergence():
    T, cond = _mixed_set(MJX_OBJECT, np.random.default_rng(0), MJX_PLACEMENTS)
    # Same shapes as above, new traced noise: no recompile; wild velocities diverge, come back as data.
    wild = dataclasses.replace(MJX_CFG, noise=st.ReleaseNoise(lin_vel_std_mps=1e12, ang_vel_std_radps=1e12))
    res = _score(MJX_OBJECT, T, cond, 0, wild, "mjx")
    _check_finite(res, len(cond), MJX_CFG.samples)
    assert np.all(res.status == Status.DIVERGED) and not res.stable.any()
    assert res.steps_run == MJX_CFG.chunk_steps  # every sample finished (diverged) in the first chunk
    # Resting faces only: every sample settles and the while loop stops early.
    spec = make_object(MJX_OBJECT).spec
    M = len(spec.standing_names)
    rest = [spec.resting_pose(i % M, yaw=0.3 * i) for i in range(len(cond))]
    res = _score(MJX_OBJECT, rest, [i % M for i in range(len(cond))], 0, MJX_CFG, "mjx")
    np.testing.assert_array_equal(res.fraction, 1.0)
    assert 0 < res.steps_run < MJX_CFG.steps
    assert np.all((res.settle_step > 0) & (res.settle_step <= res.steps_run))


# ---- validation ---------------------------------------------------------------------------------
def _bad_cases():
    spec = make_object("juice_box").spec
    T = spec.resting_pose(0)[None]
    scaled = T.copy()
    scaled[0, :3, :3] *= 1.01
    mirrored = T.copy()
    mirrored[0, :3, 0] *= -1
    nan = T.copy()
    nan[0, 0, 3] = np.nan
    lifted = T.copy()
    lifted[0, 2, 3] += 0.3
    bottom = T.copy()
    bottom[0, 3, 0] = 1.0
    P = lambda **kw: dataclasses.replace(st.Placements.from_spec(spec, T, np.array([0])), **kw)  # noqa: E731
    xml = stability_mjcf("juice_box")
    return [
        ("shape", dict(placements=P(T_world_obj=T[:, :3])), r"shape \(B, 4, 4\)"),
        ("empty", dict(placements=P(T_world_obj=np.zeros((0, 4, 4)), expected_condition=np.zeros(0, int))),
         r"B >= 1"),
        ("scaled", dict(placements=P(T_world_obj=scaled)), r"T_world_obj\[\.\.\., :3, :3\] is not a rotation"),
        ("mirrored", dict(placements=P(T_world_obj=mirrored)), r"T_world_obj\[\.\.\., :3, :3\] is not a rotation"),
        ("bottom_row", dict(placements=P(T_world_obj=bottom)), "T_world_obj is not rigid"),
        ("nan", dict(placements=P(T_world_obj=nan)), "T_world_obj contains NaN"),
        ("off_table", dict(placements=P(T_world_obj=lifted)), "rest on the table"),
        ("cond_range", dict(placements=P(expected_condition=np.array([3]))), r"0\.\.2"),
        ("cond_shape", dict(placements=P(expected_condition=np.array([0, 1]))), r"shape \(B,\)"),
        ("cond_float", dict(placements=P(expected_condition=np.array([0.0]))), "integers"),
        ("axes", dict(placements=P(standing_axes_obj=np.array([[0.0, 0.0, 2.0]]))), "unit"),
        ("grasp_axis", dict(placements=P(grasp_axis_obj=np.zeros(3))), "grasp_axis_obj"),
        ("not_placements", dict(placements=T), "Placements"),
        ("K0", dict(config=st.StabilityConfig(samples=0)), r"samples must be an integer >= 1"),
        ("chunk", dict(config=st.StabilityConfig(steps=110, chunk_steps=25)), "multiple of chunk_steps"),
        ("tol", dict(config=st.StabilityConfig(standing_tol_rad=2.0)), "standing_tol_rad"),
        ("trap margin", dict(config=st.StabilityConfig(trap_margin_m=-0.001)), "trap_margin_m must be finite and >= 0"),
        ("prefilter margin", dict(config=st.StabilityConfig(prefilter_margin_m=float("inf"))),
         "prefilter_margin_m must be finite and >= 0"),
        ("noise", dict(config=st.StabilityConfig(noise=st.ReleaseNoise(tilt_std_rad=float("nan")))), "tilt_std_rad"),
        ("backend", dict(backend="warp"), "unknown backend 'warp'"),
        ("key", dict(key_or_seed=1.5), "key_or_seed"),
        ("keys_count", dict(key_or_seed=jax.random.split(jax.random.key(0), 3)), r"one key per placement, shape \(1,\)"),
        ("keys_raw", dict(key_or_seed=np.zeros((1, 2), np.uint32)), "key_or_seed"),
        ("body", dict(body="box"), "no body named 'box'"),
        ("no_plane", dict(model=xml.replace('type="plane" size="0 0 0.05"', 'type="box" size="1 1 0.05"')), "plane"),
        ("xml", dict(model="<mujoco><bad"), "could not compile"),
        ("model_type", dict(model=42), "MJCF text or a mujoco.MjModel"),
    ]


@pytest.mark.parametrize("case", _bad_cases(), ids=lambda c: c[0])
def test_bad_input_raises_value_error(case):
    _, kw, match = case
    spec = make_object("juice_box").spec
    args = dict(model=stability_mjcf("juice_box"),
                placements=st.Placements.from_spec(spec, spec.resting_pose(0)[None], np.array([0])),
                key_or_seed=0, config=CFG, backend="mujoco", body=STABILITY_BODY)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        st.score(args.pop("model"), args.pop("placements"), args.pop("key_or_seed"), args.pop("config"),
                 args.pop("backend"), **args)


def test_model_object_is_not_modified():
    import mujoco

    m = mujoco.MjModel.from_xml_string(stability_mjcf("hammer"))
    before = (m.opt.timestep, m.opt.iterations, int(m.opt.disableflags))
    spec = make_object("hammer").spec
    res = st.score(m, st.Placements.from_spec(spec, spec.resting_pose(0)[None], np.array([0])), 0, CFG, "mujoco")
    assert res.fraction[0] == 1.0
    assert (m.opt.timestep, m.opt.iterations, int(m.opt.disableflags)) == before


def test_status_codes():
    """``StabilityResult.status`` holds these int8 values (the former ``STATUS_*`` integers)."""
    assert [(s.name, int(s)) for s in Status] == [
        ("SETTLED", 0), ("PREFILTERED", 1), ("NOT_SETTLED", 2), ("DIVERGED", 3), ("ENERGY_IN", 4), ("ENERGY_OUT", 5)]


def test_stability_mjcf():
    import mujoco

    for name in ("juice_box", "chair", "clothes_stand", "drill", "hammer", "watering_can"):
        m = mujoco.MjModel.from_xml_string(stability_mjcf(name))
        assert m.nbody == 2 and m.nq == 7 and m.ngeom == 1 + len(make_object(name).geoms)
        np.testing.assert_allclose(m.body_mass[1], make_object(name).mass)
    with pytest.raises(ValueError, match="unknown object"):
        stability_mjcf("teapot")

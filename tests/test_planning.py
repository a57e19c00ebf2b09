"""Generate + Evaluate + Algorithm 1 on the real arm: plans against the sequential reference,
feasibility against physical intuition (yaw-only offsets, unreachable objects), bad input."""

from __future__ import annotations

import re

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxreorient.algorithm1 import SearchConfig
from jaxreorient.geometry import rpy_to_matrix
from jaxreorient.kinematics import Arm
from jaxreorient.planning import (
    PlanFailure,
    PlannerConfig,
    plan_reorientation,
    plan_reorientation_batch,
    plan_reorientation_reference,
)
from jaxreorient.spec import ObjectSpec
from sim.arm import PANDA_HOME, arm_mjcf
from sim.objects import make_object


@pytest.fixture(scope="module")
def arm():
    return Arm.from_mjcf(arm_mjcf(), "link0", "ee")


def _pose_from_nominal(spec: ObjectSpec, rpy_deg, xy=(0.52, 0.0)):
    """Object turned by rpy (object axes) from the nominal, lowest bbox corner on the table; and R_EN
    (eq. 2, what the planner derives from the pose and the nominal goal)."""
    R_nom = spec.T_world_obj_nominal[:3, :3]
    R = R_nom @ np.asarray(rpy_to_matrix(np.deg2rad(np.asarray(rpy_deg, float))))
    T = np.eye(4)
    T[:3, :3] = R
    T[:2, 3] = np.asarray(xy) - (R @ (0.5 * spec.bbox_size))[:2]
    T[2, 3] = -(spec.bbox_corners_obj() @ R.T)[:, 2].min()
    return T, R.T @ R_nom


def test_upright_object_off_by_yaw_gets_a_yaw_only_plan(arm):
    spec = make_object("drill").spec
    T, R_EN = _pose_from_nominal(spec, (0, 0, 60))
    res = plan_reorientation(arm, spec, T, jax.random.key(0), q_start=PANDA_HOME)
    assert res.plan is not None, res.reason
    np.testing.assert_allclose(np.asarray(rpy_to_matrix(res.A)), R_EN, atol=1e-6)  # the planner's own eq. 2
    assert res.plan.axis_name == "yaw"
    np.testing.assert_allclose(np.degrees(res.plan.angle), -60.0, atol=1e-6)
    # The predicted outcome is the nominal orientation, resting on the table.
    T_final = res.plan.T_world_obj_final
    ang = np.degrees(np.arccos(np.clip((np.trace(T_final[:3, :3].T @ spec.T_world_obj_nominal[:3, :3]) - 1) / 2, -1, 1)))
    assert ang < 1e-6
    z_low = (spec.bbox_corners_obj() @ T_final[:3, :3].T + T_final[:3, 3])[:, 2].min()
    np.testing.assert_allclose(z_low, PlannerConfig().place_clearance_m, atol=1e-9)
    # Every waypoint inside the joint limits; the arm's FK reaches the planned hand poses.
    lo, hi = np.asarray(arm.q_limits).T
    assert np.all(res.plan.q_waypoints >= lo - 1e-9) and np.all(res.plan.q_waypoints <= hi + 1e-9)
    T_ee = np.asarray(arm.fk(res.plan.q_waypoints))
    T_grasp = res.plan.T_world_obj_waypoints[1] @ spec.T_obj_grasp
    np.testing.assert_allclose(T_ee[1][:3, 3], T_grasp[:3, 3], atol=1.5e-3)
    d = res.to_dict()
    assert d["chosen"]["axis"] == "yaw" and d["reason"] is None
    assert all({"axis", "angle_deg", "feasible", "reason"} <= set(c) for c in d["candidates"])


@pytest.mark.parametrize("goal_yaw_deg", [-40.0, 25.0])
def test_a_goal_in_the_world_frame_is_planned_to(arm, goal_yaw_deg):
    """The goal orientation is any rotation in the world: here the nominal turned about the table
    normal. A yawed upright drill gets the yaw that lands on that goal, and the planner's A is eq. 2
    of the world rotations (scipy's decomposition of R_world_obj^T R_goal)."""
    spec = make_object("drill").spec
    T, _ = _pose_from_nominal(spec, (0, 0, 60))
    R_goal = Rotation.from_euler("z", goal_yaw_deg, degrees=True).as_matrix() @ spec.T_world_obj_nominal[:3, :3]
    res = plan_reorientation(arm, spec, T, jax.random.key(0), R_world_obj_goal=R_goal, q_start=PANDA_HOME)
    yaw, pitch, roll = Rotation.from_matrix(T[:3, :3].T @ R_goal).as_euler("ZYX")
    np.testing.assert_allclose(res.A, [roll, pitch, yaw], atol=1e-6)
    assert res.plan is not None and res.plan.axis_name == "yaw", res.reason
    R_final = res.plan.T_world_obj_final[:3, :3]
    assert Rotation.from_matrix(R_final.T @ R_goal).magnitude() < 1e-6
    batch = plan_reorientation_batch(arm, spec, np.stack([T, T]), jax.random.key(0),
                                     R_world_obj_goal=np.stack([R_goal, spec.T_world_obj_nominal[:3, :3]]),
                                     q_start=PANDA_HOME)
    np.testing.assert_allclose(batch["A"][0], res.A, atol=1e-9)
    np.testing.assert_allclose(batch["A"][1], [0.0, 0.0, np.deg2rad(-60.0)], atol=1e-6)


def test_object_out_of_reach_has_no_plan_and_says_why(arm):
    spec = make_object("drill").spec
    T, R_EN = _pose_from_nominal(spec, (0, 0, 60), xy=(1.35, 0.0))
    res = plan_reorientation(arm, spec, T, jax.random.key(0), q_start=PANDA_HOME)
    assert res.plan is None
    assert "new grasp frame" in res.reason and "ik_failed" in res.reason
    tried = res.table.failure != int(PlanFailure.SKIPPED)
    assert tried.any() and np.all(res.table.failure[tried] & int(PlanFailure.IK_FAILED))
    assert res.to_dict()["chosen"] is None


def test_nothing_to_do_within_eps(arm):
    spec = make_object("hammer").spec
    T, R_EN = _pose_from_nominal(spec, (0, 0, 2))
    res = plan_reorientation(arm, spec, T, jax.random.key(0), q_start=PANDA_HOME)
    assert res.plan is None and "within eps" in res.reason


def test_vectorised_plans_equal_the_sequential_reference(arm):
    spec = make_object("drill").spec
    rng = np.random.default_rng(0)
    rpys = [(0, 0, 170), (0, 90, 30), (90, 0, -40), (0, 0, -100)] + [
        tuple(rng.uniform([-180, -90, -180], [180, 90, 180])) for _ in range(4)
    ]
    poses = [_pose_from_nominal(spec, rpy) for rpy in rpys]
    T = np.stack([p[0] for p in poses])
    key = jax.random.key(3)
    batch = plan_reorientation_batch(arm, spec, T, key, q_start=PANDA_HOME)
    keys = jax.random.split(key, len(poses))
    for i in range(len(poses)):
        expected = plan_reorientation_reference(arm, spec, T[i], keys[i], q_start=PANDA_HOME)
        got = (int(batch["axis"][i]), float(batch["angle"][i])) if batch["found"][i] else None
        assert got == expected, f"pose {rpys[i]}: vectorised {got} vs sequential {expected}"
        single = plan_reorientation(arm, spec, T[i], keys[i], q_start=PANDA_HOME)
        assert (single.plan is None) == (expected is None)
        if expected is not None:
            assert (single.plan.axis, single.plan.angle) == expected
    assert batch["found"].any()


@pytest.mark.parametrize(
    "bad, match",
    [
        ("rotation", "R_world_obj_goal is not a rotation matrix"),
        ("goal_batch", r"one goal per pose"),
        ("key", "key must be one jax.random key"),
        ("nan", "NaN"),
        ("eps", "eps must be positive"),
        ("halving", r"halving factor must lie in \(0, 1\)"),
        ("empty_S", "S may not be empty"),
        ("batch", "use plan_reorientation_batch"),
    ],
)
def test_bad_input_is_refused_before_compiling(arm, bad, match):
    spec = make_object("drill").spec
    T, R_EN = _pose_from_nominal(spec, (0, 0, 30))
    with pytest.raises(ValueError, match=match):
        if bad == "rotation":
            plan_reorientation(arm, spec, T, jax.random.key(0), R_world_obj_goal=1.1 * spec.T_world_obj_nominal[:3, :3])
        elif bad == "goal_batch":
            plan_reorientation_batch(arm, spec, np.stack([T, T]), jax.random.key(0), R_world_obj_goal=np.stack([R_EN] * 3))
        elif bad == "key":
            plan_reorientation(arm, spec, T, R_EN, PlannerConfig())
        elif bad == "nan":
            T[0, 3] = np.nan
            plan_reorientation(arm, spec, T, jax.random.key(0))
        elif bad == "eps":
            PlannerConfig(search=SearchConfig(eps_rad=0.0))
        elif bad == "halving":
            PlannerConfig(search=SearchConfig(halving=1.5))
        elif bad == "empty_S":
            ObjectSpec(name="x", bbox_size=spec.bbox_size, T_obj_grasp=spec.T_obj_grasp, standing_axes_obj=np.zeros((0, 3)),
                       standing_names=(), T_world_obj_nominal=spec.T_world_obj_nominal)
        elif bad == "batch":
            plan_reorientation(arm, spec, T[None], jax.random.key(0))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_turn_axes_turn_every_candidate_about_the_given_axes(arm, seed):
    """With ``turn_axes_obj`` B, A is roll/pitch/yaw about B's rows and every candidate of the table
    turns the object about its row (checked with scipy's rotation vectors), through the grasp point."""
    spec = make_object("drill").spec
    T0, _ = _pose_from_nominal(spec, (0, 0, 30))
    B = Rotation.random(random_state=seed).as_matrix()  # rows: orthonormal, right-handed
    theta = np.deg2rad(40.0)
    R_goal = T0[:3, :3] @ Rotation.from_rotvec(theta * B[1]).as_matrix()
    config = PlannerConfig(turn_axes_obj=tuple(map(tuple, B)))
    res = plan_reorientation(arm, spec, T0, jax.random.key(seed), config, R_world_obj_goal=R_goal, q_start=PANDA_HOME)
    np.testing.assert_allclose(res.A, [0.0, theta, 0.0], atol=2e-5)
    place = list(res.table.T_world_obj.shape)[2] - 2
    p_grasp = T0[:3, :3] @ spec.T_obj_grasp[:3, 3] + T0[:3, 3]
    for lv in range(res.table.angle.shape[0]):
        for ax in range(3):
            R_exp = T0[:3, :3] @ Rotation.from_rotvec(float(res.table.angle[lv, ax]) * B[ax]).as_matrix()
            T_place = np.asarray(res.table.T_world_obj[lv, ax, place], np.float64)
            np.testing.assert_allclose(T_place[:3, :3], R_exp, atol=2e-5)
            # Turned about the grasp point: it is where it was, up to the vertical lift and place.
            p_now = T_place[:3, :3] @ spec.T_obj_grasp[:3, 3] + T_place[:3, 3]
            np.testing.assert_allclose(p_now[:2], p_grasp[:2], atol=2e-5)
    identity = plan_reorientation(arm, spec, T0, jax.random.key(seed), PlannerConfig(turn_axes_obj=tuple(map(tuple, np.eye(3)))),
                                  R_world_obj_goal=R_goal, q_start=PANDA_HOME)
    default = plan_reorientation(arm, spec, T0, jax.random.key(seed), R_world_obj_goal=R_goal, q_start=PANDA_HOME)
    np.testing.assert_array_equal(identity.table.failure, default.table.failure)


@pytest.mark.parametrize("B", [np.diag([1.0, 1.0, 2.0]), np.diag([1.0, 1.0, -1.0]), np.full((3, 3), np.nan), np.eye(2)])
def test_turn_axes_must_be_a_rotation(B):
    with pytest.raises(ValueError, match="turn_axes_obj must be three orthonormal right-handed rows"):
        PlannerConfig(turn_axes_obj=tuple(map(tuple, B)))


@pytest.mark.parametrize("field, value, match", [
    ("collision_transit_substeps", 0, "collision_transit_substeps must be an integer >= 1, got 0"),
    ("collision_transit_substeps", 2.5, "collision_transit_substeps must be an integer >= 1, got 2.5"),
    ("collision_transit_substeps", True, "collision_transit_substeps must be an integer >= 1, got True"),
    ("collision_substeps", -1, "collision_substeps must be an integer >= 0, got -1"),
    ("grasp_table_margin_m", -0.001, "PlannerConfig.grasp_table_margin_m must be finite and >= 0, got -0.001"),
    ("grasp_table_margin_m", float("nan"), "PlannerConfig.grasp_table_margin_m must be finite and >= 0, got nan"),
])
def test_collision_steps_are_validated(field, value, match):
    with pytest.raises(ValueError, match=re.escape(match)):
        PlannerConfig(**{field: value})


def _joint_paths(arm, rng, n_paths: int, W: int, far: dict[int, int]):
    """Site targets (P, W, 4, 4) along smooth random joint paths inside the limits, with the
    waypoint ``far[i]`` of path ``i`` moved 2 m away (out of reach); and each path's first q."""
    lo, hi = np.asarray(arm.q_limits).T
    q_a = rng.uniform(lo + 0.3 * (hi - lo), hi - 0.3 * (hi - lo), (n_paths, arm.num_joints))
    q_b = np.clip(q_a + rng.normal(0.0, 0.25, q_a.shape), lo, hi)
    t = np.linspace(0.0, 1.0, W)[None, :, None]
    q = q_a[:, None] + t * (q_b - q_a)[:, None]
    T = np.asarray(arm.fk(np.asarray(q, np.float32)), np.float64)
    for i, w in far.items():
        T[i, w, :3, 3] += [2.0, 0.0, 0.0]
    return T, q[:, 0]


@jax.jit
def _both_paths(arm, T, keys, q_start, ik):
    """``solve_path`` without and with ``stop_at_failure`` for paths T (P, W, 4, 4), one compile per P."""
    from jaxreorient.planning.kernel import solve_path

    return jax.vmap(lambda Tp, k: [solve_path(arm, Tp, k, q_start, ik, 1, stop) for stop in (False, True)])(T, keys)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("n_paths, far", [(1, {}), (5, {0: 0, 2: 3})])
def test_path_ik_equals_arm_ik_waypoint_by_waypoint(arm, seed, n_paths, far):
    """``solve_path`` (waypoint 0 by ``arm.ik``, the rest in one loop that moves each path on as
    soon as its waypoint is done) gives what ``arm.ik`` gives called waypoint by waypoint with the
    same keys, warm-started from the waypoint before; with ``stop_at_failure`` the same up to the
    first waypoint that misses, and that waypoint's q after it (``far``: path -> a waypoint out of
    reach; a miss at waypoint 0 leaves the path unsolved)."""
    import dataclasses

    import jax.numpy as jnp

    from jaxreorient.kinematics import IKConfig

    rng = np.random.default_rng(seed)
    W, ik = 6, IKConfig(num_seeds=4, max_iters=30)
    T, q_first = _joint_paths(arm, rng, n_paths, W, far)
    q_start = jnp.asarray(q_first[-1] + 0.05, jnp.float32)  # near the last path's start (reachable)
    keys = jax.random.split(jax.random.key(seed), n_paths)
    T32 = jnp.asarray(T, jnp.float32)
    (q_full_all, ok_full_all), (q_stop_all, ok_stop_all) = jax.device_get(_both_paths(arm, T32, keys, q_start, ik))
    ik_path = dataclasses.replace(ik, num_seeds=1)  # _both_paths' one random seed a waypoint
    for i in range(n_paths):
        wkeys = jax.random.split(keys[i], W)
        q_ref, ok_ref, q_prev = [], [], q_start
        for w in range(W):
            res = arm.ik(T32[i, w], wkeys[w], ik if w == 0 else ik_path, q_init=q_prev)
            q_prev = res.q
            q_ref.append(np.asarray(res.q))
            ok_ref.append(bool(res.ok))
        q_ref, ok_ref = np.stack(q_ref), np.array(ok_ref)
        np.testing.assert_allclose(q_full_all[i], q_ref, atol=1e-5)
        np.testing.assert_array_equal(ok_full_all[i], ok_ref)
        q_stop, ok_stop = q_stop_all[i], ok_stop_all[i]
        miss = int(np.argmin(ok_ref)) if not ok_ref.all() else W - 1
        np.testing.assert_allclose(q_stop[:miss + 1], q_ref[:miss + 1], atol=1e-5)
        np.testing.assert_array_equal(ok_stop[:miss + 1], ok_ref[:miss + 1])
        np.testing.assert_array_equal(q_stop[miss + 1:], np.broadcast_to(q_stop[miss], q_stop[miss + 1:].shape))
        assert not ok_stop[miss + 1:].any()
        if i in far:
            assert not ok_ref[far[i]] and miss <= far[i]
    assert ok_full_all[n_paths - 1].all()  # the last path is reachable throughout: something was solved


def test_path_ik_fixed_trip_loop_gives_the_same_paths(arm, monkeypatch):
    """With ``_jax_setup.FIXED_TRIP_LOOPS`` the path loop runs (W - 1) x (max_iters + 1) iterations,
    frozen once the path is done: q and ok equal the early-stopping loop's bit for bit, with and
    without the stop at the first miss."""
    import jax.numpy as jnp

    from jaxreorient import _jax_setup
    from jaxreorient.kinematics import IKConfig

    rng = np.random.default_rng(7)
    T, q_first = _joint_paths(arm, rng, 5, 6, {0: 0, 2: 3})
    args = (arm, jnp.asarray(T, jnp.float32), jax.random.split(jax.random.key(7), 5),
            jnp.asarray(q_first[-1] + 0.05, jnp.float32), IKConfig(num_seeds=4, max_iters=30))
    expected = jax.device_get(_both_paths(*args))
    monkeypatch.setattr(_jax_setup, "FIXED_TRIP_LOOPS", True)
    # A new function object, so its trace does not come from the early-stopping form's cache.
    got = jax.device_get(jax.jit(lambda *a: _both_paths.__wrapped__(*a))(*args))
    for (q_a, ok_a), (q_b, ok_b) in zip(expected, got):
        np.testing.assert_array_equal(q_a, q_b)
        np.testing.assert_array_equal(ok_a, ok_b)
    assert not expected[1][1][0].any() and expected[1][1][4].all()  # path 0 misses at once, path 4 is whole

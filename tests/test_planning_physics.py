"""Evaluate by physics (PlannerConfig.physics): K = 0 is the analytic planner exactly; a placement
that the standing set accepts but that topples is rejected; the MJX and C backends agree on the
pass decisions; batch and single-pose planning agree; bad settings are refused."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from jaxreorient.planning import PhysicsEvaluate, PlanFailure, PlannerConfig, plan_reorientation, \
    plan_reorientation_batch
from jaxreorient.planning.physics import NOT_ROLLED, roll_in_trial_order
from jaxreorient.stability import StabilityConfig
from sim.arm import PANDA_HOME, default_arm
from sim.objects import make_object, pose_from_nominal
from sim.stability_model import stability_mjcf


@pytest.fixture(scope="module")
def arm():
    return default_arm()


def _edge_spec():
    """The juice box with a fourth condition in S: balanced on an edge (its y + z diagonal up, 45 deg
    from upright), which the analytic check accepts and no real box keeps."""
    spec = make_object("juice_box").spec
    edge = np.array([0.0, 1.0, 1.0]) / np.sqrt(2.0)
    return dataclasses.replace(spec, standing_axes_obj=np.vstack([spec.standing_axes_obj, edge]),
                               standing_names=(*spec.standing_names, "on_edge"))


def test_no_samples_is_the_analytic_planner(arm):
    spec = make_object("drill").spec
    physics = PhysicsEvaluate(stability_mjcf("drill"), samples=0)
    for rpy in [(0, 0, 60), (90, 0, 30), (0, 90, -40)]:
        T = pose_from_nominal(spec, rpy)
        plain = plan_reorientation(arm, spec, T, jax.random.key(1), q_start=PANDA_HOME)
        zero = plan_reorientation(arm, spec, T, jax.random.key(1), PlannerConfig(physics=physics), q_start=PANDA_HOME)
        assert (plain.plan is None) == (zero.plan is None), rpy
        if plain.plan is not None:
            assert (plain.plan.axis, plain.plan.angle, plain.plan.grasp_index) == (
                zero.plan.axis, zero.plan.angle, zero.plan.grasp_index), rpy
            np.testing.assert_array_equal(plain.plan.q_waypoints, zero.plan.q_waypoints)
        np.testing.assert_array_equal(plain.table.failure, zero.table.failure)
        assert zero.physics is None and "physics_pass_rate" not in zero.to_dict()["candidates"][0]


def test_a_placement_on_an_edge_passes_S_but_not_physics(arm):
    spec = _edge_spec()
    T = pose_from_nominal(spec, (0, 0, 0))
    R_goal = T[:3, :3] @ Rotation.from_euler("x", 45, degrees=True).as_matrix()  # the edge condition
    analytic = plan_reorientation(arm, spec, T, jax.random.key(0), R_world_obj_goal=R_goal, q_start=PANDA_HOME)
    assert analytic.plan is not None and analytic.plan.axis_name == "roll" and analytic.plan.level == 0, analytic.reason
    cfg = PlannerConfig(physics=PhysicsEvaluate(stability_mjcf("juice_box"), samples=8),
                        alternative_grasps_deg=())
    res = plan_reorientation(arm, spec, T, jax.random.key(0), cfg, R_world_obj_goal=R_goal, q_start=PANDA_HOME)
    # The analytic choice, rolled out 8 times, topples every time: rejected as unstable.
    assert res.table.failure[0, 0] == int(PlanFailure.UNSTABLE), res.table.failure
    assert res.physics[0, 0] == 0.0
    assert res.plan is None or (res.plan.level, res.plan.axis) != (0, 0)
    cand = next(c for c in res.to_dict()["candidates"] if c["level"] == 0 and c["axis"] == "roll")
    assert cand["reason"] == "unstable" and cand["physics_pass_rate"] == 0.0
    if res.plan is None:
        assert "unstable" in res.reason
    # Never rolled out: candidates that fail the kinematic or analytic checks.
    rolled = res.physics >= 0
    assert np.all((res.table.failure[rolled] & ~int(PlanFailure.UNSTABLE)) == 0)


def test_a_stable_placement_passes_and_batch_equals_single(arm):
    spec = make_object("drill").spec
    cfg = PlannerConfig(physics=PhysicsEvaluate(stability_mjcf("drill"), samples=4, threshold=0.5))
    T = np.stack([pose_from_nominal(spec, rpy) for rpy in [(0, 0, 70), (0, 0, -110)]])
    key = jax.random.key(2)
    batch = plan_reorientation_batch(arm, spec, T, key, cfg, q_start=PANDA_HOME)
    assert batch["found"].all() and batch["physics"].shape == batch["failure"].shape
    for i, k in enumerate(jax.random.split(key, 2)):
        single = plan_reorientation(arm, spec, T[i], k, cfg, q_start=PANDA_HOME)
        assert (single.plan.axis, single.plan.angle, single.plan.level) == (
            batch["axis"][i], batch["angle"][i], batch["level"][i])
        np.testing.assert_array_equal(single.physics, batch["physics"][i])  # a candidate's samples are its own
        # An upright drill turned about the table normal stays upright: its chosen yaw passes.
        assert single.plan.axis_name == "yaw" and single.physics[single.plan.level, 2] >= 0.5


@pytest.mark.slow
def test_mjx_and_c_backends_agree_on_the_pass_decisions(arm):
    spec = _edge_spec()
    T = pose_from_nominal(spec, (0, 0, 0))
    R_goal = T[:3, :3] @ Rotation.from_euler("x", 45, degrees=True).as_matrix()
    rates = {}
    for backend in ("mujoco", "mjx"):
        # every feasible candidate on both: the whole table to compare
        # MJX to the end (no C tail): the backends compared, not one of them twice.
        cfg = PlannerConfig(physics=PhysicsEvaluate(stability_mjcf("juice_box"), samples=8, backend=backend,
                                                    candidates_per_call=0,
                                                    stability=StabilityConfig(mjx_tail_to_c=0)),
                            alternative_grasps_deg=())
        res = plan_reorientation(arm, spec, T, jax.random.key(0), cfg, R_world_obj_goal=R_goal, q_start=PANDA_HOME)
        rates[backend] = res.physics
    rolled = rates["mujoco"] >= 0
    np.testing.assert_array_equal(rolled, rates["mjx"] >= 0)
    # Same release samples on both; the physics differ a little: within sampling noise of K = 8.
    assert np.abs(rates["mujoco"][rolled] - rates["mjx"][rolled]).max() <= 0.25
    np.testing.assert_array_equal(rates["mujoco"][rolled] >= 0.9, rates["mjx"][rolled] >= 0.9)


@settings(max_examples=60, deadline=None)
@given(data=st.data(), per_call=st.integers(0, 4))
def test_roll_in_trial_order_is_the_walk_down_each_poses_candidates(data, per_call):
    # The reference: per pose, its candidates one by one in order until one passes.
    n = data.draw(st.integers(1, 40))
    pose_of = np.sort(np.array(data.draw(st.lists(st.integers(0, 5), min_size=n, max_size=n))))
    todo = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    table = np.array(data.draw(st.lists(st.sampled_from([0.0, 0.5, 0.875, 1.0]), min_size=n, max_size=n)))
    calls = []

    def roll(lanes):
        assert todo[lanes].all() and len(set(lanes.tolist())) == len(lanes)
        calls.append(lanes)
        return table[lanes]

    rates, failed = roll_in_trial_order(roll, todo, pose_of, 0.9, per_call)
    rolled = rates != NOT_ROLLED
    np.testing.assert_array_equal(rates[rolled], table[rolled])
    np.testing.assert_array_equal(failed, rolled & (table < 0.9))
    for pose in np.unique(pose_of):
        lanes = np.flatnonzero((pose_of == pose) & todo)
        passes = [i for i in lanes if table[i] >= 0.9]
        stop = passes[0] if passes else np.inf
        assert all(rolled[i] for i in lanes if i <= stop)  # up to the first pass: all rolled out
        beyond = [i for i in lanes if i > stop and rolled[i]]
        assert len(beyond) <= (len(lanes) if per_call == 0 else per_call - 1)
        # the first lane that passes among those rolled out is the walk's choice
        assert next((i for i in lanes if rolled[i] and not failed[i]), None) == (passes[0] if passes else None)
        if per_call:  # never more than per_call of a pose in one call
            assert all(np.sum(pose_of[c] == pose) <= per_call for c in calls)
    assert not calls or per_call != 0 or len(calls) == 1


@pytest.mark.parametrize("seed", [0, 3])
@pytest.mark.parametrize("per_call", [1, 2])
def test_rolling_out_in_trial_order_chooses_as_the_full_table(arm, seed, per_call):
    # The reference: every feasible candidate rolled out (0 per call), then the first in trial
    # order that passes, found by walking the table as Algorithm 1 does. Drill drops, 15 deg of
    # slip and a threshold of 1 make physics reject some candidates (checked: else the order
    # would not be tested).
    from experiments.sweep import start_poses
    from jaxreorient.stability import ReleaseNoise, StabilityConfig

    spec = make_object("drill").spec
    _, _, T = start_poses("drill", 8, 0, "drops")
    stab = StabilityConfig(noise=ReleaseNoise(slip_std_rad=float(np.deg2rad(15.0))))

    def plan(T_world_obj, k):
        cfg = PlannerConfig(physics=PhysicsEvaluate(stability_mjcf("drill"), samples=4, threshold=1.0, stability=stab,
                                                    candidates_per_call=k), alternative_grasps_deg=())
        return plan_reorientation(arm, spec, T_world_obj, jax.random.key(seed), cfg, q_start=PANDA_HOME)

    rejected_first = skipped_after = 0
    for i in [1, 3, 4, 5]:
        full, lazy = plan(T[i], 0), plan(T[i], per_call)
        order = [(lv, ax) for lv in range(full.table.failure.shape[0]) for ax in PlannerConfig().search.axis_order]
        passing = [c for c in order if full.table.failure[c] == 0]
        if not passing:
            assert full.plan is None and lazy.plan is None, i
        else:
            assert (lazy.plan.level, lazy.plan.axis) == (full.plan.level, full.plan.axis) == passing[0], i
            np.testing.assert_array_equal(lazy.plan.q_waypoints, full.plan.q_waypoints)
        rolled = lazy.physics >= 0
        np.testing.assert_array_equal(lazy.physics[rolled], full.physics[rolled])  # a candidate's samples are its own
        stop = order.index(passing[0]) if passing else len(order)
        feasible = [c for c in order if full.physics[c] >= 0]
        before = [c for c in feasible if order.index(c) <= stop]
        after = [c for c in feasible if order.index(c) > stop]
        assert all(rolled[c] for c in before), i  # every one up to the chosen one is rolled out
        assert sum(rolled[c] for c in after) <= per_call - 1, i  # at most per_call - 1 beyond it
        rejected_first += len(before) > 1
        skipped_after += sum(not rolled[c] for c in after)
    assert rejected_first and skipped_after  # physics chose a later candidate, and rollouts were saved


@pytest.mark.parametrize("kwargs, match", [
    ({"candidates_per_call": -1}, "candidates_per_call must be an integer >= 0"),
    ({"candidates_per_call": 1.5}, "candidates_per_call must be an integer >= 0"),
    ({"candidates_per_call": True}, "candidates_per_call must be an integer >= 0"),
    ({"samples": -1}, "samples must be an integer >= 0"),
    ({"samples": 2.5}, "samples must be an integer >= 0"),
    ({"threshold": 1.5}, r"threshold must lie in \[0, 1\]"),
    ({"threshold": float("nan")}, r"threshold must lie in \[0, 1\]"),
    ({"body": "nope"}, "body 'nope' is not a body of model_xml"),
    ({"backend": "gpu"}, "backend must be one of"),
    ({"model_xml": "<not mjcf/>"}, "must be MJCF text"),
    ({"model_xml": "<mujoco><worldbody><body name='object'/></worldbody></mujoco>"}, "exactly one free joint"),
])
def test_bad_physics_settings_are_refused(kwargs, match):
    args = {"model_xml": stability_mjcf("drill")} | kwargs
    with pytest.raises(ValueError, match=match):
        PhysicsEvaluate(**args)
    with pytest.raises(ValueError, match="physics must be a PhysicsEvaluate"):
        PlannerConfig(physics="physics")

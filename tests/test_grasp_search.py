"""The continuous grasp search around the handle: the grasp family against spec.grasps_around_handle
and scipy, the IK derivative against jax.jacfwd of Arm.ik and finite differences, the reachability
cost's gradient against finite differences, a pose only the search can plan (checked by MuJoCo's
FK and by the exact planner), Algorithm 1's choice for G_f kept, bad input.

Compiles dominate: the tests share one search configuration (one compile of the optimiser) and the
planner programs test_planning.py compiles too (batch of 8, single pose)."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxreorient.geometry import exp_so3
from jaxreorient.planning import (
    GraspSearchConfig,
    grasp_frame,
    object_offset_range,
    reachability_cost,
    search_grasp,
)
from jaxreorient.kinematics import Arm, IKConfig, ik_sensitivity
from jaxreorient.planning import PlannerConfig, plan_reorientation, plan_reorientation_batch
from sim.arm import PANDA_HOME, arm_mjcf
from sim.objects import make_object, pose_from_nominal

# float64: gradients against finite differences, grasp frames against scipy, and the IK's
# derivative against its own finite differences need float64's resolution.
pytestmark = pytest.mark.float64

# The chair turned 164 deg about its handle (and 27 deg of yaw) from nominal: neither G_f nor the
# grasps turned by 90, -90 or 180 deg about the handle give a plan; a grasp found by the search does.
RESCUE_RPY_DEG = (164.0, 0.0, -27.0)
SEARCH = PlannerConfig(grasp_search=GraspSearchConfig())


@pytest.fixture(scope="module")
def arm():
    return Arm.from_mjcf(arm_mjcf(), "link0", "ee")


@pytest.fixture(scope="module")
def chair():
    spec = make_object("chair").spec
    T = pose_from_nominal(spec, RESCUE_RPY_DEG)
    return spec, T


@pytest.fixture(scope="module")
def rescued(arm, chair):
    spec, T = chair
    return plan_reorientation(arm, spec, T, jax.random.key(0), SEARCH, q_start=PANDA_HOME)


def _mujoco_fk(q: np.ndarray) -> np.ndarray:
    """(W, 4, 4) T_base_ee of the site ``ee`` in ``link0``'s frame, by MuJoCo's own kinematics."""
    m = mujoco.MjModel.from_xml_string(arm_mjcf())
    d = mujoco.MjData(m)
    bid, sid = m.body("link0").id, m.site("ee").id
    out = []
    for qq in q:
        d.qpos[:7] = qq
        mujoco.mj_kinematics(m, d)
        R_wb, p_wb = d.xmat[bid].reshape(3, 3), d.xpos[bid]
        T = np.eye(4)
        T[:3, :3] = R_wb.T @ d.site_xmat[sid].reshape(3, 3)
        T[:3, 3] = R_wb.T @ (d.site_xpos[sid] - p_wb)
        out.append(T)
    return np.stack(out)


# ------------------------------------------------------------------------------------------------
# The grasp family
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["drill", "hammer", "juice_box"])
def test_grasp_family_contains_the_discrete_grasps_and_matches_scipy(name):
    spec = make_object(name).spec
    phis = np.deg2rad([90.0, -90.0, 180.0])
    np.testing.assert_allclose(grasp_frame(spec, 0.0, phis), spec.grasps_around_handle(phis), atol=1e-12)
    T0 = grasp_frame(spec, 0.0, 0.0)
    np.testing.assert_allclose(T0[:3, :3], spec.T_obj_grasp[:3, :3], atol=1e-12)
    # G_f itself where it lies on the bounding box; else (the juice box, whose cap rises above G_f)
    # the same frame moved along its approach axis onto the box.
    offset = T0[:3, 3] - spec.T_obj_grasp[:3, 3]
    np.testing.assert_allclose(np.cross(offset, spec.T_obj_grasp[:3, 1]), 0.0, atol=1e-12)
    if name != "juice_box":
        np.testing.assert_allclose(offset, 0.0, atol=1e-12)
    rng = np.random.default_rng(0)
    lo, hi = object_offset_range(spec)
    s, phi, tilt = rng.uniform(lo, hi, 6), rng.uniform(-np.pi, np.pi, 6), rng.uniform(-0.3, 0.3, 6)
    T = grasp_frame(spec, s.reshape(2, 3), phi.reshape(2, 3), tilt.reshape(2, 3)).reshape(6, 4, 4)
    R_ref = spec.T_obj_grasp[:3, :3] @ Rotation.from_euler("XZ", np.stack([phi, tilt], 1)).as_matrix()
    np.testing.assert_allclose(T[:, :3, :3], R_ref, atol=1e-12)
    # The origin is on the box surface, on the approach ray from the handle's centre line at s.
    o = T[:, :3, 3]
    assert np.all(o >= -1e-12) and np.all(o <= spec.bbox_size + 1e-12)
    on_face = np.minimum(np.abs(o), np.abs(o - spec.bbox_size)).min(axis=1)
    np.testing.assert_allclose(on_face, 0.0, atol=1e-12)
    centre = (spec.T_obj_grasp[:3, 3] + spec.handle_depth_m * spec.T_obj_grasp[:3, 1])[None] + s[:, None] * spec.T_obj_grasp[:3, 0]
    np.testing.assert_allclose(np.cross(o - centre, T[:, :3, 1]), 0.0, atol=1e-12)


# ------------------------------------------------------------------------------------------------
# Derivatives
# ------------------------------------------------------------------------------------------------


def test_ik_sensitivity_is_the_ik_derivative(arm):
    """ik_sensitivity equals jax.jacfwd of Arm.ik (implicit function theorem) and finite differences of
    a warm-started solve, at a reachable target."""
    q_true = np.array([0.3, -0.4, 0.2, -2.0, 0.3, 1.8, 0.5])
    T = np.asarray(arm.fk(q_true))
    cfg = IKConfig(num_seeds=1, max_iters=16)
    key = jax.random.key(1)

    @jax.jit
    def solve(x):
        T_x = jnp.asarray(T).at[:3, :3].set(exp_so3(x[3:]) @ T[:3, :3]).at[:3, 3].add(x[:3])
        return arm.ik(T_x, key, cfg, q_init=q_true).q

    q_star = solve(jnp.zeros(6))
    np.testing.assert_allclose(q_star, q_true, atol=1e-9)
    S = np.asarray(ik_sensitivity(arm, q_star, cfg.rot_weight))
    np.testing.assert_allclose(S, np.asarray(jax.jit(jax.jacfwd(solve))(jnp.zeros(6))), atol=1e-9)
    h = 1e-5
    fd = np.stack([(solve(h * e) - solve(-h * e)) / (2 * h) for e in np.eye(6)], axis=1)
    np.testing.assert_allclose(S, fd, atol=2e-4)


@pytest.mark.parametrize("case", ["reachable_with_penalties", "out_of_reach"])
def test_reachability_cost_gradient_matches_finite_differences(arm, case):
    spec = make_object("drill").spec
    if case == "reachable_with_penalties":  # margins wide enough that limit, table and jump terms act
        T = spec.resting_pose(0, 0.3, xy=(0.5, 0.1))
        gs = GraspSearchConfig(limit_margin_rad=1.0, table_extra_m=0.3, jump_margin_rad=1.0)
        theta = np.array([0.01, 0.1, 0.05])
    else:  # beyond the arm's reach: the residual, by the envelope theorem
        T = spec.resting_pose(0, 0.3, xy=(1.1, 0.1))
        gs = GraspSearchConfig(limit_margin_rad=0.0, table_extra_m=0.0, jump_margin_rad=0.0, joint_weight_m_per_rad=0.0)
        theta = np.array([0.01, 0.4, 0.05])
    # IK run to convergence, so that finite differences see the smooth solution, not the iteration count.
    cfg = PlannerConfig(ik=IKConfig(num_seeds=8, max_iters=300), grasp_search=gs)
    key = jax.random.key(0)
    r = reachability_cost(arm, spec, T, 2, 0.5, theta, key, cfg, q_start=PANDA_HOME)
    # The gradient is that of the path solved warm-started at its solution (see reachability_cost).
    assert reachability_cost(arm, spec, T, 2, 0.5, theta, key, cfg, q_init=r.q, with_grad=False).cost == pytest.approx(
        r.cost, rel=1e-6, abs=1e-15)
    if case == "reachable_with_penalties":
        assert r.feasible and r.terms["residual"] < 1e-12
        assert r.terms["limit"] > 0 and r.terms["table"] > 0 and r.terms["jump"] > 0
    else:
        assert not r.feasible and r.terms["residual"] > 0.1
    h = 1e-4
    fd = []
    for e in np.eye(3):
        c = [reachability_cost(arm, spec, T, 2, 0.5, theta + sign * h * e, key, cfg, q_init=r.q, with_grad=False).cost
             for sign in (1, -1)]
        fd.append((c[0] - c[1]) / (2 * h))
    np.testing.assert_allclose(r.grad, fd, rtol=2e-4, atol=1e-7 * np.abs(r.grad).max())


# ------------------------------------------------------------------------------------------------
# The search in the planner
# ------------------------------------------------------------------------------------------------


def test_search_finds_a_verified_plan_where_no_other_grasp_has_one(arm, chair, rescued):
    spec, T = chair
    plain = plan_reorientation(arm, spec, T, jax.random.key(0), q_start=PANDA_HOME)
    assert plain.plan is None and "alternative grasps" in plain.reason
    plan = rescued.plan
    assert plan is not None, rescued.reason
    assert plan.grasp_index == 1 + len(SEARCH.alternative_grasps_deg)
    s, phi, tilt = plan.grasp_params
    gs = SEARCH.grasp_search
    assert gs.offset_range_m[0] <= s <= gs.offset_range_m[1] and gs.tilt_range_rad[0] <= tilt <= gs.tilt_range_rad[1]
    np.testing.assert_allclose(plan.T_obj_grasp, grasp_frame(spec, s, phi, tilt), atol=1e-9)
    # G_f's table is the one reported, as without the search.
    np.testing.assert_array_equal(rescued.table.failure, plain.table.failure)
    # Every waypoint solves: MuJoCo's FK of the planned q reaches the hand target within the IK tolerances.
    cfg = SEARCH
    T_target = plan.T_world_obj_waypoints @ plan.T_obj_grasp
    back = np.zeros(len(plan.phases))
    back[[0, -1]] = cfg.approach_m
    T_target[:, :3, 3] -= back[:, None] * T_target[:, :3, 1]
    T_fk = _mujoco_fk(plan.q_waypoints)
    assert np.linalg.norm(T_fk[:, :3, 3] - T_target[:, :3, 3], axis=1).max() <= cfg.ik.pos_tol
    cos = np.clip((np.trace(np.swapaxes(T_fk[:, :3, :3], 1, 2) @ T_target[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)
    assert np.arccos(cos).max() <= cfg.ik.rot_tol
    lo, hi = np.asarray(arm.q_limits).T
    assert np.all(plan.q_waypoints >= lo) and np.all(plan.q_waypoints <= hi)
    assert np.abs(np.diff(plan.q_waypoints, axis=0)).max() <= cfg.max_joint_step
    up = plan.T_world_obj_final[:3, :3] @ spec.standing_axes_obj.T
    assert up[2].max() >= np.cos(spec.standing_tol_rad)
    # The exact planner alone, given that grasp as G_f, plans the same re-grasp.
    again = plan_reorientation(arm, dataclasses.replace(spec, T_obj_grasp=plan.T_obj_grasp), T, jax.random.key(0),
                               dataclasses.replace(SEARCH, alternative_grasps_deg=(), grasp_search=None),
                               q_start=PANDA_HOME)
    assert again.plan is not None and (again.plan.axis, again.plan.angle, again.plan.level) == (
        plan.axis, plan.angle, plan.level)
    np.testing.assert_allclose(again.plan.q_waypoints, plan.q_waypoints, atol=1e-12)


def test_batch_search_keeps_g_f_plans_and_equals_single_pose_calls(arm, chair):
    spec, T_rescue = chair
    rpys = [(0, 0, 60), (0, 0, -120), (90, 0, 30), (60, 50, 10), (0, 0, 150), (170, 0, 10), (0, 0, 5)]
    T = [T_rescue] + [pose_from_nominal(spec, rpy) for rpy in rpys]
    T = np.stack(T)
    key = jax.random.key(0)
    plain = plan_reorientation_batch(arm, spec, T, key, q_start=PANDA_HOME)
    ours = plan_reorientation_batch(arm, spec, T, key, SEARCH, q_start=PANDA_HOME)
    kept = plain["found"]
    for k in ("found", "level", "axis", "angle", "grasp_index", "grasp_params", "T_obj_grasp", "q"):
        np.testing.assert_array_equal(ours[k][kept], plain[k][kept], err_msg=k)
    new = ours["found"] & ~plain["found"]
    assert new[0] and np.all(ours["grasp_index"][new] == 4) and np.all(plain["grasp_index"][kept] < 4)
    np.testing.assert_array_equal(plain["grasp_params"][kept & (plain["grasp_index"] == 0)], 0.0)
    keys = jax.random.split(key, len(T))
    for i in range(len(T)):
        single = plan_reorientation(arm, spec, T[i], keys[i], SEARCH, q_start=PANDA_HOME)
        assert (single.plan is not None) == bool(ours["found"][i]), i
        if single.plan is not None:
            assert (single.plan.axis, single.plan.angle, single.plan.grasp_index) == (
                ours["axis"][i], ours["angle"][i], ours["grasp_index"][i]), i
            np.testing.assert_allclose(single.plan.T_obj_grasp, ours["T_obj_grasp"][i], atol=1e-12)


def test_search_grasp_reports_its_starts_and_why_it_fails(arm, chair):
    spec, T = chair
    res = search_grasp(arm, spec, T, jax.random.key(0), SEARCH, q_start=PANDA_HOME)
    gs = SEARCH.grasp_search
    st = res.starts
    P = gs.num_starts * gs.max_candidates
    assert st["theta_best"].shape == (P, 3) and st["cost_trace"].shape == (P, gs.steps)
    assert np.all(np.isfinite(st["cost_best"][st["live"]])) and np.all(np.isfinite(st["cost_trace"]))
    assert np.all(st["verified"] <= st["tried"]) and st["tried"].sum() <= gs.verify_top
    lo = np.array([gs.offset_range_m[0], -np.pi, gs.tilt_range_rad[0]])
    hi = np.array([gs.offset_range_m[1], np.pi, gs.tilt_range_rad[1]])
    assert np.all(st["theta_best"] >= lo - 1e-12) and np.all(st["theta_best"] <= hi + 1e-12)
    assert res.plan is not None and res.reason is None
    # A pose whose every candidate ends off S: no grasp can help, and the search says so.
    T_off = pose_from_nominal(spec, (40, 30, 0))
    none = search_grasp(arm, spec, T_off, jax.random.key(0),
                        SEARCH, q_start=PANDA_HOME)
    assert none.plan is None and "standing in S" in none.reason and not none.starts["live"].any()


@pytest.mark.parametrize(
    "bad, match",
    [
        ("steps", "steps must be an integer >= 1"),
        ("num_starts", "num_starts must be an integer >= 1"),
        ("empty_offsets", r"offset_range_m is empty"),
        ("empty_tilt", r"tilt_range_rad is empty"),
        ("phi_range", "spans more than 2 pi"),
        ("learning_rate", "3 positive finite step sizes"),
        ("verify_top", "exceeds num_starts"),
        ("config_type", "GraspSearchConfig or None"),
        ("off_the_box", "out of chair's bounding box"),
        ("axis", "axis must be 0, 1 or 2"),
        ("grasp_params", "3 finite numbers"),
        ("frame_nan", "must be finite"),
    ],
)
def test_bad_input_is_refused_before_compiling(arm, chair, bad, match):
    spec, T = chair
    with pytest.raises(ValueError, match=match):
        if bad == "steps":
            GraspSearchConfig(steps=0)
        elif bad == "num_starts":
            GraspSearchConfig(num_starts=-2)
        elif bad == "empty_offsets":
            GraspSearchConfig(offset_range_m=(0.02, -0.02))
        elif bad == "empty_tilt":
            GraspSearchConfig(tilt_range_rad=(0.1, 0.0))
        elif bad == "phi_range":
            GraspSearchConfig(phi_range_rad=(-4.0, 4.0))
        elif bad == "learning_rate":
            GraspSearchConfig(learning_rate=(0.01, 0.0, 0.04))
        elif bad == "verify_top":
            GraspSearchConfig(verify_top=25)
        elif bad == "config_type":
            PlannerConfig(grasp_search={"steps": 10})
        elif bad == "off_the_box":
            cfg = PlannerConfig(grasp_search=GraspSearchConfig(offset_range_m=(-0.5, 0.5)))
            plan_reorientation(arm, spec, T, jax.random.key(0), cfg)
        elif bad == "axis":
            reachability_cost(arm, spec, T, 3, 0.5, np.zeros(3), jax.random.key(0))
        elif bad == "grasp_params":
            reachability_cost(arm, spec, T, 0, 0.5, np.zeros(2), jax.random.key(0))
        elif bad == "frame_nan":
            grasp_frame(spec, np.nan, 0.0)


def test_plan_cli_reports_what_the_library_plans(tmp_path, chair, capsys):
    """``jaxreorient plan --grasp-search`` plans the pose as the library does with the CLI's arm (the
    default arm, with its collision spheres) and names the grasp found, or exits 1 with the reason.
    (The ghost arm's rescue of this pose turns the chair's back into the table: with collisions
    checked no grasp serves it.)"""
    from experiments.cli import main
    from sim.arm import default_arm

    spec, T = chair
    lib = plan_reorientation(default_arm(), spec, T, jax.random.key(0), SEARCH, q_start=PANDA_HOME)
    out = tmp_path / "plan.json"
    rpy = ",".join(str(v) for v in RESCUE_RPY_DEG)
    assert main(["plan", "chair", "--rpy-deg", rpy, "--grasp-search", "--json", str(out)]) == (0 if lib.plan else 1)
    d = json.loads(out.read_text())
    c = d["chosen"]
    if lib.plan is None:
        assert c is None and "continuous grasp search" in d["reason"], d["reason"]
        return
    assert c is not None and c["grasp_index"] == lib.plan.grasp_index
    assert (c["axis"], c["level"]) == (lib.plan.axis_name, lib.plan.level)
    s, phi, tilt = lib.plan.grasp_params
    np.testing.assert_allclose([c["grasp_params"]["s_m"], c["grasp_params"]["phi_deg"], c["grasp_params"]["tilt_deg"]],
                               [s, np.degrees(phi), np.degrees(tilt)], atol=1e-9)


def test_evaluate_poses_runs_the_search_like_the_planner(arm, chair, rescued):
    """``evaluate_poses`` with ``PlannerConfig.grasp_search`` plans the rescued pose's first step
    with the searched grasp, as ``plan_reorientation`` does, and leaves a G_f pose as it was."""
    from jaxreorient.evaluation import evaluate_poses

    spec, T = chair
    T_easy = pose_from_nominal(spec, (0.0, 0.0, 60.0))
    ev = evaluate_poses(arm, spec, np.stack([T, T_easy]), SEARCH, jax.random.key(0), max_steps=1, chunk_size=1,
                        q_start=PANDA_HOME)
    plain = evaluate_poses(arm, spec, np.stack([T, T_easy]), dataclasses.replace(SEARCH, grasp_search=None),
                           jax.random.key(0), max_steps=1, chunk_size=1, q_start=PANDA_HOME)
    assert not plain.found[0] and ev.found[0]
    assert ev.grasp_index[0] == rescued.plan.grasp_index
    assert (ev.axis[0], ev.level[0]) == (rescued.plan.axis, rescued.plan.level)
    np.testing.assert_allclose(ev.angle_rad[0], rescued.plan.angle, atol=1e-6)
    assert plain.found[1] and ev.grasp_index[1] == plain.grasp_index[1] == 0
    np.testing.assert_array_equal(ev.steps[1], plain.steps[1])

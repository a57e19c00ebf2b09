"""The vision-in-the-loop episode end to end in the simulated world, its faults, and the demo command."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxreorient.loop import (
    EpisodeConfig,
    Goal,
    StepLogger,
    StepOutcome,
    nearest_condition,
    run_episode,
    snap_to_rest,
    stand_turns,
    turns_to_condition,
)
from jaxreorient.perception.estimator import EstimateResult, PoseEstimator
from jaxreorient.perception.ransac import PoseStatus
from jaxreorient.world import Frame
from sim import OBJECT_NAMES, CameraConfig, SimWorld, make_object
from experiments.common import get_database
from sim.arm import PANDA_HOME, default_arm
from sim.objects import pose_from_nominal

CAM = CameraConfig(width=448, height=448)


@pytest.fixture(scope="module")
def drill_db(tmp_path_factory):
    return get_database("drill", CAM, yaw_step_deg=30.0, path=tmp_path_factory.mktemp("db") / "drill.npz",
                        progress=False)


@pytest.fixture(scope="module")
def arm():
    return default_arm()


class _ListLogger:
    """A logger of the loop's contract (:class:`jaxreorient.loop.StepLogger`) that only keeps what it gets."""

    def __init__(self):
        self.calls = []

    def log_step(self, record, frame):
        self.calls.append((record, frame, record.outcome))


def test_episode_brings_a_yawed_drill_to_nominal(drill_db, arm):
    logger = _ListLogger()
    assert isinstance(logger, StepLogger)
    with SimWorld("drill", camera=CAM, seed=2) as world:
        world.reset(pose_from_nominal(world.spec, (0, 0, 75)))
        res = run_episode(world, PoseEstimator(drill_db), arm, world.spec, EpisodeConfig(max_steps=3), q_home=PANDA_HOME,
                          logger=logger)
        assert res.success, res.reason
        # The logger contract: one log_step per step, in order, with the step's record (its outcome
        # known) and the frame it was estimated from.
        assert [c[0] for c in logger.calls] == res.steps
        assert [c[2] for c in logger.calls] == [s.outcome for s in res.steps]
        assert StepOutcome.PENDING not in [c[2] for c in logger.calls]
        for _, frame, _ in logger.calls:
            assert isinstance(frame, Frame) and frame.rgb.shape == (CAM.height, CAM.width, 3) and frame.K.shape == (3, 3)
        # The A the first plan was asked for turns the estimate onto the nominal (eq. 2, by the planner).
        first = res.steps[0]
        R_goal = np.asarray(first.T_world_obj_est)[:3, :3] @ Rotation.from_euler(
            "ZYX", np.deg2rad(first.A_deg[::-1])).as_matrix()
        assert np.degrees(Rotation.from_matrix(R_goal.T @ world.spec.T_world_obj_nominal[:3, :3]).magnitude()) < 3.0
        assert res.final_goal_err_deg < 5.0
        assert res.steps[0].outcome == "executed" and res.steps[0].plan["axis"] == "yaw"
        assert res.steps[-1].outcome == "done"
        for s in res.steps:
            assert s.found and s.est_err_deg < 3.0
            assert {"estimate"} <= set(s.timings_ms)
        json.dumps(res.to_dict(), default=lambda o: None)  # serialisable


def test_object_out_of_view_ends_with_not_found(drill_db, arm):
    with SimWorld("drill", camera=CAM) as world:
        T = world.spec.resting_pose(0, yaw=1.0, xy=(0.2, 0.7))  # on the table, outside the camera view
        world.reset(T)
        res = run_episode(world, PoseEstimator(drill_db), arm, world.spec, EpisodeConfig(max_steps=2), q_home=PANDA_HOME)
        assert not res.success
        assert res.steps[-1].outcome == "not_found" and "not found" in res.reason
        np.testing.assert_allclose(world.object_pose(), T, atol=1e-3)  # nothing was done to it


def test_step_limit_is_reported(drill_db, arm):
    with SimWorld("drill", camera=CAM, seed=1) as world:
        world.reset(pose_from_nominal(world.spec, (0, 0, 120)))
        res = run_episode(world, PoseEstimator(drill_db), arm, world.spec,
                          EpisodeConfig(max_steps=1, success_tol_rad=np.deg2rad(0.01)), q_home=PANDA_HOME)
        assert not res.success and "step limit" in res.reason
        assert res.steps[-1].outcome == "step_limit"


@pytest.mark.parametrize("kwargs, match", [
    ({"goal": "upside_down"}, "goal"),
    ({"max_steps": 0}, "max_steps"),
    ({"rest_snap_deg": -1.0}, "rest_snap_deg"),
    ({"rest_snap_deg": float("nan")}, "rest_snap_deg"),
    ({"rest_snap_deg": 45.0}, "rest_snap_deg"),
    ({"reposition_step_deg": 0.5}, "reposition_step_deg"),
    ({"reposition_step_deg": float("inf")}, "reposition_step_deg"),
])
def test_episode_config_is_validated(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EpisodeConfig(**kwargs)


def test_goal_strings_become_the_enum_and_a_logger_without_log_step_is_refused(drill_db, arm):
    assert EpisodeConfig(goal="support_face").goal is Goal.SUPPORT_FACE
    with SimWorld("drill", camera=CAM) as world:
        with pytest.raises(ValueError, match="logger must have a log_step"):
            run_episode(world, PoseEstimator(drill_db), arm, world.spec, logger=lambda rec, frame: None)


# ---- resting-pose snap and the support-face turns (no physics, no vision) --------------------------

def _tilted_about_centre(spec, T, rotvec):
    """T turned by the world rotation ``rotvec`` (radians) about the bounding-box centre."""
    R_d = Rotation.from_rotvec(rotvec).as_matrix()
    c = T[:3, :3] @ (0.5 * spec.bbox_size) + T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R_d @ T[:3, :3]
    out[:3, 3] = c - out[:3, :3] @ (0.5 * spec.bbox_size)
    return out


CONDITIONS = [(o, m) for o in OBJECT_NAMES for m in range(len(make_object(o).spec.standing_names))]


@pytest.mark.parametrize("name, m", CONDITIONS)
@pytest.mark.parametrize("tilt_deg, yaw", [(0.0, 0.3), (4.0, -2.0), (12.0, 2.9)])
def test_snap_undoes_a_tilt_about_a_horizontal_axis(name, m, tilt_deg, yaw):
    """A resting pose of S tilted about a horizontal axis through its box centre (and lifted a
    little) snaps back onto exactly that resting pose (:meth:`ObjectSpec.resting_pose`, the reference)."""
    spec = make_object(name).spec
    T_rest = spec.resting_pose(m, yaw=yaw)
    h = np.array([np.cos(yaw + 1.0), np.sin(yaw + 1.0), 0.0])
    T = _tilted_about_centre(spec, T_rest, np.deg2rad(tilt_deg) * h)
    T[2, 3] += 0.004
    m_near, tilt = nearest_condition(spec, T[:3, :3])
    assert m_near == m and np.degrees(tilt) == pytest.approx(tilt_deg, abs=1e-6)
    np.testing.assert_allclose(snap_to_rest(spec, T, m), T_rest, atol=1e-9)


@pytest.mark.parametrize("depths, match", [
    ((), "topple_depths_mm must be one or more finite depths >= 0 mm, got ()"),
    ((15.0, -1.0), "topple_depths_mm must be one or more finite depths >= 0 mm, got (15.0, -1.0)"),
    ((float("inf"),), "topple_depths_mm must be one or more finite depths >= 0 mm, got (inf,)"),
])
def test_topple_depths_are_validated(depths, match):
    with pytest.raises(ValueError, match=re.escape(match)):
        EpisodeConfig(topple_depths_mm=depths)


@pytest.mark.parametrize("call, match", [
    (lambda s: snap_to_rest(s, s.T_world_obj_nominal, 2), "out of range"),
    (lambda s: snap_to_rest(s, np.full((4, 4), np.nan), 0), "T_world_obj contains NaN or inf"),
    (lambda s: snap_to_rest(s, 2.0 * s.T_world_obj_nominal, 0), "T_world_obj is not rigid"),
    (lambda s: nearest_condition(s, np.eye(4)), r"R_world_obj must have shape \(3, 3\)"),
    (lambda s: stand_turns(s, np.diag([1.0, 1.0, -1.0]), 0.1), "R_world_obj is not a rotation"),
    (lambda s: stand_turns(s, np.eye(3), float("nan")), "tol_rad"),
])
def test_pose_helpers_refuse_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call(make_object("hammer").spec)


@pytest.mark.parametrize("name, m", CONDITIONS)
@pytest.mark.parametrize("yaw", [0.0, 1.3, -2.4])
def test_stand_turns_stand_the_object_on_its_support_face(name, m, yaw):
    """Every turn returned ends with the support axis vertical (checked with scipy's rotations);
    the object already on it needs none; half turns come both ways; pitch stays within 90 degrees."""
    spec = make_object(name).spec
    R = spec.resting_rotation(m, yaw=yaw)
    turns = stand_turns(spec, R, np.deg2rad(5.0))
    if m == 0:
        assert turns == []
        return
    assert turns, "every condition of S here is one quarter or half turn about some object axis from the support face"
    for axis, angle in turns:
        R_final = R @ Rotation.from_rotvec(angle * np.eye(3)[axis]).as_matrix()
        up = R_final @ spec.standing_axes_obj[0]
        assert np.degrees(np.arccos(np.clip(up[2], -1, 1))) < 0.1
        assert axis != 1 or abs(angle) <= np.pi / 2 + 1e-9
    half = [a for _, a in turns if abs(a) > np.deg2rad(170)]
    assert len(half) in (0, 2) and sum(np.sign(half)) == 0
    assert [abs(a) for _, a in turns] == sorted(abs(a) for _, a in turns)


@pytest.mark.parametrize("name", ["juice_box", "drill", "hammer", "chair"])
@pytest.mark.parametrize("yaw", [0.0, -1.1])
def test_turns_to_condition_reach_every_condition(name, yaw):
    """From every resting pose to every other condition of S: each turn returned puts that
    condition's axis vertical (scipy's rotations); pitch stays within 90 degrees."""
    spec = make_object(name).spec
    M = len(spec.standing_names)
    for m_from in range(M):
        R = spec.resting_rotation(m_from, yaw=yaw)
        for m_to in range(M):
            turns = turns_to_condition(spec, R, m_to, np.deg2rad(5.0))
            if m_to == m_from:
                assert turns == []
            for axis, angle in turns:
                R_final = R @ Rotation.from_rotvec(angle * np.eye(3)[axis]).as_matrix()
                up = R_final @ spec.standing_axes_obj[m_to]
                assert np.degrees(np.arccos(np.clip(up[2], -1, 1))) < 0.1
                assert axis != 1 or abs(angle) <= np.pi / 2 + 1e-9
    with pytest.raises(ValueError, match="out of range"):
        turns_to_condition(spec, np.eye(3), M, 0.1)


@pytest.mark.parametrize("tilt_deg", [0.02, 3.0])
def test_no_stand_turn_for_an_object_on_its_support_face_within_tolerance(tilt_deg):
    """Tilted less than the tolerance off its support face, the object stands: no turn is asked of
    Algorithm 1 (a turn that small would need more halving levels than it has; it raised)."""
    spec = make_object("watering_can").spec
    R = spec.resting_rotation(0, yaw=0.3) @ Rotation.from_rotvec(np.deg2rad(tilt_deg) * np.array([1.0, 0.0, 0.0])).as_matrix()
    assert stand_turns(spec, R, np.deg2rad(5.0)) == []
    (axis, angle), = stand_turns(spec, R, np.deg2rad(0.01))
    assert axis == 0 and np.degrees(angle) == pytest.approx(-tilt_deg, abs=1e-6)


# ---- the loop with an ideal estimator: planning decisions in isolation --------------------------

class _TruthEstimator:
    """Stands in for the vision: the true pose turned by a fixed error ``R_err`` (object frame)."""

    def __init__(self, world, R_err=None):
        self.world, self.R_err = world, np.eye(3) if R_err is None else np.asarray(R_err)
        self.database = type("Db", (), {"R_cam_nominal": world.T_world_cam[:3, :3].T @ world.spec.T_world_obj_nominal[:3, :3]})

    def estimate(self, rgb, K):
        T = self.world.object_pose()
        T[:3, :3] = T[:3, :3] @ self.R_err
        return EstimateResult(T_cam_obj=np.linalg.inv(self.world.T_world_cam) @ T, ok=True, status=PoseStatus.OK,
                              num_keypoints=0, num_matches=0, num_inliers=0, timings_ms={"total": 0.0})


TINY = CameraConfig(width=64, height=64)


@pytest.mark.parametrize("snap_deg, done", [(15.0, True), (0.0, False)])
def test_a_standing_object_with_a_tilted_estimate_is_done_only_with_the_snap(snap_deg, done):
    """An 8-degree estimation error about a horizontal axis is not a tilt to correct: the object
    has settled on its support face. With the snap off, the loop believes it tilted."""
    with SimWorld("chair", camera=TINY) as world:
        world.reset(world.spec.resting_pose(0, yaw=0.4))
        est = _TruthEstimator(world, Rotation.from_rotvec(np.deg2rad(8.0) * np.array([1.0, 0.0, 0.0])).as_matrix())
        res = run_episode(world, est, default_arm(), world.spec,
                          EpisodeConfig(goal=Goal.SUPPORT_FACE, max_steps=1, rest_snap_deg=snap_deg), q_home=PANDA_HOME)
        assert res.success  # it stands, whatever the loop believes
        assert res.done_by_estimate == done
        assert res.steps[0].goal_err_est_deg == pytest.approx(0.0 if done else 8.0, abs=1e-6)
        assert (res.steps[0].rest_condition == "upright") == done


def test_face_down_hammer_cannot_be_flipped_without_touching_the_table():
    """A 3 cm hammer lying face down stands up only by a turn of 180 degrees about its handle, after
    which the hand lies under it (grasped from the side, the fingers reach into the table). With the
    arm's collision spheres the planner finds no such flip at any heading; the planner of a ghost arm
    (no spheres) does, and the simulation stops that plan on the arm's contact (``collision``)."""
    from jaxreorient.planning import plan_reorientation

    spec = make_object("hammer").spec
    T0 = [spec.resting_pose(1, yaw=y) for y in np.deg2rad(np.arange(0, 360, 45))]
    flips = {}
    for name, arm in (("collision", default_arm()), ("ghost", default_arm(collision=False))):
        plans = [plan_reorientation(arm, spec, T, jax.random.key(0), R_world_obj_goal=T[:3, :3] @ np.diag([1.0, -1.0, -1.0]),
                                    q_start=PANDA_HOME).plan for T in T0]  # face up, same heading
        flips[name] = [i for i, p in enumerate(plans) if p is not None and abs(abs(p.angle) - np.pi) < 1e-3]
    assert not flips["collision"]
    assert flips["ghost"]
    ghost = default_arm(collision=False)
    with SimWorld("hammer", camera=TINY, seed=3) as world:
        world.reset(T0[flips["ghost"][0]])
        config = EpisodeConfig(goal=Goal.SUPPORT_FACE, max_steps=2)
        res = run_episode(world, _TruthEstimator(world), ghost, world.spec, config, q_home=PANDA_HOME)
        last = res.steps[-1]
        assert last.outcome == StepOutcome.COLLISION and "touched the table" in last.reason, (last.outcome, last.reason)
        assert last.execution["failure"] == "collision" and last.execution["unexpected_contacts"] >= 1
        assert not res.success


def test_demo_command_writes_log_and_pictures(tmp_path):
    """README's main job, small: the console script runs a whole episode and writes its outputs."""
    env = dict(os.environ, JAXREORIENT_CACHE=str(tmp_path / "cache"))
    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "experiments.cli", "demo", "--size", "384", "--yaw-step-deg", "30", "--out", str(out),
           "--yaw-deg", "70"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=Path(__file__).resolve().parents[1],
                          timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "SUCCESS" in proc.stdout, proc.stdout
    for name in ("filmstrip.png", "episode.mcap", "episode.json"):
        assert (out / name).stat().st_size > 0
    episode = json.loads((out / "episode.json").read_text())
    assert episode["success"] and episode["num_regrasps"] >= 1
    # The log holds one image, transform set, box pair and metrics record per loop step, plus the plans.
    from jaxreorient.logging_mcap import read_messages

    msgs = read_messages(out / "episode.mcap")
    assert not msgs.truncated
    by_topic: dict[str, list] = {}
    for m in msgs:
        by_topic.setdefault(m.topic, []).append(m)
    steps = len(episode["steps"])
    assert len(by_topic["/camera/image"]) >= steps and by_topic["/camera/image"][0].schema_name == "foxglove.CompressedImage"
    assert len(by_topic["/tf"]) == steps and by_topic["/tf"][0].schema_name == "foxglove.FrameTransforms"
    assert len(by_topic["/metrics"]) == steps and len(by_topic["/plan"]) == episode["num_regrasps"]
    assert by_topic["/scene"][0].schema_name == "foxglove.SceneUpdate"
    times = [m.log_time_ns for m in by_topic["/camera/image"]]
    assert times == sorted(times)


@pytest.mark.parametrize("seed", [0, 2])
def test_object_that_slips_and_falls_is_imaged_again_and_the_next_trial_starts_clean(drill_db, arm, seed):
    """Turned far in the hand (slips of 2.5 rad std), the drill falls on the table: the step is off
    the plan, and the loop images it again and plans from where it lies (seeds whose first slip
    drops it rather than pressing it into the palm)."""
    from sim.execution import SlipModel

    with SimWorld("drill", camera=CAM, seed=seed, slip=SlipModel(rot_std_rad=2.5, shift_std_m=0.0)) as world:
        world.reset(pose_from_nominal(world.spec, (0, 0, 75)))
        res = run_episode(world, PoseEstimator(drill_db), arm, world.spec, EpisodeConfig(max_steps=2), q_home=PANDA_HOME)
        first = res.steps[0]
        assert first.outcome == StepOutcome.OFF_PLAN and "fell" in first.reason, (first.outcome, first.reason)
        assert abs(first.execution["slip_deg"]) > 10
        assert first.execution["fell"] and not first.execution["lost"] and not first.execution["ok"]
        assert len(res.steps) >= 2 and res.steps[1].step == 1  # looked again
        # The next trial starts clean: no weld, arm at home, object where it is put.
        world.reset(world.spec.T_world_obj_nominal)
        assert not world.data.eq_active.any()
        np.testing.assert_allclose(world.arm_q(), PANDA_HOME, atol=1e-9)
        np.testing.assert_allclose(world.object_pose(), world.spec.T_world_obj_nominal, atol=1e-9)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["table1", "--objects", "spoon", "--trials", "1"], "unknown object 'spoon'"),
        (["plan", "drill", "--rpy-deg", "1,2"], "expects 3 comma-separated"),
        (["plan", "drill", "--rpy-deg", "0,0,30", "--halving", "1.5"], "--halving must lie in"),
        (["demo", "--size", "0"], "--size must be between 64 and 4096 (pixels), got 0"),
    ],
)
def test_command_line_refuses_bad_input_with_a_message(argv, message, capsys):
    from experiments.cli import main

    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else 1
        err = str(e.code)
    else:
        err = capsys.readouterr().err
    assert rc != 0 and message in err


class _ReportsOnce:
    """A simulated world whose first execution report says the plan did not go as planned (``ok``
    False), with ``lost`` as given (None: no ``lost`` key, as a world of the older protocol)."""

    def __init__(self, world, lost):
        self.world, self.lost, self.calls = world, lost, 0

    def __getattr__(self, name):
        return getattr(self.world, name)

    def execute(self, plan, spec):
        report = self.world.execute(plan, spec)
        self.calls += 1
        if self.calls == 1:
            report = {**report, "ok": False, "reason": "the world says no"}
            report.pop("lost")
            if self.lost is not None:
                report["lost"] = self.lost
        return report


@pytest.mark.parametrize("lost", [False, True, None])
def test_an_object_off_the_plan_is_imaged_again_unless_it_is_lost(lost):
    """A failed execution ends the episode only when the world says the object is lost (or does not
    say); otherwise the next image shows where it lies and the loop goes on (here it is done)."""
    with SimWorld("drill", camera=TINY, seed=0) as sim:
        world = _ReportsOnce(sim, lost)
        sim.reset(pose_from_nominal(sim.spec, (0, 0, 60)))
        res = run_episode(world, _TruthEstimator(sim), default_arm(), sim.spec, EpisodeConfig(max_steps=2),
                          q_home=PANDA_HOME)
        outcomes = [s.outcome for s in res.steps]
        if lost is False:
            assert outcomes == [StepOutcome.OFF_PLAN, StepOutcome.DONE] and res.success, (outcomes, res.reason)
            assert res.steps[0].reason == "the world says no"
        else:
            assert outcomes == [StepOutcome.EXECUTION_FAILED] and res.reason == "the world says no", outcomes


def _result(success: bool, outcome: str, kinds=("stand",)):
    from jaxreorient.loop import EpisodeResult, StepRecord

    def rec(i, out, kind):
        return StepRecord(step=i, t_s=0.0, found=True, status="OK", T_world_obj_est=None, T_world_obj_true=None,
                          est_err_deg=None, goal_err_est_deg=None, goal_err_true_deg=None, A_deg=None,
                          plan=None if kind is None else {"kind": kind}, outcome=out, reason=None, timings_ms={})

    steps = [rec(i, "executed", k) for i, k in enumerate(kinds)] + [rec(len(kinds), outcome, None)]
    return EpisodeResult(success=success, reason="", steps=steps, final_goal_err_deg=None)


@pytest.mark.parametrize("episodes, expected", [
    ([(True, "done"), (True, "done")], {"success": 1.0, "done_by_estimate": 1.0, "success_not_done": 0, "done_not_success": 0}),
    # At the goal but the loop gave up (the old chair rows), and a false "done".
    ([(True, "no_plan"), (False, "done"), (False, "step_limit"), (True, "done")],
     {"success": 0.5, "done_by_estimate": 0.5, "success_not_done": 1, "done_not_success": 1}),
])
def test_table2_summary_separates_truth_from_the_loops_belief(episodes, expected):
    from experiments.table2 import summarise_object

    out = summarise_object([_result(s, o) for s, o in episodes])
    assert {k: out[k] for k in expected} == expected
    assert sum(out["final_outcomes"].values()) == len(episodes) == out["trials"]
    assert out["plan_kinds"] == {"stand": len(episodes)} and out["mean_regrasps"] == 1.0
    with pytest.raises(ValueError, match="at least one"):
        summarise_object([])


def test_table2_summary_says_where_the_arm_touched():
    """Each executed plan's unexpected contacts are counted once per (phase, arm geom, other), the
    expected ones (the fingers on the handle) not at all."""
    from experiments.table2 import summarise_object

    def contact(phase, geom, other, expected):
        return {"phase": phase, "arm_geom": geom, "with": other, "expected": expected}

    res = _result(True, "done", kinds=("stand", "pivot"))
    res.steps[0].execution = {"unexpected_contacts": 2, "contacts": [
        contact("pregrasp", "hand_palm", "object", False), contact("pregrasp", "hand_palm", "object", False),
        contact("grasp", "finger_left_pad", "object", True)]}
    res.steps[1].execution = {"unexpected_contacts": 1, "contacts": [contact("place", "link6", "table", False)]}
    out = summarise_object([res])
    assert out["arm_contacts"] == 2 and out["executed_plans"] == 2
    assert out["arm_contacts_where"] == {"pregrasp: hand_palm - object": 1, "place: link6 - table": 1}


class _ShiftedOnceEstimator(_TruthEstimator):
    """The true pose, shifted by ``shift_m`` (3,) in the world on the first estimate only."""

    def __init__(self, world, shift_m):
        super().__init__(world)
        self.shift_m, self.calls = np.asarray(shift_m, float), 0

    def estimate(self, rgb, K):
        res = super().estimate(rgb, K)
        self.calls += 1
        if self.calls == 1:
            T = self.world.T_world_cam @ res.T_cam_obj
            T[:3, 3] += self.shift_m
            res = dataclasses.replace(res, T_cam_obj=np.linalg.inv(self.world.T_world_cam) @ T)
        return res


@pytest.mark.parametrize("mode", ["gated_weld", "friction"])
def test_a_grasp_that_misses_the_handle_is_estimated_and_planned_again(mode):
    """An estimate 6 cm off puts the fingers beside the drill: they close on air or on another part,
    the step fails with ``grasp_missed``, the arm backs off, and the next (right) estimate's plan
    succeeds."""
    from sim.execution import GraspModel

    with SimWorld("drill", camera=TINY, seed=1, grasp=GraspModel(mode=mode)) as world:
        world.reset(pose_from_nominal(world.spec, (0, 0, 60)))
        res = run_episode(world, _ShiftedOnceEstimator(world, (0.0, 0.06, 0.0)), default_arm(), world.spec,
                          EpisodeConfig(max_steps=3), q_home=PANDA_HOME)
        outcomes = [s.outcome for s in res.steps]
        assert outcomes[0] == StepOutcome.GRASP_MISSED and "missed" in res.steps[0].reason, outcomes
        assert res.steps[0].execution["failure"] == "grasp_missed"
        assert StepOutcome.EXECUTED in outcomes[1:] and res.success, (outcomes, res.reason)
        assert all(not s.execution["unexpected_contacts"] for s in res.steps if s.execution)


def _unit_quaternions():
    from hypothesis import strategies as st

    return st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4).filter(lambda q: np.linalg.norm(q) > 0.2)


@pytest.mark.parametrize("name", ["juice_box", "chair", "drill"])
def test_pivot_grasps_turn_the_support_axis_up_between_level_fingers(name):
    """For any orientation: every pivot grasp approaches straight down, closes along a horizontal
    axis, and turning the object about that axis by its angle (scipy's rotation vector, the
    independent reference) puts the support axis vertical; its point lies in the box, under the box's
    top; none beyond 100 degrees, none within the tolerance."""
    from hypothesis import given, settings

    from jaxreorient.loop import pivot_grasps

    spec = make_object(name).spec
    tol = np.deg2rad(5.0)

    @settings(max_examples=40, deadline=None)
    @given(_unit_quaternions())
    def check(q):
        R = Rotation.from_quat(np.asarray(q) / np.linalg.norm(q)).as_matrix()
        w = R.T @ np.array([0.0, 0.0, 1.0])
        a = spec.standing_axes_obj[0]
        angle = np.arccos(np.clip(a @ w, -1, 1))
        grasps = pivot_grasps(spec, R, 0, tol)
        if angle <= tol or angle > np.deg2rad(100.0):
            assert grasps == []
        for g in grasps:
            R_g = g.T_obj_grasp[:3, :3]
            np.testing.assert_allclose(R_g.T @ R_g, np.eye(3), atol=1e-9)
            assert np.linalg.det(R_g) > 0
            np.testing.assert_allclose(R @ R_g[:, 1], [0.0, 0.0, -1.0], atol=1e-9)  # approach: straight down
            assert abs(abs(R_g[:, 2] @ g.axis_obj) - 1.0) < 1e-9 and abs((R @ g.axis_obj)[2]) < 1e-9
            R_after = R @ Rotation.from_rotvec(g.angle * g.axis_obj).as_matrix()
            np.testing.assert_allclose(R_after @ a, [0.0, 0.0, 1.0], atol=1e-9)
            assert np.all(g.T_obj_grasp[:3, 3] >= -1e-9) and np.all(g.T_obj_grasp[:3, 3] <= spec.bbox_size + 1e-9)
            # The point is 15 mm (at most half the box's height) under where its vertical leaves the box.
            p_top = g.T_obj_grasp[:3, 3] + min(0.015, 0.5 * np.abs(w) @ spec.bbox_size) * w
            assert np.all(p_top >= -1e-9) and np.all(p_top <= spec.bbox_size + 1e-9)
            assert min(np.abs(p_top).min(), np.abs(p_top - spec.bbox_size).min()) < 1e-9
            assert g.width_m <= 0.08
            np.testing.assert_allclose(g.turn_axes_obj[0], g.axis_obj)

    check()


def test_pivot_grasps_refuse_bad_input():
    from jaxreorient.loop import pivot_grasps

    spec = make_object("juice_box").spec
    R = Rotation.from_rotvec([0.0, np.pi / 2, 0.0]).as_matrix()
    for kwargs, match in [({"condition": 3}, "out of range"), ({"tol_rad": -1.0}, "tol_rad"),
                          ({"depth_m": np.nan}, "depth_m"), ({"offsets": (1.0,)}, "offsets")]:
        args = {"condition": 0, "tol_rad": 0.1} | kwargs
        with pytest.raises(ValueError, match=match):
            pivot_grasps(spec, R, args.pop("condition"), args.pop("tol_rad"), **args)


def _on_its_end(spec, yaw_deg, xy=(0.45, 0.05)):
    """The juice box lying on its -x end face (a resting pose outside S), turned by yaw about the normal."""
    from jaxreorient.spec import rotation_taking

    R = Rotation.from_rotvec(np.deg2rad(yaw_deg) * np.array([0.0, 0.0, 1.0])).as_matrix() @ rotation_taking(
        np.array([-1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    T = np.eye(4)
    T[:3, :3] = R
    T[:2, 3] = np.asarray(xy) - (R @ (0.5 * spec.bbox_size))[:2]
    T[2, 3] = -(spec.bbox_corners_obj() @ R.T)[:, 2].min()
    return T


@pytest.mark.parametrize("yaw_deg", [0.0, 150.0])
def test_a_box_on_its_end_is_stood_up_by_pivots_in_the_simulation(yaw_deg):
    """A juice box on its end face (not in S) has no single-axis turn of its handle grasps that
    stands it up (the handle is vertical: every such grasp comes from the side). A pivot re-grasp
    (from above, closing across its 65 mm) does, after a turn about the table normal where the
    heading needs it; MuJoCo's physics, not the planner's prediction, says it ends upright, with no
    arm contact outside the grasp. Without pivots the loop finds no plan."""
    from jaxreorient.loop import PlanKind

    with SimWorld("juice_box", camera=TINY, seed=0) as world:
        spec = world.spec
        for pivot in (True, False):
            world.reset(_on_its_end(spec, yaw_deg))
            world.settle()
            res = run_episode(world, _TruthEstimator(world), default_arm(), spec,
                              EpisodeConfig(goal=Goal.SUPPORT_FACE, max_steps=3, pivot=pivot), q_home=PANDA_HOME)
            kinds = [s.plan["kind"] for s in res.steps if s.plan is not None]
            if pivot:
                assert res.success and PlanKind.PIVOT in kinds, (kinds, res.reason)
                assert res.final_goal_err_deg < 5.0
                assert all(not s.execution["unexpected_contacts"] for s in res.steps if s.execution)
            else:
                assert not res.success and res.steps[-1].outcome == StepOutcome.NO_PLAN, (kinds, res.reason)


@pytest.mark.parametrize("name", ["juice_box", "hammer"])
@pytest.mark.parametrize("short_deg", [20.0, 35.0])
def test_topple_lays_a_tilted_box_on_the_face_it_leans_over(name, short_deg):
    """A box placed tilted by ``short_deg`` off its support face, on that face's edge, falls onto it:
    the fallen pose is the placed one turned by that angle about the edge (scipy's rotation vector
    about the world axis through the lowest corner: the edge stays where it is), with the support
    face flat on the table; the critical angle is the box's atan(half-width / half-height)."""
    from jaxreorient.loop import topple, topple_limit_rad

    spec = make_object(name).spec
    a = spec.standing_axes_obj[0]
    h = np.array([1.0, 0.0, 0.0])
    T_flat = spec.resting_pose(0, yaw=0.7)
    R_place = T_flat[:3, :3] @ Rotation.from_rotvec(-np.deg2rad(short_deg) * h).as_matrix()
    T_place = np.eye(4)
    T_place[:3, :3] = R_place
    T_place[:2, 3] = [0.5, 0.1]
    T_place[2, 3] = 0.002 - (spec.bbox_corners_obj() @ R_place.T)[:, 2].min()
    T_fallen = topple(spec, T_place, h, np.deg2rad(short_deg))
    np.testing.assert_allclose(T_fallen[:3, :3], T_flat[:3, :3], atol=1e-9)
    z = (spec.bbox_corners_obj() @ T_fallen[:3, :3].T + T_fallen[:3, 3])[:, 2]
    assert abs(z.min()) < 1e-9 and np.sum(z < 1e-9) == 4  # flat on a face
    corners_place = spec.bbox_corners_obj() @ R_place.T + T_place[:3, 3]
    corners_fallen = spec.bbox_corners_obj() @ T_fallen[:3, :3].T + T_fallen[:3, 3]
    low = np.argsort(corners_place[:, 2])[:2]  # the edge it leans on (two corners along h)
    np.testing.assert_allclose(corners_fallen[low, :2], corners_place[low, :2], atol=1e-9)
    c = np.cross(a, h)
    expected = np.arctan2(0.5 * np.abs(c) @ spec.bbox_size, 0.5 * np.abs(a) @ spec.bbox_size)
    assert abs(topple_limit_rad(spec, a, h) - expected) < 1e-12

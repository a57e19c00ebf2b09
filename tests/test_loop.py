"""The vision-in-the-loop episode end to end in the simulated world, its faults, and the demo command."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxreorient.loop import EpisodeConfig, run_episode
from jaxreorient.perception.estimator import PoseEstimator
from sim import CameraConfig, SimWorld
from sim.arm import PANDA_HOME
from sim.experiments import default_arm, get_database, pose_from_nominal

CAM = CameraConfig(width=448, height=448)


@pytest.fixture(scope="module")
def drill_db(tmp_path_factory):
    return get_database("drill", CAM, yaw_step_deg=30.0, path=tmp_path_factory.mktemp("db") / "drill.npz",
                        progress=False)


@pytest.fixture(scope="module")
def arm():
    return default_arm()


def test_episode_brings_a_yawed_drill_to_nominal(drill_db, arm):
    with SimWorld("drill", camera=CAM, seed=2) as world:
        world.reset(pose_from_nominal(world.spec, (0, 0, 75)))
        res = run_episode(world, PoseEstimator(drill_db), arm, world.spec, EpisodeConfig(max_steps=3), q_home=PANDA_HOME)
        assert res.success, res.reason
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


def test_episode_config_is_validated():
    with pytest.raises(ValueError, match="goal"):
        EpisodeConfig(goal="upside_down")
    with pytest.raises(ValueError, match="max_steps"):
        EpisodeConfig(max_steps=0)


def test_demo_command_writes_log_and_pictures(tmp_path):
    """README's main job, small: the console script runs a whole episode and writes its outputs."""
    env = dict(os.environ, JAXREORIENT_CACHE=str(tmp_path / "cache"))
    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "sim.cli", "demo", "--size", "384", "--yaw-step-deg", "30", "--out", str(out),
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
    assert len(by_topic["/camera/image"]) == steps and by_topic["/camera/image"][0].schema_name == "foxglove.CompressedImage"
    assert len(by_topic["/tf"]) == steps and by_topic["/tf"][0].schema_name == "foxglove.FrameTransforms"
    assert len(by_topic["/metrics"]) == steps and len(by_topic["/plan"]) == episode["num_regrasps"]
    assert by_topic["/scene"][0].schema_name == "foxglove.SceneUpdate"
    times = [m.log_time_ns for m in by_topic["/camera/image"]]
    assert times == sorted(times)


def test_object_that_slips_and_falls_ends_the_episode_cleanly(drill_db, arm):
    from sim.execution import SlipModel

    with SimWorld("drill", camera=CAM, seed=5, slip=SlipModel(rot_std_rad=2.5, shift_std_m=0.0)) as world:
        world.reset(pose_from_nominal(world.spec, (0, 0, 75)))
        res = run_episode(world, PoseEstimator(drill_db), arm, world.spec, EpisodeConfig(max_steps=2), q_home=PANDA_HOME)
        failed = [s for s in res.steps if s.outcome == "execution_failed"]
        assert failed, [s.outcome for s in res.steps]
        assert "fell" in failed[0].reason and res.reason == failed[0].reason and not res.success
        assert abs(failed[0].execution["slip_deg"]) > 30
        # The next trial starts clean: no weld, arm at home, object where it is put.
        world.reset(world.spec.T_world_obj_nominal)
        assert not world.data.eq_active.any()
        np.testing.assert_allclose(world.arm_q(), PANDA_HOME, atol=1e-9)
        np.testing.assert_allclose(world.object_pose(), world.spec.T_world_obj_nominal, atol=1e-9)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["table1", "--objects", "spoon", "--trials", "1"], "unknown Table I object 'spoon'"),
        (["plan", "drill", "--rpy-deg", "1,2"], "expects 3 comma-separated"),
        (["plan", "drill", "--rpy-deg", "0,0,30", "--halving", "1.5"], "--halving must lie in"),
        (["demo", "--size", "0"], "--size must be positive"),
    ],
)
def test_command_line_refuses_bad_input_with_a_message(argv, message, capsys):
    from sim.cli import main

    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else 1
        err = str(e.code)
    else:
        err = capsys.readouterr().err
    assert rc != 0 and message in err

"""The protocols of ``jaxreorient table1`` and ``table2`` (which starts, which positions, how failures
count), with the loop and the estimator replaced by recorders so that each test takes seconds: Case 2
starts every object (a one-pose S too) from the seeded drops, settled in the world where the
sampler says; Table I's positions are off the database's yaws and a failure counts."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from experiments import table2
from sim.mesh_objects import classify_up
from sim.starts import drop_starts


def _angle_deg(R_a, R_b):
    return float(np.degrees(np.arccos(np.clip((np.trace(R_a.T @ R_b) - 1) / 2, -1, 1))))


@pytest.fixture
def recorded_episodes(monkeypatch, tmp_path):
    """run_table2 without rendering or planning: every episode records the world's pose at its
    start and 'succeeds' when the object already stands on its support face."""
    monkeypatch.setenv("JAXREORIENT_CACHE", str(tmp_path))
    starts: dict[str, list[np.ndarray]] = {}

    def fake_episode(world, estimator, arm, spec, config, q_home):
        T = world.object_pose()
        starts.setdefault(spec.name, []).append(T)
        standing = classify_up(T[:3, :3], spec.standing_axes_obj, spec.standing_tol_rad) == 0
        step = SimpleNamespace(outcome="done" if standing else "no_plan", plan=None, timings_ms={"estimate": 1.0})
        return SimpleNamespace(success=standing, done_by_estimate=standing, steps=[step], num_regrasps=0)

    monkeypatch.setattr(table2, "get_database", lambda *a, **k: None)
    monkeypatch.setattr(table2, "PoseEstimator", lambda db: None)
    monkeypatch.setattr(table2, "warm_up", lambda *a: {"estimate": 0.0, "plan": 0.0})
    monkeypatch.setattr(table2, "run_episode", fake_episode)
    return starts


def test_case2_drops_every_object_and_starts_where_the_drop_settles(recorded_episodes):
    from sim.objects import make_object

    res = table2.run_table2(objects=["clothes_stand", "drill"], trials=3, size=64, seed=4, cases=(2,),
                            progress=False)
    assert res["case1"] is None and res["settings"]["case2_starts"] == "drops"
    # The clothes stand (one pose in S) is run, not n/a.
    assert set(res["case2"]["per_object"]) == {"clothes_stand", "drill"}
    assert all(v is not None for v in res["case2"]["per_object"].values())
    for name in ("clothes_stand", "drill"):
        obj = make_object(name)
        _, T_settled = drop_starts(obj, 3, 4)  # the sampler's drops, uncached: an independent draw
        got = recorded_episodes[name]
        assert len(got) == 3
        d = res["case2"]["per_object_detail"][name]
        # Each trial starts where the world settled the drop: where the sampler says, unless the
        # object fell onto the arm at home (the tall clothes stand's drop 1 of seed 4 meets the hand),
        # which the result counts.
        drift = [_angle_deg(T[:3, :3], Ts[:3, :3]) for T, Ts in zip(got, T_settled)]
        assert d["drops_settled_elsewhere"] == sum(a > 1.0 for a in drift)
        assert d["drop_world_vs_sampler_max_deg"] == pytest.approx(max(drift), abs=1e-6)
        if name == "drill":
            assert max(drift) < 0.01
            for T, Ts in zip(got, T_settled):
                np.testing.assert_allclose(T[:3, 3], Ts[:3, 3], atol=1e-3)
        assert sum(v["trials"] for v in d["start_poses"].values()) == 3
        # The starts are counted by the pose they rest in, "none" included, and all kept.
        names = [obj.spec.standing_names[m] if m >= 0 else "none" for m in
                 (classify_up(T[:3, :3], obj.spec.standing_axes_obj, obj.spec.standing_tol_rad) for T in got)]
        assert {k: v["trials"] for k, v in d["start_poses"].items()} == {k: names.count(k) for k in set(names)}
    text = table2.format_table2(res)
    assert text.splitlines()[1].split()[:3] == ["clothes_stand", "n/a", "n/a"]  # case 1 not run
    assert "settled drops from random orientations" in text


def test_case2_rest_starts_keep_the_earlier_protocol(recorded_episodes):
    res = table2.run_table2(objects=["clothes_stand", "drill"], trials=2, size=64, cases=(2,), case2_starts="rest",
                            progress=False)
    assert res["case2"]["per_object"]["clothes_stand"] is None  # one pose in S: no other pose to start from
    assert "none" not in res["case2"]["per_object_detail"]["drill"]["start_poses"]
    assert "upright" not in res["case2"]["per_object_detail"]["drill"]["start_poses"]


@pytest.mark.parametrize("argv, message", [
    (["--cases", "3"], "--cases must be 1, 2 or 1,2, got '3'"),
    (["--cases", "1,x"], "--cases must be 1, 2 or 1,2, got '1,x'"),
])
def test_table2_refuses_bad_cases_in_one_line(argv, message, capsys):
    from experiments.cli import main

    assert main(["table2", "--objects", "drill", "--trials", "1", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"jaxreorient table2: error: {message}"]


class _Db:
    """What Table I reads of a database: the nominal pose's rotation in the camera, and a size."""

    def __init__(self, world):
        self.R_cam_nominal = (np.linalg.inv(world.T_world_cam) @ world.spec.T_world_obj_nominal)[:3, :3]

    def __len__(self):
        return 1


class _Truth:
    """An estimator that returns the world's true pose (or fails on every other call)."""

    def __init__(self, world, fail_every_other: bool):
        self.world, self.fail, self.calls = world, fail_every_other, 0

    def estimate(self, img, K):
        self.calls += 1
        T_cam_obj = np.linalg.inv(self.world.T_world_cam) @ self.world.object_pose()
        ok = not (self.fail and self.calls % 2 == 0)
        return SimpleNamespace(ok=ok, R=T_cam_obj[:3, :3], timings_ms={"total": 1.0})


@pytest.mark.parametrize("fail", [False, True])
def test_table1_positions_lie_off_the_database_yaws_and_failures_count(monkeypatch, fail):
    from experiments import table1

    made = {}

    def databases(world):
        made["est"] = _Truth(world, fail)
        return {"bbox": _Db(world)}

    monkeypatch.setattr(table1, "PoseEstimator", lambda db: made["est"])
    step = 10.0
    res = table1.run_table1(objects=["drill"], trials=4, size=64, yaw_step_deg=step, noise_px=0.0, seed=3,
                            progress=False, methods=("bbox",), databases=databases)
    row = res["methods"]["bbox"]["objects"]["drill"]
    offsets = np.array(list(row["yaw_offset_deg_per_trial"].values()))  # (5, trials)
    assert np.all(np.abs(offsets) <= step / 2) and len(np.unique(offsets.round(6))) == offsets.size
    # The test yaws fall between the database's: P2 (50 degrees) meets a database yaw no more.
    grid_gap = np.abs((np.array([22.5, 50.0, 75.5, 30.0, 30.0])[:, None] + offsets + step / 2) % step - step / 2)
    assert grid_gap.max() > 1.0
    m = res["methods"]["bbox"]
    if not fail:
        # The truth against each trial's own expected pose: no error (the offset is in the expected).
        assert m["found_rate"] == 1.0
        assert m["mean_abs_err_deg_p1_p3"] < 1e-3 and m["mean_abs_err_deg_p4_p5"] < 1e-3
        assert m["mean_abs_err_deg_p1_p3_failures_counted"] < 1e-3
    else:
        # Half the trials fail: the found rate says so and a failure counts 180 degrees per axis.
        assert m["found_rate"] == 0.5
        assert m["mean_abs_err_deg_p1_p3"] < 1e-3  # the found ones
        assert m["mean_abs_err_deg_p1_p3_failures_counted"] == pytest.approx(90.0, abs=1e-3)
        assert m["mean_abs_err_deg_p4_p5_failures_counted"] == pytest.approx(90.0, abs=1e-3)
    text = table1.format_table1(res)
    assert "found" in text and "mean,fail=180" in text and "random yaw offset" in text
    found_line = next(line for line in text.splitlines() if line.startswith("found "))
    assert found_line.split()[1:] == ["n/a", "50%" if fail else "100%", "n/a", "50%" if fail else "100%"]


def test_table1_without_offsets_keeps_the_papers_positions(monkeypatch):
    from experiments import table1

    made = {}

    def databases(world):
        made["est"] = _Truth(world, False)
        return {"bbox": _Db(world)}

    monkeypatch.setattr(table1, "PoseEstimator", lambda db: made["est"])
    res = table1.run_table1(objects=["drill"], trials=1, size=64, seed=3, progress=False, methods=("bbox",),
                            databases=databases, yaw_offset="none")
    row = res["methods"]["bbox"]["objects"]["drill"]
    assert all(v == [0.0] for v in row["yaw_offset_deg_per_trial"].values())
    np.testing.assert_allclose(row["estimated_rpy_deg"]["P2"], [0.0, 0.0, 50.0], atol=1e-2)
    with pytest.raises(ValueError, match="yaw_offset must be one of random, none, got 'x'"):
        table1.run_table1(objects=["drill"], trials=1, yaw_offset="x")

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
        for T, Ts in zip(got, T_settled):
            assert _angle_deg(T[:3, :3], Ts[:3, :3]) < 0.01
            np.testing.assert_allclose(T[:3, 3], Ts[:3, 3], atol=1e-3)
        d = res["case2"]["per_object_detail"][name]
        assert sum(v["trials"] for v in d["start_poses"].values()) == 3
        # The starts are counted by the pose they rest in, "none" included, and all kept.
        names = [obj.spec.standing_names[m] if m >= 0 else "none" for m in
                 (classify_up(T[:3, :3], obj.spec.standing_axes_obj, obj.spec.standing_tol_rad) for T in got)]
        assert {k: v["trials"] for k, v in d["start_poses"].items()} == {k: names.count(k) for k in set(names)}
        assert d["drop_world_vs_sampler_max_deg"] < 0.01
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

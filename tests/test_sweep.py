"""``jaxreorient sweep``: a run stopped midway and started again equals an uninterrupted one byte for
byte, without recomputing finished chunks; a folder holding another sweep is refused; the tables,
plots and start poses are what they say.

All runs go through ``experiments.cli.main`` in this process (float64, one compiled program shared with
test_evaluate); the stopped run stops after two chunks through ``JAXREORIENT_SWEEP_STOP_AFTER``.
One real ``python -m experiments.cli`` process checks the refusal of a folder of another sweep.
"""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from experiments.cli import main
from experiments.sweep import RESULT_COLUMNS, STOP_AFTER_ENV, SUMMARY_COLUMNS, start_poses
from sim.objects import make_object

ARGS = ["sweep", "--object", "drill", "--eps-deg", "5,10", "--halving", "0.5,0.55", "--poses", "8", "--chunk", "8",
        "--max-steps", "2", "--seed", "3"]


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module", autouse=True)
def _drop_cache(tmp_path_factory):
    """The settled drops of the start poses cached in a folder of this module's, not the user's."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXREORIENT_CACHE", str(tmp_path_factory.mktemp("cache")))
        yield


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    out = tmp_path_factory.mktemp("fresh")
    assert main(ARGS + ["--out", str(out)]) == 0
    return out


def test_a_resumed_sweep_equals_an_uninterrupted_one(fresh, tmp_path, monkeypatch, capsys):
    out = tmp_path / "resumed"
    monkeypatch.setenv(STOP_AFTER_ENV, "2")
    assert main(ARGS + ["--out", str(out)]) == 3
    assert "run the same command again to resume" in capsys.readouterr().err
    chunks = sorted((out / "chunks").glob("*.npz"))
    assert len(chunks) == 2 and not (out / "results.csv").exists()
    stamps = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in chunks}
    monkeypatch.delenv(STOP_AFTER_ENV)
    assert main(ARGS + ["--out", str(out)]) == 0
    assert all((p.stat().st_ino, p.stat().st_mtime_ns) == s for p, s in stamps.items()), "a finished chunk was redone"
    assert len(list((out / "chunks").glob("*.npz"))) == 4 and not list((out / "chunks").glob(".*tmp*"))
    for name in ("results.csv", "summary.csv", "manifest.json"):
        assert (out / name).read_bytes() == (fresh / name).read_bytes(), name
    # Started once more, a finished sweep computes nothing and writes the same tables.
    assert main(ARGS + ["--out", str(out)]) == 0
    assert (out / "results.csv").read_bytes() == (fresh / "results.csv").read_bytes()


def test_the_command_refuses_a_folder_of_another_sweep(fresh):
    # The real command line (it stops before compiling anything, so this process is cheap), in this
    # process's precision, so that the halving factors are the only difference.
    import jax

    args = list(ARGS)
    args[args.index("--halving") + 1] = "0.5,0.6"
    env = dict(os.environ, JAX_ENABLE_X64="1" if jax.config.jax_enable_x64 else "0", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-m", "experiments.cli", *args, "--out", str(fresh)], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 2
    assert "holds a sweep with other arguments (halving: [0.5, 0.55] there, [0.5, 0.6] now" in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and proc.stderr.startswith("jaxreorient sweep: error: ")
    assert not list((fresh / "chunks").glob(".*tmp*"))


@pytest.mark.parametrize(
    "change, match",
    [
        (["--eps-deg", "5,20"], r"other arguments \(eps_deg: \[5\.0, 10\.0\] there, \[5\.0, 20\.0\] now\)"),
        (["--seed", "4"], r"seed: 3 there, 4 now"),
        (["--error-model", "paper"], r"error_model: None there"),
        (["--starts", "uniform"], r"starts: 'drops' there, 'uniform' now"),
    ],
)
def test_a_folder_of_another_sweep_is_refused(fresh, change, match, capsys):
    before = sorted((p.name, p.stat().st_mtime_ns) for p in fresh.rglob("*"))
    args = list(ARGS)
    for flag, value in zip(change[::2], change[1::2]):
        if flag in args:
            args[args.index(flag) + 1] = value
        else:
            args += [flag, value]
    assert main(args + ["--out", str(fresh)]) == 2
    assert re.search(match, capsys.readouterr().err)
    assert sorted((p.name, p.stat().st_mtime_ns) for p in fresh.rglob("*")) == before


@pytest.mark.parametrize(
    "change, match",
    [(["--halving", "0.5,1.5"], r"--halving must be distinct factors in \(0, 1\)"),
     (["--eps-deg", "5,x"], "--eps-deg expects comma-separated numbers"),
     (["--eps-deg", "5,5"], "--eps-deg must be distinct positive degrees"),
     (["--chunk", "0"], r"--chunk must be at least 1 \(poses\), got 0"),
     (["--eps-deg", "5,nan"], "--eps-deg expects finite numbers")],
)
def test_bad_arguments_are_refused(tmp_path, change, match, capsys):
    args = list(ARGS)
    args[args.index(change[0]) + 1] = change[1]
    assert main(args + ["--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(match, err[0]), err
    assert not (tmp_path / "x").exists()


def test_tables_and_plots(fresh):
    rows = _rows(fresh / "results.csv")
    assert tuple(rows[0]) == RESULT_COLUMNS
    settings = [(e, h) for e in ("5", "10") for h in ("0.5", "0.55")]
    assert [(r["eps_deg"], r["halving"]) for r in rows] == [s for s in settings for _ in range(8)]
    assert [r["pose_id"] for r in rows] == [str(i) for i in range(8)] * 4
    for r in rows:
        assert r["object"] == "drill" and r["starts"] == "drops" and r["outcome"] in ("reached", "no_plan", "step_limit")
        if r["success"] == "1":
            assert float(r["final_err_deg"]) < float(r["eps_deg"]) and r["outcome"] == "reached"
        if r["found"] == "0":
            assert r["axis"] == "" and float(r["angle_deg"]) == 0.0 and r["level"] == "-1"
        else:
            assert r["axis"] in ("roll", "pitch", "yaw")
        if r["start"] == "upright":
            assert float(r["roll_deg"]) == 0.0 and float(r["pitch_deg"]) == 0.0
    summary = _rows(fresh / "summary.csv")
    assert tuple(summary[0]) == SUMMARY_COLUMNS and [(s["eps_deg"], s["halving"]) for s in summary] == settings
    for s in summary:
        mine = [r for r in rows if (r["eps_deg"], r["halving"]) == (s["eps_deg"], s["halving"])]
        assert float(s["success_rate"]) == pytest.approx(np.mean([r["success"] == "1" for r in mine]), abs=1e-4)
        assert int(s["poses"]) == 8
    assert any(r["success"] == "1" for r in rows)
    for name in ("success_vs_eps.png", "steps_vs_eps.png"):
        data = (fresh / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_start_poses_mix_upright_and_arbitrary_starts_of_the_kind_asked():
    spec = make_object("hammer").spec
    rpy, upright, T = start_poses("hammer", 600, seed=11, starts="uniform")
    rpy2, upright2, T2 = start_poses("hammer", 600, seed=11, starts="uniform")
    assert np.array_equal(T, T2) and np.array_equal(upright, upright2)
    assert not np.array_equal(start_poses("hammer", 10, seed=12, starts="uniform")[2], T[:10])
    assert 0.42 < upright.mean() < 0.58
    assert np.all(rpy[upright, :2] == 0.0)
    # Upright starts only turn about the table normal; the uniform stress test covers SO(3)
    # uniformly, where sin(pitch) is uniform on [-1, 1] (the Haar measure in Z-Y-X angles).
    R_nom = spec.T_world_obj_nominal[:3, :3]
    np.testing.assert_allclose((T[upright, :3, :3] @ R_nom.T)[:, 2], np.tile([0, 0, 1.0], (upright.sum(), 1)), atol=1e-12)
    s = np.sin(np.deg2rad(rpy[~upright, 1]))
    assert abs(s.mean()) < 0.1 and abs(np.mean(np.abs(s)) - 0.5) < 0.06
    z_low = np.min(np.einsum("pj,cj->pc", T[:, 2, :3], spec.bbox_corners_obj()), axis=1) + T[:, 2, 3]
    np.testing.assert_allclose(z_low, 0.0, atol=1e-12)
    # rpy_deg is the rotation from nominal of the pose (pose_from_nominal's angles).
    from jaxreorient.geometry import rpy_to_matrix

    for i in range(5):
        np.testing.assert_allclose(R_nom @ np.asarray(rpy_to_matrix(np.deg2rad(rpy[i]))), T[i, :3, :3], atol=1e-5)


def test_rest_starts_lie_in_a_pose_of_s_at_spread_yaws():
    from sim.mesh_objects import classify_up

    spec = make_object("drill").spec
    _, upright, T = start_poses("drill", 200, seed=5, starts="rest")
    cls = np.array([classify_up(t[:3, :3], spec.standing_axes_obj, 1e-6) for t in T[~upright]])
    assert np.all(cls >= 0) and len(set(cls)) == len(spec.standing_names)
    z_low = np.min(np.einsum("pj,cj->pc", T[:, 2, :3], spec.bbox_corners_obj()), axis=1) + T[:, 2, 3]
    np.testing.assert_allclose(z_low, 0.0, atol=1e-12)


@pytest.mark.parametrize("name", ["drill", "watering_can"])
def test_drop_starts_are_where_the_world_itself_settles_them_and_are_cached(name, tmp_path, monkeypatch):
    """The sampler's settled drops against the simulated world: released at the sampler's release
    pose, the SimWorld (the whole scene: table, arm, the object's own geoms) settles the object
    within 0.01 degrees and 1 mm of the cached settled pose. A second call reads the cache."""
    from sim import starts
    from experiments.sweep import arbitrary_starts
    from sim.world import SimWorld

    monkeypatch.setenv("JAXREORIENT_CACHE", str(tmp_path))
    obj = make_object(name)
    T_release, T_settled = starts.drop_starts(obj, 4, seed=2, cache_folder=tmp_path / "starts", cache_key=name)
    with SimWorld(obj) as world:
        for Tr, Ts in zip(T_release, T_settled):
            world.reset(Tr)
            world.settle(max_time=starts.DROP_MAX_TIME_S)
            T = world.object_pose()
            cos = (np.trace(T[:3, :3].T @ Ts[:3, :3]) - 1) / 2
            assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 0.01
            np.testing.assert_allclose(T[:3, 3], Ts[:3, 3], atol=1e-3)
            lin, ang = world.object_speed()
            assert lin < 2e-3 and ang < 2e-2  # at rest
            assert np.abs(Tr - Ts).max() > 1e-3  # it fell: the settled pose is not the release pose
    # The sweep's sampler is the same drops, read from the cache folder.
    monkeypatch.setattr(starts, "_compute_drops", lambda *a: pytest.fail("the cached drops were dropped again"))
    np.testing.assert_array_equal(arbitrary_starts(obj, 4, 2, "drops"), T_settled)


def test_a_foreign_drop_cache_file_is_dropped_again(tmp_path, capsys):
    from sim import starts

    obj = make_object("juice_box")
    T = starts.settled_drops(obj, 3, seed=1, cache_folder=tmp_path)[1]
    (path,) = tmp_path.glob("juice_box-seed1-n3-*.npz")
    path.write_bytes(b"not a zip")
    np.testing.assert_array_equal(starts.settled_drops(obj, 3, seed=1, cache_folder=tmp_path)[1], T)
    assert "unreadable" in capsys.readouterr().err
    assert not list(tmp_path.glob(".*tmp*"))
    # Drop i depends on (seed, i) only: the first 2 of 3 are the 2 of 2.
    np.testing.assert_array_equal(starts.settled_drops(obj, 2, seed=1)[1], T[:2])
    with pytest.raises(ValueError, match="start kind must be one of drops, rest, uniform, got 'x'"):
        starts.start_poses(obj, 2, 0, "x")

"""The command line's honesty about its outputs: exit codes, one clear line for each ordinary
mistake, and earlier output that a failed or killed run never damages."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments.cli import main
from experiments.files import RunFolder, write_json

ROOT = Path(__file__).resolve().parents[1]


def _one_line_error(capsys, expected: str) -> None:
    """The command's message is one line (progress bars aside), with ``expected`` in it."""
    err = [ln for ln in capsys.readouterr().err.replace("\r", "\n").splitlines() if ln.startswith("jaxreorient ")]
    assert len(err) == 1 and expected in err[0], err
    assert "Traceback" not in err[0]


@pytest.mark.parametrize("argv, code, expected", [
    (["plan", "drill", "--rpy-deg", "0,0,30", "--json", "{tmp}"], 2, "--json {tmp} is a folder; give a file path"),
    (["plan", "drill", "--rpy-deg", "0,0,30", "--json", "{file}/x.json"], 2, "is a file, not a folder"),
    (["demo", "--out", "{file}"], 2, "--out {file} is a file; give a folder"),
    (["sweep", "--out", "{file}", "--poses", "2"], 2, "--out {file} is a file; give a folder for the sweep"),
    (["build-db", "drill", "--out", "{tmp}"], 2, "--out {tmp} is a folder; give a file path"),
    (["demo", "--size", "100000"], 2, "--size must be between 64 and 4096 (pixels), got 100000"),
    (["demo", "--yaw-deg", "nan"], 2, "--yaw-deg must be a finite number, got nan"),
    (["demo", "--max-steps", "0"], 2, "--max-steps must be at least 1 (re-grasps), got 0"),
    (["table1", "--noise-px", "-1"], 2, "--noise-px must be at least 0 (8-bit levels), got -1"),
    (["table1", "--noise-px", "nan"], 2, "--noise-px must be a finite number, got nan"),
    (["plan", "drill", "--rpy-deg", "0,0,30", "--halving", "1.5"], 2, "--halving must lie in (0, 1), got 1.5"),
    (["plan", "drill", "--rpy-deg", "0,0,nan"], 2, "--rpy-deg expects 3 comma-separated finite numbers"),
    (["demo", "--condition", "7"], 2, "--condition must lie in 0..2 for drill"),
    (["demo", "--seed", "-1"], 2, "--seed must be at least 0, got -1"),
])
def test_ordinary_mistakes_get_one_line_and_exit_2(tmp_path, capsys, argv, code, expected):
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    fill = {"tmp": str(tmp_path), "file": str(a_file)}
    argv = [a.format(**fill) for a in argv]
    out_before = sorted(p.name for p in tmp_path.iterdir())
    assert main(argv) == code
    _one_line_error(capsys, expected.format(**fill))
    assert sorted(p.name for p in tmp_path.iterdir()) == out_before  # nothing was written


def test_plan_exits_1_without_a_plan_and_0_when_there_is_nothing_to_do(capsys):
    # Tilted off every resting face, no single-axis turn ends standing in S: the job (a plan) failed.
    assert main(["plan", "drill", "--rpy-deg", "-20,0,70"]) == 1
    _one_line_error(capsys, "jaxreorient plan: failed: no plan: no candidate plan is feasible down to eps")
    assert main(["plan", "drill", "--rpy-deg", "0,0,2"]) == 0  # within eps: nothing to do, not a failure
    assert "nothing to do" in capsys.readouterr().out


def test_the_sweep_names_a_truncated_block_and_a_foreign_manifest(tmp_path, capsys):
    out = tmp_path / "sw"
    argv = ["sweep", "--object", "hammer", "--eps-deg", "10", "--halving", "0.5", "--poses", "2", "--max-steps", "1",
            "--out", str(out)]
    assert main(argv) == 0
    capsys.readouterr()
    block = next((out / "chunks").glob("*.npz"))
    block.write_bytes(block.read_bytes()[:100])  # truncated, as a disk-full write would leave it
    assert main(argv) == 2
    _one_line_error(capsys, f"unreadable block file {block} (BadZipFile: File is not a zip file); delete it")
    (out / "manifest.json").write_bytes(os.urandom(64))
    assert main(argv) == 2
    _one_line_error(capsys, f"{out / 'manifest.json'} is not a sweep manifest")


def test_a_run_folder_keeps_earlier_output_until_the_new_run_is_complete(tmp_path):
    final = tmp_path / "demo"
    final.mkdir()
    (final / ".marker").write_text("")
    (final / "episode.json").write_text("earlier")
    run = RunFolder(final, "--out", ".marker")
    (run.path / ".marker").write_text("")
    write_json(run.path / "episode.json", {"new": 1})
    assert (final / "episode.json").read_text() == "earlier"  # untouched while the run writes
    failed = run.keep_failed()
    assert (final / "episode.json").read_text() == "earlier" and failed.name.startswith("demo-failed-")
    run = RunFolder(final, "--out", ".marker")
    (run.path / ".marker").write_text("")
    write_json(run.path / "episode.json", {"new": 2})
    assert run.commit() == final and (final / "episode.json").read_text().replace(" ", "").replace("\n", "") \
        == '{"new":2}'
    assert not list(tmp_path.glob(".demo.*"))
    # A folder that is not an earlier run's is never replaced.
    other = tmp_path / "mine"
    other.mkdir()
    (other / "thesis.tex").write_text("precious")
    with pytest.raises(ValueError, match="holds files that are not an earlier run's"):
        RunFolder(other, "--out", ".marker")


def test_a_killed_demo_leaves_the_earlier_run_as_it_was(tmp_path):
    """SIGKILL while the episode runs (its MCAP log half written): the earlier run's folder keeps
    every byte; what the killed run wrote stays in a hidden partial folder beside it."""
    out = tmp_path / "demo"
    out.mkdir()
    earlier = {".jaxreorient-demo": "jaxreorient demo output\n", "episode.json": '{"earlier": true}',
               "episode.mcap": "earlier log", "filmstrip.png": "earlier picture"}
    for name, text in earlier.items():
        (out / name).write_text(text)
    env = dict(os.environ, JAXREORIENT_CACHE=str(tmp_path / "cache"), PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "experiments.cli", "demo", "--size", "256", "--yaw-step-deg", "45", "--out", str(out),
           "--yaw-deg", "70"]
    seen = []
    deadline = time.monotonic() + 600
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT) as proc:
        try:
            for line in proc.stdout:  # the step table's first row: the episode's log is being written
                seen.append(line)
                if line.strip().startswith("0 ") or time.monotonic() > deadline:
                    break
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert any(line.strip().startswith("0 ") for line in seen), "".join(seen)
    assert {p.name: p.read_text() for p in out.iterdir()} == earlier
    partial = [p for p in tmp_path.iterdir() if p.name.startswith(".demo.partial-")]
    assert len(partial) == 1 and (partial[0] / "episode.mcap").exists()


def test_an_empty_database_fails_build_db(tmp_path, capsys, monkeypatch):
    """``build-db`` whose views give no feature at all exits 1 and says why."""
    import experiments.common

    class _Empty:  # what get_database returns when no view gave a feature
        T_cam_obj_views = np.zeros((6, 4, 4))

        def __len__(self):
            return 0

    monkeypatch.setattr(experiments.common, "get_database", lambda *a, **k: _Empty())
    assert main(["build-db", "juice_box", "--out", str(tmp_path / "db.npz"), "--size", "64"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no feature was back-projected (6 views at 64 px)" in err[0], err


def test_write_json_leaves_no_half_file(tmp_path):
    target = tmp_path / "r.json"
    write_json(target, {"a": [1, 2]})
    with pytest.raises(TypeError):
        write_json(target, {"a": object()})  # not serialisable: the earlier file stays whole
    assert target.read_text().replace(" ", "").replace("\n", "") == '{"a":[1,2]}'
    assert not list(tmp_path.glob(".r.json.tmp-*"))


@pytest.mark.parametrize("argv, module", [(["demo", "--rebuild"], "experiments.demo"),
                                          (["table2", "--rebuild", "--objects", "drill", "--trials", "1"],
                                           "experiments.table2")])
def test_rebuild_reaches_the_database_cache(tmp_path, capsys, monkeypatch, argv, module):
    """``--rebuild`` asks the cache for a new database (a corrupt one is rebuilt without it)."""
    import importlib

    seen = {}

    def fake_get_database(*args, **kwargs):
        seen.update(kwargs)
        raise ValueError("stop here")

    monkeypatch.setattr(importlib.import_module(module), "get_database", fake_get_database)
    out = ["--out", str(tmp_path / "demo")] if argv[0] == "demo" else []
    assert main(argv + out) == 2
    assert seen.get("rebuild") is True
    _one_line_error(capsys, "stop here")

"""Two processes on localhost, joined by ``jax.distributed`` (CPU, a coordinator on a free port),
split one small sweep (``jaxreorient sweep --distributed``) into one shared folder: its block files
and tables equal those of the same sweep in one process.

Each process is a real ``python -m experiments.cli`` (as on two machines); they share the JAX
compilation cache with the rest of the suite, so only the first run of a fresh cache compiles.
A process that fails or hangs fails the test with its log (every wait has a timeout).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

ARGS = ["sweep", "--object", "drill", "--eps-deg", "5,10", "--halving", "0.5", "--poses", "4", "--chunk", "4",
        "--max-steps", "1", "--starts", "rest", "--seed", "5"]
TIMEOUT_S = 600
ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(tmp_path: Path, **extra: str) -> dict[str, str]:
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAXREORIENT_CACHE=str(tmp_path / "cache"), PYTHONUNBUFFERED="1",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    env.pop("XLA_FLAGS", None)  # one CPU device per process
    if jax.config.jax_enable_x64:
        env["JAX_ENABLE_X64"] = "1"
    return env | extra


def _start(args: list[str], env: dict[str, str], log: Path) -> tuple[subprocess.Popen, object]:
    fh = open(log, "w")
    return subprocess.Popen([sys.executable, "-m", "experiments.cli", *args], env=env, cwd=ROOT, stdout=fh,
                            stderr=subprocess.STDOUT), fh


def _wait(procs, logs) -> None:
    try:
        for (proc, fh), log in zip(procs, logs):
            try:
                proc.wait(timeout=TIMEOUT_S)
            finally:
                fh.close()
            assert proc.returncode == 0, f"{log.name} exited {proc.returncode}:\n{log.read_text()[-3000:]}"
    finally:
        for proc, _ in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_a_sweep_split_over_two_processes_equals_one_process(tmp_path):
    two, one = tmp_path / "two", tmp_path / "one"
    coordinator = f"127.0.0.1:{_free_port()}"
    logs = [tmp_path / "process0.log", tmp_path / "process1.log", tmp_path / "single.log"]
    procs = [_start(ARGS + ["--out", str(two), "--distributed"],
                    _env(tmp_path, JAX_COORDINATOR_ADDRESS=coordinator, JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i)),
                    logs[i]) for i in range(2)]
    procs.append(_start(ARGS + ["--out", str(one)], _env(tmp_path), logs[2]))
    _wait(procs, logs)
    # Each process wrote its share: the blocks of one setting each (round-robin over 2 blocks).
    blocks = sorted(p.name for p in (two / "chunks").glob("*.npz"))
    assert blocks == sorted(p.name for p in (one / "chunks").glob("*.npz")) and len(blocks) == 2
    for name in blocks:
        with np.load(two / "chunks" / name) as a, np.load(one / "chunks" / name) as b:
            assert sorted(a.files) == sorted(b.files), name
            for k in a.files:
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name}: {k}")
    for name in ("results.csv", "summary.csv", "manifest.json"):
        assert (two / name).read_bytes() == (one / name).read_bytes(), name
    # Both joined one job of two processes; process 0 alone wrote the tables.
    log0, log1 = logs[0].read_text(), logs[1].read_text()
    assert "process 0 of 2" in log0 and "process 1 of 2" in log1, (log0[-2000:], log1[-2000:])
    assert "wrote" in log0 and "wrote" not in log1

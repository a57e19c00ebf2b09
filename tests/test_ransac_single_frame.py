"""Runs ``tests/ransac_single_frame_checks.py`` (the single-frame RANSAC against OpenCV's
``solvePnPRansac``, its stopping rule, single against batched) with pytest in a process of its own.

In three full runs of the suite from a cold cache, the suite's process died at that module's first
single-frame program, twice inside XLA (an abort in the persistent cache's read, then with the
cache off a segmentation fault in the compile), after some 800 tests; the module alone, twice in a
row, after test_precision, the perception tests or the command-line tests never did. The cause is
not found; a fresh process keeps its checks in the suite."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def test_single_frame_ransac_checks_pass_in_their_own_process():
    checks = Path(__file__).with_name("ransac_single_frame_checks.py")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(checks.parent.parent), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    # "-n 0": the checks in that one process (the suite's addopts ask for two worker processes).
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "0", str(checks)],
                          cwd=checks.parent.parent, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-6000:] + proc.stderr[-3000:]
    assert " passed" in proc.stdout and " failed" not in proc.stdout, proc.stdout[-2000:]

"""The notebooks run top to bottom without error (nbclient, a fresh python3 kernel each).

They run in float64 with the shared compilation cache, so after test_evaluate (same planner
config, chunks of 8) their planner programs come from the cache instead of compiling again.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
CELL_TIMEOUT_S = 300


def _kernel_name() -> str:
    """``python3`` if a kernelspec of that name exists (ipykernel also provides it for the running
    interpreter when none is installed)."""
    try:
        KernelSpecManager().get_kernel_spec("python3")
    except NoSuchKernel:  # pragma: no cover - depends on the machine
        pytest.skip("no python3 Jupyter kernel (pip install ipykernel)")
    return "python3"


def test_there_are_three_numbered_notebooks():
    assert [p.name for p in NOTEBOOKS] == ["01_pose_estimation.ipynb", "02_plan_one_reorientation.ipynb",
                                          "03_sweep.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path):
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name=_kernel_name(), allow_errors=False,
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    # Every plotting notebook produced its figures.
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert images, f"{path.name} drew nothing"

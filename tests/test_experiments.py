"""The experiments' error models: the paper's Table I (``experiments.paper``) and a Table I result of
``jaxreorient table1 --json`` (``experiments.table1``); the paper's numbers are in one place."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from experiments import paper
from experiments.paper import PAPER_TABLE1, TABLE1_OBJECTS, TABLE1_POSITIONS_DEG, paper_error_model
from experiments.table1 import error_model_from_table1_json
from jaxreorient import ErrorModel


def test_the_paper_model_fits_table1():
    model = paper_error_model()
    assert isinstance(model, ErrorModel)
    assert all(3.0 < s < 8.0 for s in model.rot_std_deg), model.rot_std_deg
    assert model.trans_std_mm == (0.0, 0.0, 0.0)
    # The RMS per axis of estimated minus expected, over every object and position.
    errors = np.concatenate([np.subtract(PAPER_TABLE1[o]["est"], list(TABLE1_POSITIONS_DEG.values()))
                             for o in TABLE1_OBJECTS])
    assert errors.shape == (25, 3)
    np.testing.assert_allclose(model.rot_std_deg, np.sqrt(np.mean(errors**2, axis=0)))
    one = paper_error_model(["drill"])
    assert one != model and paper_error_model(("drill",)) == one


@pytest.mark.parametrize("objects", [["drill", "spoon"], ["clothes_stand"], []])
def test_the_paper_model_refuses_objects_table1_does_not_measure(objects):
    with pytest.raises(ValueError, match="Table I measures juice_box, chair, drill, hammer, watering_can"):
        paper_error_model(objects)


def test_the_published_averages_are_close_to_the_published_estimates():
    # Both are the paper's, transcribed separately; they agree to 1.1 degrees (some of the paper's
    # averages do not follow from its estimates exactly), so a typo in either would show.
    expected = np.asarray(list(TABLE1_POSITIONS_DEG.values()))
    for o in TABLE1_OBJECTS:
        e = np.abs(np.asarray(PAPER_TABLE1[o]["est"]) - expected)
        assert np.abs(e[:3].mean(axis=0) - PAPER_TABLE1[o]["p1_p3"]).max() < 1.15, o
        assert np.abs(e[3:].mean(axis=0) - PAPER_TABLE1[o]["p4_p5"]).max() < 1.15, o


def _table1_json(path, rows: dict, method: str = "bbox"):
    objects = {o: {"mean_abs_err_rpy_deg_p1_p3": a, "mean_abs_err_rpy_deg_p4_p5": b} for o, (a, b) in rows.items()}
    path.write_text(json.dumps({"methods": {method: {"objects": objects}}, "settings": {}}))
    return path


def test_table1_json_gives_the_half_normal_fit(tmp_path):
    rows = {"drill": ([1.0, 2.0, 3.0], [3.0, 4.0, 5.0]), "hammer": ([2.0, 2.0, 0.0], [2.0, 0.0, 4.0])}
    path = _table1_json(tmp_path / "t1.json", rows)
    mean = np.mean([r for pair in rows.values() for r in pair], axis=0)  # (2.0, 2.0, 3.0)
    model = error_model_from_table1_json(path)
    np.testing.assert_allclose(model.rot_std_deg, np.sqrt(np.pi / 2) * mean)
    assert model.trans_std_mm == (0.0, 0.0, 0.0)
    depth = _table1_json(tmp_path / "depth.json", rows, method="depth")
    np.testing.assert_allclose(error_model_from_table1_json(depth, method="depth").rot_std_deg, model.rot_std_deg)


def test_table1_json_reads_what_the_table1_command_writes(tmp_path):
    # The shape run_table1 writes: a result per method, the methods also at the top level, the paper's.
    rows = {"drill": {"mean_abs_err_rpy_deg_p1_p3": [0.5, 0.5, 1.0], "mean_abs_err_rpy_deg_p4_p5": [1.5, 0.5, 1.0],
                      "found_rate": 1.0, "estimated_rpy_deg": {"P1": [0.0, 0.0, 22.0]}}}
    method = {"mean_abs_err_deg_p1_p3": 0.6, "mean_abs_err_deg_p4_p5": 1.0, "objects": rows}
    d = {"methods": {"bbox": method}, "bbox": method, "settings": {"trials": 1},
         "paper": {"objects": PAPER_TABLE1}}
    (tmp_path / "t1.json").write_text(json.dumps(d))
    np.testing.assert_allclose(error_model_from_table1_json(tmp_path / "t1.json").rot_std_deg,
                               np.sqrt(np.pi / 2) * np.array([1.0, 0.5, 1.0]))


@pytest.mark.parametrize(
    "text, match",
    [
        ('{"errors_deg": [[1, 2, 3]]}', "not a Table I result"),
        ("[1, 2, 3]", "not a Table I result"),
        ("not json", "not a JSON file"),
        ('{"methods": {"depth": {"objects": {}}}}', "no method 'bbox'"),
        ('{"methods": {"bbox": {"objects": {"drill": {"mean_abs_err_rpy_deg_p1_p3": [1, 2, 3]}}}}}', "not a Table I"),
        ('{"methods": {"bbox": {"objects": {"drill": {"mean_abs_err_rpy_deg_p1_p3": [1, 2, 3], '
         '"mean_abs_err_rpy_deg_p4_p5": [NaN, 1, 1]}}}}}', "do not fit"),
        ('{"methods": {"bbox": {"objects": {}}}}', "do not fit"),
    ],
)
def test_foreign_json_is_refused_naming_the_file(tmp_path, text, match):
    path = tmp_path / "foreign.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        error_model_from_table1_json(path)
    assert str(path) in str(info.value)
    with pytest.raises(ValueError, match="missing.json"):
        error_model_from_table1_json(tmp_path / "missing.json")


def test_the_sweep_error_model_option(tmp_path):
    from experiments.sweep import _error_model

    assert _error_model("none") is None and _error_model(None) is None
    assert _error_model("paper") == paper_error_model()
    rows = {"drill": ([1.0, 2.0, 3.0], [3.0, 4.0, 5.0])}
    t1 = _table1_json(tmp_path / "t1.json", rows)
    assert _error_model(str(t1)) == error_model_from_table1_json(t1)
    errors = tmp_path / "errors.json"
    errors.write_text(json.dumps({"errors_deg": [[1.0, 2.0, 3.0], [-1.0, -2.0, -3.0]]}))
    assert _error_model(str(errors)).rot_std_deg == (1.0, 2.0, 3.0)
    foreign = tmp_path / "foreign.json"
    foreign.write_text('{"something": 1}')
    with pytest.raises(ValueError, match=r"foreign\.json.*'errors_deg'.*table1 --json"):
        _error_model(str(foreign))
    with pytest.raises(ValueError, match="'none', 'paper' or a JSON file"):
        _error_model(str(tmp_path / "nope.json"))


def test_paper_numbers_live_in_one_place():
    import experiments.table1
    import experiments.table2

    assert experiments.table1.POSITIONS_DEG is TABLE1_POSITIONS_DEG
    for mod in (experiments.table1, experiments.table2):
        assert not hasattr(mod, "PAPER_TABLE1") or mod.PAPER_TABLE1 is paper.PAPER_TABLE1
        assert not hasattr(mod, "PAPER_TABLE2") or mod.PAPER_TABLE2 is paper.PAPER_TABLE2
    assert paper.PAPER_TABLE2["average"] == (72, 46.7) and paper.PAPER_MS_PER_STEP == 45.0


def test_table2_prints_the_papers_numbers_from_paper():
    from experiments.table2 import format_table2

    case = {"per_object": {"drill": 0.5, "clothes_stand": None}, "success_rate": 0.5, "mean_regrasps": 1.0,
            "ms_per_step_estimation": 10.0, "ms_per_step_planning": 5.0, "per_object_detail": {}}
    text = format_table2({"case1": case, "case2": dict(case, per_object={"drill": 1.0, "clothes_stand": 0.5})})
    lines = text.splitlines()
    assert lines[1].split() == ["drill", "80%", "50%", "40%", "100%"]
    assert lines[2].split() == ["clothes_stand", "n/a", "n/a", "80%", "50%"]
    assert lines[3].split() == ["average", "72%", "50%", "46.7%", "50%"]
    assert "about 45 ms" in text


def test_the_library_imports_neither_sim_nor_experiments():
    code = ("import sys, jaxreorient, jaxreorient.logging_mcap; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('sim', 'experiments')); "
            "assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]

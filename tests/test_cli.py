"""The command line's parser: negative numbers, also in comma lists, work as typed after every flag
that takes a value (``--rpy-deg -30,0,0`` and ``--rpy-deg=-30,0,0``); unknown flags stay errors."""

from __future__ import annotations

import re

import pytest

from experiments.cli import _looks_like_numbers, build_parser, main


def _parse(*argv):
    return build_parser().parse_args(list(argv))


@pytest.mark.parametrize("spelling", ["separate", "equals"])
@pytest.mark.parametrize(
    "command, flag, value, attr",
    [
        (["plan", "drill"], "--rpy-deg", "-30,0,0", "rpy_deg"),
        (["plan", "drill"], "--rpy-deg", "-30,-0.5,-1e-3", "rpy_deg"),
        (["plan", "drill"], "--eps-deg", "-5", "eps_deg"),
        (["plan", "drill"], "--halving", "-.5", "halving"),
        (["demo"], "--rpy-deg", "-164,0,-27", "rpy_deg"),
        (["demo"], "--yaw-deg", "-1.5e1", "yaw_deg"),
        (["demo"], "--seed", "-3", "seed"),
        (["sweep", "--out", "x"], "--eps-deg", "-1,2.5,5", "eps_deg"),
        (["sweep", "--out", "x"], "--halving", "-0.5,0.6", "halving"),
        (["table1"], "--noise-px", "-2", "noise_px"),
    ],
)
def test_negative_numbers_parse_as_typed(command, flag, value, attr, spelling):
    argv = command + ([flag, value] if spelling == "separate" else [f"{flag}={value}"])
    if command[0] == "plan" and flag != "--rpy-deg":
        argv += ["--rpy-deg", "0,0,-90"]
    args = _parse(*argv)
    got = getattr(args, attr)
    expected = type(got)(value) if not isinstance(got, str) else value
    assert got == expected
    # Same namespace either way.
    other = command + ([f"{flag}={value}"] if spelling == "separate" else [flag, value])
    if command[0] == "plan" and flag != "--rpy-deg":
        other += ["--rpy-deg", "0,0,-90"]
    assert vars(_parse(*other)) == vars(args)


def test_the_parsed_values_reach_the_commands_number_parser():
    from experiments.cli import _floats

    args = _parse("plan", "drill", "--rpy-deg", "-30,0,0", "--eps-deg", "2.5")
    assert _floats(args.rpy_deg, 3, "--rpy-deg") == [-30.0, 0.0, 0.0]
    assert args.eps_deg == 2.5 and args.object == "drill"


def test_abbreviated_flags_and_flags_after_positionals():
    args = _parse("plan", "--rpy", "-30,0,0", "drill", "--halv", "-0.25")
    assert (args.object, args.rpy_deg, args.halving) == ("drill", "-30,0,0", -0.25)


def test_values_that_are_not_numbers_are_left_to_argparse(capsys):
    # A flag after a flag is still a missing value, and a plain unknown flag is still an error.
    with pytest.raises(SystemExit) as info:
        _parse("plan", "drill", "--rpy-deg", "--eps-deg", "5")
    assert info.value.code == 2
    assert "argument --rpy-deg: expected one argument" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        _parse("plan", "drill", "--rpy-deg", "0,0,0", "--bogus")
    assert info.value.code == 2
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _parse("plan", "drill", "--rpy-deg", "0,0,0", "-30,0,0")  # a number list after no flag
    assert "unrecognized arguments: -30,0,0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _parse("plan", "drill", "--rpy-deg", "0,0,0", "--grasp-search", "-30")  # --grasp-search takes no value
    assert "unrecognized arguments: -30" in capsys.readouterr().err


def test_main_refuses_unknown_flags_and_bad_number_lists(capsys):
    with pytest.raises(SystemExit) as info:
        main(["plan", "drill", "--rpy-deg", "-30,0,0", "--bogus"])
    assert info.value.code == 2
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err
    assert main(["plan", "drill", "--rpy-deg", "-30,0"]) == 2
    assert "--rpy-deg expects 3 comma-separated finite numbers, got '-30,0'" in capsys.readouterr().err
    assert main(["plan", "drill", "--rpy-deg", "-30,0,0", "--eps-deg", "-5"]) == 2
    assert "--eps-deg must be positive degrees, got -5" in capsys.readouterr().err


@pytest.mark.parametrize("token, expected", [
    ("-30", True), ("-30,0,0", True), ("-1e-3,2", True), ("-.5", True), ("-inf", True), ("-30, 0", True),
    ("30,0,0", False), ("--eps-deg", False), ("-h", False), ("-30,", False), ("-30,,0", False), ("-", False),
    ("-1e", False), ("-x", False),
])
def test_what_looks_like_numbers(token, expected):
    assert _looks_like_numbers(token) is expected


def test_plan_with_physics_evaluate_reports_pass_rates(tmp_path, capsys):
    """``plan --evaluate physics``: the chosen plan's candidate was rolled out and passed; its pass
    rate is in the JSON and the table. An upright juice box turned about the table normal stays up."""
    import json

    out = tmp_path / "plan.json"
    assert main(["plan", "juice_box", "--rpy-deg", "0,0,60", "--evaluate", "physics", "--physics-samples", "4",
                 "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    chosen = next(c for c in d["candidates"] if c["feasible"])
    assert d["chosen"]["axis"] == chosen["axis"] == "yaw" and chosen["physics_pass_rate"] >= 0.9
    assert all("physics_pass_rate" in c for c in d["candidates"])
    printed = capsys.readouterr().out
    assert "physics" in printed
    # One candidate per call (the default): none after the chosen one is rolled out, and the
    # table says so; with 0 per call every feasible one has its pass rate.
    later = [c for c in d["candidates"] if c["feasible"] and c is not chosen]
    assert later and all(c["physics_pass_rate"] is None for c in later) and "not rolled" in printed
    assert main(["plan", "juice_box", "--rpy-deg", "0,0,60", "--evaluate", "physics", "--physics-samples", "4",
                 "--physics-per-call", "0", "--json", str(out)]) == 0
    full = json.loads(out.read_text())
    assert full["chosen"] == d["chosen"]
    assert all(c["physics_pass_rate"] is not None for c in full["candidates"] if c["feasible"])


@pytest.mark.parametrize("argv, match", [
    (["--physics-samples", "-1"], "samples must be an integer >= 0"),
    (["--physics-threshold", "2"], r"threshold must lie in \[0, 1\]"),
    (["--physics-per-call", "-1"], "candidates_per_call must be an integer >= 0"),
])
def test_bad_physics_flags_give_one_line(argv, match, capsys):
    assert main(["plan", "drill", "--rpy-deg", "0,0,60", "--evaluate", "physics", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(match, err[0]), err


def test_table2_refuses_a_negative_slip(capsys):
    assert main(["table2", "--objects", "drill", "--trials", "1", "--slip-deg", "-1"]) == 2
    assert "--slip-deg must be between 0 and 90 (degrees), got -1" in capsys.readouterr().err

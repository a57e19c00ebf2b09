"""The ``jaxreorient`` command line: experiments that join the library to the simulated world.

Numbers may be negative, also in comma lists, written either way: ``--rpy-deg -30,0,0`` or
``--rpy-deg=-30,0,0``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from experiments.errors import CommandFailed
from experiments.files import check_output_file, write_json

__all__ = ["build_parser", "main"]


def _floats(text: str, n: int, flag: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"{flag} expects {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(abs(v) < float("inf") for v in vals):
        raise ValueError(f"{flag} expects {n} comma-separated finite numbers, got {text!r}")
    return vals


# ---- demo -----------------------------------------------------------------------------------------
def _cmd_demo(args: argparse.Namespace) -> int:
    from experiments.demo import run_demo

    rpy = _floats(args.rpy_deg, 3, "--rpy-deg") if args.rpy_deg else None
    return run_demo(object_name=args.object, out=Path(args.out), size=args.size, seed=args.seed, rpy_deg=rpy,
                    condition=args.condition, yaw_deg=args.yaw_deg, yaw_step_deg=args.yaw_step_deg,
                    max_steps=args.max_steps, evaluate=args.evaluate, physics_samples=args.physics_samples,
                    physics_threshold=args.physics_threshold, live=args.live, rebuild=args.rebuild, db_file=args.db)


def _cmd_build_db(args: argparse.Namespace) -> int:
    from experiments.common import get_database
    from sim.scene import CameraConfig

    sources = [f for f, v in (("OBJECT", args.object), ("--views", args.views), ("--bop", args.bop)) if v is not None]
    if len(sources) != 1:
        raise ValueError("give one source of views: an OBJECT to render, --views FILE (photos with known poses) or "
                         f"--bop DATASET (a BOP dataset){'; got ' + ', '.join(sources) if sources else ''}")
    bop_only = [f for f, v in (("--scene", args.scene), ("--obj", args.obj), ("--images", args.images))
                if v is not None]
    if args.bop is None and bop_only:
        raise ValueError(f"{', '.join(bop_only)} only go with --bop DATASET")
    if args.views is not None:
        from experiments.bop import build_views_database

        return build_views_database(args.views, args.out, backproject=args.backproject, features=args.features,
                                    nominal_view=args.nominal_view)
    if args.bop is not None:
        from experiments.bop import build_bop_database

        if args.scene is None or args.obj is None:
            raise ValueError("--bop DATASET needs --scene S and --obj ID")
        return build_bop_database(args.bop, args.scene, args.obj, args.out, split=args.split, images=args.images,
                                  backproject=args.backproject, features=args.features,
                                  nominal_view=args.nominal_view or 0)
    out = check_output_file(args.out, "--out")
    t0 = time.perf_counter()
    db = get_database(args.object, CameraConfig(width=args.size, height=args.size), yaw_step_deg=args.yaw_step_deg,
                      backproject=args.backproject, num_features=args.features, path=out, rebuild=True,
                      handle_step_deg=args.handle_step_deg or None)
    views = len(db.T_cam_obj_views)
    print(f"{args.object}: {views} views, {len(db)} features back-projected ({args.backproject}) "
          f"in {time.perf_counter() - t0:.1f} s -> {out}")
    if len(db) == 0:
        raise CommandFailed(f"no feature was back-projected ({views} views at {args.size} px): the database is "
                            f"empty; more views (a smaller --yaw-step-deg) or a larger --size give features")
    return 0


def _search_config(eps_deg: float, halving: float):
    """Algorithm 1's settings of --eps-deg and --halving (ValueError naming the flags)."""
    from jaxreorient.algorithm1 import SearchConfig, num_levels

    if not eps_deg > 0:
        raise ValueError(f"--eps-deg must be positive degrees, got {eps_deg:g}")
    if not 0 < halving < 1:
        raise ValueError(f"--halving must lie in (0, 1), got {halving:g}")
    # As many halving levels as this eps and halving need (the default bound is for the library's users).
    return SearchConfig(eps_rad=float(np.deg2rad(eps_deg)), halving=halving,
                        max_levels=max(SearchConfig.max_levels, num_levels(np.pi, np.deg2rad(eps_deg), halving)))


def _cmd_plan(args: argparse.Namespace) -> int:
    import jax

    from experiments.objects import resolve_object
    from experiments.options import planner_config
    from jaxreorient.planning import (
        GraspSearchConfig,
        PlannerConfig,
        plan_reorientation,
    )
    from sim.arm import PANDA_HOME, default_arm
    from sim.objects import pose_from_nominal

    if (args.object is None) == (args.db is None):
        raise ValueError("give the OBJECT or --db FILE (its database's object), one of them")
    if args.db is not None:
        from experiments.common import load_database_file

        spec = load_database_file(args.db).spec
        args.object = spec.name
    else:
        spec = resolve_object(args.object).spec
    rpy = _floats(args.rpy_deg, 3, "--rpy-deg")
    T_world_obj = pose_from_nominal(spec, rpy)
    json_out = check_output_file(args.json, "--json")
    cfg = PlannerConfig(search=_search_config(args.eps_deg, args.halving),
                        grasp_search=GraspSearchConfig() if args.grasp_search else None)
    cfg = planner_config(args.object, args.evaluate, args.physics_samples, args.physics_threshold, base=cfg,
                         physics_per_call=args.physics_per_call)
    res = plan_reorientation(default_arm(), spec, T_world_obj, jax.random.key(args.seed), cfg, q_start=PANDA_HOME)
    d = {"object": args.object, "rpy_deg": rpy, **res.to_dict()}
    if d["chosen"] is not None:
        d["chosen"].pop("q_waypoints")
    print(f"{args.object} at (roll, pitch, yaw) = {tuple(rpy)} deg from nominal; "
          f"R_EN gives A = ({', '.join(f'{a:.1f}' for a in d['A_deg'])}) deg")
    physics = args.evaluate == "physics"
    print(f"{'level':>5} {'axis':>6} {'angle_deg':>10}  feasible" + (f"  {'physics':>10}" if physics else "") + "  reason")
    for c in d["candidates"]:
        rate = c.get("physics_pass_rate")
        shown = ("not rolled" if c["feasible"] else "") if rate is None else f"{100 * rate:.0f}%"
        col = f"  {shown:>10}" if physics else ""
        print(f"{c['level']:>5} {c['axis']:>6} {c['angle_deg']:>10.2f}  {c['feasible']!s:>8}{col}  {c['reason'] or ''}")
    if d["chosen"]:
        c = d["chosen"]
        g = c["grasp_params"]
        grasp = ("G_f" if c["grasp_index"] == 0 else
                 f"grasp {c['grasp_index']}" + (f" (s = {g['s_m']:.3f} m, phi = {g['phi_deg']:.1f} deg, "
                                                  f"tilt = {g['tilt_deg']:.1f} deg)" if g else ""))
        print(f"chosen: rotate {c['angle_deg']:.2f} deg about {c['axis']} (level {c['level']}) with {grasp}")
    else:
        print(f"no plan: {d['reason']}")
    if json_out:
        print(f"wrote {write_json(json_out, d, indent=2)}")
    if d["chosen"] is None and d["candidates"]:  # no candidate at all: already within eps, nothing to do
        raise CommandFailed(f"no plan: {d['reason']}")
    return 0


def _db_files(text: str, size: int | None = None) -> dict[str, dict]:
    """``--db FILE[,FILE...]``: ``{object: {backproject: Database}}`` in the files' order."""
    from experiments.common import load_database_file

    out: dict[str, dict] = {}
    for path in text.split(","):
        db = load_database_file(path, image_size=None if size is None else (size, size))
        if db.backproject in out.setdefault(db.spec.name, {}):
            raise ValueError(f"--db: two files for {db.spec.name} with backproject {db.backproject!r}")
        out[db.spec.name][db.backproject] = db
    return out


def _cmd_table1(args: argparse.Namespace) -> int:
    from experiments.table1 import format_table1, run_table1

    check_output_file(args.json, "--json")
    objects, methods, databases = args.objects.split(","), tuple(args.methods.split(",")), None
    if args.db is not None:  # the files' objects and back-projections, instead of building
        files = _db_files(args.db, args.size)
        objects, methods = list(files), tuple(next(iter(files.values())))
        if any(tuple(m) != methods for m in files.values()):
            raise ValueError("--db: give every object the same back-projections, got "
                             + "; ".join(f"{o}: {', '.join(m)}" for o, m in files.items()))

        def databases(world):
            return files[world.spec.name]
    res = run_table1(objects=objects, trials=args.trials, size=args.size, yaw_step_deg=args.yaw_step_deg,
                     noise_px=args.noise_px, seed=args.seed, json_out=args.json,
                     methods=methods, yaw_offset=args.yaw_offset, databases=databases,
                     command=getattr(args, "command_line", None), handle_step_deg=args.handle_step_deg or None)
    print(format_table1(res))
    if args.json:
        print(f"wrote {args.json}")
    lost = [m for m, r in res["methods"].items() if r["found_rate"] == 0.0]
    if lost:
        raise CommandFailed(f"no pose was estimated at all with {', '.join(lost)} (its means are NaN): the "
                            f"images give no matches (a larger --size, less --noise-px?)")
    return 0


def _cases(text: str) -> tuple[int, ...]:
    """``--cases``: ``1``, ``2`` or ``1,2``."""
    parts = [p.strip() for p in text.split(",")]
    if not parts or any(p not in ("1", "2") for p in parts):
        raise ValueError(f"--cases must be 1, 2 or 1,2, got {text!r}")
    return tuple(int(p) for p in parts)


def _cmd_table2(args: argparse.Namespace) -> int:
    from experiments.table2 import format_table2, run_table2

    check_output_file(args.json, "--json")
    db_files = {}
    if args.db is not None:  # one file per object; the objects are the files'
        from experiments.common import load_database_file

        for path in args.db.split(","):
            name = load_database_file(path).spec.name
            if name in db_files:
                raise ValueError(f"--db: two files for {name} ({db_files[name]}, {path})")
            db_files[name] = path
        args.objects = ",".join(db_files)
    res = run_table2(objects=args.objects.split(","), trials=args.trials, size=args.size,
                     yaw_step_deg=args.yaw_step_deg, max_steps=args.max_steps, seed=args.seed, json_out=args.json,
                     evaluate=args.evaluate, physics_samples=args.physics_samples,
                     physics_threshold=args.physics_threshold, slip_deg=args.slip_deg, rebuild=args.rebuild,
                     cases=_cases(args.cases), case2_starts=args.case2_starts,
                     command=getattr(args, "command_line", None), db_files=db_files, rest_views=args.rest_views)
    print(format_table2(res))
    if args.json:
        print(f"wrote {args.json}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    if args.distributed:
        from jaxreorient.evaluation import initialize_distributed

        pid, nproc = initialize_distributed()
        print(f"jaxreorient sweep: process {pid} of {nproc}", file=sys.stderr)
    from experiments.sweep import SweepStopped, format_summary, run_sweep

    def floats(text: str, flag: str) -> list[float]:
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            raise ValueError(f"{flag} expects comma-separated numbers, got {text!r}") from None
        if not all(np.isfinite(values)):
            raise ValueError(f"{flag} expects finite numbers, got {text!r}")
        return values

    eps_deg, halving = floats(args.eps_deg, "--eps-deg"), floats(args.halving, "--halving")
    try:
        summary = run_sweep(args.object, eps_deg, halving,
                            args.poses, args.out, seed=args.seed, chunk=args.chunk, max_steps=args.max_steps,
                            error_model=args.error_model, stability=args.stability, evaluate=args.evaluate,
                            physics_samples=args.physics_samples, physics_threshold=args.physics_threshold,
                            starts=args.starts)
    except SweepStopped as exc:
        print(f"jaxreorient sweep: stopped: {exc}", file=sys.stderr)
        return 3
    if summary:
        print(format_summary(summary))
        print(f"wrote {Path(args.out) / 'results.csv'}, summary.csv, success_vs_eps.png, steps_vs_eps.png")
    return 0


# ---- negative numbers -----------------------------------------------------------------------------
_FLOAT = re.compile(r"\s*[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?\s*|\s*[-+]?(inf|infinity|nan)\s*", re.IGNORECASE)


def _looks_like_numbers(token: str) -> bool:
    """``-30``, ``-30,0,0``, ``-1e-3,2.5``: a token starting with ``-`` that is a comma list of numbers."""
    return token.startswith("-") and all(_FLOAT.fullmatch(part) for part in token.split(","))


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` that attaches a negative number (list) to the flag before it.

    argparse takes ``-30,0,0`` for a flag, so ``--rpy-deg -30,0,0`` fails with "expected one
    argument". Before parsing, a token that looks like numbers (:func:`_looks_like_numbers`) right
    after a flag of this parser (or of the sub-command named before it) that takes a value is joined
    to it as ``--rpy-deg=-30,0,0``, which argparse reads as typed. Which flags take values is recorded
    as they are added (public API only); everything else, unknown flags included, is left to argparse.
    """

    def __init__(self, *args, **kwargs):
        self._known_flags: set[str] = set()  # before super().__init__, which adds -h
        self._value_flags: set[str] = set()
        self._commands: dict[str, _Parser] = {}
        super().__init__(*args, **kwargs)

    def add_argument(self, *args, **kwargs):
        action = super().add_argument(*args, **kwargs)
        self._known_flags.update(action.option_strings)
        if action.option_strings and action.nargs != 0:
            self._value_flags.update(action.option_strings)
        return action

    def add_command(self, sub, name: str, **kwargs) -> _Parser:
        """``sub.add_parser(name, **kwargs)`` (``sub`` from :meth:`add_subparsers`), remembered for
        the rewrite of its flags' values."""
        kwargs.setdefault("epilog", EXIT_CODES)
        parser = sub.add_parser(name, **kwargs)
        self._commands[name] = parser
        return parser

    def _takes_value(self, token: str) -> bool:
        if token in self._known_flags:
            return token in self._value_flags
        if self.allow_abbrev and token.startswith("--") and "=" not in token:
            matches = [f for f in self._known_flags if f.startswith(token)]
            return len(matches) == 1 and matches[0] in self._value_flags
        return False

    def attach_negative_numbers(self, args: Sequence[str]) -> list[str]:
        """``args`` with every number list after a value-taking flag joined to it by ``=``."""
        args, out, parser, i = list(args), [], self, 0
        while i < len(args):
            token = args[i]
            if token == "--":
                out += args[i:]
                break
            if parser is self and token in self._commands:
                parser = self._commands[token]
            elif parser._takes_value(token) and i + 1 < len(args) and _looks_like_numbers(args[i + 1]):
                out.append(f"{token}={args[i + 1]}")
                i += 2
                continue
            out.append(token)
            i += 1
        return out

    def parse_known_args(self, args=None, namespace=None):
        args = sys.argv[1:] if args is None else args
        return super().parse_known_args(self.attach_negative_numbers(args), namespace)


def build_parser() -> argparse.ArgumentParser:
    from experiments.objects import OBJECT_HELP
    from experiments.options import add_evaluate_flags
    from sim.objects import DEFAULT_OBJECT, OBJECT_NAMES

    parser = _Parser(prog="jaxreorient", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                     epilog=EXIT_CODES)
    sub = parser.add_subparsers(dest="command", required=True)

    demo = parser.add_command(sub, "demo",
                              help="a full vision-in-the-loop reorientation of one object, with log and pictures")
    demo.add_argument("--object", default=DEFAULT_OBJECT, help=OBJECT_HELP)
    demo.add_argument("--out", default="out/demo", help="output folder")
    demo.add_argument("--size", type=int, default=640, help="camera image size in pixels (square)")
    demo.add_argument("--condition", type=int, default=None, help="start resting in this condition of S")
    demo.add_argument("--yaw-deg", type=float, default=None, help="start yaw about the table normal, degrees")
    demo.add_argument("--rpy-deg", default=None, help="start at roll,pitch,yaw (degrees) from nominal instead")
    demo.add_argument("--seed", type=int, default=0, help="seed of the start pose (when not given), slip and planner")
    demo.add_argument("--yaw-step-deg", type=float, default=10.0, help="database yaw step, degrees")
    demo.add_argument("--max-steps", type=int, default=6, help="re-grasps before giving up")
    demo.add_argument("--live", action="store_true",
                      help="also serve the log's channels live to Foxglove on ws://127.0.0.1:8765 while the loop runs")
    add_evaluate_flags(demo)
    demo.add_argument("--rebuild", action="store_true", help="render and build the cached database again")
    demo.add_argument("--db", default=None, help="use this database file (jaxreorient build-db) instead of the cache")
    demo.set_defaults(func=_cmd_demo)

    db = parser.add_command(sub, "build-db",
                            help="build an object's feature database: rendered, from posed photos or from a BOP dataset")
    db.add_argument("object", nargs="?", default=None, help="render this object's training views: " + OBJECT_HELP)
    db.add_argument("--views", default=None,
                    help="or build from photos with known poses: a views file (JSON; README, 'Your own photos')")
    db.add_argument("--bop", default=None, metavar="DATASET", help="or build from a BOP dataset's folder")
    db.add_argument("--scene", type=int, default=None, help="with --bop: the scene id")
    db.add_argument("--obj", type=int, default=None, help="with --bop: the object id")
    db.add_argument("--split", default="train", help="with --bop: the split folder (default train)")
    db.add_argument("--images", default=None, help="with --bop: image ids, e.g. 0-99,120 (default: all with the object)")
    db.add_argument("--nominal-view", type=int, default=None,
                    help="with --views or --bop: the view that shows the nominal pose (default: the file's, or 0)")
    db.add_argument("--out", required=True, help="database file, written exactly there (.npz archive)")
    db.add_argument("--size", type=int, default=1024, help="image size in pixels (square)")
    db.add_argument("--yaw-step-deg", type=float, default=5.0, help="yaw step between views, degrees (paper: 5)")
    db.add_argument("--backproject", choices=("bbox", "depth", "triangulate", "mesh"), default="bbox",
                    help="bbox: Moller-Trumbore onto the bounding box (paper); depth: from the rendered depth; "
                         "triangulate: matched across neighbouring views and triangulated (no depth sensor); "
                         "mesh: Moller-Trumbore onto the object's own triangles")
    db.add_argument("--features", type=int, default=1000, help="ORB features per image")
    db.add_argument("--handle-step-deg", type=float, default=0.0,
                    help="rendered: views also turned about the handle axis in these steps, degrees (the paper's "
                         "protocol: 5); 0: turned about the table normal only")
    db.set_defaults(func=_cmd_build_db)

    t1 = parser.add_command(sub, "table1", help="the paper's Table I (pose estimation error) in simulation")
    t1.add_argument("--objects", default="juice_box,chair,drill,hammer,watering_can",
                    help="comma-separated objects (the paper: all but the clothes stand); any object: " + OBJECT_HELP)
    t1.add_argument("--methods", default="bbox,depth,triangulate",
                    help="comma-separated back-projections: bbox, depth, triangulate, mesh (the object's triangles)")
    t1.add_argument("--trials", type=int, default=5, help="trials per position, each with new sensor noise")
    t1.add_argument("--size", type=int, default=1024, help="image size in pixels (square; the paper's 1024)")
    t1.add_argument("--yaw-step-deg", type=float, default=5.0, help="database yaw step, degrees (the paper's 5)")
    t1.add_argument("--handle-step-deg", type=float, default=5.0,
                    help="database views also turned about the handle axis in these steps, degrees (the paper's "
                         "protocol, Sec. VI-B: 5); 0: turned about the table normal only")
    t1.add_argument("--noise-px", type=float, default=3.0, help="Gaussian pixel noise (8-bit levels)")
    t1.add_argument("--yaw-offset", choices=("random", "none"), default="random",
                    help="random: each trial's position turned by a random yaw within one database step, off the "
                         "database's own yaws (default); none: the paper's positions as printed (P2 on a database yaw)")
    t1.add_argument("--seed", type=int, default=0)
    t1.add_argument("--json", default=None, help="write the results as JSON here")
    t1.add_argument("--db", default=None,
                    help="comma-separated database files (jaxreorient build-db) to use instead of building: their "
                         "objects and back-projections are the table's (--objects, --methods ignored)")
    t1.set_defaults(func=_cmd_table1)

    t2 = parser.add_command(sub, "table2", help="the paper's Table II (reorientation success) in simulation")
    t2.add_argument("--objects", default=",".join(OBJECT_NAMES), help="comma-separated objects")
    t2.add_argument("--trials", type=int, default=50, help="episodes per object and case")
    t2.add_argument("--size", type=int, default=640, help="camera image size in pixels (square)")
    t2.add_argument("--yaw-step-deg", type=float, default=10.0, help="database yaw step, degrees")
    t2.add_argument("--max-steps", type=int, default=6, help="re-grasps per episode before giving up")
    t2.add_argument("--seed", type=int, default=0, help="seed of the starts (Case 2's drops too) and the episodes")
    t2.add_argument("--cases", default="1,2", help="the cases to run: 1, 2 or 1,2")
    t2.add_argument("--case2-starts", choices=("drops", "rest"), default="drops",
                    help="Case 2 starts from settled drops from random orientations, on every object (the paper's "
                         "arbitrary positions), or rest: another resting pose of S at a random yaw (easier; no Case 2 "
                         "where S holds one pose)")
    t2.add_argument("--json", default=None, help="write the results as JSON here")
    t2.add_argument("--slip-deg", type=float, default=2.0,
                    help="std of the hand's slip about the handle at the grasp, degrees (the execution model's; "
                         "with --evaluate physics also the rollouts' release slip)")
    add_evaluate_flags(t2)
    t2.add_argument("--rest-views", action=argparse.BooleanOptionalAction, default=True,
                    help="the databases also hold views of the resting poses S leaves out, learnt from drops of "
                         "their own seed (a chair on its side; default), or only the poses of S (the paper's)")
    t2.add_argument("--rebuild", action="store_true", help="render and build the cached databases again")
    t2.add_argument("--db", default=None,
                    help="comma-separated database files, one per object, instead of the cache (their objects are run)")
    t2.set_defaults(func=_cmd_table2)

    plan = parser.add_command(sub, "plan",
                              help="what the robot would do for the object lying at a rotation from nominal")
    plan.add_argument("object", nargs="?", default=None, help=OBJECT_HELP)
    plan.add_argument("--db", default=None, help="or the object of this database file (e.g. one built from a BOP dataset)")
    plan.add_argument("--rpy-deg", required=True, help="roll,pitch,yaw from nominal, degrees (object axes)")
    plan.add_argument("--eps-deg", type=float, default=5.0, help="Algorithm 1's epsilon, degrees")
    plan.add_argument("--halving", type=float, default=0.5, help="halving factor")
    plan.add_argument("--seed", type=int, default=0)
    plan.add_argument("--grasp-search", action="store_true",
                      help="where G_f and its alternatives have no plan, search grasps along and around the handle")
    plan.add_argument("--json", default=None, help="write the result as JSON here")
    add_evaluate_flags(plan, per_call=True)
    plan.set_defaults(func=_cmd_plan)

    sw = parser.add_command(sub, "sweep",
                            help="Algorithm 1 over many start poses for every epsilon and halving factor")
    sw.add_argument("--object", default=DEFAULT_OBJECT, help=OBJECT_HELP)
    sw.add_argument("--eps-deg", default="1,2.5,5,10", help="comma-separated epsilons, degrees")
    sw.add_argument("--halving", default="0.5,0.6,0.75", help="comma-separated halving factors in (0, 1)")
    sw.add_argument("--poses", type=int, default=1000, help="start poses (half upright, half arbitrary)")
    sw.add_argument("--starts", choices=("drops", "rest", "uniform"), default="drops",
                    help="the arbitrary half: drops (dropped from a random orientation and settled by MuJoCo, "
                         "cached), rest (resting poses of S at random yaws) or uniform (stress test: uniform "
                         "rotations lowered onto the table without settling, poses no table holds)")
    sw.add_argument("--out", required=True, help="output folder (resumable: run again with the same arguments)")
    sw.add_argument("--seed", type=int, default=0, help="seed of the start poses and of the planner")
    sw.add_argument("--chunk", type=int, default=None,
                    help="poses per chunk, a multiple of the device count (default: 256 per CPU device, 16,384 per accelerator)")
    sw.add_argument("--max-steps", type=int, default=6, help="re-grasps per pose before giving up")
    sw.add_argument("--error-model", default="none",
                    help="pose-estimation error the planner sees: none, paper (the paper's Table I) or a JSON "
                         "file: measured errors {\"errors_deg\": [...]} or the output of 'jaxreorient table1 --json'")
    sw.add_argument("--stability", action="store_true", help="also score each first placement by physics")
    sw.add_argument("--distributed", action="store_true",
                    help="jax.distributed across hosts (JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID)")
    add_evaluate_flags(sw)
    sw.set_defaults(func=_cmd_sweep)

    for name in COMMAND_MODULES:
        importlib.import_module(name).add_command(parser, sub)
    return parser


COMMAND_MODULES: tuple[str, ...] = ("experiments.objects", "experiments.bop", "experiments.estimate")
"""Modules that each add their own sub-command: ``add_command(parser, sub)`` builds it with
``parser.add_command(sub, NAME, ...)`` (so negative numbers work there too) and sets ``func``."""


EXIT_CODES = """exit status: 0 the job succeeded; 1 it ran and failed (a failed episode, an empty database,
a result without a single estimate); 2 bad input (a flag, a file), said in one line; 3 a sweep
stopped on purpose (JAXREORIENT_SWEEP_STOP_AFTER), to be resumed."""

# Bounds of the numeric flags, by destination (None: open); floats must also be finite.
# (eps, halving and the physics settings are checked, with their reasons, where they are used.)
_BOUNDS: dict[str, tuple[float | None, float | None, str]] = {
    "size": (64, 4096, "pixels"), "trials": (1, None, ""), "max_steps": (1, None, "re-grasps"),
    "yaw_step_deg": (0.5, 180, "degrees"), "noise_px": (0, None, "8-bit levels"), "seed": (0, None, ""),
    "features": (1, 100_000, "features"), "poses": (1, None, "poses"), "chunk": (1, None, "poses"),
    "condition": (0, None, ""), "scene": (0, None, ""), "obj": (1, None, ""), "nominal_view": (0, None, ""),
    "max_images": (1, None, "images"), "min_inliers": (0, None, "inliers"),
    "every": (1, None, "frames"), "max_frames": (1, None, "frames"), "slip_deg": (0, 90, "degrees"), "handle_step_deg": (0, 180, "degrees"),
}


def _check_numbers(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """ValueError naming the flag of a number that is not finite or out of its bounds."""
    sub = getattr(parser, "_commands", {}).get(args.command)
    for action in (sub._actions if sub is not None else []):
        value = getattr(args, action.dest, None)
        if not action.option_strings or not isinstance(value, (int, float)) or isinstance(value, bool):
            continue
        flag = max(action.option_strings, key=len)
        if isinstance(value, float) and not np.isfinite(value):
            raise ValueError(f"{flag} must be a finite number, got {value}")
        lo, hi, unit = _BOUNDS.get(action.dest, (None, None, ""))
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            span = f"at least {lo:g}" if hi is None else f"between {lo:g} and {hi:g}"
            raise ValueError(f"{flag} must be {span}{f' ({unit})' if unit else ''}, got {value:g}")


def main(argv: list[str] | None = None) -> int:
    """The command line; returns the exit status (:data:`EXIT_CODES`)."""
    if sys.platform.startswith("linux"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    from jaxreorient import enable_compilation_cache

    parser = build_parser()
    args = parser.parse_args(argv)
    # The command as typed, for the JSON records of the experiments (what reproduces them).
    args.command_line = shlex.join(["jaxreorient", *(sys.argv[1:] if argv is None else argv)])
    try:
        _check_numbers(parser, args)
        enable_compilation_cache()
        return int(args.func(args) or 0)
    except CommandFailed as e:  # the job ran and failed: say what, without a traceback
        print(f"jaxreorient {args.command}: failed: {e}", file=sys.stderr)
        return 1
    except ValueError as e:  # bad input found by the library: say what, without a traceback
        print(f"jaxreorient {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file or folder that cannot be read or written
        where = f"{e.filename}: " if e.filename else ""
        print(f"jaxreorient {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except Exception as e:
        import mujoco

        if not isinstance(e, mujoco.FatalError):
            raise
        print(f"jaxreorient {args.command}: error: MuJoCo: {e} (a smaller --size renders?)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

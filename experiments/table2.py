"""``jaxreorient table2``: the paper's Table II (reorientation success) reproduced in simulation.

Case 1: the object stands on its support face at a random yaw; done when within 5 degrees of the
nominal pose. Case 2, as the paper ran it ("an arbitrary position"): each trial drops the object
from a random orientation onto the table and lets the world settle it (the seeded drops of
:mod:`sim.starts`, released in the world and settled by its physics; the same drops for a seed,
cached); done when it stands on its support face (within 5 degrees). Every object is run,
those whose S holds only the support face too (the clothes stand, the watering can). A drop may
come to rest in a pose that is not in S at all (on a face S does not list): the loop still tries
(its estimate snaps to the nearest resting pose of S), and such starts are counted, not left out
(``per_object_detail``: ``start_poses`` by the pose of S the drop rests in, ``"none"`` where it
rests in none, and the successes from each). ``case2_starts="rest"`` is the earlier, easier start:
another resting pose of S at a random yaw (no Case 2 for a one-pose S).

Success is the paper's: the object *ends* within 5 degrees of the goal, judged by the ground truth
(as the experimenters judged the real objects), whatever the loop believed. Beside it, per object:
``done_by_estimate`` (the loop itself ended with "done") and the two ways the two disagree,
``success_not_done`` (at the goal, but the estimate did not recognise it) and ``done_not_success``
(a false "done"), so that the loop's belief can be checked against the truth.
"""

from __future__ import annotations

import zlib

import numpy as np
from tqdm import tqdm

from experiments.common import get_database, warm_up
from experiments.files import cache_dir, write_json
from experiments.machine import cpu_info
from experiments.options import planner_config
from experiments.paper import PAPER_MS_PER_STEP, PAPER_TABLE2
from jaxreorient.loop import EpisodeConfig, Goal, run_episode
from jaxreorient.perception.estimator import PoseEstimator
from sim.arm import PANDA_HOME, default_arm
from sim.execution import SlipModel
from sim.mesh_objects import classify_up
from sim.objects import OBJECT_NAMES
from sim.scene import CameraConfig
from sim.starts import DROP_MAX_TIME_S, drop_starts
from sim.world import SimWorld

__all__ = ["CASE2_STARTS", "format_table2", "run_table2", "summarise_object", "summarise_starts"]

CASE2_STARTS = ("drops", "rest")
"""Case 2's starts: ``drops`` (the paper's arbitrary positions: settled drops) or ``rest`` (another
resting pose of S at a random yaw, the earlier protocol)."""


def _start(spec, case: int, rng: np.random.Generator):
    yaw = float(rng.uniform(-np.pi, np.pi))
    if case == 1:
        # Far enough from nominal that there is work to do.
        yaw = float(np.sign(yaw) * rng.uniform(np.deg2rad(15), np.pi))
        return spec.resting_pose(0, yaw=yaw)
    m = int(rng.integers(1, len(spec.standing_names)))
    return spec.resting_pose(m, yaw=yaw)


def _rest_name(spec, T_world_obj: np.ndarray) -> str:
    """The pose of S the object rests in (its up axis within the spec's tolerance), or ``"none"``."""
    m = classify_up(T_world_obj[:3, :3], spec.standing_axes_obj, spec.standing_tol_rad)
    return spec.standing_names[m] if m >= 0 else "none"


def _angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R_a.T @ R_b) - 1.0) / 2.0, -1.0, 1.0))))


def summarise_starts(names, results) -> dict:
    """Per start class (the pose of S a start rests in, ``"none"``), trials and successes."""
    out: dict[str, dict[str, int]] = {}
    for name, r in zip(names, results):
        d = out.setdefault(name, {"trials": 0, "success": 0})
        d["trials"] += 1
        d["success"] += int(bool(r.success))
    return out


def summarise_object(results) -> dict:
    """Per-object numbers of a list of :class:`jaxreorient.loop.EpisodeResult`: success rate (truth),
    the rate the loop ended "done", the counts where the two disagree, the final outcomes, how
    many executed plans were of each kind (:class:`jaxreorient.loop.PlanKind`), and of the executed
    plans how many touched the table or the object with the arm outside the grasp (``arm_contacts``;
    ``arm_contacts_where``: per "phase: arm geom - what it touched", how many plans) and how many
    grasps missed the handle (``grasps_missed``) and how many ended with the object away from the
    plan's prediction but on the table, imaged again and re-planned (``off_plan``)."""
    results = list(results)
    if not results:
        raise ValueError("summarise_object needs at least one episode result")
    n = len(results)
    ok = np.array([bool(r.success) for r in results])
    done = np.array([bool(r.done_by_estimate) for r in results])
    outcomes: dict[str, int] = {}
    kinds: dict[str, int] = {}
    for r in results:
        outcomes[r.steps[-1].outcome] = outcomes.get(r.steps[-1].outcome, 0) + 1
        for s in r.steps:
            if s.plan is not None:
                kinds[s.plan.get("kind", "?")] = kinds.get(s.plan.get("kind", "?"), 0) + 1
    executed = [s.execution for r in results for s in r.steps if getattr(s, "execution", None) is not None]
    # Where each unexpected contact happened: "phase: arm geom - what it touched" -> executed plans.
    where: dict[str, int] = {}
    for e in executed:
        for key in sorted({f"{c['phase']}: {c['arm_geom']} - {c['with']}" for c in e.get("contacts", ())
                           if not c.get("expected", True)}):
            where[key] = where.get(key, 0) + 1
    return {"success": float(ok.mean()), "done_by_estimate": float(done.mean()),
            "success_not_done": int((ok & ~done).sum()), "done_not_success": int((done & ~ok).sum()),
            "mean_regrasps": float(np.mean([r.num_regrasps for r in results])), "trials": n,
            "final_outcomes": outcomes, "plan_kinds": kinds, "executed_plans": len(executed),
            # Executed plans whose arm touched the table or the object outside the grasp (sim.execution).
            "arm_contacts": sum(bool(e.get("unexpected_contacts")) for e in executed),
            "arm_contacts_where": where,
            "grasps_missed": sum(e.get("failure") == "grasp_missed" for e in executed),
            "off_plan": sum(s.outcome == "off_plan" for r in results for s in r.steps)}


def run_table2(objects=OBJECT_NAMES, trials: int = 50, size: int = 640, yaw_step_deg: float = 10.0,
               max_steps: int = 6, seed: int = 0, json_out: str | None = None, progress: bool = True,
               evaluate: str = "analytic", physics_samples: int = 8, physics_threshold: float = 0.9,
               slip_deg: float = 2.0, rebuild: bool = False, cases=(1, 2), case2_starts: str = "drops",
               command: str | None = None, db_files: dict | None = None, rest_views: bool = True) -> dict:
    """The ``cases`` (1, 2 or both) for ``objects``, ``trials`` episodes each; ``evaluate`` is
    Algorithm 1's Evaluate (``"analytic"`` or ``"physics"`` with ``physics_samples`` rollouts and
    ``physics_threshold``); ``slip_deg`` the std of the hand's slip about the handle (execution,
    and the rollouts'); ``case2_starts``: :data:`CASE2_STARTS` (``drops`` by default, the paper's);
    ``command``: the command line, recorded in the result; ``db_files``: ``{object: database file}``
    read instead of the cached databases (``--db``); ``rest_views``: the databases also hold views
    of the resting poses S leaves out (:func:`experiments.common.get_database`), without which a
    drop that rests outside S is rarely recognised."""
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    cases = tuple(sorted({int(c) for c in cases}))
    if not cases or any(c not in (1, 2) for c in cases):
        raise ValueError(f"cases must be 1, 2 or both, got {cases}")
    if case2_starts not in CASE2_STARTS:
        raise ValueError(f"case 2 starts must be one of {', '.join(CASE2_STARTS)}, got {case2_starts!r}")
    from experiments.objects import object_key, resolve_object

    for o in objects:
        resolve_object(o)  # a built-in, a registered card or a card file; ValueError otherwise
    camera = CameraConfig(width=size, height=size)
    arm = default_arm()
    if not (np.isfinite(slip_deg) and slip_deg >= 0):
        raise ValueError(f"slip_deg must be a finite number >= 0, got {slip_deg!r}")
    slip = SlipModel(rot_std_rad=float(np.deg2rad(slip_deg)))
    planners = {name: planner_config(name, evaluate, physics_samples, physics_threshold, slip_deg=slip_deg)
                for name in objects}  # checks the physics settings before anything renders
    out = {"command": command, "settings": {"trials": trials, "size_px": size, "yaw_step_deg": yaw_step_deg, "max_steps": max_steps,
                        "seed": seed, "evaluate": evaluate, "slip_deg": slip_deg, "cases": list(cases),
                        "case2_starts": case2_starts, "rest_views": bool(rest_views),
                        **({"physics_samples": physics_samples, "physics_threshold": physics_threshold}
                           if evaluate == "physics" else {})}, "machine": cpu_info(), "paper": PAPER_TABLE2}
    for case in (1, 2):
        if case not in cases:
            out[f"case{case}"] = None
            continue
        per_object, est_ms, plan_ms, steps_all, outcomes, detail, first_calls = {}, [], [], [], {}, {}, {}
        for name in objects:
            # Rebuilt once per run when asked (the first case run builds it, the other reuses it).
            db = get_database(name, camera, yaw_step_deg=yaw_step_deg, progress=progress, rest_views=rest_views,
                              rebuild=rebuild and case == cases[0], db_file=(db_files or {}).get(name))
            with SimWorld(resolve_object(name), camera=camera, seed=seed, slip=slip) as world:
                spec = world.spec
                drops = case == 2 and case2_starts == "drops"
                if case == 2 and not drops and len(spec.standing_names) < 2:
                    per_object[name] = None
                    continue
                if drops:
                    T_release, T_settled = drop_starts(world.obj, trials, seed, cache_folder=cache_dir() / "starts",
                                                       cache_key=object_key(world.obj), progress=progress)
                estimator = PoseEstimator(db)
                # The first calls compile: made here, so that the step times below are steady-state.
                first_calls[name] = warm_up(world, estimator, arm, spec, planners[name])
                goal = Goal.NOMINAL if case == 1 else Goal.SUPPORT_FACE
                rng = np.random.default_rng([seed, case, OBJECT_NAMES.index(name) if name in OBJECT_NAMES
                                             else zlib.crc32(name.encode())])
                results, start_names, drift_deg = [], [], []
                for k in tqdm(range(trials), desc=f"case {case} {name}", disable=not progress, leave=False):
                    if drops:  # drop k, released in this world and settled by its physics
                        world.reset(T_release[k])
                        world.settle(max_time=DROP_MAX_TIME_S)
                        drift_deg.append(_angle_deg(world.object_pose()[:3, :3], T_settled[k, :3, :3]))
                    else:
                        world.reset(_start(spec, case, rng))
                        world.settle()
                    start_names.append(_rest_name(spec, world.object_pose()))
                    res = run_episode(world, estimator, arm, spec,
                                      EpisodeConfig(goal=goal, max_steps=max_steps, seed=int(rng.integers(1 << 30)),
                                                    planner=planners[name]),
                                      q_home=PANDA_HOME)
                    results.append(res)
                    for s in res.steps:
                        est_ms.append(s.timings_ms.get("estimate", np.nan))
                        if "plan" in s.timings_ms:
                            plan_ms.append(s.timings_ms["plan"])
                detail[name] = summarise_object(results)
                detail[name]["start_poses"] = summarise_starts(start_names, results)
                if drops:
                    # The world settles drop k where the sampler (and the sweep) says it rests, unless
                    # the object met something the sampler's table has not (the arm at home): counted.
                    detail[name]["drop_world_vs_sampler_max_deg"] = float(max(drift_deg))
                    detail[name]["drops_settled_elsewhere"] = int(sum(d > 1.0 for d in drift_deg))
                per_object[name] = detail[name]["success"]
                outcomes[name] = detail[name]["final_outcomes"]
                steps_all += [r.num_regrasps for r in results]
        rates = [v for v in per_object.values() if v is not None]
        out[f"case{case}"] = {
            "success_rate": float(np.mean(rates)) if rates else None,
            "per_object": per_object,
            "mean_regrasps": float(np.mean(steps_all)) if steps_all else None,
            "ms_per_step_estimation": float(np.nanmedian(est_ms)) if est_ms else None,
            "ms_per_step_planning": float(np.median(plan_ms)) if plan_ms else None,
            "ms_per_step_planning_p90": float(np.percentile(plan_ms, 90)) if plan_ms else None,
            "final_outcomes": outcomes,
            "first_calls_ms": first_calls,
            "per_object_detail": detail,
        }
    if json_out:
        write_json(json_out, out)
    return out


def format_table2(res: dict) -> str:
    """The paper's Table II beside ours (a case not run: n/a), the per-step times, where the loop's
    belief and the truth disagree, and Case 2's starts by the pose of S they rest in."""
    lines = [f"{'object':<14} {'paper case 1':>12} {'ours case 1':>12} {'paper case 2':>13} {'ours case 2':>12}"]
    cases = {c: res.get(c) for c in ("case1", "case2")}

    def pct(v):
        return "n/a" if v is None else f"{100 * v:.0f}%"

    def paper_pct(v):
        return "n/a" if v is None else f"{v:g}%"

    def ours(c, name=None):
        r = cases[c]
        if r is None:
            return None
        return r["success_rate"] if name is None else r["per_object"].get(name)

    names = list(dict.fromkeys(n for r in cases.values() if r is not None for n in r["per_object"]))
    for name in names:
        p1, p2 = PAPER_TABLE2.get(name, (None, None))
        lines.append(f"{name:<14} {paper_pct(p1):>12} {pct(ours('case1', name)):>12} "
                     f"{paper_pct(p2):>13} {pct(ours('case2', name)):>12}")
    p1, p2 = PAPER_TABLE2["average"]
    lines.append(f"{'average':<14} {paper_pct(p1):>12} {pct(ours('case1')):>12} {paper_pct(p2):>13} "
                 f"{pct(ours('case2')):>12}")
    if cases["case2"] is not None:
        how = res.get("settings", {}).get("case2_starts", "rest")
        lines.append("case 2 starts: " + ("settled drops from random orientations (the paper's arbitrary positions)"
                                          if how == "drops" else "another resting pose of S at a random yaw"))
    for c, r in cases.items():
        if r is None:
            continue
        if r["mean_regrasps"] is not None:
            lines.append(f"{c}: mean re-grasps {r['mean_regrasps']:.2f}; per step (median, after a warm-up call): "
                         f"estimation {r['ms_per_step_estimation']:.1f} ms, planning "
                         f"{r['ms_per_step_planning'] or float('nan'):.1f} ms (the paper: about {PAPER_MS_PER_STEP:g} ms "
                         f"for both)")
            first = r.get("first_calls_ms") or {}
            if first:
                lines.append(f"  first calls per object (compiling, not in the medians): estimation "
                             f"{np.median([f['estimate'] for f in first.values()]):.0f} ms, planning "
                             f"{np.median([f['plan'] for f in first.values()]):.0f} ms (median over objects)")
        for name, d in r.get("per_object_detail", {}).items():
            if d["success_not_done"] or d["done_not_success"]:
                lines.append(f"  {name}: loop said done in {100 * d['done_by_estimate']:.0f}%; at the goal but not "
                             f"recognised {d['success_not_done']}, false done {d['done_not_success']}")
            if c == "case2" and d.get("start_poses"):
                starts = ", ".join(f"{k} {v['success']}/{v['trials']}" for k, v in d["start_poses"].items())
                lines.append(f"  {name} starts (successes/trials by the pose it rests in): {starts}")
    return "\n".join(lines)

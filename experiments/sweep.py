"""``jaxreorient sweep``: Algorithm 1 over many start poses for every (eps, halving) setting.

For one object, ``poses`` start poses are drawn from the seed (:func:`start_poses`: half upright
and turned about the table normal only, the paper's Case 1; half arbitrary of the kind
``--starts`` names: ``drops`` (the default), the object dropped from a random orientation and
settled by MuJoCo, cached per (object, seed, count) under the cache folder; ``rest``, resting poses
of S at random yaws; or ``uniform``, uniform rotations lowered onto the table without settling, a
stress test of poses no table holds) and every pose is evaluated by
:func:`jaxreorient.evaluation.evaluate_poses`'s chunked, sharded evaluator under every (eps,
halving) pair. All settings share one compiled program: eps and halving are
traced and one static level count covers them all.

Output in ``DIR``:

* ``manifest.json``: the sweep's parameters (``starts`` among them). A sweep started again in the
  same ``DIR`` with the same arguments continues where it stopped; different arguments (another
  ``--starts`` too) are refused, naming what differs.
* ``chunks/``: one ``.npz`` per finished (setting, block of poses), written atomically (temporary
  name, then ``os.replace``) as it finishes, so a killed sweep loses at most the block in flight.
  A block is the smallest whole number of compiled chunks (``--chunk`` poses each) holding at
  least 64 poses, so that small chunks (fast on a CPU) do not make one file per pose.
* ``results.csv``: one row per setting x pose; ``summary.csv``: one row per setting (also
  printed); ``success_vs_eps.png`` and ``steps_vs_eps.png``: one line per halving factor.

``JAXREORIENT_SWEEP_STOP_AFTER=N`` stops a run after it has written N block files (a stand-in for
a kill, for tests). Across hosts (``--distributed``), every process computes its round-robin share
of the blocks into a shared ``DIR`` and process 0 writes the tables and plots.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import zipfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["FORMAT_VERSION", "STOP_AFTER_ENV", "RESULT_COLUMNS", "SUMMARY_COLUMNS", "SweepStopped", "start_poses",
           "arbitrary_starts", "run_sweep", "read_results", "summarize", "format_summary", "plot_sweep"]

FORMAT_VERSION = 3
"""2: the ``evaluate`` column (Algorithm 1's Evaluate, analytic or physics) and its manifest entry;
3: the ``starts`` column and manifest entry (the arbitrary starts' kind: drops, rest or uniform)."""
STOP_AFTER_ENV = "JAXREORIENT_SWEEP_STOP_AFTER"
MIN_BLOCK_POSES = 64
"""A block file holds at least this many poses (whole chunks), unless the sweep has fewer."""
_MANIFEST_KIND = "jaxreorient-sweep"

RESULT_COLUMNS = ("object", "evaluate", "starts", "eps_deg", "halving", "pose_id", "start", "roll_deg", "pitch_deg", "yaw_deg", "found",
                  "axis", "angle_deg", "level", "steps", "success", "outcome", "final_err_deg", "failure_code",
                  "reasons")
SUMMARY_COLUMNS = ("object", "evaluate", "starts", "eps_deg", "halving", "poses", "success_rate", "success_rate_upright",
                   "success_rate_arbitrary", "first_plan_rate", "mean_steps_success", "no_plan_rate",
                   "step_limit_rate", "top_reason")


class SweepStopped(RuntimeError):
    """The run stopped early on purpose (``JAXREORIENT_SWEEP_STOP_AFTER``); start it again to resume."""


# ------------------------------------------------------------------------------------------------
# Start poses
# ------------------------------------------------------------------------------------------------


def arbitrary_starts(obj, n: int, seed: int, starts: str = "drops", xy=None, progress: bool = False) -> np.ndarray:
    """(n, 4, 4) arbitrary start poses of ``obj`` (anything :func:`experiments.objects.resolve_object`
    takes) of kind ``starts`` (:data:`sim.starts.START_KINDS`: ``drops`` settled by MuJoCo, ``rest``
    resting poses of S at random yaws, ``uniform`` the stress test), box centres above ``xy``
    (default: the nominal's); settled drops are cached under ``cache_dir()/starts``. The one
    sampler of the experiments' arbitrary starts (sweep, Table II's Case 2, the benchmarks)."""
    from experiments.files import cache_dir
    from experiments.objects import object_key, resolve_object
    from sim.starts import start_poses as sim_start_poses

    obj = resolve_object(obj)
    return sim_start_poses(obj, n, seed, starts, xy=xy, cache_folder=cache_dir() / "starts",
                           cache_key=object_key(obj), progress=progress)


def start_poses(obj, n: int, seed: int, starts: str = "drops",
                progress: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` start poses of the object (a name, card or :class:`sim.objects.SimObject`), from ``seed``:
    about half upright and turned about the table normal only (the paper's Case 1), the others
    arbitrary of kind ``starts`` (:func:`arbitrary_starts`).

    Returns:
      ``rpy_deg`` (n, 3) roll, pitch, yaw from nominal (object axes, degrees); ``upright`` (n,)
      bool, True for yaw-only starts; ``T_world_obj`` (n, 4, 4) resting on the table.
    """
    from experiments.objects import resolve_object
    from sim.objects import pose_from_nominal
    from sim.starts import START_KINDS, rpy_from_nominal_deg

    if starts not in START_KINDS:
        raise ValueError(f"--starts must be one of {', '.join(START_KINDS)}, got {starts!r}")
    obj = resolve_object(obj)
    spec = obj.spec
    rng = np.random.default_rng(seed)
    upright = rng.random(n) < 0.5
    yaw = rng.uniform(-180.0, 180.0, n)
    T = np.zeros((n, 4, 4))
    rpy = np.zeros((n, 3))
    rpy[upright, 2] = yaw[upright]
    for i in np.flatnonzero(upright):
        T[i] = pose_from_nominal(spec, rpy[i])
    arbitrary = np.flatnonzero(~upright)
    if arbitrary.size:
        T[arbitrary] = arbitrary_starts(obj, arbitrary.size, seed, starts, progress=progress)
        rpy[arbitrary] = rpy_from_nominal_deg(spec, T[arbitrary])
    return rpy, upright, T


# ------------------------------------------------------------------------------------------------
# Files: manifest and blocks (no pickles; written atomically)
# ------------------------------------------------------------------------------------------------


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _block_path(out: Path, config_index: int, block_index: int) -> Path:
    return out / "chunks" / f"config{config_index:03d}-block{block_index:06d}.npz"


def _write_block(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    buf = io.BytesIO()
    np.savez(buf, meta=np.array(json.dumps(meta, sort_keys=True)), **arrays)
    _atomic_write_bytes(path, buf.getvalue())


def _read_block(path: Path, meta_expected: dict[str, Any]):
    from jaxreorient.evaluation import PoseEvaluation

    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:  # our handle: closed on a bad zip too
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in z.files if k != "meta"}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:  # truncated or foreign file
        raise ValueError(f"unreadable block file {path} ({type(exc).__name__}: {exc}); delete it to recompute "
                         f"that block") from None
    if meta != meta_expected:
        raise ValueError(f"block file {path} belongs to another sweep ({meta} != {meta_expected}); delete it")
    return PoseEvaluation.from_arrays(arrays)


def _check_manifest(out: Path, manifest: dict[str, Any], write: bool) -> None:
    path = out / "manifest.json"
    if path.exists():
        try:
            old = json.loads(path.read_bytes().decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path} is not a sweep manifest (not JSON: {exc}); use another --out") from None
        if not isinstance(old, dict) or old.get("kind") != _MANIFEST_KIND:
            raise ValueError(f"{path} is not a jaxreorient sweep manifest; use another --out")
        if old != manifest:
            diffs = [f"{k}: {old.get(k)!r} there, {manifest.get(k)!r} now" for k in sorted(set(old) | set(manifest))
                     if old.get(k) != manifest.get(k)]
            raise ValueError(f"{out} holds a sweep with other arguments ({'; '.join(diffs)}); resume it with the same "
                             f"arguments, or use another --out")
    elif write:
        out.mkdir(parents=True, exist_ok=True)
        _atomic_write_bytes(path, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())


# ------------------------------------------------------------------------------------------------
# The sweep
# ------------------------------------------------------------------------------------------------


def _error_model(spec_text: str | None):
    """``--error-model``: ``none``; ``paper`` (fitted to the paper's Table I,
    :func:`experiments.paper.paper_error_model`); or a JSON file, either measured errors
    ``{"errors_deg": [...]}`` (:meth:`jaxreorient.ErrorModel.from_json`) or the Table I result of
    ``jaxreorient table1 --json`` (:func:`experiments.table1.error_model_from_table1_json`, bbox)."""
    if spec_text in (None, "", "none"):
        return None
    if spec_text == "paper":
        from experiments.paper import paper_error_model

        return paper_error_model()
    path = Path(spec_text)
    if not path.is_file():
        raise ValueError(f"--error-model must be 'none', 'paper' or a JSON file, got {spec_text!r}")
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable JSON file ({exc})") from None
    if isinstance(d, dict) and "methods" in d and "errors_deg" not in d:
        from experiments.table1 import error_model_from_table1_json

        return error_model_from_table1_json(path)
    if not isinstance(d, dict) or "errors_deg" not in d:
        found = f"keys {sorted(d)}" if isinstance(d, dict) else f"a JSON {type(d).__name__}"
        raise ValueError(f"{path}: --error-model expects a JSON object with 'errors_deg' (measured errors) or a "
                         f"Table I result of 'jaxreorient table1 --json' ('methods'); found {found}")
    from jaxreorient.evaluation import ErrorModel

    return ErrorModel.from_json(path)


def run_sweep(object_name: str, eps_deg: list[float], halving: list[float], poses: int, out: str | os.PathLike,
              seed: int = 0, chunk: int | None = None, max_steps: int = 6, error_model: str | None = None,
              stability: bool = False, progress: bool = True, stop_after: int | None = None,
              evaluate: str = "analytic", physics_samples: int = 8,
              physics_threshold: float = 0.9, starts: str = "drops") -> list[dict[str, Any]]:
    """Run (or resume) a sweep into ``out``; returns the summary rows (process 0; others: []).
    ``evaluate``: Algorithm 1's Evaluate, ``"analytic"`` or ``"physics"`` (``physics_samples``
    rollouts per feasible candidate, ``physics_threshold`` to pass). ``starts``: the kind of the
    arbitrary half of the start poses (:func:`start_poses`): ``"drops"`` (settled by MuJoCo),
    ``"rest"`` (poses of S at random yaws) or ``"uniform"`` (the stress test: unsettled rotations).

    Raises:
      ValueError: bad arguments, or ``out`` holds a sweep with other arguments.
      SweepStopped: ``stop_after`` block files were written (``JAXREORIENT_SWEEP_STOP_AFTER``).
    """
    import jax
    from tqdm import tqdm

    from jaxreorient.evaluation import (
        PoseEvaluation,
        StabilityCheck,
        default_chunk_size,
        evaluate_chunks,
        levels_covering,
        sweep_config,
    )
    from experiments.options import planner_config
    from sim.arm import PANDA_HOME, default_arm
    from experiments.objects import object_key, resolve_object

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; give a folder for the sweep")
    obj = resolve_object(object_name)  # a built-in, a registered card or a card file; ValueError otherwise
    eps_deg, halving = [float(e) for e in eps_deg], [float(h) for h in halving]
    if not eps_deg or not all(np.isfinite(e) and e > 0 for e in eps_deg) or len(set(eps_deg)) != len(eps_deg):
        raise ValueError(f"--eps-deg must be distinct positive degrees, got {eps_deg}")
    if not halving or not all(0 < h < 1 for h in halving) or len(set(halving)) != len(halving):
        raise ValueError(f"--halving must be distinct factors in (0, 1), got {halving}")
    from sim.starts import START_KINDS

    if starts not in START_KINDS:
        raise ValueError(f"--starts must be one of {', '.join(START_KINDS)}, got {starts!r}")
    if int(poses) < 1 or int(max_steps) < 1:
        raise ValueError(f"--poses and --max-steps must be >= 1, got {poses}, {max_steps}")
    n_dev = jax.local_device_count()
    chunk = int(chunk) if chunk is not None else default_chunk_size()
    if chunk < 1 or chunk % n_dev:
        raise ValueError(f"--chunk must be a positive multiple of the {n_dev} local devices, got {chunk}")
    if stop_after is None and os.environ.get(STOP_AFTER_ENV):
        stop_after = int(os.environ[STOP_AFTER_ENV])
    errors = _error_model(error_model)
    base = planner_config(object_name, evaluate, physics_samples, physics_threshold)
    settings = [(e, h) for e in eps_deg for h in halving]
    static_levels = levels_covering([np.deg2rad(e) for e in eps_deg], halving)
    n_chunks = -(-int(poses) // chunk)
    chunks_per_block = -(-MIN_BLOCK_POSES // chunk)
    n_blocks = -(-n_chunks // chunks_per_block)
    manifest = {
        "format_version": FORMAT_VERSION, "kind": _MANIFEST_KIND, "object": object_name,
        **({"object_key": object_key(obj)} if obj.card is not None else {}), "eps_deg": eps_deg,
        "halving": halving, "poses": int(poses), "seed": int(seed), "chunk": chunk, "max_steps": int(max_steps),
        "error_model": None if errors is None else dataclasses.asdict(errors), "stability": bool(stability),
        "evaluate": evaluate, "starts": starts, **({"physics_samples": int(physics_samples), "physics_threshold": float(physics_threshold)}
                                 if evaluate == "physics" else {}),
        "static_levels": static_levels, "dtype": "float64" if jax.config.jax_enable_x64 else "float32",
        "block_poses": chunks_per_block * chunk,
    }
    pid, nproc = jax.process_index(), jax.process_count()
    # The manifest is checked (and on a fresh DIR written) before anything is computed or compiled.
    _check_manifest(out, manifest, write=(pid == 0))
    if nproc > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("jaxreorient-sweep-manifest")
        _check_manifest(out, manifest, write=False)
    (out / "chunks").mkdir(parents=True, exist_ok=True)

    spec = obj.spec
    rpy_deg, upright, T_world_obj = start_poses(obj, int(poses), int(seed), starts, progress=progress)
    arm = default_arm()
    key = jax.random.key(int(seed))
    check = None
    if stability:
        from sim.stability_model import STABILITY_BODY, stability_mjcf

        check = StabilityCheck(model_xml=stability_mjcf(obj), body=STABILITY_BODY)

    def meta(ci: int, b: int) -> dict[str, Any]:
        return {"format_version": FORMAT_VERSION, "config_index": ci, "block_index": b,
                "eps_deg": settings[ci][0], "halving": settings[ci][1]}

    def block_chunks(b: int) -> list[int]:
        return list(range(b * chunks_per_block, min((b + 1) * chunks_per_block, n_chunks)))

    all_blocks = [(ci, b) for ci in range(len(settings)) for b in range(n_blocks)]
    done = {(ci, b) for ci, b in all_blocks if _block_path(out, ci, b).exists()}
    mine = [cb for g, cb in enumerate(all_blocks) if g % nproc == pid and cb not in done]
    written = 0
    with tqdm(total=len(settings) * n_chunks, initial=sum(len(block_chunks(b)) for _, b in done),
              desc=f"sweep {object_name}", unit="chunk", disable=not progress) as bar:
        for ci, (e, h) in enumerate(settings):
            blocks = [b for c, b in mine if c == ci]
            if not blocks:
                continue
            config = sweep_config(base, np.deg2rad(e), h, static_levels)
            todo = [k for b in blocks for k in block_chunks(b)]
            results = evaluate_chunks(arm, spec, T_world_obj, config, key, chunks=todo, max_steps=int(max_steps),
                                      chunk_size=chunk, error_model=errors, q_start=PANDA_HOME, stability=check)
            for b in blocks:
                parts = []
                for _ in block_chunks(b):
                    parts.append(next(results)[1])
                    bar.update(1)
                _write_block(_block_path(out, ci, b), PoseEvaluation.concatenate(parts).arrays(), meta(ci, b))
                written += 1
                if stop_after is not None and written >= stop_after:
                    raise SweepStopped(f"stopped after {written} block files ({STOP_AFTER_ENV}={stop_after}); "
                                       f"run the same command again to resume")
    if nproc > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("jaxreorient-sweep-done")
    if pid != 0:
        return []

    # Rows stream from the block files into the table, so memory stays bounded by one block.
    def rows():
        for ci, (e, h) in enumerate(settings):
            for b in range(n_blocks):
                res = _read_block(_block_path(out, ci, b), meta(ci, b))
                yield from _result_rows(object_name, evaluate, starts, e, h, res, rpy_deg, upright, stability)

    summary = summarize(_write_csv(out / "results.csv", RESULT_COLUMNS + (("stable_fraction",) if stability else ()),
                                   rows()))
    _write_csv(out / "summary.csv", SUMMARY_COLUMNS, summary)
    plot_sweep(summary, out)
    return summary


# ------------------------------------------------------------------------------------------------
# Tables and plots
# ------------------------------------------------------------------------------------------------


def _result_rows(object_name, evaluate, starts, eps, halving, res, rpy_deg, upright,
                 stability) -> list[dict[str, str]]:
    from jaxreorient.algorithm1 import AXES

    rows = []
    reasons, outcomes = res.reasons(), res.outcome_names()
    for j, i in enumerate(res.pose_id):
        row = {
            "object": object_name, "evaluate": evaluate, "starts": starts, "eps_deg": f"{eps:g}", "halving": f"{halving:g}",
            "pose_id": str(int(i)),
            "start": "upright" if upright[i] else "arbitrary",
            "roll_deg": f"{rpy_deg[i, 0]:.3f}", "pitch_deg": f"{rpy_deg[i, 1]:.3f}", "yaw_deg": f"{rpy_deg[i, 2]:.3f}",
            "found": str(int(res.found[j])), "axis": AXES[int(res.axis[j])] if res.found[j] else "",
            "angle_deg": f"{np.degrees(res.angle_rad[j]):.4f}", "level": str(int(res.level[j])),
            "steps": str(int(res.steps[j])), "success": str(int(res.success[j])), "outcome": outcomes[j],
            "final_err_deg": f"{np.degrees(res.final_err_rad[j]):.4f}", "failure_code": str(int(res.failure[j])),
            "reasons": reasons[j],
        }
        if stability:
            row["stable_fraction"] = f"{res.stable_fraction[j]:.4f}"
        rows.append(row)
    return rows


def _write_csv(path: Path, columns, rows: Iterable[dict[str, str]]) -> Iterator[dict[str, str]]:
    """Write ``rows`` as CSV to ``path`` atomically, streaming; returns an iterator over the rows
    written (replayed from the file, for :func:`summarize`)."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return _iter_csv(path)


def _iter_csv(path: Path) -> Iterator[dict[str, str]]:
    with open(path, newline="") as f:
        yield from csv.DictReader(f)


def read_results(path: str | os.PathLike) -> list[dict[str, str]]:
    """The rows of a ``results.csv``."""
    return list(_iter_csv(Path(path)))


def summarize(rows: Iterable[dict[str, str]]) -> list[dict[str, str]]:
    """One row per (object, eps, halving) of ``results.csv`` rows, in first-seen order (one pass,
    counters only)."""
    groups: dict[tuple[str, str, str], dict[str, Any]] = {}
    for r in rows:
        g = groups.setdefault((r["object"], r.get("evaluate", "analytic"), r.get("starts", "uniform"), r["eps_deg"],
                               r["halving"]), {
            "n": 0, "ok": 0, "n_up": 0, "ok_up": 0, "found": 0, "steps_ok": 0, "no_plan": 0, "step_limit": 0,
            "reasons": {}})
        ok, up = r["success"] == "1", r["start"] == "upright"
        g["n"] += 1
        g["ok"] += ok
        g["n_up"] += up
        g["ok_up"] += ok and up
        g["found"] += r["found"] == "1"
        g["steps_ok"] += int(r["steps"]) if ok else 0
        g["no_plan"] += r["outcome"] == "no_plan"
        g["step_limit"] += r["outcome"] == "step_limit"
        for name in filter(None, r["reasons"].split("|")):
            g["reasons"][name] = g["reasons"].get(name, 0) + 1

    def rate(k: int, n: int) -> str:
        return f"{k / n:.4f}" if n else ""

    out = []
    for (obj, evaluate, starts, eps, h), g in groups.items():
        n, n_arb = g["n"], g["n"] - g["n_up"]
        reasons = g["reasons"]
        out.append({
            "object": obj, "evaluate": evaluate, "starts": starts, "eps_deg": eps, "halving": h, "poses": str(n), "success_rate": rate(g["ok"], n),
            "success_rate_upright": rate(g["ok_up"], g["n_up"]),
            "success_rate_arbitrary": rate(g["ok"] - g["ok_up"], n_arb), "first_plan_rate": rate(g["found"], n),
            "mean_steps_success": f"{g['steps_ok'] / g['ok']:.3f}" if g["ok"] else "",
            "no_plan_rate": rate(g["no_plan"], n), "step_limit_rate": rate(g["step_limit"], n),
            "top_reason": max(sorted(reasons), key=reasons.get) if reasons else "",
        })
    return out


def format_summary(summary: list[dict[str, str]]) -> str:
    """The summary as an aligned text table."""
    cols = SUMMARY_COLUMNS
    widths = [max(len(c), *(len(r[c]) for r in summary)) for c in cols]
    lines = ["  ".join(c.rjust(w) for c, w in zip(cols, widths))]
    lines += ["  ".join(r[c].rjust(w) for c, w in zip(cols, widths)) for r in summary]
    return "\n".join(lines)


def plot_sweep(summary: list[dict[str, str]], out: str | os.PathLike) -> list[Path]:
    """``success_vs_eps.png`` and ``steps_vs_eps.png`` in ``out``: one panel per object, one line per
    halving factor. Uses matplotlib's object API (Agg canvas), so it leaves pyplot's state alone."""
    from matplotlib.figure import Figure

    out = Path(out)
    objects = list(dict.fromkeys(r["object"] for r in summary))
    paths = []
    for fname, col, ylabel, scale in (("success_vs_eps.png", "success_rate", "success rate (%)", 100.0),
                                      ("steps_vs_eps.png", "mean_steps_success", "mean re-grasps (successful)", 1.0)):
        fig = Figure(figsize=(4.5 * len(objects), 3.6), layout="constrained")
        axes = fig.subplots(1, len(objects), squeeze=False)[0]
        for ax, obj in zip(axes, objects):
            rows = [r for r in summary if r["object"] == obj]
            for h in dict.fromkeys(r["halving"] for r in rows):
                pts = sorted((float(r["eps_deg"]), scale * float(r[col])) for r in rows if r["halving"] == h and r[col])
                if pts:
                    ax.plot(*zip(*pts), marker="o", label=f"halving {h}")
            ax.set_title(obj)
            ax.set_xlabel("epsilon (deg)")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        path = out / fname
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.png")
        fig.savefig(tmp, dpi=110)
        os.replace(tmp, path)
        paths.append(path)
    return paths

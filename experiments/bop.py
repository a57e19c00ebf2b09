"""``jaxreorient build-db --views FILE`` / ``--bop DATASET`` and ``jaxreorient eval-bop``: databases
from photos with known poses or from a BOP dataset, and pose estimation on a BOP split written as
BOP's results CSV with the BOP toolkit's errors and recalls (:mod:`jaxreorient.datasets`)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from experiments.errors import CommandFailed
from experiments.files import check_output_file, write_json, write_text

__all__ = ["add_command", "bop_object_name", "build_bop_database", "build_views_database", "eval_bop", "parse_ids"]


def parse_ids(text: str | None, flag: str) -> list[int] | None:
    """``"0-9,12"`` -> [0, ..., 9, 12]; None -> None; ValueError naming ``flag``."""
    if text is None:
        return None
    out: list[int] = []
    try:
        for part in text.split(","):
            a, _, b = part.strip().partition("-")
            lo, hi = int(a), int(b) if b else int(a)
            if lo < 0 or hi < lo:
                raise ValueError
            out.extend(range(lo, hi + 1))
    except ValueError:
        raise ValueError(f"{flag} expects ids and ranges such as 0-9,12 (non-negative, ascending), got {text!r}") from None
    return out


def bop_object_name(dataset: str | Path, obj_id: int) -> str:
    """The name a BOP object's database carries: ``<dataset folder>_obj_<id>``."""
    return f"{Path(dataset).resolve().name}_obj_{int(obj_id):06d}"


def _methods(backproject: str) -> tuple[str, ...]:
    return tuple(m.strip() for m in backproject.split(","))


def _save(dbs: dict, out: Path, what: str, t0: float) -> int:
    """Write the database (several methods: ``<stem>-<method><suffix>`` each) and say so."""
    empty = []
    for m, db in dbs.items():
        path = out if len(dbs) == 1 else out.with_name(f"{out.stem}-{m}{out.suffix}")
        written = db.save(path)
        print(f"{what}: {len(db.T_cam_obj_views)} views, {len(db)} features back-projected ({m}) in "
              f"{time.perf_counter() - t0:.1f} s -> {written}")
        if len(db) == 0:
            empty.append(m)
    if empty:
        raise CommandFailed(f"no feature was back-projected with {', '.join(empty)}: the database is empty (textured "
                            f"objects and masks that cover them give features)")
    return 0


def build_views_database(views_file: str, out: str, backproject: str = "bbox", features: int = 1000,
                         nominal_view: int | None = None, progress: bool = True) -> int:
    """``build-db --views FILE``: a database from photos with known poses."""
    from experiments.objects import resolve_object
    from jaxreorient.datasets import model_frame, read_views_file
    from jaxreorient.datasets.build import build_from_entries
    from jaxreorient.datasets.views import check_entries
    from jaxreorient.perception.features import OrbConfig

    out_path = check_output_file(out, "--out")
    vs = read_views_file(views_file)
    t0 = time.perf_counter()
    if vs.model_path is not None:
        model = model_frame(vs.model_path, vs.model_path.stem, unit_m=vs.model_unit_m)
        spec = model.spec
    else:
        model, spec = None, resolve_object(vs.object_name).spec
    methods = _methods(backproject)
    check_entries(vs.entries, need_depth="depth" in methods)
    passes = 2 if "triangulate" in methods else 1
    nominal = vs.nominal_view if nominal_view is None else nominal_view
    with tqdm(total=passes * len(vs.entries), desc=f"database {spec.name}", disable=not progress, unit="view") as bar:
        dbs = build_from_entries(vs.entries, spec, model=model, methods=methods, nominal_view=nominal,
                                 orb=OrbConfig(num_features=features), progress=bar.update,
                                 params={"source": "views", "views_file": Path(views_file).name})
    return _save(dbs, out_path, spec.name, t0)


def build_bop_database(dataset: str, scene: int, obj_id: int, out: str, split: str = "train", images: str | None = None,
                       backproject: str = "bbox", features: int = 1000, nominal_view: int = 0,
                       progress: bool = True) -> int:
    """``build-db --bop DATASET --scene S --obj ID``: a database from a BOP scene's images."""
    from jaxreorient.datasets import bop_images, load_bop_model, model_frame
    from jaxreorient.datasets.build import build_from_entries
    from jaxreorient.datasets.views import check_entries
    from jaxreorient.perception.features import OrbConfig

    out_path = check_output_file(out, "--out")
    model = load_bop_model(dataset, obj_id)
    imgs = bop_images(dataset, split, scene, obj_id, parse_ids(images, "--images"))
    t0 = time.perf_counter()
    frame = model_frame(model.path, bop_object_name(dataset, obj_id), unit_m=1e-3)
    methods = _methods(backproject)
    check_entries([i.entry for i in imgs], need_depth="depth" in methods)
    passes = 2 if "triangulate" in methods else 1
    with tqdm(total=passes * len(imgs), desc=f"database {frame.spec.name}", disable=not progress, unit="view") as bar:
        dbs = build_from_entries([i.entry for i in imgs], frame.spec, model=frame, methods=methods,
                                 nominal_view=nominal_view, orb=OrbConfig(num_features=features), progress=bar.update,
                                 params={"source": "bop", "bop": {"dataset": Path(dataset).resolve().name,
                                                                  "split": split, "scene_id": int(scene),
                                                                  "obj_id": int(obj_id),
                                                                  "im_ids": [i.im_id for i in imgs]}})
    return _save(dbs, out_path, frame.spec.name, t0)


def _load_model_points_mm(path: Path) -> np.ndarray:
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # noqa: BLE001 -- trimesh raises many kinds on a bad file
        raise ValueError(f"{path}: cannot read the model ({type(e).__name__}: {e})") from None
    pts = np.asarray(mesh.vertices, np.float64)
    if pts.ndim != 2 or len(pts) == 0:
        raise ValueError(f"{path}: the model has no vertices")
    return pts


def eval_bop(dataset: str, obj_id: int, db_file: str, out: str, split: str = "test", scenes: str | None = None,
             max_images: int | None = None, json_out: str | None = None, progress: bool = True,
             min_inliers: int = 20) -> dict:
    """``eval-bop``: estimate the object's pose in each selected image of ``split``, write BOP's
    results CSV (model frame, mm), print the errors and BOP's recalls. Returns the summary.

    An image whose pose has fewer than ``min_inliers`` RANSAC inliers (or puts the object behind
    the camera) gets no row and is reported as "no pose": a guess from a handful of matches is
    more often wrong than right, and a wrong pose in the CSV is worse than none."""
    from jaxreorient.datasets import (
        bop_images,
        bop_results_csv,
        load_bop_model,
        mspd,
        mssd,
        symmetry_transforms,
    )
    from jaxreorient.datasets.bop import bop_scene_ids
    from jaxreorient.datasets.metrics import (
        BOP19_MSPD_THRESHOLDS_PX,
        BOP19_MSSD_THRESHOLDS,
        average_recall,
        rotation_error_deg,
        translation_error,
    )
    from jaxreorient.datasets.views import read_rgb
    from jaxreorient.perception.database import Database
    from jaxreorient.perception.estimator import PoseEstimator

    out_path = check_output_file(out, "--out")
    json_path = check_output_file(json_out, "--json")
    if max_images is not None and max_images < 1:
        raise ValueError(f"--max-images must be at least 1, got {max_images}")
    model = load_bop_model(dataset, obj_id)
    db = Database.load(db_file)
    bop = db.params.get("bop")
    if bop is not None and int(bop.get("obj_id", obj_id)) != int(obj_id):
        raise ValueError(f"{db_file}: the database is for BOP object {bop['obj_id']}, not {obj_id}")
    if bop is None and "T_obj_model" not in db.params:
        raise ValueError(f"{db_file}: the database was not built from a model's frame (build it with "
                         f"'jaxreorient build-db --bop' or a views file with a \"model\"), so its poses cannot be "
                         f"given in the dataset's model frame")
    chosen = parse_ids(scenes, "--scenes")
    scene_ids = chosen or bop_scene_ids(dataset, split)
    if not scene_ids:
        raise ValueError(f"{Path(dataset) / split}: no scenes")
    images = []
    for s in scene_ids:
        try:
            images += bop_images(dataset, split, s, obj_id)
        except ValueError as e:
            # Without --scenes, a scene that does not show the object is not part of the job.
            if chosen or "no image of object" not in str(e):
                raise
        if max_images is not None and len(images) >= max_images:
            break
    if not images:
        raise ValueError(f"{Path(dataset) / split}: no scene shows object {obj_id} (scene_gt.json)")
    images = images[:max_images] if max_images is not None else images
    pts_mm = _load_model_points_mm(model.eval_path)
    syms = symmetry_transforms(model.info)
    diameter_mm = float(model.info["diameter"])
    T_obj_model = db.T_obj_model
    est = PoseEstimator(db)
    if images:  # the first estimate compiles (seconds): made once here, so the times below are steady-state
        t0 = time.perf_counter()
        est.estimate(read_rgb(images[0].entry.image, images[0].entry.source), images[0].entry.K)
        warm_s = time.perf_counter() - t0
    rows, per_image, no_pose = [], [], []
    t_all = time.perf_counter()
    for im in tqdm(images, desc=f"eval-bop obj {obj_id}", disable=not progress, unit="image"):
        e = im.entry
        t0 = time.perf_counter()
        rgb = read_rgb(e.image, e.source)
        r = est.estimate(rgb, e.K)
        T_cam_model = r.T_cam_obj @ T_obj_model
        ok = r.ok and T_cam_model[2, 3] > 0 and r.num_inliers >= min_inliers
        dt = time.perf_counter() - t0
        rec = {"scene_id": im.scene_id, "im_id": im.im_id, "ok": bool(ok), "inliers": r.num_inliers, "time_s": dt}
        if not ok:
            rec["status"] = (r.status.name if not r.ok else "BEHIND_CAMERA" if T_cam_model[2, 3] <= 0
                             else f"FEWER_THAN_{min_inliers}_INLIERS")
            no_pose.append(rec)
        else:
            R, t_mm = T_cam_model[:3, :3], 1000.0 * T_cam_model[:3, 3]
            rows.append((im.scene_id, im.im_id, obj_id, float(r.num_inliers), R, t_mm, dt))
            R_gt, t_gt_mm = e.T_cam_frame[:3, :3], 1000.0 * e.T_cam_frame[:3, 3]
            rec.update(re_deg=rotation_error_deg(R, R_gt), te_mm=translation_error(t_mm, t_gt_mm),
                       mssd_mm=mssd(R, t_mm, R_gt, t_gt_mm, pts_mm, syms),
                       mspd_px=mspd(R, t_mm, R_gt, t_gt_mm, e.K, pts_mm, syms), width_px=rgb.shape[1])
        per_image.append(rec)
    wall = time.perf_counter() - t_all
    write_text(out_path, bop_results_csv(rows))
    n = len(per_image)
    mssd_rel = [p.get("mssd_mm", np.inf) / diameter_mm for p in per_image]
    mspd_rel = [p.get("mspd_px", np.inf) * 640.0 / p.get("width_px", 640) for p in per_image]
    found = [p for p in per_image if p["ok"]]
    summary = {
        "dataset": str(Path(dataset).resolve().name), "split": split, "obj_id": int(obj_id), "images": n,
        "poses": len(found), "no_pose": len(no_pose),
        "median_re_deg": float(np.median([p["re_deg"] for p in found])) if found else None,
        "median_te_mm": float(np.median([p["te_mm"] for p in found])) if found else None,
        "ar_mssd": average_recall(mssd_rel, BOP19_MSSD_THRESHOLDS),
        "ar_mspd": average_recall(mspd_rel, BOP19_MSPD_THRESHOLDS_PX),
        "images_per_s": n / wall if wall > 0 else None, "wall_s": wall, "first_call_s": warm_s, "results_csv": str(out_path),
        "per_image": per_image,
    }
    for p in no_pose:
        print(f"scene {p['scene_id']} image {p['im_id']}: no pose ({p['status']}, {p['inliers']} inliers)")
    print(f"{n} images, {len(found)} poses, {len(no_pose)} no pose; median rotation error "
          + (f"{summary['median_re_deg']:.2f} deg, translation {summary['median_te_mm']:.1f} mm" if found else "n/a")
          + f"; AR_MSSD {summary['ar_mssd']:.3f}, AR_MSPD {summary['ar_mspd']:.3f} (BOP19 thresholds; "
          f"{summary['images_per_s']:.1f} images/s)")
    print(f"wrote {out_path}")
    if json_path:
        print(f"wrote {write_json(json_path, summary, indent=1)}")
    return summary


def _cmd_eval_bop(args) -> int:
    s = eval_bop(args.dataset, args.obj, args.db, args.out, split=args.split, scenes=args.scenes,
                 max_images=args.max_images, json_out=args.json, min_inliers=args.min_inliers)
    if s["poses"] == 0:
        raise CommandFailed(f"no pose was found in any of the {s['images']} images (the results CSV has no rows)")
    return 0


def add_command(parser, sub) -> None:
    ev = parser.add_command(sub, "eval-bop", help="estimate the object's pose in a BOP split; BOP results CSV and recalls")
    ev.add_argument("dataset", help="the BOP dataset's folder (with models/ and the split's folder)")
    ev.add_argument("--obj", type=int, required=True, help="the object id")
    ev.add_argument("--db", required=True, help="database file (jaxreorient build-db --bop ...)")
    ev.add_argument("--out", required=True, help="results CSV (scene_id,im_id,obj_id,score,R,t,time; mm)")
    ev.add_argument("--split", default="test", help="split folder (default test)")
    ev.add_argument("--scenes", default=None, help="scene ids, e.g. 1,2 or 1-5 (default: all)")
    ev.add_argument("--max-images", type=int, default=None, help="at most this many images")
    ev.add_argument("--min-inliers", type=int, default=20,
                    help="a pose with fewer RANSAC inliers is reported as no pose (no row), not written")
    ev.add_argument("--json", default=None, help="write the summary and per-image errors as JSON here")
    ev.set_defaults(func=_cmd_eval_bop)

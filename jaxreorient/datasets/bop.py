"""BOP datasets (https://bop.felk.cvut.cz, ``docs/datasets_format.md`` of the BOP toolkit) in, and
BOP's results CSV out.

Layout read (``DATASET`` is the dataset's folder)::

    DATASET/models/models_info.json, obj_{obj_id:06d}.ply      (millimetres)
    DATASET/models_eval/...                                    (used for the metrics when present)
    DATASET/{split}/{scene_id:06d}/scene_gt.json               {im_id: [{obj_id, cam_R_m2c, cam_t_m2c}, ...]}
                                   scene_camera.json           {im_id: {cam_K, depth_scale}}
                                   rgb/ or gray/{im_id:06d}.png|.jpg|.tif
                                   depth/{im_id:06d}.png       (depth_scale mm per unit)
                                   mask_visib/{im_id:06d}_{gt_index:06d}.png   (optional)

Poses and models are in millimetres in the files and in metres here.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxreorient.datasets.views import ViewEntry, check_pose, parse_K

__all__ = [
    "BOP_RESULTS_HEADER",
    "BopImage",
    "BopModel",
    "bop_images",
    "bop_results_csv",
    "bop_scene_ids",
    "image_file",
    "load_bop_model",
    "read_bop_results",
]

BOP_RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
_IMAGE_DIRS = ("rgb", "gray")
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


@dataclasses.dataclass(frozen=True)
class BopModel:
    """One object of a BOP dataset."""

    obj_id: int
    path: Path
    """The model's PLY (millimetres)."""
    eval_path: Path
    """The model used for the metrics (``models_eval/`` when present, else ``path``)."""
    info: dict
    """Its entry of ``models_info.json`` (``diameter`` in mm, optional symmetries)."""

    @property
    def diameter_m(self) -> float:
        return float(self.info["diameter"]) * 1e-3


@dataclasses.dataclass(frozen=True)
class BopImage:
    """One image of a BOP scene with the ground truth of one object in it."""

    scene_id: int
    im_id: int
    entry: ViewEntry
    """The image, K, ground-truth ``T_cam_model`` (metres; identity when the image has no
    ground truth for the object), its visible mask and depth when present."""
    has_gt: bool
    """Whether scene_gt.json holds the object in this image (first instance)."""


def _load_json(path: Path, what: str):
    if not path.is_file():
        raise ValueError(f"{path}: no such file ({what})")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a JSON file ({e})") from None


def load_bop_model(dataset: str | os.PathLike, obj_id: int) -> BopModel:
    """The object ``obj_id`` of the dataset (its PLY and models_info entry), or ValueError naming the file."""
    root = Path(dataset)
    if not root.is_dir():
        raise ValueError(f"{root}: no such BOP dataset folder")
    info_path = root / "models" / "models_info.json"
    infos = _load_json(info_path, "the models' diameters and symmetries")
    info = infos.get(str(int(obj_id))) if isinstance(infos, dict) else None
    if not isinstance(info, dict) or "diameter" not in info:
        ids = sorted(int(k) for k in infos) if isinstance(infos, dict) else []
        raise ValueError(f"{info_path}: no object {obj_id} with a diameter (objects: {ids})")
    ply = root / "models" / f"obj_{int(obj_id):06d}.ply"
    if not ply.is_file():
        raise ValueError(f"{ply}: no such file (the model of object {obj_id})")
    ply_eval = root / "models_eval" / ply.name
    return BopModel(obj_id=int(obj_id), path=ply, eval_path=ply_eval if ply_eval.is_file() else ply, info=info)


def bop_scene_ids(dataset: str | os.PathLike, split: str) -> list[int]:
    """The scene ids of a split (folders with a scene_gt.json or scene_camera.json)."""
    folder = Path(dataset) / split
    if not folder.is_dir():
        raise ValueError(f"{folder}: no such split folder in the BOP dataset")
    return sorted(int(p.name) for p in folder.iterdir()
                  if p.is_dir() and p.name.isdigit() and (p / "scene_camera.json").is_file())


def image_file(scene_dir: Path, im_id: int) -> Path | None:
    """The scene's image ``im_id`` in rgb/ or gray/, whatever its extension; None if there is none."""
    for d in _IMAGE_DIRS:
        for ext in _IMAGE_EXTS:
            p = scene_dir / d / f"{im_id:06d}{ext}"
            if p.is_file():
                return p
    return None


def bop_images(dataset: str | os.PathLike, split: str, scene_id: int, obj_id: int,
               im_ids: Sequence[int] | None = None, require_gt: bool = True) -> list[BopImage]:
    """The images of one scene, each with K, the ground truth of ``obj_id`` (its first instance),
    its visible mask (``mask_visib/``) and depth when the dataset has them.

    Args:
      im_ids: the images to take (default: every image of scene_camera.json, or, with
        ``require_gt``, every image whose scene_gt.json lists the object).
      require_gt: an image without the object in scene_gt.json is an error if named in ``im_ids``
        and skipped otherwise; False keeps it (``has_gt`` False; for estimation only).

    Raises:
      ValueError: one line naming the file and the entry: a missing file, K not finite, a pose
        that is not rigid, an image id that the scene does not have; or no image at all.
    """
    scene_dir = Path(dataset) / split / f"{int(scene_id):06d}"
    if not scene_dir.is_dir():
        raise ValueError(f"{scene_dir}: no such scene folder (scene {scene_id} of split {split!r})")
    cam_path = scene_dir / "scene_camera.json"
    cams = _load_json(cam_path, "per image cam_K and depth_scale")
    gt_path = scene_dir / "scene_gt.json"
    gts = _load_json(gt_path, "per image ground-truth poses") if (require_gt or gt_path.is_file()) else {}
    if not isinstance(cams, dict) or not isinstance(gts, dict):
        raise ValueError(f"{scene_dir}: scene_camera.json and scene_gt.json must map image ids to entries")
    if im_ids is None:
        ids = sorted(int(k) for k in cams)
        if require_gt:
            ids = [i for i in ids if any(isinstance(g, dict) and g.get("obj_id") == obj_id for g in gts.get(str(i), []))]
    else:
        ids = [int(i) for i in im_ids]
    out = []
    for im_id in ids:
        key = str(im_id)
        if key not in cams:
            raise ValueError(f"{cam_path}: no image {im_id} (scene {scene_id})")
        cam = cams[key]
        where = f"{cam_path}: image {im_id}"
        if not isinstance(cam, dict) or "cam_K" not in cam:
            raise ValueError(f"{where}: missing cam_K")
        K = parse_K(cam["cam_K"], where)
        insts = [j for j, g in enumerate(gts.get(key, [])) if isinstance(g, dict) and g.get("obj_id") == obj_id]
        if not insts and require_gt:
            raise ValueError(f"{gt_path}: image {im_id} has no ground truth of object {obj_id}")
        T = np.eye(4)
        mask = None
        if insts:
            j = insts[0]
            g = gts[key][j]
            gwhere = f"{gt_path}: image {im_id}, entry {j}"
            for k in ("cam_R_m2c", "cam_t_m2c"):
                if k not in g:
                    raise ValueError(f"{gwhere}: missing {k}")
            try:
                R = np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3)
                t = np.asarray(g["cam_t_m2c"], np.float64).reshape(3) * 1e-3
            except (TypeError, ValueError):
                raise ValueError(f"{gwhere}: cam_R_m2c must be 9 numbers and cam_t_m2c 3 (mm)") from None
            T[:3, :3], T[:3, 3] = R, t
            T = check_pose(T, gwhere)
            m = scene_dir / "mask_visib" / f"{im_id:06d}_{j:06d}.png"
            mask = m if m.is_file() else None
        img = image_file(scene_dir, im_id)
        if img is None:
            raise ValueError(f"{scene_dir}: image {im_id} is missing (no rgb/ or gray/{im_id:06d}.png, .jpg or .tif)")
        depth = scene_dir / "depth" / f"{im_id:06d}.png"
        depth = depth if depth.is_file() else None
        unit = None
        if depth is not None:
            scale = cam.get("depth_scale", 1.0)
            if not (isinstance(scale, (int, float)) and np.isfinite(scale) and scale > 0):
                raise ValueError(f"{where}: depth_scale must be a positive number of mm per unit, got {scale!r}")
            unit = float(scale) * 1e-3
        out.append(BopImage(scene_id=int(scene_id), im_id=im_id, has_gt=bool(insts), entry=ViewEntry(
            index=im_id, image=img, K=K, T_cam_frame=T, mask=mask, depth=depth, depth_unit_m=unit,
            source=f"{scene_dir}: image {im_id}", im_id=im_id)))
    if not out:
        raise ValueError(f"{scene_dir}: no image of object {obj_id} selected (scene_gt.json lists it in none of "
                         f"the chosen images)")
    return out


# ---- results --------------------------------------------------------------------------------------
def bop_results_csv(rows) -> str:
    """BOP's results CSV: ``rows`` of ``(scene_id, im_id, obj_id, score, R (3, 3), t_mm (3,), time_s)``,
    R row-major as 9 space-separated numbers, t in millimetres, in the dataset's model frame."""
    lines = [BOP_RESULTS_HEADER]
    for scene_id, im_id, obj_id, score, R, t_mm, time_s in rows:
        R = np.asarray(R, np.float64).reshape(9)
        t = np.asarray(t_mm, np.float64).reshape(3)
        lines.append(f"{int(scene_id)},{int(im_id)},{int(obj_id)},{float(score):.6g},"
                     f"{' '.join(f'{v:.9g}' for v in R)},{' '.join(f'{v:.6f}' for v in t)},{float(time_s):.6f}")
    return "\n".join(lines) + "\n"


def read_bop_results(path: str | os.PathLike) -> list[dict]:
    """A BOP results CSV as dicts ``{scene_id, im_id, obj_id, score, R (3, 3), t_mm (3,), time}``,
    or ValueError naming the file and line."""
    path = Path(path)
    text = path.read_text().splitlines()
    if not text or text[0].strip() != BOP_RESULTS_HEADER:
        raise ValueError(f"{path}: not a BOP results CSV (the first line must be {BOP_RESULTS_HEADER!r})")
    out = []
    for n, line in enumerate(text[1:], start=2):
        if not line.strip():
            continue
        parts = line.split(",")
        try:
            if len(parts) != 7:
                raise ValueError(f"{len(parts)} fields")
            R = np.array([float(v) for v in parts[4].split()]).reshape(3, 3)
            t = np.array([float(v) for v in parts[5].split()]).reshape(3)
            out.append({"scene_id": int(parts[0]), "im_id": int(parts[1]), "obj_id": int(parts[2]),
                        "score": float(parts[3]), "R": R, "t_mm": t, "time": float(parts[6])})
        except ValueError as e:
            raise ValueError(f"{path}: line {n} is not a BOP result ({e})") from None
    return out

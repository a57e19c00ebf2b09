"""Rendered views of a simulated object written in the BOP layout (for tests and benchmarks of the
BOP path: ``jaxreorient build-db --bop``, ``jaxreorient eval-bop``).

The model is the object's triangles written as an ASCII PLY in millimetres, in a *model frame*
that is not the object frame (centred on the box and turned, as BOP models are centred), so the
round trip through the derived object frame is exercised.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from sim.objects import SimObject
from sim.scene import CameraConfig
from sim.world import SimWorld

__all__ = ["T_MODEL_OBJ_TURN", "write_bop_dataset"]

T_MODEL_OBJ_TURN = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
"""The rotation of the written model frame relative to the object frame (axes cycled)."""


def _write_ply(path: Path, triangles_mm: np.ndarray) -> None:
    verts = triangles_mm.reshape(-1, 3)
    n = len(triangles_mm)
    lines = ["ply", "format ascii 1.0", f"element vertex {len(verts)}", "property float x", "property float y",
             "property float z", f"element face {n}", "property list uchar int vertex_indices", "end_header"]
    lines += [f"{x:.5f} {y:.5f} {z:.5f}" for x, y, z in verts]
    lines += [f"3 {3 * i} {3 * i + 1} {3 * i + 2}" for i in range(n)]
    path.write_text("\n".join(lines) + "\n")


def write_bop_dataset(root: str | os.PathLike, obj: SimObject, splits: dict[str, Iterable[np.ndarray]], *,
                      camera: CameraConfig = CameraConfig(width=640, height=480), obj_id: int = 1,
                      scene_id: int = 1, depth_scale_mm: float = 0.1, masks: bool = True, seed: int = 0) -> np.ndarray:
    """Render ``obj`` at each ``T_world_obj`` (4, 4) of each split (``{"train": poses, "test": poses}``)
    into ``root`` in the BOP layout (rgb/, depth/, mask_visib/ when ``masks``, scene_gt.json,
    scene_camera.json, models/ in mm). Returns ``T_model_obj`` (4, 4, metres), the written model
    frame's pose in the object frame's terms (``p_model = T_model_obj @ p_obj``)."""
    root = Path(root)
    tri_obj = np.asarray(obj.triangles_obj(), np.float64)
    T_model_obj = np.eye(4)
    T_model_obj[:3, :3] = T_MODEL_OBJ_TURN
    T_model_obj[:3, 3] = -T_MODEL_OBJ_TURN @ (0.5 * obj.spec.bbox_size)
    tri_model = tri_obj @ T_model_obj[:3, :3].T + T_model_obj[:3, 3]
    models = root / "models"
    models.mkdir(parents=True, exist_ok=True)
    _write_ply(models / f"obj_{obj_id:06d}.ply", 1000.0 * tri_model)
    pts = 1000.0 * tri_model.reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    diameter = float(np.linalg.norm(hi - lo))  # the box diagonal bounds the true diameter closely enough here
    info = {str(obj_id): {"diameter": diameter, "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
                          "size_x": hi[0] - lo[0], "size_y": hi[1] - lo[1], "size_z": hi[2] - lo[2]}}
    (models / "models_info.json").write_text(json.dumps(info, indent=1))
    T_obj_model = np.linalg.inv(T_model_obj)
    rng = np.random.default_rng(seed)
    with SimWorld(obj, camera=camera, seed=seed) as world:
        for split, poses in splits.items():
            scene = root / split / f"{scene_id:06d}"
            for d in ("rgb", "depth") + (("mask_visib",) if masks else ()):
                (scene / d).mkdir(parents=True, exist_ok=True)
            gt, cams = {}, {}
            for im_id, T_world_obj in enumerate(poses):
                world.set_object_pose(T_world_obj)
                frame = world.render(depth=True, segmentation=True)
                T_cam_model = np.linalg.inv(frame.T_world_cam) @ T_world_obj @ T_obj_model
                rgb = np.clip(frame.rgb + rng.normal(0.0, 2.0, frame.rgb.shape), 0, 255).astype(np.uint8)
                cv2.imwrite(str(scene / "rgb" / f"{im_id:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                depth = np.round(np.nan_to_num(frame.depth) * 1000.0 / depth_scale_mm)
                cv2.imwrite(str(scene / "depth" / f"{im_id:06d}.png"), np.clip(depth, 0, 65535).astype(np.uint16))
                if masks:
                    cv2.imwrite(str(scene / "mask_visib" / f"{im_id:06d}_000000.png"),
                                frame.object_mask.astype(np.uint8) * 255)
                gt[str(im_id)] = [{"cam_R_m2c": T_cam_model[:3, :3].reshape(-1).tolist(),
                                   "cam_t_m2c": (1000.0 * T_cam_model[:3, 3]).tolist(), "obj_id": obj_id}]
                cams[str(im_id)] = {"cam_K": frame.K.reshape(-1).tolist(), "depth_scale": depth_scale_mm}
            (scene / "scene_gt.json").write_text(json.dumps(gt))
            (scene / "scene_camera.json").write_text(json.dumps(cams))
    return T_model_obj

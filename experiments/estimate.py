"""``jaxreorient estimate``: the object's pose in a photo (or in each frame of a video) from a
database file, printed with the (roll, pitch, yaw) from nominal, and the picture written with the
estimated box and object axes drawn."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from experiments.errors import CommandFailed
from experiments.files import check_output_file, write_image

__all__ = ["estimate_image", "estimate_video", "add_command"]


def _K(text: str) -> np.ndarray:
    from jaxreorient.datasets import parse_K

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--K expects fx,fy,cx,cy (pixels), got {text!r}") from None
    if len(vals) != 4:
        raise ValueError(f"--K expects 4 numbers fx,fy,cx,cy (pixels), got {text!r}")
    return parse_K(vals, "--K")


def _describe(db, r, label: str) -> tuple[str, np.ndarray | None]:
    """One line for an estimate, and (roll, pitch, yaw) from nominal in degrees (None: no pose)."""
    from jaxreorient.geometry import matrix_to_rpy

    if not r.ok:
        return f"{label}: no pose ({r.status.name}; {r.num_matches} matches, {r.num_inliers} inliers)", None
    rpy = np.degrees(np.asarray(matrix_to_rpy(db.R_cam_nominal.T @ r.R)))
    t = r.T_cam_obj[:3, 3]
    line = (f"{label}: (roll, pitch, yaw) from nominal = ({rpy[0]:.1f}, {rpy[1]:.1f}, {rpy[2]:.1f}) deg; object at "
            f"({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) m in the camera frame; {r.num_inliers} inliers of "
            f"{r.num_matches} matches; {r.timings_ms['total']:.0f} ms")
    return line, rpy


def _draw(db, rgb, K, r):
    import cv2

    from jaxreorient.viz import draw_box_and_axes

    if r.ok:
        return draw_box_and_axes(rgb, K, r.T_cam_obj, db.spec.bbox_size)
    out = np.ascontiguousarray(rgb.copy())
    cv2.putText(out, "no pose", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (255, 0, 0), 2, cv2.LINE_AA)
    return out


def estimate_image(db_file: str, image: str, K_text: str, out: str | None = None) -> dict:
    """Estimate the pose in one photo; prints it and writes the drawn picture. Returns a summary."""
    from experiments.common import load_database_file
    from jaxreorient.datasets.views import read_rgb
    from jaxreorient.perception.estimator import PoseEstimator

    K = _K(K_text)
    img = Path(image)
    if not img.is_file():
        raise ValueError(f"--image {img}: no such file")
    out_path = check_output_file(out or f"{img.stem}-pose.png", "--out")
    db = load_database_file(db_file)
    rgb = read_rgb(img, f"--image {img}")
    r = PoseEstimator(db).estimate(rgb, K)
    line, rpy = _describe(db, r, str(img))
    print(line)
    if r.ok:
        T = r.T_cam_obj
        print("T_cam_obj (object frame, metres):\n" + np.array2string(T, precision=5, suppress_small=True))
        if "T_obj_model" in db.params:
            print("T_cam_model (the dataset's model frame, metres):\n"
                  + np.array2string(T @ db.T_obj_model, precision=5, suppress_small=True))
    print(f"wrote {write_image(out_path, _draw(db, rgb, K, r))}")
    if not r.ok:
        raise CommandFailed(f"no pose in {img} ({r.status.name}): the object's texture was not matched")
    return {"ok": r.ok, "rpy_deg": None if rpy is None else rpy.tolist(), "T_cam_obj": r.T_cam_obj.tolist()}


def estimate_video(db_file: str, video: str, K_text: str, out: str | None = None, every: int = 1,
                   max_frames: int | None = None) -> dict:
    """Estimate the pose frame by frame (every ``every``-th); prints a line per frame and writes the
    drawn frames as a video (``.mp4``, written beside and renamed into place)."""
    import cv2
    from tqdm import tqdm

    from experiments.common import load_database_file
    from jaxreorient.datasets.recorded import RecordedWorld
    from jaxreorient.perception.estimator import PoseEstimator

    K = _K(K_text)
    src = Path(video)
    out_path = check_output_file(out or f"{src.stem}-pose.mp4", "--out")
    db = load_database_file(db_file)
    world = RecordedWorld(K, video=src, every=every)
    est = PoseEstimator(db)
    fps = cv2.VideoCapture(str(src)).get(cv2.CAP_PROP_FPS) or 30.0
    tmp = out_path.with_name(f".{out_path.stem}.tmp-{os.getpid()}{out_path.suffix or '.mp4'}")
    writer, found, n = None, 0, 0
    try:
        with tqdm(desc=f"estimate {src.name}", unit="frame", total=max_frames) as bar:
            while max_frames is None or n < max_frames:
                try:
                    frame = world.render()
                except StopIteration:
                    break
                r = est.estimate(frame.rgb, K)
                line, _ = _describe(db, r, f"frame {world.index}")
                tqdm.write(line)
                drawn = _draw(db, frame.rgb, K, r)
                if writer is None:
                    H, W = drawn.shape[:2]
                    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps / max(1, every), (W, H))
                writer.write(cv2.cvtColor(drawn, cv2.COLOR_RGB2BGR))
                found += int(r.ok)
                n += 1
                bar.update(1)
        if writer is not None:
            writer.release()
            writer = None
            os.replace(tmp, out_path)
    finally:
        if writer is not None:
            writer.release()
        tmp.unlink(missing_ok=True)
    if n == 0:
        raise ValueError(f"--video {src}: no frame could be read")
    print(f"{n} frames, a pose in {found}; wrote {out_path}")
    if found == 0:
        raise CommandFailed(f"no pose in any of the {n} frames of {src}")
    return {"frames": n, "poses": found}


def _cmd_estimate(args) -> int:
    if (args.image is None) == (args.video is None):
        raise ValueError("give --image IMG or --video FILE, one of them")
    if args.image is not None:
        estimate_image(args.db, args.image, args.K, args.out)
    else:
        estimate_video(args.db, args.video, args.K, args.out, every=args.every, max_frames=args.max_frames)
    return 0


def add_command(parser, sub) -> None:
    es = parser.add_command(sub, "estimate",
                            help="the object's pose in a photo or a video, from a database file, drawn on the picture")
    es.add_argument("--db", required=True, help="database file (jaxreorient build-db)")
    es.add_argument("--image", default=None, help="a photo of the object")
    es.add_argument("--video", default=None, help="or a video, estimated frame by frame (OpenCV VideoCapture)")
    es.add_argument("--K", required=True, help="the camera's intrinsics fx,fy,cx,cy in pixels")
    es.add_argument("--out", default=None,
                    help="the picture (or video) with the estimated box and axes drawn (default: <name>-pose.png/.mp4)")
    es.add_argument("--every", type=int, default=1, help="with --video: every N-th frame")
    es.add_argument("--max-frames", type=int, default=None, help="with --video: at most this many frames")
    es.set_defaults(func=_cmd_estimate)

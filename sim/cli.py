"""The ``jaxreorient`` command line: experiments that join the library to the simulated world."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

__all__ = ["main"]


def _cmd_demo(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from jaxreorient.viz import draw_box_and_axes
    from sim import CameraConfig, SimWorld

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with SimWorld(args.object, camera=CameraConfig(width=args.size, height=args.size)) as world:
        if args.seed is not None:
            world.reset(seed=args.seed)
        frame = world.render()
        T_cam_obj = np.linalg.inv(frame.T_world_cam) @ world.object_pose()
        annotated = draw_box_and_axes(frame.rgb, frame.K, T_cam_obj, world.spec.bbox_size)
        scene_png = out / "scene.png"
        cv2.imwrite(str(scene_png), cv2.cvtColor(np.hstack([frame.rgb, annotated]), cv2.COLOR_RGB2BGR))
        summary = {
            "object": world.spec.name,
            "image": str(scene_png),
            "size_px": [args.size, args.size],
            "K": frame.K.tolist(),
            "T_world_cam": frame.T_world_cam.tolist(),
            "T_world_obj": world.object_pose().tolist(),
            "object_pixels": int(frame.object_mask.sum()),
            "seconds": round(time.perf_counter() - t0, 3),
        }
    (out / "scene.json").write_text(json.dumps(summary, indent=2))
    print(f"rendered the default scene with the {summary['object']} ({args.size}x{args.size}) in {summary['seconds']} s")
    print(f"  wrote {scene_png} (left: camera image; right: true bounding box and object frame)")
    print(f"  wrote {out / 'scene.json'} (camera intrinsics and poses)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from sim.objects import DEFAULT_OBJECT, OBJECT_NAMES

    parser = argparse.ArgumentParser(prog="jaxreorient", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run the main job on the default object and write its pictures")
    demo.add_argument("--object", default=DEFAULT_OBJECT, choices=OBJECT_NAMES)
    demo.add_argument("--out", default="out/demo", help="output folder")
    demo.add_argument("--size", type=int, default=1024, help="image size in pixels (square)")
    demo.add_argument("--seed", type=int, default=None, help="start from a random resting pose drawn from this seed")
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    if sys.platform.startswith("linux"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    from jaxreorient._jax_setup import enable_compilation_cache

    enable_compilation_cache()
    args = build_parser().parse_args(argv)
    if getattr(args, "size", 1) <= 0:
        raise SystemExit(f"jaxreorient: --size must be positive, got {args.size}")
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())

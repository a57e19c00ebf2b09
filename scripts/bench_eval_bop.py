"""``jaxreorient eval-bop`` throughput on a rendered BOP-format set (issue 16's goal: 200 images at
640 x 480, at least 10 images per second on a 2-core CPU).

Renders the object into a BOP layout (train: every resting pose every ``--yaw-step-deg``; test:
``--images`` random resting poses and headings), builds the database with ``build-db --bop`` and
runs ``eval-bop`` on the test split; writes the eval summary (images/s, errors, recalls) with the
commands and the machine to ``--json``.

    PYTHONPATH=. python scripts/bench_eval_bop.py --json docs/results/bop_eval_640x480.json

The machine's load average is recorded: on shared cores the rate is a lower bound.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--object", default="juice_box")
    p.add_argument("--images", type=int, default=200)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--yaw-step-deg", type=float, default=10.0)
    p.add_argument("--backproject", default="mesh")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--folder", default=None, help="write the set here (default: a temporary folder)")
    p.add_argument("--json", default=None)
    args = p.parse_args()

    from experiments.bop import eval_bop
    from experiments.cli import main as cli
    from experiments.files import write_json
    from experiments.machine import machine_info
    from sim import CameraConfig
    from sim.bop_export import write_bop_dataset
    from sim.objects import make_object

    obj = make_object(args.object)
    spec = obj.spec
    rng = np.random.default_rng(args.seed)
    M = len(spec.standing_names)
    train = [spec.resting_pose(m, yaw=np.deg2rad(y)) for m in range(M) for y in np.arange(0, 360, args.yaw_step_deg)]
    test = [spec.resting_pose(int(rng.integers(M)), yaw=float(rng.uniform(0, 2 * np.pi))) for _ in range(args.images)]
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.folder or tmp) / f"{args.object}_bop"
        t0 = time.perf_counter()
        write_bop_dataset(root, obj, {"train": train, "test": test},
                          camera=CameraConfig(width=args.width, height=args.height), seed=args.seed)
        t_render = time.perf_counter() - t0
        db = root / "db.npz"
        build = ["build-db", "--bop", str(root), "--scene", "1", "--obj", "1", "--out", str(db),
                 "--backproject", args.backproject]
        t0 = time.perf_counter()
        if cli(build) != 0:
            return 1
        t_build = time.perf_counter() - t0
        summary = eval_bop(str(root), 1, str(db), str(root / "results.csv"))
    out = {"summary": {k: v for k, v in summary.items() if k not in ("per_image", "results_csv")},
           "per_image_time_s": [p_["time_s"] for p_ in summary["per_image"]],
           "settings": vars(args), "render_s": t_render, "build_s": t_build,
           "commands": {"this": "python " + " ".join(sys.argv),
                        "build": "jaxreorient " + " ".join(build[:2] + ["DATASET"] + build[3:8] + ["db.npz"] + build[9:]),
                        "eval": "jaxreorient eval-bop DATASET --obj 1 --db db.npz --out results.csv"},
           "machine": machine_info(),
           "load_average_1_5_15min": {"start": load_start, "end": os.getloadavg()}}
    print(f"eval-bop: {summary['images']} images at {args.width}x{args.height}, {summary['images_per_s']:.1f} "
          f"images/s (render {t_render:.0f} s, database {t_build:.0f} s)")
    if args.json:
        print(f"wrote {write_json(args.json, out, indent=1)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

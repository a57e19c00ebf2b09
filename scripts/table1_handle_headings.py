"""Table I with the handle views (``--handle-step-deg 5``) taken at headings other than the default
30 degrees apart (``sim.views.HANDLE_YAW_STEP_DEG``): P4 and P5 turn the object 30 degrees of heading,
so with headings 45 degrees apart the nearest handle view is 15 degrees of heading away, the harder
case for the bounding-box back-projection (docs/results/table1_handle_views.md).

    PYTHONPATH=. python scripts/table1_handle_headings.py OUT.json [--objects watering_can] [--heading-step-deg 45]
"""

from __future__ import annotations

import argparse
import functools
import os
import sys


def main() -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("json")
    p.add_argument("--objects", default="watering_can")
    p.add_argument("--heading-step-deg", type=float, default=45.0)
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--size", type=int, default=1024)
    args = p.parse_args()

    from experiments import table1
    from sim.views import database_view_poses

    table1.database_view_poses = functools.partial(database_view_poses, handle_yaw_step_deg=args.heading_step_deg)
    res = table1.run_table1(objects=args.objects.split(","), trials=args.trials, size=args.size, yaw_step_deg=5.0,
                            methods=("bbox", "depth", "triangulate", "mesh"), handle_step_deg=5.0, json_out=args.json,
                            command="PYTHONPATH=. python " + " ".join(sys.argv))
    print(table1.format_table1(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

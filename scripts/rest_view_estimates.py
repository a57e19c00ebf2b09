"""How often the estimator finds an object dropped onto the table, with a database of S's views only
and with the views of the resting poses S leaves out (``get_database(rest_views=...)``).

    python scripts/rest_view_estimates.py --objects chair,clothes_stand,watering_can --drops 10 [--json OUT]

Each drop (``sim.starts.drop_starts``, seed 0: table2's Case 2 starts) is released in the world and
settled by its physics, rendered at 640 px, and estimated with both databases (640 px, 10-degree
yaw steps, bbox back-projection); per drop the geodesic error in degrees, or None when no pose is
found.
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    import numpy as np

    from experiments.common import get_database
    from experiments.files import write_json
    from experiments.machine import machine_info
    from experiments.objects import resolve_object
    from jaxreorient.geometry import geodesic_angle
    from jaxreorient.perception.estimator import PoseEstimator
    from sim.scene import CameraConfig
    from sim.starts import drop_starts
    from sim.world import SimWorld

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", default="chair,clothes_stand,watering_can")
    ap.add_argument("--drops", type=int, default=10)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.drops < 1:
        ap.error("--drops must be >= 1")
    cam = CameraConfig(width=640, height=640)
    out = {"command": " ".join(["python", "scripts/rest_view_estimates.py", *sys.argv[1:]]), "machine": machine_info(),
           "objects": {}}
    for name in args.objects.split(","):
        obj = resolve_object(name)
        T_release, _ = drop_starts(obj, args.drops, 0)
        estimators = {key: PoseEstimator(get_database(name, cam, yaw_step_deg=10.0, rest_views=key == "rest_views"))
                      for key in ("s_views", "rest_views")}
        errors = {key: [] for key in estimators}
        with SimWorld(obj, camera=cam) as world:
            for T0 in T_release:
                T = world.reset(T0)  # released and settled by the world's physics
                frame = world.render(depth=False, segmentation=False)
                for key, estimator in estimators.items():
                    r = estimator.estimate(frame.rgb, frame.K)
                    T_est = frame.T_world_cam @ np.asarray(r.T_cam_obj)
                    errors[key].append(round(float(np.degrees(geodesic_angle(T_est[:3, :3], T[:3, :3]))), 2)
                                       if r.ok else None)
        out["objects"][name] = {key: {"views": len(estimators[key].database.T_cam_obj_views), "errors_deg": errors[key]}
                                for key in estimators}
        for key in estimators:
            print(name, key, out["objects"][name][key]["views"], "views;", errors[key], flush=True)
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

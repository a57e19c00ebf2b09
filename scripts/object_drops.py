"""How often the derived standing set S agrees with MuJoCo: random drops of an object, counted by
the pose of S they come to rest in (``sim.mesh_objects.drop_poses``).

Each drop releases the object from a uniformly random orientation, its lowest collision point 1 to
5 cm above the table, in the scene's physics (``sim.scene``'s solver options); a drop agrees when
the object comes to rest with one of S's up axes within the spec's tolerance (5 degrees).

    python scripts/object_drops.py --objects hope_butter,hope_orange_juice,hope_popcorn --drops 200 \
        --json docs/results/object_drops.json

Objects are built-in names, registered card names or card paths. The CPU model is recorded.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    from experiments.files import write_json
    from experiments.objects import resolve_object
    from sim.mesh_objects import drop_poses

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", required=True, help="comma-separated objects")
    p.add_argument("--drops", type=int, default=200, help="random drops per object")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    try:
        from experiments.machine import machine_info

        machine = machine_info()
    except Exception:  # noqa: BLE001 - the record is optional
        import platform

        machine = {"cpu": platform.processor() or platform.machine()}
    out = {"machine": machine, "objects": {}}
    for name in args.objects.split(","):
        obj = resolve_object(name)
        t0 = time.perf_counter()
        res = drop_poses(obj, args.drops, seed=args.seed)
        res["seconds"] = round(time.perf_counter() - t0, 2)
        out["objects"][name] = res
        counts = ", ".join(f"{k} {v}" for k, v in res["per_pose"].items())
        print(f"{name}: {100 * res['in_S']:.1f}% of {res['drops']} drops rest in a pose of S ({counts}); "
              f"{res['seconds']:.1f} s")
    if args.json:
        print(f"wrote {write_json(args.json, out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

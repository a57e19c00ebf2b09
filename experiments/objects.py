"""Objects on the command line: one resolver for every command, and ``jaxreorient object``.

An object argument is a built-in name (:data:`sim.objects.OBJECT_NAMES`), the name of a card
registered in the user objects folder (:func:`objects_dir`: ``$JAXREORIENT_OBJECTS``, else
``cache_dir() / "objects"``), or the path of a card file (``.json``). ``jaxreorient object add
SOURCE --name NAME`` derives a card from an MJCF or mesh file (:func:`jaxreorient.objects.derive_card`,
resting poses confirmed by drops in MuJoCo) and registers it; ``object list`` lists the objects;
``object show NAME`` writes a picture of the object in each resting pose with its frame, box and G_f.
"""

from __future__ import annotations

import functools
import os
import time
from pathlib import Path

import numpy as np

__all__ = ["OBJECTS_ENV", "objects_dir", "resolve_object", "object_key", "registered_objects", "add_object",
           "show_object", "add_command", "OBJECT_HELP"]

OBJECTS_ENV = "JAXREORIENT_OBJECTS"
"""Environment variable naming the user objects folder."""
OBJECT_HELP = "a built-in object, the name of a registered object card (jaxreorient object add) or a card file"


def objects_dir(folder: str | os.PathLike | None = None) -> Path:
    """The user objects folder: ``folder``, else ``$JAXREORIENT_OBJECTS``, else ``cache_dir()/objects``."""
    if folder is not None:
        return Path(folder)
    if os.environ.get(OBJECTS_ENV):
        return Path(os.environ[OBJECTS_ENV])
    from experiments.files import cache_dir

    return cache_dir() / "objects"


def registered_objects(folder: str | os.PathLike | None = None) -> dict[str, Path]:
    """Registered card names and their files in the objects folder."""
    d = objects_dir(folder)
    return {p.stem: p for p in sorted(d.glob("*.json"))} if d.is_dir() else {}


@functools.lru_cache(maxsize=8)
def _card_object(path: str, mtime_ns: int):
    from sim.mesh_objects import load_card_object

    return load_card_object(path)


def resolve_object(name, folder: str | os.PathLike | None = None):
    """The :class:`sim.objects.SimObject` that ``name`` means: a built-in name, a registered card's
    name or a card file's path (a ``SimObject`` is returned as it is). Cards are read once per
    process (again when the file changes).

    Raises:
      ValueError: ``name`` is none of these, or its card cannot be read (the message says which).
    """
    from sim.objects import OBJECT_NAMES, SimObject, make_object

    if isinstance(name, SimObject):
        return name
    name = str(name)
    if name in OBJECT_NAMES:
        return make_object(name)
    path = Path(name)
    if path.suffix.lower() == ".json" or os.sep in name or "/" in name:
        if not path.is_file():
            raise ValueError(f"object card {path} does not exist")
    else:
        cards = registered_objects(folder)
        if name not in cards:
            raise ValueError(f"unknown object {name!r}: not a built-in ({', '.join(OBJECT_NAMES)}) and no card "
                             f"{name}.json in {objects_dir(folder)} (jaxreorient object add SOURCE --name {name})")
        path = cards[name]
    resolved = path.resolve()
    return _card_object(str(resolved), resolved.stat().st_mtime_ns)


def object_key(obj) -> str:
    """The object's part of a cache key: a built-in's name, or a card's name and digest (an edited
    card or another card of the same name never loads a stale file)."""
    return obj.name if obj.card is None else f"{obj.name}-{obj.card.digest()}"


# ---- jaxreorient object ... ----------------------------------------------------------------------
def _floats(text: str, n: int, flag: str) -> list[float]:
    try:
        vals = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise ValueError(f"{flag} expects {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not np.all(np.isfinite(vals)):
        raise ValueError(f"{flag} expects {n} comma-separated finite numbers, got {text!r}")
    return vals


def grasp_from_flag(text: str, scale: float) -> np.ndarray:
    """``X,Y,Z,ROLL,PITCH,YAW`` (file units, degrees; R = Rz Ry Rx) -> ``T_file_grasp`` (4, 4) metres."""
    from jaxreorient.geometry import rpy_to_matrix

    v = _floats(text, 6, "--grasp")
    T = np.eye(4)
    T[:3, :3] = np.asarray(rpy_to_matrix(np.deg2rad(np.asarray(v[3:]))), np.float64)
    T[:3, 3] = np.asarray(v[:3]) * scale
    return T


def add_object(source, name: str, *, folder=None, scale: float = 1.0, mass_kg=None, density_kg_m3=None,
               friction=None, collision: str = "auto", body=None, nominal=None, yaw_deg=None, T_file_grasp=None,
               drops: int = 4, overwrite: bool = False, seed: int = 0):
    """Derive ``source``'s card (resting poses confirmed by ``drops`` drops each) and register it as
    ``name``; returns (card, path). The nominal yaw defaults to the built-in objects'
    (:data:`sim.objects.NOMINAL_YAW`), the place on the table to :data:`sim.objects.NOMINAL_XY`."""
    from jaxreorient.objects import derive_card
    from sim.mesh_objects import confirm_resting_poses
    from sim.objects import NOMINAL_XY, NOMINAL_YAW, OBJECT_NAMES

    if name in OBJECT_NAMES:
        raise ValueError(f"{name!r} is a built-in object; choose another name")
    path = objects_dir(folder) / f"{name}.json"
    if path.exists() and not overwrite:
        raise ValueError(f"an object called {name!r} is registered already ({path}); pass --force to replace it")
    if int(drops) < 1:
        raise ValueError(f"--drops must be >= 1, got {drops}")
    yaw = NOMINAL_YAW if yaw_deg is None else float(np.deg2rad(yaw_deg))
    card = derive_card(source, name, scale=scale, mass_kg=mass_kg, density_kg_m3=density_kg_m3, friction=friction,
                       collision=collision, body=body, nominal=nominal, nominal_yaw_rad=yaw, nominal_xy_m=NOMINAL_XY,
                       T_file_grasp=T_file_grasp,
                       confirm=lambda s, a: confirm_resting_poses(s, a, drops=int(drops), seed=seed))
    return card, card.save(path)


def show_object(name, out: str | os.PathLike, size: int = 320, folder=None) -> Path:
    """A picture (PNG) of the object in each resting pose of S with its frame (x red, y green,
    z blue), bounding box (yellow) and G_f (magenta: origin, approach and closing line)."""
    import cv2

    from jaxreorient.viz import draw_box_and_axes, project_points
    from sim.scene import CameraConfig
    from sim.world import SimWorld

    obj = resolve_object(name, folder)
    spec = obj.spec
    centre = spec.T_world_obj_nominal[:3, :3] @ (0.5 * spec.bbox_size) + spec.T_world_obj_nominal[:3, 3]
    d = max(0.25, 3.0 * float(np.linalg.norm(spec.bbox_size)))
    target = (float(centre[0]), float(centre[1]), 0.5 * float(spec.bbox_size.max()) * 0.5)
    cam = CameraConfig(width=size, height=size, fovy_deg=42.0, target=target,
                       pos=(target[0] + 0.8 * d, target[1] - 0.3 * d, target[2] + 0.6 * d))
    tiles = []
    with SimWorld(obj, camera=cam) as world:
        for m, pose_name in enumerate(spec.standing_names):
            T = spec.resting_pose(m, yaw=0.0)
            world.set_object_pose(T)
            f = world.render(depth=False, segmentation=False)
            T_cam_obj = np.linalg.inv(f.T_world_cam) @ T
            img = draw_box_and_axes(f.rgb, f.K, T_cam_obj, spec.bbox_size, thickness=1)
            G = spec.T_obj_grasp
            L = 0.5 * float(spec.bbox_size.max())
            pts = np.stack([G[:3, 3], G[:3, 3] - L * G[:3, 1], G[:3, 3] - 0.3 * L * G[:3, 2], G[:3, 3] + 0.3 * L * G[:3, 2]])
            px = np.round(project_points(f.K, T_cam_obj, pts)).astype(int)
            cv2.arrowedLine(img, tuple(px[1]), tuple(px[0]), (255, 0, 255), 2, cv2.LINE_AA, tipLength=0.2)
            cv2.line(img, tuple(px[2]), tuple(px[3]), (255, 0, 255), 2, cv2.LINE_AA)
            label = f"{m}: {pose_name}" + (" (nominal)" if m == 0 else "")
            cv2.rectangle(img, (0, 0), (img.shape[1], 20), (255, 255, 255), -1)
            cv2.putText(img, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
            tiles.append(img)
    cols = min(3, len(tiles))
    while len(tiles) % cols:
        tiles.append(np.full_like(tiles[0], 255))
    grid = np.vstack([np.hstack(tiles[i:i + cols]) for i in range(0, len(tiles), cols)])
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    return out


def _describe(obj) -> str:
    spec = obj.spec
    size_mm = ", ".join(f"{1000 * v:.0f}" for v in spec.bbox_size)
    lines = [f"{obj.name}: box ({size_mm}) mm, {1000 * obj.mass:.0f} g, S = {', '.join(spec.standing_names)} "
             f"(nominal {spec.standing_names[0]}), handle depth {1000 * spec.handle_depth_m:.1f} mm"]
    if obj.card is not None:
        c = obj.card
        lines.append(f"  source {c.source} ({c.kind}, scale {c.scale:g}, collision {c.collision}); "
                     f"{c.derivation.get('triangles', '?')} triangles")
        for s in c.standing:
            lines.append(f"  {s.name:>10}: axis ({', '.join(f'{v:+.3f}' for v in s.axis_obj)}), "
                         f"probability {s.probability:.3f}, rested {s.rested}/{s.drops} drops")
        dropped = [d["name"] for d in c.derivation.get("candidates", []) if not d["kept"]]
        if dropped:
            lines.append(f"  not held in physics (not in S): {', '.join(dropped)}")
        for note in c.derivation.get("notes", []):
            lines.append(f"  note: {note}")
    return "\n".join(lines)


def _cmd_object(args) -> int:
    action = args.action
    if action == "list":
        from sim.objects import OBJECT_NAMES

        print("built-in: " + ", ".join(OBJECT_NAMES))
        cards = registered_objects(args.objects_dir)
        print(f"registered in {objects_dir(args.objects_dir)}: " + (", ".join(cards) if cards else "none"))
        for name in cards:
            try:
                obj = resolve_object(name, args.objects_dir)
                print("  " + _describe(obj).replace("\n", "\n  "))
            except ValueError as exc:
                print(f"  {name}: unusable ({exc})")
        return 0
    if not args.target:
        raise ValueError(f"object {action} needs a {'SOURCE file' if action == 'add' else 'NAME'}")
    if action == "add":
        if not args.name:
            raise ValueError("object add needs --name NAME")
        t0 = time.perf_counter()
        friction = _floats(args.friction, len(str(args.friction).split(",")), "--friction") if args.friction else None
        T_grasp = grasp_from_flag(args.grasp, args.scale) if args.grasp else None
        card, path = add_object(args.target, args.name, folder=args.objects_dir, scale=args.scale, mass_kg=args.mass_kg,
                                density_kg_m3=args.density, friction=friction, collision=args.collision,
                                body=args.body, nominal=args.nominal, yaw_deg=args.yaw_deg, T_file_grasp=T_grasp,
                                drops=args.drops, overwrite=args.force)
        print(_describe(resolve_object(str(path))))
        print(f"wrote {path} in {time.perf_counter() - t0:.1f} s")
        return 0
    obj = resolve_object(args.target, args.objects_dir)
    print(_describe(obj))
    out = Path(args.out) if args.out else Path("out") / "objects" / f"{obj.name}.png"
    print(f"wrote {show_object(obj, out, size=args.size)}")
    return 0


def add_command(parser, sub) -> None:
    """``jaxreorient object {add,list,show}`` (see the module docstring)."""
    from jaxreorient.objects import COLLISION_MODES

    p = parser.add_command(sub, "object", help="bring your own object: add a card from an MJCF or mesh file, "
                                               "list the objects, show one")
    p.add_argument("action", choices=("add", "list", "show"))
    p.add_argument("target", nargs="?", default=None,
                   help="add: the MJCF or mesh file (OBJ, PLY, GLB, ...); show: " + OBJECT_HELP)
    p.add_argument("--name", default=None, help="add: the object's name (letters, digits, '_.+-')")
    p.add_argument("--objects-dir", default=None,
                   help=f"the user objects folder (default ${OBJECTS_ENV}, else the cache dir's objects/)")
    p.add_argument("--scale", type=float, default=1.0, help="metres per file unit (0.001 for millimetres)")
    p.add_argument("--mass-kg", type=float, default=None, help="the object's mass (default: the MJCF's, or density)")
    p.add_argument("--density", type=float, default=None, help="uniform density, kg/m^3 (instead of --mass-kg)")
    p.add_argument("--friction", default=None, help="MuJoCo friction: sliding[,torsional[,rolling]]")
    p.add_argument("--collision", choices=COLLISION_MODES, default="auto",
                   help="collision geometry: the MJCF's own (auto, given), the convex hull or a coacd decomposition")
    p.add_argument("--body", default=None, help="the MJCF body that is the object")
    p.add_argument("--nominal", default=None,
                   help="the nominal resting pose: its name (e.g. +z_up: the file's +z up) or index, most probable "
                        "first (default 0)")
    p.add_argument("--yaw-deg", type=float, default=None, help="the nominal pose's heading on the table, degrees "
                                                               "(default: the built-in objects' 60)")
    p.add_argument("--grasp", default=None,
                   help="G_f in the file frame: X,Y,Z (file units),ROLL,PITCH,YAW (degrees); x along the handle, "
                        "y the approach (default: top-down across the narrowest width at the top centre)")
    p.add_argument("--drops", type=int, default=4, help="add: drops per resting pose to confirm it")
    p.add_argument("--force", action="store_true", help="add: replace a card of the same name")
    p.add_argument("--out", default=None, help="show: the picture (default out/objects/NAME.png)")
    p.add_argument("--size", type=int, default=320, help="show: pixels per picture (square)")
    p.set_defaults(func=_cmd_object)

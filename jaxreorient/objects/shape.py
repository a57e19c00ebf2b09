"""An object's shape as read from a file: textured visual meshes, collision geoms and mass properties.

Two kinds of source:

- an MJCF file (``.xml``, ``.mjcf``) with a body of (textured) mesh geoms, compiled by MuJoCo so
  that every mesh format MuJoCo reads (OBJ, STL, MSH) and every material works; the body's
  frame is the *file frame*, its colliding geoms are the collision geoms as given (or, where it
  has none, the convex hull of its visual meshes), its compiled mass, centre of mass and inertia
  the mass properties;
- a textured mesh file (OBJ with MTL and texture, PLY with vertex colours or a texture, GLB/GLTF,
  read by trimesh), whose coordinates are the file frame; collision from its convex hull or a
  convex decomposition (``coacd``), mass properties of the closed mesh (or of its hull) at a
  density.

Everything is in metres after ``scale`` (a file in millimetres: ``scale=0.001``). Texture
coordinates follow the OBJ convention (``v`` up, ``(0, 0)`` the bottom-left of the image) and
textures are (H, W, 3) uint8 RGB with row 0 the top of the image.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path

import numpy as np

from jaxreorient.geometry import check_rigid

__all__ = ["VisualMesh", "CollisionGeom", "ObjectShape", "load_shape", "file_sha256", "geom_triangles",
           "COLLISION_MODES", "PRIMITIVE_TYPES", "MJCF_SUFFIXES", "MESH_SUFFIXES", "DEFAULT_DENSITY_KG_M3",
           "DEFAULT_FRICTION"]

COLLISION_MODES = ("auto", "given", "hull", "coacd")
"""How collision geometry is made: ``auto`` (an MJCF's colliding geoms where it has any, else the
convex hull), ``given`` (the MJCF's own; an error for a mesh file), ``hull`` (the convex hull of
the visual meshes) or ``coacd`` (a convex decomposition by the ``coacd`` package)."""
PRIMITIVE_TYPES = ("box", "sphere", "capsule", "cylinder", "ellipsoid")
MJCF_SUFFIXES = (".xml", ".mjcf")
MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")
DEFAULT_DENSITY_KG_M3 = 500.0
"""Density (kg/m^3) of a mesh file's object when neither a mass nor a density is given."""
DEFAULT_FRICTION = (0.9, 0.02, 0.002)
"""MuJoCo friction (sliding, torsional, rolling) of a mesh file's object, the built-in objects' value."""
_MAX_TEXTURE_PX = 4096


@dataclasses.dataclass(frozen=True)
class VisualMesh:
    """One visual mesh: what the camera sees."""

    vertices: np.ndarray
    """(V, 3) float64 metres, in the shape's frame."""
    faces: np.ndarray
    """(F, 3) int32 vertex indices, counter-clockwise seen from outside where the file says so."""
    uv: np.ndarray | None = None
    """(V, 2) float32 texture coordinates (OBJ convention: v up), or None (untextured)."""
    texture: np.ndarray | None = None
    """(H, W, 3) uint8 RGB, row 0 the image's top, or None."""
    rgba: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)
    """Colour where there is no texture (and the texture's tint where there is)."""

    @property
    def triangles(self) -> np.ndarray:
        """(F, 3, 3) the triangles' vertices (metres)."""
        return self.vertices[self.faces]

    def transformed(self, T_new_old: np.ndarray) -> "VisualMesh":
        return dataclasses.replace(self, vertices=self.vertices @ T_new_old[:3, :3].T + T_new_old[:3, 3])


@dataclasses.dataclass(frozen=True)
class CollisionGeom:
    """One collision geom (MuJoCo conventions)."""

    type: str
    """``"box"``, ``"sphere"``, ``"capsule"``, ``"cylinder"``, ``"ellipsoid"`` or ``"mesh"`` (convex)."""
    T_shape_geom: np.ndarray
    """(4, 4) the geom's pose in the shape's frame."""
    size: tuple[float, ...] = ()
    """MuJoCo sizes of a primitive, metres (box: half-sizes; capsule, cylinder: radius, half-length)."""
    vertices: np.ndarray | None = None
    """(K, 3) metres in the geom frame, for ``"mesh"``: MuJoCo collides their convex hull."""

    def points(self) -> np.ndarray:
        """(P, 3) points in the shape's frame whose convex hull is (approximately, for round
        primitives) this geom's."""
        if self.type == "mesh":
            p = self.vertices
        else:
            p = geom_triangles(self.type, self.size).reshape(-1, 3)
        return p @ self.T_shape_geom[:3, :3].T + self.T_shape_geom[:3, 3]

    def transformed(self, T_new_old: np.ndarray) -> "CollisionGeom":
        return dataclasses.replace(self, T_shape_geom=T_new_old @ self.T_shape_geom)


@dataclasses.dataclass(frozen=True)
class ObjectShape:
    """A rigid object read from a file, in one frame (the file frame when loaded, metres)."""

    source: str
    """The file it was read from."""
    kind: str
    """``"mjcf"`` or ``"mesh"``."""
    visuals: tuple[VisualMesh, ...]
    """What the camera sees."""
    collisions: tuple[CollisionGeom, ...]
    """What touches the table and the hand."""
    mass_kg: float
    """Total mass, kg."""
    com: np.ndarray
    """(3,) the centre of mass, metres, in the shape's frame."""
    inertia: np.ndarray
    """(3, 3) kg m^2, the inertia about the centre of mass in the shape's frame's axes."""
    friction: tuple[float, float, float] = DEFAULT_FRICTION
    """MuJoCo friction (sliding, torsional, rolling) of the collision geoms."""
    notes: tuple[str, ...] = ()
    """What the loader had to decide or could not honour (e.g. an untextured mesh)."""

    def __post_init__(self) -> None:
        if not self.visuals:
            raise ValueError(f"{self.source}: the object has no visual geometry")
        if not self.collisions:
            raise ValueError(f"{self.source}: the object has no collision geometry")
        if not (np.isfinite(self.mass_kg) and self.mass_kg > 0):
            raise ValueError(f"{self.source}: the object's mass must be positive, got {self.mass_kg!r} kg")
        com = np.asarray(self.com, np.float64)
        inertia = np.asarray(self.inertia, np.float64)
        if com.shape != (3,) or not np.all(np.isfinite(com)):
            raise ValueError(f"{self.source}: the centre of mass must be 3 finite numbers, got {self.com!r}")
        if inertia.shape != (3, 3) or not np.all(np.isfinite(inertia)):
            raise ValueError(f"{self.source}: the inertia must be a finite (3, 3) matrix")
        object.__setattr__(self, "com", com)
        object.__setattr__(self, "inertia", 0.5 * (inertia + inertia.T))
        object.__setattr__(self, "friction", tuple(float(f) for f in self.friction))

    @property
    def triangles(self) -> np.ndarray:
        """(T, 3, 3) every visual triangle (metres, the shape's frame)."""
        return np.concatenate([v.triangles for v in self.visuals])

    @property
    def num_triangles(self) -> int:
        return int(sum(len(v.faces) for v in self.visuals))

    @property
    def textured(self) -> bool:
        return any(v.texture is not None and v.uv is not None for v in self.visuals)

    def collision_points(self) -> np.ndarray:
        """(P, 3) points whose convex hull is the collision geometry's (metres, the shape's frame)."""
        return np.concatenate([g.points() for g in self.collisions])

    def visual_points(self) -> np.ndarray:
        """(V, 3) every visual vertex (metres, the shape's frame)."""
        return np.concatenate([v.vertices for v in self.visuals])

    def with_mass(self, mass_kg: float) -> "ObjectShape":
        """The same mass distribution scaled to ``mass_kg`` (centre of mass kept, inertia scaled)."""
        if not (np.isfinite(mass_kg) and mass_kg > 0):
            raise ValueError(f"mass_kg must be positive, got {mass_kg!r}")
        return dataclasses.replace(self, mass_kg=float(mass_kg), inertia=self.inertia * (float(mass_kg) / self.mass_kg))

    def transformed(self, T_new_old) -> "ObjectShape":
        """The same object expressed in frame ``new``: ``T_new_old`` (4, 4) maps this frame's points."""
        T = check_rigid(T_new_old, "T_new_old")
        R = T[:3, :3]
        return dataclasses.replace(
            self, visuals=tuple(v.transformed(T) for v in self.visuals),
            collisions=tuple(g.transformed(T) for g in self.collisions),
            com=R @ self.com + T[:3, 3], inertia=R @ self.inertia @ R.T)


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def geom_triangles(type_: str, size, sections: int = 48) -> np.ndarray:
    """(T, 3, 3) a triangulation of a MuJoCo primitive in its own frame (metres): ``size`` as in
    MJCF (box: half-sizes; sphere: radius; capsule, cylinder: radius, half-length along z;
    ellipsoid: radii). Round surfaces get ``sections`` segments around."""
    import trimesh

    s = [float(v) for v in np.atleast_1d(size)]
    if type_ == "box":
        m = trimesh.creation.box(extents=2.0 * np.asarray(s[:3]))
    elif type_ == "sphere":
        m = trimesh.creation.icosphere(subdivisions=3, radius=s[0])
    elif type_ == "capsule":
        m = trimesh.creation.capsule(height=2.0 * s[1], radius=s[0], count=[sections, sections])
    elif type_ == "cylinder":
        m = trimesh.creation.cylinder(radius=s[0], height=2.0 * s[1], sections=sections)
    elif type_ == "ellipsoid":
        m = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        m.apply_scale(s[:3])
    else:
        raise ValueError(f"geom type must be one of {PRIMITIVE_TYPES}, got {type_!r}")
    return np.asarray(m.triangles, np.float64)


# ---- loading -------------------------------------------------------------------------------------
def load_shape(path: str | os.PathLike, *, scale: float = 1.0, mass_kg: float | None = None,
               density_kg_m3: float | None = None, friction=None, collision: str = "auto",
               body: str | None = None) -> ObjectShape:
    """Read an object from an MJCF or mesh file, in the file frame, scaled to metres.

    Args:
      path: an MJCF file (``.xml``, ``.mjcf``) or a mesh file (``.obj``, ``.ply``, ``.glb``, ``.gltf``,
        ``.stl``, ``.off``).
      scale: metres per file unit (e.g. 0.001 for millimetres); positions, sizes and vertices are
        multiplied by it.
      mass_kg: the object's mass; or ``density_kg_m3`` (uniform) instead. Neither: an MJCF's own
        masses, or :data:`DEFAULT_DENSITY_KG_M3` for a mesh file.
      friction: MuJoCo friction (1 to 3 numbers); default the MJCF's, or :data:`DEFAULT_FRICTION`.
      collision: one of :data:`COLLISION_MODES`.
      body: for an MJCF, the body that is the object (default: the one body with geoms, else the
        one called ``object``).

    Raises:
      ValueError: the file is missing or unreadable, has no geometry, or an argument is bad;
        the message names the file and what is wrong.
    """
    path = Path(path)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number of metres per file unit, got {scale!r}")
    if mass_kg is not None and density_kg_m3 is not None:
        raise ValueError("give mass_kg or density_kg_m3, not both")
    if mass_kg is not None and not (np.isfinite(mass_kg) and mass_kg > 0):
        raise ValueError(f"mass_kg must be positive, got {mass_kg!r}")
    if density_kg_m3 is not None and not (np.isfinite(density_kg_m3) and density_kg_m3 > 0):
        raise ValueError(f"density_kg_m3 must be positive, got {density_kg_m3!r}")
    if collision not in COLLISION_MODES:
        raise ValueError(f"collision must be one of {COLLISION_MODES}, got {collision!r}")
    fr = None
    if friction is not None:
        fr = [float(v) for v in np.atleast_1d(friction)]
        if not 1 <= len(fr) <= 3 or not all(np.isfinite(v) and v >= 0 for v in fr):
            raise ValueError(f"friction must be 1 to 3 numbers >= 0, got {friction!r}")
        fr = tuple(fr + list(DEFAULT_FRICTION[len(fr):]))
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix in MJCF_SUFFIXES:
        shape = _load_mjcf(path, scale, collision, body)
    elif suffix in MESH_SUFFIXES:
        if collision == "given":
            raise ValueError(f"{path}: a mesh file has no collision geoms of its own; use collision 'hull' or 'coacd'")
        if body is not None:
            raise ValueError(f"{path}: body is only for MJCF files")
        shape = _load_mesh_file(path, scale, collision)
    else:
        raise ValueError(f"{path}: unknown file type {path.suffix!r}; expected an MJCF file "
                         f"({', '.join(MJCF_SUFFIXES)}) or a mesh ({', '.join(MESH_SUFFIXES)})")
    if mass_kg is not None or density_kg_m3 is not None or shape.kind == "mesh":
        shape = _with_mass(shape, mass_kg, density_kg_m3)
    if fr is not None:
        shape = dataclasses.replace(shape, friction=fr)
    return shape


def _rigid(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _hull(points: np.ndarray, source):
    import trimesh

    try:
        hull = trimesh.convex.convex_hull(np.asarray(points, np.float64))
    except Exception as exc:  # qhull fails on flat or degenerate input
        raise ValueError(f"{source}: the object's convex hull cannot be built ({type(exc).__name__}: {exc})") from None
    if hull.volume <= 0:
        raise ValueError(f"{source}: the object is flat (its convex hull has no volume)")
    return hull


def _hull_geoms(points: np.ndarray, source) -> tuple[CollisionGeom, ...]:
    hull = _hull(points, source)
    return (CollisionGeom("mesh", np.eye(4), vertices=np.asarray(hull.vertices, np.float64)),)


def _coacd_geoms(visuals, source) -> tuple[CollisionGeom, ...]:
    try:
        import coacd
    except ImportError:
        raise ValueError(f"{source}: collision 'coacd' needs the coacd package (pip install coacd)") from None
    verts = np.concatenate([v.vertices for v in visuals])
    offs = np.cumsum([0] + [len(v.vertices) for v in visuals])
    faces = np.concatenate([v.faces + o for v, o in zip(visuals, offs)])
    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(verts, faces), threshold=0.05, max_convex_hull=32)
    geoms = tuple(CollisionGeom("mesh", np.eye(4), vertices=np.asarray(v, np.float64)) for v, _ in parts if len(v) >= 4)
    if not geoms:
        raise ValueError(f"{source}: coacd found no convex parts")
    return geoms


def _load_mjcf(path: Path, scale: float, collision: str, body: str | None) -> ObjectShape:
    import mujoco

    try:
        m = mujoco.MjModel.from_xml_path(str(path))
    except Exception as exc:  # MuJoCo raises ValueError with its parser's message
        raise ValueError(f"{path}: cannot read the MJCF file ({str(exc).strip()})") from None
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    with_geoms = sorted({int(b) for b in m.geom_bodyid if b != 0})
    if body is not None:
        try:
            root = m.body(body).id
        except KeyError:
            raise ValueError(f"{path}: no body named {body!r}") from None
    elif len(with_geoms) == 1:
        root = with_geoms[0]
    else:
        names = [m.body(b).name for b in with_geoms]
        if "object" in names:
            root = m.body("object").id
        elif not with_geoms:
            raise ValueError(f"{path}: no body has geoms")
        else:
            raise ValueError(f"{path}: several bodies have geoms ({', '.join(repr(n) for n in names)}); "
                             "name the object's body")
    # The root body and the descendants welded to it (no joints on the way).
    members = {root}
    for b in range(root + 1, m.nbody):
        if int(m.body_parentid[b]) in members and int(m.body_jntnum[b]) == 0:
            members.add(b)
    T_world_root = _rigid(d.xmat[root].reshape(3, 3), d.xpos[root])
    T_root_world = np.linalg.inv(T_world_root)
    geoms = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in members]
    if not geoms:
        raise ValueError(f"{path}: body {m.body(root).name or root!r} has no geoms")

    def T_root_geom(g):
        T = T_root_world @ _rigid(d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g])
        T[:3, 3] *= scale
        return T

    colliding = [g for g in geoms if (int(m.geom_contype[g]) | int(m.geom_conaffinity[g])) != 0]
    visible = [g for g in geoms if g not in colliding and int(m.geom_group[g]) <= 2 and m.geom_rgba[g][3] > 0]
    notes = []
    if not visible:
        visible = [g for g in colliding if m.geom_rgba[g][3] > 0 or int(m.geom_matid[g]) >= 0] or colliding
    visuals = []
    for g in visible:
        T = T_root_geom(g)
        rgba, texture = _mjcf_material(m, g)
        if int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_MESH):
            mid = int(m.geom_dataid[g])
            va, vn = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
            fa, fn = int(m.mesh_faceadr[mid]), int(m.mesh_facenum[mid])
            verts = m.mesh_vert[va:va + vn].astype(np.float64) * scale
            faces = m.mesh_face[fa:fa + fn].astype(np.int64)
            tca = int(m.mesh_texcoordadr[mid])
            uv = None
            if tca >= 0 and texture is not None:
                tn = int(m.mesh_texcoordnum[mid])
                tc = m.mesh_texcoord[tca:tca + tn].astype(np.float32)
                ftc = m.mesh_facetexcoord[fa:fa + fn].astype(np.int64)
                uv = tc[ftc].reshape(-1, 2)
                uv[:, 1] = 1.0 - uv[:, 1]  # MuJoCo stores v from the top; OBJ's runs up
                verts = verts[faces].reshape(-1, 3)
                faces = np.arange(3 * fn, dtype=np.int64).reshape(fn, 3)
            elif texture is not None:
                notes.append(f"geom {m.geom(g).name or g}: a texture without texture coordinates is not shown")
                texture = None
            visuals.append(VisualMesh(verts, faces.astype(np.int32), uv, texture if uv is not None else None, rgba)
                           .transformed(T))
        else:
            name = _GEOM_TYPES.get(int(m.geom_type[g]))
            if name is None:
                notes.append(f"geom {m.geom(g).name or g}: type {int(m.geom_type[g])} is not drawn")
                continue
            tri = geom_triangles(name, m.geom_size[g] * scale)
            verts = tri.reshape(-1, 3)
            visuals.append(VisualMesh(verts, np.arange(len(verts), dtype=np.int32).reshape(-1, 3), None, None, rgba)
                           .transformed(T))
    if not visuals:
        raise ValueError(f"{path}: the object has no geoms that can be drawn")
    if collision in ("auto", "given") and colliding:
        collisions = []
        for g in colliding:
            T = T_root_geom(g)
            if int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_MESH):
                mid = int(m.geom_dataid[g])
                va, vn = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
                verts = m.mesh_vert[va:va + vn].astype(np.float64) * scale
                verts = np.asarray(_hull(verts, path).vertices, np.float64)
                collisions.append(CollisionGeom("mesh", T, vertices=verts))
            elif int(m.geom_type[g]) in _GEOM_TYPES:
                n = {"box": 3, "sphere": 1, "capsule": 2, "cylinder": 2, "ellipsoid": 3}[_GEOM_TYPES[int(m.geom_type[g])]]
                collisions.append(CollisionGeom(_GEOM_TYPES[int(m.geom_type[g])], T,
                                                size=tuple(float(v) * scale for v in m.geom_size[g][:n])))
            else:
                notes.append(f"geom {m.geom(g).name or g}: collision type {int(m.geom_type[g])} is ignored")
        collisions = tuple(collisions)
        friction = tuple(float(v) for v in m.geom_friction[colliding[0]])
    elif collision == "given":
        raise ValueError(f"{path}: the object has no colliding geoms; use collision 'hull' or 'coacd'")
    else:
        if collision == "auto":
            notes.append("no colliding geoms in the file: collision is the visual meshes' convex hull")
        collisions = (_coacd_geoms(visuals, path) if collision == "coacd"
                      else _hull_geoms(np.concatenate([v.vertices for v in visuals]), path))
        friction = tuple(float(v) for v in m.geom_friction[geoms[0]])
    # Mass properties of the welded bodies, about their joint centre of mass, in the root frame.
    mass, first, second = 0.0, np.zeros(3), np.zeros((3, 3))
    for b in members:
        mb = float(m.body_mass[b])
        if mb <= 0:
            continue
        R_wb = d.ximat[b].reshape(3, 3)
        c = (T_root_world @ np.r_[d.xipos[b], 1.0])[:3] * scale
        R = T_root_world[:3, :3] @ R_wb
        I_b = R @ np.diag(m.body_inertia[b]) @ R.T * scale ** 2
        mass += mb
        first += mb * c
        second += I_b + mb * (np.dot(c, c) * np.eye(3) - np.outer(c, c))
    if mass <= 0:
        raise ValueError(f"{path}: the object's body has no mass")
    com = first / mass
    inertia = second - mass * (np.dot(com, com) * np.eye(3) - np.outer(com, com))
    return ObjectShape(str(path), "mjcf", tuple(visuals), collisions, mass, com, inertia,
                       friction=friction, notes=tuple(notes))


_GEOM_TYPES = {2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder", 6: "box"}  # mjtGeom values


def _mjcf_material(m, g):
    """(rgba, texture or None) of geom g: its material's colour and 2-D texture."""
    mat = int(m.geom_matid[g])
    if mat < 0:
        return tuple(float(v) for v in m.geom_rgba[g]), None
    rgba = tuple(float(v) for v in m.mat_rgba[mat])
    tex_ids = np.atleast_1d(m.mat_texid[mat])
    tex = int(tex_ids[1]) if tex_ids.size > 1 else int(tex_ids[0])  # mjTEXROLE_RGB
    if tex < 0 or int(m.tex_type[tex]) != 0:  # only 2-D textures follow texture coordinates
        return rgba, None
    h, w, c = int(m.tex_height[tex]), int(m.tex_width[tex]), int(m.tex_nchannel[tex])
    a = int(m.tex_adr[tex])
    img = np.asarray(m.tex_data[a:a + h * w * c], np.uint8).reshape(h, w, c)[:, :, :3]
    return rgba, np.ascontiguousarray(img)


def _load_mesh_file(path: Path, scale: float, collision: str) -> ObjectShape:
    import trimesh

    try:
        loaded = trimesh.load(str(path), force="scene", process=False)
    except Exception as exc:
        raise ValueError(f"{path}: cannot read the mesh file ({type(exc).__name__}: {exc})") from None
    meshes = [g for g in loaded.dump(concatenate=False) if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not meshes:
        raise ValueError(f"{path}: the file holds no triangles")
    visuals, notes = [], []
    for mesh in meshes:
        v, notes_v = _visual_from_trimesh(mesh, scale)
        visuals.append(v)
        notes += notes_v
    if not any(v.texture is not None for v in visuals):
        notes.append("the mesh has no texture or colours: pose estimation needs texture")
    all_pts = np.concatenate([v.vertices for v in visuals])
    if collision == "coacd":
        collisions = _coacd_geoms(visuals, path)
    else:
        collisions = _hull_geoms(all_pts, path)
    # Placeholder mass properties; load_shape sets them from the mass or density.
    return ObjectShape(str(path), "mesh", tuple(visuals), collisions, 1.0, all_pts.mean(0), np.eye(3) * 1e-6,
                       notes=tuple(dict.fromkeys(notes)))


def _visual_from_trimesh(mesh, scale: float):
    """A :class:`VisualMesh` of one trimesh mesh: its texture and UVs, or its vertex or face colours
    baked into a texture."""
    import trimesh

    verts = np.asarray(mesh.vertices, np.float64) * scale
    faces = np.asarray(mesh.faces, np.int64)
    notes = []
    vis = mesh.visual
    if isinstance(vis, trimesh.visual.TextureVisuals):
        mat = vis.material
        image = None
        if mat is not None:
            if isinstance(mat, trimesh.visual.material.PBRMaterial):
                image = mat.baseColorTexture
                rgba = np.asarray(mat.baseColorFactor if mat.baseColorFactor is not None else [255] * 4, float)
            else:
                image = getattr(mat, "image", None)
                rgba = np.asarray(getattr(mat, "diffuse", [255] * 4), float)
            rgba = tuple(float(c) for c in (rgba / (255.0 if rgba.max() > 1.0 else 1.0)))
            if len(rgba) == 3:
                rgba = (*rgba, 1.0)
        else:
            rgba = (0.8, 0.8, 0.8, 1.0)
        if image is not None and vis.uv is not None and len(vis.uv) == len(verts):
            tex = np.asarray(image.convert("RGB"), np.uint8)
            if max(tex.shape[:2]) > _MAX_TEXTURE_PX:
                import cv2

                f = _MAX_TEXTURE_PX / max(tex.shape[:2])
                tex = cv2.resize(tex, (int(tex.shape[1] * f), int(tex.shape[0] * f)), interpolation=cv2.INTER_AREA)
            uv = np.asarray(vis.uv, np.float32)[:, :2]
            return VisualMesh(verts, faces.astype(np.int32), uv, np.ascontiguousarray(tex), rgba), notes
        notes.append("a material without an image or texture coordinates: drawn in its colour")
        return VisualMesh(verts, faces.astype(np.int32), None, None, rgba), notes
    colours = None
    if vis.kind == "vertex":
        colours = np.asarray(vis.vertex_colors, np.float64)[:, :3][faces]  # (F, 3 corners, 3)
    elif vis.kind == "face":
        colours = np.repeat(np.asarray(vis.face_colors, np.float64)[:, None, :3], 3, axis=1)
    if colours is None:
        return VisualMesh(verts, faces.astype(np.int32), None, None, (0.8, 0.8, 0.8, 1.0)), notes
    notes.append(f"{vis.kind} colours baked into a texture")
    uv, tex = _bake_colours(colours)
    return VisualMesh(verts[faces].reshape(-1, 3), np.arange(3 * len(faces), dtype=np.int32).reshape(-1, 3), uv, tex,
                      (1.0, 1.0, 1.0, 1.0)), notes


def _bake_colours(corner_rgb: np.ndarray):
    """Per-corner colours (F, 3, 3) in [0, 255] -> per-corner UVs (3F, 2) and a texture atlas with
    one cell per face, the three colours interpolated across the cell's triangle."""
    F = len(corner_rgb)
    g = int(np.ceil(np.sqrt(F)))
    cell = int(np.clip(_MAX_TEXTURE_PX // g, 4, 16))
    size = g * cell
    ys, xs = np.mgrid[0:cell, 0:cell].astype(np.float64) + 0.5
    a = np.clip((xs - 1.0) / (cell - 3.0), 0, 1)  # barycentric weights of corners 1 and 2, inset by a pixel
    b = np.clip((ys - 1.0) / (cell - 3.0), 0, 1)
    s = a + b
    s = np.maximum(s, 1.0)  # outside the triangle: back onto its long edge
    a, b = a / s, b / s
    w = np.stack([1 - a - b, a, b], -1)  # (cell, cell, 3)
    tiles = np.einsum("ijk,fkc->fijc", w, corner_rgb)  # (F, cell, cell, 3)
    atlas = np.zeros((g * g, cell, cell, 3), np.float64)
    atlas[:F] = tiles
    atlas = atlas.reshape(g, g, cell, cell, 3).transpose(0, 2, 1, 3, 4).reshape(size, size, 3)
    f = np.arange(F)
    row, col = f // g, f % g
    x0, y0 = col * cell + 1.0, row * cell + 1.0  # pixel-space corner 0 (top-left of the cell, inset)
    span = cell - 3.0
    px = np.stack([np.stack([x0, y0], -1), np.stack([x0 + span, y0], -1), np.stack([x0, y0 + span], -1)], 1)
    px = px + 0.5  # pixel centres
    uv = np.stack([px[..., 0] / size, 1.0 - px[..., 1] / size], -1).reshape(-1, 2).astype(np.float32)
    return uv, np.clip(atlas, 0, 255).astype(np.uint8)


def _with_mass(shape: ObjectShape, mass_kg, density_kg_m3) -> ObjectShape:
    """Mass properties of the closed visual mesh (or, where it is not closed, its convex hull) at a
    uniform density; scaled to ``mass_kg`` when given. An MJCF's own mass distribution is kept
    when only its total mass changes."""
    import trimesh

    if shape.kind == "mjcf" and density_kg_m3 is None:
        return shape.with_mass(mass_kg)
    parts = [trimesh.Trimesh(v.vertices, v.faces, process=True) for v in shape.visuals]
    mesh = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
    mesh.merge_vertices()
    notes = list(shape.notes)
    if not (mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0):
        mesh = _hull(shape.visual_points(), shape.source)
        notes.append("the mesh is not closed: mass properties of its convex hull")
    volume = float(mesh.volume)
    density = density_kg_m3 if density_kg_m3 is not None else (
        mass_kg / volume if mass_kg is not None else DEFAULT_DENSITY_KG_M3)
    mesh.density = float(density)
    mass = float(mesh.mass)
    com = np.asarray(mesh.center_mass, np.float64)
    inertia = np.asarray(mesh.moment_inertia, np.float64)  # about the centre of mass
    return dataclasses.replace(shape, mass_kg=mass, com=com, inertia=inertia, notes=tuple(dict.fromkeys(notes)))

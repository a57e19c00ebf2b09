"""The minimal MJCF that :mod:`jaxreorient.stability` rolls out: one object on the table plane.

Only the object (a free body whose frame is the object frame) and the table top as a plane at
z = 0: MJX collides primitives with a plane but not cylinders with boxes, and a batch of
thousands of rollouts should carry no arm, camera or textures. Solver settings (iterations,
timestep, eulerdamp) are applied by ``jaxreorient.stability`` from its config; friction and
masses are the scene's (:mod:`sim.scene`), the integrator and friction cone MuJoCo's defaults.
"""

from __future__ import annotations

from sim.objects import SimObject, make_object

__all__ = ["STABILITY_BODY", "stability_mjcf"]

STABILITY_BODY = "object"
"""Name of the object's free body in :func:`stability_mjcf` (pass it to ``stability.score``)."""


def stability_mjcf(name: str | SimObject, timestep: float = 0.004) -> str:
    """MJCF text (str) of object ``name`` (one of :data:`sim.objects.OBJECT_NAMES`, or a
    :class:`SimObject`, e.g. one from a file) as a free body named :data:`STABILITY_BODY`, above an
    infinite plane at z = 0 with the table's friction. An object from a file is its collision geoms
    with its explicit mass properties: primitives as they are, and each convex mesh as small
    spheres at its hull's vertices (at most :data:`sim.mesh_objects.STABILITY_HULL_POINTS`,
    farthest-point sampled), since ``jaxreorient.stability``'s closed-form bounds take primitives
    only; a convex body meets a plane at its vertices, so its resting poses are kept.

    ``timestep`` (seconds) is only the XML's default; ``stability.score`` overrides it from its config.
    """
    if not timestep > 0:
        raise ValueError(f"timestep must be positive seconds, got {timestep!r}")
    obj = name if isinstance(name, SimObject) else make_object(name)  # raises ValueError on an unknown name
    geoms = "\n".join("      " + g.xml("object", obj.friction) for g in obj.geoms)
    if obj.shape is not None:
        from sim.mesh_objects import stability_body_xml

        geoms = "\n".join("      " + b for b in stability_body_xml(obj.shape, obj.friction))
    # MuJoCo's default integrator settings, not the scene's (implicitfast, elliptic cone, impratio
    # 10; sim/scene.py), for two measured reasons: with implicitfast, an elliptic cone and the 4
    # solver iterations a batch of rollouts uses, MuJoCo C diverged on a juice box settling on its
    # base (Euler did not; a free body has no velocity-dependent forces for implicitfast anyway);
    # and at impratio 10 MJX and MuJoCo C disagreed on borderline tip-overs (a drill tipped in
    # MJX where C held it upright) while the pyramidal cone at impratio 1 agreed on all of them.
    return f"""<mujoco model="stability_{obj.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="Euler" cone="pyramidal"/>
  <asset>
    <material name="object" rgba="{' '.join(f'{c:.3g}' for c in obj.rgba_hint)} 1"/>
    <material name="table" rgba="0.72 0.66 0.58 1"/>
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="0 0 0.05" material="table" friction="0.9 0.02 0.002"/>
    <body name="{STABILITY_BODY}">
      <freejoint name="object_free"/>
{geoms}
    </body>
  </worldbody>
</mujoco>
"""

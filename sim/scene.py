"""Assemble the MuJoCo scene: table (a plane at z = 0), the arm, a head camera, lights, one object."""

from __future__ import annotations

import dataclasses

import numpy as np

from sim import arm as arm_mod
from sim.camera import look_at_xyaxes
from sim.objects import SimObject
from sim.textures import CUBE_LAYOUT, cube_texture_png

__all__ = ["CameraConfig", "build_scene_xml", "OBJECT_BODY", "CAMERA_NAME", "TABLE_HALF_EXTENT"]

OBJECT_BODY = "object"
CAMERA_NAME = "head"
TABLE_HALF_EXTENT = np.array([0.9, 0.8])  # metres, table top [-0.3, 1.5] x [-0.8, 0.8] centred at x = 0.6
TABLE_CENTRE_XY = np.array([0.6, 0.0])


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """The fixed head camera."""

    width: int = 1024
    """Image width in pixels (the paper's stereo head gives 1024 x 1024)."""
    height: int = 1024
    """Image height in pixels."""
    fovy_deg: float = 42.0
    """Vertical field of view, degrees."""
    pos: tuple[float, float, float] = (1.02, 0.0, 0.62)
    """Camera centre in the world frame, metres (across the table from the arm, looking down)."""
    target: tuple[float, float, float] = (0.52, 0.0, 0.08)
    """The world point on the optical axis, metres."""

    def __post_init__(self) -> None:
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if not (0.0 < self.fovy_deg < 180.0):
            raise ValueError(f"fovy_deg must lie in (0, 180), got {self.fovy_deg!r}")
        if not (np.all(np.isfinite(self.pos)) and np.all(np.isfinite(self.target))):
            raise ValueError(f"camera pos/target must be finite, got {self.pos!r}, {self.target!r}")


def build_scene_xml(obj: SimObject, camera: CameraConfig, timestep: float = 0.002) -> tuple[str, dict[str, bytes]]:
    """The scene MJCF and its asset dict (texture PNGs by file name)."""
    assets: dict[str, bytes] = {}
    tex_xml, obj_geoms = [], []
    if obj.shape is not None:  # an object from a file (sim/mesh_objects.py)
        from sim.mesh_objects import shape_body_xml

        tex_xml, body_xml, assets = shape_body_xml(obj.shape, "obj_", obj.friction)
        obj_geoms = ["      " + line for line in body_xml]
    for i, g in enumerate(obj.geoms):
        fname = f"{obj.name}_{g.name}.png"
        assets[fname] = cube_texture_png(obj.texture_seed(i))
        tex_xml.append(f'<texture name="tex_{g.name}" type="cube" file="{fname}" gridsize="3 4" gridlayout="{CUBE_LAYOUT}"/>')
        tex_xml.append(f'<material name="mat_{g.name}" texture="tex_{g.name}" specular="0.1" shininess="0.1"/>')
        obj_geoms.append("      " + g.xml(f"mat_{g.name}", obj.friction))
    xyaxes = " ".join(f"{v:.9g}" for v in look_at_xyaxes(camera.pos, camera.target))
    cx, cy = TABLE_CENTRE_XY
    hx, hy = TABLE_HALF_EXTENT
    offw, offh = max(camera.width, 640), max(camera.height, 480)
    xml = f"""<mujoco model="jaxreorient_{obj.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="{offw}" offheight="{offh}"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.05 0.05 0.05"/>
    <map znear="0.01" zfar="20"/>
    <quality shadowsize="0" numslices="96" numstacks="32"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.6 0.65" rgb2="0.2 0.22 0.25" width="64" height="64"/>
    <material name="table" rgba="0.72 0.66 0.58 1" specular="0.05"/>
    {chr(10).join('    ' + t for t in tex_xml).strip()}
  </asset>
  <worldbody>
    <light name="key" pos="0.9 -0.6 1.8" dir="-0.3 0.4 -1" diffuse="0.45 0.45 0.45" castshadow="false"/>
    <light name="fill" pos="0.3 0.8 1.5" dir="0.1 -0.5 -1" diffuse="0.25 0.25 0.25" castshadow="false"/>
    <geom name="table" type="plane" pos="{cx} {cy} 0" size="{hx} {hy} 0.05" material="table" friction="0.9 0.02 0.002"/>
    <geom name="table_apron" type="box" pos="{cx} {cy} -0.033" size="{hx} {hy} 0.03" rgba="0.5 0.42 0.34 1" contype="0" conaffinity="0"/>
    <camera name="{CAMERA_NAME}" pos="{' '.join(f'{v:.9g}' for v in camera.pos)}" xyaxes="{xyaxes}" fovy="{camera.fovy_deg}"/>
    {arm_mod.arm_body_xml()}
    <body name="{OBJECT_BODY}" pos="{cx} {cy} 0.5">
      <freejoint name="object_free"/>
{chr(10).join(obj_geoms)}
    </body>
  </worldbody>
  <equality>
    <!-- Near-hard (solimp): with MuJoCo's default impedance the fingers' squeeze (about 12 N each)
         turned a 10 g box up to 20 degrees in the welded hand. -->
    <weld name="grasp" body1="hand" body2="{OBJECT_BODY}" active="false" solref="0.004 1" solimp="0.999 0.9999 0.001"/>
  </equality>
  <actuator>
    {arm_mod.arm_actuators_xml()}
  </actuator>
</mujoco>
"""
    return xml, assets

"""The default 7-DoF arm: the Franka Panda's published kinematics, written in MJCF from primitives.

Each body follows Franka's modified Denavit-Hartenberg parameters (per joint i: ``a_{i-1}``,
``d_i``, ``alpha_{i-1}``), so the fixed transform to body i is ``RotX(alpha) @ Trans(a, 0, d)``
and joint i turns about the body's z axis. The hand sits on the flange turned -45 degrees about
z, as Franka's hand does, and the end-effector site ``ee`` is at the fingertip centre with

* x along the handle axis to be grasped (perpendicular to the closing direction),
* y along the approach direction (out of the palm),
* z = x cross y, the finger closing direction,

the fingers reaching 15 mm beyond it (so that at a grasp they hold the handle's first 15 mm),

so that the grasp frame G_f of an object and the ``ee`` site coincide at the grasp (paper IV-A).
The links, the hand and the fingers collide with the table and the object (``contype`` 2,
``conaffinity`` 1: not with each other); the base (``link0``), bolted to the table, does not. The
planner covers the same colliding geoms with spheres (:func:`jaxreorient.planning.collision.with_spheres`),
and the simulation logs and judges their contacts (:mod:`sim.execution`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["default_arm", "PANDA_DH", "PANDA_LIMITS", "PANDA_HOME", "BASE_BODY", "EE_SITE", "arm_body_xml", "arm_mjcf", "joint_names",
           "FINGER_JOINTS", "FINGER_OPEN"]

# (a_{i-1}, d_i, alpha_{i-1}) in metres / radians; the last row is the flange.
PANDA_DH = np.array(
    [
        [0.0, 0.333, 0.0],
        [0.0, 0.0, -np.pi / 2],
        [0.0, 0.316, np.pi / 2],
        [0.0825, 0.0, np.pi / 2],
        [-0.0825, 0.384, -np.pi / 2],
        [0.0, 0.0, np.pi / 2],
        [0.088, 0.0, np.pi / 2],
        [0.0, 0.107, 0.0],
    ]
)
PANDA_LIMITS = np.array(
    [
        [-2.8973, 2.8973],
        [-1.7628, 1.7628],
        [-2.8973, 2.8973],
        [-3.0718, -0.0698],
        [-2.8973, 2.8973],
        [-0.0175, 3.7525],
        [-2.8973, 2.8973],
    ]
)
# A retracted configuration that keeps the arm out of the camera's view of the workspace.
PANDA_HOME = np.array([0.0, -0.6, 0.0, -2.6, 0.0, 2.0, np.pi / 4])
HAND_TO_TCP = 0.1034  # metres from the flange to the fingertip centre (Franka hand)
FINGER_OPEN = 0.04  # metres each finger slides open (an 8 cm gap)
# The fingers (from 0.0584 m on the hand) reach 15 mm past the TCP: at a grasp with the TCP on the
# handle's surface (G_f) the pads hold the handle's top 15 mm, not just graze its edge (and a 3 cm handle
# lying on the table keeps them 15 mm clear of it).
FINGER_HALF_LENGTH = 0.5 * (HAND_TO_TCP + 0.015 - 0.0584)
FINGER_JOINTS = ("finger_left", "finger_right")
FINGER_FRICTION = "1.2 0.02 0.001"
ARM_CONTYPE, ARM_CONAFFINITY = 2, 1  # collide with the table and the object (1, 1), not with each other
BASE_BODY = "link0"
EE_SITE = "ee"


def joint_names() -> list[str]:
    return [f"joint{i}" for i in range(1, 8)]


def _f(v) -> str:
    return " ".join(f"{float(x):.10g}" for x in np.atleast_1d(v))


def _body_frame(a: float, d: float, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Position and wxyz quaternion of RotX(alpha) @ Trans(a, 0, d)."""
    pos = np.array([a, -d * np.sin(alpha), d * np.cos(alpha)])
    quat_wxyz = np.array([np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0])
    return pos, quat_wxyz


def arm_body_xml(base_pos=(0.0, 0.0, 0.0), rgba_link="0.92 0.92 0.95 1", rgba_joint="0.25 0.25 0.3 1") -> str:
    """The arm as a ``<body name="link0">`` MJCF fragment (to place inside ``<worldbody>``)."""
    base_geom = 'contype="0" conaffinity="0" group="1"'
    geom = f'contype="{ARM_CONTYPE}" conaffinity="{ARM_CONAFFINITY}" group="1"'
    finger = f'{geom} condim="4" friction="{FINGER_FRICTION}"'
    lines = [f'<body name="{BASE_BODY}" pos="{_f(base_pos)}">',
             f'  <geom type="cylinder" size="0.09 0.02" pos="0 0 0.02" rgba="{rgba_joint}" {base_geom}/>']
    child_pos = [_body_frame(*PANDA_DH[i])[0] for i in range(8)]
    # link0 carries the column up to joint 1.
    lines.append(f'  <geom type="capsule" fromto="0 0 0.02 {_f(child_pos[0])}" size="0.06" rgba="{rgba_link}" {base_geom}/>')
    depth = 1
    for i in range(7):
        pos, quat = _body_frame(*PANDA_DH[i])
        lo, hi = PANDA_LIMITS[i]
        ind = "  " * depth
        lines.append(f'{ind}<body name="link{i + 1}" pos="{_f(pos)}" quat="{_f(quat)}" gravcomp="1">')
        lines.append(f'{ind}  <joint name="joint{i + 1}" type="hinge" axis="0 0 1" range="{lo} {hi}" '
                     f'damping="5" armature="0.1"/>')
        lines.append(f'{ind}  <geom name="link{i + 1}_housing" type="cylinder" size="0.055 0.06" rgba="{rgba_joint}" {geom}/>')
        nxt = child_pos[i + 1]
        if np.linalg.norm(nxt) > 1e-6:
            lines.append(f'{ind}  <geom name="link{i + 1}_link" type="capsule" fromto="0 0 0 {_f(nxt)}" size="0.05" '
                         f'rgba="{rgba_link}" {geom}/>')
        depth += 1
    ind = "  " * depth
    # Flange, then the hand turned -45 degrees about z like Franka's.
    c, s = np.cos(-np.pi / 8), np.sin(-np.pi / 8)
    lines += [
        f'{ind}<body name="hand" pos="{_f(child_pos[7])}" quat="{_f([c, 0, 0, s])}">',
        f'{ind}  <geom name="hand_flange" type="cylinder" size="0.04 0.01" pos="0 0 0.01" rgba="{rgba_joint}" {geom}/>',
        f'{ind}  <geom name="hand_palm" type="box" size="0.025 0.1 0.03" pos="0 0 0.05" rgba="{rgba_link}" {geom}/>',
        # ee: x = hand x, y = hand z (approach), z = -hand y (closing): RotX(+90 deg).
        f'{ind}  <site name="{EE_SITE}" pos="0 0 {HAND_TO_TCP}" quat="{_f([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])}" '
        f'size="0.01" rgba="1 0 0 1" group="3"/>',
        f'{ind}  <body name="finger_left" pos="0 0 0.0584">',
        f'{ind}    <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_OPEN}" damping="10" armature="0.01"/>',
        f'{ind}    <geom name="finger_left_pad" type="box" size="0.01 0.008 {_f(FINGER_HALF_LENGTH)}" pos="0 0.008 {_f(FINGER_HALF_LENGTH)}" rgba="{rgba_joint}" {finger}/>',
        f'{ind}  </body>',
        f'{ind}  <body name="finger_right" pos="0 0 0.0584">',
        f'{ind}    <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_OPEN}" damping="10" armature="0.01"/>',
        f'{ind}    <geom name="finger_right_pad" type="box" size="0.01 0.008 {_f(FINGER_HALF_LENGTH)}" pos="0 -0.008 {_f(FINGER_HALF_LENGTH)}" rgba="{rgba_joint}" {finger}/>',
        f'{ind}  </body>',
        f'{ind}</body>',
    ]
    for d in range(depth - 1, -1, -1):
        lines.append("  " * d + "</body>")
    return "\n".join(lines)


def arm_actuators_xml(kp: float = 4000.0, kv: float = 400.0) -> str:
    """Position actuators for the 7 joints and the two fingers."""
    out = []
    for i in range(7):
        lo, hi = PANDA_LIMITS[i]
        out.append(f'<position name="act{i + 1}" joint="joint{i + 1}" kp="{kp}" kv="{kv}" ctrlrange="{lo} {hi}"/>')
    for f in FINGER_JOINTS:  # about 20 N of squeeze on a 6 cm handle, within the Franka hand's 70 N
        out.append(f'<position name="act_{f}" joint="{f}" kp="600" kv="20" ctrlrange="0 {FINGER_OPEN}" forcerange="-70 70"/>')
    return "\n".join(out)


def default_arm(collision: bool = True):
    """The default arm's kinematics (:class:`jaxreorient.Arm`), read from the same MJCF the simulation
    runs, with its collision spheres (:func:`jaxreorient.planning.collision.with_spheres`) unless
    ``collision`` is False."""
    from jaxreorient.kinematics import Arm

    xml = arm_mjcf()
    arm = Arm.from_mjcf(xml, BASE_BODY, EE_SITE)
    if not collision:
        return arm
    from jaxreorient.planning.collision import with_spheres

    return with_spheres(arm, xml)


def arm_mjcf() -> str:
    """A standalone MJCF model holding only the arm (for kinematics checks and other libraries)."""
    return (
        '<mujoco model="panda_primitives">\n<compiler angle="radian" autolimits="true"/>\n'
        "<worldbody>\n" + arm_body_xml() + "\n</worldbody>\n"
        "<actuator>\n" + arm_actuators_xml() + "\n</actuator>\n</mujoco>\n"
    )

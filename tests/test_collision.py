"""The arm's collision spheres against MuJoCo's own geometry: distances (``mj_geomDistance``) and
contacts (``mj_forward`` + ``data.contact``) on the same configurations, near and far from contact."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from jaxreorient.geometry import quat_wxyz_from_matrix
from jaxreorient.planning import collision
from jaxreorient.planning.collision import ArmSpheres, clearances_jit
from sim import arm as arm_mod
from sim.objects import make_object
from sim.scene import CameraConfig, build_scene_xml

TOL_M = 2e-4  # float32 sphere centres through seven joints, and MuJoCo's convex-pair solver


@pytest.fixture(scope="module")
def arm():
    return arm_mod.default_arm()


def test_geom_type_constants():
    assert (collision._SPHERE, collision._CAPSULE, collision._CYLINDER, collision._BOX) == (
        int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE),
        int(mujoco.mjtGeom.mjGEOM_CYLINDER), int(mujoco.mjtGeom.mjGEOM_BOX))


def test_spheres_cover_the_colliding_geoms(arm):
    m = mujoco.MjModel.from_xml_string(arm_mod.arm_mjcf())
    colliding = {m.geom(g).name for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]}
    s = arm.spheres
    assert set(s.geom_names) == colliding
    assert "link0" not in " ".join(s.geom_names)  # the base is bolted to the table
    names = np.array(s.geom_names)
    gripper = np.asarray(s.gripper)
    assert set(names[gripper]) == {"hand_flange", "hand_palm", "finger_left_pad", "finger_right_pad"}
    radii, table = np.asarray(s.radii), np.asarray(s.table)
    point = radii == 0
    assert np.all(radii[~point] > 0) and np.all(np.asarray(s.excess_m) >= 0)
    # Boxes meet the table by their corners and cylinders by their rims (points of radius 0),
    # capsules by their spheres.
    kinds = {m.geom(g).name: int(m.geom_type[g]) for g in range(m.ngeom) if m.geom(g).name in colliding}
    by_points = {n for n, k in kinds.items() if k in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER)}
    assert {"hand_palm", "finger_left_pad", "finger_right_pad", "hand_flange"} <= by_points
    assert set(names[point]) == by_points and np.all(table[point])
    assert not np.any(table[~point & np.isin(names, list(by_points))]) and np.all(table[~np.isin(names, list(by_points))])


@pytest.mark.parametrize("seed", [0, 1])
def test_clearances_agree_with_mujoco(arm, bbox_scene_model, seed):
    """Each geom's smallest sphere clearance lies between MuJoCo's signed distance minus the geom's
    stated excess and that distance: conservative, by at most the model's margin."""
    rng = np.random.default_rng(seed)
    spec = make_object("drill").spec
    m = bbox_scene_model(spec)
    d = mujoco.MjData(m)
    table, box = m.geom("table").id, m.geom("bbox").id
    obj_body = m.body("object").id
    qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in arm_mod.joint_names()])
    fadr = [m.jnt_qposadr[m.joint(n).id] for n in arm_mod.FINGER_JOINTS]
    oadr = m.jnt_qposadr[m.body_jntadr[obj_body]]
    names = np.array(arm.spheres.geom_names)
    excess = np.asarray(arm.spheres.excess_m)
    geoms = {n: m.geom(n).id for n in dict.fromkeys(names)}
    lo, hi = arm_mod.PANDA_LIMITS.T
    B = 24
    qs = rng.uniform(lo, hi, size=(B, 7))
    qs[: B // 2] = np.clip(arm_mod.PANDA_HOME + rng.normal(0, 0.6, size=(B // 2, 7)), lo, hi)
    T_objs, dist = [], np.full((B, len(geoms), 2), np.nan)
    contacts = np.zeros((B, len(geoms), 2), bool)
    for b, q in enumerate(qs):
        d.qpos[:] = m.qpos0
        d.qpos[qadr] = q
        d.qpos[fadr] = rng.uniform(0, arm_mod.FINGER_OPEN, size=2)
        mujoco.mj_kinematics(m, d)
        # The box near a random arm geom, from touching distance to 15 cm off, at a random turn.
        target = d.geom_xpos[geoms[rng.choice(list(geoms))]] + rng.normal(0, 0.08, 3)
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, quat)
        R = R.reshape(3, 3)
        t = target - R @ (0.5 * spec.bbox_size)
        d.qpos[oadr:oadr + 3], d.qpos[oadr + 3:oadr + 7] = t, quat
        mujoco.mj_forward(m, d)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        T_objs.append(T)
        for i, g in enumerate(geoms.values()):
            for j, other in enumerate((table, box)):
                dist[b, i, j] = mujoco.mj_geomDistance(m, d, g, other, 10.0, None)
        for c in d.contact[: d.ncon]:
            pair = {int(c.geom1), int(c.geom2)}
            for i, g in enumerate(geoms.values()):
                for j, other in enumerate((table, box)):
                    contacts[b, i, j] |= pair == {g, other}
    c_table, c_box = clearances_jit(arm, np.asarray(qs, np.float32), np.eye(4, dtype=np.float32),
                                    np.asarray(T_objs, np.float32), np.asarray(spec.bbox_size, np.float32))
    ours = np.stack([np.stack([np.asarray(c)[:, names == n].min(axis=1) for n in geoms], 1) for c in (c_table, c_box)], -1)
    ex = np.array([excess[names == n].max() for n in geoms])[None, :, None]
    finger = np.array(["finger" in n for n in geoms])[None, :, None]
    # A finger's spheres cover its whole stroke, so they may lie its stroke nearer than the finger.
    ex = ex + np.where(finger, arm_mod.FINGER_OPEN, 0.0)
    apart = dist >= 0
    assert np.all(ours[apart] <= dist[apart] + TOL_M)
    # The palm, a box, meets the table by its corners: exactly MuJoCo's distance (the fingers' points
    # cover their whole stroke, so theirs is a bound); a cylinder by its circumscribed rims, at most
    # radius * (1 / cos(pi / 12) - 1) below it.
    palm = (np.array(list(geoms)) == "hand_palm")[None, :].repeat(B, 0)
    np.testing.assert_allclose(ours[..., 0][palm], dist[..., 0][palm], atol=TOL_M)
    for i, n in enumerate(geoms):
        if m.geom_type[geoms[n]] == mujoco.mjtGeom.mjGEOM_CYLINDER:
            slack = m.geom_size[geoms[n]][0] * (1 / np.cos(np.pi / 12) - 1)
            assert np.all(ours[:, i, 0] >= dist[:, i, 0] - slack - TOL_M), n
    assert np.all(ours[apart] >= (dist - ex - TOL_M)[apart])
    assert np.all(ours[~apart] < TOL_M)  # touching in MuJoCo: colliding here
    assert np.all(ours[contacts] < TOL_M)
    assert contacts.any() and (~apart).any() and (apart & (dist < 0.05)).any()  # near contact was sampled


@pytest.mark.parametrize("name", ["drill", "juice_box"])
def test_real_object_contacts_are_caught(arm, name):
    """Against the real object's geoms (inside its box), every MuJoCo contact is a collision here."""
    rng = np.random.default_rng(3)
    obj = make_object(name)
    xml, assets = build_scene_xml(obj, CameraConfig(width=64, height=64))
    m = mujoco.MjModel.from_xml_string(xml, assets)
    d = mujoco.MjData(m)
    qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in arm_mod.joint_names()])
    oadr = m.jnt_qposadr[m.body_jntadr[m.body("object").id]]
    obj_geoms = set(np.flatnonzero(m.geom_bodyid == m.body("object").id).tolist()) | {m.geom("table").id}
    arm_geoms = {m.geom(n).id for n in arm.spheres.geom_names}
    lo, hi = arm_mod.PANDA_LIMITS.T
    qs = np.clip(arm_mod.PANDA_HOME + rng.normal(0, 0.8, size=(16, 7)), lo, hi)
    T = obj.spec.T_world_obj_nominal
    hits = []
    for q in qs:
        d.qpos[:] = m.qpos0
        d.qpos[qadr] = q
        d.qpos[oadr:oadr + 3] = T[:3, 3]
        d.qpos[oadr + 3:oadr + 7] = quat_wxyz_from_matrix(T[:3, :3], xp=np)
        mujoco.mj_forward(m, d)
        hits.append(any({int(c.geom1), int(c.geom2)} & arm_geoms and {int(c.geom1), int(c.geom2)} & obj_geoms
                        for c in d.contact[: d.ncon]))
    c_table, c_box = clearances_jit(arm, np.asarray(qs, np.float32), np.eye(4, dtype=np.float32),
                                    np.asarray([T] * len(qs), np.float32), np.asarray(obj.spec.bbox_size, np.float32))
    ours = np.minimum(np.asarray(c_table).min(1), np.asarray(c_box).min(1)) < TOL_M
    assert np.all(ours[np.array(hits)])


def test_bad_model_is_one_clear_error(arm):
    with pytest.raises(ValueError, match="no joint"):
        ArmSpheres.from_mjcf("<mujoco><worldbody><body name='link0'/></worldbody></mujoco>", arm)
    with pytest.raises(ValueError, match="sphere_size_m"):
        ArmSpheres.from_mjcf(arm_mod.arm_mjcf(), arm, sphere_size_m=0.0)

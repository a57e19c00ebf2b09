"""An independent check of the planner's feasibility decisions on random poses: every candidate the
planner solved is re-judged without its kernels: the waypoints' hand poses by MuJoCo's FK
(``mj_kinematics``) against targets derived here from the object's poses, collisions by MuJoCo's
distances and contacts along the same joint path, the arm's height by MuJoCo's joint anchors, and
standing by the predicted pose's own box geometry."""

from __future__ import annotations

import jax
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxreorient.planning import PlanFailure, PlannerConfig, plan_reorientation
from sim import arm as arm_mod
from sim.objects import make_object

F = PlanFailure
TOL_M = 2e-4


@pytest.fixture(scope="module")
def arm():
    return arm_mod.default_arm()


def _rot_err(R_a, R_b) -> float:
    return float(np.arccos(np.clip((np.trace(R_a.T @ R_b) - 1) / 2, -1, 1)))


def _stands(spec, R_world_obj) -> bool:
    """Whether the box rests on a face of S: the object axis (+-x, +-y, +-z) pointing most nearly up
    is a condition of S, within the spec's tolerance (the bottom face is the one opposite it)."""
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    up = axes[np.argmax((R_world_obj @ axes.T)[2])]
    tilt = np.arccos(np.clip((R_world_obj @ up)[2], -1, 1))
    in_s = any(np.allclose(up, a, atol=1e-6) for a in spec.standing_axes_obj)
    return bool(in_s and tilt <= spec.standing_tol_rad)


def _pivot_problem(spec, rng):
    """A juice box on its end face at a random heading and place, with its pivot grasp as G_f and the
    pivot's axis as the roll axis (what the loop's policy plans): spec, config, pose, goal."""
    import dataclasses

    from jaxreorient.loop import pivot_grasps
    from jaxreorient.spec import rotation_taking

    R = Rotation.from_rotvec(rng.uniform(-np.pi, np.pi) * np.array([0.0, 0.0, 1.0])).as_matrix() @ rotation_taking(
        np.array([rng.choice([-1.0, 1.0]), 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    T0 = np.eye(4)
    T0[:3, :3] = R
    T0[:2, 3] = np.array([rng.uniform(0.42, 0.62), rng.uniform(-0.15, 0.15)]) - (R @ (0.5 * spec.bbox_size))[:2]
    T0[2, 3] = -(spec.bbox_corners_obj() @ R.T)[:, 2].min()
    grasps = pivot_grasps(spec, R, 0, np.deg2rad(5.0))
    g = grasps[int(rng.integers(len(grasps)))]
    cfg = PlannerConfig(turn_axes_obj=tuple(map(tuple, g.turn_axes_obj)), alternative_grasps_deg=())
    R_goal = R @ Rotation.from_rotvec(g.angle * g.axis_obj).as_matrix()
    return dataclasses.replace(spec, T_obj_grasp=g.T_obj_grasp), cfg, T0, R_goal


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("problem", ["handle", "pivot"])
def test_feasibility_decisions_agree_with_mujoco(arm, bbox_scene_model, seed, problem):
    """``handle``: the drill from resting poses of S with G_f and the object's axes; ``pivot``: the
    juice box on an end face with a pivot grasp, Algorithm 1 turning about the pivot's axes."""
    rng = np.random.default_rng(seed)
    obj = make_object("drill" if problem == "handle" else "juice_box")
    spec = obj.spec
    cfg = PlannerConfig()
    m = bbox_scene_model(spec)
    d = mujoco.MjData(m)
    qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in arm_mod.joint_names()])
    fadr = [m.jnt_qposadr[m.joint(n).id] for n in arm_mod.FINGER_JOINTS]
    oadr = m.jnt_qposadr[m.body_jntadr[m.body("object").id]]
    ee = m.site(arm_mod.EE_SITE).id
    table, box = m.geom("table").id, m.geom("bbox").id
    names = np.array(arm.spheres.geom_names)
    geoms = {n: m.geom(n).id for n in dict.fromkeys(names)}
    gripper = {n: bool(np.asarray(arm.spheres.gripper)[names == n][0]) for n in geoms}
    # How much nearer than its geom each geom's spheres may lie (a finger's cover its whole stroke).
    excess = {n: float(np.asarray(arm.spheres.excess_m)[names == n].max()) + arm_mod.FINGER_OPEN * ("finger" in n)
              for n in geoms}
    joints = [m.joint(n).id for n in arm_mod.joint_names()]
    W = cfg.num_waypoints
    S, S_transit = cfg.collision_substeps, cfg.collision_transit_substeps
    checked = {f: 0 for f in ("ik", "ik_failed", "collision", "standing", "flagged")}
    # Two problems, and more (up to six) until some path has been solved and checked as a whole:
    # a path that misses a waypoint gets no path checks to compare.
    for trial in range(6):
        if trial >= 2 and checked["collision"] > 0:
            break
        if problem == "handle":
            cond = int(rng.integers(len(spec.standing_axes_obj)))
            T0 = spec.resting_pose(cond, yaw=rng.uniform(-np.pi, np.pi), xy=(rng.uniform(0.42, 0.62), rng.uniform(-0.15, 0.15)))
            R_goal = None
        else:
            spec, cfg, T0, R_goal = _pivot_problem(obj.spec, rng)
        res = plan_reorientation(arm, spec, T0, jax.random.key(seed * 10 + trial), cfg, R_world_obj_goal=R_goal,
                                 q_start=arm_mod.PANDA_HOME)
        tab = res.table
        for lv, ax in np.ndindex(tab.failure.shape):
            f = int(tab.failure[lv, ax])
            if f == int(F.SKIPPED):
                continue
            T_objs = np.asarray(tab.T_world_obj[lv, ax], np.float64)
            # Standing, by the predicted placement's own geometry.
            assert _stands(spec, T_objs[cfg.num_waypoints - 2, :3, :3]) == (not f & F.NOT_STANDING), (lv, ax, f)
            checked["standing"] += 1
            if f & (F.NOT_EVALUATED | F.NOT_STANDING | F.LIFT_OUT_OF_RANGE):
                continue  # the lazy search solved no IK for it
            q = np.asarray(tab.q[lv, ax], np.float64)
            # Hand targets from the object's poses: G_f, backed off along its y at pregrasp and retreat.
            T_targets = T_objs @ spec.T_obj_grasp
            for w in (0, W - 1):
                T_targets[w, :3, 3] -= cfg.approach_m * T_targets[w, :3, 1]
            pos_err, rot_err, low = [], [], []
            for w in range(W):
                d.qpos[:] = m.qpos0
                d.qpos[qadr] = q[w]
                mujoco.mj_kinematics(m, d)
                pos_err.append(np.linalg.norm(d.site_xpos[ee] - T_targets[w, :3, 3]))
                rot_err.append(_rot_err(d.site_xmat[ee].reshape(3, 3), T_targets[w, :3, :3]))
                low.append(min([d.xanchor[j][2] for j in joints[1:]] + [d.site_xpos[ee][2]]))
            pos_err, rot_err = np.array(pos_err), np.array(rot_err)
            lo, hi = arm_mod.PANDA_LIMITS.T
            ik_ok = (np.all(pos_err <= cfg.ik.pos_tol) and np.all(rot_err <= cfg.ik.rot_tol)
                     and np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6))
            near = (np.any(np.abs(pos_err - cfg.ik.pos_tol) < 0.05 * cfg.ik.pos_tol)
                    or np.any(np.abs(rot_err - cfg.ik.rot_tol) < 0.05 * cfg.ik.rot_tol))
            if not near:  # float32 IK against float64 FK: a waypoint on the tolerance may go either way
                assert ik_ok == (not f & F.IK_FAILED), (lv, ax, f, pos_err.max(), rot_err.max())
                checked["ik"] += 1
            if f & F.IK_FAILED:
                # A path that misses a waypoint is not solved past it, nor checked as a whole path.
                assert not f & (F.JOINT_JUMP | F.ARM_BELOW_TABLE | F.COLLISION), (lv, ax, f)
                checked["ik_failed"] += 1
                continue
            assert (np.max(np.abs(np.diff(q, axis=0))) > cfg.max_joint_step) == bool(f & F.JOINT_JUMP)
            if abs(min(low) - cfg.table_margin_m) > 1e-4:
                assert (min(low) < cfg.table_margin_m) == bool(f & F.ARM_BELOW_TABLE)
            # Collisions along the joint path, as the docs state it: from PANDA_HOME through every
            # waypoint and back, S linear steps a segment (S_transit from home and back home); the
            # object before the grasp as it lies, carried with the hand from the grasp to the place,
            # as placed after; the gripper meets the box only from home to the pregrasp and from the
            # retreat home.
            nodes = np.concatenate([arm_mod.PANDA_HOME[None], q, arm_mod.PANDA_HOME[None]])
            hit, nearest = False, np.inf
            for seg in range(W + 1):
                n = S_transit if seg in (0, W) else S
                for t in ([0.0] if seg == 0 else []) + list(np.arange(1, n + 1) / n):
                    qc = nodes[seg] + t * (nodes[seg + 1] - nodes[seg])
                    d.qpos[:] = m.qpos0
                    d.qpos[qadr] = qc
                    d.qpos[fadr] = arm_mod.FINGER_OPEN
                    mujoco.mj_kinematics(m, d)
                    if 2 <= seg <= W - 2:
                        T_ee = np.eye(4)
                        T_ee[:3, :3], T_ee[:3, 3] = d.site_xmat[ee].reshape(3, 3), d.site_xpos[ee]
                        T_obj = T_ee @ np.linalg.inv(spec.T_obj_grasp)
                    else:
                        T_obj = T_objs[W - 2] if seg >= W - 1 else T_objs[0]
                    d.qpos[oadr:oadr + 3] = T_obj[:3, 3]
                    quat = np.zeros(4)
                    mujoco.mju_mat2Quat(quat, T_obj[:3, :3].flatten())
                    d.qpos[oadr + 3:oadr + 7] = quat
                    mujoco.mj_forward(m, d)
                    gripper_meets_box = seg == 0 or seg == W or (seg == W - 1 and t == 1.0)
                    for n, g in geoms.items():
                        for other in (table, box):
                            if other == box and gripper[n] and not gripper_meets_box:
                                continue
                            dist = mujoco.mj_geomDistance(m, d, g, other, 10.0, None)
                            nearest = min(nearest, dist - excess[n])
                            hit |= dist < 0
                    pairs = [{int(c.geom1), int(c.geom2)} for c in d.contact[: d.ncon]]
                    hit |= any(p & {table} and p & set(geoms.values()) for p in pairs)
            if hit:
                assert f & F.COLLISION, (lv, ax, f, nearest)
            if f & F.COLLISION:  # flagged: some geom lies within the margin, up to its spheres' excess
                assert nearest < cfg.collision_margin_m + TOL_M, (lv, ax, nearest)
            checked["collision"] += 1
            checked["flagged"] += bool(f & F.COLLISION)
    print(checked)
    assert checked["standing"] > 0 and checked["collision"] > 0 and checked["ik"] > 0


# The pregrasp of an executed plan of Table II Case 2 (juice box, drop 38) whose transit from home
# brought the hand's palm onto the table, with the planner's check then at 4 steps per transit.
_PREGRASP_TOUCHING = np.array([-1.34598, 1.65316, 1.69641, -2.21805, -1.56103, 1.42102, -1.00286])


def test_transits_are_checked_densely_enough(arm, bbox_scene_model):
    """MuJoCo's distances along 256 linear steps of that transit find an arm geom below the table;
    the planner's check at the default transit steps flags it (at the former 4 it did not)."""
    import jax.numpy as jnp

    from jaxreorient.planning.collision import path_clearance

    spec = make_object("juice_box").spec
    m = bbox_scene_model(spec)
    d = mujoco.MjData(m)
    qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in arm_mod.joint_names()])
    table = m.geom("table").id
    geoms = [m.geom(n).id for n in dict.fromkeys(arm.spheres.geom_names)]
    nearest = np.inf
    for t in np.linspace(0.0, 1.0, 257):
        d.qpos[:] = m.qpos0
        d.qpos[qadr] = arm_mod.PANDA_HOME + t * (_PREGRASP_TOUCHING - arm_mod.PANDA_HOME)
        mujoco.mj_forward(m, d)
        nearest = min(nearest, min(mujoco.mj_geomDistance(m, d, g, table, 10.0, None) for g in geoms))
    assert nearest < 0.0, nearest
    cfg = PlannerConfig()
    W = cfg.num_waypoints
    # Every waypoint at the pregrasp (only the transits move), the object far away (only the table counts).
    q = jnp.asarray(np.tile(_PREGRASP_TOUCHING, (W, 1)), jnp.float32)
    T_objs = np.tile(np.eye(4), (W, 1, 1))
    T_objs[:, 0, 3] = 5.0
    args = (arm, jnp.eye(4), jnp.asarray(arm_mod.PANDA_HOME, jnp.float32), q, jnp.asarray(T_objs, jnp.float32),
            jnp.asarray(spec.T_obj_grasp, jnp.float32), jnp.asarray(spec.bbox_size, jnp.float32), cfg.collision_substeps)
    table_now, _, _ = path_clearance(*args, cfg.collision_transit_substeps)
    table_before, _, _ = path_clearance(*args, 4)
    assert float(table_now) < cfg.collision_margin_m < float(table_before), (float(table_now), float(table_before))

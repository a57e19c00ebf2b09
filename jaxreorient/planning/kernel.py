"""The planner's kernels: Generate and Evaluate of Algorithm 1 (paper V-B, V-C) for one candidate,
and one pose's whole table of candidates (every axis and halving level) with the lazy search.

*Generate* turns one candidate (axis, angle) into an arm plan. With the object at ``T_world_obj``
and the hand's frame coinciding with the grasp frame G_f, the waypoints are

``pregrasp`` (G_f backed off along its approach axis y) -> ``grasp`` -> ``lift`` (straight up) ->
``rotate_1 .. rotate_k`` (the object turned about its own axis through the grasp point, in k equal
steps, still lifted) -> ``place`` (lowered until its bounding box touches the table) ->
``retreat`` (backed off along the approach axis again).

Every waypoint is solved by the batched IK, warm-started from the previous one. A plan is
executable when every waypoint solves inside the joint limits, no joint jumps more than
``max_joint_step`` between waypoints (no configuration flips), no joint anchor of the arm goes
below the table, the lift needed to turn the object clear of the table is within reach, and (for
an arm with collision spheres) the arm keeps clear of the table and the object's bounding box at
every waypoint and between them (:mod:`jaxreorient.planning.collision`).
*Evaluate* accepts it when the object's final orientation stands in the standing set S.

Kernels work on one problem; :func:`plan_many` is the thin ``vmap`` over poses. The settings come
as ``static`` (:meth:`PlannerConfig.static`) and traced ``p`` (:meth:`PlannerConfig.traced`).
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.algorithm1 import halving_ladder, select_plan
from jaxreorient.geometry import exp_so3, make_T
from jaxreorient.kinematics import Arm, IKConfig, fk_frames, ik_along_path
from jaxreorient.planning.collision import path_clearance
from jaxreorient.planning.config import PlanFailure
from jaxreorient.spec import ObjectSpec

__all__ = ["ObjectGeometry", "PlanTable", "phase_names", "object_waypoints", "ee_waypoints", "in_standing_set", "solve_path",
           "candidate", "candidate_key", "plan_one", "plan_one_jit", "plan_many", "candidate_jit",
           "some_candidate_stands", "chosen_candidates"]


def phase_names(rotation_steps: int) -> tuple[str, ...]:
    """Waypoint phase names of a plan with ``rotation_steps`` rotation sub-steps."""
    return ("pregrasp", "grasp", "lift", *[f"rotate_{j + 1}" for j in range(rotation_steps)], "place", "retreat")



@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ObjectGeometry:
    """The parts of an :class:`ObjectSpec` the planner computes with, as arrays."""

    T_obj_grasp: jax.Array
    """(4, 4) grasp frame G_f in the object frame."""
    bbox_size: jax.Array
    """(3,) bounding-box edge lengths, metres."""
    standing_axes_obj: jax.Array
    """(M, 3) the standing set S as object axes that point up."""
    standing_tol: jax.Array
    """() radians."""

    @classmethod
    def from_spec(cls, spec: ObjectSpec, dtype=None, host: bool = False) -> "ObjectGeometry":
        """The arrays of ``spec`` in ``dtype``: JAX arrays, or numpy ones with ``host`` (a jitted call
        then moves them to the device in its C++ dispatch, much faster than ``jnp.asarray`` each)."""
        dtype = dtype or (jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
        conv = (lambda x: np.asarray(x, dtype)) if host else (lambda x: jnp.asarray(x, dtype))
        return cls(
            T_obj_grasp=conv(spec.T_obj_grasp), bbox_size=conv(spec.bbox_size),
            standing_axes_obj=conv(spec.standing_axes_obj), standing_tol=conv(spec.standing_tol_rad),
        )



@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlanTable:
    """Every candidate of one pose's search: arrays of shape (L, 3, ...) for level x axis."""

    angle: jax.Array
    """(L, 3) rotation angle about each axis at each level, radians."""
    failure: jax.Array
    """(L, 3) int32 :class:`PlanFailure` flags (0: feasible)."""
    q: jax.Array
    """(L, 3, W, n) joint waypoints."""
    T_world_obj: jax.Array
    """(L, 3, W, 4, 4) object pose at each waypoint (the predicted outcome is at ``place``)."""
    lift_m: jax.Array
    """(L, 3) lift height used, metres."""



def object_waypoints(T_world_obj0, geom: ObjectGeometry, axis, angle, p, k: int):
    """Object poses (W, 4, 4) along a candidate, the lift used, and whether that lift is in range."""
    dtype = T_world_obj0.dtype
    R0, t0 = T_world_obj0[:3, :3], T_world_obj0[:3, 3]
    g = geom.T_obj_grasp[:3, 3]
    p_grasp = R0 @ g + t0  # the pivot: the hand turns the object about its own axis through G_f
    e = p["turn_axes"].astype(dtype)[axis]  # the object's own axis (rows of PlannerConfig.turn_axes)
    thetas = angle * jnp.arange(k + 1, dtype=dtype) / k
    R_turn = exp_so3(thetas[:, None] * e)  # (k+1, 3, 3) about the object's own axis
    R_k = R0 @ R_turn
    t_k = p_grasp - jnp.einsum("kij,j->ki", R_k, g)
    corners = jnp.asarray(np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)]), dtype) * geom.bbox_size
    z_low = jnp.min(jnp.einsum("kj,cj->kc", R_k[:, 2, :], corners), axis=1) + t_k[:, 2]  # (k+1,)
    lift = jnp.maximum(p["lift_min_m"], jnp.max(p["air_clearance_m"] - z_low))
    lift_ok = lift <= p["max_lift_m"]
    up = jnp.array([0.0, 0.0, 1.0], dtype)
    t_lift = t_k + lift * up
    t_place = t_k[-1] + (p["place_clearance_m"] - z_low[-1]) * up
    Rs = jnp.concatenate([R0[None], R0[None], R_k, R_k[-1:], R_k[-1:]], axis=0)
    ts = jnp.concatenate([t0[None], t0[None], t_lift, t_place[None], t_place[None]], axis=0)
    return make_T(Rs, ts), lift, lift_ok



def ee_waypoints(T_world_objs, geom: ObjectGeometry, approach_m):
    """Hand targets (W, 4, 4): G_f at each waypoint, backed off along its y axis at pregrasp/retreat."""
    T = T_world_objs @ geom.T_obj_grasp
    backoff = jnp.zeros(T.shape[0], T.dtype).at[0].set(approach_m).at[-1].set(approach_m)
    return T.at[:, :3, 3].add(-backoff[:, None] * T[:, :3, 1])



def in_standing_set(R_world_obj, geom: ObjectGeometry):
    """Whether some axis of S points up within tolerance."""
    up_world = jnp.einsum("ij,mj->mi", R_world_obj, geom.standing_axes_obj)  # (M, 3)
    return jnp.any(up_world[:, 2] >= jnp.cos(geom.standing_tol))



def solve_path(arm: Arm, T_base_targets, key, q_start, ik: IKConfig, path_seeds: int, stop_at_failure: bool = False):
    """IK along one path (W, 4, 4), each waypoint warm-started from the one before -> q (W, n), ok (W,).

    Waypoint 0 is ``arm.ik`` from ``q_start`` with ``ik``; the rest go through
    :func:`~jaxreorient.kinematics.ik_along_path` with ``path_seeds`` random seeds each, every
    waypoint with its own key of ``jax.random.split(key, W)``. With ``stop_at_failure`` nothing
    is solved past the first waypoint that misses (those after it keep its q). q carries no
    derivative."""
    W = T_base_targets.shape[0]
    keys = jax.random.split(key, W)
    first = arm.ik(T_base_targets[0], keys[0], ik, q_init=q_start)
    ik_path = dataclasses.replace(ik, num_seeds=path_seeds)
    q, ok_rest = ik_along_path(arm, T_base_targets, keys, first.q, ik_path, stop_at_failure,
                               active=first.ok | (not stop_at_failure))
    return q, jnp.concatenate([first.ok[None], ok_rest])



def candidate(arm, geom, T_world_base, T_world_obj0, axis, angle, key, q_start, p, static):
    """Generate + Evaluate for ONE candidate -> failure flags (), q (W, n), T_world_obj (W, 4, 4), lift ()."""
    _, _, k, path_seeds, ik, _, _, (substeps, transit_substeps) = static
    T_objs, lift, lift_ok = object_waypoints(T_world_obj0, geom, axis, angle, p, k)
    T_base_ee = jnp.linalg.inv(T_world_base) @ ee_waypoints(T_objs, geom, p["approach_m"])
    # A path that misses a waypoint is not solved past it, and the checks of a whole path (joint
    # jumps, table, collisions) are not run on it: more than half of all candidates miss their
    # pregrasp, and solving the rest of their paths from a miss was most of the IK work
    # (scripts/ik_iterations.py).
    q, ok = solve_path(arm, T_base_ee, key, q_start, ik, path_seeds, stop_at_failure=True)
    solved = jnp.all(ok)

    def path_checks(q):
        jumps = jnp.max(jnp.abs(jnp.diff(q, axis=0))) > p["max_joint_step"]
        # Joint anchors and the hand in the world must stay above the table (joint 1 sits on the base).
        _, p_ee, _, p_joint = jax.vmap(lambda qq: fk_frames(arm, qq))(q)
        pts_base = jnp.concatenate([p_joint[:, 1:], p_ee[:, None]], axis=1)
        z_world = pts_base @ T_world_base[2, :3] + T_world_base[2, 3]
        below = jnp.min(z_world) < p["table_margin_m"]
        collides = jnp.bool_(False)
        if arm.spheres is not None and substeps > 0:
            table_c, table_grasp_c, obj_c = path_clearance(arm, T_world_base, q_start, q, T_objs, geom.T_obj_grasp,
                                                           geom.bbox_size, substeps, transit_substeps)
            collides = (jnp.minimum(table_c, obj_c) < p["collision_margin_m"]) | (table_grasp_c < p["grasp_table_margin_m"])
        return jumps, below, collides

    # A real branch where the candidate is not batched (the CPU's one-lane calls), where these
    # checks (the collision check above all) are a quarter of a candidate's time or more. Under
    # vmap it becomes a select.
    unsolved = lambda q: (jnp.bool_(False),) * 3
    jumps, below, collides = jax.lax.cond(solved, path_checks, unsolved, q)
    stands = in_standing_set(T_objs[-1, :3, :3], geom)
    F = PlanFailure
    failure = (
        jnp.where(solved, 0, int(F.IK_FAILED))
        | jnp.where(jumps, int(F.JOINT_JUMP), 0)
        | jnp.where(below, int(F.ARM_BELOW_TABLE), 0)
        | jnp.where(lift_ok, 0, int(F.LIFT_OUT_OF_RANGE))
        | jnp.where(stands, 0, int(F.NOT_STANDING))
        | jnp.where(collides, int(F.COLLISION), 0)
    ).astype(jnp.int32)
    return failure, q, T_objs, lift



def candidate_key(key, level, axis):
    """Each (level, axis) slot draws its own IK seeds, so one candidate alone sees the same seeds."""
    return jax.random.fold_in(jax.random.fold_in(key, level), axis)



def plan_one(arm, geom, T_world_base, T_world_obj0, A, key, q_start, p, static):
    axis_order, L, k, _, _, chunk, stop_at_first, _ = static
    angles, valid = halving_ladder(A, p["eps"], p["halving"], L)
    levels = jnp.repeat(jnp.arange(L), 3)
    axes = jnp.tile(jnp.arange(3), L)
    keys = jax.vmap(lambda lv, ax: candidate_key(key, lv, ax))(levels, axes)
    run = jax.vmap(lambda ax, th, kk: candidate(arm, geom, T_world_base, T_world_obj0, ax, th, kk, q_start, p, static))
    flat_angles = angles.reshape(-1)
    if chunk == 0:  # full table: every candidate solved
        failure, q, T_objs, lift = run(axes, flat_angles, keys)
    else:
        failure, q, T_objs, lift = _lazy_search(run, geom, T_world_obj0, axes, flat_angles, keys, valid.reshape(-1),
                                                p, axis_order, L, k, chunk, q_start, stop_at_first)
    failure = jnp.where(valid.reshape(-1), failure, int(PlanFailure.SKIPPED)).astype(jnp.int32)
    W, n = q.shape[1], q.shape[2]
    table = PlanTable(angle=angles, failure=failure.reshape(L, 3), q=q.reshape(L, 3, W, n),
                      T_world_obj=T_objs.reshape(L, 3, W, 4, 4), lift_m=lift.reshape(L, 3))
    found, level, axis = select_plan(table.failure == 0, valid, axis_order)
    return found, level, axis, table



def _lazy_search(run, geom, T_world_obj0, axes, flat_angles, keys, valid, p, axis_order, L, k, chunk, q_start,
                 stop_at_first: bool = True):
    """Solve IK only for analytically admissible candidates, ``chunk`` at a time in trial order, until
    one is feasible. Returns the same (failure, q, T_objs, lift) arrays as solving all of them, with
    NOT_EVALUATED where the search stopped before a candidate."""
    N = flat_angles.shape[0]
    T_objs, lift, lift_ok = jax.vmap(lambda ax, th: object_waypoints(T_world_obj0, geom, ax, th, p, k))(axes, flat_angles)
    stands = jax.vmap(lambda T: in_standing_set(T[-1, :3, :3], geom))(T_objs)
    analytic = (jnp.where(lift_ok, 0, int(PlanFailure.LIFT_OUT_OF_RANGE))
                | jnp.where(stands, 0, int(PlanFailure.NOT_STANDING))).astype(jnp.int32)
    trial = jnp.asarray([lv * 3 + a for lv in range(L) for a in axis_order], jnp.int32)  # flat index, trial order
    admissible = (valid & (analytic == 0))[trial]
    rank = jnp.cumsum(admissible) - 1
    n_adm = jnp.sum(admissible)
    failure0 = jnp.where(analytic == 0, int(PlanFailure.NOT_EVALUATED), analytic).astype(jnp.int32)
    q0 = jnp.broadcast_to(q_start, (N, T_objs.shape[1], q_start.shape[0])).astype(q_start.dtype)

    def cond(state):
        c, found, _, _ = state
        more = c * chunk < n_adm
        return (~found) & more if stop_at_first else more

    def body(state):
        c, found, failure, q = state
        r = c * chunk + jnp.arange(chunk)
        live = r < n_adm
        pos = jnp.argmax((rank[None, :] == r[:, None]) & admissible[None, :], axis=1)
        idx = trial[pos]
        f, qq, _, _ = run(axes[idx], flat_angles[idx], keys[idx])
        idx_w = jnp.where(live, idx, N)  # out of range: dropped by the scatter
        failure = failure.at[idx_w].set(f, mode="drop")
        q = q.at[idx_w].set(qq, mode="drop")
        return c + 1, found | jnp.any(live & (f == 0)), failure, q

    _, _, failure, q = jax.lax.while_loop(cond, body, (jnp.int32(0), jnp.bool_(False), failure0, q0))
    return failure, q, T_objs, lift



plan_one_jit = jax.jit(plan_one, static_argnames=("static",))



@partial(jax.jit, static_argnames=("static",))
def candidate_jit(arm, geom, T_world_base, T_world_obj0, level, axis, angle, key, q_start, p, static):
    return candidate(arm, geom, T_world_base, T_world_obj0, axis, angle, candidate_key(key, level, axis), q_start, p, static)[0]



@partial(jax.jit, static_argnames=("static",))
def plan_many(arm, geom, T_world_base, T_world_obj0, A, keys, q_start, p, static):
    return jax.vmap(lambda T, a, k: plan_one(arm, geom, T_world_base, T, a, k, q_start, p, static))(T_world_obj0, A, keys)



def some_candidate_stands(failure) -> np.ndarray:
    """(...,) whether some candidate of G_f's table(s) (..., L, 3) was tried and ends standing in S:
    the one check no grasp changes, so without such a candidate no grasp can give a plan."""
    f = np.asarray(failure)
    ok = (f != int(PlanFailure.SKIPPED)) & ((f & int(PlanFailure.NOT_STANDING)) == 0)
    return ok.reshape(*f.shape[:-2], -1).any(axis=-1)



@partial(jax.jit, static_argnames=("place",))
def chosen_candidates(table: PlanTable, T_world_obj0, found, level, axis, place: int):
    """The chosen candidate of each pose of a batch of tables (P, L, 3, ...): ``angle`` (P,),
    ``q`` (P, W, n), ``T_world_obj`` (P, W, 4, 4) and ``T_world_obj_final`` (P, 4, 4) (the ``place``
    waypoint); where nothing is ``found`` (P,) the angle is 0 and the poses are ``T_world_obj0``."""
    idx = jnp.arange(found.shape[0])
    lv, ax = jnp.maximum(level, 0), jnp.maximum(axis, 0)
    T_wps = jnp.where(found[:, None, None, None], table.T_world_obj[idx, lv, ax], T_world_obj0[:, None])
    return {"angle": jnp.where(found, table.angle[idx, lv, ax], 0.0), "q": table.q[idx, lv, ax],
            "T_world_obj": T_wps, "T_world_obj_final": T_wps[:, place]}

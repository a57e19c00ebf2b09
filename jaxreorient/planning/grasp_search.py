"""Continuous grasp search along and around the handle, by gradients through the IK (beyond the paper).

The paper's main limitation is the one predefined grasp frame G_f: when Algorithm 1 finds no plan
with it, "a new grasp frame G_f at a different location on the object" is needed. The planner
already tries a few discrete grasps turned about the handle (``PlannerConfig.alternative_grasps_deg``).
This module searches the continuous family of grasps

``T_obj_grasp(s, phi, tilt)``: the centre line of the handle (G_f's x axis, ``handle_depth_m`` inside
the surface) is followed by ``s`` metres; the frame is turned about it by ``phi`` and its approach
axis (y) is tipped along the handle by ``tilt`` (both radians): ``R = R_obj_Gf Rx(phi) Rz(tilt)``;
the origin is where the approach ray from the centre line leaves the bounding box, the convention of
:meth:`ObjectSpec.grasps_around_handle` (so ``(0, phi, 0)`` is that method's grasp for ``phi``, and
``(0, 0, 0)`` is G_f itself whenever G_f lies on the bounding box).

For one candidate re-grasp (axis, angle) of Algorithm 1 and one grasp ``theta = (s, phi, tilt)``,
the candidate's path (pregrasp ... retreat, as Generate builds it) is solved exactly as Generate
solves it: the same IK settings, the same seeds (the candidate's key in the planner), each waypoint
warm-started from the one before, the first from q_start. So whether that path passes the
planner's checks (IK, joint jumps, table, lift) is the planner's own verdict, and the
*reachability cost* measures how far it is from passing:

* ``sum_w |p_w - p_ee(q_w)|^2 + rot_weight^2 |log(R_w R_ee(q_w)^T)|^2`` with ``q_w`` the IK solution
  (the residual the IK minimises; m^2). Its gradient with respect to the targets is taken with
  ``q_w`` held fixed: at a minimiser of the residual over q that is the exact derivative of the
  optimal residual (envelope theorem), also where a target is out of reach. (:meth:`Arm.ik`'s own
  ``pos_err`` and ``rot_err`` carry no derivative, so they are not used.)
* joint-limit margins and joint jumps between consecutive waypoints (squared hinge penalties,
  rad^2, weighted by ``joint_weight_m_per_rad^2``) and the height of the arm's joints above the
  table (m^2), through ``dq_w/dx_w`` of the IK (:func:`jaxreorient.kinematics.ik_sensitivity`: the
  implicit-function-theorem derivative :meth:`Arm.ik` uses where it succeeds, and its Gauss-Newton
  approximation where a waypoint misses, where :meth:`Arm.ik` reports 0);
* the lift above ``max_lift_m`` the plan would need (m^2).

The target poses depend on theta through the grasp frame and the pivot of the rotation (the grasp
point), so d cost / d theta is the chain of both through the IK.

:func:`search_grasp` takes the first ``max_candidates`` candidates of Algorithm 1's trial order that
end standing in S (the one check that does not depend on the grasp), starts ``num_starts`` grasps on
each (phi spread over its range, s drawn in its range, tilt 0), and runs ``steps`` steps of Adam
(hand-written; projected onto the parameter box, phi wrapped when its range is the full circle;
a step that raised the cost is retried from the best point at half the length, one that lowered it
doubles back up to 1), every problem in parallel (``vmap``). The ``verify_top`` best grasps (a path
that passed first, then the cost) are then planned with the exact planner (Generate + Evaluate and
Algorithm 1's lazy search: the planner's own compiled program, :func:`~jaxreorient.planning.kernel.plan_one_jit`,
with the grasp as G_f), and the verified grasp whose chosen plan comes earliest in Algorithm 1's
trial order (the largest rotation) wins, ties going to the better ranked. Nothing is accepted
unverified.

It runs on its own (:func:`search_grasp`, for any pose) or inside the planner, only for poses with
no plan for G_f nor the discrete alternatives (``PlannerConfig(grasp_search=GraspSearchConfig())``),
so Algorithm 1's choice for G_f is unchanged wherever one exists.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.algorithm1 import halving_ladder
from jaxreorient.geometry import exp_so3, log_so3
from jaxreorient.kinematics import fk_frames, ik_sensitivity
from jaxreorient.planning.kernel import candidate_key, ee_waypoints, object_waypoints, plan_one_jit, solve_path, in_standing_set
from jaxreorient.spec import ObjectSpec

__all__ = ["grasp_frame", "grasp_frame_kernel", "run_search", "cost_jit", "search_outcome", "search_reason", "search_starts"]


def _rot_x(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, c, -s]), jnp.stack([z, s, c])])



def _rot_z(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])



def grasp_frame_kernel(T_obj_Gf, bbox_size, depth, theta):
    """(4, 4) T_obj_grasp for theta (3,) = (s m, phi rad, tilt rad); smooth except where the exit
    face of the approach ray changes (a kink, not a jump)."""
    dtype = T_obj_Gf.dtype
    R_g, o = T_obj_Gf[:3, :3], T_obj_Gf[:3, 3]
    centre = o + depth * R_g[:, 1] + theta[0] * R_g[:, 0]
    R = R_g @ _rot_x(theta[1]) @ _rot_z(theta[2])
    d = -R[:, 1]  # from the centre line out towards the approaching hand
    tiny = jnp.asarray(1e-9, dtype)
    pos, neg = d > tiny, d < -tiny
    d_safe = jnp.where(pos | neg, d, 1.0)  # double where: no inf or NaN in value or gradient
    big = 1e3 * (1.0 + jnp.max(bbox_size))
    t = jnp.where(pos, (bbox_size - centre) / d_safe, jnp.where(neg, -centre / d_safe, big))
    origin = centre + jnp.maximum(jnp.min(t), 0.0) * d
    bottom = jnp.array([[0.0, 0.0, 0.0, 1.0]], dtype)
    return jnp.concatenate([jnp.concatenate([R, origin[:, None]], axis=1), bottom], axis=0)



_grasp_frames = jax.jit(jax.vmap(grasp_frame_kernel, in_axes=(None, None, None, 0)))



def _targets(arm, geom, depth, T_base_world, T_world_obj0, axis, angle, theta, p, k: int):
    """Hand targets (W, 4, 4) in the base frame, the lift (m) and whether it is in range, for a grasp."""

    geom_t = dataclasses.replace(geom, T_obj_grasp=grasp_frame_kernel(geom.T_obj_grasp, geom.bbox_size, depth, theta))
    T_objs, lift, lift_ok = object_waypoints(T_world_obj0, geom_t, axis, angle, p, k)
    return T_base_world @ ee_waypoints(T_objs, geom_t, p["approach_m"]), lift, lift_ok



def _cost(theta, key, ctx, q_init=None):
    """Reachability cost () of one grasp for one candidate, with (q (W, n), feasible (), terms).

    ``key`` is the candidate's own key in the planner (:func:`jaxreorient.planning.candidate_key`):
    the path is solved exactly as Generate solves it (same seeds, same warm starts from q_start), so
    the feasibility found here is the planner's verdict on this candidate. With ``q_init`` (W, n)
    each waypoint is instead solved warm-started from it: the function whose derivative the gradient
    is (for a redundant arm a path solved afresh from q_start may also drift along the self-motion)."""

    arm, geom, depth, T_world_base, T0, axis, angle, q_start, p, sp, static = ctx
    _, _, k, path_seeds, ik, _, _, _ = static
    T_base_world = jnp.linalg.inv(T_world_base)
    T_b, lift, lift_ok = _targets(arm, geom, depth, T_base_world, T0, axis, angle, theta, p, k)
    if q_init is None:
        q_sol, ok = solve_path(arm, T_b, key, q_start, ik, path_seeds)
    else:
        res = arm.ik(T_b, key, ik, q_init=q_init)
        q_sol, ok = res.q, res.ok
    q_fixed = jax.lax.stop_gradient(q_sol)  # (W, n)
    # Residual with q held fixed: the envelope theorem's derivative of the minimal residual.
    R_ee, p_ee_fixed, _, _ = jax.vmap(lambda qq: fk_frames(arm, qq))(q_fixed)
    e_pos = T_b[:, :3, 3] - p_ee_fixed
    e_rot = log_so3(T_b[:, :3, :3] @ jnp.swapaxes(R_ee, -1, -2))
    c_res = jnp.sum(e_pos**2) + ik.rot_weight**2 * jnp.sum(e_rot**2)
    # q as a function of theta to first order: q + (dq/dx) dx, with dq/dx the IK's implicit-function
    # derivative (Gauss-Newton where a waypoint misses its target, where Arm.ik's derivative is 0).
    # dx = (dp, dw) of the targets: zero in value, theta's derivative in the tangent.
    R_t = jax.lax.stop_gradient(T_b[:, :3, :3])
    dp = T_b[:, :3, 3] - jax.lax.stop_gradient(T_b[:, :3, 3])
    Wd = (T_b[:, :3, :3] - R_t) @ jnp.swapaxes(R_t, -1, -2)
    dw = 0.5 * jnp.stack([Wd[:, 2, 1] - Wd[:, 1, 2], Wd[:, 0, 2] - Wd[:, 2, 0], Wd[:, 1, 0] - Wd[:, 0, 1]], axis=-1)
    dq_dx = jax.vmap(lambda qq: ik_sensitivity(arm, qq, ik.rot_weight))(q_fixed)  # (W, n, 6)
    q = q_fixed + jnp.einsum("wij,wj->wi", dq_dx, jnp.concatenate([dp, dw], axis=-1))
    _, p_ee, _, p_joint = jax.vmap(lambda qq: fk_frames(arm, qq))(q)
    pts = jnp.concatenate([p_joint[:, 1:], p_ee[:, None]], axis=1)  # joint 1 sits on the base
    z = pts @ T_world_base[2, :3] + T_world_base[2, 3]  # (W, n) heights above the table, metres
    c_table = jnp.sum(jax.nn.relu(p["table_margin_m"] + sp["table_extra"] - z) ** 2)
    lo, hi = arm.q_limits[:, 0], arm.q_limits[:, 1]
    m = sp["limit_margin"]
    c_limit = jnp.sum(jax.nn.relu(m - (q - lo)) ** 2 + jax.nn.relu(m - (hi - q)) ** 2)
    dq = jnp.diff(q, axis=0)
    c_jump = jnp.sum(jax.nn.relu(jnp.abs(dq) - (p["max_joint_step"] - sp["jump_margin"])) ** 2)
    c_lift = jax.nn.relu(lift - p["max_lift_m"]) ** 2
    cost = c_res + c_table + c_lift + sp["joint_weight"] ** 2 * (c_limit + c_jump)
    # The planner's checks (Generate's, with the grasp-independent "stands in S" checked by the caller).
    feasible = (jnp.all(ok) & (jnp.max(jnp.abs(dq)) <= p["max_joint_step"]) & (jnp.min(z) >= p["table_margin_m"])
                & lift_ok)
    terms = {"residual": c_res, "table": c_table, "limit": c_limit, "jump": c_jump, "lift": c_lift}
    return cost, (q_fixed, feasible, terms)



def _project(theta, lo, hi, periodic: bool):
    """Onto the parameter box; phi (index 1) wraps into [lo, lo + 2 pi) on the full circle."""
    clipped = jnp.clip(theta, lo, hi)
    if periodic:
        phi = lo[1] + jnp.mod(theta[1] - lo[1], 2 * jnp.pi)
        clipped = clipped.at[1].set(phi)
    return clipped



def _optimise(arm, geom, depth, T_world_base, T0, axis, angle, theta0, key, q_start, p, sp, static, sstatic):
    """Adam on one problem (``key``: the candidate's key in the planner) -> best theta (3,), its cost
    (), whether its path passed the planner's checks (), and the cost (steps,) and that check
    (steps,) at every step."""
    _, _, steps, _, periodic = sstatic
    ctx = (arm, geom, depth, T_world_base, T0, axis, angle, q_start, p, sp, static)
    value_and_grad = jax.value_and_grad(lambda th: _cost(th, key, ctx), has_aux=True)
    lo, hi, lr = sp["lo"], sp["hi"], sp["lr"]
    b1, b2 = sp["beta1"], sp["beta2"]
    dtype = theta0.dtype
    big = jnp.asarray(jnp.finfo(dtype).max / 4, dtype)

    def step(state, i):
        theta, m, v, scale, best = state
        (c, (_, feas, _)), g = value_and_grad(theta)
        finite = jnp.isfinite(c) & jnp.all(jnp.isfinite(g))
        c, g = jnp.where(finite, c, big), jnp.where(finite, g, 0.0)
        b_theta, b_cost, b_feas, b_grad = best
        # A path that passes the planner's checks beats one that does not; then the lower cost.
        better = (feas & ~b_feas) | ((feas == b_feas) & (c < b_cost))
        pick = lambda new, old: jnp.where(better, new, old)
        best = (pick(theta, b_theta), pick(c, b_cost), b_feas | feas, pick(g, b_grad))
        # Adam from the best point so far; a step that made things worse is retried shorter (the
        # landscape has kinks where the IK changes branch or an exit face), one that helped grows.
        scale = jnp.where(better, jnp.minimum(1.0, 2.0 * scale), 0.5 * scale)
        g = best[3]
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        t = (i + 1).astype(dtype)
        m_hat, v_hat = m / (1 - b1**t), v / (1 - b2**t)
        step_ = scale * lr * m_hat / (jnp.sqrt(v_hat) + jnp.finfo(dtype).tiny ** 0.5)
        theta = _project(best[0] - step_, lo, hi, periodic)
        return (theta, m, v, scale, best), (c, feas)

    z3 = jnp.zeros(3, dtype)
    best0 = (theta0, big, jnp.bool_(False), z3)
    init = (theta0, z3, z3, jnp.asarray(1.0, dtype), best0)
    (_, _, _, _, (best_theta, best_cost, best_feas, _)), trace = jax.lax.scan(step, init, jnp.arange(steps))
    return best_theta, best_cost, best_feas, trace



def _starts(key, C: int, S: int, lo, hi, periodic: bool):
    """theta0 (C * S, 3): phi spread evenly over its range (on the full circle: from lo, so 0 and
    the half turn are among them for an even S), s uniform in its range, tilt 0."""
    dtype = lo.dtype
    j = jnp.tile(jnp.arange(S, dtype=dtype), C)
    width = hi[1] - lo[1]
    phi = jnp.where(periodic, lo[1] + width * j / S, lo[1] + width * (j + 0.5) / S)
    s = lo[0] + (hi[0] - lo[0]) * jax.random.uniform(key, (C * S,), dtype)
    tilt = jnp.clip(jnp.zeros_like(s), lo[2], hi[2])
    return jnp.stack([s, phi, tilt], axis=1)



def _optimise_pose(arm, geom, depth, T_world_base, T0, A, key, q_start, p, sp, static, sstatic):
    """Candidates, starts and Adam for one pose -> dict of arrays, the problems ranked for verification."""

    axis_order, L, _, _, _, _, _, _ = static
    C, S, _, V, periodic = sstatic
    dtype = T0.dtype
    angles, valid = halving_ladder(A, p["eps"], p["halving"], L)
    flat_angles = angles.reshape(-1)
    axes = jnp.tile(jnp.arange(3), L)
    R0 = T0[:3, :3]
    stands = jax.vmap(lambda ax, th: in_standing_set(R0 @ exp_so3(th * p["turn_axes"].astype(dtype)[ax]), geom))(
        axes, flat_angles)
    trial = jnp.asarray([lv * 3 + a for lv in range(L) for a in axis_order], jnp.int32)
    admissible = (valid.reshape(-1) & stands)[trial]
    rank = jnp.cumsum(admissible) - 1
    slot_pos = jnp.argmax((rank[None, :] == jnp.arange(C)[:, None]) & admissible[None, :], axis=1)
    slot_idx = trial[slot_pos]  # (C,) flat (level * 3 + axis) index of each slot's candidate
    slot_live = jnp.arange(C) < jnp.sum(admissible)
    cand = jnp.repeat(slot_idx, S)
    live = jnp.repeat(slot_live, S)
    theta0 = _starts(jax.random.fold_in(key, 0x67F5), C, S, sp["lo"], sp["hi"], periodic)  # apart from the IK's keys
    keys = jax.vmap(lambda c: candidate_key(key, c // 3, c % 3))(cand)  # each problem: its candidate's IK seeds
    best_theta, best_cost, best_feas, (cost_trace, feas_trace) = jax.vmap(
        lambda ax, th, t0, kk: _optimise(arm, geom, depth, T_world_base, T0, ax, th, t0, kk, q_start, p, sp, static,
                                         sstatic))(axes[cand], flat_angles[cand], theta0, keys)
    order = jnp.lexsort((best_cost, ~best_feas, ~live))  # live first, then looked feasible, then cost
    top = order[:V]
    T_top = jax.vmap(lambda th: grasp_frame_kernel(geom.T_obj_grasp, geom.bbox_size, depth, th))(best_theta[top])
    return {"cand_level": cand // 3, "cand_axis": cand % 3, "live": live, "theta0": theta0,
            "best_theta": best_theta, "best_cost": best_cost, "best_feasible": best_feas,
            "cost_trace": cost_trace, "feasible_trace": feas_trace, "top": top, "T_obj_grasp_top": T_top}



@partial(jax.jit, static_argnames=("static", "sstatic"))
def _optimise_many(arm, geom, depth, T_world_base, T0, A, keys, q_start, p, sp, static, sstatic):
    """:func:`_optimise_pose` over a leading pose axis (T0 (B, 4, 4), A (B, 3), keys (B,))."""
    return jax.vmap(lambda T, a, k: _optimise_pose(arm, geom, depth, T_world_base, T, a, k, q_start, p, sp, static,
                                                   sstatic))(T0, A, keys)



def _verify(arm, geom, T_world_base, T0, A, key, q_start, p, config, out) -> dict:
    """Plan the ranked grasps of one pose with the exact planner (the planner's own compiled program),
    best first; keep the one whose plan comes earliest in Algorithm 1's trial order (ties: the better
    ranked), stopping once a plan for the first candidate that can stand is found (none comes earlier)."""

    static = config.static()
    axis_order = config.search.axis_order
    live, top = out["live"], out["top"]
    n_live = int(live.sum())
    first = (int(out["cand_level"][0]) * 3 + axis_order.index(int(out["cand_axis"][0]))) if n_live else -1
    tried = np.zeros(live.shape, bool)
    verified = np.zeros(live.shape, bool)
    best = None
    for r, j in enumerate(top[: min(len(top), n_live)]):
        geom_r = dataclasses.replace(geom, T_obj_grasp=jnp.asarray(out["T_obj_grasp_top"][r], T0.dtype))
        found, level, axis, table = plan_one_jit(arm, geom_r, T_world_base, T0, A, key, q_start, p, static=static)
        tried[j] = True
        if not bool(found):
            continue
        verified[j] = True
        position = int(level) * 3 + axis_order.index(int(axis))
        if best is None or position < best["position"]:
            best = {"position": position, "level": int(level), "axis": int(axis), "table": table, "rank": r, "j": int(j)}
        if position == first:
            break
    return {"best": best, "tried": tried, "verified": verified}



def run_search(arm, geom, depth, T_world_base, T0, A, keys, q_start, p, sp, config, gs) -> list[dict]:
    """The search for poses T0 (B, 4, 4), A (B, 3), keys (B,), ``gs.pose_chunk`` at a time (the last
    chunk padded by repeating a pose) -> per pose: the optimiser's arrays and the verification."""
    B, chunk = T0.shape[0], gs.pose_chunk
    results = []
    for start in range(0, B, chunk):
        idx = np.arange(start, min(start + chunk, B))
        sel = np.concatenate([idx, np.full(chunk - idx.size, idx[0])])
        out = _optimise_many(arm, geom, depth, T_world_base, T0[sel], jnp.asarray(A, T0.dtype)[sel], keys[sel], q_start,
                             p, sp, static=config.static(), sstatic=gs.static())
        out = jax.tree_util.tree_map(np.asarray, out)
        for b, i in enumerate(idx):
            one = {k: v[b] for k, v in out.items()}
            one.update(_verify(arm, geom, T_world_base, T0[i], jnp.asarray(A[i], T0.dtype), keys[i], q_start, p,
                               config, one))
            results.append(one)
    return results



@partial(jax.jit, static_argnames=("static", "with_grad"))
def cost_jit(arm, geom, depth, T_world_base, T0, axis, angle, theta, key, q_start, q_init, p, sp, static,
              with_grad=True):
    ctx = (arm, geom, depth, T_world_base, T0, axis, angle, q_start, p, sp, static)
    f = lambda th: _cost(th, key, ctx, q_init)
    if with_grad:
        (c, (q, feas, terms)), g = jax.value_and_grad(f, has_aux=True)(theta)
    else:
        c, (q, feas, terms) = f(theta)
        g = jnp.zeros_like(theta)
    return c, g, q, feas, terms



def grasp_frame(spec: ObjectSpec, offset_m, phi_rad, tilt_rad=0.0) -> np.ndarray:
    """(..., 4, 4) T_obj_grasp of the grasps (s, phi, tilt) around ``spec``'s handle (see the module
    docstring); the arguments broadcast together (metres, radians, radians)."""
    if not isinstance(spec, ObjectSpec):
        raise ValueError(f"spec must be an ObjectSpec, got {type(spec).__name__}")
    s, phi, tilt = np.broadcast_arrays(*(np.asarray(x, np.float64) for x in (offset_m, phi_rad, tilt_rad)))
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(phi)) and np.all(np.isfinite(tilt))):
        raise ValueError("grasp parameters must be finite")
    dtype = jnp.zeros(()).dtype
    theta = jnp.asarray(np.stack([s, phi, tilt], axis=-1).reshape(-1, 3), dtype)
    T = _grasp_frames(jnp.asarray(spec.T_obj_grasp, dtype), jnp.asarray(spec.bbox_size, dtype),
                      jnp.asarray(spec.handle_depth_m, dtype), theta)
    return np.asarray(T, np.float64).reshape(*s.shape, 4, 4)



def search_outcome(one: dict) -> dict | None:
    """The verified grasp of one pose's :func:`run_search` result, or None: ``level``, ``axis``,
    ``angle`` (radians), ``q`` (W, n) and ``T_world_obj`` (W, 4, 4) of its chosen candidate,
    ``T_obj_grasp`` (4, 4), ``grasp_params`` (3,) and the exact planner's ``table`` (numpy)."""
    best = one["best"]
    if best is None:
        return None
    table = jax.tree_util.tree_map(np.asarray, best["table"])
    lv, ax = best["level"], best["axis"]
    return {"level": lv, "axis": ax, "angle": float(table.angle[lv, ax]), "q": table.q[lv, ax],
            "T_world_obj": table.T_world_obj[lv, ax],
            "T_obj_grasp": np.asarray(one["T_obj_grasp_top"][best["rank"]], np.float64),
            "grasp_params": np.asarray(one["best_theta"][best["j"]], np.float64), "table": table}


def search_reason(one: dict) -> str | None:
    """Why one pose's search found nothing (None when it found a grasp)."""
    if one["best"] is not None:
        return None
    if not one["live"].any():
        return "no candidate of Algorithm 1 ends standing in S: no grasp can give a plan"
    return f"none of the {int(one['tried'].sum())} best grasps it found has a plan (checked by the exact planner)"


def search_starts(one: dict) -> dict[str, np.ndarray]:
    """Every problem of one pose's search, as :attr:`GraspSearchResult.starts` documents."""
    return {"level": one["cand_level"], "axis": one["cand_axis"], "live": one["live"], "theta0": one["theta0"],
            "theta_best": one["best_theta"], "cost_best": one["best_cost"], "feasible_best": one["best_feasible"],
            "tried": one["tried"], "verified": one["verified"], "cost_trace": one["cost_trace"],
            "feasible_trace": one["feasible_trace"]}

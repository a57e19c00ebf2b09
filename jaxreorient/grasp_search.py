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
Algorithm 1's lazy search: :func:`jaxreorient.planning.plan_reorientation`'s own compiled program,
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
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient._jax_setup import full_precision
from jaxreorient.geometry import exp_so3, log_so3
from jaxreorient.kinematics import Arm, _fk_one, ik_sensitivity
from jaxreorient.spec import ObjectSpec

if TYPE_CHECKING:  # planning imports this module; its names are needed here for annotations only
    from jaxreorient.planning import Plan, PlannerConfig, PlanTable

__all__ = ["GraspSearchConfig", "GraspSearchResult", "ReachabilityCost", "grasp_frame", "object_offset_range",
           "reachability_cost", "search_grasp"]


@dataclasses.dataclass(frozen=True)
class GraspSearchConfig:
    """Settings of the continuous grasp search. Counts are static (they size the compiled program);
    ranges, rates, margins and weights are traced (changing them does not recompile)."""

    offset_range_m: tuple[float, float] = (-0.03, 0.03)
    """(lo, hi) offset s of the grasp along the handle axis (G_f's x) from G_f, metres. The whole
    range must keep the handle's centre line inside the bounding box (checked per object); keep it
    within the handle's real extent, which the bounding box may overstate."""
    phi_range_rad: tuple[float, float] = (-float(np.pi), float(np.pi))
    """(lo, hi) turn phi about the handle's centre line, radians; a range of 2 pi is the full circle
    (phi wraps), a narrower one is a box (phi is clipped)."""
    tilt_range_rad: tuple[float, float] = (-0.25, 0.25)
    """(lo, hi) tip of the approach axis along the handle, radians; (0, 0) searches (s, phi) only."""
    num_starts: int = 8
    """Starting grasps per candidate re-grasp (static)."""
    max_candidates: int = 3
    """Candidates of Algorithm 1 (first in trial order among those that end standing in S) the grasp
    is optimised for (static)."""
    steps: int = 10
    """Adam steps per start (static); each solves the candidate's path as the planner does."""
    verify_top: int = 4
    """Best grasps planned with the exact planner (static); at most ``num_starts * max_candidates``."""
    learning_rate: tuple[float, float, float] = (0.01, 0.15, 0.04)
    """Adam step sizes for (s metres, phi radians, tilt radians): about the largest move per step."""
    beta1: float = 0.9
    """Adam's first-moment decay."""
    beta2: float = 0.99
    """Adam's second-moment decay."""
    limit_margin_rad: float = 0.1
    """Joints closer than this to a limit are penalised, radians."""
    jump_margin_rad: float = 0.1
    """Joint changes between waypoints above ``max_joint_step`` minus this are penalised, radians."""
    table_extra_m: float = 0.01
    """Joints lower than ``table_margin_m`` plus this above the table are penalised, metres."""
    joint_weight_m_per_rad: float = 0.05
    """Weight of the joint penalties against the residuals, metres per radian."""
    pose_chunk: int = 1
    """Poses searched at once by :func:`jaxreorient.planning.plan_reorientation_batch` (static; 1 is
    best on a CPU and shares the single-pose compile, more pays on an accelerator)."""

    def __post_init__(self) -> None:
        for name in ("num_starts", "max_candidates", "steps", "verify_top", "pose_chunk"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"GraspSearchConfig.{name} must be an integer >= 1, got {v!r}")
            object.__setattr__(self, name, int(v))
        if self.verify_top > self.num_starts * self.max_candidates:
            raise ValueError(f"GraspSearchConfig.verify_top {self.verify_top} exceeds num_starts * max_candidates "
                             f"= {self.num_starts * self.max_candidates}")
        for name in ("offset_range_m", "phi_range_rad", "tilt_range_rad"):
            r = tuple(getattr(self, name))
            if len(r) != 2 or not all(np.isfinite(x) for x in r):
                raise ValueError(f"GraspSearchConfig.{name} must be two finite numbers (lo, hi), got {r!r}")
            if r[0] > r[1]:
                raise ValueError(f"GraspSearchConfig.{name} is empty: lo {r[0]} > hi {r[1]}")
            object.__setattr__(self, name, (float(r[0]), float(r[1])))
        if self.phi_range_rad[1] - self.phi_range_rad[0] > 2 * np.pi + 1e-9:
            raise ValueError(f"GraspSearchConfig.phi_range_rad spans more than 2 pi: {self.phi_range_rad!r}")
        lr = tuple(self.learning_rate)
        if len(lr) != 3 or not all(np.isfinite(x) and x > 0 for x in lr):
            raise ValueError(f"GraspSearchConfig.learning_rate must be 3 positive finite step sizes, got {lr!r}")
        object.__setattr__(self, "learning_rate", tuple(float(x) for x in lr))
        for name in ("beta1", "beta2"):
            v = getattr(self, name)
            if not (0.0 <= v < 1.0):
                raise ValueError(f"GraspSearchConfig.{name} must lie in [0, 1), got {v!r}")
        for name in ("limit_margin_rad", "jump_margin_rad", "table_extra_m", "joint_weight_m_per_rad"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"GraspSearchConfig.{name} must be finite and >= 0, got {v!r}")

    @property
    def periodic_phi(self) -> bool:
        """Whether phi's range is the full circle (phi then wraps instead of being clipped)."""
        return self.phi_range_rad[1] - self.phi_range_rad[0] >= 2 * np.pi - 1e-9

    def check_object(self, spec: ObjectSpec) -> None:
        """Raise ValueError if the offset range takes the handle's centre line out of ``spec``'s box."""
        lo, hi = object_offset_range(spec)
        if self.offset_range_m[0] < lo - 1e-9 or self.offset_range_m[1] > hi + 1e-9:
            raise ValueError(f"GraspSearchConfig.offset_range_m {self.offset_range_m} takes the handle's centre line out "
                             f"of {spec.name}'s bounding box; offsets must lie in [{lo:.4f}, {hi:.4f}] m")

    def _traced(self) -> dict[str, Any]:
        lo = [self.offset_range_m[0], self.phi_range_rad[0], self.tilt_range_rad[0]]
        hi = [self.offset_range_m[1], self.phi_range_rad[1], self.tilt_range_rad[1]]
        return {"lo": lo, "hi": hi, "lr": list(self.learning_rate), "beta1": self.beta1, "beta2": self.beta2,
                "limit_margin": self.limit_margin_rad, "jump_margin": self.jump_margin_rad,
                "table_extra": self.table_extra_m, "joint_weight": self.joint_weight_m_per_rad}

    def _static(self) -> tuple:
        return (self.max_candidates, self.num_starts, self.steps, self.verify_top, self.periodic_phi)


def object_offset_range(spec: ObjectSpec) -> tuple[float, float]:
    """(lo, hi) offsets along G_f's x axis, metres, that keep the handle's centre line inside the box."""
    R_g, o = spec.T_obj_grasp[:3, :3], spec.T_obj_grasp[:3, 3]
    centre, x = o + spec.handle_depth_m * R_g[:, 1], R_g[:, 0]
    lo, hi = -np.inf, np.inf
    for i in range(3):
        if abs(x[i]) > 1e-12:
            a, b = (0.0 - centre[i]) / x[i], (spec.bbox_size[i] - centre[i]) / x[i]
            lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
    return float(lo), float(hi)


# ------------------------------------------------------------------------------------------------
# Kernels: one grasp, one candidate, one problem
# ------------------------------------------------------------------------------------------------


def _rot_x(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, c, -s]), jnp.stack([z, s, c])])


def _rot_z(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def _grasp_frame(T_obj_Gf, bbox_size, depth, theta):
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


_grasp_frames = jax.jit(jax.vmap(_grasp_frame, in_axes=(None, None, None, 0)))


def _targets(arm, geom, depth, T_base_world, T_world_obj0, axis, angle, theta, p, k: int):
    """Hand targets (W, 4, 4) in the base frame, the lift (m) and whether it is in range, for a grasp."""
    from jaxreorient.planning import _ee_waypoints, _object_waypoints

    geom_t = dataclasses.replace(geom, T_obj_grasp=_grasp_frame(geom.T_obj_grasp, geom.bbox_size, depth, theta))
    T_objs, lift, lift_ok = _object_waypoints(T_world_obj0, geom_t, axis, angle, p, k)
    return T_base_world @ _ee_waypoints(T_objs, geom_t, p["approach_m"]), lift, lift_ok


def _cost(theta, key, ctx, q_init=None):
    """Reachability cost () of one grasp for one candidate, with (q (W, n), feasible (), terms).

    ``key`` is the candidate's own key in the planner (:func:`jaxreorient.planning._candidate_key`):
    the path is solved exactly as Generate solves it (same seeds, same warm starts from q_start), so
    the feasibility found here is the planner's verdict on this candidate. With ``q_init`` (W, n)
    each waypoint is instead solved warm-started from it: the function whose derivative the gradient
    is (for a redundant arm a path solved afresh from q_start may also drift along the self-motion)."""
    from jaxreorient.planning import _solve_path

    arm, geom, depth, T_world_base, T0, axis, angle, q_start, p, sp, static = ctx
    _, _, k, path_seeds, ik, _ = static
    T_base_world = jnp.linalg.inv(T_world_base)
    T_b, lift, lift_ok = _targets(arm, geom, depth, T_base_world, T0, axis, angle, theta, p, k)
    if q_init is None:
        q_sol, ok = _solve_path(arm, T_b, key, q_start, ik, path_seeds)
    else:
        res = arm.ik(T_b, key, ik, q_init=q_init)
        q_sol, ok = res.q, res.ok
    q_fixed = jax.lax.stop_gradient(q_sol)  # (W, n)
    # Residual with q held fixed: the envelope theorem's derivative of the minimal residual.
    R_ee, p_ee_fixed, _, _ = jax.vmap(lambda qq: _fk_one(arm, qq))(q_fixed)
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
    _, p_ee, _, p_joint = jax.vmap(lambda qq: _fk_one(arm, qq))(q)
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
    from jaxreorient.planning import _angles, _candidate_key, _stands

    axis_order, L, _, _, _, _ = static
    C, S, _, V, periodic = sstatic
    dtype = T0.dtype
    angles, valid = _angles(A, p, L)
    flat_angles = angles.reshape(-1)
    axes = jnp.tile(jnp.arange(3), L)
    R0 = T0[:3, :3]
    stands = jax.vmap(lambda ax, th: _stands(R0 @ exp_so3(th * jax.nn.one_hot(ax, 3, dtype=dtype)), geom))(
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
    keys = jax.vmap(lambda c: _candidate_key(key, c // 3, c % 3))(cand)  # each problem: its candidate's IK seeds
    best_theta, best_cost, best_feas, (cost_trace, feas_trace) = jax.vmap(
        lambda ax, th, t0, kk: _optimise(arm, geom, depth, T_world_base, T0, ax, th, t0, kk, q_start, p, sp, static,
                                         sstatic))(axes[cand], flat_angles[cand], theta0, keys)
    order = jnp.lexsort((best_cost, ~best_feas, ~live))  # live first, then looked feasible, then cost
    top = order[:V]
    T_top = jax.vmap(lambda th: _grasp_frame(geom.T_obj_grasp, geom.bbox_size, depth, th))(best_theta[top])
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
    from jaxreorient.planning import _plan_one_jit

    static = config._static()
    axis_order = config.search.axis_order
    live, top = out["live"], out["top"]
    n_live = int(live.sum())
    first = (int(out["cand_level"][0]) * 3 + axis_order.index(int(out["cand_axis"][0]))) if n_live else -1
    tried = np.zeros(live.shape, bool)
    verified = np.zeros(live.shape, bool)
    best = None
    for r, j in enumerate(top[: min(len(top), n_live)]):
        geom_r = dataclasses.replace(geom, T_obj_grasp=jnp.asarray(out["T_obj_grasp_top"][r], T0.dtype))
        found, level, axis, table = _plan_one_jit(arm, geom_r, T_world_base, T0, A, key, q_start, p, static=static)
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


def _run_search(arm, geom, depth, T_world_base, T0, A, keys, q_start, p, sp, config, gs) -> list[dict]:
    """The search for poses T0 (B, 4, 4), A (B, 3), keys (B,), ``gs.pose_chunk`` at a time (the last
    chunk padded by repeating a pose) -> per pose: the optimiser's arrays and the verification."""
    B, chunk = T0.shape[0], gs.pose_chunk
    results = []
    for start in range(0, B, chunk):
        idx = np.arange(start, min(start + chunk, B))
        sel = np.concatenate([idx, np.full(chunk - idx.size, idx[0])])
        out = _optimise_many(arm, geom, depth, T_world_base, T0[sel], jnp.asarray(A, T0.dtype)[sel], keys[sel], q_start,
                             p, sp, static=config._static(), sstatic=gs._static())
        out = jax.tree_util.tree_map(np.asarray, out)
        for b, i in enumerate(idx):
            one = {k: v[b] for k, v in out.items()}
            one.update(_verify(arm, geom, T_world_base, T0[i], jnp.asarray(A[i], T0.dtype), keys[i], q_start, p,
                               config, one))
            results.append(one)
    return results


@partial(jax.jit, static_argnames=("static", "with_grad"))
def _cost_jit(arm, geom, depth, T_world_base, T0, axis, angle, theta, key, q_start, q_init, p, sp, static,
              with_grad=True):
    ctx = (arm, geom, depth, T_world_base, T0, axis, angle, q_start, p, sp, static)
    f = lambda th: _cost(th, key, ctx, q_init)
    if with_grad:
        (c, (q, feas, terms)), g = jax.value_and_grad(f, has_aux=True)(theta)
    else:
        c, (q, feas, terms) = f(theta)
        g = jnp.zeros_like(theta)
    return c, g, q, feas, terms


# ------------------------------------------------------------------------------------------------
# Public entry points (validation outside jit)
# ------------------------------------------------------------------------------------------------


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


@dataclasses.dataclass(frozen=True)
class ReachabilityCost:
    """:func:`reachability_cost` for one grasp and one candidate (host side)."""

    cost: float
    """The reachability cost, m^2 (0 only when every term is inside its margin)."""
    grad: np.ndarray
    """(3,) d cost / d (s, phi, tilt), m^2 per metre / per radian."""
    q: np.ndarray
    """(W, n) the IK solution of every waypoint, radians."""
    feasible: bool
    """Whether that path passes the planner's checks (IK, jumps, table, lift)."""
    terms: dict[str, float]
    """The cost's terms before weighting: residual, table, limit, jump, lift."""


def _prepare(arm, spec, T_world_obj, R_EN, config, T_world_base, q_start):
    from jaxreorient import planning

    if config is not None and not isinstance(config, planning.PlannerConfig):
        raise ValueError(f"config must be a PlannerConfig or None, got {type(config).__name__}")
    config, T0, A, T_wb, q0, p = planning._inputs(arm, spec, T_world_obj, R_EN, T_world_base, q_start, config)
    gs = config.grasp_search if config.grasp_search is not None else GraspSearchConfig()
    gs.check_object(spec)
    geom = planning.ObjectGeometry.from_spec(spec, T0.dtype)
    depth = jnp.asarray(spec.handle_depth_m, T0.dtype)
    sp = {k: jnp.asarray(v, T0.dtype) for k, v in gs._traced().items()}
    return config, gs, T0, A, T_wb, q0, p, geom, depth, sp


@full_precision
def reachability_cost(
    arm: Arm,
    spec: ObjectSpec,
    T_world_obj: np.ndarray,
    axis: int,
    angle: float,
    grasp_params,
    key: jax.Array,
    config: PlannerConfig | None = None,
    T_world_base: np.ndarray | None = None,
    q_start: np.ndarray | None = None,
    q_init: np.ndarray | None = None,
    with_grad: bool = True,
) -> ReachabilityCost:
    """The search's cost of rotating the object at ``T_world_obj`` (4, 4) by ``angle`` radians about
    its ``axis`` (0 roll, 1 pitch, 2 yaw) with the grasp ``grasp_params`` (3,) = (s m, phi rad, tilt rad),
    and its gradient.

    The path is solved as Generate solves it (``config.ik``, warm starts from ``q_start``), with IK
    seeds from ``key`` (the planner gives candidate (level, axis) of a pose with key k the key
    ``jaxreorient.planning._candidate_key(k, level, axis)``); with ``q_init`` (W, n), each waypoint is
    solved warm-started from it instead (at a solution q_init the same cost, and the function the
    gradient differentiates). ``config`` is a :class:`~jaxreorient.planning.PlannerConfig` (its
    ``grasp_search``, or the default one)."""
    config, _, T0, _, T_wb, q0, p, geom, depth, sp = _prepare(arm, spec, T_world_obj, np.eye(3), config,
                                                               T_world_base, q_start)
    if T0.ndim != 2:
        raise ValueError(f"reachability_cost takes one pose, got T_world_obj of shape {T0.shape}")
    if isinstance(axis, bool) or int(axis) != axis or axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2, got {axis!r}")
    if not np.isfinite(angle):
        raise ValueError(f"angle must be finite, got {angle!r}")
    theta = np.asarray(grasp_params, np.float64)
    if theta.shape != (3,) or not np.all(np.isfinite(theta)):
        raise ValueError(f"grasp_params must be 3 finite numbers (s, phi, tilt), got {grasp_params!r}")
    W, n = config.num_waypoints, arm.num_joints
    if q_init is not None:
        q_init = np.asarray(q_init, np.float64)
        if q_init.shape != (W, n) or not np.all(np.isfinite(q_init)):
            raise ValueError(f"q_init must be ({W}, {n}) finite joint values, got {q_init.shape}")
        q_init = jnp.asarray(q_init, T0.dtype)
    c, g, q, feas, terms = _cost_jit(arm, geom, depth, T_wb, T0, jnp.int32(axis), jnp.asarray(angle, T0.dtype),
                                     jnp.asarray(theta, T0.dtype), key, q0, q_init, p, sp, static=config._static(),
                                     with_grad=bool(with_grad))
    return ReachabilityCost(cost=float(c), grad=np.asarray(g, np.float64), q=np.asarray(q), feasible=bool(feas),
                            terms={k: float(v) for k, v in terms.items()})


@dataclasses.dataclass(frozen=True)
class GraspSearchResult:
    """What :func:`search_grasp` found for one pose (host side)."""

    plan: Plan | None
    """The verified :class:`~jaxreorient.planning.Plan` (its ``T_obj_grasp`` the grasp found,
    ``grasp_params`` its (s, phi, tilt)), or None."""
    table: PlanTable | None
    """:class:`~jaxreorient.planning.PlanTable` of the exact planner for the chosen grasp (None when
    none is found)."""
    reason: str | None
    """Why nothing was found (None when a plan was)."""
    starts: dict[str, np.ndarray]
    """Every problem (candidate x start), (C * S, ...): ``level``, ``axis`` of its candidate, ``live``
    (a real candidate, not padding), ``theta0`` and ``theta_best`` (s, phi, tilt), ``cost_best``,
    ``feasible_best`` (its path passed Generate's checks), ``tried`` (planned by the exact planner),
    ``verified`` (planned, with a plan), ``cost_trace`` and ``feasible_trace`` (C * S, steps)."""


def _plan_from(one, config, grasp_index: int):
    """(Plan or None, PlanTable or None) of one pose's search result."""
    from jaxreorient.planning import Plan, phase_names

    best = one["best"]
    if best is None:
        return None, None
    table = jax.tree_util.tree_map(np.asarray, best["table"])
    lv, ax = best["level"], best["axis"]
    plan = Plan(axis=ax, angle=float(table.angle[lv, ax]), level=lv, q_waypoints=table.q[lv, ax],
                phases=phase_names(config.rotation_steps), T_world_obj_waypoints=table.T_world_obj[lv, ax],
                T_obj_grasp=np.asarray(one["T_obj_grasp_top"][best["rank"]], np.float64), grasp_index=grasp_index,
                grasp_params=np.asarray(one["best_theta"][best["j"]], np.float64))
    return plan, table


def _starts_dict(one) -> dict[str, np.ndarray]:
    return {"level": one["cand_level"], "axis": one["cand_axis"], "live": one["live"], "theta0": one["theta0"],
            "theta_best": one["best_theta"], "cost_best": one["best_cost"], "feasible_best": one["best_feasible"],
            "tried": one["tried"], "verified": one["verified"], "cost_trace": one["cost_trace"],
            "feasible_trace": one["feasible_trace"]}


def _reason(one) -> str | None:
    if one["best"] is not None:
        return None
    if not one["live"].any():
        return "no candidate of Algorithm 1 ends standing in S: no grasp can give a plan"
    return f"none of the {int(one['tried'].sum())} best grasps it found has a plan (checked by the exact planner)"


@full_precision
def search_grasp(
    arm: Arm,
    spec: ObjectSpec,
    T_world_obj: np.ndarray,
    R_EN: np.ndarray,
    key: jax.Array,
    config: PlannerConfig | None = None,
    T_world_base: np.ndarray | None = None,
    q_start: np.ndarray | None = None,
) -> GraspSearchResult:
    """The continuous grasp search for one pose, whether or not G_f has a plan (the planner calls it
    only where G_f and the discrete alternatives have none).

    Args:
      arm, spec, T_world_obj (4, 4), R_EN (3, 3), key, T_world_base (4, 4), q_start (n,): as for
        :func:`jaxreorient.planning.plan_reorientation`.
      config: a :class:`~jaxreorient.planning.PlannerConfig`; its ``grasp_search`` (the default
        :class:`GraspSearchConfig` when None) sets the search.

    Returns:
      :class:`GraspSearchResult`; its plan, when there is one, was planned and checked by the exact
      planner with the grasp found (``grasp_index`` = 1 + the number of discrete alternatives).

    Raises:
      ValueError: bad poses or rotations, or an offset range that leaves the bounding box.
    """
    config, gs, T0, A, T_wb, q0, p, geom, depth, sp = _prepare(arm, spec, T_world_obj, R_EN, config, T_world_base,
                                                                q_start)
    if T0.ndim != 2:
        raise ValueError(f"search_grasp takes one pose, got T_world_obj of shape {T0.shape}")
    one = _run_search(arm, geom, depth, T_wb, T0[None], np.asarray(A)[None], jnp.asarray(key)[None], q0, p, sp, config,
                      dataclasses.replace(gs, pose_chunk=1))[0]
    plan, table = _plan_from(one, config, 1 + len(config.alternative_grasps_deg))
    return GraspSearchResult(plan=plan, table=table, reason=_reason(one), starts=_starts_dict(one))

"""Generate and Evaluate of Algorithm 1 (paper V-B, V-C), vectorised over every axis and halving level.

*Generate* turns one candidate (axis, angle) into an arm plan. With the object at ``T_world_obj``
and the hand's frame coinciding with the grasp frame G_f, the waypoints are

``pregrasp`` (G_f backed off along its approach axis y) -> ``grasp`` -> ``lift`` (straight up) ->
``rotate_1 .. rotate_k`` (the object turned about its own axis through the grasp point, in k equal
steps, still lifted) -> ``place`` (lowered until its bounding box touches the table) ->
``retreat`` (backed off along the approach axis again).

Every waypoint is solved by the batched IK, warm-started from the previous one. A plan is
executable when every waypoint solves inside the joint limits, no joint jumps more than
``max_joint_step`` between waypoints (no configuration flips), no joint anchor of the arm goes
below the table, and the lift needed to turn the object clear of the table is within reach.
*Evaluate* accepts it when the object's final orientation stands in the standing set S.

:func:`plan_reorientation` evaluates every (level, axis) candidate at once and selects with
:func:`jaxreorient.algorithm1.select_plan`, i.e. exactly what the sequential loop picks;
:func:`plan_reorientation_reference` runs the sequential loop with the same per-candidate kernel.

Where G_f has no plan, the planner tries G_f turned about the handle (``alternative_grasps_deg``)
and, if asked (``grasp_search``), searches grasps along and around the handle by gradients through
the IK (:mod:`jaxreorient.grasp_search`); Algorithm 1's choice for G_f is never changed.
"""

from __future__ import annotations

import dataclasses
import enum
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient._jax_setup import full_precision
from jaxreorient.algorithm1 import AXES, SearchConfig, algorithm1_reference, num_levels, reorientation_delta, select_plan
from jaxreorient.geometry import exp_so3, make_T
from jaxreorient.grasp_search import GraspSearchConfig, _plan_from, _run_search, search_grasp
from jaxreorient.kinematics import Arm, IKConfig, _fk_one
from jaxreorient.spec import ObjectSpec

__all__ = [
    "PlanFailure",
    "PlannerConfig",
    "ObjectGeometry",
    "PlanTable",
    "Plan",
    "PlanResult",
    "phase_names",
    "plan_reorientation",
    "plan_reorientation_batch",
    "plan_reorientation_reference",
    "failure_names",
]


class PlanFailure(enum.IntFlag):
    """Why a candidate plan is infeasible (bit flags; 0 means feasible)."""

    NONE = 0
    SKIPPED = 1
    """Not a candidate of the loop: the level is never reached or the axis is already within eps."""
    IK_FAILED = 2
    """Some waypoint has no IK solution within tolerance (unreachable, or outside the joint limits)."""
    JOINT_JUMP = 4
    """A joint moves more than ``max_joint_step`` between waypoints (a configuration flip)."""
    ARM_BELOW_TABLE = 8
    """A joint of the arm goes below the table top."""
    LIFT_OUT_OF_RANGE = 16
    """Turning the object clear of the table needs a lift above ``max_lift``."""
    NOT_STANDING = 32
    """Evaluate: the final orientation meets no condition of S."""
    UNSTABLE = 64
    """Physics: the placement did not end standing as predicted often enough."""
    NOT_EVALUATED = 128
    """The lazy search chose an earlier candidate, so (as in the sequential loop) it never solved
    this one's IK; its analytic checks passed."""


def failure_names(code: int) -> list[str]:
    """The names of the failure flags set in ``code`` (empty when feasible)."""
    return [f.name.lower() for f in PlanFailure if f.value and (int(code) & f.value)]


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Settings of Generate and Evaluate. Sizes are static; lengths and tolerances are traced."""

    search: SearchConfig = SearchConfig()
    """Algorithm 1's knobs (eps, halving factor, axis order)."""
    ik: IKConfig = IKConfig(num_seeds=8, max_iters=60)
    """IK at the first waypoint; later waypoints warm-start from the previous one."""
    ik_path_seeds: int = 1
    """Random seeds beside the warm start at every later waypoint (static)."""
    rotation_steps: int = 6
    """Sub-steps k of the rotation in the air (static)."""
    approach_m: float = 0.10
    """Back-off of pregrasp and retreat along the grasp's approach axis, metres."""
    lift_min_m: float = 0.06
    """Smallest lift above the table before rotating, metres."""
    air_clearance_m: float = 0.03
    """Clearance kept between the rotating bounding box and the table, metres."""
    place_clearance_m: float = 0.002
    """Height of the bounding box above the table at release, metres."""
    max_lift_m: float = 0.40
    """Largest lift the plan may use, metres."""
    max_joint_step: float = 1.2
    """Largest change of one joint between consecutive waypoints, radians."""
    table_margin_m: float = 0.01
    """Joint anchors must stay this far above the table, metres."""
    ik_chunk: int = 3
    """Lazy search (static): candidates whose analytic checks pass (stands in S, lift in range) are
    IK-solved this many at a time in the loop's trial order, stopping at the first round with a
    feasible one, so the choice is the sequential loop's. 0 solves every candidate (full table)."""
    alternative_grasps_deg: tuple[float, ...] = (90.0, -90.0, 180.0)
    """Beyond the paper: when no plan exists with G_f, the search is repeated with G_f turned about
    the handle's centre line by these angles (degrees; see :meth:`ObjectSpec.grasps_around_handle`),
    in order, and the first grasp with a plan wins. ``()`` is the paper's algorithm (G_f only)."""
    grasp_search: GraspSearchConfig | None = None
    """Beyond the paper: where neither G_f nor the discrete alternatives give a plan, search the
    continuous grasps along and around the handle by gradients through the IK and accept one only
    after the exact planner verified it (:mod:`jaxreorient.grasp_search`). None (the default): off."""
    static_levels: int | None = None
    """Halving levels evaluated at once (static: it sizes the compiled program). None: the fewest
    that cover |A| <= pi for this eps and halving, which change with them; a sweep over eps and
    halving sets one count covering every setting so that it compiles once (checked to cover)."""

    def __post_init__(self) -> None:
        for name in ("approach_m", "lift_min_m", "air_clearance_m", "place_clearance_m", "max_lift_m",
                     "max_joint_step", "table_margin_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"PlannerConfig.{name} must be finite and >= 0, got {v!r}")
        if isinstance(self.ik_chunk, bool) or int(self.ik_chunk) != self.ik_chunk or self.ik_chunk < 0:
            raise ValueError(f"ik_chunk must be an integer >= 0, got {self.ik_chunk!r}")
        if int(self.rotation_steps) < 1 or int(self.ik_path_seeds) < 1:
            raise ValueError(f"rotation_steps and ik_path_seeds must be >= 1, got {self.rotation_steps}, {self.ik_path_seeds}")
        if self.max_lift_m < self.lift_min_m:
            raise ValueError(f"max_lift_m {self.max_lift_m} is below lift_min_m {self.lift_min_m}")
        self.ik.validate()
        if self.static_levels is not None:
            needed = max(1, num_levels(np.pi, self.search.eps_rad, self.search.halving))
            if isinstance(self.static_levels, bool) or int(self.static_levels) != self.static_levels or self.static_levels < needed:
                raise ValueError(f"static_levels must be an integer >= {needed} (the levels eps "
                                 f"{np.degrees(self.search.eps_rad):.3g} deg and halving {self.search.halving} "
                                 f"need), got {self.static_levels!r}")
        if not all(np.isfinite(a) for a in self.alternative_grasps_deg):
            raise ValueError(f"alternative_grasps_deg must be finite, got {self.alternative_grasps_deg!r}")
        object.__setattr__(self, "alternative_grasps_deg", tuple(float(a) for a in self.alternative_grasps_deg))
        if self.grasp_search is not None and not isinstance(self.grasp_search, GraspSearchConfig):
            raise ValueError(f"grasp_search must be a GraspSearchConfig or None, got {type(self.grasp_search).__name__}")

    def grasps(self, spec: ObjectSpec) -> np.ndarray:
        """(G, 4, 4) the grasp frames tried in order: G_f, then the alternatives around the handle."""
        if not self.alternative_grasps_deg:
            return spec.T_obj_grasp[None]
        return np.concatenate([spec.T_obj_grasp[None], spec.grasps_around_handle(np.deg2rad(self.alternative_grasps_deg))])

    @property
    def num_waypoints(self) -> int:
        return int(self.rotation_steps) + 5

    @property
    def levels(self) -> int:
        """Halving levels evaluated: ``static_levels`` if set, else the most the loop can visit for |A| <= pi."""
        if self.static_levels is not None:
            return int(self.static_levels)
        return max(1, num_levels(np.pi, self.search.eps_rad, self.search.halving))

    def _traced(self) -> dict[str, Any]:
        return {n: float(getattr(self, n)) for n in ("approach_m", "lift_min_m", "air_clearance_m",
                                                      "place_clearance_m", "max_lift_m", "max_joint_step",
                                                      "table_margin_m")} | {
            "eps": float(self.search.eps_rad), "halving": float(self.search.halving)}

    def _static(self) -> tuple:
        return (self.search.axis_order, self.levels, int(self.rotation_steps), int(self.ik_path_seeds), self.ik,
                int(self.ik_chunk))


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


@dataclasses.dataclass(frozen=True)
class Plan:
    """The chosen single-axis re-grasp (host side)."""

    axis: int
    """0 roll (object x), 1 pitch (object y), 2 yaw (object z)."""
    angle: float
    """Rotation about that axis, radians."""
    level: int
    """Halving level it came from (0: the full angle)."""
    q_waypoints: np.ndarray
    """(W, n) joint angles, radians."""
    phases: tuple[str, ...]
    """(W,) waypoint names."""
    T_world_obj_waypoints: np.ndarray
    """(W, 4, 4) predicted object poses."""
    T_obj_grasp: np.ndarray
    """(4, 4) the grasp frame the plan uses (G_f, or an alternative around the handle)."""
    grasp_index: int = 0
    """0 for G_f, i > 0 for the i-th alternative of ``PlannerConfig.alternative_grasps_deg``, and one
    past the alternatives for a grasp found by the continuous search (``PlannerConfig.grasp_search``)."""
    grasp_params: np.ndarray | None = None
    """(3,) (s metres, phi radians, tilt radians) of the grasp around the handle
    (:func:`jaxreorient.grasp_search.grasp_frame`): (0, 0, 0) for G_f, (0, alternative, 0) for an
    alternative, the search's optimum for a searched grasp."""

    @property
    def axis_name(self) -> str:
        return AXES[self.axis]

    @property
    def T_world_obj_final(self) -> np.ndarray:
        """(4, 4) predicted object pose after release."""
        return self.T_world_obj_waypoints[self.phases.index("place")]


@dataclasses.dataclass(frozen=True)
class PlanResult:
    """What :func:`plan_reorientation` found for one pose."""

    plan: Plan | None
    """The chosen plan, or None."""
    A: np.ndarray
    """(3,) roll, pitch, yaw of R_EN, radians."""
    table: PlanTable
    """Every candidate of G_f with its failure flags (numpy arrays)."""
    reason: str | None
    """Why there is no plan (None when there is one)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: ``chosen``, ``candidates`` and ``reason``."""
        cands = []
        for level in range(self.table.failure.shape[0]):
            for axis in range(3):
                code = int(self.table.failure[level, axis])
                if code == int(PlanFailure.SKIPPED):
                    continue
                cands.append({
                    "level": level, "axis": AXES[axis],
                    "angle_deg": float(np.degrees(self.table.angle[level, axis])),
                    "feasible": code == 0, "reason": ",".join(failure_names(code)) or None,
                    "lift_m": float(self.table.lift_m[level, axis]),
                })
        chosen = None
        if self.plan is not None:
            chosen = {"axis": self.plan.axis_name, "angle_deg": float(np.degrees(self.plan.angle)),
                      "level": self.plan.level, "grasp_index": self.plan.grasp_index,
                      "grasp_params": (None if self.plan.grasp_params is None
                                       else dict(zip(("s_m", "phi_deg", "tilt_deg"),
                                                     [float(self.plan.grasp_params[0]),
                                                      *np.degrees(np.asarray(self.plan.grasp_params[1:])).tolist()]))),
                      "phases": list(self.plan.phases),
                      "q_waypoints": np.asarray(self.plan.q_waypoints).tolist()}
        return {"A_deg": np.degrees(self.A).tolist(), "chosen": chosen, "candidates": cands, "reason": self.reason}


# ------------------------------------------------------------------------------------------------
# Kernels: one candidate
# ------------------------------------------------------------------------------------------------


def _object_waypoints(T_world_obj0, geom: ObjectGeometry, axis, angle, p, k: int):
    """Object poses (W, 4, 4) along a candidate, the lift used, and whether that lift is in range."""
    dtype = T_world_obj0.dtype
    R0, t0 = T_world_obj0[:3, :3], T_world_obj0[:3, 3]
    g = geom.T_obj_grasp[:3, 3]
    p_grasp = R0 @ g + t0  # the pivot: the hand turns the object about its own axis through G_f
    e = jax.nn.one_hot(axis, 3, dtype=dtype)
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


def _ee_waypoints(T_world_objs, geom: ObjectGeometry, approach_m):
    """Hand targets (W, 4, 4): G_f at each waypoint, backed off along its y axis at pregrasp/retreat."""
    T = T_world_objs @ geom.T_obj_grasp
    backoff = jnp.zeros(T.shape[0], T.dtype).at[0].set(approach_m).at[-1].set(approach_m)
    return T.at[:, :3, 3].add(-backoff[:, None] * T[:, :3, 1])


def _stands(R_world_obj, geom: ObjectGeometry):
    """Whether some axis of S points up within tolerance."""
    up_world = jnp.einsum("ij,mj->mi", R_world_obj, geom.standing_axes_obj)  # (M, 3)
    return jnp.any(up_world[:, 2] >= jnp.cos(geom.standing_tol))


def _solve_path(arm: Arm, T_base_targets, key, q_start, ik: IKConfig, path_seeds: int):
    """IK along one path (W, 4, 4), each waypoint warm-started from the one before -> q (W, n), ok (W,)."""
    W = T_base_targets.shape[0]
    keys = jax.random.split(key, W)
    first = arm.ik(T_base_targets[0], keys[0], ik, q_init=q_start)
    ik_path = dataclasses.replace(ik, num_seeds=path_seeds)

    def step(q_prev, inputs):
        T_w, k_w = inputs
        res = arm.ik(T_w, k_w, ik_path, q_init=q_prev)
        return res.q, (res.q, res.ok)

    _, (qs, oks) = jax.lax.scan(step, first.q, (T_base_targets[1:], keys[1:]))
    return jnp.concatenate([first.q[None], qs]), jnp.concatenate([first.ok[None], oks])


def _candidate(arm, geom, T_world_base, T_world_obj0, axis, angle, key, q_start, p, static):
    """Generate + Evaluate for ONE candidate -> failure flags (), q (W, n), T_world_obj (W, 4, 4), lift ()."""
    _, _, k, path_seeds, ik, _ = static
    T_objs, lift, lift_ok = _object_waypoints(T_world_obj0, geom, axis, angle, p, k)
    T_base_ee = jnp.linalg.inv(T_world_base) @ _ee_waypoints(T_objs, geom, p["approach_m"])
    q, ok = _solve_path(arm, T_base_ee, key, q_start, ik, path_seeds)
    jumps = jnp.max(jnp.abs(jnp.diff(q, axis=0))) > p["max_joint_step"]
    # Joint anchors and the hand in the world must stay above the table (joint 1 sits on the base).
    _, p_ee, _, p_joint = jax.vmap(lambda qq: _fk_one(arm, qq))(q)
    pts_base = jnp.concatenate([p_joint[:, 1:], p_ee[:, None]], axis=1)
    z_world = pts_base @ T_world_base[2, :3] + T_world_base[2, 3]
    below = jnp.min(z_world) < p["table_margin_m"]
    stands = _stands(T_objs[-1, :3, :3], geom)
    F = PlanFailure
    failure = (
        jnp.where(jnp.all(ok), 0, int(F.IK_FAILED))
        | jnp.where(jumps, int(F.JOINT_JUMP), 0)
        | jnp.where(below, int(F.ARM_BELOW_TABLE), 0)
        | jnp.where(lift_ok, 0, int(F.LIFT_OUT_OF_RANGE))
        | jnp.where(stands, 0, int(F.NOT_STANDING))
    ).astype(jnp.int32)
    return failure, q, T_objs, lift


def _candidate_key(key, level, axis):
    """Each (level, axis) slot draws its own IK seeds, so one candidate alone sees the same seeds."""
    return jax.random.fold_in(jax.random.fold_in(key, level), axis)


def _angles(A, p, L: int):
    factor = jnp.asarray(p["halving"], A.dtype)
    _, angles = jax.lax.scan(lambda a, _: (a * factor, a), A, None, length=L)  # halved as the loop does
    level_runs = jnp.max(jnp.abs(angles), axis=1) > p["eps"]
    valid = level_runs[:, None] & (jnp.abs(angles) >= p["eps"])
    return angles, valid


def _plan_one(arm, geom, T_world_base, T_world_obj0, A, key, q_start, p, static):
    axis_order, L, k, _, _, chunk = static
    angles, valid = _angles(A, p, L)
    levels = jnp.repeat(jnp.arange(L), 3)
    axes = jnp.tile(jnp.arange(3), L)
    keys = jax.vmap(lambda lv, ax: _candidate_key(key, lv, ax))(levels, axes)
    run = jax.vmap(lambda ax, th, kk: _candidate(arm, geom, T_world_base, T_world_obj0, ax, th, kk, q_start, p, static))
    flat_angles = angles.reshape(-1)
    if chunk == 0:  # full table: every candidate solved
        failure, q, T_objs, lift = run(axes, flat_angles, keys)
    else:
        failure, q, T_objs, lift = _lazy_search(run, geom, T_world_obj0, axes, flat_angles, keys, valid.reshape(-1),
                                                p, axis_order, L, k, chunk, q_start)
    failure = jnp.where(valid.reshape(-1), failure, int(PlanFailure.SKIPPED)).astype(jnp.int32)
    W, n = q.shape[1], q.shape[2]
    table = PlanTable(angle=angles, failure=failure.reshape(L, 3), q=q.reshape(L, 3, W, n),
                      T_world_obj=T_objs.reshape(L, 3, W, 4, 4), lift_m=lift.reshape(L, 3))
    found, level, axis = select_plan(table.failure == 0, valid, axis_order)
    return found, level, axis, table


def _lazy_search(run, geom, T_world_obj0, axes, flat_angles, keys, valid, p, axis_order, L, k, chunk, q_start):
    """Solve IK only for analytically admissible candidates, ``chunk`` at a time in trial order, until
    one is feasible. Returns the same (failure, q, T_objs, lift) arrays as solving all of them, with
    NOT_EVALUATED where the search stopped before a candidate."""
    N = flat_angles.shape[0]
    T_objs, lift, lift_ok = jax.vmap(lambda ax, th: _object_waypoints(T_world_obj0, geom, ax, th, p, k))(axes, flat_angles)
    stands = jax.vmap(lambda T: _stands(T[-1, :3, :3], geom))(T_objs)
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
        return (~found) & (c * chunk < n_adm)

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


_plan_one_jit = jax.jit(_plan_one, static_argnames=("static",))


@partial(jax.jit, static_argnames=("static",))
def _candidate_jit(arm, geom, T_world_base, T_world_obj0, level, axis, angle, key, q_start, p, static):
    return _candidate(arm, geom, T_world_base, T_world_obj0, axis, angle, _candidate_key(key, level, axis), q_start, p, static)[0]


# ------------------------------------------------------------------------------------------------
# Public entry points (validation outside jit)
# ------------------------------------------------------------------------------------------------


def _check_rotation(R: np.ndarray, name: str) -> np.ndarray:
    R = np.asarray(R, np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (..., 3, 3), got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{name} contains NaN or inf")
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max() if R.size else 0.0
    if err > 1e-5 or np.any(np.linalg.det(R) <= 0):
        raise ValueError(f"{name} is not a rotation matrix (orthonormality error {err:.2e}, det {np.linalg.det(R).ravel()[:3]})")
    return R


def _check_pose(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {T.shape}")
    _check_rotation(T[..., :3, :3], f"{name}[..., :3, :3]")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains NaN or inf")
    return T


@jax.jit
def _rpy_of(R_EN):
    """A (..., 3) of R_EN (..., 3, 3): one compiled call instead of some 40 dispatched operations."""
    return reorientation_delta(jnp.eye(3, dtype=R_EN.dtype), R_EN)[1]


def _inputs(arm, spec, T_world_obj, R_EN, T_world_base, q_start, config, host: bool = False):
    """Validated inputs: config, T_world_obj, A (numpy), T_world_base, q_start and the traced
    settings p, in the arm's dtype; JAX arrays, or numpy ones with ``host`` (see ObjectGeometry)."""
    if not isinstance(spec, ObjectSpec):
        raise ValueError(f"spec must be an ObjectSpec, got {type(spec).__name__}")
    if len(spec.standing_axes_obj) == 0:
        raise ValueError("the standing set S is empty")
    config = config if config is not None else PlannerConfig()
    T_world_obj = _check_pose(T_world_obj, "T_world_obj")
    R_EN = _check_rotation(R_EN, "R_EN")
    if T_world_obj.shape[:-2] != R_EN.shape[:-2]:
        raise ValueError(f"T_world_obj batch {T_world_obj.shape[:-2]} differs from R_EN batch {R_EN.shape[:-2]}")
    T_world_base = _check_pose(np.eye(4) if T_world_base is None else T_world_base, "T_world_base")
    n = arm.num_joints
    if q_start is None:
        q_start = 0.5 * np.asarray(arm.q_limits).sum(axis=1)
    q_start = np.asarray(q_start, np.float64)
    if q_start.shape != (n,) or not np.all(np.isfinite(q_start)):
        raise ValueError(f"q_start must be {n} finite joint values, got {q_start.shape}")
    dtype = arm.T_joint_ee.dtype
    A = np.asarray(_rpy_of(np.asarray(R_EN, dtype)))
    conv = (lambda x: np.asarray(x, dtype)) if host else (lambda x: jnp.asarray(x, dtype))
    p = {k: conv(v) for k, v in config._traced().items()}
    return config, conv(T_world_obj), A, conv(T_world_base), conv(q_start), p


def _discrete_grasp_params(config: PlannerConfig) -> np.ndarray:
    """(G, 3) (s, phi, tilt) of G_f and the discrete alternatives, in :func:`grasp_frame`'s terms."""
    phis = np.deg2rad(np.asarray((0.0, *config.alternative_grasps_deg)))
    return np.stack([np.zeros_like(phis), phis, np.zeros_like(phis)], axis=1)


def _result(found, level, axis, table, A, config, grasp=None, grasp_index=0, table_gf=None,
            search_reason=None) -> PlanResult:
    table = jax.tree_util.tree_map(np.asarray, table)
    table_gf = table if table_gf is None else jax.tree_util.tree_map(np.asarray, table_gf)
    phases = phase_names(config.rotation_steps)
    if bool(found):
        lv, ax = int(level), int(axis)
        plan = Plan(axis=ax, angle=float(table.angle[lv, ax]), level=lv, q_waypoints=table.q[lv, ax],
                    phases=phases, T_world_obj_waypoints=table.T_world_obj[lv, ax], T_obj_grasp=np.asarray(grasp),
                    grasp_index=int(grasp_index), grasp_params=_discrete_grasp_params(config)[int(grasp_index)])
        return PlanResult(plan=plan, A=np.asarray(A), table=table_gf, reason=None)
    table = table_gf
    tried = table.failure != int(PlanFailure.SKIPPED)
    if not tried.any():
        reason = "already within eps of the nominal orientation: nothing to do"
    else:
        flags = int(np.bitwise_or.reduce(table.failure[tried]))
        n_alt = len(config.alternative_grasps_deg)
        reason = ("no candidate plan is feasible down to eps; a new grasp frame is needed (failures seen with G_f: "
                  + ", ".join(failure_names(flags)) + ")"
                  + (f"; none of the {n_alt} alternative grasps around the handle has a plan either" if n_alt else "")
                  + (f"; continuous grasp search: {search_reason}" if search_reason else ""))
    return PlanResult(plan=None, A=np.asarray(A), table=table, reason=reason)


@full_precision
def plan_reorientation(
    arm: Arm,
    spec: ObjectSpec,
    T_world_obj: np.ndarray,
    R_EN: np.ndarray,
    key: jax.Array,
    config: PlannerConfig | None = None,
    T_world_base: np.ndarray | None = None,
    q_start: np.ndarray | None = None,
) -> PlanResult:
    """Algorithm 1 for one object pose: every axis and halving level evaluated at once.

    Args:
      arm: the arm's kinematics (its ``ee`` site is aligned with G_f at the grasp).
      spec: the object.
      T_world_obj: (4, 4) the object's (estimated) pose; the table top is the world plane z = 0.
      R_EN: (3, 3) eq. 2, ``R_CE^T R_CN``, from :func:`jaxreorient.reorientation_delta`.
      key: ``jax.random`` key for IK seeds.
      config: planner settings (``PlannerConfig()`` when None).
      T_world_base: (4, 4) arm base in the world (identity when None).
      q_start: (n,) joint configuration the first IK is warm-started from.

    Returns:
      :class:`PlanResult` with the chosen plan (or None and the reason) and the full candidate table
      of G_f. Grasps are tried in order: G_f, the alternatives of ``config.alternative_grasps_deg``,
      then (with ``config.grasp_search``, and only if some candidate ends standing in S) the
      continuous search of :mod:`jaxreorient.grasp_search`; the first with a plan wins.
    """
    # Host (numpy) inputs: the jitted call moves them in its C++ dispatch; at one pose per call the
    # Python-side conversions would otherwise cost about as much as the planning itself.
    config, T0, A, T_wb, q0, p = _inputs(arm, spec, T_world_obj, R_EN, T_world_base, q_start, config, host=True)
    if T0.ndim != 2:
        raise ValueError(f"plan_reorientation takes one pose; use plan_reorientation_batch for {T0.shape[:-2]}")
    if config.grasp_search is not None:
        config.grasp_search.check_object(spec)  # before compiling anything
    geom = ObjectGeometry.from_spec(spec, T0.dtype, host=True)
    grasps = config.grasps(spec)
    static = config._static()
    table_gf = None
    for g, T_obj_grasp in enumerate(grasps):
        geom_g = dataclasses.replace(geom, T_obj_grasp=np.asarray(T_obj_grasp, T0.dtype))
        found, level, axis, table = _plan_one_jit(arm, geom_g, T_wb, T0, A, key, q0, p, static=static)
        table_gf = table if table_gf is None else table_gf
        if bool(found):
            break
    search_reason = None
    if not bool(found) and config.grasp_search is not None:
        if _some_candidate_stands(table_gf.failure):
            searched = search_grasp(arm, spec, T_world_obj, R_EN, key, config, T_world_base, q_start)
            if searched.plan is not None:
                return PlanResult(plan=searched.plan, A=np.asarray(A),
                                  table=jax.tree_util.tree_map(np.asarray, table_gf), reason=None)
            search_reason = searched.reason
        else:
            search_reason = "not run, as no candidate ends standing in S (which no grasp changes)"
    return _result(found, level, axis, table, A, config, grasp=T_obj_grasp, grasp_index=g, table_gf=table_gf,
                   search_reason=search_reason)


@partial(jax.jit, static_argnames=("static",))
def _plan_many(arm, geom, T_world_base, T_world_obj0, A, keys, q_start, p, static):
    return jax.vmap(lambda T, a, k: _plan_one(arm, geom, T_world_base, T, a, k, q_start, p, static))(T_world_obj0, A, keys)


@full_precision
def plan_reorientation_batch(
    arm: Arm,
    spec: ObjectSpec,
    T_world_obj: np.ndarray,
    R_EN: np.ndarray,
    key: jax.Array,
    config: PlannerConfig | None = None,
    T_world_base: np.ndarray | None = None,
    q_start: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """:func:`plan_reorientation` for P poses at once (``T_world_obj`` (P, 4, 4), ``R_EN`` (P, 3, 3)).

    Returns numpy arrays: ``found`` (P,), ``level`` (P,), ``axis`` (P,), ``angle`` (P,) radians of the
    chosen plan (0 when none), ``A`` (P, 3), ``failure`` (P, L, 3) of G_f's candidates,
    ``T_world_obj_final`` (P, 4, 4) the predicted pose after the chosen plan (the input pose when
    none), ``q`` (P, W, n) its waypoints, ``grasp_index`` (P,) the grasp used (-1 when none; one past
    the alternatives for a grasp found by ``config.grasp_search``), ``grasp_params`` (P, 3) its
    (s, phi, tilt) (zeros when none) and ``T_obj_grasp`` (P, 4, 4) its frame (G_f when none).
    The continuous search runs, ``grasp_search.pose_chunk`` poses at a time, only for poses that
    neither G_f nor an alternative can serve.
    """
    config, T0, A, T_wb, q0, p = _inputs(arm, spec, T_world_obj, R_EN, T_world_base, q_start, config)
    if T0.ndim != 3:
        raise ValueError(f"T_world_obj must have shape (P, 4, 4), got {T0.shape}")
    if config.grasp_search is not None:
        config.grasp_search.check_object(spec)  # before compiling anything
    geom = ObjectGeometry.from_spec(spec, T0.dtype)
    keys = jax.random.split(key, T0.shape[0])
    P = T0.shape[0]
    idx = np.arange(P)
    place = phase_names(config.rotation_steps).index("place")
    out = None
    grasps = config.grasps(spec)
    grasp_params = _discrete_grasp_params(config)
    for g, T_obj_grasp in enumerate(grasps):
        geom_g = dataclasses.replace(geom, T_obj_grasp=jnp.asarray(T_obj_grasp, T0.dtype))
        found, level, axis, table = _plan_many(arm, geom_g, T_wb, T0, jnp.asarray(A), keys, q0, p,
                                               static=config._static())
        found, level, axis = np.asarray(found), np.asarray(level), np.asarray(axis)
        lv, ax = np.maximum(level, 0), np.maximum(axis, 0)
        T_final = np.where(found[:, None, None], np.asarray(table.T_world_obj)[idx, lv, ax, place], np.asarray(T0))
        res = {"found": found, "level": level, "axis": axis,
               "angle": np.where(found, np.asarray(table.angle)[idx, lv, ax], 0.0), "A": A,
               "failure": np.asarray(table.failure), "T_world_obj_final": T_final,
               "q": np.asarray(table.q)[idx, lv, ax], "grasp_index": np.where(found, g, -1),
               "grasp_params": np.where(found[:, None], grasp_params[g], 0.0),
               "T_obj_grasp": np.broadcast_to(np.asarray(T_obj_grasp), (P, 4, 4))}
        if out is None:
            out = res
        else:  # poses G_f could not serve take the first alternative grasp that can
            _take(out, res, ~out["found"] & found)
        if out["found"].all():
            break
    if config.grasp_search is not None:
        _search_batch(out, arm, spec, geom, T_wb, T0, A, keys, q0, p, config, len(grasps))
    return out


_TAKEN = ("found", "level", "axis", "angle", "T_world_obj_final", "q", "grasp_index", "grasp_params", "T_obj_grasp")


def _take(out: dict, res: dict, take: np.ndarray) -> None:
    """Where ``take`` (P,), replace the chosen plan's entries of ``out`` by those of ``res``."""
    for k in _TAKEN:
        out[k] = np.where(take.reshape(-1, *([1] * (out[k].ndim - 1))), res[k], out[k])


def _some_candidate_stands(failure) -> np.ndarray:
    """(...,) whether some candidate of G_f's table(s) (..., L, 3) was tried and ends standing in S:
    the one check no grasp changes, so without such a candidate no grasp can give a plan."""
    f = np.asarray(failure)
    ok = (f != int(PlanFailure.SKIPPED)) & ((f & int(PlanFailure.NOT_STANDING)) == 0)
    return ok.reshape(*f.shape[:-2], -1).any(axis=-1)


def _search_plans(arm, spec, geom, T_wb, T0, A, keys, q0, p, config, G: int, found, failure) -> dict[int, "Plan"]:
    """The continuous grasp search for the poses of ``T0`` (P, 4, 4) not ``found`` (P,) whose G_f
    table ``failure`` (P, L, 3) has a candidate standing in S
    (:func:`jaxreorient.grasp_search._run_search`): the verified plans, by pose index."""
    gs = config.grasp_search
    todo = np.flatnonzero(~np.asarray(found) & _some_candidate_stands(failure))
    if todo.size == 0:
        return {}
    depth = jnp.asarray(spec.handle_depth_m, T0.dtype)
    sp = {k: jnp.asarray(v, T0.dtype) for k, v in gs._traced().items()}
    results = _run_search(arm, geom, depth, T_wb, T0[todo], np.asarray(A)[todo], keys[todo], q0, p, sp, config, gs)
    plans = {}
    for i, one in zip(todo, results):
        plan, _ = _plan_from(one, config, G)
        if plan is not None:
            plans[int(i)] = plan
    return plans


def _search_batch(out, arm, spec, geom, T_wb, T0, A, keys, q0, p, config, G: int) -> None:
    """:func:`_search_plans` for the batch result ``out`` of :func:`plan_reorientation_batch`;
    fills ``out`` in place."""
    plans = _search_plans(arm, spec, geom, T_wb, T0, A, keys, q0, p, config, G, out["found"], out["failure"])
    if not plans:
        return
    for k in _TAKEN:
        out[k] = np.array(out[k])  # writable copies
    for i, plan in plans.items():
        for k, v in (("found", True), ("level", plan.level), ("axis", plan.axis), ("angle", plan.angle),
                     ("T_world_obj_final", plan.T_world_obj_final), ("q", plan.q_waypoints), ("grasp_index", G),
                     ("grasp_params", plan.grasp_params), ("T_obj_grasp", plan.T_obj_grasp)):
            out[k][i] = v


@full_precision
def plan_reorientation_reference(
    arm: Arm,
    spec: ObjectSpec,
    T_world_obj: np.ndarray,
    R_EN: np.ndarray,
    key: jax.Array,
    config: PlannerConfig | None = None,
    T_world_base: np.ndarray | None = None,
    q_start: np.ndarray | None = None,
) -> tuple[int, float] | None:
    """The sequential Algorithm 1 (:func:`jaxreorient.algorithm1.algorithm1_reference`), calling the same
    Generate + Evaluate kernel for one candidate at a time; returns ``(axis, angle)`` or None."""
    config, T0, A, T_wb, q0, p = _inputs(arm, spec, T_world_obj, R_EN, T_world_base, q_start, config)
    geom = ObjectGeometry.from_spec(spec, T0.dtype)
    static = config._static()
    for T_obj_grasp in config.grasps(spec):  # G_f first, then the alternatives, as plan_reorientation
        geom_g = dataclasses.replace(geom, T_obj_grasp=jnp.asarray(T_obj_grasp, T0.dtype))

        def generate_and_evaluate(axis: int, angle: float, geom_g=geom_g) -> bool:
            level = _level_of(A, axis, angle, config.search.halving, config.levels)
            failure = _candidate_jit(arm, geom_g, T_wb, T0, level, axis, jnp.asarray(angle, T0.dtype), key, q0, p,
                                     static=static)
            return int(failure) == 0

        chosen = algorithm1_reference(A, generate_and_evaluate, config.search)
        if chosen is not None:
            return chosen
    return None


def _level_of(A, axis, angle, factor, L):
    """The halving level at which the loop tries ``angle`` about ``axis``."""
    a = float(A[axis])
    for level in range(L):
        if a == angle:
            return level
        a *= factor
    raise AssertionError(f"angle {angle} is not a halving of A[{axis}] = {A[axis]}")

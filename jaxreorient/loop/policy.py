"""The loop's policy beyond the paper's Algorithm 1: the resting-pose snap of an estimate and the
support-face planning of Case 2.

* The estimate is snapped onto the nearest resting pose of S (:func:`nearest_condition`,
  :func:`snap_to_rest`): the object has settled between re-grasps, so a tilt off a resting face is
  estimation error, not something to correct.
* For the support-face goal (Case 2) the policy enumerates the single-axis turns that stand the
  object on its support face (:func:`stand_turns`) and asks the planner for each; then pivot
  re-grasps (:func:`pivot_grasps`: a grasp from above chosen for the pose at hand, closing along
  the one horizontal axis whose turn stands the object up, so that the fingers stay level while
  the object turns between them); when the arm can do none of them from here, it looks one
  re-grasp ahead for a turn about the table normal after which it can (the face-down hammer, say,
  can be flipped only from a few headings).

:func:`plan_step` picks a step's plan and says what it is for (:class:`PlanKind`). Every pose and
goal here is in the world frame.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from jaxreorient.geometry import check_rigid, check_rotation, exp_so3_np, geodesic_angle
from jaxreorient.loop.config import EpisodeConfig, Goal
from jaxreorient.objects.derive import Gripper
from jaxreorient.planning import PlanResult, plan_reorientation
from jaxreorient.spec import ObjectSpec, rotation_taking

__all__ = ["PivotGrasp", "PlanKind", "goal_error", "nearest_condition", "pivot_grasps", "plan_step", "snap_to_rest",
           "stand_turns", "topple", "topple_limit_rad", "turns_to_condition"]


class PlanKind(enum.StrEnum):
    """What a step's plan is for (``StepRecord.plan["kind"]``)."""

    TOWARDS_GOAL = "towards_goal"
    """Algorithm 1 towards the nominal."""
    STAND = "stand"
    """A single re-grasp that stands the object on its support face."""
    PIVOT = "pivot"
    """A single re-grasp that stands the object on its support face with a grasp chosen for the pose
    at hand (:func:`pivot_grasps`), turning it about the grasp's closing axis."""
    REPOSITION = "reposition"
    """A turn about the table normal after which a stand-up plans (look-ahead)."""
    VIA_REST = "via_rest"
    """A turn onto another resting pose of S after which a stand-up plans (look-ahead): a thin box
    upside down, which no single grasp can turn over, goes over through a side or an end face."""
    HEADING_FALLBACK = "heading_fallback"
    """Algorithm 1 towards a heading of the support face, the first plan found."""


def goal_error(R_world_obj: np.ndarray, spec: ObjectSpec, goal: str) -> float:
    """Degrees from the goal: geodesic angle to the nominal, or tilt of the support axis (condition 0)."""
    if goal == Goal.NOMINAL:
        return float(np.degrees(geodesic_angle(R_world_obj, spec.T_world_obj_nominal[:3, :3])))
    up = R_world_obj @ spec.standing_axes_obj[0]
    # atan2, not arccos: near vertical arccos turns rounding of up_z into micro-degrees of tilt.
    return float(np.degrees(np.arctan2(np.linalg.norm(up[:2]), up[2])))



def nearest_condition(spec: ObjectSpec, R_world_obj: np.ndarray) -> tuple[int, float]:
    """The condition of S whose axis points closest to the table normal, and that angle (radians).

    Args:
      R_world_obj: (3, 3) the object's orientation.
    """
    cos_tilt = (check_rotation(R_world_obj, "R_world_obj") @ spec.standing_axes_obj.T)[2]  # (M,)
    m = int(np.argmax(cos_tilt))
    return m, float(np.arccos(np.clip(cos_tilt[m], -1.0, 1.0)))



def snap_to_rest(spec: ObjectSpec, T_world_obj: np.ndarray, condition: int) -> np.ndarray:
    """(4, 4) ``T_world_obj`` turned by the smallest rotation that makes condition ``condition``'s
    axis vertical (about the bounding-box centre), then moved along the table normal so that the
    lowest box corner touches the table (z = 0): the resting pose nearest the given one."""
    T = check_rigid(T_world_obj, "T_world_obj")
    m = int(condition)
    if not 0 <= m < len(spec.standing_names):
        raise ValueError(f"{spec.name}: standing condition {condition!r} out of range 0..{len(spec.standing_names) - 1}")
    R = T[:3, :3]
    R_fix = rotation_taking(R @ spec.standing_axes_obj[m], np.array([0.0, 0.0, 1.0]))
    R_new = R_fix @ R
    centre_obj = 0.5 * spec.bbox_size
    centre_world = R @ centre_obj + T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R_new
    out[:3, 3] = centre_world - R_new @ centre_obj
    return _on_table(spec, out)



def _on_table(spec: ObjectSpec, T_world_obj: np.ndarray) -> np.ndarray:
    """(4, 4) ``T_world_obj`` moved along the table normal so that its lowest box corner is at z = 0."""
    out = np.array(T_world_obj, np.float64)
    out[2, 3] -= (spec.bbox_corners_obj() @ out[:3, :3].T + out[:3, 3])[:, 2].min()
    return out



_HALF_TURN = np.pi - 1e-3
"""A half turn asked of the planner: exactly pi would leave its direction to rounding in the
roll-pitch-yaw decomposition, so both directions are asked for explicitly, 0.06 degrees short."""



def turns_to_condition(spec: ObjectSpec, R_world_obj: np.ndarray, condition: int,
                       tol_rad: float) -> list[tuple[int, float]]:
    """Single-axis turns that put the object on condition ``condition`` of S (its axis vertical).

    A turn by theta about the object's own axis e (``R_world_obj @ Rot(e, theta)``) brings the
    condition's axis a to the table normal when ``Rot(e, theta) a = w``, w the normal in the object
    frame; it exists when a and w make the same angle with e (within ``tol_rad``). Pitch turns are
    kept up to 90 degrees (a larger one decomposes into roll and yaw, so Algorithm 1 could not be
    asked for it); a half turn comes in both directions (the arm may manage only one of them).

    Args:
      R_world_obj: (3, 3) the object's orientation.
      condition: index into S (``spec.standing_names``).
      tol_rad: how far (radians) the condition's axis may end from vertical.

    Returns:
      ``[(axis, angle_rad), ...]``, smallest turn first (ties: roll, pitch, yaw); empty when the
      object lies on that condition already (its axis within ``tol_rad`` of vertical).
    """
    R = check_rotation(R_world_obj, "R_world_obj")
    if not (np.isfinite(tol_rad) and 0 <= tol_rad < np.pi / 2):
        raise ValueError(f"tol_rad must lie in [0, pi/2), got {tol_rad!r}")
    if not 0 <= int(condition) < len(spec.standing_names):
        raise ValueError(f"{spec.name}: standing condition {condition!r} out of range 0..{len(spec.standing_names) - 1}")
    a = spec.standing_axes_obj[int(condition)]
    w = R.T @ np.array([0.0, 0.0, 1.0])
    if a @ w >= np.cos(tol_rad):
        # On that condition already (within tol): a turn of less than tol_rad is not a re-grasp
        # Algorithm 1 could be asked for (its eps would need more halving levels than it has).
        return []
    turns = []
    for axis in range(3):
        e = np.eye(3)[axis]
        if abs(np.arccos(np.clip(e @ a, -1, 1)) - np.arccos(np.clip(e @ w, -1, 1))) > tol_rad:
            continue
        a_p, w_p = a - (e @ a) * e, w - (e @ w) * e
        if np.linalg.norm(a_p) < 1e-6 or np.linalg.norm(w_p) < 1e-6:
            continue  # the condition's axis lies along e: turning about e cannot change its tilt
        theta = float(np.arctan2(e @ np.cross(a_p, w_p), a_p @ w_p))
        if np.pi - abs(theta) < np.deg2rad(3.0):
            options = [np.copysign(_HALF_TURN, theta), -np.copysign(_HALF_TURN, theta)]
        else:
            options = [theta]
        for th in options:
            # A pitch of exactly 90 degrees decomposes as (0, 90, 0) (pitch lies in [-90, 90]); only
            # beyond it does a pitch turn become roll and yaw, which Algorithm 1 cannot be asked for.
            if axis == 1 and abs(th) > np.pi / 2 + 1e-9:
                continue
            turns.append((axis, float(th)))
    return sorted(turns, key=lambda t: (round(abs(t[1]), 6), t[0]))



def stand_turns(spec: ObjectSpec, R_world_obj: np.ndarray, tol_rad: float) -> list[tuple[int, float]]:
    """Single-axis turns that stand the object on its support face (condition 0 of S):
    :func:`turns_to_condition` for condition 0. ``R_world_obj`` (3, 3); ``[(axis, angle_rad), ...]``."""
    return turns_to_condition(spec, R_world_obj, 0, tol_rad)



@dataclasses.dataclass(frozen=True)
class PivotGrasp:
    """A grasp from above, for one resting pose, that turns the object about its closing axis."""

    T_obj_grasp: np.ndarray
    """(4, 4) the grasp in the object frame: y (approach) straight down, z (closing) along ``axis_obj``."""
    axis_obj: np.ndarray
    """(3,) unit, object frame: the turn's axis (horizontal in the world), through the grasp point."""
    angle: float
    """The turn about ``axis_obj``, radians (in (0, pi))."""
    turn_axes_obj: np.ndarray
    """(3, 3) rows: ``axis_obj`` first; the planner's turn axes (:attr:`PlannerConfig.turn_axes_obj`)."""
    width_m: float
    """What the fingers must span along the closing axis, metres: the bounding box's extent (at most
    the hand's opening for a grasp across the handle, whose width the box does not tell)."""


def pivot_grasps(spec: ObjectSpec, R_world_obj: np.ndarray, condition: int, tol_rad: float, *,
                 gripper: Gripper | None = None, depth_m: float = 0.015, max_turn_rad: float = float(np.deg2rad(100.0)),
                 offsets: tuple[float, ...] = (0.0, 0.5)) -> list[PivotGrasp]:
    """Pivot re-grasps that put condition ``condition`` of S up, from the resting pose ``R_world_obj``.

    With w the table normal and a the condition's axis (both in the object frame), the smallest turn
    that takes a to the normal is by angle(a, w) about h = a x w, which is horizontal. A hand that
    approaches from above and closes along h keeps its fingers level through that turn: the object
    swings between them and its lower side, not the hand, comes down to the table. Such a grasp
    exists for any resting pose, not only for those whose table normal is an object axis. Where
    h lies along G_f's closing axis (within 15 degrees) the fingers can close across the handle as
    G_f does, and the first grasps sit on the vertical through the handle's centre (the chair on its
    side, held by its backrest's edge); the others, where the box is narrow enough along h, on the
    vertical through the box centre moved by ``offset`` times the box's half-extent towards where a
    will point (which raises the grasp above the table after the turn). Each point lies
    ``depth_m`` under the bounding box's top (at most half the box's height); both
    directions of the closing axis are listed (the arm may reach only one).

    Args:
      R_world_obj: (3, 3) the object's orientation (resting).
      condition: index into S.
      tol_rad: no grasp when the condition's axis is already within this of vertical, radians.
      gripper: the hand (``Gripper()``, the Franka hand, when None); a box wider than
        ``gripper.max_opening_m`` along h gives no box-centred grasp.
      depth_m: how far under the box's top the fingertips' centre goes, metres (the palm of the
        Franka hand of ``sim/arm.py`` sits 23 mm above it, and must stay off the object).
      max_turn_rad: turns above this are not pivots (past 90 degrees the hand ends under the object).
      offsets: fractions in [0, 1) of the box's half-extent along a's horizontal part.

    Returns:
      ``[PivotGrasp, ...]``: the handle's, then per offset; per direction; empty when none applies.
    """
    R = check_rotation(R_world_obj, "R_world_obj")
    gripper = Gripper() if gripper is None else gripper
    if not 0 <= int(condition) < len(spec.standing_names):
        raise ValueError(f"{spec.name}: standing condition {condition!r} out of range 0..{len(spec.standing_names) - 1}")
    if not (np.isfinite(tol_rad) and 0 <= tol_rad < np.pi / 2):
        raise ValueError(f"tol_rad must lie in [0, pi/2), got {tol_rad!r}")
    if not (np.isfinite(depth_m) and depth_m >= 0):
        raise ValueError(f"depth_m must be a finite number >= 0, got {depth_m!r}")
    if any(not (np.isfinite(o) and 0 <= o < 1) for o in offsets):
        raise ValueError(f"offsets must lie in [0, 1), got {offsets!r}")
    a = spec.standing_axes_obj[int(condition)]
    w = R.T @ np.array([0.0, 0.0, 1.0])
    angle = float(np.arccos(np.clip(a @ w, -1.0, 1.0)))
    h = np.cross(a, w)
    if angle <= tol_rad or angle > max_turn_rad or np.linalg.norm(h) < 1e-6:
        return []
    h = h / np.linalg.norm(h)
    d = a - (a @ w) * w
    d = d / np.linalg.norm(d)
    size = spec.bbox_size
    B = np.stack([h, -w, np.cross(h, -w)])
    return [PivotGrasp(T_obj_grasp=T, axis_obj=h, angle=angle, turn_axes_obj=B, width_m=span)
            for T, span in _grasps_from_above(spec, w, h, gripper, depth_m,
                                              [off * 0.5 * float(np.abs(d) @ size) * d for off in offsets])]


def _grasps_from_above(spec: ObjectSpec, w: np.ndarray, closing: np.ndarray, gripper: Gripper, depth_m: float,
                       shifts: list[np.ndarray]) -> list[tuple[np.ndarray, float]]:
    """Grasps (4, 4) in the object frame that approach along -w (w: the table normal in the object
    frame) and close along ``closing`` (unit, perpendicular to w), with the span of the fingers:
    first across the handle (where ``closing`` lies within 15 degrees of G_f's closing axis: the
    handle fits the hand by design), on the vertical through its centre; then, where the bounding
    box fits the hand along ``closing``, on the vertical through the box centre moved by each of
    ``shifts`` (3,). Each grasp's point lies ``depth_m`` under the box's top (at most half the box's
    height along w); each comes with both directions of the closing axis."""
    size = spec.bbox_size
    width = float(np.abs(closing) @ size)
    depth = min(float(depth_m), 0.5 * float(np.abs(w) @ size))
    sites = []  # (point inside the box whose vertical the grasp is on, width the fingers span)
    R_g = spec.T_obj_grasp[:3, :3]
    if abs(closing @ R_g[:, 2]) >= np.cos(np.deg2rad(15.0)):
        handle = np.clip(spec.T_obj_grasp[:3, 3] + spec.handle_depth_m * R_g[:, 1], 0.0, size)
        sites.append((handle, min(width, gripper.max_opening_m)))
    if width <= gripper.max_opening_m:
        sites += [(0.5 * size + shift, width) for shift in shifts]
    out = []
    for q, span in sites:
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # w's tiny components are masked
            t_exit = np.where(w > 1e-9, (size - q) / w, np.where(w < -1e-9, -q / w, np.inf))
        origin = q + (float(np.min(t_exit)) - depth) * w  # the box's top along w, then down into it
        for sign in (1.0, -1.0):
            y, z = -w, sign * closing
            T = np.eye(4)
            T[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
            T[:3, 3] = origin
            out.append((T, span))
    return out



def plan_step(arm, spec, T_world_obj, R_world_obj_goal, key, config: EpisodeConfig, T_world_base,
              q_home) -> tuple[PlanResult, PlanKind]:
    """The step's plan and its kind, for the object at ``T_world_obj`` (4, 4) (estimated, snapped)
    and the nominal orientation ``R_world_obj_goal`` (3, 3), both in the world frame.

    Nominal goal: Algorithm 1 towards the nominal. When the object is off its support face and that
    plan does not stand it on the face (or there is none), the support-face search runs instead:
    stand it up at any heading first (the paper: bring it to its stable standing pose in one step),
    later steps turn it to the nominal about the table normal; a turn towards the nominal while it
    still lies off its face would only undo the search's look-ahead turns. Support-face goal: that
    search.
    """
    args = (arm, spec, T_world_obj, key, config, T_world_base, q_home)
    tol_deg = np.degrees(config.success_tol_rad)
    if config.goal == Goal.NOMINAL:
        result = _plan_towards(arm, spec, T_world_obj, R_world_obj_goal, key, config, T_world_base, q_home, (0.0,))
        off_face = goal_error(T_world_obj[:3, :3], spec, Goal.SUPPORT_FACE) >= tol_deg
        if not off_face or (result.plan is not None and goal_error(
                result.plan.T_world_obj_final[:3, :3], spec, Goal.SUPPORT_FACE) < tol_deg):
            return result, PlanKind.TOWARDS_GOAL
        fallback, kind = _plan_support_face(*args, R_world_obj_goal=R_world_obj_goal,
                                            headings_deg=config.support_face_yaws_deg[1:])
        if fallback.plan is not None and kind != PlanKind.HEADING_FALLBACK:
            return fallback, kind
        return (result, PlanKind.TOWARDS_GOAL) if result.plan is not None else (fallback, kind)
    return _plan_support_face(*args, R_world_obj_goal=R_world_obj_goal, headings_deg=config.support_face_yaws_deg)



def _plan_support_face(arm, spec, T_world_obj, key, config: EpisodeConfig, T_world_base, q_home, *,
                       R_world_obj_goal, headings_deg) -> tuple[PlanResult, PlanKind]:
    """Stand the object on its support face: (1) a single re-grasp that does it; else (2) a turn
    about the table normal after which one does (look-ahead); else (3) a turn onto another resting
    pose of S after which one does (look-ahead); else (4) Algorithm 1 towards each heading of the
    support face, the first plan found (the object moves, and the next image may show a way). With
    ``config.pivot``, pivot re-grasps (:func:`pivot_grasps`) come between (1) and (2)."""
    tol = config.success_tol_rad
    stand = _plan_stand(arm, spec, T_world_obj, key, config, T_world_base, q_home)
    if stand is not None:
        return stand, PlanKind.STAND
    if config.pivot:
        pivot = _plan_pivot(arm, spec, T_world_obj, key, config, T_world_base, q_home)
        if pivot is not None:
            return pivot, PlanKind.PIVOT
    if config.reposition_step_deg > 0:
        turn = _plan_reposition(arm, spec, T_world_obj, key, config, T_world_base, q_home)
        if turn is not None:
            return turn, PlanKind.REPOSITION
    if config.via_rest:
        over = _plan_via_rest(arm, spec, T_world_obj, key, config, T_world_base, q_home)
        if over is not None:
            return over, PlanKind.VIA_REST
    result = _plan_towards(arm, spec, T_world_obj, R_world_obj_goal, key,
                           dataclasses.replace(config, goal=Goal.SUPPORT_FACE), T_world_base, q_home, headings_deg)
    if result.plan is not None and goal_error(result.plan.T_world_obj_final[:3, :3], spec,
                                               Goal.SUPPORT_FACE) < np.degrees(tol):
        return result, PlanKind.STAND
    if result.plan is None:
        ahead = ", nor after a turn about the table normal" if config.reposition_step_deg > 0 else ""
        result = dataclasses.replace(result, reason=f"no re-grasp stands the object on its support face (directly{ahead}), "
                                                    f"and Algorithm 1 towards its headings finds none: {result.reason}")
    return result, PlanKind.HEADING_FALLBACK



def _plan_turn(arm, spec, T_world_obj, axis: int, angle: float, key, config: EpisodeConfig, T_world_base,
               q_home) -> PlanResult:
    """Algorithm 1 asked for exactly one turn, by ``angle`` (radians) about object axis ``axis``, with
    every grasp of the planner and no halving (its eps is set between the angle and its half; the
    static level count is kept, so nothing recompiles)."""
    planner = config.planner
    search = dataclasses.replace(planner.search, eps_rad=0.5 * (1.0 + planner.search.halving) * abs(angle))
    planner = dataclasses.replace(planner, search=search, static_levels=planner.levels)
    R_goal = T_world_obj[:3, :3] @ exp_so3_np(angle * np.eye(3)[axis])
    return plan_reorientation(arm, spec, T_world_obj, key, planner, R_world_obj_goal=R_goal,
                              T_world_base=T_world_base, q_start=q_home)



def _plan_about(arm, spec, T_world_obj, T_obj_grasp, axis_obj, angle: float, key, config: EpisodeConfig,
                T_world_base, q_home, *, rests_as_now: bool = False, placed_up_obj=None) -> PlanResult:
    """Algorithm 1 asked for exactly one turn, by ``angle`` (radians) about the unit object-frame
    axis ``axis_obj`` (3,) through the grasp point, with ``T_obj_grasp`` (4, 4) as G_f and no other
    grasp (it is made for this turn); as in :func:`_plan_turn`, no halving and no recompiling. With
    ``rests_as_now``, Evaluate also accepts the way the object rests now (its present up axis joins
    S): a turn about the table normal leaves it resting as it does, in S or not; ``placed_up_obj``
    (3,) likewise accepts a placement with that axis up (a topple's, released short of a face; its
    fall is judged by the critical angle, so Evaluate by physics, which would expect it to rest as
    placed, is off for that call)."""
    planner = config.planner
    n = np.asarray(axis_obj, np.float64)
    helper = np.eye(3)[int(np.argmin(np.abs(n)))]
    u = np.cross(n, helper)
    u = u / np.linalg.norm(u)
    B = np.stack([n, u, np.cross(n, u)])  # roll about axis_obj
    search = dataclasses.replace(planner.search, eps_rad=0.5 * (1.0 + planner.search.halving) * abs(angle))
    planner = dataclasses.replace(planner, search=search, static_levels=planner.levels, alternative_grasps_deg=(),
                                  grasp_search=None, turn_axes_obj=tuple(map(tuple, B)),
                                  physics=None if placed_up_obj is not None else planner.physics)
    R_goal = T_world_obj[:3, :3] @ exp_so3_np(angle * n)
    spec_turn = dataclasses.replace(spec, T_obj_grasp=T_obj_grasp)
    extra = ([T_world_obj[:3, :3].T @ np.array([0.0, 0.0, 1.0])] if rests_as_now else []) + (
        [] if placed_up_obj is None else [np.asarray(placed_up_obj, np.float64)])
    if extra:
        spec_turn = dataclasses.replace(spec_turn, standing_axes_obj=np.vstack([spec.standing_axes_obj, *extra]),
                                        standing_names=(*spec.standing_names, *[f"accepted_{i}" for i in range(len(extra))]))
    return plan_reorientation(arm, spec_turn, T_world_obj, key, planner, R_world_obj_goal=R_goal,
                              T_world_base=T_world_base, q_start=q_home)



def _plan_pivot(arm, spec, T_world_obj, key, config: EpisodeConfig, T_world_base, q_home) -> PlanResult | None:
    """The first executable pivot re-grasp (:func:`pivot_grasps`) that ends on the support face, or
    None; where no full pivot is executable, the first topple (``config.topple_deg``)."""
    tol = config.success_tol_rad
    grasps = pivot_grasps(spec, T_world_obj[:3, :3], 0, tol)
    for g in grasps:
        result = _plan_about(arm, spec, T_world_obj, g.T_obj_grasp, g.axis_obj, g.angle, key, config, T_world_base,
                             q_home)
        if result.plan is not None and goal_error(result.plan.T_world_obj_final[:3, :3], spec,
                                                   Goal.SUPPORT_FACE) < np.degrees(tol):
            return result
    a = spec.standing_axes_obj[0]
    topple_grasps = [g for d in config.topple_depths_mm for g in pivot_grasps(spec, T_world_obj[:3, :3], 0, tol,
                                                                              depth_m=1e-3 * d)]
    for short_deg in config.topple_deg:
        short = np.deg2rad(short_deg)
        for g in topple_grasps:
            if short >= g.angle or short > topple_limit_rad(spec, a, g.axis_obj) - np.deg2rad(10.0):
                continue
            turn = g.angle - short
            R_place = T_world_obj[:3, :3] @ exp_so3_np(turn * g.axis_obj)
            result = _plan_about(arm, spec, T_world_obj, g.T_obj_grasp, g.axis_obj, turn, key, config, T_world_base,
                                 q_home, placed_up_obj=R_place.T @ np.array([0.0, 0.0, 1.0]))
            if result.plan is None:
                continue
            T_fallen = topple(spec, result.plan.T_world_obj_final, g.axis_obj, short)
            if goal_error(T_fallen[:3, :3], spec, Goal.SUPPORT_FACE) < np.degrees(tol):
                return dataclasses.replace(result, plan=dataclasses.replace(result.plan, T_world_obj_settled=T_fallen))
    return None



def topple_limit_rad(spec: ObjectSpec, up_obj: np.ndarray, axis_obj: np.ndarray) -> float:
    """The box's critical angle, radians: tilted about ``axis_obj`` (3,) by less than this off resting
    with ``up_obj`` (3,) up, on an edge of that face, its centre lies over the face and it falls back
    onto it (the centre of mass taken at the box centre: the spec knows no other)."""
    c = np.cross(up_obj, axis_obj)
    half_w = 0.5 * float(np.abs(c) @ spec.bbox_size) / max(float(np.linalg.norm(c)), 1e-12)
    half_h = 0.5 * float(np.abs(up_obj) @ spec.bbox_size)
    return float(np.arctan2(half_w, half_h))


def topple(spec: ObjectSpec, T_world_obj: np.ndarray, axis_obj: np.ndarray, angle: float) -> np.ndarray:
    """(4, 4) where a box placed at ``T_world_obj`` (4, 4) comes to rest when it falls by ``angle``
    (radians) about ``axis_obj`` (3, object frame, horizontal) over its lowest edge: turned about the
    line through its lowest corner along that axis, then on the table."""
    T = check_rigid(T_world_obj, "T_world_obj")
    R = T[:3, :3]
    corners = spec.bbox_corners_obj() @ R.T + T[:3, 3]
    pivot = corners[int(np.argmin(corners[:, 2]))]
    R_fall = R @ exp_so3_np(float(angle) * np.asarray(axis_obj, np.float64)) @ R.T  # world-frame turn
    out = np.eye(4)
    out[:3, :3] = R_fall @ R
    out[:3, 3] = pivot + R_fall @ (T[:3, 3] - pivot)
    return _on_table(spec, out)



def _plan_spin(arm, spec, T_world_obj, angle: float, key, config: EpisodeConfig, T_world_base,
               q_home) -> PlanResult | None:
    """A turn by ``angle`` (radians) about the table normal with a grasp from above
    (:func:`_grasps_from_above`, closing along each horizontal axis of the object that fits), for a
    pose whose handle family approaches only from the side (a box lying on its end), or None."""
    w = T_world_obj[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    for i in np.argsort(spec.bbox_size):  # narrowest first
        c = np.eye(3)[i]
        if abs(c @ w) > np.sin(np.deg2rad(10.0)):
            continue
        c = c - (c @ w) * w
        for T_obj_grasp, _ in _grasps_from_above(spec, w, c / np.linalg.norm(c), Gripper(), 0.015, [np.zeros(3)]):
            result = _plan_about(arm, spec, T_world_obj, T_obj_grasp, w, angle, key, config, T_world_base, q_home,
                                 rests_as_now=True)
            if result.plan is not None:
                return result
    return None



def _settled(spec, T_world_obj: np.ndarray, snap_deg: float) -> np.ndarray:
    """(4, 4) the planner's predicted outcome as the next step will see it: snapped onto its nearest
    resting pose of S when within ``snap_deg`` of it (as the loop snaps an estimate), else as it is,
    on the table. The prediction is released a little above the table (the place clearance); a
    look-ahead that plans the next re-grasp from there plans for a pose the object never takes, and a
    stand-up feasible only from a few millimetres up is refused once it lands."""
    m, tilt = nearest_condition(spec, T_world_obj[:3, :3])
    if np.degrees(tilt) < snap_deg:
        return snap_to_rest(spec, T_world_obj, m)
    return _on_table(spec, T_world_obj)  # a resting pose outside S (a turn about the normal keeps it)



def _plan_stand(arm, spec, T_world_obj, key, config: EpisodeConfig, T_world_base, q_home) -> PlanResult | None:
    """The first executable single re-grasp (smallest turn first) that ends on the support face, or None."""
    tol = config.success_tol_rad
    for axis, angle in stand_turns(spec, T_world_obj[:3, :3], tol):
        result = _plan_turn(arm, spec, T_world_obj, axis, angle, key, config, T_world_base, q_home)
        if result.plan is not None and goal_error(result.plan.T_world_obj_final[:3, :3], spec,
                                                   Goal.SUPPORT_FACE) < np.degrees(tol):
            return result
    return None



def _stands_next(arm, spec, T_world_obj, key, config: EpisodeConfig, T_world_base, q_home) -> bool:
    """Whether one re-grasp stands the object up from ``T_world_obj``: a single-axis turn, or (with
    ``config.pivot``) a pivot re-grasp."""
    if _plan_stand(arm, spec, T_world_obj, key, config, T_world_base, q_home) is not None:
        return True
    return bool(config.pivot) and _plan_pivot(arm, spec, T_world_obj, key, config, T_world_base, q_home) is not None



def _plan_reposition(arm, spec, T_world_obj, key, config: EpisodeConfig, T_world_base, q_home) -> PlanResult | None:
    """Look-ahead of two re-grasps: a turn about the table normal, then one that stands the object up
    (:func:`_stands_next`: a pivot re-grasp counts; which headings allow one depends on where the arm is).

    The table normal must be an object axis (true of a snapped resting pose of a box-aligned S);
    turns are tried smallest first, each with the planner's own predicted outcome checked for a
    stand. When one works, the next larger turn in the same direction is preferred if it works too,
    so that the object lands inside the region of headings that allow the stand rather than on its
    edge (execution and the next estimate are a few degrees off)."""
    R = T_world_obj[:3, :3]
    axis = int(np.argmax(np.abs(R[2])))  # object axis along the table normal
    if abs(R[2, axis]) < np.cos(np.deg2rad(1.0)):
        return None
    sign = float(np.sign(R[2, axis]))  # turning about world z by d is turning about that axis by sign * d
    step = np.deg2rad(config.reposition_step_deg)
    n = int(np.floor(np.pi / step + 1e-9))
    turns = [s * k * step for k in range(1, n + 1) for s in (1.0, -1.0)]
    turns = [d for d in turns if abs(d) < np.pi - 1e-9] + ([_HALF_TURN, -_HALF_TURN] if n * step >= np.pi - 1e-9 else [])
    if axis == 1:  # pitch: beyond 90 degrees Algorithm 1 cannot be asked for it
        turns = [d for d in turns if abs(d) < np.pi / 2 - 1e-6]
    memo: dict[float, PlanResult | None] = {}

    def works(d: float) -> PlanResult | None:
        if d not in memo:
            res = _plan_turn(arm, spec, T_world_obj, axis, sign * d, key, config, T_world_base, q_home)
            if res.plan is None and config.pivot:
                res = _plan_spin(arm, spec, T_world_obj, d, key, config, T_world_base, q_home) or res
            ok = res.plan is not None and _stands_next(arm, spec, _settled(spec, res.plan.T_world_obj_final, config.rest_snap_deg), key,
                                                       config, T_world_base, q_home)
            memo[d] = res if ok else None
        return memo[d]

    for d in turns:
        if works(d) is None:
            continue
        deeper = d + np.copysign(step, d)
        if abs(deeper) < np.pi - 1e-9 and (axis != 1 or abs(deeper) < np.pi / 2 - 1e-6) and works(deeper) is not None:
            return memo[deeper]
        return memo[d]
    return None



def _plan_via_rest(arm, spec, T_world_obj, key, config: EpisodeConfig, T_world_base, q_home) -> PlanResult | None:
    """Look-ahead of two re-grasps through another resting pose: a single-axis turn that puts the
    object on another condition of S (smallest turn first, over every condition but the support face
    and the present one), kept when the planner's predicted outcome rests on that condition and a
    single re-grasp stands the object up from there (:func:`_stands_next`); then, with
    ``config.pivot``, pivot re-grasps onto those conditions the same way; or None."""
    tol = config.success_tol_rad
    m_now, _ = nearest_condition(spec, T_world_obj[:3, :3])
    if m_now == 0:
        return None
    options = sorted(((abs(angle), m, axis, angle) for m in range(1, len(spec.standing_names)) if m != m_now
                      for axis, angle in turns_to_condition(spec, T_world_obj[:3, :3], m, tol)),
                     key=lambda o: (round(o[0], 6), o[1], o[2]))
    for _, m, axis, angle in options:
        res = _plan_turn(arm, spec, T_world_obj, axis, angle, key, config, T_world_base, q_home)
        if res.plan is None:
            continue
        m_end, tilt = nearest_condition(spec, res.plan.T_world_obj_final[:3, :3])
        if m_end != m or tilt > tol:
            continue
        if _stands_next(arm, spec, _settled(spec, res.plan.T_world_obj_final, config.rest_snap_deg), key, config, T_world_base, q_home):
            return res
    if not config.pivot:
        return None
    # Then pivots onto the other conditions (a thin box upside down goes onto its end, smallest turn first).
    pivots = sorted(((g.angle, m, i, g) for m in range(1, len(spec.standing_names)) if m != m_now
                     for i, g in enumerate(pivot_grasps(spec, T_world_obj[:3, :3], m, tol))), key=lambda o: o[:3])
    for _, m, _, g in pivots:
        res = _plan_about(arm, spec, T_world_obj, g.T_obj_grasp, g.axis_obj, g.angle, key, config, T_world_base, q_home)
        if res.plan is None:
            continue
        m_end, tilt = nearest_condition(spec, res.plan.T_world_obj_final[:3, :3])
        if m_end != m or tilt > tol:
            continue
        if _stands_next(arm, spec, _settled(spec, res.plan.T_world_obj_final, config.rest_snap_deg), key, config,
                        T_world_base, q_home):
            return res
    return None



def _plan_towards(arm, spec, T_world_obj, R_world_obj_goal, key, config: EpisodeConfig, T_world_base, q_home,
                  yaws_deg):
    """Run Algorithm 1 towards the nominal turned by each yaw; for the support-face goal, return the first
    plan that stands the object on its support face, else the first plan found (else the first result)."""
    first = None
    for yaw in yaws_deg:
        c, s = np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw))
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        result = plan_reorientation(arm, spec, T_world_obj, key, config.planner,
                                    R_world_obj_goal=Rz @ R_world_obj_goal,  # the goal turned about the table normal
                                    T_world_base=T_world_base, q_start=q_home)
        if first is None or (first.plan is None and result.plan is not None):
            first = result
        if result.plan is not None and config.goal == Goal.SUPPORT_FACE:
            if goal_error(result.plan.T_world_obj_final[:3, :3], spec, config.goal) < np.degrees(config.success_tol_rad):
                return result
    return first


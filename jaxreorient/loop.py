"""The vision-in-the-loop episode of the paper's Fig. 2: render, estimate, check, plan, execute, repeat.

The loop talks to the world only through :class:`jaxreorient.world.World` (``render``,
``execute``), so a real robot can stand in for the simulation; the ground truth
(``object_pose``) is read only for the metrics of each step, never for decisions.

Beyond the paper's loop, two things decide each step (see :class:`EpisodeConfig`):

* the estimate is snapped onto the nearest resting pose of S (the object has settled between
  re-grasps, so a tilt off a resting face is estimation error, not something to correct);
* for the support-face goal (Case 2) the loop enumerates the single-axis turns that stand the
  object on its support face (:func:`stand_turns`) and asks the planner for each; when the arm can
  do none of them from here, it looks one re-grasp ahead for a turn about the table normal after
  which it can (the face-down hammer, say, can be flipped only from a few headings).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import numpy as np

from jaxreorient.algorithm1 import AXES, reorientation_delta
from jaxreorient.geometry import exp_so3_np, geodesic_angle
from jaxreorient.kinematics import Arm
from jaxreorient.perception.estimator import PoseEstimator
from jaxreorient.planning import PlannerConfig, PlanResult, plan_reorientation
from jaxreorient.spec import ObjectSpec, rotation_taking

__all__ = [
    "PLAN_KINDS",
    "EpisodeConfig",
    "EpisodeResult",
    "Goal",
    "StepRecord",
    "nearest_condition",
    "run_episode",
    "snap_to_rest",
    "stand_turns",
]


class Goal:
    """What counts as done."""

    NOMINAL = "nominal"
    """Case 1: within ``success_tol`` of the nominal orientation."""
    SUPPORT_FACE = "support_face"
    """Case 2: standing on the support face (condition 0 of S) within ``success_tol``."""


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Settings of one episode."""

    goal: str = Goal.NOMINAL
    """``"nominal"`` (Case 1) or ``"support_face"`` (Case 2)."""
    success_tol_rad: float = float(np.deg2rad(5.0))
    """Tolerance of the goal test (the paper: 5 degrees), radians."""
    max_steps: int = 6
    """Re-grasps before giving up."""
    planner: PlannerConfig = PlannerConfig()
    """Algorithm 1 and the arm plan."""
    seed: int = 0
    """Seed of the planner's IK keys."""
    support_face_yaws_deg: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0)
    """Case 2 (goal ``support_face``), last resort: when neither a single re-grasp of
    :func:`stand_turns` nor the look-ahead (``reposition_step_deg``) stands the object up,
    Algorithm 1 is run towards the nominal turned by each of these yaws (any heading on the support
    face will do) and the first plan found is taken, so that the object moves and the next image may
    show a way. Degrees. Beyond the paper, which targets the nominal only."""
    rest_snap_deg: float = 15.0
    """Between re-grasps the object has settled, so it lies in a resting pose: an estimate whose
    nearest condition of S is within this angle (degrees) is turned onto it (the smallest rotation
    that makes that axis vertical, the box dropped onto the table) before the goal test and the
    planning. Estimation error is then not taken for a tilt to correct (a phantom re-grasp, or an
    object that stands but is not believed to). 0 turns it off."""
    reposition_step_deg: float = 10.0
    """Support-face goal: when no single re-grasp stands the object on its support face, look ahead
    over turns about the table normal (in steps of this many degrees, smallest first, up to a half
    turn) for one that is executable and after which a single re-grasp does, and take it. 0 turns
    the look-ahead off."""

    def __post_init__(self) -> None:
        if self.goal not in (Goal.NOMINAL, Goal.SUPPORT_FACE):
            raise ValueError(f"goal must be 'nominal' or 'support_face', got {self.goal!r}")
        if not (0 < self.success_tol_rad < np.pi):
            raise ValueError(f"success_tol_rad must lie in (0, pi), got {self.success_tol_rad!r}")
        if int(self.max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps!r}")
        if not (np.isfinite(self.rest_snap_deg) and 0 <= self.rest_snap_deg < 45):
            raise ValueError(f"rest_snap_deg must lie in [0, 45) degrees, got {self.rest_snap_deg!r}")
        if not (np.isfinite(self.reposition_step_deg) and (self.reposition_step_deg == 0
                                                          or 1 <= self.reposition_step_deg <= 90)):
            raise ValueError(f"reposition_step_deg must be 0 (off) or lie in [1, 90] degrees, "
                             f"got {self.reposition_step_deg!r}")


@dataclasses.dataclass
class StepRecord:
    """One pass of the loop."""

    step: int
    t_s: float
    """Seconds since the episode started (wall clock)."""
    found: bool
    """Whether the pose estimate succeeded."""
    status: str
    """Pose estimator status."""
    T_world_obj_est: np.ndarray | None
    """(4, 4) the estimator's pose (before the resting-pose snap)."""
    T_world_obj_true: np.ndarray | None
    est_err_deg: float | None
    """Rotation error of the estimate (needs ground truth)."""
    goal_err_est_deg: float | None
    """Distance to the goal according to the estimate (after the resting-pose snap)."""
    goal_err_true_deg: float | None
    """Distance to the goal according to the ground truth."""
    A_deg: list[float] | None
    """(roll, pitch, yaw) of R_EN, degrees."""
    plan: dict[str, Any] | None
    """The chosen plan (axis, angle_deg, level, grasp_index, kind) or None."""
    outcome: str
    """``"done"``, ``"executed"``, ``"not_found"``, ``"no_plan"``, ``"execution_failed"``, ``"step_limit"``."""
    reason: str | None
    timings_ms: dict[str, float]
    num_matches: int = 0
    num_inliers: int = 0
    execution: dict[str, Any] | None = None
    rest_condition: str | None = None
    """The condition of S the estimate was snapped onto (None: no snap)."""
    snap_deg: float | None = None
    """Angle of that snap, degrees (how far the estimate was from resting exactly in it)."""

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k in ("T_world_obj_est", "T_world_obj_true"):
            d[k] = None if d[k] is None else np.asarray(d[k]).tolist()
        return d


@dataclasses.dataclass
class EpisodeResult:
    success: bool
    """Goal reached according to the ground truth when available (else the estimate): the paper's
    measure (the object ends within the tolerance of the goal), whatever the loop believed."""
    reason: str
    steps: list[StepRecord]
    final_goal_err_deg: float | None

    @property
    def num_regrasps(self) -> int:
        return sum(1 for s in self.steps if s.outcome == "executed")

    @property
    def done_by_estimate(self) -> bool:
        """Whether the loop itself ended believing the goal reached (its last step is ``"done"``).
        With ground truth, ``success and not done_by_estimate`` is an object at the goal that the
        estimate did not recognise, ``done_by_estimate and not success`` a false "done"."""
        return bool(self.steps) and self.steps[-1].outcome == "done"

    def to_dict(self) -> dict[str, Any]:
        return {"success": self.success, "done_by_estimate": self.done_by_estimate, "reason": self.reason,
                "num_regrasps": self.num_regrasps, "final_goal_err_deg": self.final_goal_err_deg,
                "steps": [s.to_dict() for s in self.steps]}


def _goal_error(R_world_obj: np.ndarray, spec: ObjectSpec, goal: str) -> float:
    """Degrees from the goal: geodesic angle to the nominal, or tilt of the support axis (condition 0)."""
    if goal == Goal.NOMINAL:
        return float(np.degrees(geodesic_angle(R_world_obj, spec.T_world_obj_nominal[:3, :3])))
    up = R_world_obj @ spec.standing_axes_obj[0]
    return float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0))))


def nearest_condition(spec: ObjectSpec, R_world_obj: np.ndarray) -> tuple[int, float]:
    """The condition of S whose axis points closest to the table normal, and that angle (radians).

    Args:
      R_world_obj: (3, 3) the object's orientation.
    """
    cos_tilt = (_check_R(R_world_obj) @ spec.standing_axes_obj.T)[2]  # (M,)
    m = int(np.argmax(cos_tilt))
    return m, float(np.arccos(np.clip(cos_tilt[m], -1.0, 1.0)))


def snap_to_rest(spec: ObjectSpec, T_world_obj: np.ndarray, condition: int) -> np.ndarray:
    """(4, 4) ``T_world_obj`` turned by the smallest rotation that makes condition ``condition``'s
    axis vertical (about the bounding-box centre), then moved along the table normal so that the
    lowest box corner touches the table (z = 0): the resting pose nearest the given one."""
    T = np.asarray(T_world_obj, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_obj must be a finite (4, 4) pose, got shape {T.shape}")
    _check_R(T[:3, :3])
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
    out[2, 3] -= (spec.bbox_corners_obj() @ R_new.T + out[:3, 3])[:, 2].min()
    return out


def _check_R(R_world_obj) -> np.ndarray:
    """(3, 3) float64 rotation, or a ValueError (loose tolerance: estimates come from float32 solves)."""
    R = np.asarray(R_world_obj, np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"R_world_obj must be a finite (3, 3) rotation, got shape {R.shape}")
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > 1e-5 or np.linalg.det(R) <= 0:
        raise ValueError(f"R_world_obj is not a rotation (orthonormality error {err:.2e}, det {np.linalg.det(R):.3g})")
    return R


_HALF_TURN = np.pi - 1e-3
"""A half turn asked of the planner: exactly pi would leave its direction to rounding in the
roll-pitch-yaw decomposition, so both directions are asked for explicitly, 0.06 degrees short."""


def stand_turns(spec: ObjectSpec, R_world_obj: np.ndarray, tol_rad: float) -> list[tuple[int, float]]:
    """Single-axis turns that stand the object on its support face (condition 0 of S).

    A turn by theta about the object's own axis e (``R_world_obj @ Rot(e, theta)``) brings the
    support axis a to the table normal when ``Rot(e, theta) a = w``, w the normal in the object
    frame; it exists when a and w make the same angle with e (within ``tol_rad``). Pitch turns are
    kept only below 90 degrees (a larger one decomposes into roll and yaw, so Algorithm 1 could not
    be asked for it); a half turn comes in both directions (the arm may manage only one of them).

    Args:
      R_world_obj: (3, 3) the object's orientation.
      tol_rad: how far (radians) the support axis may end from vertical.

    Returns:
      ``[(axis, angle_rad), ...]``, smallest turn first (ties: roll, pitch, yaw).
    """
    R = _check_R(R_world_obj)
    if not (np.isfinite(tol_rad) and 0 <= tol_rad < np.pi / 2):
        raise ValueError(f"tol_rad must lie in [0, pi/2), got {tol_rad!r}")
    a = spec.standing_axes_obj[0]
    w = R.T @ np.array([0.0, 0.0, 1.0])
    turns = []
    for axis in range(3):
        e = np.eye(3)[axis]
        if abs(np.arccos(np.clip(e @ a, -1, 1)) - np.arccos(np.clip(e @ w, -1, 1))) > tol_rad:
            continue
        a_p, w_p = a - (e @ a) * e, w - (e @ w) * e
        if np.linalg.norm(a_p) < 1e-6 or np.linalg.norm(w_p) < 1e-6:
            continue  # the support axis lies along e: turning about e cannot change its tilt
        theta = float(np.arctan2(e @ np.cross(a_p, w_p), a_p @ w_p))
        if abs(theta) < 1e-6:
            continue  # standing already
        if np.pi - abs(theta) < np.deg2rad(3.0):
            options = [np.copysign(_HALF_TURN, theta), -np.copysign(_HALF_TURN, theta)]
        else:
            options = [theta]
        for th in options:
            if axis == 1 and abs(th) >= np.pi / 2 - 1e-6:
                continue
            turns.append((axis, float(th)))
    return sorted(turns, key=lambda t: (round(abs(t[1]), 6), t[0]))


def run_episode(
    world,
    estimator: PoseEstimator,
    arm: Arm,
    spec: ObjectSpec,
    config: EpisodeConfig = EpisodeConfig(),
    *,
    T_world_base: np.ndarray | None = None,
    q_home: np.ndarray | None = None,
    logger=None,
    on_step=None,
) -> EpisodeResult:
    """Run one episode until the goal is reached (by the estimate), no plan exists, the object is lost,
    or ``max_steps`` re-grasps are spent.

    Args:
      world: implements ``render() -> Frame`` and ``execute(plan, spec) -> dict``; ``object_pose()``
        is used for metrics if present.
      estimator: the pose estimator (its database's nominal view gives R_CN).
      arm: the arm's kinematics.
      spec: the object.
      logger: optional :class:`jaxreorient.logging_mcap.EpisodeLogger`-like object with ``log_step``.
      on_step: optional callback ``on_step(StepRecord, frame)`` (progress output, pictures).
    """
    T_world_base = np.eye(4) if T_world_base is None else np.asarray(T_world_base, float)
    R_CN_db = estimator.database.R_cam_nominal
    key = jax.random.key(config.seed)
    t0 = time.perf_counter()
    steps: list[StepRecord] = []
    has_truth = hasattr(world, "object_pose")
    reason = f"step limit of {config.max_steps} re-grasps reached"
    for step in range(config.max_steps + 1):
        frame = world.render()
        T_true = world.object_pose() if has_truth else None
        est = estimator.estimate(frame.rgb, frame.K)
        rec = StepRecord(step=step, t_s=time.perf_counter() - t0, found=est.ok, status=est.status.name,
                         T_world_obj_est=None, T_world_obj_true=T_true, est_err_deg=None, goal_err_est_deg=None,
                         goal_err_true_deg=None if T_true is None else _goal_error(T_true[:3, :3], spec, config.goal),
                         A_deg=None, plan=None, outcome="", reason=None, timings_ms={"estimate": est.timings_ms["total"]},
                         num_matches=est.num_matches, num_inliers=est.num_inliers)
        steps.append(rec)
        if not est.ok:
            rec.outcome, rec.reason = "not_found", f"object not found in the image ({est.status.name})"
            reason = rec.reason
            _emit(logger, on_step, rec, frame)
            break
        T_world_obj_est = frame.T_world_cam @ est.T_cam_obj
        rec.T_world_obj_est = T_world_obj_est
        if T_true is not None:
            rec.est_err_deg = float(np.degrees(geodesic_angle(T_world_obj_est[:3, :3], T_true[:3, :3])))
        # The object has settled: plan from the resting pose nearest the estimate.
        T_world_obj = T_world_obj_est
        m, tilt = nearest_condition(spec, T_world_obj_est[:3, :3])
        if np.degrees(tilt) < config.rest_snap_deg:
            T_world_obj = snap_to_rest(spec, T_world_obj_est, m)
            rec.rest_condition, rec.snap_deg = spec.standing_names[m], float(np.degrees(tilt))
        R_CE = frame.T_world_cam[:3, :3].T @ T_world_obj[:3, :3]
        rec.goal_err_est_deg = _goal_error(T_world_obj[:3, :3], spec, config.goal)
        if rec.goal_err_est_deg < np.degrees(config.success_tol_rad):
            rec.outcome, rec.reason = "done", "goal reached (by the estimate)"
            reason = rec.reason
            _emit(logger, on_step, rec, frame)
            break
        if step == config.max_steps:
            rec.outcome, rec.reason = "step_limit", reason
            _emit(logger, on_step, rec, frame)
            break
        # The database was taken with this same fixed head camera, so its nominal view gives R_CN.
        _, A = reorientation_delta(R_CE, R_CN_db)
        rec.A_deg = np.degrees(np.asarray(A)).tolist()
        t_plan = time.perf_counter()
        key, sub = jax.random.split(key)
        result, kind = _plan_step(arm, spec, T_world_obj, R_CE, R_CN_db, frame.T_world_cam, sub, config, T_world_base,
                                  q_home)
        rec.timings_ms["plan"] = 1e3 * (time.perf_counter() - t_plan)
        if result.plan is None:
            rec.outcome, rec.reason = "no_plan", result.reason
            reason = result.reason
            _emit(logger, on_step, rec, frame)
            break
        p = result.plan
        rec.plan = {"axis": AXES[p.axis], "angle_deg": float(np.degrees(p.angle)), "level": p.level,
                    "grasp_index": p.grasp_index, "kind": kind}
        t_exec = time.perf_counter()
        report = world.execute(p, spec)
        rec.timings_ms["execute"] = 1e3 * (time.perf_counter() - t_exec)
        rec.execution = report
        rec.outcome = "executed"
        _emit(logger, on_step, rec, frame)
        if not report.get("ok", True):
            rec.outcome, rec.reason = "execution_failed", report.get("reason", "execution failed")
            reason = rec.reason
            break
    final_err = None
    if has_truth:
        T_final = world.object_pose()
        final_err = _goal_error(T_final[:3, :3], spec, config.goal)
        success = final_err < np.degrees(config.success_tol_rad)
    else:
        success = steps[-1].outcome == "done"
    return EpisodeResult(success=success, reason=reason, steps=steps, final_goal_err_deg=final_err)


PLAN_KINDS = ("towards_goal", "stand", "reposition", "heading_fallback")
"""What a step's plan is for (``StepRecord.plan["kind"]``): Algorithm 1 towards the nominal; a
single re-grasp that stands the object on its support face; a turn about the table normal after
which one does (look-ahead); Algorithm 1 towards a heading of the support face, first plan found."""


def _plan_step(arm, spec, T_world_obj, R_CE, R_CN, T_world_cam, key, config: EpisodeConfig, T_world_base,
               q_home) -> tuple[PlanResult, str]:
    """The step's plan and its kind (:data:`PLAN_KINDS`).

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
        result = _plan_towards(arm, spec, T_world_obj, R_CE, R_CN, T_world_cam, key, config, T_world_base, q_home,
                               (0.0,))
        off_face = _goal_error(T_world_obj[:3, :3], spec, Goal.SUPPORT_FACE) >= tol_deg
        if not off_face or (result.plan is not None and _goal_error(
                result.plan.T_world_obj_final[:3, :3], spec, Goal.SUPPORT_FACE) < tol_deg):
            return result, "towards_goal"
        fallback, kind = _plan_support_face(*args, R_CE=R_CE, R_CN=R_CN, T_world_cam=T_world_cam,
                                            headings_deg=config.support_face_yaws_deg[1:])
        if fallback.plan is not None and kind != "heading_fallback":
            return fallback, kind
        return (result, "towards_goal") if result.plan is not None else (fallback, kind)
    return _plan_support_face(*args, R_CE=R_CE, R_CN=R_CN, T_world_cam=T_world_cam,
                              headings_deg=config.support_face_yaws_deg)


def _plan_support_face(arm, spec, T_world_obj, key, config: EpisodeConfig, T_world_base, q_home, *, R_CE, R_CN,
                       T_world_cam, headings_deg) -> tuple[PlanResult, str]:
    """Stand the object on its support face: (1) a single re-grasp that does it; else (2) a turn
    about the table normal after which one does (look-ahead); else (3) Algorithm 1 towards each
    heading of the support face, the first plan found (the object moves, and the next image may
    show a way)."""
    tol = config.success_tol_rad
    stand = _plan_stand(arm, spec, T_world_obj, key, config, T_world_base, q_home)
    if stand is not None:
        return stand, "stand"
    if config.reposition_step_deg > 0:
        turn = _plan_reposition(arm, spec, T_world_obj, key, config, T_world_base, q_home)
        if turn is not None:
            return turn, "reposition"
    result = _plan_towards(arm, spec, T_world_obj, R_CE, R_CN, T_world_cam, key,
                           dataclasses.replace(config, goal=Goal.SUPPORT_FACE), T_world_base, q_home, headings_deg)
    if result.plan is not None and _goal_error(result.plan.T_world_obj_final[:3, :3], spec,
                                               Goal.SUPPORT_FACE) < np.degrees(tol):
        return result, "stand"
    if result.plan is None:
        ahead = ", nor after a turn about the table normal" if config.reposition_step_deg > 0 else ""
        result = dataclasses.replace(result, reason=f"no re-grasp stands the object on its support face (directly{ahead}), "
                                                    f"and Algorithm 1 towards its headings finds none: {result.reason}")
    return result, "heading_fallback"


def _plan_turn(arm, spec, T_world_obj, axis: int, angle: float, key, config: EpisodeConfig, T_world_base,
               q_home) -> PlanResult:
    """Algorithm 1 asked for exactly one turn, by ``angle`` (radians) about object axis ``axis``, with
    every grasp of the planner and no halving (its eps is set between the angle and its half; the
    static level count is kept, so nothing recompiles)."""
    planner = config.planner
    search = dataclasses.replace(planner.search, eps_rad=0.5 * (1.0 + planner.search.halving) * abs(angle))
    planner = dataclasses.replace(planner, search=search, static_levels=planner.levels)
    return plan_reorientation(arm, spec, T_world_obj, exp_so3_np(angle * np.eye(3)[axis]), key, planner,
                              T_world_base=T_world_base, q_start=q_home)


def _plan_stand(arm, spec, T_world_obj, key, config: EpisodeConfig, T_world_base, q_home) -> PlanResult | None:
    """The first executable single re-grasp (smallest turn first) that ends on the support face, or None."""
    tol = config.success_tol_rad
    for axis, angle in stand_turns(spec, T_world_obj[:3, :3], tol):
        result = _plan_turn(arm, spec, T_world_obj, axis, angle, key, config, T_world_base, q_home)
        if result.plan is not None and _goal_error(result.plan.T_world_obj_final[:3, :3], spec,
                                                   Goal.SUPPORT_FACE) < np.degrees(tol):
            return result
    return None


def _plan_reposition(arm, spec, T_world_obj, key, config: EpisodeConfig, T_world_base, q_home) -> PlanResult | None:
    """Look-ahead of two re-grasps: a turn about the table normal, then one that stands the object up.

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
            ok = res.plan is not None and _plan_stand(arm, spec, res.plan.T_world_obj_final, key, config,
                                                      T_world_base, q_home) is not None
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


def _plan_towards(arm, spec, T_world_obj, R_CE, R_CN, T_world_cam, key, config: EpisodeConfig, T_world_base, q_home,
                  yaws_deg):
    """Run Algorithm 1 towards the nominal turned by each yaw; for the support-face goal, return the first
    plan that stands the object on its support face, else the first plan found (else the first result)."""
    R_world_cam = T_world_cam[:3, :3]
    first = None
    for yaw in yaws_deg:
        c, s = np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw))
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        R_CN_yaw = R_world_cam.T @ Rz @ R_world_cam @ R_CN  # the nominal turned about the table normal
        R_EN, _ = reorientation_delta(R_CE, R_CN_yaw)
        result = plan_reorientation(arm, spec, T_world_obj, np.asarray(R_EN), key, config.planner,
                                    T_world_base=T_world_base, q_start=q_home)
        if first is None or (first.plan is None and result.plan is not None):
            first = result
        if result.plan is not None and config.goal == Goal.SUPPORT_FACE:
            if _goal_error(result.plan.T_world_obj_final[:3, :3], spec, config.goal) < np.degrees(config.success_tol_rad):
                return result
    return first


def _emit(logger, on_step, rec: StepRecord, frame) -> None:
    if logger is not None:
        logger(rec, frame)
    if on_step is not None:
        on_step(rec, frame)

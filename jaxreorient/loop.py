"""The vision-in-the-loop episode of the paper's Fig. 2: render, estimate, check, plan, execute, repeat.

The loop talks to the world only through :class:`jaxreorient.world.World` (``render``,
``execute``), so a real robot can stand in for the simulation; the ground truth
(``object_pose``) is read only for the metrics of each step, never for decisions.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import numpy as np

from jaxreorient.algorithm1 import AXES, reorientation_delta
from jaxreorient.geometry import geodesic_angle
from jaxreorient.kinematics import Arm
from jaxreorient.perception.estimator import PoseEstimator
from jaxreorient.planning import PlannerConfig, plan_reorientation
from jaxreorient.spec import ObjectSpec

__all__ = ["EpisodeConfig", "StepRecord", "EpisodeResult", "run_episode", "Goal"]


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
    """Case 2 (goal ``support_face``): any heading on the support face will do, so Algorithm 1 is
    run towards the nominal turned by each of these yaws, and a plan that stands the object on its
    support face in this one step is preferred (the paper stresses doing that in one step); failing
    that, the first plan found in this order. Beyond the paper, which targets the nominal only."""

    def __post_init__(self) -> None:
        if self.goal not in (Goal.NOMINAL, Goal.SUPPORT_FACE):
            raise ValueError(f"goal must be 'nominal' or 'support_face', got {self.goal!r}")
        if not (0 < self.success_tol_rad < np.pi):
            raise ValueError(f"success_tol_rad must lie in (0, pi), got {self.success_tol_rad!r}")
        if int(self.max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps!r}")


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
    T_world_obj_true: np.ndarray | None
    est_err_deg: float | None
    """Rotation error of the estimate (needs ground truth)."""
    goal_err_est_deg: float | None
    """Distance to the goal according to the estimate."""
    goal_err_true_deg: float | None
    """Distance to the goal according to the ground truth."""
    A_deg: list[float] | None
    """(roll, pitch, yaw) of R_EN, degrees."""
    plan: dict[str, Any] | None
    """The chosen plan (axis, angle_deg, level) or None."""
    outcome: str
    """``"done"``, ``"executed"``, ``"not_found"``, ``"no_plan"``, ``"execution_failed"``."""
    reason: str | None
    timings_ms: dict[str, float]
    num_matches: int = 0
    num_inliers: int = 0
    execution: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k in ("T_world_obj_est", "T_world_obj_true"):
            d[k] = None if d[k] is None else np.asarray(d[k]).tolist()
        return d


@dataclasses.dataclass
class EpisodeResult:
    success: bool
    """Goal reached according to the ground truth when available (else the estimate)."""
    reason: str
    steps: list[StepRecord]
    final_goal_err_deg: float | None

    @property
    def num_regrasps(self) -> int:
        return sum(1 for s in self.steps if s.outcome == "executed")

    def to_dict(self) -> dict[str, Any]:
        return {"success": self.success, "reason": self.reason, "num_regrasps": self.num_regrasps,
                "final_goal_err_deg": self.final_goal_err_deg, "steps": [s.to_dict() for s in self.steps]}


def _goal_error(R_world_obj: np.ndarray, spec: ObjectSpec, goal: str) -> float:
    if goal == Goal.NOMINAL:
        return float(np.degrees(geodesic_angle(R_world_obj, spec.T_world_obj_nominal[:3, :3])))
    up = R_world_obj @ spec.standing_axes_obj[0]
    return float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0))))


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
        rec.goal_err_est_deg = _goal_error(T_world_obj_est[:3, :3], spec, config.goal)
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
        R_EN, A = reorientation_delta(est.R, R_CN_db)
        rec.A_deg = np.degrees(np.asarray(A)).tolist()
        t_plan = time.perf_counter()
        key, sub = jax.random.split(key)
        result = _plan_step(arm, spec, T_world_obj_est, est.R, R_CN_db, frame.T_world_cam, sub, config, T_world_base, q_home)
        rec.timings_ms["plan"] = 1e3 * (time.perf_counter() - t_plan)
        if result.plan is None:
            rec.outcome, rec.reason = "no_plan", result.reason
            reason = result.reason
            _emit(logger, on_step, rec, frame)
            break
        p = result.plan
        rec.plan = {"axis": AXES[p.axis], "angle_deg": float(np.degrees(p.angle)), "level": p.level,
                    "grasp_index": p.grasp_index}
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


def _plan_step(arm, spec, T_world_obj_est, R_CE, R_CN, T_world_cam, key, config: EpisodeConfig, T_world_base, q_home):
    """Algorithm 1 towards the nominal; for the support-face goal, towards each allowed heading.

    For the nominal goal, when no plan towards the nominal exists and the object is off its support
    face, the support-face search runs as a fallback: stand the object up at any heading first, then
    later steps turn it to the nominal about the table normal."""
    if config.goal == Goal.SUPPORT_FACE:
        return _plan_towards(arm, spec, T_world_obj_est, R_CE, R_CN, T_world_cam, key, config, T_world_base, q_home,
                             config.support_face_yaws_deg)
    result = _plan_towards(arm, spec, T_world_obj_est, R_CE, R_CN, T_world_cam, key, config, T_world_base, q_home, (0.0,))
    off_face = _goal_error(T_world_obj_est[:3, :3], spec, Goal.SUPPORT_FACE) >= np.degrees(config.success_tol_rad)
    if result.plan is None and off_face:
        fallback = _plan_towards(arm, spec, T_world_obj_est, R_CE, R_CN, T_world_cam, key,
                                 dataclasses.replace(config, goal=Goal.SUPPORT_FACE), T_world_base, q_home,
                                 config.support_face_yaws_deg[1:])
        if fallback.plan is not None:
            return fallback
    return result


def _plan_towards(arm, spec, T_world_obj_est, R_CE, R_CN, T_world_cam, key, config: EpisodeConfig, T_world_base, q_home,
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
        result = plan_reorientation(arm, spec, T_world_obj_est, np.asarray(R_EN), key, config.planner,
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

"""The vision-in-the-loop episode of the paper's Fig. 2: render, estimate, check, plan, execute, repeat.

The loop talks to the world only through :class:`jaxreorient.world.World` (``render``,
``execute``), so a real robot can stand in for the simulation; the ground truth
(``object_pose``) is read only for the metrics of each step, never for decisions. What it decides
beyond the paper (the resting-pose snap, Case 2's support-face planning) is
:mod:`jaxreorient.loop.policy`.
"""

from __future__ import annotations

import dataclasses
import enum
import time
from typing import Any, Protocol, runtime_checkable

import jax
import numpy as np

from jaxreorient.algorithm1 import AXES
from jaxreorient.geometry import check_rigid, geodesic_angle
from jaxreorient.kinematics import Arm
from jaxreorient.loop.config import EpisodeConfig
from jaxreorient.loop.policy import goal_error, nearest_condition, plan_step, snap_to_rest
from jaxreorient.perception.estimator import PoseEstimator
from jaxreorient.spec import ObjectSpec
from jaxreorient.world import Frame

__all__ = ["StepOutcome", "StepRecord", "EpisodeResult", "StepLogger", "run_episode"]


class StepOutcome(enum.StrEnum):
    """How one step of the loop ended (``StepRecord.outcome``)."""

    PENDING = "pending"
    """The step is still running (never the outcome of a finished step)."""
    DONE = "done"
    """The goal is reached, by the estimate."""
    EXECUTED = "executed"
    """A plan was executed; the loop goes on."""
    NOT_FOUND = "not_found"
    """The pose estimator found no object."""
    NO_PLAN = "no_plan"
    """No plan exists (a new grasp frame is needed)."""
    EXECUTION_FAILED = "execution_failed"
    """The world reported that the plan's execution failed and the object is lost (its report's
    ``"ok"`` False and ``"lost"`` True, or no ``"lost"``); the episode ends."""
    OFF_PLAN = "off_plan"
    """The plan ran, but the world reported that the object did not end where the plan said (``"ok"``
    False, ``"lost"`` False: it slipped in the hand or fell over): it is still on the table, so the
    loop images it again and re-plans from where it lies (the step counts)."""
    COLLISION = "collision"
    """The world stopped the arm on an unexpected contact with the table or the object (its report's
    ``"failure"`` is ``"collision"``); the episode ends."""
    GRASP_MISSED = "grasp_missed"
    """The fingers did not close on the handle (the report's ``"failure"`` is ``"grasp_missed"``): the
    arm backed off, and the loop estimates the pose again and re-plans (the step counts)."""
    STEP_LIMIT = "step_limit"
    """``max_steps`` re-grasps were spent."""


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
    """(roll, pitch, yaw) of R_EN the step's plan was asked for (towards the nominal, or the
    support-face turn the policy chose), degrees."""
    plan: dict[str, Any] | None
    """The chosen plan (axis, angle_deg, level, grasp_index, kind) or None."""
    outcome: StepOutcome
    """How the step ended."""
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
        return sum(1 for s in self.steps if s.outcome == StepOutcome.EXECUTED)

    @property
    def done_by_estimate(self) -> bool:
        """Whether the loop itself ended believing the goal reached (its last step is ``"done"``).
        With ground truth, ``success and not done_by_estimate`` is an object at the goal that the
        estimate did not recognise, ``done_by_estimate and not success`` a false "done"."""
        return bool(self.steps) and self.steps[-1].outcome == StepOutcome.DONE

    def to_dict(self) -> dict[str, Any]:
        return {"success": self.success, "done_by_estimate": self.done_by_estimate, "reason": self.reason,
                "num_regrasps": self.num_regrasps, "final_goal_err_deg": self.final_goal_err_deg,
                "steps": [s.to_dict() for s in self.steps]}



@runtime_checkable
class StepLogger(Protocol):
    """What :func:`run_episode` logs each step to: ``log_step`` is called once per step, after the
    step's outcome is known, with the step's record and the frame it was estimated from."""

    def log_step(self, record: StepRecord, frame: Frame) -> None: ...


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
    the arm collides, or ``max_steps`` re-grasps are spent. A missed grasp, and an object that ends
    away from the plan's prediction but on the table (:attr:`StepOutcome.OFF_PLAN`), are imaged
    again and re-planned: the loop's image, not the plan, says where the object is.

    Args:
      world: implements ``render() -> Frame`` and ``execute(plan, spec) -> dict``; ``object_pose()``
        is used for metrics if present.
      estimator: the pose estimator (its database's nominal view gives R_CN).
      arm: the arm's kinematics.
      spec: the object.
      logger: optional :class:`StepLogger`: its ``log_step(record, frame)`` is called once per step
        (:class:`jaxreorient.logging_mcap.EpisodeMcapWriter` writes an MCAP file).
      on_step: optional callback ``on_step(StepRecord, frame)`` (progress output, pictures), called
        after the logger.
    """
    T_world_base = np.eye(4) if T_world_base is None else check_rigid(T_world_base, "T_world_base")
    if logger is not None and not callable(getattr(logger, "log_step", None)):
        raise ValueError(f"logger must have a log_step(record, frame) method, got {type(logger).__name__}")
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
                         goal_err_true_deg=None if T_true is None else goal_error(T_true[:3, :3], spec, config.goal),
                         A_deg=None, plan=None, outcome=StepOutcome.PENDING, reason=None, timings_ms={"estimate": est.timings_ms["total"]},
                         num_matches=est.num_matches, num_inliers=est.num_inliers)
        steps.append(rec)
        if not est.ok:
            rec.outcome, rec.reason = StepOutcome.NOT_FOUND, f"object not found in the image ({est.status.name})"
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
        rec.goal_err_est_deg = goal_error(T_world_obj[:3, :3], spec, config.goal)
        if rec.goal_err_est_deg < np.degrees(config.success_tol_rad):
            rec.outcome, rec.reason = StepOutcome.DONE, "goal reached (by the estimate)"
            reason = rec.reason
            _emit(logger, on_step, rec, frame)
            break
        if step == config.max_steps:
            rec.outcome, rec.reason = StepOutcome.STEP_LIMIT, reason
            _emit(logger, on_step, rec, frame)
            break
        # The database was taken with this same fixed head camera, so its nominal view in the
        # world (R_world_cam R_CN) is the goal; the planner derives R_EN (eq. 2) from it.
        R_world_goal = frame.T_world_cam[:3, :3] @ R_CN_db
        t_plan = time.perf_counter()
        key, sub = jax.random.split(key)
        result, kind = plan_step(arm, spec, T_world_obj, R_world_goal, sub, config, T_world_base, q_home)
        rec.timings_ms["plan"] = 1e3 * (time.perf_counter() - t_plan)
        rec.A_deg = np.degrees(result.A).tolist()
        if result.plan is None:
            rec.outcome, rec.reason = StepOutcome.NO_PLAN, result.reason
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
        failure = report.get("failure")
        if failure == StepOutcome.GRASP_MISSED:
            rec.outcome, rec.reason = StepOutcome.GRASP_MISSED, report.get("reason", "the grasp missed")
            reason = rec.reason
            _emit(logger, on_step, rec, frame)
            continue
        if failure == StepOutcome.COLLISION:
            rec.outcome, rec.reason = StepOutcome.COLLISION, report.get("reason", "the arm collided")
            reason = rec.reason
            _emit(logger, on_step, rec, frame)
            break
        if report.get("ok", True):
            rec.outcome = StepOutcome.EXECUTED
            _emit(logger, on_step, rec, frame)
            continue
        # A world that does not say whether the object is lost: as before, the episode ends.
        if report.get("lost", True):
            rec.outcome, rec.reason = StepOutcome.EXECUTION_FAILED, report.get("reason") or "execution failed"
            reason = rec.reason
            _emit(logger, on_step, rec, frame)
            break
        rec.outcome, rec.reason = StepOutcome.OFF_PLAN, report.get("reason") or "the object did not end as planned"
        _emit(logger, on_step, rec, frame)
    final_err = None
    if has_truth:
        T_final = world.object_pose()
        final_err = goal_error(T_final[:3, :3], spec, config.goal)
        success = final_err < np.degrees(config.success_tol_rad)
    else:
        success = steps[-1].outcome == StepOutcome.DONE
    return EpisodeResult(success=success, reason=reason, steps=steps, final_goal_err_deg=final_err)



def _emit(logger, on_step, rec: StepRecord, frame) -> None:
    if logger is not None:
        logger.log_step(rec, frame)
    if on_step is not None:
        on_step(rec, frame)


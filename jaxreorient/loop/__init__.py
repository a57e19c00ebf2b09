"""The vision-in-the-loop episode (:mod:`.episode`), its settings (:mod:`.config`) and its policy
beyond the paper's Algorithm 1 (:mod:`.policy`: the resting-pose snap and Case 2's support-face
planning)."""

from jaxreorient.loop.config import EpisodeConfig, Goal
from jaxreorient.loop.episode import EpisodeResult, StepLogger, StepOutcome, StepRecord, run_episode
from jaxreorient.loop.policy import (
    PivotGrasp, PlanKind, goal_error, nearest_condition, pivot_grasps, plan_step, snap_to_rest, stand_turns, topple,
    topple_limit_rad, turns_to_condition,
)

__all__ = [
    "EpisodeConfig", "EpisodeResult", "Goal", "PivotGrasp", "PlanKind", "StepLogger", "StepOutcome", "StepRecord", "goal_error",
    "nearest_condition", "pivot_grasps", "plan_step", "run_episode", "snap_to_rest", "stand_turns", "topple",
    "topple_limit_rad", "turns_to_condition",
]

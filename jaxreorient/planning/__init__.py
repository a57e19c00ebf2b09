"""Algorithm 1's Generate and Evaluate (paper V-B, V-C), vectorised over every axis and halving
level, with grasps around the handle beyond the paper.

The package, from the bottom up: :mod:`.config` (settings and failure flags), :mod:`.kernel`
(one candidate's Generate + Evaluate, one pose's table and lazy search), :mod:`.grasp_search` (the
continuous grasp search, on the kernel), :mod:`.inputs` and :mod:`.results` (what goes in and comes
out), :mod:`.cascade` (the one grasp cascade: G_f, the discrete alternatives, the search) and
:mod:`.physics` (Evaluate by physics, beyond the paper) and :mod:`.planner` (the public entry
points, which take poses and goals in the world frame).
"""

from jaxreorient.planning.config import (
    GraspSearchConfig,
    PhysicsEvaluate,
    PlanFailure,
    PlannerConfig,
    failure_names,
    object_offset_range,
)
from jaxreorient.planning.grasp_search import grasp_frame
from jaxreorient.planning.kernel import ObjectGeometry, PlanTable, phase_names
from jaxreorient.planning.planner import (
    plan_reorientation,
    plan_reorientation_batch,
    plan_reorientation_reference,
    reachability_cost,
    search_grasp,
)
from jaxreorient.planning.results import GraspSearchResult, Plan, PlanResult, ReachabilityCost

__all__ = [
    "GraspSearchConfig", "GraspSearchResult", "ObjectGeometry", "PhysicsEvaluate", "Plan", "PlanFailure", "PlanResult", "PlanTable",
    "PlannerConfig", "ReachabilityCost", "failure_names", "grasp_frame", "object_offset_range", "phase_names", "plan_reorientation",
    "plan_reorientation_batch", "plan_reorientation_reference", "reachability_cost", "search_grasp",
]

"""What the planner returns, on the host: the chosen :class:`Plan`, one pose's :class:`PlanResult`
with its candidate table, and the grasp search's :class:`GraspSearchResult` and
:class:`ReachabilityCost`."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from jaxreorient.algorithm1 import AXES
from jaxreorient.planning.config import PlanFailure, PlannerConfig, failure_names
from jaxreorient.planning.kernel import PlanTable

__all__ = ["Plan", "PlanResult", "GraspSearchResult", "ReachabilityCost", "discrete_grasp_params"]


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
    (:func:`jaxreorient.planning.grasp_frame`): (0, 0, 0) for G_f, (0, alternative, 0) for an
    alternative, the search's optimum for a searched grasp."""
    T_world_obj_settled: np.ndarray | None = None
    """(4, 4) where the object comes to rest after release when that is not where it is placed (a
    placement short of a face, from which it falls onto it: :mod:`jaxreorient.loop.policy`'s
    topples); None: it rests where it is placed."""

    @property
    def axis_name(self) -> str:
        return AXES[self.axis]

    @property
    def T_world_obj_final(self) -> np.ndarray:
        """(4, 4) predicted object pose after release: where it settles (``T_world_obj_settled``) or,
        by default, the place waypoint."""
        if self.T_world_obj_settled is not None:
            return self.T_world_obj_settled
        return self.T_world_obj_waypoints[self.phases.index("place")]



@dataclasses.dataclass(frozen=True)
class PlanResult:
    """What :func:`~jaxreorient.planning.plan_reorientation` found for one pose."""

    plan: Plan | None
    """The chosen plan, or None."""
    A: np.ndarray
    """(3,) roll, pitch, yaw of R_EN, radians."""
    table: PlanTable
    """Every candidate of G_f with its failure flags (numpy arrays)."""
    reason: str | None
    """Why there is no plan (None when there is one)."""
    physics: np.ndarray | None = None
    """(L, 3) physics pass rates of G_f's candidates (-1 where none was rolled out); None with the
    analytic Evaluate."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: ``chosen``, ``candidates`` (each with its ``physics_pass_rate`` when
        Evaluate is physics; None where it was not rolled out) and ``reason``."""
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
                } | ({} if self.physics is None else {
                    "physics_pass_rate": (None if self.physics[level, axis] < 0
                                          else float(self.physics[level, axis]))}))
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

@dataclasses.dataclass(frozen=True)
class GraspSearchResult:
    """What :func:`~jaxreorient.planning.search_grasp` found for one pose (host side)."""

    plan: Plan | None
    """The verified :class:`Plan` (its ``T_obj_grasp`` the grasp found,
    ``grasp_params`` its (s, phi, tilt)), or None."""
    table: PlanTable | None
    """:class:`~jaxreorient.planning.kernel.PlanTable` of the exact planner for the chosen grasp (None when
    none is found)."""
    reason: str | None
    """Why nothing was found (None when a plan was)."""
    starts: dict[str, np.ndarray]
    """Every problem (candidate x start), (C * S, ...): ``level``, ``axis`` of its candidate, ``live``
    (a real candidate, not padding), ``theta0`` and ``theta_best`` (s, phi, tilt), ``cost_best``,
    ``feasible_best`` (its path passed Generate's checks), ``tried`` (planned by the exact planner),
    ``verified`` (planned, with a plan), ``cost_trace`` and ``feasible_trace`` (C * S, steps)."""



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



def discrete_grasp_params(config: PlannerConfig) -> np.ndarray:
    """(G, 3) (s, phi, tilt) of G_f and the discrete alternatives, in :func:`~jaxreorient.planning.grasp_frame`'s terms."""
    phis = np.deg2rad(np.asarray((0.0, *config.alternative_grasps_deg)))
    return np.stack([np.zeros_like(phis), phis, np.zeros_like(phis)], axis=1)


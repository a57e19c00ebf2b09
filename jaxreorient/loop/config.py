"""Settings of one episode: what counts as done (:class:`Goal`) and :class:`EpisodeConfig`."""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from jaxreorient.planning import PlannerConfig

__all__ = ["Goal", "EpisodeConfig"]


class Goal(enum.StrEnum):
    """What counts as done."""

    NOMINAL = "nominal"
    """Case 1: within ``success_tol`` of the nominal orientation."""
    SUPPORT_FACE = "support_face"
    """Case 2: standing on the support face (condition 0 of S) within ``success_tol``."""


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Settings of one episode."""

    goal: Goal = Goal.NOMINAL
    """:attr:`Goal.NOMINAL` (Case 1) or :attr:`Goal.SUPPORT_FACE` (Case 2); the strings ``"nominal"``
    and ``"support_face"`` are accepted."""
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
    :func:`~jaxreorient.loop.policy.stand_turns` nor the look-ahead (``reposition_step_deg``) stands the object up,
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
    via_rest: bool = True
    """Support-face goal: when neither a single re-grasp nor a turn about the table normal stands the
    object up, look ahead over turns onto another resting pose of S after which a single re-grasp
    does (a thin box upside down, which one grasp cannot turn over, goes over through a side)."""

    pivot: bool = True
    """Support-face goal: when no single-axis turn of Algorithm 1 stands the object up, try pivot
    re-grasps (:func:`~jaxreorient.loop.policy.pivot_grasps`: a grasp from above made for the pose at
    hand, turning the object about its closing axis) before the look-aheads. Beyond the paper."""
    topple_deg: tuple[float, ...] = (30.0, 45.0, 60.0)
    """Pivots that stop this many degrees short of the support face, tried where no full pivot is
    executable (a thin box, whose full turn would put the hand on the table): the object is released
    on an edge of its support face and falls onto it, when the tilt is at least 10 degrees inside
    the box's critical angle (its centre over the face). ``()`` turns them off."""
    topple_depths_mm: tuple[float, ...] = (15.0, 5.0)
    """How far under the box's top a topple's grasp holds the object, millimetres, tried in turn for
    each of ``topple_deg`` (a full pivot holds 15 mm under it). The shallow grasp keeps the
    fingertips, which reach 15 mm past the grasp point on the Franka hand of ``sim/arm.py``, above
    the table when a thin box is toppled off its side (the HOPE butter, 18 mm thick). Trying it
    first (the palm then sits 18 mm above the box's top, not 8) removed five of six palm contacts
    on the HOPE scans but toppled the 144 mm orange juice carton wrongly (Case 2 78 -> 55 %,
    ``docs/results/objects.md``). Each must be >= 0."""

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "goal", Goal(self.goal))
        except ValueError:
            raise ValueError(f"goal must be 'nominal' or 'support_face', got {self.goal!r}") from None
        if not (0 < self.success_tol_rad < np.pi):
            raise ValueError(f"success_tol_rad must lie in (0, pi), got {self.success_tol_rad!r}")
        if int(self.max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps!r}")
        if any(not (np.isfinite(t) and 0 < t < 90) for t in self.topple_deg):
            raise ValueError(f"topple_deg must lie in (0, 90) degrees, got {self.topple_deg!r}")
        object.__setattr__(self, "topple_deg", tuple(float(t) for t in self.topple_deg))
        if not self.topple_depths_mm or any(not (np.isfinite(d) and d >= 0) for d in self.topple_depths_mm):
            raise ValueError(f"topple_depths_mm must be one or more finite depths >= 0 mm, got {self.topple_depths_mm!r}")
        object.__setattr__(self, "topple_depths_mm", tuple(float(d) for d in self.topple_depths_mm))
        if not (np.isfinite(self.rest_snap_deg) and 0 <= self.rest_snap_deg < 45):
            raise ValueError(f"rest_snap_deg must lie in [0, 45) degrees, got {self.rest_snap_deg!r}")
        if not (np.isfinite(self.reposition_step_deg) and (self.reposition_step_deg == 0
                                                          or 1 <= self.reposition_step_deg <= 90)):
            raise ValueError(f"reposition_step_deg must be 0 (off) or lie in [1, 90] degrees, "
                             f"got {self.reposition_step_deg!r}")


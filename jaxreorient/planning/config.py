"""Settings of the planner: Generate and Evaluate (:class:`PlannerConfig`), the continuous grasp
search (:class:`GraspSearchConfig`) and the failure flags of a candidate (:class:`PlanFailure`)."""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import numpy as np

from jaxreorient.algorithm1 import SearchConfig, num_levels
from jaxreorient.kinematics import IKConfig
from jaxreorient.spec import ObjectSpec

__all__ = ["PlanFailure", "failure_names", "GraspSearchConfig", "object_offset_range", "PhysicsEvaluate", "PlannerConfig"]


class PlanFailure(enum.IntFlag):
    """Why a candidate plan is infeasible (bit flags; 0 means feasible)."""

    NONE = 0
    SKIPPED = 1
    """Not a candidate of the loop: the level is never reached or the axis is already within eps."""
    IK_FAILED = 2
    """Some waypoint has no IK solution within tolerance (unreachable, or outside the joint limits).
    The path is not solved past it, so the checks of a whole path (JOINT_JUMP, ARM_BELOW_TABLE,
    COLLISION) are never set with it."""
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
    COLLISION = 256
    """The arm's collision spheres (``Arm.spheres``) come within ``collision_margin_m`` of the table or
    the object's bounding box at a waypoint or between waypoints (:mod:`jaxreorient.planning.collision`)."""



def failure_names(code: int) -> list[str]:
    """The names of the failure flags set in ``code`` (empty when feasible)."""
    return [f.name.lower() for f in PlanFailure if f.value and (int(code) & f.value)]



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
    """Poses searched at once by :func:`~jaxreorient.planning.plan_reorientation_batch` (static; 1 is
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

    def traced(self) -> dict[str, Any]:
        lo = [self.offset_range_m[0], self.phi_range_rad[0], self.tilt_range_rad[0]]
        hi = [self.offset_range_m[1], self.phi_range_rad[1], self.tilt_range_rad[1]]
        return {"lo": lo, "hi": hi, "lr": list(self.learning_rate), "beta1": self.beta1, "beta2": self.beta2,
                "limit_margin": self.limit_margin_rad, "jump_margin": self.jump_margin_rad,
                "table_extra": self.table_extra_m, "joint_weight": self.joint_weight_m_per_rad}

    def static(self) -> tuple:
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



@dataclasses.dataclass(frozen=True)
class PhysicsEvaluate:
    """Evaluate by physics: a kinematically feasible candidate passes when at least ``threshold`` of
    its ``samples`` release rollouts (grasp slip and release noise, :class:`jaxreorient.stability.ReleaseNoise`)
    come to rest in the condition of S its placement predicts, within the spec's tolerance
    (:func:`jaxreorient.stability.score`: MJX on an accelerator, MuJoCo C on a CPU). Algorithm 1's
    order is unchanged (the first candidate in trial order that passes wins); candidates are
    rolled out in that order, ``candidates_per_call`` of each pose per call of the backend with the
    poses of a batch together, until one passes."""

    model_xml: str
    """MJCF of the object alone as a free body above the table plane z = 0
    (``sim.stability_model.stability_mjcf(name)`` for the simulated objects)."""
    samples: int = 8
    """Rollouts K per candidate; 0 turns physics off (the analytic check alone, exactly)."""
    threshold: float = 0.9
    """Share of the K rollouts that must end standing as predicted, in [0, 1]."""
    stability: Any = None
    """:class:`jaxreorient.stability.StabilityConfig` (solver, rest test, noise; its ``samples`` and
    ``standing_tol_rad`` are replaced by ``samples`` and the spec's tolerance). None: its defaults."""
    backend: str | None = None
    """``"mjx"``, ``"mujoco"`` or None (the platform's default)."""
    body: str = "object"
    """Name of the object's free body in ``model_xml``."""
    candidates_per_call: int = 1
    """A pose's feasible candidates per call of the backend, in trial order, until one passes: k
    >= 1 rolls out at most k - 1 candidates after the first that passes (with 1, the default, a
    pose whose first feasible candidate passes costs one candidate's rollouts and one call); 0 all
    of them in one call (every feasible candidate's pass rate in the table). The choice is the
    same for every value; only the pass rates of candidates after the chosen one differ."""

    def __post_init__(self) -> None:
        from jaxreorient.stability import BACKENDS, StabilityConfig

        if isinstance(self.samples, bool) or not isinstance(self.samples, (int, np.integer)) or self.samples < 0:
            raise ValueError(f"PhysicsEvaluate.samples must be an integer >= 0, got {self.samples!r}")
        object.__setattr__(self, "samples", int(self.samples))
        if not (isinstance(self.threshold, (int, float, np.floating)) and 0.0 <= float(self.threshold) <= 1.0):
            raise ValueError(f"PhysicsEvaluate.threshold must lie in [0, 1], got {self.threshold!r}")
        object.__setattr__(self, "threshold", float(self.threshold))
        if self.stability is not None and not isinstance(self.stability, StabilityConfig):
            raise ValueError(f"PhysicsEvaluate.stability must be a StabilityConfig or None, "
                             f"got {type(self.stability).__name__}")
        if self.backend not in (None, *BACKENDS):
            raise ValueError(f"PhysicsEvaluate.backend must be one of {BACKENDS} or None, got {self.backend!r}")
        if not isinstance(self.model_xml, str) or "<mujoco" not in self.model_xml:
            raise ValueError("PhysicsEvaluate.model_xml must be MJCF text of the object above the table plane")
        _check_body(self.model_xml, self.body)
        k = self.candidates_per_call
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
            raise ValueError(f"PhysicsEvaluate.candidates_per_call must be an integer >= 0, got {k!r}")
        object.__setattr__(self, "candidates_per_call", int(k))

    def stability_config(self, standing_tol_rad: float):
        """The :class:`jaxreorient.stability.StabilityConfig` the rollouts use."""
        from jaxreorient.stability import StabilityConfig

        base = StabilityConfig() if self.stability is None else self.stability
        return dataclasses.replace(base, samples=max(self.samples, 1), standing_tol_rad=float(standing_tol_rad))


def _check_body(model_xml: str, body: str) -> None:
    """ValueError unless ``model_xml`` compiles and has a free body ``body``."""
    import mujoco

    try:
        m = mujoco.MjModel.from_xml_string(model_xml)
    except ValueError as exc:  # MuJoCo's parse or compile error
        raise ValueError(f"PhysicsEvaluate.model_xml does not compile: {exc}") from None
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body) if isinstance(body, str) and body else -1
    if b < 0:
        names = [m.body(i).name for i in range(1, m.nbody)]
        raise ValueError(f"PhysicsEvaluate.body {body!r} is not a body of model_xml (bodies: {names})")
    if m.body_jntnum[b] != 1 or m.jnt_type[m.body_jntadr[b]] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"PhysicsEvaluate.body {body!r} must have exactly one free joint")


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
    collision_substeps: int = 4
    """Linear steps in joint space per motion between waypoints (and from and back to q_start) at which
    the arm's collision spheres are checked against the table and the object's box (static); 0 turns
    the check off. An arm without spheres (``Arm.spheres`` None) is never checked."""
    collision_transit_substeps: int = 16
    """Linear steps in joint space of the two transits, from q_start to the pregrasp and from the
    retreat back to q_start (static; used where ``collision_substeps`` > 0). They are the path's long
    motions: checked at ``collision_substeps`` a transit's dip to the table or past the object fell
    between the checked configurations (all three arm contacts of 50 Case 2 juice-box episodes from
    drops; each is flagged from 8 steps on, its clearance within 1.5 mm of 256 steps' at 16;
    ``docs/collisions.md``)."""
    collision_margin_m: float = 0.005
    """Clearance the arm's spheres must keep from the table and the object's box, metres."""
    grasp_table_margin_m: float = 0.002
    """Clearance the gripper must keep from the table between the pregrasp and the retreat, where it
    moves slowly at an object that lies on the table, metres: the fingertips of a grasp on a thin
    object come within a few millimetres of the table (the HOPE butter, 18 mm thick, held at its
    top: 2.6 mm)."""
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
    after the exact planner verified it (:mod:`jaxreorient.planning.grasp_search`). None (the default): off."""
    physics: PhysicsEvaluate | None = None
    """Evaluate by physics (beyond the paper): a kinematically feasible candidate's placement is
    rolled out with release noise and must come to rest in its predicted condition of S often
    enough (:class:`PhysicsEvaluate`; candidates in trial order up to the first that passes, or
    every feasible one with ``candidates_per_call=0``). None (the default): the paper's analytic
    check of S alone."""
    turn_axes_obj: tuple[tuple[float, float, float], ...] | None = None
    """The axes Algorithm 1 turns about, as rows in the object frame (orthonormal, right-handed):
    roll, pitch and yaw are turns about rows 0, 1 and 2 through the grasp point. None: the object's
    own x, y, z (the paper). Beyond the paper: a pivot re-grasp turns about the closing axis of a
    grasp chosen for the pose at hand (:mod:`jaxreorient.loop.policy`). Traced."""
    static_levels: int | None = None
    """Halving levels evaluated at once (static: it sizes the compiled program). None: the fewest
    that cover |A| <= pi for this eps and halving, which change with them; a sweep over eps and
    halving sets one count covering every setting so that it compiles once (checked to cover)."""

    def __post_init__(self) -> None:
        for name in ("approach_m", "lift_min_m", "air_clearance_m", "place_clearance_m", "max_lift_m",
                     "max_joint_step", "table_margin_m", "collision_margin_m", "grasp_table_margin_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"PlannerConfig.{name} must be finite and >= 0, got {v!r}")
        if isinstance(self.ik_chunk, bool) or int(self.ik_chunk) != self.ik_chunk or self.ik_chunk < 0:
            raise ValueError(f"ik_chunk must be an integer >= 0, got {self.ik_chunk!r}")
        if isinstance(self.collision_substeps, bool) or int(self.collision_substeps) != self.collision_substeps \
                or self.collision_substeps < 0:
            raise ValueError(f"collision_substeps must be an integer >= 0, got {self.collision_substeps!r}")
        if isinstance(self.collision_transit_substeps, bool) \
                or int(self.collision_transit_substeps) != self.collision_transit_substeps or self.collision_transit_substeps < 1:
            raise ValueError(f"collision_transit_substeps must be an integer >= 1, got {self.collision_transit_substeps!r}")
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
        if self.physics is not None and not isinstance(self.physics, PhysicsEvaluate):
            raise ValueError(f"physics must be a PhysicsEvaluate or None, got {type(self.physics).__name__}")
        if self.turn_axes_obj is not None:
            B = np.asarray(self.turn_axes_obj, dtype=np.float64)
            if B.shape != (3, 3) or not np.all(np.isfinite(B)) or not np.allclose(B @ B.T, np.eye(3), atol=1e-6) \
                    or np.linalg.det(B) < 0:
                raise ValueError(f"turn_axes_obj must be three orthonormal right-handed rows (3, 3), got {self.turn_axes_obj!r}")
            object.__setattr__(self, "turn_axes_obj", tuple(tuple(float(v) for v in row) for row in B))

    @property
    def uses_physics(self) -> bool:
        """Whether Evaluate rolls candidates out (physics set with at least one sample)."""
        return self.physics is not None and self.physics.samples > 0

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

    @property
    def turn_axes(self) -> np.ndarray:
        """(3, 3) the turn axes as rows in the object frame (identity unless ``turn_axes_obj``)."""
        return np.eye(3) if self.turn_axes_obj is None else np.asarray(self.turn_axes_obj, dtype=np.float64)

    def traced(self) -> dict[str, Any]:
        return {n: float(getattr(self, n)) for n in ("approach_m", "lift_min_m", "air_clearance_m",
                                                      "place_clearance_m", "max_lift_m", "max_joint_step",
                                                      "table_margin_m", "collision_margin_m",
                                                      "grasp_table_margin_m")} | {
            "eps": float(self.search.eps_rad), "halving": float(self.search.halving), "turn_axes": self.turn_axes}

    def static(self) -> tuple:
        """The settings that size or shape the compiled program: axis order, levels, rotation steps,
        path seeds, IK settings, the lazy search's chunk, whether it stops at the first feasible
        candidate (with physics Evaluate it solves every admissible one, so physics can choose) and
        the collision check's sub-steps (between waypoints, of the transits)."""
        return (self.search.axis_order, self.levels, int(self.rotation_steps), int(self.ik_path_seeds), self.ik,
                int(self.ik_chunk), not self.uses_physics,
                (int(self.collision_substeps), int(self.collision_transit_substeps)))


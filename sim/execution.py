"""Executing an arm plan in the simulated world: the position actuators track the joint
trajectory, the fingers close at the grasp, the object is held (:class:`GraspModel`: a weld gated
on both fingers touching the handle, with grasp slip, or friction alone) until release, and physics
settles the object afterwards.

Every physics step the contacts of the arm with the table and the object are checked: the fingers
may touch the object from the approach to the retreat; any other contact of the arm (links, hand,
fingers elsewhere or on the table) is unexpected, is logged, and stops the execution (failure
``collision``). Fingers that close on air, on another part than the handle or with one finger only
fail the step (failure ``grasp_missed``): the fingers open, the arm backs off to the pregrasp and
goes home."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from jaxreorient.geometry import quat_wxyz_from_matrix
from sim import arm as arm_mod

__all__ = ["SlipModel", "GraspModel", "GRASP_MODES", "ExecutionResult", "execute_plan", "GRASP_PHASE", "RELEASE_PHASE",
           "COLLISION", "GRASP_MISSED"]

GRASP_PHASE = "grasp"
RELEASE_PHASE = "place"  # the object is let go once the arm has put it down
COLLISION = "collision"
GRASP_MISSED = "grasp_missed"
GRASP_MODES = ("gated_weld", "friction")
_BACK_OFF = "grasp_missed"  # the phase name while the arm backs off a missed grasp


@dataclasses.dataclass(frozen=True)
class SlipModel:
    """How the hand shifts the object at the grasp (the paper's underactuated hand does).

    The slip is a rotation about the grasp frame's x axis (the handle axis) and a shift along it,
    each Gaussian, applied to the object relative to the hand when the grasp closes."""

    rot_std_rad: float = float(np.deg2rad(2.0))
    """Standard deviation of the rotation about the handle axis, radians."""
    shift_std_m: float = 0.003
    """Standard deviation of the shift along the handle axis, metres."""

    def __post_init__(self) -> None:
        if not (self.rot_std_rad >= 0 and self.shift_std_m >= 0):
            raise ValueError(f"slip standard deviations must be >= 0, got {self.rot_std_rad}, {self.shift_std_m}")

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """(4, 4) slip transform in the grasp frame."""
        a = rng.normal(0.0, self.rot_std_rad) if self.rot_std_rad > 0 else 0.0
        s = rng.normal(0.0, self.shift_std_m) if self.shift_std_m > 0 else 0.0
        T = np.eye(4)
        c, si = np.cos(a), np.sin(a)
        T[1:3, 1:3] = [[c, -si], [si, c]]
        T[0, 3] = s
        return T


@dataclasses.dataclass(frozen=True)
class GraspModel:
    """How the closed fingers hold the object, and what counts as closing on the handle.

    A finger touches the handle when one of its contacts with the object lies in the handle region:
    in the grasp frame G_f (of the object where it truly is), within ``region_half_length_m`` of G_f's
    origin along the handle (x), within ``region_half_width_m`` of it along the closing direction (z)
    and from ``region_back_m`` before the origin (y < 0, outside the handle's surface) to
    ``region_depth_m`` past the handle's centre line into the object (y > 0)."""

    mode: str = "gated_weld"
    """``"gated_weld"``: where both fingers touch the handle, a weld holds the object at its pose in the
    hand shifted by the slip (:class:`SlipModel`); ``"friction"``: no weld, the fingers' squeeze and
    friction alone hold it (the slip is whatever physics does)."""
    region_half_length_m: float = 0.03
    """Half-length of the handle region along the handle, metres."""
    region_half_width_m: float = 0.05
    """Half-width of the handle region along the closing direction, metres."""
    region_back_m: float = 0.06
    """Extent of the region before G_f's origin (out of the handle, towards the palm), metres."""
    region_depth_m: float = 0.02
    """Extent of the region past the handle's centre line (``handle_depth_m``), metres."""
    squeeze_cos: float = 0.7
    """A finger squeezes where its contact normal lies within arccos(squeeze_cos) of the closing
    direction (G_f's z): a fingertip resting on top of the handle does not hold it."""
    settle_s: float = 0.3
    """Seconds the arm holds at the grasp before the fingers close, and at the place before they open
    (the joints' servo lag dies out)."""
    close_s: float = 0.3
    """Seconds the fingers are given to close before the contacts are judged."""

    def __post_init__(self) -> None:
        if self.mode not in GRASP_MODES:
            raise ValueError(f"GraspModel.mode must be one of {GRASP_MODES}, got {self.mode!r}")
        if not (0.0 <= self.squeeze_cos <= 1.0):
            raise ValueError(f"GraspModel.squeeze_cos must lie in [0, 1], got {self.squeeze_cos!r}")
        for name in ("region_half_length_m", "region_half_width_m", "region_back_m", "region_depth_m", "settle_s",
                     "close_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"GraspModel.{name} must be a positive number, got {v!r}")

    def in_region(self, p_grasp: np.ndarray, handle_depth_m: float) -> np.ndarray:
        """(k,) whether points (k, 3) in the grasp frame lie in the handle region."""
        p = np.atleast_2d(p_grasp)
        return ((np.abs(p[:, 0]) <= self.region_half_length_m) & (np.abs(p[:, 2]) <= self.region_half_width_m)
                & (p[:, 1] >= -self.region_back_m) & (p[:, 1] <= handle_depth_m + self.region_depth_m))


class _Collision(Exception):
    """An unexpected contact of the arm: stops the execution."""


class _ContactMonitor:
    """Checks the arm's contacts with the table and the object after every physics step."""

    def __init__(self, world, expected_phases):
        m = world.model
        self.world = world
        self.arm = np.asarray(world.arm_geom_ids)
        self.fingers = np.asarray(world.finger_geom_ids)
        self.obj = np.asarray(world.object_geom_ids)
        self.table = int(world.table_geom_id)
        self.expected_phases = set(expected_phases)
        self.names = {int(g): (m.geom(int(g)).name or f"geom{int(g)}") for g in self.arm}
        self.log: dict[tuple, dict] = {}
        self.t0 = float(world.data.time)

    def __call__(self, phase: str) -> None:
        d = self.world.data
        if d.ncon == 0:
            return
        g = np.asarray(d.contact.geom[: d.ncon])
        dist = np.asarray(d.contact.dist[: d.ncon])
        first = None
        for k in range(len(g)):
            a, b = int(g[k, 0]), int(g[k, 1])
            if b in self.names:
                a, b = b, a
            if a not in self.names:
                continue
            other = "table" if b == self.table else ("object" if b in self.obj else None)
            if other is None:
                continue
            expected = other == "object" and a in self.fingers and phase in self.expected_phases
            key = (phase, self.names[a], other)
            e = self.log.get(key)
            if e is None:
                e = self.log[key] = {"phase": phase, "arm_geom": self.names[a], "with": other, "expected": expected,
                                     "first_t_s": float(d.time - self.t0), "steps": 0, "max_depth_mm": 0.0}
            e["steps"] += 1
            e["max_depth_mm"] = max(e["max_depth_mm"], float(-1000 * dist[k]))
            if not expected and first is None:
                first = e
        if first is not None:
            raise _Collision(f"the arm's {first['arm_geom']} touched the {first['with']} in phase {first['phase']!r}")

    def contacts(self) -> list[dict]:
        return list(self.log.values())


def _finger_hold(world, T_world_grasp: np.ndarray, handle_depth_m: float, grasp: GraspModel) -> dict:
    """Which fingers touch the object, and which of those touches squeeze it (normal along the
    closing direction) in the handle region."""
    d = world.data
    g = np.asarray(d.contact.geom[: d.ncon]).reshape(-1, 2)
    pos = np.asarray(d.contact.pos[: d.ncon]).reshape(-1, 3)
    normal = np.asarray(d.contact.frame[: d.ncon]).reshape(-1, 9)[:, :3]
    T_grasp_world = np.linalg.inv(T_world_grasp)
    out = {}
    for name, fid in zip(("left", "right"), world.finger_geom_ids):
        on = (((g[:, 0] == fid) & np.isin(g[:, 1], world.object_geom_ids))
              | ((g[:, 1] == fid) & np.isin(g[:, 0], world.object_geom_ids)))
        p = pos[on] @ T_grasp_world[:3, :3].T + T_grasp_world[:3, 3]
        squeeze = np.abs(normal[on] @ T_world_grasp[:3, 2]) >= grasp.squeeze_cos
        inside = (grasp.in_region(p, handle_depth_m) & squeeze) if len(p) else np.zeros(0, bool)
        out[name] = {"contacts": int(on.sum()), "on_handle": int(inside.sum())}
    return out


@dataclasses.dataclass(frozen=True)
class ExecutionResult:
    """What happened when a plan ran."""

    T_world_obj_final: np.ndarray
    """(4, 4) the object's pose after release and settling."""
    T_grasp_slip: np.ndarray
    """(4, 4) the slip sampled at the grasp (grasp frame)."""
    max_tracking_err_rad: float
    """Largest joint tracking error at the waypoints (radians)."""
    sim_seconds: float
    """Simulated time the execution took."""
    snapshots: dict[str, np.ndarray]
    """Object pose (4, 4) at the end of each phase (e.g. for pictures): ``grasp``, ``lift``, ..."""
    failure: str | None = None
    """None, :data:`COLLISION` (an unexpected contact stopped the arm) or :data:`GRASP_MISSED`."""
    failure_detail: str | None = None
    """What happened, in words."""
    contacts: tuple[dict, ...] = ()
    """The arm's contacts with the table and the object, one entry per (phase, arm geom, table or
    object): ``phase``, ``arm_geom``, ``with``, ``expected`` (a finger on the object during the grasp),
    ``first_t_s`` (since the execution began), ``steps`` (physics steps in contact), ``max_depth_mm``."""
    fingers: dict | None = None
    """At the grasp: per finger (``left``, ``right``) its ``contacts`` with the object and how many lie
    ``on_handle``."""


def _interp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    s = 0.5 - 0.5 * np.cos(np.pi * np.clip(s, 0.0, 1.0))  # smooth start and stop
    return q0 + s * (q1 - q0)


def _advance(world, n: int, on_control_step, phase: str) -> None:
    """``n`` physics steps; ``on_control_step`` is called after every one of them."""
    for _ in range(n):
        mujoco.mj_step(world.model, world.data)
        on_control_step(phase)


def _move(world, q_from: np.ndarray, q_to: np.ndarray, speed: float, hold: float, on_control_step=None,
          phase: str = "") -> float:
    """Track a joint-space segment with the position actuators; returns the tracking error at its end."""
    dt = world.model.opt.timestep
    duration = max(0.2, float(np.abs(q_to - q_from).max()) / speed)
    n = int(np.ceil(duration / dt))
    for k in range(1, n + 1):
        world.data.ctrl[:7] = _interp(q_from, q_to, k / n)
        mujoco.mj_step(world.model, world.data)
        if on_control_step is not None:
            on_control_step(phase)
    world.data.ctrl[:7] = q_to
    _advance(world, max(1, int(hold / dt)), on_control_step, phase)
    return float(np.abs(world.arm_q() - q_to).max())


def _body_pose(world, body: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = world.data.xmat[body].reshape(3, 3)
    T[:3, 3] = world.data.xpos[body]
    return T


def execute_plan(
    world,
    q_waypoints: np.ndarray,
    phases: list[str] | tuple[str, ...],
    T_obj_grasp: np.ndarray,
    rng: np.random.Generator,
    slip: SlipModel = SlipModel(),
    speed_rad_s: float = 1.5,
    settle_time: float = 3.0,
    on_phase=None,
    on_control_step=None,
    grasp: GraspModel = GraspModel(),
    handle_depth_m: float = 0.02,
) -> ExecutionResult:
    """Run a joint-space plan: home -> waypoints -> home, the fingers open on the way, closing at
    ``"grasp"`` and opening at ``"place"``.

    Args:
      q_waypoints: (W, 7) joint angles (radians), in the arm's joint order.
      phases: (W,) the phase of each waypoint; must contain ``"grasp"`` before ``"place"``.
      T_obj_grasp: (4, 4) the grasp frame G_f in the object frame (the slip and the handle region
        are in it).
      rng: randomness for the slip.
      grasp: how the fingers hold the object (:class:`GraspModel`).
      handle_depth_m: the handle's centre line lies this far along G_f's y axis (the object's
        ``ObjectSpec.handle_depth_m``; it bounds the handle region).
      on_phase: optional ``on_phase(phase_name)`` called when each waypoint's phase is complete.
      on_control_step: optional ``on_control_step(phase_name)`` called after every physics step
        (each new actuator set-point), with the waypoint the arm is moving to or holding at
        (``"home"`` on the way back, ``"grasp_missed"`` while backing off a missed grasp,
        ``"settle"`` while the object settles, every 0.02 s there).
    """
    q_waypoints = np.asarray(q_waypoints, np.float64)
    phases = list(phases)
    if q_waypoints.ndim != 2 or q_waypoints.shape[1] != 7 or len(phases) != len(q_waypoints):
        raise ValueError(f"q_waypoints must be (W, 7) with one phase per waypoint, got {q_waypoints.shape}, {len(phases)} phases")
    if not np.all(np.isfinite(q_waypoints)):
        raise ValueError("q_waypoints contains NaN or inf")
    lo, hi = arm_mod.PANDA_LIMITS.T
    if np.any(q_waypoints < lo - 1e-6) or np.any(q_waypoints > hi + 1e-6):
        raise ValueError("q_waypoints leave the joint limits")
    if GRASP_PHASE not in phases or RELEASE_PHASE not in phases or phases.index(GRASP_PHASE) > phases.index(RELEASE_PHASE):
        raise ValueError(f"phases must contain {GRASP_PHASE!r} before {RELEASE_PHASE!r}, got {phases}")
    m, d = world.model, world.data
    dt = m.opt.timestep
    eq = m.equality("grasp").id
    hand = m.body("hand").id
    obj = m.body("object").id
    t0 = d.time
    T_slip = np.eye(4)
    snapshots: dict[str, np.ndarray] = {}
    q_prev = world.arm_q()
    err = 0.0
    # The fingers may touch the object from the approach to the grasp until the retreat ends.
    monitor = _ContactMonitor(world, set(phases[phases.index(GRASP_PHASE):]) | {_BACK_OFF})

    def cb(phase: str) -> None:
        monitor(phase)
        if on_control_step is not None:
            on_control_step(phase)

    failure = detail = fingers = None
    d.ctrl[7:9] = arm_mod.FINGER_OPEN  # open on the way to the pregrasp
    try:
        for q, phase in zip(q_waypoints, phases):
            err = max(err, _move(world, q_prev, q, speed_rad_s, hold=0.05, on_control_step=cb, phase=phase))
            q_prev = q
            if phase == GRASP_PHASE:
                _advance(world, int(grasp.settle_s / dt), cb, phase)
                d.ctrl[7:9] = 0.0
                _advance(world, int(grasp.close_s / dt), cb, phase)
                fingers = _finger_hold(world, _body_pose(world, obj) @ T_obj_grasp, handle_depth_m, grasp)
                if not (fingers["left"]["on_handle"] and fingers["right"]["on_handle"]):
                    failure, detail = GRASP_MISSED, _missed(fingers)
                    d.ctrl[7:9] = arm_mod.FINGER_OPEN
                    _advance(world, int(0.2 / dt), cb, _BACK_OFF)
                    _move(world, q_prev, q_waypoints[0], speed_rad_s, hold=0.05, on_control_step=cb, phase=_BACK_OFF)
                    q_prev = q_waypoints[0]
                    break
                if grasp.mode == "gated_weld":
                    # Hold the object where the fingers closed on it, shifted by the hand's slip.
                    T_hand_obj = np.linalg.inv(_body_pose(world, hand)) @ _body_pose(world, obj)
                    T_slip = slip.sample(rng)
                    T_hand_obj = T_hand_obj @ T_obj_grasp @ T_slip @ np.linalg.inv(T_obj_grasp)
                    m.eq_data[eq, 3:6] = T_hand_obj[:3, 3]
                    m.eq_data[eq, 6:10] = quat_wxyz_from_matrix(T_hand_obj[:3, :3], xp=np)
                    d.eq_active[eq] = 1
                    _advance(world, int(0.1 / dt), cb, phase)
            elif phase == RELEASE_PHASE:
                # As at the grasp: the servos' lag dies out first, so the object is let go where the
                # plan puts it (a few millimetres up), not while the hand still comes down.
                _advance(world, int(grasp.settle_s / dt), cb, phase)
                d.eq_active[eq] = 0
                d.ctrl[7:9] = arm_mod.FINGER_OPEN
                _advance(world, int(0.1 / dt), cb, phase)
            snapshots[phase] = _body_pose(world, obj)
            if on_phase is not None:
                on_phase(phase)
        d.eq_active[eq] = 0
        _move(world, q_prev, arm_mod.PANDA_HOME, speed_rad_s, hold=0.05, on_control_step=cb, phase="home")
    except _Collision as exc:  # a real arm stops on contact and lets go
        failure, detail = COLLISION, str(exc)
        d.eq_active[eq] = 0
        d.ctrl[:7] = world.arm_q()
        d.ctrl[7:9] = arm_mod.FINGER_OPEN
    world.settle(max_time=settle_time, on_chunk=None if on_control_step is None else (lambda: on_control_step("settle")))
    return ExecutionResult(
        T_world_obj_final=world.object_pose(), T_grasp_slip=T_slip, max_tracking_err_rad=err,
        sim_seconds=float(d.time - t0), snapshots=snapshots, failure=failure, failure_detail=detail,
        contacts=tuple(monitor.contacts()), fingers=fingers,
    )


def _missed(fingers: dict) -> str:
    touching = [k for k in ("left", "right") if fingers[k]["contacts"]]
    on = [k for k in ("left", "right") if fingers[k]["on_handle"]]
    if not touching:
        return "the grasp missed: the fingers closed on air"
    if not on:
        return (f"the grasp missed: the {' and '.join(touching)} finger{'s' * (len(touching) > 1)} touched the object "
                f"but did not squeeze the handle")
    return f"the grasp missed: only the {on[0]} finger closed on the handle"

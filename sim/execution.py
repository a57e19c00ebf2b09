"""Executing an arm plan in the simulated world: the position actuators track the joint
trajectory, the object is held by a weld constraint (with grasp slip) between grasp and release,
and physics settles the object afterwards."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from jaxreorient.geometry import quat_wxyz_from_matrix
from sim import arm as arm_mod

__all__ = ["SlipModel", "ExecutionResult", "execute_plan", "GRASP_PHASE", "RELEASE_PHASE"]

GRASP_PHASE = "grasp"
RELEASE_PHASE = "place"  # the object is let go once the arm has put it down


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


def _interp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    s = 0.5 - 0.5 * np.cos(np.pi * np.clip(s, 0.0, 1.0))  # smooth start and stop
    return q0 + s * (q1 - q0)


def _advance(world, n: int, on_control_step, phase: str) -> None:
    """``n`` physics steps; with ``on_control_step`` it is called after every one of them."""
    if on_control_step is None:
        mujoco.mj_step(world.model, world.data, nstep=n)
        return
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
) -> ExecutionResult:
    """Run a joint-space plan: home -> waypoints -> home, grasping at ``"grasp"`` and letting go at
    ``"place"``.

    Args:
      q_waypoints: (W, 7) joint angles (radians), in the arm's joint order.
      phases: (W,) the phase of each waypoint; must contain ``"grasp"`` before ``"place"``.
      T_obj_grasp: (4, 4) the grasp frame G_f in the object frame (the slip acts in it).
      rng: randomness for the slip.
      on_phase: optional ``on_phase(phase_name)`` called when each waypoint's phase is complete.
      on_control_step: optional ``on_control_step(phase_name)`` called after every physics step
        (each new actuator set-point), with the waypoint the arm is moving to or holding at
        (``"home"`` on the way back, ``"settle"`` while the object settles, every 0.02 s there).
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
    eq = m.equality("grasp").id
    hand = m.body("hand").id
    obj = m.body("object").id
    t0 = d.time
    T_slip = np.eye(4)
    snapshots: dict[str, np.ndarray] = {}
    q_prev = world.arm_q()
    err = 0.0
    cb = on_control_step
    for q, phase in zip(q_waypoints, phases):
        err = max(err, _move(world, q_prev, q, speed_rad_s, hold=0.05, on_control_step=cb, phase=phase))
        q_prev = q
        if phase == GRASP_PHASE:
            # Close on the object where it actually is, shifted by the hand's slip.
            T_hand_obj = np.linalg.inv(_body_pose(world, hand)) @ _body_pose(world, obj)
            T_slip = slip.sample(rng)
            T_hand_obj = T_hand_obj @ T_obj_grasp @ T_slip @ np.linalg.inv(T_obj_grasp)
            quat_wxyz = quat_wxyz_from_matrix(T_hand_obj[:3, :3], xp=np)
            m.eq_data[eq, 3:6] = T_hand_obj[:3, 3]
            m.eq_data[eq, 6:10] = quat_wxyz
            d.eq_active[eq] = 1
            d.ctrl[7:9] = 0.0
            _advance(world, int(0.2 / m.opt.timestep), cb, phase)
        elif phase == RELEASE_PHASE:
            d.eq_active[eq] = 0
            d.ctrl[7:9] = 0.04
            _advance(world, int(0.1 / m.opt.timestep), cb, phase)
        snapshots[phase] = _body_pose(world, obj)
        if on_phase is not None:
            on_phase(phase)
    d.eq_active[eq] = 0
    _move(world, q_prev, arm_mod.PANDA_HOME, speed_rad_s, hold=0.05, on_control_step=cb, phase="home")
    world.settle(max_time=settle_time, on_chunk=None if cb is None else (lambda: cb("settle")))
    return ExecutionResult(
        T_world_obj_final=world.object_pose(), T_grasp_slip=T_slip, max_tracking_err_rad=err,
        sim_seconds=float(d.time - t0), snapshots=snapshots,
    )

"""The planner's inputs, validated outside jit: the object's pose and its goal in the world frame,
from which the planner derives ``R_EN`` (eq. 2) and ``A = (roll, pitch, yaw)`` itself."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.algorithm1 import reorientation_delta
from jaxreorient.geometry import check_rigid, check_rotation
from jaxreorient.kinematics import Arm
from jaxreorient.planning.config import PlannerConfig
from jaxreorient.spec import ObjectSpec

__all__ = ["PlanInputs", "prepare_inputs", "goal_rotation"]


class PlanInputs(NamedTuple):
    """Validated planner inputs in the arm's dtype (JAX arrays, or numpy ones with ``host``)."""

    config: PlannerConfig
    T_world_obj: Any
    """(..., 4, 4) the object's pose(s)."""
    A: np.ndarray
    """(..., 3) roll, pitch, yaw of ``R_EN`` (radians): the turn, about the object's own axes, from
    the pose to the goal."""
    T_world_base: Any
    """(4, 4) the arm base in the world."""
    q_start: Any
    """(n,) joint configuration the first IK is warm-started from."""
    p: dict[str, Any]
    """Traced settings (:meth:`PlannerConfig.traced`)."""


@jax.jit
def _rpy_of(R_EN):
    """A (..., 3) of R_EN (..., 3, 3): one compiled call instead of some 40 dispatched operations."""
    return reorientation_delta(jnp.eye(3, dtype=R_EN.dtype), R_EN)[1]


def goal_rotation(spec: ObjectSpec, R_world_obj_goal: Any, batch_shape: tuple[int, ...]) -> np.ndarray:
    """(*batch_shape, 3, 3) the goal orientation(s): ``spec``'s nominal one when None, else the given
    (3, 3) or (*batch_shape, 3, 3) rotation(s), checked."""
    if R_world_obj_goal is None:
        R = spec.T_world_obj_nominal[:3, :3]
    else:
        R = check_rotation(R_world_obj_goal, "R_world_obj_goal", batch=True)
        if R.shape[:-2] not in ((), batch_shape):
            raise ValueError(f"R_world_obj_goal must have shape (3, 3) or {(*batch_shape, 3, 3)} (one goal per "
                             f"pose), got {R.shape}")
    return np.broadcast_to(R, (*batch_shape, 3, 3))


def prepare_inputs(arm, spec, T_world_obj, R_world_obj_goal, T_world_base, q_start, config,
                   host: bool = False) -> PlanInputs:
    """Checked inputs of the planner; ``R_EN = R_world_obj^T R_world_obj_goal`` (eq. 2: the camera
    frame of ``R_CE^T R_CN`` cancels) and its roll, pitch, yaw ``A``. Raises ``ValueError`` naming the
    argument for anything wrong."""
    if not isinstance(arm, Arm):
        raise ValueError(f"arm must be a jaxreorient.kinematics.Arm, got {type(arm).__name__}")
    if not isinstance(spec, ObjectSpec):
        raise ValueError(f"spec must be an ObjectSpec, got {type(spec).__name__}")
    if len(spec.standing_axes_obj) == 0:
        raise ValueError(f"{spec.name}: the standing set S is empty")
    config = PlannerConfig() if config is None else config
    if not isinstance(config, PlannerConfig):
        raise ValueError(f"config must be a PlannerConfig or None, got {type(config).__name__}")
    T_world_obj = check_rigid(T_world_obj, "T_world_obj", batch=True)
    R_goal = goal_rotation(spec, R_world_obj_goal, T_world_obj.shape[:-2])
    T_world_base = check_rigid(np.eye(4) if T_world_base is None else T_world_base, "T_world_base")
    n = arm.num_joints
    if q_start is None:
        q_start = 0.5 * np.asarray(arm.q_limits).sum(axis=1)
    q_start = np.asarray(q_start, np.float64)
    if q_start.shape != (n,) or not np.all(np.isfinite(q_start)):
        raise ValueError(f"q_start must be {n} finite joint values, got {q_start.shape}")
    dtype = arm.T_joint_ee.dtype
    R_EN = np.swapaxes(T_world_obj[..., :3, :3], -1, -2) @ R_goal
    # Roll, pitch and yaw about the planner's turn axes B (rows): R_EN = B^T R' B, A = rpy(R').
    B = config.turn_axes
    A = np.asarray(_rpy_of(np.asarray(B @ R_EN @ B.T, dtype)))
    conv = (lambda x: np.asarray(x, dtype)) if host else (lambda x: jnp.asarray(x, dtype))
    p = {k: conv(v) for k, v in config.traced().items()}
    return PlanInputs(config, conv(T_world_obj), A, conv(T_world_base), conv(q_start), p)

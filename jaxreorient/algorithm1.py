"""Algorithm 1 of the paper: choosing the single-axis re-grasp, vectorised and as the sequential reference.

The paper's loop (with eps the stopping threshold and ``factor`` the halving heuristic, 1/2 in the
paper)::

    A = rpy(R_EN)
    while no plan and max|A| > eps:
        for axis in order:                      # roll, pitch, yaw by default
            if |A[axis]| < eps: continue        # nothing to do about this axis (see below)
            P = Generate(G_f, axis, A[axis]); if Evaluate(P, S): take P; break
        if no plan: A = factor * A

One departure, stated: an axis whose angle is already below eps is skipped. Taken literally, the
paper's loop would "rotate" about such an axis by a near-zero angle, and an object that already
stands would accept that no-op plan forever.

:func:`algorithm1_reference` runs that loop with Python callables, one candidate at a time.
:func:`select_plan` takes the feasibility of *every* (level, axis) candidate, computed at once, and
picks exactly the candidate the loop would pick. Tests compare the two.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.geometry import check_rotation, is_traced, matrix_to_rpy

__all__ = [
    "AXES",
    "SearchConfig",
    "reorientation_delta",
    "num_levels",
    "candidate_angles",
    "halving_ladder",
    "select_plan",
    "algorithm1_reference",
]

AXES = ("roll", "pitch", "yaw")


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """Knobs of Algorithm 1."""

    eps_rad: float = float(np.deg2rad(5.0))
    """Stop halving once every angle is below this (the paper's epsilon, 5 degrees), radians."""
    halving: float = 0.5
    """Factor applied to all angles when no axis gives a feasible plan (the paper halves)."""
    axis_order: tuple[int, ...] = (0, 1, 2)
    """Order in which the axes are tried: 0 roll (object x), 1 pitch (object y), 2 yaw (object z)."""
    max_levels: int = 12
    """Static bound on halving levels evaluated at once; levels needed to bring pi below eps
    for the given factor must not exceed it (checked)."""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.eps_rad) and self.eps_rad > 0):
            raise ValueError(f"eps must be positive, got {self.eps_rad!r} rad")
        if not (0.0 < self.halving < 1.0):
            raise ValueError(f"the halving factor must lie in (0, 1), got {self.halving!r}")
        order = tuple(int(a) for a in self.axis_order)
        if sorted(order) != sorted(set(order)) or not order or any(a not in (0, 1, 2) for a in order):
            raise ValueError(f"axis_order must be distinct axes from {{0, 1, 2}}, got {self.axis_order!r}")
        object.__setattr__(self, "axis_order", order)
        if num_levels(np.pi, self.eps_rad, self.halving) > self.max_levels:
            raise ValueError(
                f"eps {np.degrees(self.eps_rad):.3g} deg with halving {self.halving} needs "
                f"{num_levels(np.pi, self.eps_rad, self.halving)} levels; raise max_levels (now {self.max_levels})"
            )


def reorientation_delta(R_CE: jax.Array, R_CN: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eq. 2: ``R_EN = R_CE^T R_CN`` and its ``A = (roll, pitch, yaw)``.

    ``R_EN`` is the nominal orientation expressed in the current object frame: turning the object
    about its own axes by ``R_EN`` (yaw about z, then pitch about the new y, then roll about the
    newest x) brings it to the nominal pose.

    Args:
      R_CE: (..., 3, 3) current object rotation in the camera frame.
      R_CN: (..., 3, 3) nominal object rotation in the camera frame.

    Returns:
      ``R_EN`` (..., 3, 3) and ``A`` (..., 3) radians.

    Raises:
      ValueError: concrete (not traced) ``R_CE`` or ``R_CN`` that is not a stack of rotation
        matrices, naming the argument (:func:`jaxreorient.geometry.check_rotation`); the two
        must broadcast. Traced input (inside ``jit``) is not checked.
    """
    for name, R in (("R_CE", R_CE), ("R_CN", R_CN)):
        if not is_traced(R):
            check_rotation(R, name, batch=True)
    R_CE, R_CN = jnp.asarray(R_CE), jnp.asarray(R_CN)
    try:
        np.broadcast_shapes(R_CE.shape, R_CN.shape)
    except ValueError:
        raise ValueError(f"R_CE {R_CE.shape} and R_CN {R_CN.shape} do not broadcast") from None
    R_EN = jnp.swapaxes(R_CE, -1, -2) @ R_CN
    return R_EN, matrix_to_rpy(R_EN)


def num_levels(max_abs_angle: float, eps: float, factor: float) -> int:
    """Halving levels the loop can visit: level l runs while ``max|A| factor^l > eps``."""
    if max_abs_angle <= eps:
        return 0
    return int(np.floor(np.log(max_abs_angle / eps) / np.log(1.0 / factor) - 1e-12)) + 1


def candidate_angles(A: jax.Array, config: SearchConfig) -> tuple[jax.Array, jax.Array]:
    """Angles and loop-validity of every (level, axis) candidate.

    Args:
      A: (3,) roll, pitch, yaw (radians).

    Returns:
      ``angles`` (L, 3) with ``angles[l, i] = A[i] * halving**l`` and ``valid`` (L, 3) bool: the
      loop reaches level l (``max|A| halving^l > eps``) and axis i is not already within eps.
    """
    return _candidate_angles(jnp.asarray(A), config.eps_rad, config.halving, config.max_levels)


def halving_ladder(A: jax.Array, eps: jax.Array, halving: jax.Array, levels: int) -> tuple[jax.Array, jax.Array]:
    """The loop's halving ladder, traceable (the planner's kernels call it inside their programs).

    Args:
      A: (3,) roll, pitch, yaw, radians.
      eps, halving: () the stopping angle (radians) and the factor; traced.
      levels: static number of levels L.

    Returns:
      ``angles`` (L, 3) and ``valid`` (L, 3), as :func:`candidate_angles`.
    """
    factor = jnp.asarray(halving, A.dtype)
    # Repeated multiplication, as the loop does it, so both see bit-identical angles.
    _, angles = jax.lax.scan(lambda a, _: (a * factor, a), A, None, length=levels)
    level_runs = jnp.max(jnp.abs(angles), axis=1) > eps
    valid = level_runs[:, None] & (jnp.abs(angles) >= eps)
    return angles, valid


_candidate_angles = jax.jit(halving_ladder, static_argnums=3)


def select_plan(feasible: jax.Array, valid: jax.Array, axis_order: Sequence[int]) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The candidate Algorithm 1 picks, from the feasibility of all candidates at once.

    Args:
      feasible: (L, 3) bool, Generate + Evaluate succeed for (level, axis).
      valid: (L, 3) bool from :func:`candidate_angles`.
      axis_order: the order axes are tried within a level.

    Returns:
      ``found`` bool, ``level`` int32 and ``axis`` int32 (both -1 when nothing is found).
    """
    order = jnp.asarray(axis_order, jnp.int32)
    ok = (feasible & valid)[:, order]  # (L, len(order)) in trial order
    flat = ok.reshape(-1)
    first = jnp.argmax(flat)
    found = flat[first]
    level = jnp.where(found, first // len(axis_order), -1).astype(jnp.int32)
    axis = jnp.where(found, order[first % len(axis_order)], -1).astype(jnp.int32)
    return found, level, axis


def algorithm1_reference(
    A: Sequence[float],
    generate_and_evaluate: Callable[[int, float], bool],
    config: SearchConfig = SearchConfig(),
) -> tuple[int, float] | None:
    """The sequential Algorithm 1, literally, in plain Python (the oracle for tests).

    Args:
      A: (3,) roll, pitch, yaw in radians, from ``R_EN``.
      generate_and_evaluate: ``f(axis, angle) -> bool`` whether a single-axis plan rotating the
        object by ``angle`` about ``axis`` is executable and ends standing in S.

    Returns:
      ``(axis, angle)`` of the chosen plan, or None (a new grasp frame is needed).
    """
    A = [float(a) for a in A]
    while max(abs(a) for a in A) > config.eps_rad:
        for axis in config.axis_order:
            if abs(A[axis]) < config.eps_rad:
                continue
            if generate_and_evaluate(axis, A[axis]):
                return axis, A[axis]
        A = [config.halving * a for a in A]
    return None

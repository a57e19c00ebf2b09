"""Evaluate by physics (:class:`~jaxreorient.planning.config.PhysicsEvaluate`): the placements of
the kinematically feasible candidates of a batch of candidate tables, rolled out by
:func:`jaxreorient.stability.score` in trial order (each pose's next
``PhysicsEvaluate.candidates_per_call`` candidates per call, every pose of the batch in one call;
all of them at once with 0) until one passes, and the tables' choices made again on what physics
says. The choice does not depend on how many go per call: candidates after the first that passes
are never chosen.

Each candidate's release samples are drawn from its own key, folded from its pose's IK key with a
stream of its own, the grasp and the candidate's (level, axis), so a candidate's pass rate does not
depend on the other poses or candidates of the call: one pose planned alone and in a batch agree.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.algorithm1 import select_plan
from jaxreorient.planning.config import PlanFailure, PlannerConfig
from jaxreorient.planning.kernel import PlanTable
from jaxreorient.spec import ObjectSpec

__all__ = ["PHYSICS_STREAM", "NOT_ROLLED", "candidate_keys", "expected_conditions", "physics_evaluate", "roll_in_trial_order",
           "score_candidates", "score_placements"]

PHYSICS_STREAM = 0x5057
"""The branch of a pose's IK key that its candidates' release samples draw from."""

NOT_ROLLED = -1.0
"""Pass rate of a candidate that was not rolled out (not kinematically feasible, after a candidate
of its pose that passed, or not asked for)."""


def roll_in_trial_order(roll, todo: np.ndarray, pose_of: np.ndarray, threshold: float,
                        per_call: int) -> tuple[np.ndarray, np.ndarray]:
    """Roll out lanes (candidates) in trial order until each pose has one that passes.

    Args:
      roll: ``roll(lanes)`` gives the pass rates (m,) of the lanes (m,) int64 it is given.
      todo: (n,) bool, the lanes to consider (the kinematically feasible ones).
      pose_of: (n,) the pose of each lane; a pose's lanes are in trial order by index.
      per_call: each pose's next ``per_call`` lanes go to one call of ``roll``, all poses together
        (0: all of them in one call).

    Returns ``rates`` (n,) (:data:`NOT_ROLLED` where not rolled out) and ``failed`` (n,) bool
    (rolled out and below ``threshold``).
    """
    n = todo.shape[0]
    rates = np.full(n, NOT_ROLLED)
    failed = np.zeros(n, bool)
    todo = np.array(todo, bool)
    while todo.any():
        lanes = np.flatnonzero(todo)
        if per_call > 0:  # each pose's first per_call remaining lanes
            by_pose = lanes[np.argsort(pose_of[lanes], kind="stable")]
            _, start = np.unique(pose_of[by_pose], return_index=True)
            rank = np.arange(by_pose.size) - np.repeat(start, np.diff(np.append(start, by_pose.size)))
            lanes = np.sort(by_pose[rank < per_call])
        r = np.asarray(roll(lanes), np.float64)
        rates[lanes] = r
        failed[lanes] = r < threshold
        todo[lanes] = False
        todo &= ~np.isin(pose_of, pose_of[lanes[~failed[lanes]]])  # a pose with a pass is done
    return rates, failed


def expected_conditions(spec: ObjectSpec, R_world_obj: np.ndarray) -> np.ndarray:
    """(N,) index of the condition of S whose axis points closest to the table normal, for the
    orientations (N, 3, 3) of predicted placements."""
    up = np.einsum("nj,mj->nm", np.asarray(R_world_obj)[:, 2, :], spec.standing_axes_obj)  # (N, M)
    return np.argmax(up, axis=1)


@jax.jit
def candidate_keys(pose_keys, grasp, level, axis):
    """(N,) release keys of candidates (grasp, level, axis) (N,) each, from their poses' IK keys (N,)."""
    def one(k, g, lv, ax):
        k = jax.random.fold_in(jax.random.fold_in(k, PHYSICS_STREAM), g)
        return jax.random.fold_in(jax.random.fold_in(k, lv), ax)

    return jax.vmap(one)(pose_keys, grasp, level, axis)


def score_placements(config: PlannerConfig, spec: ObjectSpec, T_world_obj: np.ndarray, T_obj_grasp: np.ndarray,
                     keys: jax.Array) -> np.ndarray:
    """(N,) pass rates in [0, 1] of the placements ``T_world_obj`` (N, 4, 4) held by the grasps
    ``T_obj_grasp`` (N, 4, 4) (their x axis is the slip axis), each from its key ``keys`` (N,)."""
    from jaxreorient import stability

    phys = config.physics
    N = T_world_obj.shape[0]
    if N == 0:
        return np.zeros(0)
    expected = expected_conditions(spec, T_world_obj[:, :3, :3])
    stab = phys.stability_config(spec.standing_tol_rad)
    fractions = np.zeros(N)
    # One call per slip axis: the placements of one grasp share it (a grasp around the handle
    # keeps G_f's x axis, so in practice this is one call).
    axes = np.round(T_obj_grasp[:, :3, 0], 9)
    for ax in np.unique(axes, axis=0):
        sel = np.flatnonzero(np.all(axes == ax, axis=1))
        placements = stability.Placements(T_world_obj=T_world_obj[sel], expected_condition=expected[sel],
                                          standing_axes_obj=spec.standing_axes_obj, grasp_axis_obj=ax)
        res = stability.score(phys.model_xml, placements, keys[sel], stab, phys.backend, body=phys.body)
        fractions[sel] = np.asarray(res.fraction, np.float64)
    return fractions


def score_candidates(config: PlannerConfig, spec: ObjectSpec, pose_keys: jax.Array, grasp: int, level, axis,
                     T_place: np.ndarray, T_obj_grasp: np.ndarray) -> np.ndarray:
    """(m,) pass rates of candidates (``level``, ``axis``) (m,) of grasp number ``grasp`` (frame
    ``T_obj_grasp`` (4, 4), or (m, 4, 4) one per candidate) whose placements are ``T_place``
    (m, 4, 4), their poses' IK keys ``pose_keys`` (m,): each from its :func:`candidate_keys` key."""
    m = len(level)
    cand_keys = candidate_keys(pose_keys, jnp.full(m, grasp, jnp.int32), jnp.asarray(level, jnp.int32),
                               jnp.asarray(axis, jnp.int32))
    T_obj_grasp = np.asarray(T_obj_grasp, np.float64)
    return score_placements(config, spec, np.asarray(T_place, np.float64),
                            np.broadcast_to(T_obj_grasp, (m, 4, 4)) if T_obj_grasp.ndim == 2 else T_obj_grasp,
                            cand_keys)


def physics_evaluate(config: PlannerConfig, spec: ObjectSpec, table: PlanTable, keys: jax.Array, need: np.ndarray,
                     grasp: int, T_obj_grasp: np.ndarray, place: int):
    """Roll out the feasible candidates of the poses ``need`` (P,) of ``table`` (P, L, 3, ...) made
    with grasp number ``grasp`` (frame ``T_obj_grasp`` (4, 4)), in trial order until one passes
    (:func:`roll_in_trial_order`, ``PhysicsEvaluate.candidates_per_call`` per pose and call); IK
    keys ``keys`` (P,).

    Returns ``found``, ``level``, ``axis`` (P,) of the first candidate in trial order that is
    feasible and passes (poses not in ``need`` keep the kinematic choice), the failure flags
    (P, L, 3) with :attr:`PlanFailure.UNSTABLE` where physics rejected, and the pass rates
    (P, L, 3) (:data:`NOT_ROLLED` where nothing was rolled out).
    """
    phys = config.physics
    failure = np.array(table.failure, np.int32)
    P, L, _ = failure.shape
    order = list(config.search.axis_order)
    # lanes in trial order within each pose: pose-major, then level, then the axis order
    lane_p, lane_lv, lane_ax = (a.reshape(-1) for a in np.meshgrid(np.arange(P), np.arange(L), order, indexing="ij"))
    todo = (failure[lane_p, lane_lv, lane_ax] == 0) & np.asarray(need, bool)[lane_p]
    rates = np.full(failure.shape, NOT_ROLLED)
    if todo.any():
        T_world_obj = jnp.asarray(table.T_world_obj)

        def roll(lanes):
            p, lv, ax = lane_p[lanes], lane_lv[lanes], lane_ax[lanes]
            return score_candidates(config, spec, keys[p], grasp, lv, ax, T_world_obj[p, lv, ax, place], T_obj_grasp)

        lane_rates, failed = roll_in_trial_order(roll, todo, lane_p, phys.threshold, phys.candidates_per_call)
        rolled = lane_rates != NOT_ROLLED
        rates[lane_p[rolled], lane_lv[rolled], lane_ax[rolled]] = lane_rates[rolled]
        failure[lane_p[failed], lane_lv[failed], lane_ax[failed]] |= int(PlanFailure.UNSTABLE)
    valid = failure != int(PlanFailure.SKIPPED)
    found, level, axis = jax.vmap(lambda f, v: select_plan(f, v, config.search.axis_order))(
        jnp.asarray(failure == 0), jnp.asarray(valid))
    return np.asarray(found), np.asarray(level, np.int32), np.asarray(axis, np.int32), failure, rates

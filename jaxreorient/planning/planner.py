"""The planner's public entry points (validation outside jit): Algorithm 1 for one pose, for a batch,
the sequential reference, and the continuous grasp search on its own.

Every entry point takes the object's pose ``T_world_obj`` and its goal orientation
``R_world_obj_goal`` in the world frame (the nominal orientation of the object's spec when None)
and derives ``R_EN`` and ``A = (roll, pitch, yaw)`` itself (:mod:`jaxreorient.planning.inputs`).
The table top is the world plane z = 0.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient._jax_setup import full_precision
from jaxreorient.algorithm1 import algorithm1_reference
from jaxreorient.kinematics import Arm
from jaxreorient.planning.cascade import CascadeResult, run_cascade
from jaxreorient.planning.config import GraspSearchConfig, PlanFailure, PlannerConfig, failure_names
from jaxreorient.planning.grasp_search import cost_jit, run_search, search_outcome, search_reason, search_starts
from jaxreorient.planning.inputs import prepare_inputs
from jaxreorient.planning.kernel import ObjectGeometry, candidate_jit, phase_names
from jaxreorient.planning.results import GraspSearchResult, Plan, PlanResult, ReachabilityCost
from jaxreorient.spec import ObjectSpec

__all__ = ["plan_reorientation", "plan_reorientation_batch", "plan_reorientation_reference", "search_grasp",
           "reachability_cost"]


def _check_key(key) -> jax.Array:
    if not (isinstance(key, jax.Array) and ((jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and key.shape == ())
                                            or (key.dtype == jnp.uint32 and key.shape == (2,)))):
        raise ValueError(f"key must be one jax.random key (jax.random.key(seed)), got {key!r}")
    return key


def _reason(result: CascadeResult, i: int, config: PlannerConfig) -> str:
    """Why pose ``i`` of a cascade has no plan."""
    failure = np.asarray(result.table_gf.failure[i])
    tried = failure != int(PlanFailure.SKIPPED)
    if not tried.any():
        return "already within eps of the goal orientation: nothing to do"
    flags = int(np.bitwise_or.reduce(failure[tried]))
    n_alt = len(config.alternative_grasps_deg)
    search = result.search_reasons.get(i)
    return ("no candidate plan is feasible down to eps; a new grasp frame is needed (failures seen with G_f: "
            + ", ".join(failure_names(flags)) + ")"
            + (f"; none of the {n_alt} alternative grasps around the handle has a plan either" if n_alt else "")
            + (f"; continuous grasp search: {search}" if search else ""))


@full_precision
def plan_reorientation(
    arm: Arm,
    spec: ObjectSpec,
    T_world_obj: np.ndarray,
    key: jax.Array,
    config: PlannerConfig | None = None,
    *,
    R_world_obj_goal: np.ndarray | None = None,
    T_world_base: np.ndarray | None = None,
    q_start: np.ndarray | None = None,
) -> PlanResult:
    """Algorithm 1 for one object pose: every axis and halving level evaluated at once.

    Args:
      arm: the arm's kinematics (its ``ee`` site is aligned with G_f at the grasp).
      spec: the object.
      T_world_obj: (4, 4) the object's (estimated) pose.
      key: ``jax.random`` key for IK seeds.
      config: planner settings (``PlannerConfig()`` when None).
      R_world_obj_goal: (3, 3) the orientation to reach (``spec``'s nominal one when None).
      T_world_base: (4, 4) arm base in the world (identity when None).
      q_start: (n,) joint configuration the first IK is warm-started from.

    Returns:
      :class:`PlanResult` with the chosen plan (or None and the reason) and the full candidate table
      of G_f. Grasps are tried as :mod:`jaxreorient.planning.cascade` says: G_f, the alternatives of
      ``config.alternative_grasps_deg``, then (with ``config.grasp_search``) the continuous search.
    """
    # Host (numpy) inputs: the jitted call moves them in its C++ dispatch; at one pose per call the
    # Python-side conversions would otherwise cost about as much as the planning itself.
    inputs = prepare_inputs(arm, spec, T_world_obj, R_world_obj_goal, T_world_base, q_start, config, host=True)
    config = inputs.config
    if inputs.T_world_obj.ndim != 2:
        raise ValueError(f"plan_reorientation takes one pose; use plan_reorientation_batch for "
                         f"{inputs.T_world_obj.shape[:-2]}")
    if config.grasp_search is not None:
        config.grasp_search.check_object(spec)  # before compiling anything
    batch = inputs._replace(T_world_obj=inputs.T_world_obj[None], A=inputs.A[None])
    res = run_cascade(arm, spec, batch, _check_key(key)[None])
    table = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], res.table_gf)
    physics = None if res.physics_gf is None else res.physics_gf[0]
    if not res.found[0]:
        return PlanResult(plan=None, A=res.A[0], table=table, reason=_reason(res, 0, config), physics=physics)
    plan = Plan(axis=int(res.axis[0]), angle=float(res.angle[0]), level=int(res.level[0]), q_waypoints=res.q[0],
                phases=phase_names(config.rotation_steps), T_world_obj_waypoints=res.T_world_obj[0],
                T_obj_grasp=np.asarray(res.T_obj_grasp[0]), grasp_index=int(res.grasp_index[0]),
                grasp_params=np.asarray(res.grasp_params[0], np.float64))
    return PlanResult(plan=plan, A=res.A[0], table=table, reason=None, physics=physics)


@full_precision
def plan_reorientation_batch(
    arm: Arm,
    spec: ObjectSpec,
    T_world_obj: np.ndarray,
    key: jax.Array,
    config: PlannerConfig | None = None,
    *,
    R_world_obj_goal: np.ndarray | None = None,
    T_world_base: np.ndarray | None = None,
    q_start: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """:func:`plan_reorientation` for P poses at once (``T_world_obj`` (P, 4, 4); ``R_world_obj_goal``
    (3, 3) for all or (P, 3, 3), the nominal one when None); pose i plans with key
    ``jax.random.split(key, P)[i]``.

    Returns numpy arrays: ``found`` (P,), ``level`` (P,), ``axis`` (P,), ``angle`` (P,) radians of the
    chosen plan (0 when none), ``A`` (P, 3), ``failure`` (P, L, 3) of G_f's candidates,
    ``T_world_obj_final`` (P, 4, 4) the predicted pose after the chosen plan (the input pose when
    none), ``q`` (P, W, n) its waypoints, ``grasp_index`` (P,) the grasp used (-1 when none; one past
    the alternatives for a grasp found by ``config.grasp_search``), ``grasp_params`` (P, 3) its
    (s, phi, tilt) (zeros when none), ``T_obj_grasp`` (P, 4, 4) its frame (G_f when none) and
    ``physics`` (P, L, 3) the physics pass rates of G_f's candidates (None with the analytic Evaluate).
    The continuous search runs, ``grasp_search.pose_chunk`` poses at a time, only for poses that
    neither G_f nor an alternative can serve.
    """
    inputs = prepare_inputs(arm, spec, T_world_obj, R_world_obj_goal, T_world_base, q_start, config)
    if inputs.T_world_obj.ndim != 3:
        raise ValueError(f"T_world_obj must have shape (P, 4, 4), got {inputs.T_world_obj.shape}")
    if inputs.config.grasp_search is not None:
        inputs.config.grasp_search.check_object(spec)  # before compiling anything
    P = inputs.T_world_obj.shape[0]
    res = run_cascade(arm, spec, inputs, jax.random.split(_check_key(key), P))
    return {"found": res.found, "level": res.level, "axis": res.axis, "angle": res.angle, "A": res.A,
            "failure": np.asarray(res.table_gf.failure), "T_world_obj_final": res.T_world_obj_final, "q": res.q,
            "grasp_index": res.grasp_index, "grasp_params": res.grasp_params, "T_obj_grasp": res.T_obj_grasp,
            "physics": res.physics_gf}


@full_precision
def plan_reorientation_reference(
    arm: Arm,
    spec: ObjectSpec,
    T_world_obj: np.ndarray,
    key: jax.Array,
    config: PlannerConfig | None = None,
    *,
    R_world_obj_goal: np.ndarray | None = None,
    T_world_base: np.ndarray | None = None,
    q_start: np.ndarray | None = None,
) -> tuple[int, float] | None:
    """The sequential Algorithm 1 (:func:`jaxreorient.algorithm1.algorithm1_reference`), calling the same
    Generate + Evaluate kernel for one candidate at a time, grasp after grasp as the cascade tries
    them (G_f, then the discrete alternatives); returns ``(axis, angle)`` or None."""
    config, T0, A, T_wb, q0, p = prepare_inputs(arm, spec, T_world_obj, R_world_obj_goal, T_world_base, q_start,
                                                config)
    key = _check_key(key)
    geom = ObjectGeometry.from_spec(spec, T0.dtype)
    static = config.static()
    for T_obj_grasp in config.grasps(spec):
        geom_g = dataclasses.replace(geom, T_obj_grasp=jnp.asarray(T_obj_grasp, T0.dtype))

        def generate_and_evaluate(axis: int, angle: float, geom_g=geom_g) -> bool:
            level = _level_of(A, axis, angle, config.search.halving, config.levels)
            failure = candidate_jit(arm, geom_g, T_wb, T0, level, axis, jnp.asarray(angle, T0.dtype), key, q0, p,
                                    static=static)
            return int(failure) == 0

        chosen = algorithm1_reference(A, generate_and_evaluate, config.search)
        if chosen is not None:
            return chosen
    return None


def _level_of(A, axis, angle, factor, L):
    """The halving level at which the loop tries ``angle`` about ``axis``."""
    a = float(A[axis])
    for level in range(L):
        if a == angle:
            return level
        a *= factor
    raise AssertionError(f"angle {angle} is not a halving of A[{axis}] = {A[axis]}")


def _search_inputs(arm, spec, T_world_obj, R_world_obj_goal, config, T_world_base, q_start):
    if config is not None and not isinstance(config, PlannerConfig):
        raise ValueError(f"config must be a PlannerConfig or None, got {type(config).__name__}")
    inputs = prepare_inputs(arm, spec, T_world_obj, R_world_obj_goal, T_world_base, q_start, config)
    gs = inputs.config.grasp_search if inputs.config.grasp_search is not None else GraspSearchConfig()
    gs.check_object(spec)
    dtype = inputs.T_world_obj.dtype
    geom = ObjectGeometry.from_spec(spec, dtype)
    depth = jnp.asarray(spec.handle_depth_m, dtype)
    sp = {k: jnp.asarray(v, dtype) for k, v in gs.traced().items()}
    return inputs, gs, geom, depth, sp


@full_precision
def search_grasp(
    arm: Arm,
    spec: ObjectSpec,
    T_world_obj: np.ndarray,
    key: jax.Array,
    config: PlannerConfig | None = None,
    *,
    R_world_obj_goal: np.ndarray | None = None,
    T_world_base: np.ndarray | None = None,
    q_start: np.ndarray | None = None,
) -> GraspSearchResult:
    """The continuous grasp search (:mod:`jaxreorient.planning.grasp_search`) for one pose, whether or
    not G_f has a plan (the cascade runs it only where G_f and the discrete alternatives have none).

    Args:
      arm, spec, T_world_obj (4, 4), key, R_world_obj_goal (3, 3), T_world_base (4, 4), q_start (n,):
        as for :func:`plan_reorientation`.
      config: a :class:`PlannerConfig`; its ``grasp_search`` (the default :class:`GraspSearchConfig`
        when None) sets the search.

    Returns:
      :class:`GraspSearchResult`; its plan, when there is one, was planned and checked by the exact
      planner with the grasp found (``grasp_index`` = 1 + the number of discrete alternatives).

    Raises:
      ValueError: bad poses or rotations, or an offset range that leaves the bounding box.
    """
    inputs, gs, geom, depth, sp = _search_inputs(arm, spec, T_world_obj, R_world_obj_goal, config, T_world_base,
                                                 q_start)
    config, T0, A, T_wb, q0, p = inputs
    if T0.ndim != 2:
        raise ValueError(f"search_grasp takes one pose, got T_world_obj of shape {T0.shape}")
    one = run_search(arm, geom, depth, T_wb, T0[None], np.asarray(A)[None], _check_key(key)[None], q0, p, sp, config,
                     dataclasses.replace(gs, pose_chunk=1))[0]
    found = search_outcome(one)
    plan, table = None, None
    if found is not None:
        table = found["table"]
        plan = Plan(axis=found["axis"], angle=found["angle"], level=found["level"], q_waypoints=found["q"],
                    phases=phase_names(config.rotation_steps), T_world_obj_waypoints=found["T_world_obj"],
                    T_obj_grasp=found["T_obj_grasp"], grasp_index=1 + len(config.alternative_grasps_deg),
                    grasp_params=found["grasp_params"])
    return GraspSearchResult(plan=plan, table=table, reason=search_reason(one), starts=search_starts(one))


@full_precision
def reachability_cost(
    arm: Arm,
    spec: ObjectSpec,
    T_world_obj: np.ndarray,
    axis: int,
    angle: float,
    grasp_params,
    key: jax.Array,
    config: PlannerConfig | None = None,
    *,
    T_world_base: np.ndarray | None = None,
    q_start: np.ndarray | None = None,
    q_init: np.ndarray | None = None,
    with_grad: bool = True,
) -> ReachabilityCost:
    """The search's cost of rotating the object at ``T_world_obj`` (4, 4) by ``angle`` radians about
    its ``axis`` (0 roll, 1 pitch, 2 yaw) with the grasp ``grasp_params`` (3,) = (s m, phi rad, tilt rad),
    and its gradient.

    The path is solved as Generate solves it (``config.ik``, warm starts from ``q_start``), with IK
    seeds from ``key`` (the planner gives candidate (level, axis) of a pose with key k the key
    :func:`jaxreorient.planning.kernel.candidate_key` ``(k, level, axis)``); with ``q_init`` (W, n),
    each waypoint is solved warm-started from it instead (at a solution q_init the same cost, and the
    function the gradient differentiates). ``config`` is a :class:`PlannerConfig` (its
    ``grasp_search``, or the default one)."""
    inputs, _, geom, depth, sp = _search_inputs(arm, spec, T_world_obj, None, config, T_world_base, q_start)
    config, T0, _, T_wb, q0, p = inputs
    if T0.ndim != 2:
        raise ValueError(f"reachability_cost takes one pose, got T_world_obj of shape {T0.shape}")
    if isinstance(axis, bool) or int(axis) != axis or axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2, got {axis!r}")
    if not np.isfinite(angle):
        raise ValueError(f"angle must be finite, got {angle!r}")
    theta = np.asarray(grasp_params, np.float64)
    if theta.shape != (3,) or not np.all(np.isfinite(theta)):
        raise ValueError(f"grasp_params must be 3 finite numbers (s, phi, tilt), got {grasp_params!r}")
    W, n = config.num_waypoints, arm.num_joints
    if q_init is not None:
        q_init = np.asarray(q_init, np.float64)
        if q_init.shape != (W, n) or not np.all(np.isfinite(q_init)):
            raise ValueError(f"q_init must be ({W}, {n}) finite joint values, got {q_init.shape}")
        q_init = jnp.asarray(q_init, T0.dtype)
    c, g, q, feas, terms = cost_jit(arm, geom, depth, T_wb, T0, jnp.int32(axis), jnp.asarray(angle, T0.dtype),
                                    jnp.asarray(theta, T0.dtype), _check_key(key), q0, q_init, p, sp,
                                    static=config.static(), with_grad=bool(with_grad))
    return ReachabilityCost(cost=float(c), grad=np.asarray(g, np.float64), q=np.asarray(q), feasible=bool(feas),
                            terms={k: float(v) for k, v in terms.items()})

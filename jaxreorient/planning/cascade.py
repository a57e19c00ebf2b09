"""The grasp cascade, the one place that decides which grasp a pose's plan uses.

For a batch of poses: Algorithm 1 with G_f; for the poses without a plan, again with each discrete
alternative around the handle (``PlannerConfig.alternative_grasps_deg``), in order; then, with
``PlannerConfig.grasp_search``, the continuous grasp search for the poses still without one whose
G_f table has a candidate standing in S (no grasp changes that check). Algorithm 1's choice for a
grasp is never changed by a later grasp: a pose takes the first grasp that has a plan.

:func:`~jaxreorient.planning.plan_reorientation`, :func:`~jaxreorient.planning.plan_reorientation_batch`
and :func:`~jaxreorient.evaluation.evaluate_poses` all call :func:`run_cascade`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.planning.grasp_search import run_search, search_outcome, search_reason
from jaxreorient.planning.inputs import PlanInputs
from jaxreorient.planning.kernel import ObjectGeometry, PlanTable, chosen_candidates, phase_names, plan_many, \
    some_candidate_stands
from jaxreorient.planning.physics import physics_evaluate, score_candidates
from jaxreorient.planning.results import discrete_grasp_params
from jaxreorient.spec import ObjectSpec

__all__ = ["CascadeResult", "run_cascade"]

NOT_SEARCHED = "not run, as no candidate ends standing in S (which no grasp changes)"
"""The search's reason for a pose whose G_f table has no candidate standing in S."""


@dataclasses.dataclass
class CascadeResult:
    """The chosen plan of every pose of a batch (P poses; numpy unless said)."""

    found: np.ndarray
    """(P,) bool: some grasp has a plan."""
    level: np.ndarray
    """(P,) int32 halving level of the chosen candidate (-1 when none)."""
    axis: np.ndarray
    """(P,) int32 its axis (-1 when none)."""
    angle: np.ndarray
    """(P,) its rotation, radians (0 when none)."""
    grasp_index: np.ndarray
    """(P,) int32 the grasp: 0 G_f, i the i-th alternative, one past them a searched grasp (-1: none)."""
    grasp_params: np.ndarray
    """(P, 3) (s m, phi rad, tilt rad) of that grasp (zeros when none)."""
    T_obj_grasp: np.ndarray
    """(P, 4, 4) its frame (G_f when none)."""
    q: np.ndarray
    """(P, W, n) the chosen plan's joint waypoints, radians."""
    T_world_obj: np.ndarray
    """(P, W, 4, 4) its predicted object poses (the input pose at every waypoint when none)."""
    T_world_obj_final: np.ndarray
    """(P, 4, 4) the predicted pose after release (the input pose when none)."""
    A: np.ndarray
    """(P, 3) roll, pitch, yaw of R_EN, radians."""
    table_gf: PlanTable
    """G_f's candidate table (P, L, 3, ...), as device arrays (convert what you need); with physics
    Evaluate its failure flags carry :attr:`PlanFailure.UNSTABLE` where physics rejected."""
    physics_gf: np.ndarray | None
    """(P, L, 3) physics pass rates of G_f's candidates (``physics.NOT_ROLLED`` where none was
    rolled out); None with the analytic Evaluate."""
    search_reasons: dict[int, str]
    """For poses the continuous search ran on (or was skipped for) without a plan: why."""

    _CHOSEN = ("found", "level", "axis", "angle", "grasp_index", "grasp_params", "T_obj_grasp", "q", "T_world_obj",
               "T_world_obj_final")

    def take(self, other: "CascadeResult", where: np.ndarray) -> None:
        """Where ``where`` (P,), replace the chosen plan by ``other``'s."""
        for k in self._CHOSEN:
            mine = getattr(self, k)
            setattr(self, k, np.where(where.reshape(-1, *([1] * (mine.ndim - 1))), getattr(other, k), mine))


def run_cascade(arm, spec: ObjectSpec, inputs: PlanInputs, keys: jax.Array, *, active: np.ndarray | None = None,
                put: Callable[[jax.Array], jax.Array] | None = None) -> CascadeResult:
    """The cascade for the poses of ``inputs`` (``T_world_obj`` (P, 4, 4)) with IK keys ``keys`` (P,).

    Args:
      active: (P,) poses that need a plan (default all); the cascade stops trying grasps once every
        active pose has one, and searches only active ones.
      put: places a per-pose array on the devices (sharding); identity when None.
    """
    config, T0, A, T_wb, q0, p = inputs
    put = (lambda x: x) if put is None else put
    P = T0.shape[0]
    active = np.ones(P, bool) if active is None else np.asarray(active, bool)
    dtype = T0.dtype
    geom = ObjectGeometry.from_spec(spec, dtype)
    place = phase_names(config.rotation_steps).index("place")
    grasp_params = discrete_grasp_params(config)
    T0_dev, A_dev, keys_dev = put(T0), put(jnp.asarray(A, dtype)), put(keys)
    physics = config.uses_physics
    kernel_static = config.static()  # with physics: the lazy search solves every admissible candidate
    out: CascadeResult | None = None
    for g, T_obj_grasp in enumerate(config.grasps(spec)):
        geom_g = dataclasses.replace(geom, T_obj_grasp=jnp.asarray(T_obj_grasp, dtype))
        found, level, axis, table = plan_many(arm, geom_g, T_wb, T0_dev, A_dev, keys_dev, q0, p, static=kernel_static)
        rates = None
        if physics:  # Evaluate by physics: the feasible candidates of the poses still without a plan, in trial order
            need = active if out is None else active & ~out.found
            found, level, axis, failure, rates = physics_evaluate(config, spec, table, keys, need, g,
                                                                  np.asarray(T_obj_grasp), place)
            table = dataclasses.replace(table, failure=jnp.asarray(failure))
        chosen = jax.device_get(chosen_candidates(table, T0_dev, jnp.asarray(found), jnp.asarray(level),
                                                  jnp.asarray(axis), place=place))
        found = np.asarray(found)
        res = CascadeResult(
            found=found, level=np.asarray(level, np.int32), axis=np.asarray(axis, np.int32),
            angle=np.asarray(chosen["angle"]), grasp_index=np.where(found, g, -1).astype(np.int32),
            grasp_params=np.where(found[:, None], grasp_params[g], 0.0),
            T_obj_grasp=np.broadcast_to(np.asarray(T_obj_grasp), (P, 4, 4)), q=np.asarray(chosen["q"]),
            T_world_obj=np.asarray(chosen["T_world_obj"]), T_world_obj_final=np.asarray(chosen["T_world_obj_final"]),
            A=np.asarray(A), table_gf=table, physics_gf=rates, search_reasons={})
        if out is None:
            out = res
        else:  # poses G_f could not serve take the first alternative grasp that can
            out.take(res, ~out.found & found)
        if np.all(out.found | ~active):
            break
    if config.grasp_search is not None:
        _search(out, arm, spec, geom, inputs, keys, active)
    return out


def _search(out: CascadeResult, arm, spec, geom, inputs: PlanInputs, keys, active) -> None:
    """The continuous grasp search for the active poses no discrete grasp serves; fills ``out``."""
    config, T0, A, T_wb, q0, p = inputs
    gs = config.grasp_search
    failure = np.asarray(out.table_gf.failure)
    need = active & ~out.found
    stands = some_candidate_stands(failure)
    for i in np.flatnonzero(need & ~stands):
        out.search_reasons[int(i)] = NOT_SEARCHED
    todo = np.flatnonzero(need & stands)
    if todo.size == 0:
        return
    dtype = T0.dtype
    depth = jnp.asarray(spec.handle_depth_m, dtype)
    sp = {k: jnp.asarray(v, dtype) for k, v in gs.traced().items()}
    # One pose: a search chunk of one (the single-pose program); more: the configured chunk.
    gs_run = dataclasses.replace(gs, pose_chunk=1) if T0.shape[0] == 1 else gs
    T0_h, keys_h = jnp.asarray(jax.device_get(T0))[todo], jnp.asarray(jax.device_get(keys))[todo]
    results = run_search(arm, geom, depth, T_wb, T0_h, np.asarray(A)[todo], keys_h, q0, p, sp, config, gs_run)
    G = len(config.grasps(spec))
    place = phase_names(config.rotation_steps).index("place")
    for i, one in zip(todo, results):
        found = search_outcome(one)
        if found is None:
            out.search_reasons[int(i)] = search_reason(one)
            continue
        if config.uses_physics:  # the searched grasp's plan must pass physics too
            j = int(np.flatnonzero(todo == i)[0])
            rate = float(score_candidates(config, spec, keys_h[j:j + 1], G, [found["level"]], [found["axis"]],
                                          found["T_world_obj"][place][None], found["T_obj_grasp"])[0])
            if rate < config.physics.threshold:
                out.search_reasons[int(i)] = (f"the grasp it found plans, but its placement fails the physics Evaluate "
                                              f"(pass rate {rate:.2f} < {config.physics.threshold:.2f})")
                continue
        values = {"found": True, "level": found["level"], "axis": found["axis"], "angle": found["angle"],
                  "grasp_index": G, "grasp_params": found["grasp_params"], "T_obj_grasp": found["T_obj_grasp"],
                  "q": found["q"], "T_world_obj": found["T_world_obj"],
                  "T_world_obj_final": found["T_world_obj"][place]}
        for k, v in values.items():
            arr = np.array(getattr(out, k))  # writable copy (some are views of device arrays)
            arr[i] = v
            setattr(out, k, arr)

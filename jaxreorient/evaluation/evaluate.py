"""Batch evaluation of Algorithm 1 over many object poses, sharded over devices and processes.

For every start pose the planner (:func:`jaxreorient.planning.plan_reorientation_batch`'s jitted
core) is iterated on its own predicted outcome, as the vision-in-the-loop episode would iterate
on a fresh estimate, until the object is within eps of its nominal orientation (geodesic angle
to ``spec.T_world_obj_nominal``), no plan exists, or ``max_steps`` re-grasps are spent. Per pose
it reports the first step's plan (axis, angle, halving level, grasp), why the first step's earlier
candidates failed, the number of re-grasps and whether the nominal pose was reached. Each step
tries the grasps as :func:`~jaxreorient.planning.plan_reorientation_batch` does: G_f, then the
alternatives around the handle (``PlannerConfig.alternative_grasps_deg``) for the poses still
without a plan. A sequential loop of :func:`~jaxreorient.planning.plan_reorientation` calls with
the keys of :func:`pose_key` gives the same results (the tests check it).

Optionally a pose-estimation :class:`ErrorModel` perturbs what the planner sees at each step:
the hand then carries the *true* object through the world motion planned for the *seen* one,
and success is judged on the true pose (the loop stops when the seen pose is within eps).

Scaling:

* Poses go through chunks (:data:`CHUNK_PER_DEVICE` per CPU device by default,
  :data:`ACCELERATOR_CHUNK_PER_DEVICE` per accelerator), so any number of
  poses runs in bounded memory.
* Within a chunk no pose waits for the slowest (the compacted search, :func:`_compact_search`):
  Algorithm 1's lazy search runs round by round from the host, each round over the (pose,
  candidate) pairs still needed, packed into a dense batch of one of a few sizes (powers of 4, so
  each compiles once); poses with a plan, without candidates left or already within eps leave
  between rounds, grasps and steps. On a CPU, which runs a call's lanes one after the other and
  every lane of the IK's ``while_loop`` as long as its slowest, each candidate is its own call
  (one lane per device), so it costs its own IK iterations only. On accelerators a call costs
  its sequential IK iterations more than its lanes, so all the rounds of a pose go in one call and
  those after its first feasible one are forgotten (:data:`ALL_ROUNDS_AT_ONCE`). With physics
  Evaluate a pose's feasible candidates of a round are rolled out in trial order until one passes
  (only those, where the single-pose planner rolls out every feasible one; the same choice). The
  continuous grasp search goes through :func:`~jaxreorient.planning.cascade.run_cascade` instead.
  ``profile_stages`` times the stages (``scripts/bench_evaluate.py --stages``).
* The pose axis of every chunk is sharded over all local devices (``jax.sharding.Mesh`` with one
  axis ``"poses"`` and ``NamedSharding``); results do not depend on the device count.
* Across hosts, :func:`initialize_distributed` (opt-in) starts ``jax.distributed`` and every
  process computes its share of the chunks (round-robin over ``jax.process_index()``);
  :func:`evaluate_poses` then gathers the results on every process.

Every random draw (IK seeds, observation noise, release noise) comes from ``key`` folded with the
stream, the step and the global pose index, so results depend on neither the chunk size nor the
devices, only on the key.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import functools
import math
import os
import time
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxreorient.algorithm1 import SearchConfig, halving_ladder, num_levels
from jaxreorient.geometry import check_rigid, project_orthonormal_np
from jaxreorient.kinematics import Arm
from jaxreorient.planning import PlanFailure, PlannerConfig, failure_names
from jaxreorient.planning.cascade import run_cascade
from jaxreorient.planning.inputs import prepare_inputs
from jaxreorient.planning.physics import roll_in_trial_order, score_candidates
from jaxreorient.planning.kernel import ObjectGeometry, candidate, candidate_key, in_standing_set, object_waypoints, \
    phase_names
from jaxreorient.evaluation.error_model import ErrorModel
from jaxreorient.spec import ObjectSpec

__all__ = [
    "Outcome",
    "StabilityCheck",
    "PoseEvaluation",
    "default_chunk_size",
    "evaluate_poses",
    "evaluate_chunks",
    "num_chunks",
    "process_chunks",
    "pose_key",
    "levels_covering",
    "sweep_config",
    "initialize_distributed",
]

CHUNK_PER_DEVICE = 256
"""Default poses per CPU device and chunk. Poses that are done leave a chunk between the search's
rounds (the compacted search), so a large chunk costs no waiting for its slowest pose; it
amortises the host's bookkeeping per round over more poses."""

ACCELERATOR_CHUNK_PER_DEVICE = 16384
"""Default poses per accelerator and chunk: there a call costs its sequential IK iterations more
than its lanes, so the fewer chunks (and calls) the better; 10,000 poses in one chunk took a
third of the time of five chunks of 2,048 on an H200 (``docs/benchmarks.md``)."""


def default_chunk_size(devices: Sequence[jax.Device] | None = None) -> int:
    """Poses per chunk when none is given: :data:`CHUNK_PER_DEVICE` per CPU device,
    :data:`ACCELERATOR_CHUNK_PER_DEVICE` per accelerator."""
    devices = list(jax.local_devices() if devices is None else devices)
    per = CHUNK_PER_DEVICE if devices[0].platform == "cpu" else ACCELERATOR_CHUNK_PER_DEVICE
    return per * len(devices)

# Streams of ``key``: each kind of randomness draws from its own branch (observation noise: 1,
# error_model.NOISE_STREAM).
_PLAN_STREAM, _STABILITY_STREAM = 0, 2


class Outcome(enum.IntEnum):
    """Why the iteration of one pose stopped."""

    REACHED = 0
    """The pose the planner sees is within eps of the nominal orientation."""
    NO_PLAN = 1
    """Algorithm 1 found no plan down to eps (a new grasp frame is needed)."""
    STEP_LIMIT = 2
    """``max_steps`` re-grasps were spent first."""


# ------------------------------------------------------------------------------------------------
# Optional physics stability check
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class StabilityCheck:
    """Score the first step's predicted placement with :func:`jaxreorient.stability.score`
    (release noise and physics). Each pose is scored on its own, with its own key, so the
    result does not depend on the chunking."""

    model_xml: str
    """MJCF of the object alone above the table plane (``sim.stability_model.stability_mjcf(name)``)."""
    config: Any = None
    """``jaxreorient.stability.StabilityConfig`` (None: its defaults)."""
    backend: str | None = None
    """``"mjx"``, ``"mujoco"`` or None (the stability module's default for the platform)."""
    body: str = "object"
    """Name of the object's free body in ``model_xml``."""

    def __post_init__(self) -> None:
        if not isinstance(self.model_xml, str) or "<mujoco" not in self.model_xml:
            raise ValueError("StabilityCheck.model_xml must be MJCF text")


def _score_placements(check: StabilityCheck, spec: ObjectSpec, T_world_obj: np.ndarray, key: jax.Array,
                      pose_ids: np.ndarray) -> np.ndarray:
    """(B,) fraction of release samples that end standing as predicted, for (B, 4, 4) placements."""
    from jaxreorient import stability

    up = np.einsum("bj,mj->bm", T_world_obj[:, 2, :3], spec.standing_axes_obj)  # (B, M) z of each S axis
    expected = np.argmax(up, axis=1)
    k_stab = jax.random.fold_in(key, _STABILITY_STREAM)
    # One key per pose id and one call per chunk: a pose's samples depend only on its own key.
    keys = jax.vmap(lambda i: jax.random.fold_in(k_stab, i))(jnp.asarray(pose_ids, jnp.uint32))
    placements = stability.Placements.from_spec(spec, T_world_obj, expected)
    res = stability.score(check.model_xml, placements, keys, check.config, check.backend, body=check.body)
    return np.asarray(res.fraction, np.float64)


# ------------------------------------------------------------------------------------------------
# Results
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PoseEvaluation:
    """Per-pose results of :func:`evaluate_poses` (host numpy arrays with a leading pose axis P)."""

    pose_id: np.ndarray
    """(P,) int64 index of the pose in the input."""
    found: np.ndarray
    """(P,) bool: the first step has a plan (False when the start is already within eps)."""
    axis: np.ndarray
    """(P,) int32 first plan's axis: 0 roll, 1 pitch, 2 yaw; -1 without one."""
    angle_rad: np.ndarray
    """(P,) first plan's rotation about that axis, radians (0 without one)."""
    level: np.ndarray
    """(P,) int32 first plan's halving level (0: the full angle); -1 without one."""
    grasp_index: np.ndarray
    """(P,) int32 first plan's grasp: 0 for G_f, i > 0 for the i-th of
    ``PlannerConfig.alternative_grasps_deg``, one past those for a grasp found by
    ``PlannerConfig.grasp_search``; -1 without one."""
    A_rad: np.ndarray
    """(P, 3) roll, pitch, yaw of ``R_EN`` the planner saw at the start, radians."""
    failure: np.ndarray
    """(P,) int32 :class:`~jaxreorient.planning.PlanFailure` flags of the first step's G_f
    candidates that Algorithm 1 tried before the one it took (all tried ones when none, or when
    the plan uses another grasp): why the more ambitious plans were infeasible. 0 when the first
    candidate worked or nothing was tried."""
    failure_table: np.ndarray
    """(P, L, 3) int32 flags of every (level, axis) candidate of the first step with G_f (SKIPPED
    where the loop never gets there, everywhere when the start is within eps)."""
    steps: np.ndarray
    """(P,) int32 re-grasps executed."""
    outcome: np.ndarray
    """(P,) int8 :class:`Outcome` code: why the iteration stopped."""
    success: np.ndarray
    """(P,) bool: the true final pose is within eps of the nominal orientation."""
    final_err_rad: np.ndarray
    """(P,) geodesic angle from the true final pose to the nominal orientation, radians."""
    T_world_obj_final: np.ndarray
    """(P, 4, 4) the true final pose."""
    stable_fraction: np.ndarray
    """(P,) fraction of physics release samples of the first plan's placement that ended standing
    as predicted; -1 where not scored (no first plan, or no :class:`StabilityCheck`)."""

    def __len__(self) -> int:
        return len(self.pose_id)

    def reasons(self) -> list[str]:
        """(P,) the first step's failure names joined by ``|`` (empty where none)."""
        return ["|".join(failure_names(int(c))) for c in self.failure]

    def outcome_names(self) -> list[str]:
        return [Outcome(int(c)).name.lower() for c in self.outcome]

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "PoseEvaluation":
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in arrays]
        if missing:
            raise ValueError(f"missing result arrays {missing}")
        return cls(**{f.name: np.asarray(arrays[f.name]) for f in dataclasses.fields(cls)})

    @classmethod
    def concatenate(cls, parts: Sequence["PoseEvaluation"]) -> "PoseEvaluation":
        if not parts:
            raise ValueError("nothing to concatenate")
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(cls)})

    def _slice(self, sl: slice) -> "PoseEvaluation":
        return PoseEvaluation(**{f.name: getattr(self, f.name)[sl] for f in dataclasses.fields(self)})

    def summary(self) -> dict[str, float]:
        """Success rate, first-plan rate, mean re-grasps (all poses and successful ones), outcome rates."""
        n = len(self)
        ok = self.success
        return {
            "poses": n,
            "success_rate": float(ok.mean()) if n else 0.0,
            "first_plan_rate": float(self.found.mean()) if n else 0.0,
            "mean_steps": float(self.steps.mean()) if n else 0.0,
            "mean_steps_success": float(self.steps[ok].mean()) if ok.any() else 0.0,
            **{f"{o.name.lower()}_rate": float((self.outcome == o).mean()) if n else 0.0 for o in Outcome},
        }


# ------------------------------------------------------------------------------------------------
# Keys, levels, chunks
# ------------------------------------------------------------------------------------------------


def pose_key(key: jax.Array, pose_id: int, step: int) -> jax.Array:
    """The planner key of pose ``pose_id`` at re-grasp ``step``: a sequential loop calling
    :func:`jaxreorient.planning.plan_reorientation` with it reproduces :func:`evaluate_poses`."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(key, _PLAN_STREAM), step), pose_id)


@jax.jit
def _step_keys(key, step, pose_ids):
    k_step = jax.random.fold_in(jax.random.fold_in(key, _PLAN_STREAM), step)
    return jax.vmap(lambda i: jax.random.fold_in(k_step, i))(pose_ids)


def levels_covering(eps_rad: Iterable[float], halving: Iterable[float]) -> int:
    """The fewest halving levels that cover |A| <= pi for every (eps, halving) pair: the one static
    level count (``PlannerConfig.static_levels``) with which a sweep compiles once."""
    pairs = [(float(e), float(h)) for e in eps_rad for h in halving]
    if not pairs:
        raise ValueError("levels_covering needs at least one eps and one halving factor")
    for e, h in pairs:
        SearchConfig(eps_rad=e, halving=h, max_levels=10**6)  # validates the pair
    return max(max(1, num_levels(np.pi, e, h)) for e, h in pairs)


def sweep_config(base: PlannerConfig, eps_rad: float, halving: float, static_levels: int) -> PlannerConfig:
    """``base`` with Algorithm 1's eps and halving factor replaced and ``static_levels`` fixed, so
    that every configuration of a sweep shares one compiled program (eps and halving are traced)."""
    search = dataclasses.replace(base.search, eps_rad=float(eps_rad), halving=float(halving),
                                 max_levels=max(base.search.max_levels, int(static_levels)))
    return dataclasses.replace(base, search=search, static_levels=int(static_levels))


def num_chunks(num_poses: int, chunk_size: int) -> int:
    return -(-int(num_poses) // int(chunk_size))


def process_chunks(n_chunks: int, process_index: int | None = None, process_count: int | None = None) -> list[int]:
    """This process's share of ``n_chunks`` chunks: round-robin over ``jax.process_index()``."""
    pi = jax.process_index() if process_index is None else int(process_index)
    pc = jax.process_count() if process_count is None else int(process_count)
    return list(range(pi, int(n_chunks), pc))


def initialize_distributed() -> tuple[int, int]:
    """Opt-in multi-host set-up: ``jax.distributed.initialize()`` from the environment.

    Reads ``JAX_COORDINATOR_ADDRESS`` (host:port of process 0; JAX reads it too),
    ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` when set; otherwise JAX detects the cluster
    (Slurm, Open MPI, TPU pods). Call it before any other JAX work. Returns
    ``(jax.process_index(), jax.process_count())``.
    """
    kwargs: dict[str, Any] = {}
    for env, name in (("JAX_COORDINATOR_ADDRESS", "coordinator_address"), ("JAX_NUM_PROCESSES", "num_processes"),
                      ("JAX_PROCESS_ID", "process_id")):
        value = os.environ.get(env)
        if value:
            try:
                kwargs[name] = value if name == "coordinator_address" else int(value)
            except ValueError:
                raise ValueError(f"{env} must be an integer, got {value!r}") from None
    jax.distributed.initialize(**kwargs)
    return jax.process_index(), jax.process_count()


# ------------------------------------------------------------------------------------------------
# The evaluator
# ------------------------------------------------------------------------------------------------


def _geodesic_np(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """(..., 3, 3) x (3, 3) -> (...,) angle of ``R_a^T R_b`` in float64, atan2 form (accurate near 0)."""
    R = np.swapaxes(R_a, -1, -2) @ R_b
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return np.arctan2(0.5 * np.linalg.norm(v, axis=-1), cos)


def _rigid_np(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) with the rotation block replaced by its nearest rotation (SVD, float64).

    The planner's predicted poses come back in the device dtype (float32, and on GPUs through
    reduced-precision matmuls by default); re-projecting them before they seed the next step keeps
    the rounding from compounding over steps into poses that are no longer rigid."""
    T = np.array(T, np.float64)
    T[..., :3, :3] = project_orthonormal_np(T[..., :3, :3])
    T[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    return T


def _lowest_z(T_world_obj: np.ndarray, corners_obj: np.ndarray) -> np.ndarray:
    """(P, 4, 4) -> (P,) world height of the lowest bounding-box corner, metres."""
    return np.min(np.einsum("pj,cj->pc", T_world_obj[:, 2, :3], corners_obj), axis=1) + T_world_obj[:, 2, 3]


def _first_failures(table: np.ndarray, found: np.ndarray, level: np.ndarray, axis: np.ndarray,
                    axis_order: tuple[int, ...]) -> np.ndarray:
    """(P, L, 3) flags -> (P,) OR of the candidates the sequential loop tried before its choice."""
    order = list(axis_order)
    flat = table[:, :, order].reshape(len(table), -1)  # loop order: level by level, axes in order
    rank = np.zeros(3, np.int64)
    rank[order] = np.arange(len(order))
    pos = np.where(found, level * len(order) + rank[np.maximum(axis, 0)], flat.shape[1])
    tried = (np.arange(flat.shape[1])[None] < pos[:, None]) & (flat != int(PlanFailure.SKIPPED))
    return np.bitwise_or.reduce(np.where(tried, flat, 0), axis=1).astype(np.int32)


# ------------------------------------------------------------------------------------------------
# The compacted search: Algorithm 1's lazy search driven from the host, round by round
# ------------------------------------------------------------------------------------------------
#
# Under ``vmap`` the kernel's lazy search (``kernel._lazy_search``, a ``while_loop`` per pose) runs
# every pose of a call until the slowest one is done. Here the same search runs one round (the
# next ``ik_chunk`` admissible candidates of every pose still searching) per call, over the
# (pose, candidate) pairs of that round only, packed densely into a batch of one of a few sizes
# (powers of 4, so each compiles once): a pose with a plan, or without candidates left, costs nothing
# from the next round on. Each candidate is the kernel's own Generate + Evaluate
# (``kernel.candidate`` with ``kernel.candidate_key``), so the failure table, the chosen candidate
# and its waypoints are those of ``plan_many`` (tested against the per-pose loop).

BUCKET_GROWTH = 4
"""Batch sizes of the compacted search's calls are ``minimum * 4**k`` (times the device count):
few programs to compile (5 cover 1 to 256 poses), at most 4x padding."""

ACCELERATOR_MIN_BUCKET = 128
"""Smallest batch of a call on an accelerator, whose lanes run in parallel (padding is nearly free
there, and each size is one more program to compile)."""


ONE_LANE_PER_CALL: bool | None = None
"""Whether every (pose, candidate) lane of the compacted search is its own call (one per device,
dispatched together); ``None``: on CPUs only (see ``_Evaluator``). Read when an evaluation starts."""

ALL_ROUNDS_AT_ONCE: bool | None = None
"""Whether a grasp's lazy search evaluates every round of a pose in one call and then forgets the
rounds after its first feasible one (their candidates go back to NOT_EVALUATED, as if never
solved); ``None``: on accelerators only. There a call costs its sequential IK iterations, nearly
whatever its lanes, so one call of all rounds costs about one round; on a CPU every lane costs its
own work, so the search goes round by round. The results are the same either way (tested)."""


def _all_rounds_at_once(platform: str) -> bool:
    return platform != "cpu" if ALL_ROUNDS_AT_ONCE is None else bool(ALL_ROUNDS_AT_ONCE)


ACCELERATOR_MAX_LANES = 32768
"""Largest batch of one call on an accelerator, per device (a bucket size: ``128 * 4**k``); more
lanes go as several calls of this size, dispatched together. It bounds the memory of a call
(the collision check holds every sphere at every substep of every lane)."""


def _bucket(n: int, multiple: int, minimum: int = 1) -> int:
    """The padded batch size for ``n`` lanes over ``multiple`` devices: ``multiple * minimum * 4**k``."""
    per, size = -(-int(n) // multiple), int(minimum)
    while size < per:
        size *= BUCKET_GROWTH
    return multiple * size


@functools.partial(jax.jit, static_argnames=("static",))
def _analytic_many(geom, T_world_obj0, A, p, static):
    """Per pose (B, ...): the halving ladder's angles (B, L, 3) and validity (B, L, 3), every
    candidate's object pose at ``place`` (B, 3L, 4, 4) (the one waypoint the host reads: a tenth of
    the transfer) and analytic flags (B, 3L) (lift range, standing in S), as the kernel's lazy
    search computes them before any IK."""
    _, L, k = static[:3]
    axes = jnp.tile(jnp.arange(3), L)
    place = phase_names(k).index("place")

    def one(T0, a):
        angles, valid = halving_ladder(a, p["eps"], p["halving"], L)
        T_objs, _, lift_ok = jax.vmap(lambda ax, th: object_waypoints(T0, geom, ax, th, p, k))(axes, angles.reshape(-1))
        stands = jax.vmap(lambda T: in_standing_set(T[-1, :3, :3], geom))(T_objs)
        analytic = (jnp.where(lift_ok, 0, int(PlanFailure.LIFT_OUT_OF_RANGE))
                    | jnp.where(stands, 0, int(PlanFailure.NOT_STANDING))).astype(jnp.int32)
        return angles, valid, T_objs[:, place], analytic

    return jax.vmap(one)(T_world_obj0, A)


@functools.partial(jax.jit, static_argnames=("static",))
def _candidates_many(arm, geom, T_world_base, T_world_obj0, level, axis, angle, key, q_start, p, static):
    """Generate + Evaluate of B independent (pose, candidate) pairs -> failure flags (B,) int32."""

    def one(T0, lv, ax, th, k):
        return candidate(arm, geom, T_world_base, T0, ax, th, candidate_key(k, lv, ax), q_start, p, static)[0]

    if T_world_obj0.shape[0] == 1:  # one lane (the CPU's calls): unbatched, so its branches really branch
        return one(T_world_obj0[0], level[0], axis[0], angle[0], key[0])[None]
    return jax.vmap(one)(T_world_obj0, level, axis, angle, key)


class _StageTimes:
    """Wall time per stage of the compacted search (``profile_stages``); each stage ends with the
    results on the host, so its time includes the device work and the round trip."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.lanes: dict[str, int] = {}

    @contextlib.contextmanager
    def stage(self, name: str, lanes: int = 0):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0
            self.calls[name] = self.calls.get(name, 0) + 1
            self.lanes[name] = self.lanes.get(name, 0) + int(lanes)


_PROFILE: list[_StageTimes] = []


@contextlib.contextmanager
def profile_stages() -> Iterator[_StageTimes]:
    """Collect per-stage wall times of :func:`evaluate_poses` inside the block (``scripts/bench_evaluate.py
    --stages``): ``.seconds``, ``.calls`` and ``.lanes`` (padded lanes computed) per stage name."""
    t = _StageTimes()
    _PROFILE.append(t)
    try:
        yield t
    finally:
        _PROFILE.remove(t)


@contextlib.contextmanager
def _stage(name: str, lanes: int = 0):
    if not _PROFILE:
        yield
        return
    with _PROFILE[-1].stage(name, lanes):
        yield


def _compact_search(arm, geom, inputs, keys, rows: np.ndarray, put, n_dev: int,
                    lanes_per_call: int | None, all_rounds: bool = False, roll=None) -> dict[str, np.ndarray]:
    """Algorithm 1 with one grasp for the poses ``rows`` of ``inputs`` (stop at the first feasible
    candidate), round by round over dense buckets (``lanes_per_call`` None: one call per round
    padded to a bucket size (:func:`_bucket`); an int: calls of that many lanes, dispatched
    together; ``all_rounds``: every round of a pose in the first call, the rounds after its first
    feasible one then forgotten, :data:`ALL_ROUNDS_AT_ONCE`).

    With ``roll`` (Evaluate by physics: ``roll(keys, level, axis, T_place)`` gives the pass rates
    (m,) of the placements (m, 4, 4) of candidates (level, axis) (m,) of poses with IK keys (m,)) a
    candidate is chosen when it is feasible and passes: a pose's feasible candidates are rolled
    out in trial order, ``PhysicsEvaluate.candidates_per_call`` per pose and call of ``roll``,
    until one passes (those that do not get :attr:`PlanFailure.UNSTABLE`), as the cascade does
    (``planning.physics.physics_evaluate``).

    Returns, for those poses, what ``plan_many`` and ``chosen_candidates`` give: found, level,
    axis, angle, T_final (chosen ``place`` pose), failure (R, L, 3)."""
    config, T0, A, T_wb, q0, p = inputs
    # Neither the analytic pass nor Generate + Evaluate of a candidate reads the search's stop rule,
    # the one static setting physics changes: the analytic Evaluate's programs serve both.
    static = dataclasses.replace(config, physics=None).static()
    axis_order, L, chunk = static[0], static[1], static[5]
    R, N = len(rows), 3 * L
    min_bucket = 1 if lanes_per_call is not None else ACCELERATOR_MIN_BUCKET
    B = _bucket(R, n_dev, min_bucket)
    pad_rows = np.concatenate([rows, np.full(B - R, rows[-1])])
    with _stage("analytic", B):
        angles, valid, T_place, analytic = jax.device_get(
            _analytic_many(geom, put(T0[pad_rows]), put(jnp.asarray(A[pad_rows], T0.dtype)), p, static=static))
    angles, valid, T_place, analytic = angles[:R], valid[:R].reshape(R, N), T_place[:R], analytic[:R]
    trial = np.asarray([lv * 3 + a for lv in range(L) for a in axis_order], np.int64)
    admissible = (valid & (analytic == 0))[:, trial]  # (R, N) in trial order
    n_adm = admissible.sum(axis=1)
    # adm[r, j]: flat index of pose r's j-th admissible candidate in trial order (-1 past the last)
    order = np.argsort(~admissible, axis=1, kind="stable")
    adm = np.where(np.arange(N)[None] < n_adm[:, None], trial[order], -1)
    failure = np.where(analytic == 0, int(PlanFailure.NOT_EVALUATED), analytic).astype(np.int32)
    keys_rows = keys[jnp.asarray(rows)]
    T0_host = np.asarray(T0)
    searching = n_adm > 0
    rounds = -(-N // chunk) if all_rounds else 1  # rounds per call
    c = 0
    while searching.any():
        sel = np.flatnonzero(searching)
        slots = c * chunk + np.arange(min(rounds * chunk, N - c * chunk))
        live = slots[None, :] < n_adm[sel, None]  # (S, slots)
        pose_of = np.repeat(sel, len(slots))[live.reshape(-1)]
        cand = adm[sel][:, slots][live]
        round_of = np.broadcast_to(slots // chunk, live.shape)[live]
        n = len(pose_of)
        if lanes_per_call is None:  # calls of at most the largest size, the last one a bucket
            cap = ACCELERATOR_MAX_LANES * n_dev
            full, rest = divmod(n, cap)
            sizes = [cap] * full + ([_bucket(rest, n_dev, min_bucket)] if rest else [])
        else:
            sizes = [lanes_per_call] * -(-n // lanes_per_call)
        Bp, starts = sum(sizes), np.cumsum([0] + sizes[:-1])
        pose_p = np.concatenate([pose_of, np.full(Bp - n, pose_of[-1])])
        cand_p = np.concatenate([cand, np.full(Bp - n, cand[-1])])
        lv, ax = (cand_p // 3).astype(np.int32), (cand_p % 3).astype(np.int32)
        th = angles.reshape(R, N)[pose_p, cand_p]
        T_p, keys_p = T0_host[rows[pose_p]], keys_rows[jnp.asarray(pose_p)]
        with _stage("ik_rounds", Bp):
            # Every call is dispatched before the first result is read (asynchronous dispatch).
            parts = [_candidates_many(arm, geom, T_wb, put(T_p[s:s + m]), put(lv[s:s + m]), put(ax[s:s + m]),
                                      put(th[s:s + m]), put(keys_p[s:s + m]), q0, p, static=static)
                     for s, m in zip(starts, sizes)]
            f = np.concatenate(jax.device_get(parts))[:n].copy()
        if roll is not None:
            _roll_in_order(roll, f, pose_of, cand, T_place, keys_rows, config.physics)
        failure[pose_of, cand] = f
        # Each pose's first round with a feasible candidate; the lazy search never solves later ones.
        hit_round = np.full(R, np.iinfo(np.int64).max)
        feasible_lane = f == 0
        np.minimum.at(hit_round, pose_of[feasible_lane], round_of[feasible_lane])
        late = round_of > hit_round[pose_of]
        failure[pose_of[late], cand[late]] = int(PlanFailure.NOT_EVALUATED)
        hit = hit_round < np.iinfo(np.int64).max
        c += rounds
        searching &= ~hit & (c * chunk < n_adm)
    failure = np.where(valid, failure, int(PlanFailure.SKIPPED)).astype(np.int32)
    feasible = (failure == 0).reshape(R, L, 3)[:, :, list(axis_order)].reshape(R, N)
    found = feasible.any(axis=1)
    first = np.argmax(feasible, axis=1)
    level = np.where(found, first // len(axis_order), -1).astype(np.int32)
    axis = np.where(found, np.asarray(axis_order)[first % len(axis_order)], -1).astype(np.int32)
    flat = np.maximum(level, 0) * 3 + np.maximum(axis, 0)
    idx = np.arange(R)
    T_final = np.where(found[:, None, None], T_place[idx, flat], np.asarray(T0)[rows])
    return {"found": found, "level": level, "axis": axis,
            "angle": np.where(found, angles.reshape(R, N)[idx, flat], 0.0), "T_final": T_final,
            "failure": failure.reshape(R, L, 3)}


def _roll_in_order(roll, f: np.ndarray, pose_of: np.ndarray, cand: np.ndarray, T_place: np.ndarray, keys_rows,
                   physics) -> None:
    """Physics for one call's lanes (in trial order per pose), through
    ``planning.physics.roll_in_trial_order`` with ``physics`` (:class:`PhysicsEvaluate`)'s
    candidates per call; ``keys_rows`` (R,): the poses' IK keys. ORs UNSTABLE into the failure
    flags ``f`` (n,) of those that fail."""
    def roll_lanes(lanes):
        r, c = pose_of[lanes], cand[lanes]
        with _stage("physics", len(lanes)):  # one call per wave: calls and placements rolled out
            return roll(keys_rows[jnp.asarray(r)], (c // 3).astype(np.int32), (c % 3).astype(np.int32),
                        T_place[r, c])

    _, failed = roll_in_trial_order(roll_lanes, f == 0, pose_of, physics.threshold, physics.candidates_per_call)
    f[failed] |= int(PlanFailure.UNSTABLE)


class _Evaluator:
    """Validated inputs and the device layout of one evaluation; runs chunks."""

    def __init__(self, arm, spec, T_world_obj, config, key, error_model, max_steps, chunk_size, T_world_base,
                 q_start, devices, stability):
        if not isinstance(arm, Arm):
            raise ValueError(f"arm must be a jaxreorient.kinematics.Arm, got {type(arm).__name__}")
        if not isinstance(spec, ObjectSpec):
            raise ValueError(f"spec must be an ObjectSpec, got {type(spec).__name__}")
        config = PlannerConfig() if config is None else config
        if not isinstance(config, PlannerConfig):
            raise ValueError(f"config must be a PlannerConfig, got {type(config).__name__}")
        T = np.asarray(T_world_obj, np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] < 1:
            raise ValueError(f"T_world_obj must have shape (P, 4, 4) with P >= 1, got {T.shape}")
        check_rigid(T, "T_world_obj", batch=True)
        if not (isinstance(key, jax.Array) and ((jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and key.shape == ())
                                                or (key.dtype == jnp.uint32 and key.shape == (2,)))):
            raise ValueError(f"key must be one jax.random key, got {key!r}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        if error_model is not None and not isinstance(error_model, ErrorModel):
            raise ValueError(f"error_model must be an ErrorModel or None, got {type(error_model).__name__}")
        if stability is not None and not isinstance(stability, StabilityCheck):
            raise ValueError(f"stability must be a StabilityCheck or None, got {type(stability).__name__}")
        devices = list(jax.local_devices() if devices is None else devices)
        if not devices:
            raise ValueError("devices is empty")
        n_dev = len(devices)
        if chunk_size is None:
            chunk_size = default_chunk_size(devices)
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
            raise ValueError(f"chunk_size must be an integer >= 1, got {chunk_size!r}")
        if chunk_size % n_dev:
            raise ValueError(f"chunk_size {chunk_size} must be a multiple of the {n_dev} devices the poses are "
                             f"sharded over")
        self.arm, self.spec, self.config, self.key = arm, spec, config, key
        self.T_world_obj, self.P = T, T.shape[0]
        self.error_model = None if error_model is None or error_model.is_zero else error_model
        self.max_steps, self.chunk_size = int(max_steps), int(chunk_size)
        self.T_world_base, self.q_start, self.stability = T_world_base, q_start, stability
        self.R_nominal = spec.T_world_obj_nominal[:3, :3]
        self.corners_obj = spec.bbox_corners_obj()
        # One device: plain (uncommitted) arrays on it, i.e. exactly the program plan_reorientation_batch
        # compiles (and shares the compilation cache with); several: the pose axis split over a mesh.
        self.devices = devices
        self.mesh = Mesh(np.array(devices), ("poses",))
        self.sharding = NamedSharding(self.mesh, PartitionSpec("poses")) if n_dev > 1 else None
        # The compacted search serves Algorithm 1 with the discrete grasps, by either Evaluate
        # (physics rolls out a pose's feasible candidates in trial order until one passes); the
        # continuous grasp search and a full table (ik_chunk 0) go through the cascade as one batch.
        self.compact = config.grasp_search is None and int(config.ik_chunk) > 0
        # A CPU runs the lanes of a vmapped call one after the other, and every lane of a while_loop
        # (the IK's iterations) as long as the slowest: there one candidate per device and call costs
        # each its own iterations (measured in docs/benchmarks.md); accelerators take all of a pose's
        # rounds in one call (ALL_ROUNDS_AT_ONCE).
        one_lane = devices[0].platform == "cpu" if ONE_LANE_PER_CALL is None else ONE_LANE_PER_CALL
        self.lanes_per_call = n_dev if one_lane else None
        # Checks T_world_base and q_start once, before anything compiles.
        self._delta(T[:1])

    def _delta(self, T_seen: np.ndarray) -> np.ndarray:
        """(P, 3) roll, pitch, yaw from the seen poses (P, 4, 4) to the nominal, radians."""
        return prepare_inputs(self.arm, self.spec, T_seen, None, self.T_world_base, self.q_start, self.config).A

    @property
    def num_chunks(self) -> int:
        return num_chunks(self.P, self.chunk_size)

    def _put(self, x):
        return x if self.sharding is None else jax.device_put(x, self.sharding)

    def _plan(self, T_seen: np.ndarray, pose_ids: np.ndarray, step: int, active: np.ndarray) -> dict[str, np.ndarray]:
        """Algorithm 1 for a chunk (C, 4, 4) of seen poses, grasp by grasp as
        :func:`~jaxreorient.planning.plan_reorientation_batch`: G_f first, then the alternatives
        around the handle for the poses still without a plan (stopping once every active one has one)."""
        # Full float32 matmuls: GPUs otherwise may use TF32 (about 1e-3 relative, millimetres of FK error).
        with jax.default_matmul_precision("highest"):
            if self.sharding is None:
                with jax.default_device(self.devices[0]):
                    return self._plan_on_devices(T_seen, pose_ids, step, active)
            return self._plan_on_devices(T_seen, pose_ids, step, active)

    def _plan_on_devices(self, T_seen, pose_ids, step, active) -> dict[str, np.ndarray]:
        with _stage("inputs"):
            inputs = prepare_inputs(self.arm, self.spec, T_seen, None, self.T_world_base, self.q_start, self.config)
            keys = _step_keys(self.key, jnp.int32(step), jnp.asarray(pose_ids, jnp.int32))
        if self.compact:
            return self._compact_cascade(inputs, keys, active)
        res = run_cascade(self.arm, self.spec, inputs, keys, active=active, put=self._put)
        return {"found": res.found, "level": res.level, "axis": res.axis, "angle": np.asarray(res.angle, np.float64),
                "T_final": _rigid_np(res.T_world_obj_final), "grasp_index": res.grasp_index,
                "A": np.asarray(res.A, np.float64), "failure": np.asarray(res.table_gf.failure, np.int32)}

    def _compact_cascade(self, inputs, keys, active) -> dict[str, np.ndarray]:
        """:func:`~jaxreorient.planning.cascade.run_cascade`'s discrete grasps (G_f, then each
        alternative for the poses still without a plan) over the active poses only, each grasp by
        :func:`_compact_search`; the same results for the active poses."""
        C, L = len(active), self.config.levels
        T0 = np.asarray(inputs.T_world_obj)
        out = {"found": np.zeros(C, bool), "level": np.full(C, -1, np.int32), "axis": np.full(C, -1, np.int32),
               "angle": np.zeros(C), "T_final": _rigid_np(T0), "grasp_index": np.full(C, -1, np.int32),
               "A": np.asarray(inputs.A, np.float64), "failure": np.full((C, L, 3), int(PlanFailure.SKIPPED), np.int32)}
        geom = ObjectGeometry.from_spec(self.spec, T0.dtype)
        for g, T_obj_grasp in enumerate(self.config.grasps(self.spec)):
            rows = np.flatnonzero(active & ~out["found"])
            if rows.size == 0:
                break
            geom_g = dataclasses.replace(geom, T_obj_grasp=jnp.asarray(T_obj_grasp, T0.dtype))
            roll = self._roller(g, T_obj_grasp) if self.config.uses_physics else None
            res = _compact_search(self.arm, geom_g, inputs, keys, rows, self._put, len(self.devices),
                                  self.lanes_per_call, _all_rounds_at_once(self.devices[0].platform), roll)
            hit = rows[res["found"]]
            for name in ("level", "axis", "angle"):
                out[name][hit] = res[name][res["found"]]
            out["T_final"][hit] = _rigid_np(res["T_final"][res["found"]])
            out["found"][hit], out["grasp_index"][hit] = True, g
            if g == 0:
                out["failure"][rows] = res["failure"]
        return out

    def _roller(self, grasp: int, T_obj_grasp: np.ndarray):
        """Physics Evaluate of one grasp's candidates for :func:`_compact_search`: each candidate's
        release samples from its own key (``planning.physics.candidate_keys``), as the cascade draws them."""

        def roll(pose_keys, level, axis, T_place):
            return score_candidates(self.config, self.spec, pose_keys, grasp, level, axis, T_place, T_obj_grasp)

        return roll

    def _observe(self, T_true: np.ndarray, pose_ids: np.ndarray, step: int) -> np.ndarray:
        if self.error_model is None:
            return T_true
        return self.error_model.observe(T_true, self.key, pose_ids, step)

    def _carry(self, T_true: np.ndarray, T_seen: np.ndarray, T_pred: np.ndarray) -> np.ndarray:
        """The true pose after a plan made for the seen pose: the hand moves the true object by the
        world motion planned for the seen one and releases it at the planned height."""
        if self.error_model is None:
            return T_pred  # seen == true: the prediction is the outcome
        T_next = _rigid_np(T_pred @ np.linalg.inv(T_seen) @ T_true)
        T_next[:, 2, 3] += _lowest_z(T_pred, self.corners_obj) - _lowest_z(T_next, self.corners_obj)
        return T_next

    def run_chunk(self, index: int) -> PoseEvaluation:
        """Poses ``[index * C, min((index + 1) * C, P))``, computed on a padded chunk of C."""
        if not 0 <= index < self.num_chunks:
            raise ValueError(f"chunk {index} out of range 0..{self.num_chunks - 1}")
        C, L = self.chunk_size, self.config.levels
        lo, hi = index * C, min((index + 1) * C, self.P)
        n = hi - lo
        pose_ids = np.arange(lo, lo + C, dtype=np.int64)
        T_true = self.T_world_obj[np.minimum(pose_ids, hi - 1)].copy()  # padding: copies of the last pose
        active = np.arange(C) < n  # padded rows never keep the loop running
        eps = float(self.config.search.eps_rad)
        steps = np.zeros(C, np.int32)
        outcome = np.full(C, int(Outcome.STEP_LIMIT), np.int8)
        first = {"found": np.zeros(C, bool), "level": np.full(C, -1, np.int32), "axis": np.full(C, -1, np.int32),
                 "grasp_index": np.full(C, -1, np.int32),
                 "angle": np.zeros(C), "failure_table": np.full((C, L, 3), int(PlanFailure.SKIPPED), np.int32),
                 "T_final": T_true.copy()}
        A0 = None
        for step in range(self.max_steps + 1):
            T_seen = self._observe(T_true, pose_ids, step)
            reached = active & (_geodesic_np(T_seen[:, :3, :3], self.R_nominal) < eps)
            outcome[reached] = int(Outcome.REACHED)
            active &= ~reached
            if step == self.max_steps or not active.any():
                if step == 0:
                    A0 = np.asarray(self._delta(T_seen), np.float64)
                break
            out = self._plan(T_seen, pose_ids, step, active)
            if step == 0:  # the first step's plan is reported for the poses that needed one
                A0 = out["A"]
                first["found"] = active & out["found"]
                for k in ("level", "axis", "grasp_index"):
                    first[k] = np.where(first["found"], out[k], -1).astype(np.int32)
                first["angle"] = np.where(first["found"], out["angle"], 0.0)
                first["failure_table"] = np.where(active[:, None, None], out["failure"], int(PlanFailure.SKIPPED))
                first["T_final"] = np.where(first["found"][:, None, None], out["T_final"], T_true)
            moved = active & out["found"]
            stuck = active & ~out["found"]
            outcome[stuck] = int(Outcome.NO_PLAN)
            active &= ~stuck
            T_true = np.where(moved[:, None, None], self._carry(T_true, T_seen, out["T_final"]), T_true)
            steps += moved
        final_err = _geodesic_np(T_true[:, :3, :3], self.R_nominal)
        stable = np.full(C, -1.0)
        if self.stability is not None and first["found"][:n].any():
            idx = np.flatnonzero(first["found"][:n])
            stable[idx] = _score_placements(self.stability, self.spec, first["T_final"][idx], self.key, pose_ids[idx])
        res = PoseEvaluation(
            pose_id=pose_ids, found=first["found"], axis=first["axis"], angle_rad=first["angle"], level=first["level"],
            grasp_index=first["grasp_index"],
            A_rad=A0, failure=_first_failures(first["failure_table"], first["found"] & (first["grasp_index"] == 0),
                                              first["level"], first["axis"], self.config.search.axis_order),
            failure_table=first["failure_table"], steps=steps, outcome=outcome, success=final_err < eps,
            final_err_rad=final_err, T_world_obj_final=T_true, stable_fraction=stable,
        )
        return res._slice(slice(0, n))


def evaluate_chunks(
    arm: Arm,
    spec: ObjectSpec,
    T_world_obj: np.ndarray,
    config: PlannerConfig | None,
    key: jax.Array,
    *,
    chunks: Iterable[int] | None = None,
    error_model: ErrorModel | None = None,
    max_steps: int = 6,
    chunk_size: int | None = None,
    T_world_base: np.ndarray | None = None,
    q_start: np.ndarray | None = None,
    devices: Sequence[jax.Device] | None = None,
    stability: StabilityCheck | None = None,
) -> Iterator[tuple[int, PoseEvaluation]]:
    """Like :func:`evaluate_poses`, chunk by chunk: yields ``(chunk index, evaluation of poses
    [index * chunk_size, (index + 1) * chunk_size))`` for ``chunks`` (default: all, in order) on
    this process alone, so that a caller can store each chunk as it finishes (resumable sweeps).
    Inputs are validated before the first chunk runs."""
    ev = _Evaluator(arm, spec, T_world_obj, config, key, error_model, max_steps, chunk_size, T_world_base, q_start,
                    devices, stability)
    todo = list(range(ev.num_chunks) if chunks is None else chunks)
    for c in todo:
        if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or not 0 <= c < ev.num_chunks:
            raise ValueError(f"chunk index {c!r} out of range 0..{ev.num_chunks - 1}")

    def run() -> Iterator[tuple[int, PoseEvaluation]]:
        for c in todo:
            yield int(c), ev.run_chunk(int(c))

    return run()


def evaluate_poses(
    arm: Arm,
    spec: ObjectSpec,
    T_world_obj: np.ndarray,
    config: PlannerConfig | None,
    key: jax.Array,
    *,
    error_model: ErrorModel | None = None,
    max_steps: int = 6,
    chunk_size: int | None = None,
    T_world_base: np.ndarray | None = None,
    q_start: np.ndarray | None = None,
    devices: Sequence[jax.Device] | None = None,
    stability: StabilityCheck | None = None,
    progress: bool = False,
) -> PoseEvaluation:
    """Algorithm 1 iterated to the nominal pose for P object poses, in chunks sharded over devices.

    Args:
      arm: the arm's kinematics.
      spec: the object.
      T_world_obj: (P, 4, 4) start poses resting on the table (world frame, metres).
      config: planner settings (``PlannerConfig()`` when None); eps and halving are traced, and a
        fixed ``static_levels`` (:func:`sweep_config`) keeps a sweep on one compiled program.
      key: ``jax.random`` key; results depend only on it (not on chunking, devices or processes).
      error_model: optional :class:`ErrorModel` perturbing the pose the planner sees each step.
      max_steps: most re-grasps per pose (>= 1).
      chunk_size: poses per chunk (done poses leave it between rounds), a multiple of the number
        of devices (default :func:`default_chunk_size`).
      T_world_base: (4, 4) arm base in the world (identity when None).
      q_start: (n,) joint configuration every first IK is warm-started from.
      devices: devices the pose axis is sharded over (default: all local devices).
      stability: optional :class:`StabilityCheck` scoring the first plan's placement by physics.
      progress: show a tqdm progress bar over chunks.

    Returns:
      :class:`PoseEvaluation` of all P poses (on every process when ``jax.process_count() > 1``:
      each process computes its round-robin share of the chunks, then all are gathered).

    Raises:
      ValueError: bad shapes, NaN/inf or non-rigid poses, ``chunk_size`` < 1 or not a multiple of
        the device count, ``max_steps`` < 1, a bad key or config.
    """
    ev = _Evaluator(arm, spec, T_world_obj, config, key, error_model, max_steps, chunk_size, T_world_base, q_start,
                    devices, stability)
    mine = process_chunks(ev.num_chunks)
    from tqdm.auto import tqdm

    parts = {}
    with tqdm(total=len(mine), desc=f"evaluate {spec.name}", unit="chunk", disable=not progress) as bar:
        for c in mine:
            parts[c] = ev.run_chunk(c)
            bar.update(1)
    if jax.process_count() > 1:
        parts = _gather_chunks(parts, ev)
    return PoseEvaluation.concatenate([parts[c] for c in range(ev.num_chunks)])


def _gather_chunks(parts: dict[int, PoseEvaluation], ev: _Evaluator) -> dict[int, PoseEvaluation]:
    """Every process's chunks on every process (``multihost_utils.process_allgather``)."""
    from jax.experimental import multihost_utils

    C, per_process = ev.chunk_size, math.ceil(ev.num_chunks / jax.process_count())
    template = next(iter(parts.values())) if parts else ev.run_chunk(0)  # only its dtypes and shapes are used
    ids = np.full(per_process, -1, np.int64)
    for j, c in enumerate(sorted(parts)):
        ids[j] = c
    # As raw bytes: JAX without x64 would turn float64/int64 into float32/int32 on the way.
    layout = {name: (x.dtype, x.shape[1:]) for name, x in template.arrays().items()}
    payload = {"ids": ids.view(np.uint8)}
    for name, (dtype, shape) in layout.items():
        buf = np.zeros((per_process, C, *shape), dtype)
        for j, c in enumerate(sorted(parts)):
            v = getattr(parts[c], name)
            buf[j, : len(v)] = v
        payload[name] = buf.reshape(per_process, -1).view(np.uint8)
    gathered = jax.tree.map(np.asarray, multihost_utils.process_allgather(payload))  # leading axis: process
    out: dict[int, PoseEvaluation] = {}
    for proc in range(gathered["ids"].shape[0]):
        proc_ids = np.ascontiguousarray(gathered["ids"][proc]).view(np.int64)
        fields = {name: np.ascontiguousarray(gathered[name][proc]).view(dtype).reshape(per_process, C, *shape)
                  for name, (dtype, shape) in layout.items()}
        for j, c in enumerate(proc_ids):
            if c < 0:
                continue
            n = min(C, ev.P - int(c) * C)
            out[int(c)] = PoseEvaluation.from_arrays({name: v[j, :n] for name, v in fields.items()})
    return out

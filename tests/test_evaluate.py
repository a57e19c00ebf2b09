"""Batch evaluation: against a per-pose sequential loop over plan_reorientation, invariant to the
chunk size and to the number of devices, one compiled program for a whole eps/halving sweep,
the pose-error model, the physics check, bad input.

Compiles dominate: every evaluation here uses chunks of 8 poses and the default planner
config (so they share one program with each other, with test_planning's batch of 8, with the
sweep tests and the notebooks); the 4-device runs (chunks of 8 and of 4) compile their own
programs in a subprocess that starts with this module, so that its compiles overlap the ones here.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from jaxreorient import planning
from jaxreorient.algorithm1 import SearchConfig
from jaxreorient.evaluation import (
    ErrorModel,
    Outcome,
    StabilityCheck,
    evaluate_chunks,
    evaluate_poses,
    levels_covering,
    pose_key,
    sweep_config,
)
from jaxreorient.geometry import geodesic_angle
from jaxreorient.planning import PlanFailure, PlannerConfig, plan_reorientation
from sim.arm import PANDA_HOME, default_arm
from sim.objects import make_object, pose_from_nominal

# Upright yaw offsets (one and more steps), arbitrary ones, already nominal, just beyond eps, and
# one out of the arm's reach (no plan with any grasp). 7 poses: chunks of 8 and of 4 are padded.
RPYS_DEG = [(0, 0, 60), (0, 0, 170), (0, 90, 30), (90, 0, -40), (0, 0, 2), (0, 0, 7), (0, 0, 60)]
FAR_XY = (1.35, 0.0)
CHUNK = 8
MAX_STEPS = 4
SEED = 7

_FOUR_DEVICES = textwrap.dedent(
    """
    import os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    import jax
    jax.config.update("jax_enable_x64", sys.argv[5] == "1")  # the parent's precision
    from jaxreorient import enable_compilation_cache
    enable_compilation_cache()
    import numpy as np
    from jaxreorient.evaluation import evaluate_poses
    from sim.arm import PANDA_HOME, default_arm
    from sim.objects import make_object
    assert jax.local_device_count() == 4, jax.devices()
    T = np.load(sys.argv[1])
    for chunk in (8, 4):
        res = evaluate_poses(default_arm(), make_object("drill").spec, T, None, jax.random.key(int(sys.argv[3])),
                             chunk_size=chunk, max_steps=int(sys.argv[4]), q_start=PANDA_HOME)
        np.savez(sys.argv[2] + f"-chunk{chunk}.npz", **res.arrays())
    """
)


_FOUR_DEVICE_TESTS = ("test_chunking_does_not_change_results", "test_four_devices_equal_one_device")


class _Subprocess:
    """The 4-device evaluation running beside this module's tests; ``results()`` waits for it."""

    def __init__(self, proc: subprocess.Popen, folder):
        self.proc, self.folder, self._results = proc, folder, None

    def results(self) -> dict[int, dict[str, np.ndarray]]:
        """Chunk size (8, 4) -> that run's result arrays (poses sharded over 4 devices)."""
        if self._results is None:
            log, _ = self.proc.communicate(timeout=600)
            assert self.proc.returncode == 0, log[-3000:]
            self._results = {}
            for chunk in (8, 4):
                with np.load(self.folder / f"out-chunk{chunk}.npz", allow_pickle=False) as z:
                    self._results[chunk] = {k: z[k] for k in z.files}
        return self._results


@pytest.fixture(scope="module")
def arm():
    return default_arm()


@pytest.fixture(scope="module")
def spec():
    return make_object("drill").spec


@pytest.fixture(scope="module")
def poses(spec):
    xy = [None] * (len(RPYS_DEG) - 1) + [FAR_XY]
    return np.stack([pose_from_nominal(spec, rpy, xy=p) for rpy, p in zip(RPYS_DEG, xy)])


def _no_alternative_grasps() -> PlannerConfig:
    """G_f only: one planner call per step where a test does not need the alternatives (same program)."""
    return dataclasses.replace(PlannerConfig(), alternative_grasps_deg=())


@pytest.fixture(scope="module")
def four_device_run(request, tmp_path_factory, poses):
    """Starts the 4-device evaluation in a subprocess at once (if its test is selected); its test waits."""
    if not any(item.name in _FOUR_DEVICE_TESTS for item in request.session.items):
        yield None
        return
    d = tmp_path_factory.mktemp("four_devices")
    np.save(d / "poses.npy", poses)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, "-c", _FOUR_DEVICES, str(d / "poses.npy"), str(d / "out"), str(SEED),
                             str(MAX_STEPS), "1" if jax.config.jax_enable_x64 else "0"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield _Subprocess(proc, d)
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def result(arm, spec, poses, four_device_run):
    return evaluate_poses(arm, spec, poses, None, jax.random.key(SEED), chunk_size=CHUNK, max_steps=MAX_STEPS,
                          q_start=PANDA_HOME)


def _sequential(arm, spec, T0, pose_id, key, config, max_steps):
    """The loop evaluate_poses vectorises, one pose and one plan_reorientation call at a time."""
    eps = config.search.eps_rad
    R_nom = spec.T_world_obj_nominal[:3, :3]
    T, steps, outcome, first = T0, 0, Outcome.STEP_LIMIT, None
    for step in range(max_steps + 1):
        if float(geodesic_angle(T[:3, :3], R_nom)) < eps:
            outcome = Outcome.REACHED
            break
        if step == max_steps:
            break
        res = plan_reorientation(arm, spec, T, pose_key(key, pose_id, step), config, q_start=PANDA_HOME)
        if step == 0:
            first = res
        if res.plan is None:
            outcome = Outcome.NO_PLAN
            break
        T, steps = res.plan.T_world_obj_final, steps + 1
    return first, steps, outcome, T


def _visited_failures(table_failure, plan, axis_order):
    """OR of the flags of the candidates the sequential loop tries before its choice (all if none)."""
    flags = 0
    for level in range(table_failure.shape[0]):
        for axis in axis_order:
            if plan is not None and (level, axis) == (plan.level, plan.axis):
                return flags
            code = int(table_failure[level, axis])
            if code != int(PlanFailure.SKIPPED):
                flags |= code
    return flags


def test_matches_the_sequential_loop(arm, spec, poses, result):
    config = PlannerConfig()
    key = jax.random.key(SEED)
    assert len(result) == len(poses) and np.array_equal(result.pose_id, np.arange(len(poses)))
    for i, T0 in enumerate(poses):
        first, steps, outcome, T_final = _sequential(arm, spec, T0, i, key, config, MAX_STEPS)
        msg = f"pose {i} rpy {RPYS_DEG[i]}"
        assert result.steps[i] == steps and result.outcome[i] == outcome, msg
        assert result.success[i] == (outcome == Outcome.REACHED), msg
        np.testing.assert_allclose(result.T_world_obj_final[i], T_final, atol=1e-9, err_msg=msg)
        if first is None:  # already within eps: nothing planned
            assert not result.found[i] and result.axis[i] == -1 and result.failure[i] == 0, msg
            assert np.all(result.failure_table[i] == int(PlanFailure.SKIPPED)), msg
            continue
        plan = first.plan
        assert result.found[i] == (plan is not None), msg
        if plan is not None:
            assert (result.axis[i], result.level[i], result.grasp_index[i]) == (plan.axis, plan.level, plan.grasp_index), msg
            np.testing.assert_allclose(result.angle_rad[i], plan.angle, atol=1e-9, err_msg=msg)
        np.testing.assert_array_equal(result.failure_table[i], first.table.failure, err_msg=msg)  # G_f's table
        np.testing.assert_allclose(result.A_rad[i], first.A, atol=1e-12, err_msg=msg)
        plan_gf = plan if plan is not None and plan.grasp_index == 0 else None
        assert result.failure[i] == _visited_failures(first.table.failure, plan_gf, config.search.axis_order), msg
    # The poses exercise every path: several re-grasps, no plan, already nominal, reasons given.
    assert result.steps.max() >= 2
    assert (result.outcome == Outcome.NO_PLAN).any() and (result.outcome == Outcome.REACHED).any()
    assert result.success[4] and result.steps[4] == 0 and not result.found[6]
    assert all(r == "|".join(planning.failure_names(int(c))) for r, c in zip(result.reasons(), result.failure))
    assert any(result.reasons()) and np.all(np.isfinite(result.final_err_rad))


def test_a_sweep_over_eps_and_halving_compiles_once(arm, spec, poses, result):
    from jaxreorient.algorithm1 import num_levels

    eps = np.deg2rad([5.0, 10.0])
    halving = [0.5, 0.55]
    levels = levels_covering(eps, halving)
    assert levels == PlannerConfig().levels  # chosen so that the sweep shares the default program
    # Without a common static level count, settings would need programs of different sizes.
    assert PlannerConfig(search=SearchConfig(eps_rad=np.deg2rad(1.0), halving=0.75, max_levels=24)).levels != levels
    T = poses[[5, 6]]  # 7 deg from nominal; out of reach at 60 deg
    before = planning.kernel.plan_many._cache_size()
    for e in eps:
        for h in halving:
            cfg = sweep_config(_no_alternative_grasps(), e, h, levels)
            assert cfg.levels == levels and cfg.search.eps_rad == e and cfg.search.halving == h
            res = evaluate_poses(arm, spec, T, cfg, jax.random.key(SEED), chunk_size=CHUNK, max_steps=1,
                                 q_start=PANDA_HOME)
            # The traced eps is the one used: 7 deg from nominal takes one re-grasp under eps 5, none under 10.
            assert res.found[0] == (e < np.deg2rad(7.0)) and res.steps[0] == int(e < np.deg2rad(7.0)) and res.success[0]
            # The traced eps and halving set how many levels the loop visits before it gives up.
            visited = np.any(res.failure_table[1] != int(PlanFailure.SKIPPED), axis=1).sum()
            assert visited == num_levels(np.max(np.abs(res.A_rad[1])), e, h) and not res.found[1]
    assert planning.kernel.plan_many._cache_size() == before, "a traced eps/halving setting recompiled the planner"
    with pytest.raises(ValueError, match="static_levels must be an integer >= 8"):
        PlannerConfig(search=SearchConfig(halving=0.6), static_levels=6)


def test_error_model_fit_and_draws():
    rng = np.random.default_rng(0)
    e = rng.normal(0.0, [1.0, 2.0, 4.0], size=(20000, 3))
    fit = ErrorModel.from_errors(e)
    np.testing.assert_allclose(fit.rot_std_deg, [1.0, 2.0, 4.0], rtol=0.03)
    assert ErrorModel.from_errors(np.abs(e)) == fit  # signed or absolute errors: the same RMS
    # Draws: only yaw, with the given spread, independent per pose, repeatable per key.
    model = ErrorModel(rot_std_deg=(0.0, 0.0, 3.0), trans_std_mm=2.0)
    T = np.repeat(np.eye(4)[None], 4000, axis=0)
    ids = np.arange(4000)
    seen = model.observe(T, jax.random.key(1), ids, step=0)
    yaw = np.degrees(np.arctan2(seen[:, 1, 0], seen[:, 0, 0]))
    np.testing.assert_allclose(np.std(yaw), 3.0, rtol=0.06)
    np.testing.assert_allclose(seen[:, 2, :3], np.tile([0.0, 0.0, 1.0], (4000, 1)), atol=1e-12)
    np.testing.assert_allclose(np.std(seen[:, :3, 3], axis=0), 2e-3, rtol=0.06)
    np.testing.assert_array_equal(model.observe(T, jax.random.key(1), ids, 0), seen)
    assert not np.any(np.all(model.observe(T, jax.random.key(1), ids, 1) == seen, axis=(1, 2)))  # a new draw per step
    for bad in [dict(rot_std_deg=(-1, 0, 0)), dict(trans_std_mm=(np.nan, 0, 0)), dict(rot_std_deg=(1, 2))]:
        with pytest.raises(ValueError, match="ErrorModel"):
            ErrorModel(**bad)
    with pytest.raises(ValueError, match="errors_deg"):
        ErrorModel.from_errors(np.zeros((3, 2)))


def test_error_model_from_json(tmp_path):
    (tmp_path / "e.json").write_text(json.dumps({"errors_deg": [[1, -2, 3], [-1, 2, -3]]}))
    assert ErrorModel.from_json(tmp_path / "e.json").rot_std_deg == (1.0, 2.0, 3.0)
    # Half-normal fit of mean absolute errors: E|e| = std * sqrt(2 / pi).
    rng = np.random.default_rng(1)
    e = rng.normal(0.0, [1.0, 2.0, 4.0], size=(20000, 3))
    fit = ErrorModel.from_mean_abs_errors(np.abs(e).mean(axis=0, keepdims=True))
    np.testing.assert_allclose(fit.rot_std_deg, [1.0, 2.0, 4.0], rtol=0.03)
    np.testing.assert_allclose(ErrorModel.from_mean_abs_errors([[2.0, 2.0, 2.0], [4.0, 2.0, 0.0]]).rot_std_deg,
                               np.sqrt(np.pi / 2) * np.array([3, 2, 1]))
    with pytest.raises(ValueError, match="mean_abs_errors_deg"):
        ErrorModel.from_mean_abs_errors([[1.0, -2.0, 3.0]])
    (tmp_path / "bad.json").write_text(json.dumps({"rows": []}))
    with pytest.raises(ValueError, match="errors_deg"):
        ErrorModel.from_json(tmp_path / "bad.json")
    (tmp_path / "junk.json").write_bytes(b"\x89\x00garbage")
    with pytest.raises(ValueError, match="junk.json: not a JSON file"):
        ErrorModel.from_json(tmp_path / "junk.json")
    with pytest.raises(ValueError, match="missing.json: cannot read"):
        ErrorModel.from_json(tmp_path / "missing.json")


def test_pose_errors_change_the_outcome_deterministically(arm, spec, poses, result):
    model = ErrorModel(rot_std_deg=(2.0, 2.0, 8.0))
    kw = dict(chunk_size=CHUNK, max_steps=2, q_start=PANDA_HOME, error_model=model)
    a = evaluate_poses(arm, spec, poses, _no_alternative_grasps(), jax.random.key(SEED), **kw)
    b = evaluate_poses(arm, spec, poses, _no_alternative_grasps(), jax.random.key(SEED), **kw)
    for name, value in a.arrays().items():
        np.testing.assert_array_equal(getattr(b, name), value, err_msg=name)
    # What the planner saw differs from the truth, so the first step's angles differ...
    planned = a.found & result.found & (a.grasp_index == 0) & (result.grasp_index == 0)
    assert planned.any() and np.all(np.abs(a.angle_rad[planned] - result.angle_rad[planned]) > 1e-6)
    # ...and success is judged on the true pose, not on what the planner saw.
    np.testing.assert_array_equal(a.success, a.final_err_rad < PlannerConfig().search.eps_rad)
    assert np.all(np.isfinite(a.final_err_rad)) and np.all(np.isfinite(a.T_world_obj_final))
    # The true object stays on the table: its lowest corner is at the planned release height or at rest.
    z_low = np.min(np.einsum("pj,cj->pc", a.T_world_obj_final[:, 2, :3], spec.bbox_corners_obj()), axis=1)
    z_low += a.T_world_obj_final[:, 2, 3]
    assert np.all(np.abs(z_low) < 5e-3)


def test_stability_scores_the_first_placement(arm, spec, poses):
    from jaxreorient.stability import StabilityConfig
    from sim.stability_model import STABILITY_BODY, stability_mjcf

    check = StabilityCheck(model_xml=stability_mjcf("drill"), body=STABILITY_BODY)
    res = evaluate_poses(arm, spec, poses, _no_alternative_grasps(), jax.random.key(SEED), chunk_size=CHUNK,
                         max_steps=1, q_start=PANDA_HOME, stability=check)
    scored = res.stable_fraction >= 0
    np.testing.assert_array_equal(scored, res.found)
    assert scored.sum() >= 3
    # A share of K release samples: a whole number of them.
    k = StabilityConfig().samples
    np.testing.assert_allclose(res.stable_fraction[scored] * k, np.round(res.stable_fraction[scored] * k), atol=1e-9)
    # Against the simulated world (the whole scene's MuJoCo, not the stability module): each first
    # placement (max_steps=1: the final pose) released there without noise and settled. Where the
    # world keeps it standing in the pose of S it was placed in, most release samples stand too;
    # where the world lets it fall, most fall.
    from sim.mesh_objects import classify_up
    from sim.world import SimWorld

    with SimWorld("drill") as world:
        for i in np.flatnonzero(scored):
            T = res.T_world_obj_final[i]
            expected = int(np.argmax(spec.standing_axes_obj @ T[2, :3]))
            world.reset(T)
            world.settle()
            stands = classify_up(world.object_pose()[:3, :3], spec.standing_axes_obj, spec.standing_tol_rad) == expected
            assert (res.stable_fraction[i] >= 0.5) == stands, (i, res.stable_fraction[i], stands)
    # The yaw-only re-grasp puts the drill down upright on its base: it stays standing.
    assert res.stable_fraction[0] >= 0.75


@pytest.mark.parametrize(
    "bad, match",
    [
        ("nan", r"T_world_obj contains NaN or inf at index 1"),
        ("shape", r"shape \(P, 4, 4\)"),
        ("single", r"shape \(P, 4, 4\)"),
        ("empty", "P >= 1"),
        ("rotation", "not a rotation matrix"),
        ("chunk0", "chunk_size must be an integer >= 1"),
        ("chunk_float", "chunk_size must be an integer >= 1"),
        ("steps", "max_steps must be an integer >= 1"),
        ("key", "key must be one jax.random key"),
        ("config", "config must be a PlannerConfig"),
        ("q_start", "q_start must be 7 finite joint values"),
        ("chunk_index", "out of range"),
    ],
)
def test_bad_input_is_refused_before_compiling(arm, spec, poses, bad, match):
    T = poses.copy()
    kw: dict = dict(chunk_size=CHUNK, q_start=PANDA_HOME)
    key, config = jax.random.key(0), None
    if bad == "nan":
        T[1, 0, 3] = np.nan
    elif bad == "shape":
        T = T[:, :3, :3]
    elif bad == "single":
        T = T[0]
    elif bad == "empty":
        T = T[:0]
    elif bad == "rotation":
        T[0, :3, :3] *= 1.1
    elif bad == "chunk0":
        kw["chunk_size"] = 0
    elif bad == "chunk_float":
        kw["chunk_size"] = 4.0
    elif bad == "steps":
        kw["max_steps"] = 0
    elif bad == "key":
        key = 3
    elif bad == "config":
        config = SearchConfig()
    elif bad == "q_start":
        kw["q_start"] = np.zeros(6)
    before = planning.kernel.plan_many._cache_size()
    with pytest.raises(ValueError, match=match):
        if bad == "chunk_index":
            evaluate_chunks(arm, spec, T, config, key, chunks=[5], **kw)
        else:
            evaluate_poses(arm, spec, T, config, key, **kw)
    assert planning.kernel.plan_many._cache_size() == before


def test_four_devices_equal_one_device(result, four_device_run):
    sharded = four_device_run.results()[8]
    assert set(sharded) == set(result.arrays())
    for name, value in result.arrays().items():
        np.testing.assert_array_equal(sharded[name], value, err_msg=name)


def test_chunking_does_not_change_results(arm, spec, poses, result, four_device_run):
    # 7 poses in chunks of 4 (the second padded) and in one padded chunk of 8: the same results.
    sharded = four_device_run.results()
    for name, value in result.arrays().items():
        np.testing.assert_array_equal(sharded[4][name], value, err_msg=name)
    # One chunk alone, as a resumable sweep asks for it: its poses keep their global ids (and keys).
    T9 = np.concatenate([poses, poses[:2]])
    parts = list(evaluate_chunks(arm, spec, T9, _no_alternative_grasps(), jax.random.key(SEED), chunks=[1],
                                 chunk_size=CHUNK, max_steps=MAX_STEPS, q_start=PANDA_HOME))
    assert [c for c, _ in parts] == [1]
    part = parts[0][1]
    assert part.pose_id.tolist() == [8]
    first, steps, outcome, T_final = _sequential(arm, spec, T9[8], 8, jax.random.key(SEED), _no_alternative_grasps(),
                                                 MAX_STEPS)
    assert (part.steps[0], part.outcome[0], part.found[0]) == (steps, outcome, first.plan is not None)
    # The evaluator re-orthonormalises its poses in float64; the single-pose plan keeps the float32 ones.
    np.testing.assert_allclose(part.T_world_obj_final[0], T_final, atol=1e-9 if jax.config.jax_enable_x64 else 1e-6)


@pytest.mark.parametrize("seed, num_poses, chunk, all_rounds",
                         [(0, 3, 8, False), (1, 5, 2, False), (2, 4, 4, False), (3, 4, 4, True)])
def test_the_compacted_batch_equals_the_per_pose_loop(arm, spec, seed, num_poses, chunk, all_rounds, monkeypatch):
    """Random start poses (upright yaws and arbitrary rotations) in chunks that are padded, exact
    and split: every result array equals the loop's, pose by pose, on the same keys. With
    ``all_rounds`` (the accelerators' form, forced on the CPU) every round of a pose is solved in
    one call and the rounds after its first feasible one forgotten: the failure tables too are the
    loop's."""
    from jaxreorient.evaluation import evaluate as evaluate_module

    monkeypatch.setattr(evaluate_module, "ALL_ROUNDS_AT_ONCE", all_rounds)
    if all_rounds:  # and the accelerators' batching: buckets, split into calls of at most 8 lanes
        monkeypatch.setattr(evaluate_module, "ONE_LANE_PER_CALL", False)
        monkeypatch.setattr(evaluate_module, "ACCELERATOR_MIN_BUCKET", 2)
        monkeypatch.setattr(evaluate_module, "ACCELERATOR_MAX_LANES", 8)
    rng = np.random.default_rng(seed)
    rpys = [(0.0, 0.0, rng.uniform(-180, 180)) if i % 2 == 0 else tuple(rng.uniform(-180, 180, 3))
            for i in range(num_poses)]
    T = np.stack([pose_from_nominal(spec, rpy) for rpy in rpys])
    key, config = jax.random.key(100 + seed), PlannerConfig()
    with evaluate_module.profile_stages() as st:
        res = evaluate_poses(arm, spec, T, config, key, chunk_size=chunk, max_steps=2, q_start=PANDA_HOME)
    f = res.failure_table
    analytic = int(PlanFailure.LIFT_OUT_OF_RANGE) | int(PlanFailure.NOT_STANDING)
    reported = ((f != int(PlanFailure.SKIPPED)) & (f != int(PlanFailure.NOT_EVALUATED)) & ((f & analytic) == 0)).sum()
    # The lanes computed cover at least what the first step's G_f table reports as solved (more:
    # later steps, other grasps, the accelerators' padding and forgotten rounds). That the forgotten
    # rounds are forgotten is the table's equality with the loop's, below.
    assert (st.lanes["ik_rounds"] > reported) if all_rounds else (st.lanes["ik_rounds"] >= reported)
    for i in range(num_poses):
        first, steps, outcome, T_final = _sequential(arm, spec, T[i], i, key, config, 2)
        msg = f"seed {seed} pose {i} rpy {np.round(rpys[i], 1)}"
        assert (res.steps[i], res.outcome[i]) == (steps, outcome), msg
        # The evaluator re-orthonormalises carried poses in float64; the loop keeps the float32 ones.
        np.testing.assert_allclose(res.T_world_obj_final[i], T_final, atol=1e-9 if jax.config.jax_enable_x64 else 1e-6,
                                   err_msg=msg)
        if first is None:
            assert not res.found[i], msg
            continue
        plan = first.plan
        assert res.found[i] == (plan is not None), msg
        if plan is not None:
            assert (res.axis[i], res.level[i], res.grasp_index[i]) == (plan.axis, plan.level, plan.grasp_index), msg
            assert res.angle_rad[i] == pytest.approx(plan.angle, abs=1e-9), msg
        np.testing.assert_array_equal(res.failure_table[i], first.table.failure, err_msg=msg)


def test_done_poses_cost_no_ik(arm, spec, poses):
    """The IK lanes the compacted search computes are the candidates it reports as evaluated: none
    for a pose after its plan is found, none for poses already within eps or out of candidates."""
    from jaxreorient.evaluation.evaluate import _bucket, profile_stages

    assert [_bucket(n, 1) for n in (1, 2, 4, 5, 16, 17)] == [1, 4, 4, 16, 16, 64] and _bucket(5, 4) == 16
    assert _bucket(3, 2, 128) == 256
    with profile_stages() as st:
        res = evaluate_poses(arm, spec, poses, _no_alternative_grasps(), jax.random.key(SEED), chunk_size=CHUNK,
                             max_steps=1, q_start=PANDA_HOME)
    f = res.failure_table
    analytic = int(PlanFailure.LIFT_OUT_OF_RANGE) | int(PlanFailure.NOT_STANDING)
    evaluated = (f != int(PlanFailure.SKIPPED)) & (f != int(PlanFailure.NOT_EVALUATED)) & ((f & analytic) == 0)
    assert st.lanes["ik_rounds"] == evaluated.sum() > 0  # one lane per call on a CPU: no padding either
    # The search stops at the first round with a feasible candidate: a full table would cost more.
    assert evaluated.sum() < ((f & analytic) == 0).sum()


@pytest.mark.parametrize("all_rounds", [False, True])
def test_physics_evaluate_in_the_batch_chooses_as_the_per_pose_loop(arm, spec, all_rounds, monkeypatch):
    """Evaluate by physics in the compacted search rolls out a pose's feasible candidates in trial
    order until one passes; the per-pose loop (plan_reorientation) here rolls out every feasible
    one (0 candidates per call: the whole table, then the first that passes).
    Same choices, steps, outcomes and final poses; the batch's table is the loop's up to the choice
    (later candidates it never solved or rolled out). 15 deg of slip and a threshold of 1 make
    physics reject candidates here (it must, or the test would not test the order)."""
    from experiments.sweep import start_poses
    from jaxreorient.evaluation import evaluate as evaluate_module
    from jaxreorient.planning import PhysicsEvaluate
    from jaxreorient.stability import ReleaseNoise, StabilityConfig
    from sim.stability_model import stability_mjcf

    monkeypatch.setattr(evaluate_module, "ALL_ROUNDS_AT_ONCE", all_rounds)
    if all_rounds:
        monkeypatch.setattr(evaluate_module, "ONE_LANE_PER_CALL", False)
        monkeypatch.setattr(evaluate_module, "ACCELERATOR_MIN_BUCKET", 2)
    _, _, T = start_poses("drill", 8, 0, "drops")
    T = T[[1, 3, 4, 5]]
    noise = ReleaseNoise(slip_std_rad=float(np.deg2rad(15.0)))
    config = PlannerConfig(physics=PhysicsEvaluate(stability_mjcf("drill"), samples=4, threshold=1.0,
                                                   stability=StabilityConfig(noise=noise)))
    key = jax.random.key(5)
    with evaluate_module.profile_stages() as st:
        res = evaluate_poses(arm, spec, T, config, key, chunk_size=4, max_steps=2, q_start=PANDA_HOME)
    unstable = int(PlanFailure.UNSTABLE)
    assert ((res.failure_table & unstable) != 0).any() and st.calls["physics"] > 0
    full_table = dataclasses.replace(config, physics=dataclasses.replace(config.physics, candidates_per_call=0))
    for i in range(len(T)):
        first, steps, outcome, T_final = _sequential(arm, spec, T[i], i, key, full_table, 2)
        msg = f"pose {i}"
        assert (res.steps[i], res.outcome[i]) == (steps, outcome), msg
        np.testing.assert_allclose(res.T_world_obj_final[i], T_final, atol=1e-9 if jax.config.jax_enable_x64 else 1e-6,
                                   err_msg=msg)
        plan = first.plan
        assert res.found[i] == (plan is not None), msg
        if plan is not None:
            assert (res.axis[i], res.level[i], res.grasp_index[i]) == (plan.axis, plan.level, plan.grasp_index), msg
        f_batch, f_loop = res.failure_table[i], np.asarray(first.table.failure)
        solved = f_batch != int(PlanFailure.NOT_EVALUATED)
        # Where the batch solved and found a flag, the loop has the same; its unrolled feasible ones
        # (after a pass) the loop may have rolled out and found unstable.
        np.testing.assert_array_equal(f_batch[solved & (f_batch != 0)], f_loop[solved & (f_batch != 0)], err_msg=msg)
        assert np.all((f_loop[solved & (f_batch == 0)] & ~unstable) == 0), msg
        if plan is not None and plan.grasp_index == 0:
            assert f_batch[plan.level, plan.axis] == f_loop[plan.level, plan.axis] == 0, msg

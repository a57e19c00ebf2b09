"""Public entry points trace at full float32 matmul precision (issues 3-5, 7).

On GPUs XLA computes float32 matmuls in TF32 unless told otherwise (about 1e-3 relative error:
millimetres of FK error, rotations off SO(3)). On this CPU the precision changes no number, so the
tests read it where it is recorded: in every ``dot_general`` of the traced program, and in JAX's
config while a host-side entry point runs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxreorient import planning
from jaxreorient.planning import planner
from jaxreorient.kinematics import ik_sensitivity
from jaxreorient.perception.epnp import epnp
from jaxreorient.perception.p3p import p3p
from jaxreorient.perception.ransac import RansacConfig, ransac_epnp
from sim.arm import PANDA_HOME, default_arm
from sim.objects import make_object, pose_from_nominal


def _dot_precisions(jaxpr) -> list:
    """Precision of every dot_general in ``jaxpr`` and the jaxprs nested in its equations."""
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            out.append(eqn.params["precision"])
        for v in eqn.params.values():
            for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                if hasattr(sub, "eqns"):  # a Jaxpr
                    out += _dot_precisions(sub)
                elif hasattr(getattr(sub, "jaxpr", None), "eqns"):  # a ClosedJaxpr
                    out += _dot_precisions(sub.jaxpr)
    return out


def _assert_highest(fn, *args):
    precisions = _dot_precisions(jax.make_jaxpr(fn)(*args).jaxpr)
    assert precisions, "no matmul traced"
    highest = (jax.lax.Precision.HIGHEST, jax.lax.Precision.HIGHEST)
    bad = [p for p in precisions if p != highest]
    assert not bad, f"{len(bad)} of {len(precisions)} matmuls not at HIGHEST: {bad[:3]}"


@pytest.fixture(scope="module")
def arm():
    return default_arm()


def test_kinematics_is_precision_immune_or_traces_at_highest(arm):
    """FK, the Jacobian and IK are written without matmuls (products and sums), so TF32 cannot
    touch them; the IK sensitivity solves a linear system and traces at HIGHEST."""
    q = jnp.asarray(np.tile(PANDA_HOME, (3, 1)))
    T = arm.fk(q)
    for fn, args in ((arm.fk, (q,)), (arm.jacobian, (q,)), (lambda T, k: arm.ik(T, k).q, (T, jax.random.key(0)))):
        assert _dot_precisions(jax.make_jaxpr(fn)(*args).jaxpr) == []
    _assert_highest(lambda q: ik_sensitivity(arm, q, 1.0), q[0])


def test_pose_entry_points_trace_at_highest():
    before = jax.config.jax_default_matmul_precision
    rng = np.random.default_rng(0)
    P = rng.uniform(-0.1, 0.1, (40, 3))
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    cam = P + np.array([0, 0, 0.8])
    uv = cam[:, :2] / cam[:, 2:] * 600.0 + [320, 240]
    _assert_highest(lambda p, x: epnp(p, x, K)[0], P, uv)
    _assert_highest(lambda p, x, k: ransac_epnp(p, x, K, k, RansacConfig(max_iters=64)).R, P, uv, jax.random.key(0))
    _assert_highest(lambda p, x: p3p(p, x, K)[0], P[:3], uv[:3])
    _assert_highest(lambda p, x, k: ransac_epnp(p, x, K, k, RansacConfig(max_iters=64, minimal_solver="p3p")).R,
                    P, uv, jax.random.key(0))
    # Outside the entry points the caller's setting is left alone.
    assert jax.config.jax_default_matmul_precision == before


def test_planner_runs_under_highest(arm, monkeypatch):
    seen = []
    inputs = planner.prepare_inputs

    def spy(*a, **k):
        seen.append(jax.config.jax_default_matmul_precision)
        return inputs(*a, **k)

    monkeypatch.setattr(planner, "prepare_inputs", spy)
    spec = make_object("drill").spec
    T = pose_from_nominal(spec, (0.0, 0.0, 40.0))
    planning.plan_reorientation_reference(arm, spec, T, jax.random.key(0), q_start=PANDA_HOME)
    assert seen == ["highest"]

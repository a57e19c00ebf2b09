"""Options that several experiments share: Algorithm 1's Evaluate (analytic or physics) and the
planner settings it makes. Light on imports (no OpenCV, no rendering), so benchmarks on a machine
without them can use it."""

from __future__ import annotations

import dataclasses

__all__ = ["EVALUATE_MODES", "planner_config", "add_evaluate_flags"]


EVALUATE_MODES = ("analytic", "physics")
"""Algorithm 1's Evaluate on the command line: the paper's analytic check of S, or by physics."""


def planner_config(object_name: str, evaluate: str = "analytic", physics_samples: int = 8,
                   physics_threshold: float = 0.9, slip_deg: float | None = None, base=None,
                   physics_per_call: int = 1):
    """The :class:`jaxreorient.planning.PlannerConfig` of an experiment: ``base`` (the default one
    when None) with Evaluate by physics when ``evaluate`` is ``"physics"`` (the object's stability
    model, ``physics_samples`` rollouts, ``physics_threshold``, ``physics_per_call`` candidates per
    call of the backend; the release slip ``slip_deg``, the execution model's, when given)."""
    import numpy as np

    from jaxreorient.planning import PhysicsEvaluate, PlannerConfig
    from jaxreorient.stability import ReleaseNoise, StabilityConfig
    from sim.stability_model import STABILITY_BODY, stability_mjcf

    base = PlannerConfig() if base is None else base
    if evaluate not in EVALUATE_MODES:
        raise ValueError(f"evaluate must be one of {EVALUATE_MODES}, got {evaluate!r}")
    if evaluate == "analytic":
        return base
    stab = StabilityConfig()
    if slip_deg is not None:
        if not (np.isfinite(slip_deg) and slip_deg >= 0):
            raise ValueError(f"--slip-deg must be a finite number >= 0, got {slip_deg!r}")
        stab = dataclasses.replace(stab, noise=dataclasses.replace(ReleaseNoise(), slip_std_rad=float(np.deg2rad(slip_deg))))
    from experiments.objects import resolve_object

    physics = PhysicsEvaluate(stability_mjcf(resolve_object(object_name)), samples=physics_samples, threshold=physics_threshold,
                              stability=stab, body=STABILITY_BODY, candidates_per_call=physics_per_call)
    return dataclasses.replace(base, physics=physics)


def add_evaluate_flags(parser, per_call: bool = False) -> None:
    """``--evaluate``, ``--physics-samples`` and ``--physics-threshold`` on a sub-command (and
    ``--physics-per-call`` with ``per_call``)."""
    parser.add_argument("--evaluate", choices=EVALUATE_MODES, default="analytic",
                        help="Algorithm 1's Evaluate: the analytic standing-set check (the paper's), or physics: "
                             "kinematically feasible candidates rolled out with release noise, in trial order until one "
                             "passes")
    parser.add_argument("--physics-samples", type=int, default=8,
                        help="rollouts per candidate with --evaluate physics (0: the analytic check)")
    parser.add_argument("--physics-threshold", type=float, default=0.9,
                        help="share of the rollouts that must end standing as predicted, in [0, 1]")
    if per_call:
        parser.add_argument("--physics-per-call", type=int, default=1,
                            help="feasible candidates rolled out per call of the physics, in trial order, until "
                                 "one passes (0: every feasible one, the whole table of pass rates); the choice is "
                                 "the same for every value")

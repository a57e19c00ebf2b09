"""The stability check's public types: its settings, its inputs, its result and the status codes.

:class:`ReleaseNoise` and :class:`StabilityConfig` configure :func:`jaxreorient.stability.score`,
:class:`Placements` are its input and :class:`StabilityResult` its output, whose ``status`` holds
:class:`StabilityStatus` codes.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
from typing import Any

import jax
import numpy as np

__all__ = ["StabilityStatus", "ReleaseNoise", "StabilityConfig", "Placements", "StabilityResult"]


class StabilityStatus(enum.IntEnum):
    """How a release sample was decided (``StabilityResult.status`` holds these values as int8)."""

    SETTLED = 0
    """Simulated and at rest by the end (labelled by its final pose)."""
    PREFILTERED = 1
    """Decided unstable by the analytic energy bound; not simulated."""
    NOT_SETTLED = 2
    """Simulated for all T steps and still moving: labelled unstable."""
    DIVERGED = 3
    """The simulation state became non-finite: labelled unstable."""
    ENERGY_IN = 4
    """Decided in flight: inside the cone of a condition of S with too little energy (potential plus
    kinetic) ever to cross its rim, so it ends resting in that condition, and is labelled by it
    (stable when it is the expected one). Its final pose is its state when decided."""
    ENERGY_OUT = 5
    """Decided in flight: too little energy left ever to reach the expected condition; labelled unstable."""


def _static(default: Any = dataclasses.MISSING, **kw: Any) -> Any:
    return dataclasses.field(default=default, metadata=dict(static=True), **kw)


# ---- configuration ------------------------------------------------------------------------------
@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class ReleaseNoise:
    """How a release deviates from the predicted placement (all traced: sweeping them never recompiles).

    Angles in radians, lengths in metres, speeds per second. Defaults model a careful release from
    an underactuated hand: a few degrees of slip and tilt, a few millimetres of drop.
    """

    slip_std_rad: float = float(np.deg2rad(3.0))
    """Std of the rotation about the grasp (handle) axis through the centre of mass: the hand's slip."""
    tilt_std_rad: float = float(np.deg2rad(1.5))
    """Std of each component of an extra world-frame rotation vector (isotropic small tilt)."""
    height_max_m: float = 0.005
    """Release height of the lowest point above the table, uniform in ``[0, height_max_m]``."""
    lin_vel_std_mps: float = 0.02
    """Std of each component of the centre of mass velocity at release (world frame)."""
    ang_vel_std_radps: float = 0.2
    """Std of each component of the angular velocity at release (world frame)."""

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"ReleaseNoise.{f.name} must be a finite number >= 0, got {v!r}")


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class StabilityConfig:
    """Settings of :func:`jaxreorient.stability.score`. Sizes and solver settings are static (they
    change the compiled program or the model); tolerances and noise are traced."""

    steps: int = _static(500)
    """T: the most physics steps a sample is rolled out for (a multiple of ``chunk_steps``)."""
    samples: int = _static(8)
    """K: release samples per placement (>= 1)."""
    chunk_steps: int = _static(25)
    """Steps between settled checks; a sample is at rest when its speeds stayed below the rest
    tolerances over a whole chunk (so a rocking object at a turning point does not count)."""
    timestep: float = _static(0.004)
    """Physics timestep (seconds), written into the model's option."""
    iterations: int = _static(4)
    """Constraint solver iterations (model option; 4 suffices for one body on a plane)."""
    ls_iterations: int = _static(8)
    """Line-search iterations of the solver (model option)."""
    eulerdamp: bool = _static(False)
    """Keep MuJoCo's implicit damping in the Euler integrator (off: faster in MJX, no joint damping here)."""
    prefilter: bool = _static(True)
    """Label samples that the energy bound proves cannot end as predicted without simulating them."""
    mjx_float64: bool = _static(False)
    """Run MJX in float64 (slow on accelerators); by default MJX runs in float32 whatever JAX's x64 flag."""
    mjx_min_batch: int = _static(256)
    """MJX pads the simulated samples to a bucket of at least this many (fewer compiled shapes)."""
    mjx_compact: bool = _static(True)
    """MJX: once at most a quarter of a batch is still moving, continue with only those in a
    smaller bucket (settled samples stop costing steps; one compile per bucket size)."""
    mjx_tail_to_c: int = _static(256)
    """MJX: once at most this many samples are still moving at a chunk end, they finish on MuJoCo C
    (host threads) from their state there; a call with no more samples than this runs on C
    throughout; 0: MJX to the end. MJX pays the latency of every step in sequence however few
    samples move, and the last few samples of a call move for hundreds of steps
    (``docs/benchmarks.md``, physics Evaluate on the GPU)."""
    threads: int | None = _static(None)
    """Threads of the C rollout pool (None: all CPU cores)."""
    seat_tol_m: float = _static(0.02)
    """Host-side check (metres): a placement's lowest point, or the lowest corner of the body's
    bounding box, must lie within this of the table, and nothing deeper below it."""
    standing_tol_rad: float = float(np.deg2rad(5.0))
    """Angle (radians) within which the expected axis counts as vertical (ObjectSpec's default)."""
    rest_lin_vel_mps: float = 0.005
    """Speed of the body origin (m/s) below which, together with ``rest_ang_vel_radps``, a sample is at rest."""
    rest_ang_vel_radps: float = 0.05
    """Angular speed (rad/s) below which a sample is at rest."""
    energy_stop: bool = _static(True)
    """Decide moving samples at every chunk end by their energy (:attr:`StabilityStatus.ENERGY_IN`,
    :attr:`StabilityStatus.ENERGY_OUT`) and stop rolling them."""
    prefilter_margin_m: float = 0.005
    """Slack (metres of centre-of-mass height) of the energy bound: covers contact penetration
    and solver error, so the pre-filter stays conservative."""
    trap_margin_m: float = 0.001
    """Slack (metres of centre-of-mass height) of the in-cone energy test
    (:attr:`StabilityStatus.ENERGY_IN`): covers the energy stored in soft contacts at rest and
    solver error, and must stay well below the rim's barrier (the sizes of both for the simulated
    objects: ``docs/benchmarks.md``, stability section)."""
    noise: ReleaseNoise = dataclasses.field(default_factory=ReleaseNoise)
    """The release noise model."""

    def validate(self) -> None:
        for name in ("steps", "samples", "chunk_steps", "iterations", "ls_iterations", "mjx_min_batch"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"StabilityConfig.{name} must be an integer >= 1, got {v!r}")
        if self.steps % self.chunk_steps:
            raise ValueError(
                f"StabilityConfig.steps ({self.steps}) must be a multiple of chunk_steps ({self.chunk_steps})"
            )
        if isinstance(self.mjx_tail_to_c, bool) or not isinstance(self.mjx_tail_to_c, (int, np.integer)) \
                or self.mjx_tail_to_c < 0:
            raise ValueError(f"StabilityConfig.mjx_tail_to_c must be an integer >= 0, got {self.mjx_tail_to_c!r}")
        if self.threads is not None and (not isinstance(self.threads, (int, np.integer)) or self.threads < 1):
            raise ValueError(f"StabilityConfig.threads must be None or an integer >= 1, got {self.threads!r}")
        for name in ("timestep", "rest_lin_vel_mps", "rest_ang_vel_radps", "seat_tol_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"StabilityConfig.{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.standing_tol_rad, (int, float)) and 0 < self.standing_tol_rad < np.pi / 2):
            raise ValueError(f"StabilityConfig.standing_tol_rad must lie in (0, pi/2), got {self.standing_tol_rad!r}")
        for name in ("prefilter_margin_m", "trap_margin_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"StabilityConfig.{name} must be finite and >= 0, got {v!r}")
        if not isinstance(self.noise, ReleaseNoise):
            raise ValueError(f"StabilityConfig.noise must be a ReleaseNoise, got {type(self.noise).__name__}")
        self.noise.validate()


# ---- inputs and outputs -------------------------------------------------------------------------
@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class Placements:
    """B candidate placements of one object (host arrays; validated by :func:`jaxreorient.stability.score`)."""

    T_world_obj: Any
    """(B, 4, 4) predicted resting poses of the object on the table (metres; table top z = 0)."""
    expected_condition: Any
    """(B,) int: index into ``standing_axes_obj`` of the condition each placement should end in."""
    standing_axes_obj: Any
    """(M, 3) unit object axes of the standing set S (``ObjectSpec.standing_axes_obj``)."""
    grasp_axis_obj: Any = (1.0, 0.0, 0.0)
    """(3,) the grasp (handle) axis in the object frame, the slip axis; x along the handle by default."""

    @classmethod
    def from_spec(cls, spec: Any, T_world_obj: Any, expected_condition: Any) -> "Placements":
        """Placements of the object described by ``spec`` (an :class:`jaxreorient.ObjectSpec`); the
        slip axis is the grasp frame's x axis (along the handle)."""
        return cls(
            T_world_obj=T_world_obj,
            expected_condition=expected_condition,
            standing_axes_obj=spec.standing_axes_obj,
            grasp_axis_obj=np.asarray(spec.T_obj_grasp)[:3, 0],
        )


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class StabilityResult:
    """Scores of B placements with K samples each (host numpy arrays)."""

    fraction: np.ndarray
    """(B,) float64: fraction of the K samples that ended standing as predicted."""
    stable: np.ndarray
    """(B, K) bool: sample ended at rest (or held in the expected cone by its energy,
    :attr:`StabilityStatus.ENERGY_IN`) with the expected axis within tolerance of world z."""
    final_condition: np.ndarray
    """(B, K) int32: the condition of S whose axis is closest to world z at rest, if within
    tolerance; -1 otherwise (moving, diverged, pre-filtered, decided by
    :attr:`StabilityStatus.ENERGY_OUT`, or in no condition of S)."""
    status: np.ndarray
    """(B, K) int8: how each sample was decided; its values are :class:`StabilityStatus` members
    (compare with them, e.g. ``status == StabilityStatus.SETTLED``)."""
    T_world_obj_release: np.ndarray
    """(B, K, 4, 4) the sampled release poses (metres)."""
    T_world_obj_final: np.ndarray
    """(B, K, 4, 4) final poses (the release pose where not simulated or diverged)."""
    settle_step: np.ndarray
    """(B, K) int32: step at whose chunk end the sample was found at rest; -1 if never."""
    n_decided_analytically: int = _static()
    """Placements whose K samples were all decided by the pre-filter (none simulated)."""
    n_samples_simulated: int = _static()
    """Samples that went to the physics backend."""
    steps_run: int = _static()
    """Physics steps of the longest-running sample (early termination stops before ``steps``)."""
    backend: str = _static()
    """The backend that ran: ``"mjx"`` or ``"mujoco"``."""
    batch_sizes: tuple[int, ...] = _static()
    """Samples stepped together: MJX, the padded batch of each stage; C, the samples rolled per
    chunk (MJX's stages, then C's, where MJX handed its last samples to C)."""
    n_samples_finished_on_c: int = _static(0)
    """MJX: samples that finished on MuJoCo C (``StabilityConfig.mjx_tail_to_c``); 0 on C."""

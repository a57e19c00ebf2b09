"""The public entry :func:`score`: release every placement K times (:mod:`.release`), decide what
the energy bounds can without physics (:mod:`.bounds`), roll the rest on a backend
(:mod:`.mjx_backend` or :mod:`.c_backend`) and label the final states."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.stability.batching import pad_rows
from jaxreorient.stability.bounds import DecisionInputs, min_com_height_in_cap, min_com_height_on_rim
from jaxreorient.stability.c_backend import run_mujoco
from jaxreorient.stability.mjx_backend import run_mjx
from jaxreorient.stability.release import label_states, release_states
from jaxreorient.stability.types import Placements, StabilityConfig, StabilityResult, StabilityStatus

__all__ = ["BACKENDS", "default_backend", "score"]

BACKENDS = ("mjx", "mujoco")
"""The physics backends of :func:`score`."""


def default_backend() -> str:
    """``"mjx"`` when JAX's default backend is an accelerator, else ``"mujoco"`` (faster on a CPU)."""
    return "mjx" if jax.default_backend() in ("gpu", "cuda", "rocm", "tpu") else "mujoco"


def score(model_xml_or_mjmodel: Any, placements: Placements, key_or_seed: Any,
          config: StabilityConfig | None = None, backend: str | None = None, *,
          body: str = "object") -> StabilityResult:
    """Score B placements by releasing each K times onto the table and simulating.

    Args:
      model_xml_or_mjmodel: MJCF text or a ``mujoco.MjModel`` holding only the object (free body
        ``body``, frame = object frame, primitive geoms) and the table as a plane at z = 0.
      placements: :class:`Placements`: ``T_world_obj`` (B, 4, 4), ``expected_condition`` (B,),
        ``standing_axes_obj`` (M, 3), ``grasp_axis_obj`` (3,).
      key_or_seed: int seed or a ``jax.random`` key; same key, same release samples on both backends.
        Or B typed keys (B,), one per placement: a placement's samples then depend only on its key,
        so its score does not depend on which other placements share the call.
      config: :class:`StabilityConfig` (default: ``StabilityConfig()``).
      backend: ``"mjx"``, ``"mujoco"`` or None (:func:`default_backend`).
      body: name of the object's body in the model.

    Returns:
      :class:`StabilityResult` with per-placement ``fraction`` (B,) and per-sample labels and poses
      (``status``: :class:`StabilityStatus` values).

    Raises:
      ValueError: bad shapes, non-rigid or non-finite poses, poses off the table, bad config
        values (e.g. ``samples`` < 1), an unsuitable model, or an unknown backend.
    """
    S = StabilityStatus
    config = StabilityConfig() if config is None else config
    if not isinstance(config, StabilityConfig):
        raise ValueError(f"config must be a StabilityConfig, got {type(config).__name__}")
    config.validate()
    backend = default_backend() if backend is None else backend
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
    r = release_states(model_xml_or_mjmodel, placements, key_or_seed, config, body)
    m, geo_np, geo, reach, T, cond, axes = r.m, r.geo_np, r.geo, r.reach, r.T, r.cond, r.axes
    qpos, qvel, T_release, energy_height = r.qpos, r.qvel, r.T_release, r.energy_height
    B, K = T.shape[0], config.samples
    need_cap = config.prefilter or config.energy_stop
    h_cap = np.array([min_com_height_in_cap(a, config.standing_tol_rad, geo, reach) for a in axes]) if need_cap \
        else np.full(len(axes), -np.inf)
    if config.prefilter:
        decided = energy_height < (h_cap[cond] - config.prefilter_margin_m)[:, None]  # (B, K)
    else:
        decided = np.zeros((B, K), bool)

    sim = np.flatnonzero(~decided.reshape(-1))
    qpos_final = np.asarray(qpos, np.float64).reshape(B * K, 7).copy()
    outcome = np.full(B * K, S.NOT_SETTLED, np.int8)
    settle_step = np.full(B * K, -1, np.int32)
    steps_run, sizes, on_c = 0, (), 0
    if sim.size:
        if config.energy_stop:
            h_rim = np.array([min_com_height_on_rim(a, config.standing_tol_rad, geo, reach) for a in axes])
            h_out, h_keep = h_cap[np.repeat(cond, K)[sim]] - config.prefilter_margin_m, h_rim - config.trap_margin_m
        else:
            h_out, h_keep = np.full(sim.size, -np.inf), np.full(len(axes), -np.inf)
        dec = DecisionInputs(h_out=h_out, axes_obj=axes, h_keep=h_keep,
                             cos_tol=np.float64(np.cos(config.standing_tol_rad)), com_obj=geo_np.com_obj,
                             I_obj=geo_np.I_obj, mass=geo_np.mass, gravity=geo_np.gravity)
        args = (m, qpos.reshape(B * K, 7)[sim].astype(np.float64), qvel.reshape(B * K, 6)[sim].astype(np.float64),
                dec, config)
        if backend == "mjx":
            q_s, out_s, step_s, steps_run, sizes, on_c = run_mjx(*args)
        else:
            q_s, out_s, step_s, steps_run, sizes = run_mujoco(*args)
        qpos_final[sim] = np.where((out_s == S.DIVERGED)[:, None], qpos_final[sim], q_s)
        outcome[sim], settle_step[sim] = out_s, step_s
    at_rest = (outcome == S.SETTLED) | (outcome == S.ENERGY_IN)

    stable, final_condition, T_final = (np.asarray(a)[:B] for a in jax.device_get(label_states(
        jnp.asarray(pad_rows(qpos_final.reshape(B, K, 7))), jnp.asarray(pad_rows(at_rest.reshape(B, K))),
        jnp.asarray(pad_rows(cond)), jnp.asarray(axes), config.standing_tol_rad)))
    status = outcome.copy()
    status[decided.reshape(-1)] = S.PREFILTERED
    stable = np.asarray(stable, bool)
    return StabilityResult(
        fraction=stable.mean(axis=1).astype(np.float64),
        stable=stable,
        final_condition=np.asarray(final_condition, np.int32),
        status=status.reshape(B, K),
        T_world_obj_release=np.asarray(T_release, np.float64),
        T_world_obj_final=np.asarray(T_final, np.float64),
        settle_step=settle_step.reshape(B, K),
        n_decided_analytically=int(np.all(decided, axis=1).sum()),
        n_samples_simulated=int(sim.size),
        steps_run=int(steps_run),
        backend=backend,
        batch_sizes=sizes,
        n_samples_finished_on_c=int(on_c),
    )

"""The MJX backend: MuJoCo XLA, all samples in one ``lax.while_loop`` over chunks of steps that
stops once every sample has been decided (:func:`jaxreorient.stability.bounds.decide`); once at
most a quarter of a batch is still moving, the moving samples continue in a smaller batch, and once
at most ``StabilityConfig.mjx_tail_to_c`` are, they finish on MuJoCo C (:mod:`.c_backend`)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient._jax_setup import x64
from jaxreorient.stability.batching import bucket
from jaxreorient.stability.c_backend import run_mujoco
from jaxreorient.stability.bounds import DecisionInputs, decide
from jaxreorient.stability.types import StabilityConfig, StabilityStatus

__all__ = ["run_mjx"]

_NOT_SETTLED, _SETTLED, _ENERGY_IN = (int(StabilityStatus.NOT_SETTLED), int(StabilityStatus.SETTLED),
                                      int(StabilityStatus.ENERGY_IN))


def _mjx_chunk_one(mx, d, chunk_steps: int):
    """``chunk_steps`` MJX steps of one rollout; returns the new data and the largest origin speed
    (m/s) and angular speed (rad/s) seen over the chunk."""
    from mujoco import mjx

    def step(carry, _):
        d, v_max, w_max = carry
        d = mjx.step(mx, d)
        v_max = jnp.maximum(v_max, jnp.linalg.norm(d.qvel[:3]))
        w_max = jnp.maximum(w_max, jnp.linalg.norm(d.qvel[3:]))
        return (d, v_max, w_max), None

    zero = jnp.zeros((), d.qvel.dtype)
    (d, v_max, w_max), _ = jax.lax.scan(step, (d, zero, zero), None, length=chunk_steps)
    return d, v_max, w_max


@jax.jit
def _mjx_init(mx, qpos, qvel):
    """Batched MJX data (N,) from ``qpos`` (N, 7) and ``qvel`` (N, 6)."""
    from mujoco import mjx

    d0 = mjx.make_data(mx)
    return jax.vmap(lambda q, v: d0.replace(qpos=q, qvel=v))(qpos, qvel)


@functools.partial(jax.jit, static_argnames=("chunk_steps", "n_chunks"))
def _mjx_stage(mx, d, outcome, settle_step, chunk, rest_lin_vel, rest_ang_vel, dec, min_active, *,
               chunk_steps: int, n_chunks: int):
    """Roll the batch ``d`` (N,) chunk by chunk from chunk index ``chunk`` () until every sample is
    decided (:func:`decide`), ``n_chunks`` chunks have run, or at most ``min_active`` () samples
    are still moving (the caller then compacts them into a smaller batch).

    ``outcome`` (N,) int8 (:attr:`StabilityStatus.NOT_SETTLED` while moving) and ``settle_step``
    (N,) int32 (-1: not yet) carry over between stages; returns them updated with ``d`` and the
    chunk index."""
    n = outcome.shape[0]
    step_chunk = jax.vmap(_mjx_chunk_one, in_axes=(None, 0, None))

    def cond(carry):
        i, _, outcome, _ = carry
        n_active = jnp.sum(outcome == _NOT_SETTLED)
        return (i < n_chunks) & (n_active > 0) & (n_active > min_active)

    def body(carry):
        i, d, outcome, settle_step = carry
        moving = outcome == _NOT_SETTLED
        d_new, v_max, w_max = step_chunk(mx, d, chunk_steps)
        new = decide(d_new.qpos, d_new.qvel, v_max, w_max, rest_lin_vel, rest_ang_vel, dec)
        # Freeze decided samples, as the C backend stops rolling them: same semantics on both.
        d = jax.tree_util.tree_map(
            lambda old, nw: jnp.where(moving.reshape((n,) + (1,) * (nw.ndim - 1)), nw, old), d, d_new
        )
        resting = (new == _SETTLED) | (new == _ENERGY_IN)
        settle_step = jnp.where(moving & resting, (i + 1) * chunk_steps, settle_step)
        return i + 1, d, jnp.where(moving, new, outcome), settle_step

    chunk, d, outcome, settle_step = jax.lax.while_loop(cond, body, (chunk, d, outcome, settle_step))
    return d, outcome, settle_step, chunk


@functools.partial(jax.jit, static_argnames=("size",))
def _mjx_gather(d, rows, *, size: int):
    """The samples ``rows`` (size,) of the batch ``d``: a compacted batch of ``size``."""
    return jax.tree_util.tree_map(lambda x: x[rows], d)


def run_mjx(m, qpos: np.ndarray, qvel: np.ndarray, dec: DecisionInputs, config: StabilityConfig):
    """All N samples (``qpos`` (N, 7), ``qvel`` (N, 6), decision inputs ``dec``) of the model ``m``
    (a ``mujoco.MjModel``) in MJX batches padded to buckets; once at most a quarter of a batch is
    still moving, the moving samples continue in a smaller batch, so decided samples stop costing
    steps (as in the C backend) at the price of one compile per size. Once at most
    ``config.mjx_tail_to_c`` samples are moving (from the start, if there are no more than that),
    they continue in MuJoCo C from their state at that chunk end: a few samples in MJX still pay
    the latency of every step in sequence, hundreds of them after the rest have settled
    (``docs/benchmarks.md``, physics Evaluate on the GPU), and C rolls each only while it moves.

    Returns final ``qpos`` (N, 7), ``outcome`` (N,) int8 (:class:`StabilityStatus`),
    ``settle_step`` (N,) int32, the steps run, the batch sizes (MJX's stages, then C's samples per
    chunk) and the number of samples that finished on C."""
    from mujoco import mjx

    n = qpos.shape[0]
    n_chunks = config.steps // config.chunk_steps
    tail = int(config.mjx_tail_to_c)
    if n <= tail:
        return (*run_mujoco(m, qpos, qvel, dec, config), n)
    dtype = np.float64 if config.mjx_float64 else np.float32
    qpos_f = qpos.astype(np.float64).copy()
    outcome_out = np.full(n, _NOT_SETTLED, np.int8)
    settle_out = np.full(n, -1, np.int32)
    sizes = []
    dec_c = dec  # float64, for the C tail
    dec = dataclasses.replace(dec, **{f.name: np.asarray(getattr(dec, f.name), dtype) for f in dataclasses.fields(dec)})
    # MJX must trace with one float width throughout: pin x64 to the requested width.
    with x64(config.mjx_float64):
        mx = mjx.put_model(m, impl="jax")
        size = bucket(n, config.mjx_min_batch)
        # rows: which sample each batch row holds; padding rows repeat sample 0 and start decided.
        rows = np.concatenate([np.arange(n), np.zeros(size - n, np.int64)])
        d = _mjx_init(mx, jnp.asarray(qpos[rows].astype(dtype)), jnp.asarray(qvel[rows].astype(dtype)))
        real = np.arange(size) < n
        outcome = jnp.asarray(np.where(real, _NOT_SETTLED, _SETTLED).astype(np.int8))
        settle_step = jnp.full(size, -1, jnp.int32)
        chunk = jnp.int32(0)
        lin, ang = dtype(config.rest_lin_vel_mps), dtype(config.rest_ang_vel_radps)
        while True:
            sizes.append(size)
            can_shrink = config.mjx_compact and size > config.mjx_min_batch
            d, outcome, settle_step, chunk = _mjx_stage(
                mx, d, outcome, settle_step, chunk, lin, ang, dec.rows(rows, jnp),
                np.int32(max(size // 4 if can_shrink else 0, tail)), chunk_steps=config.chunk_steps,
                n_chunks=n_chunks)
            q_h, out_h, settle_h = (np.asarray(a) for a in jax.device_get((d.qpos, outcome, settle_step)))
            # Record the real rows (decided rows are frozen, so rewriting them later is harmless).
            qpos_f[rows[real]] = q_h[real]
            outcome_out[rows[real]] = out_h[real]
            settle_out[rows[real]] = settle_h[real]
            active = np.flatnonzero(real & (out_h == _NOT_SETTLED))
            if active.size == 0 or int(chunk) >= n_chunks:
                break
            if active.size <= tail:
                return _finish_on_c(m, q_h[active], d.qvel, rows[active], int(chunk), dec_c, config, qpos_f,
                                    outcome_out, settle_out, tuple(sizes), active)
            size = bucket(active.size, config.mjx_min_batch)
            sel = np.concatenate([active, np.repeat(active[:1], size - active.size)])
            d = _mjx_gather(d, jnp.asarray(sel), size=size)
            rows = rows[sel]
            real = np.arange(size) < active.size  # repeated rows start decided: out of the loop
            outcome = jnp.asarray(np.where(real, _NOT_SETTLED, _SETTLED).astype(np.int8))
            settle_step = jnp.full(size, -1, jnp.int32)
    return qpos_f, outcome_out, settle_out, int(chunk) * config.chunk_steps, tuple(sizes), 0


def _finish_on_c(m, qpos: np.ndarray, qvel_batch, samples: np.ndarray, chunk: int, dec: DecisionInputs,
                 config: StabilityConfig, qpos_f, outcome_out, settle_out, sizes: tuple, batch_rows: np.ndarray):
    """The moving ``samples`` (positions ``qpos`` (n, 7) on the host; their rows ``batch_rows`` of
    the MJX batch's velocities ``qvel_batch``; ``chunk`` chunks run) rolled on to the end in MuJoCo
    C (:func:`run_mujoco`), which counts steps from 0: its settle steps are shifted by the steps
    already run. Fills and returns ``run_mjx``'s results."""
    q = np.asarray(qpos, np.float64)
    v = np.asarray(jax.device_get(qvel_batch), np.float64)[batch_rows]
    done = chunk * config.chunk_steps
    rest = dataclasses.replace(config, steps=config.steps - done)
    q_c, out_c, settle_c, steps_c, sizes_c = run_mujoco(m, q, v, dec.rows(samples), rest)
    qpos_f[samples] = q_c
    outcome_out[samples] = out_c
    settle_out[samples] = np.where(settle_c >= 0, settle_c + done, -1)
    return qpos_f, outcome_out, settle_out, done + steps_c, sizes + tuple(sizes_c), int(samples.size)

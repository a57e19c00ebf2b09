"""The MuJoCo C backend: ``mujoco.rollout`` on a thread pool, chunk by chunk, re-rolling only the
samples still moving (each chunk end decided by :func:`jaxreorient.stability.bounds.decide`)."""

from __future__ import annotations

import os

import numpy as np

from jaxreorient.stability.bounds import DecisionInputs, decide
from jaxreorient.stability.types import StabilityConfig, StabilityStatus

__all__ = ["rollout_states", "run_mujoco"]


def rollout_states(m, qpos: np.ndarray, qvel: np.ndarray):
    """``mujoco.rollout`` initial states of the model ``m`` from free-joint ``qpos`` (N, 7)
    (position in metres, quaternion wxyz) and ``qvel`` (N, 6) (origin m/s in the world, rad/s in
    the body frame).

    Returns ``state`` (N, nstate) float64 (``mjSTATE_FULLPHYSICS``) and ``qpos_sl``, ``qvel_sl``:
    the slices of qpos and qvel in a state row. Raises ``RuntimeError`` if MuJoCo's state layout
    is not the documented one."""
    import mujoco

    spec = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d = mujoco.MjData(m)
    nstate = mujoco.mj_stateSize(m, spec)
    template = np.zeros(nstate)
    mujoco.mj_getState(m, d, template, spec)
    qpos_sl = slice(mujoco.mj_stateSize(m, int(mujoco.mjtState.mjSTATE_TIME)),
                    mujoco.mj_stateSize(m, int(mujoco.mjtState.mjSTATE_TIME | mujoco.mjtState.mjSTATE_QPOS)))
    qvel_sl = slice(qpos_sl.stop, qpos_sl.stop + m.nv)
    state = np.repeat(template[None], qpos.shape[0], axis=0)
    state[:, qpos_sl] = qpos
    state[:, qvel_sl] = qvel
    # The slices follow mjtState's documented order; check them once through MuJoCo's own getter.
    d.qpos[:], d.qvel[:] = qpos[0], qvel[0]
    check = np.zeros(nstate)
    mujoco.mj_getState(m, d, check, spec)
    if not np.array_equal(check, state[0]):
        raise RuntimeError("unexpected mjSTATE_FULLPHYSICS layout in this MuJoCo version")
    return state, qpos_sl, qvel_sl


def run_mujoco(m, qpos: np.ndarray, qvel: np.ndarray, dec: DecisionInputs, config: StabilityConfig):
    """All N samples (``qpos`` (N, 7), ``qvel`` (N, 6), decision inputs ``dec``) of the model ``m``
    through ``mujoco.rollout`` on a thread pool, one chunk of steps at a time, re-rolling only the
    samples still moving.

    Returns final ``qpos`` (N, 7), ``outcome`` (N,) int8 (:class:`StabilityStatus`),
    ``settle_step`` (N,) int32, steps run and samples per chunk."""
    import mujoco
    from mujoco import rollout

    S = StabilityStatus
    n = qpos.shape[0]
    state, qpos_sl, qvel_sl = rollout_states(m, qpos, qvel)
    qpos_f = qpos.astype(np.float64).copy()
    outcome = np.full(n, S.NOT_SETTLED, np.int8)
    settle_step = np.full(n, -1, np.int32)
    active = np.arange(n)
    nthread = config.threads or os.cpu_count() or 1
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    steps_run = 0
    sizes = []
    with rollout.Rollout(nthread=nthread) as pool:
        for c in range(config.steps // config.chunk_steps):
            if active.size == 0:
                break
            sizes.append(int(active.size))
            traj, _ = pool.rollout(m, datas, state[active], nstep=config.chunk_steps)  # (n, chunk, nstate)
            steps_run = (c + 1) * config.chunk_steps
            end = traj[:, -1]
            vel = traj[:, :, qvel_sl]
            with np.errstate(invalid="ignore", over="ignore"):
                v_max = np.linalg.norm(vel[:, :, :3], axis=2).max(axis=1)
                w_max = np.linalg.norm(vel[:, :, 3:6], axis=2).max(axis=1)
                new = decide(end[:, qpos_sl], end[:, qvel_sl], v_max, w_max, config.rest_lin_vel_mps,
                             config.rest_ang_vel_radps, dec.rows(active), np)
            state[active] = end
            qpos_f[active] = end[:, qpos_sl]
            outcome[active] = new
            settle_step[active[(new == S.SETTLED) | (new == S.ENERGY_IN)]] = steps_run
            active = active[new == S.NOT_SETTLED]
    return qpos_f, outcome, settle_step, steps_run, tuple(sizes)

"""A pose-estimation error model for batch evaluation: what the planner sees is the true pose
perturbed by zero-mean Gaussian errors of the object's roll, pitch, yaw and of its position."""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["ErrorModel", "NOISE_STREAM"]

NOISE_STREAM = 1
"""The branch of :func:`jaxreorient.evaluation.evaluate_poses`' key that observation noise draws from."""


def _triple(value: Any, name: str) -> tuple[float, float, float]:
    v = np.broadcast_to(np.asarray(value, np.float64), (3,)) if np.ndim(value) == 0 else np.asarray(value, np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError(f"ErrorModel.{name} must be one or three finite numbers >= 0, got {value!r}")
    return tuple(float(x) for x in v)


@dataclasses.dataclass(frozen=True)
class ErrorModel:
    """Zero-mean Gaussian pose-estimation error applied to what the planner sees.

    The seen pose is ``R_seen = R_true @ rpy_to_matrix(d_rpy)`` (an error of the object's own
    roll, pitch, yaw, the quantities of the paper's Table I) and ``t_seen = t_true + d_t``
    (world frame), with ``d_rpy ~ N(0, rot_std)`` and ``d_t ~ N(0, trans_std)`` per axis.
    """

    rot_std_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Standard deviation of the roll, pitch, yaw error about the object's axes, degrees."""
    trans_std_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Standard deviation of the position error along world x, y, z, millimetres."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "rot_std_deg", _triple(self.rot_std_deg, "rot_std_deg"))
        object.__setattr__(self, "trans_std_mm", _triple(self.trans_std_mm, "trans_std_mm"))

    @classmethod
    def from_errors(cls, errors_deg: Any, translation_errors_mm: Any = None) -> "ErrorModel":
        """Fit the standard deviations to measured errors: the root mean square per axis (the
        maximum-likelihood std of a zero-mean Gaussian; signed or absolute errors give the same).

        Args:
          errors_deg: (N, 3) roll, pitch, yaw errors of N estimates, degrees.
          translation_errors_mm: optional (M, 3) position errors along world x, y, z, millimetres.
        """
        e = np.asarray(errors_deg, np.float64)
        if e.ndim != 2 or e.shape[1] != 3 or e.shape[0] < 1 or not np.all(np.isfinite(e)):
            raise ValueError(f"errors_deg must be a finite (N, 3) array with N >= 1, got shape {e.shape}")
        trans = (0.0, 0.0, 0.0)
        if translation_errors_mm is not None:
            t = np.asarray(translation_errors_mm, np.float64)
            if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] < 1 or not np.all(np.isfinite(t)):
                raise ValueError(f"translation_errors_mm must be a finite (M, 3) array with M >= 1, got shape {t.shape}")
            trans = tuple(np.sqrt(np.mean(t**2, axis=0)))
        return cls(rot_std_deg=tuple(np.sqrt(np.mean(e**2, axis=0))), trans_std_mm=trans)

    @classmethod
    def from_mean_abs_errors(cls, mean_abs_errors_deg: Any) -> "ErrorModel":
        """Fit to mean absolute (roll, pitch, yaw) errors (N, 3) of N experiments, degrees, as tables
        of pose error report them: ``std = sqrt(pi / 2) * mean|error|`` per axis (the mean of a
        half-normal is ``std * sqrt(2 / pi)``), averaged over the rows."""
        m = np.asarray(mean_abs_errors_deg, np.float64)
        if m.ndim != 2 or m.shape[1] != 3 or m.shape[0] < 1 or not np.all(np.isfinite(m)) or np.any(m < 0):
            raise ValueError(f"mean_abs_errors_deg must be a finite (N, 3) array of numbers >= 0 with N >= 1, "
                             f"got shape {m.shape}")
        return cls(rot_std_deg=tuple(np.sqrt(np.pi / 2) * m.mean(axis=0)))

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> "ErrorModel":
        """Fit to a JSON file ``{"errors_deg": [[roll, pitch, yaw], ...]}`` (optionally with
        ``"translation_errors_mm"``: [[x, y, z], ...]), by :meth:`from_errors`."""
        try:
            with open(path) as f:
                d = json.load(f)
        except OSError as exc:
            raise ValueError(f"{path}: cannot read the error model ({exc.strerror or exc})") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: not a JSON file ({exc})") from None
        if not isinstance(d, dict) or "errors_deg" not in d:
            found = sorted(d) if isinstance(d, dict) else type(d).__name__
            raise ValueError(f"{path}: expected a JSON object with key 'errors_deg', found {found}")
        return cls.from_errors(d["errors_deg"], d.get("translation_errors_mm"))

    @property
    def is_zero(self) -> bool:
        return not any(self.rot_std_deg) and not any(self.trans_std_mm)

    def observe(self, T_world_obj: np.ndarray, key: jax.Array, pose_ids: np.ndarray, step: int) -> np.ndarray:
        """What the planner sees at ``step``: (P, 4, 4) true poses -> (P, 4, 4) perturbed poses.

        ``key`` is :func:`evaluate_poses`'s key; draws depend only on it, the pose ids (P,) and the step.
        """
        z = np.asarray(_standard_normals(jax.random.fold_in(key, NOISE_STREAM), jnp.int32(step),
                                         jnp.asarray(pose_ids, jnp.int32)), np.float64)  # (P, 6)
        d_rpy = np.deg2rad(np.asarray(self.rot_std_deg)) * z[:, :3]
        d_t = 1e-3 * np.asarray(self.trans_std_mm) * z[:, 3:]
        T = np.array(T_world_obj, np.float64, copy=True)
        T[:, :3, :3] = T[:, :3, :3] @ _rpy_to_matrix_np(d_rpy)
        T[:, :3, 3] += d_t
        return T


def _rpy_to_matrix_np(rpy: np.ndarray) -> np.ndarray:
    """(..., 3) roll, pitch, yaw -> (..., 3, 3) ``Rz Ry Rx`` in float64 on the host (as
    :func:`jaxreorient.geometry.rpy_to_matrix`, but independent of JAX's x64 setting)."""
    (cr, cp, cy), (sr, sp, sy) = np.moveaxis(np.cos(rpy), -1, 0), np.moveaxis(np.sin(rpy), -1, 0)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


@jax.jit
def _standard_normals(key, step, pose_ids):
    """(P, 6) float32 standard normals, one independent stream per (step, pose id)."""
    k_step = jax.random.fold_in(key, step)
    return jax.vmap(lambda i: jax.random.normal(jax.random.fold_in(k_step, i), (6,), jnp.float32))(pose_ids)



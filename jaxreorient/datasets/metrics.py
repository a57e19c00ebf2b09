"""The BOP toolkit's pose errors and recalls (BOP Challenge 2019 onwards), implemented from their
definitions (``bop_toolkit_lib`` does not install from the package registry here):

- MSSD (``pose_error.mssd``): the largest distance between the model's points at the estimated
  pose and at the ground truth turned by a symmetry, minimised over the symmetries;
- MSPD (``pose_error.mspd``): the same for the points' projections, pixels;
- symmetries (``misc.get_symmetry_transformations``): the identity, the discrete ones of
  models_info, and each continuous one discretised so that the point farthest from its axis moves
  at most ``max_sym_disc_step`` (0.01) of the diameter per step, combined;
- recall at the thresholds of ``scripts/eval_bop19_pose.py``: MSSD below 0.05, 0.10, ..., 0.50
  of the object's diameter, MSPD below 5, 10, ..., 50 px times ``image width / 640``; the
  average recall is the mean over the thresholds (an image without an estimate counts as wrong).

Units: whatever the points and translations are in (BOP: millimetres), consistently.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "BOP19_MSPD_THRESHOLDS_PX",
    "BOP19_MSSD_THRESHOLDS",
    "MAX_SYM_DISC_STEP",
    "average_recall",
    "mspd",
    "mssd",
    "recalls",
    "rotation_error_deg",
    "symmetry_transforms",
    "translation_error",
]

BOP19_MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
"""MSSD correctness thresholds, fractions of the object's diameter."""
BOP19_MSPD_THRESHOLDS_PX = np.arange(5, 51, 5).astype(np.float64)
"""MSPD correctness thresholds, pixels at an image width of 640 (scaled by width / 640)."""
MAX_SYM_DISC_STEP = 0.01
"""The toolkit's discretisation of continuous symmetries (fraction of the diameter per step)."""


def _axis_rotation(angle: float, axis: np.ndarray) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def symmetry_transforms(model_info: dict, max_sym_disc_step: float = MAX_SYM_DISC_STEP) -> np.ndarray:
    """(S, 4, 4) the object's symmetry transformations (model frame, translations in the model's
    units), identity first, from a models_info.json entry (``symmetries_discrete``: 4x4 row-major
    lists; ``symmetries_continuous``: ``{"axis", "offset"}``)."""
    disc = [np.eye(4)]
    for s in model_info.get("symmetries_discrete", []) or []:
        disc.append(np.asarray(s, np.float64).reshape(4, 4))
    cont = []
    for s in model_info.get("symmetries_continuous", []) or []:
        offset = np.asarray(s.get("offset", [0, 0, 0]), np.float64).reshape(3)
        n = int(np.ceil(np.pi / max_sym_disc_step))
        for i in range(n):
            R = _axis_rotation(i * 2.0 * np.pi / n, np.asarray(s["axis"], np.float64))
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, -R @ offset + offset
            cont.append(T)
    if not cont:
        return np.stack(disc)
    return np.stack([c @ d for d in disc for c in cont])


def _gt_points(R_gt, t_gt, pts, syms) -> np.ndarray:
    """(S, N, 3) the points at the ground truth turned by each symmetry."""
    R_s = np.einsum("ij,sjk->sik", R_gt, syms[:, :3, :3])
    t_s = syms[:, :3, 3] @ R_gt.T + t_gt
    return np.einsum("nk,sik->sni", pts, R_s) + t_s[:, None, :]


def mssd(R_est, t_est, R_gt, t_gt, pts, syms) -> float:
    """Maximum symmetry-aware surface distance: ``min_s max_n |R_est p + t_est - (R_gt (R_s p + t_s) + t_gt)|``.

    Args: R (3, 3), t (3,) estimated and ground truth; pts (N, 3) model points; syms (S, 4, 4)
    (:func:`symmetry_transforms`)."""
    R_est, t_est = np.asarray(R_est, np.float64), np.asarray(t_est, np.float64).reshape(3)
    pts = np.asarray(pts, np.float64)
    est = pts @ R_est.T + t_est
    gt = _gt_points(np.asarray(R_gt, np.float64), np.asarray(t_gt, np.float64).reshape(3), pts, np.asarray(syms))
    return float(np.linalg.norm(gt - est[None], axis=2).max(axis=1).min())


def _project(p: np.ndarray, K: np.ndarray) -> np.ndarray:
    return (p[..., :2] / p[..., 2:3]) * np.diag(K)[:2] + K[:2, 2]


def mspd(R_est, t_est, R_gt, t_gt, K, pts, syms) -> float:
    """Maximum symmetry-aware projection distance (pixels), as :func:`mssd` on the projections by ``K``."""
    R_est, t_est = np.asarray(R_est, np.float64), np.asarray(t_est, np.float64).reshape(3)
    pts, K = np.asarray(pts, np.float64), np.asarray(K, np.float64)
    est = _project(pts @ R_est.T + t_est, K)
    gt = _project(_gt_points(np.asarray(R_gt, np.float64), np.asarray(t_gt, np.float64).reshape(3), pts,
                             np.asarray(syms)), K)
    return float(np.linalg.norm(gt - est[None], axis=2).max(axis=1).min())


def rotation_error_deg(R_est, R_gt) -> float:
    """The angle of ``R_est R_gt^T``, degrees (``pose_error.re``)."""
    c = 0.5 * (np.trace(np.asarray(R_est, np.float64) @ np.asarray(R_gt, np.float64).T) - 1.0)
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def translation_error(t_est, t_gt) -> float:
    """``|t_est - t_gt|`` (``pose_error.te``)."""
    return float(np.linalg.norm(np.asarray(t_est, np.float64).reshape(3) - np.asarray(t_gt, np.float64).reshape(3)))


def recalls(errors, thresholds) -> np.ndarray:
    """(len(thresholds),) the fraction of ``errors`` (NaN or inf: no estimate) strictly below each
    threshold (an estimate is correct when its error is below the threshold)."""
    e = np.asarray(errors, np.float64).reshape(-1)
    th = np.asarray(thresholds, np.float64).reshape(-1)
    if e.size == 0:
        return np.zeros(len(th))
    e = np.where(np.isfinite(e), e, np.inf)
    return (e[None, :] < th[:, None]).mean(axis=1)


def average_recall(errors, thresholds) -> float:
    """The mean of :func:`recalls` over the thresholds (BOP's AR_MSSD, AR_MSPD)."""
    return float(recalls(errors, thresholds).mean())

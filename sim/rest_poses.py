"""The object's physical resting poses beyond S, from settled drops: what a database needs to see
so that an object dropped anywhere on the table can be recognised.

The paper's standing set S lists the poses a task uses; a table holds more (a chair on its side, a
juice box on a narrow face, a watering can on its flank). :func:`rest_poses_beyond_s` drops the
object ``drops`` times (:func:`sim.starts.settled_drops`, cached), takes each settled pose's up
direction in the object frame, groups the directions that lie within ``merge_deg`` of each other,
and keeps every group that is at least ``min_share`` of the drops and lies farther than
``merge_deg`` from every axis of S. Each kept pose is a settled drop itself (the one nearest its
group's mean direction), so it rests on the object's collision geometry as physics put it, not on
its bounding box.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from jaxreorient.geometry import exp_so3_np

__all__ = ["RestPose", "rest_poses_beyond_s"]


@dataclasses.dataclass(frozen=True)
class RestPose:
    """A resting pose of the object that is not in S."""

    T_world_obj: np.ndarray
    """(4, 4) the settled drop that stands for the pose, turned about the table normal so that the
    object's x axis points along the world's x as far as it can, its box centre above the origin."""
    up_obj: np.ndarray
    """(3,) unit: the table normal in the object frame (what S's axes are for its conditions)."""
    share: float
    """Fraction of the drops that came to rest in it."""


def _heading_removed(T_world_obj: np.ndarray, spec) -> np.ndarray:
    """The pose turned about the world z axis through its box centre so that the object's x axis
    (or, when x is vertical, its y axis) points along world x; the box centre above the origin."""
    R = T_world_obj[:3, :3]
    ref = R[:, 0] if np.linalg.norm(R[:2, 0]) > 0.2 else R[:, 1]
    out = np.eye(4)
    out[:3, :3] = exp_so3_np(np.array([0.0, 0.0, -np.arctan2(ref[1], ref[0])])) @ R
    centre_obj = 0.5 * spec.bbox_size
    centre = out[:3, :3] @ centre_obj
    out[:3, 3] = np.array([-centre[0], -centre[1], T_world_obj[2, 3]])
    return out


def rest_poses_beyond_s(obj, drops: int = 100, seed: int = 0, *, min_share: float = 0.03, merge_deg: float = 10.0,
                        cache_folder: str | os.PathLike | None = None, cache_key: str | None = None,
                        progress: bool = False) -> list[RestPose]:
    """The physical resting poses of ``obj`` (a :class:`sim.objects.SimObject`) that S leaves out,
    most frequent first.

    Args:
      drops: settled drops to learn them from (seed ``seed``; cached in ``cache_folder`` under
        ``cache_key`` as :func:`sim.starts.settled_drops` does).
      min_share: a pose is kept when at least this fraction of the drops rest in it.
      merge_deg: up directions within this angle (degrees) are one pose; a pose within it of an
        axis of S is that condition of S.

    Raises:
      ValueError: ``drops`` < 1, ``min_share`` outside (0, 1] or ``merge_deg`` outside (0, 90).
    """
    from sim.starts import settled_drops

    if int(drops) < 1:
        raise ValueError(f"drops must be >= 1, got {drops!r}")
    if not 0.0 < float(min_share) <= 1.0:
        raise ValueError(f"min_share must lie in (0, 1], got {min_share!r}")
    if not 0.0 < float(merge_deg) < 90.0:
        raise ValueError(f"merge_deg must lie in (0, 90) degrees, got {merge_deg!r}")
    spec = obj.spec
    _, T_settled = settled_drops(obj, int(drops), int(seed), cache_folder=cache_folder, cache_key=cache_key,
                                 progress=progress)
    up = T_settled[:, 2, :3]  # (n, 3): row 2 of R_world_obj is the world's z in the object frame
    up = up / np.linalg.norm(up, axis=1, keepdims=True)
    cos_merge = np.cos(np.deg2rad(merge_deg))
    in_s = (up @ spec.standing_axes_obj.T).max(axis=1) >= cos_merge
    left = np.flatnonzero(~in_s)
    out: list[RestPose] = []
    # Greedy grouping, densest direction first: deterministic and enough for the few poses a rigid
    # object has (a continuum, such as a cylinder rolling on its side, comes out as several groups).
    while left.size:
        close = (up[left] @ up[left].T) >= cos_merge  # (k, k)
        centre = int(np.argmax(close.sum(axis=1)))
        members = left[close[centre]]
        mean = up[members].mean(axis=0)
        mean /= np.linalg.norm(mean)
        share = members.size / len(up)
        if share >= min_share:
            rep = members[int(np.argmax(up[members] @ mean))]
            out.append(RestPose(T_world_obj=_heading_removed(T_settled[rep], spec), up_obj=mean, share=float(share)))
        left = left[~close[centre]]
    return sorted(out, key=lambda p: -p.share)

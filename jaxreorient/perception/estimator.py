"""Online pose estimation (paper IV-B, testing): ORB on the image, matching against the database,
EPnP in RANSAC on the 2-D/3-D pairs. Host work (features, matching) in OpenCV, the geometry in JAX."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.perception.database import Database
from jaxreorient.perception.features import DescriptorIndex, MatchConfig, OrbConfig, detect_orb, match_descriptors
from jaxreorient.perception.ransac import PoseStatus, RansacConfig, ransac_epnp

__all__ = ["EstimatorConfig", "EstimateResult", "PoseEstimator"]


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    """Pose estimator settings; the defaults are the paper's where the paper gives them."""

    orb: OrbConfig = OrbConfig()
    """ORB on the test image."""
    match: MatchConfig = MatchConfig()
    """Descriptor matching (FLANN LSH by default)."""
    ransac: RansacConfig = RansacConfig()
    """EPnP-in-RANSAC (paper: 1000 iterations, 2.5 px, 0.95 confidence, 12 correspondences)."""
    max_correspondences: int = 1024
    """Correspondences are padded (or cut, keeping the best matches) to this many, so one
    compiled RANSAC serves every frame."""
    seed: int = 0
    """Seed of the RANSAC key when none is passed."""

    def __post_init__(self) -> None:
        if int(self.max_correspondences) < 12:
            raise ValueError(f"max_correspondences must be >= 12, got {self.max_correspondences!r}")


@dataclasses.dataclass(frozen=True)
class EstimateResult:
    """The object's pose in the camera frame, with what it took to get it."""

    T_cam_obj: np.ndarray
    """(4, 4) estimated pose (identity when not found)."""
    ok: bool
    """Whether a pose was found."""
    status: PoseStatus
    """Why not, when not found."""
    num_keypoints: int
    """ORB keypoints in the image."""
    num_matches: int
    """2-D/3-D correspondences after matching."""
    num_inliers: int
    """RANSAC inliers."""
    timings_ms: dict[str, float]
    """Wall time per stage: ``orb``, ``match``, ``ransac``, ``total`` (milliseconds)."""

    @property
    def R(self) -> np.ndarray:
        """(3, 3) the paper's R_CE."""
        return self.T_cam_obj[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.T_cam_obj[:3, 3]


class PoseEstimator:
    """Estimate an object's pose from images against one :class:`Database`."""

    def __init__(self, database: Database, config: EstimatorConfig | None = None):
        self.database = database
        self.config = config if config is not None else EstimatorConfig()
        self.index = DescriptorIndex(database.descriptors, self.config.match)
        self._calls = 0

    def _correspondences(self, image: np.ndarray):
        cfg = self.config
        t0 = time.perf_counter()
        points_px, desc = detect_orb(image, cfg.orb)
        t1 = time.perf_counter()
        q_idx, db_idx = match_descriptors(self.index, desc, self.database.points_obj, cfg.match)
        t2 = time.perf_counter()
        N = int(cfg.max_correspondences)
        if len(q_idx) > N:  # keep the N closest descriptor matches
            d = np.count_nonzero(np.unpackbits(desc[q_idx] ^ self.database.descriptors[db_idx], axis=1), axis=1)
            order = np.argsort(d, kind="stable")[:N]
            q_idx, db_idx = q_idx[order], db_idx[order]
        px = np.zeros((N, 2), np.float64)
        obj = np.zeros((N, 3), np.float64)
        mask = np.zeros(N, bool)
        M = len(q_idx)
        px[:M] = points_px[q_idx]
        obj[:M] = self.database.points_obj[db_idx]
        mask[:M] = True
        return px, obj, mask, len(points_px), M, {"orb": 1e3 * (t1 - t0), "match": 1e3 * (t2 - t1)}

    def _key(self, key):
        if key is None:
            key = jax.random.fold_in(jax.random.key(self.config.seed), self._calls)
        self._calls += 1
        return key

    def estimate(self, image: np.ndarray, K: np.ndarray, key: jax.Array | None = None) -> EstimateResult:
        """Estimate ``T_cam_obj`` from one (H, W, 3) uint8 image taken with intrinsics ``K`` (3, 3)."""
        return self.estimate_batch([image], K, key=key)[0]

    def estimate_batch(self, images, K: np.ndarray, key: jax.Array | None = None) -> list[EstimateResult]:
        """Estimate poses from many images (one camera ``K``); RANSAC runs on all of them in one call."""
        K = np.asarray(K, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
        images = list(images)
        if not images:
            return []
        t_start = time.perf_counter()
        corr = [self._correspondences(img) for img in images]
        px = np.stack([c[0] for c in corr])
        obj = np.stack([c[1] for c in corr])
        mask = np.stack([c[2] for c in corr])
        keys = jax.random.split(self._key(key), len(images))
        t0 = time.perf_counter()
        est = ransac_epnp(jnp.asarray(obj), jnp.asarray(px), jnp.asarray(K), keys, self.config.ransac, mask=jnp.asarray(mask))
        est = jax.tree_util.tree_map(np.asarray, est)
        t_ransac = 1e3 * (time.perf_counter() - t0) / len(images)
        total = 1e3 * (time.perf_counter() - t_start) / len(images)
        out = []
        for i, c in enumerate(corr):
            ok = bool(est.ok[i])
            T = np.eye(4)
            if ok:
                T[:3, :3] = est.R[i]
                T[:3, 3] = est.t[i]
            out.append(EstimateResult(
                T_cam_obj=T, ok=ok, status=PoseStatus(int(est.status[i])), num_keypoints=int(c[3]),
                num_matches=int(c[4]), num_inliers=int(est.num_inliers[i]),
                timings_ms={**c[5], "ransac": t_ransac, "total": total},
            ))
        return out

"""Online pose estimation (paper IV-B, testing): ORB on the image, matching against the database,
EPnP in RANSAC on the 2-D/3-D pairs. Host work (features, matching) in OpenCV, the geometry in JAX."""

from __future__ import annotations

import dataclasses
import time

import cv2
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
    coarse_views: int = 2
    """Coarse-to-fine matching: vote for the ``coarse_views`` database views that share the most
    features with the image (against a per-view subsample of the database), then match the image
    against those views alone, with the ratio test applied per view. 0 matches against the whole
    database at once, as the paper does (slower: every database descriptor is a candidate)."""
    coarse_per_view: int = 32
    """Descriptors per view in the coarse (voting) index."""
    max_correspondences: int = 1024
    """Correspondences are padded (or cut, keeping the best matches) to this many, so one
    compiled RANSAC serves every frame."""
    seed: int = 0
    """Seed of the RANSAC key when none is passed."""

    def __post_init__(self) -> None:
        if int(self.coarse_views) < 0 or int(self.coarse_per_view) < 1:
            raise ValueError(f"coarse_views must be >= 0 and coarse_per_view >= 1, got {self.coarse_views}, {self.coarse_per_view}")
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
        self._calls = 0
        cfg = self.config
        if cfg.coarse_views == 0:
            self.index = DescriptorIndex(database.descriptors, cfg.match)
        else:
            # Coarse index: an even subsample of every view; fine matching runs per view (exact Hamming).
            V = len(database.T_cam_obj_views)
            order = np.argsort(database.view_index, kind="stable")
            starts = np.searchsorted(database.view_index[order], np.arange(V + 1))
            self._view_entries = [order[starts[v]:starts[v + 1]] for v in range(V)]
            picks = [e[np.linspace(0, len(e) - 1, min(len(e), cfg.coarse_per_view)).astype(int)] if len(e) else e
                     for e in self._view_entries]
            self._coarse_entries = np.concatenate(picks) if picks else np.zeros(0, np.int64)
            self.index = DescriptorIndex(database.descriptors[self._coarse_entries], cfg.match)
            self._bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)

    def _match(self, desc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Query indices and database indices of the accepted matches."""
        cfg = self.config
        db = self.database
        if cfg.coarse_views == 0:
            return match_descriptors(self.index, desc, db.points_obj, cfg.match)
        if len(desc) == 0 or len(self._coarse_entries) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        nn, dist = self.index.knn(desc, 1)
        good = (nn[:, 0] >= 0) & (dist[:, 0] <= cfg.match.max_distance)
        votes = np.bincount(db.view_index[self._coarse_entries[nn[good, 0]]], minlength=len(db.T_cam_obj_views))
        top = np.argsort(-votes, kind="stable")[: cfg.coarse_views]
        top = top[votes[top] > 0]
        best_d = np.full(len(desc), np.inf)
        best_db = np.full(len(desc), -1, np.int64)
        for v in top:
            entries = self._view_entries[v]
            if len(entries) < 2:
                continue
            for q, row in enumerate(self._bf.knnMatch(desc, db.descriptors[entries], k=2)):
                if len(row) < 2:
                    continue
                m, m2 = row
                if m.distance <= cfg.match.max_distance and m.distance < cfg.match.ratio * m2.distance and m.distance < best_d[q]:
                    best_d[q] = m.distance
                    best_db[q] = entries[m.trainIdx]
        q_idx = np.flatnonzero(best_db >= 0)
        return q_idx, best_db[q_idx]

    def _correspondences(self, image: np.ndarray):
        cfg = self.config
        t0 = time.perf_counter()
        points_px, desc = detect_orb(image, cfg.orb)
        t1 = time.perf_counter()
        q_idx, db_idx = self._match(desc)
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

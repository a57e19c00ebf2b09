"""Online pose estimation (paper IV-B, testing): ORB on the image, matching against the database,
EPnP in RANSAC on the 2-D/3-D pairs. Host work (features, matching) in OpenCV, the geometry in JAX."""

from __future__ import annotations

import dataclasses
import functools
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient._jax_setup import full_precision, x64
from jaxreorient.perception.database import Database
from jaxreorient.perception.features import (
    DescriptorIndex,
    MatchConfig,
    OrbConfig,
    descriptor_words,
    detect_orb,
    hamming_distances,
    match_descriptors,
    popcount_word_bits,
    texture_roi,
)
from jaxreorient.perception.epnp import check_intrinsic_values
from jaxreorient.perception.ransac import PoseStatus, RansacConfig, ransac_single_program

__all__ = ["EstimatorConfig", "EstimateResult", "PoseEstimator", "check_image", "check_camera_matrix", "MIN_IMAGE_PX"]

MIN_IMAGE_PX = 64
"""Smallest image side the estimator takes, pixels: ORB finds no keypoint within 31 px of an
image's border (and OpenCV's ORB fails outright on a side of 1 px)."""


def check_image(image, name: str = "image") -> np.ndarray:
    """``image`` as an (H, W) or (H, W, 3) uint8 array with both sides at least
    :data:`MIN_IMAGE_PX`, or a ``ValueError`` naming ``name`` and what is wrong."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(f"{name} must be (H, W) or (H, W, 3) uint8, got {img.shape} {img.dtype}")
    H, W = img.shape[:2]
    if min(H, W) < MIN_IMAGE_PX:
        raise ValueError(f"{name} is {W} x {H} pixels; the pose estimator needs at least {MIN_IMAGE_PX} x "
                         f"{MIN_IMAGE_PX} (ORB finds no features within 31 px of the border)")
    return img


def check_camera_matrix(K) -> np.ndarray:
    """``K`` as a float64 (3, 3) pinhole matrix, or a ``ValueError`` saying what is wrong with it:
    its shape, NaN or inf entries, or its layout (positive focal lengths, last row [0, 0, 1])."""
    try:
        K = np.asarray(K, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"K must be a (3, 3) matrix of numbers, got {K!r}") from None
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError(f"K must be finite, got {K.tolist()}")
    check_intrinsic_values(K)  # positive focal lengths, last row [0, 0, 1]
    return K


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    """Pose estimator settings; the defaults are the paper's where the paper gives them."""

    orb: OrbConfig = OrbConfig()
    """ORB on the test image."""
    match: MatchConfig = MatchConfig()
    """Descriptor matching (FLANN LSH by default)."""
    ransac: RansacConfig = RansacConfig(refits=0, refine=True, refine_iters=5, minimal_solver="p3p", fit="lm")
    """RANSAC with the paper's settings (1000 iterations, 2.5 px, 0.95 confidence, 12
    correspondences); beyond the paper, P3P hypotheses and, instead of EPnP on the consensus set,
    Levenberg–Marquardt on it from the best hypothesis and again on the re-scored inliers (at most
    5 steps each): more accurate than EPnP alone and, on one CPU core, faster than EPnP hypotheses
    and fit at the same error (``docs/benchmarks.md``, pose estimation and single frame).
    ``RansacConfig()`` is the paper's EPnP alone."""
    coarse_views: int = 2
    """Coarse-to-fine matching: vote for the ``coarse_views`` database views that share the most
    features with the image (against a per-view subsample of the database), then match the image
    against those views alone, with the ratio test applied per view. 0 matches against the whole
    database at once, as the paper does (slower: every database descriptor is a candidate)."""
    coarse_per_view: int = 32
    """Descriptors per view in the coarse (voting) index."""
    vote_stride: int = 2
    """``matcher="jax"``: in the first attempt every ``vote_stride``-th image descriptor votes
    (the fine stage matches them all), which halves the queries that vote; the second attempt
    (``retry_*``) lets all vote, so the tilted views that need every vote get them."""
    matcher: str = "jax"
    """Coarse-to-fine matching on ``"jax"``: voting and per-view matching by exact brute-force
    Hamming distance in one compiled JAX program (on an accelerator it runs there); ``"opencv"``:
    voting with a :class:`DescriptorIndex` (``match.method``, FLANN LSH by default, the paper's
    matcher) and per-view matching with OpenCV's brute-force matcher, which is slower
    (``docs/benchmarks.md``, pose estimation). Both apply the same ratio test per view; with
    ``coarse_views=0`` matching is always the paper's (``match.method`` against the whole database)."""
    match_word_bits: int = 0
    """``matcher="jax"``: the width (32 or 64 bits) of the descriptor words whose popcounts give
    the Hamming distances; 0: :func:`jaxreorient.perception.features.popcount_word_bits` chooses
    by the CPU (64 where it has no vector popcount instruction). The matches are the same."""
    roi: str = "texture"
    """``"texture"``: ORB on the box around the image's textured region only
    (:func:`jaxreorient.perception.features.texture_roi`; the object on an untextured table), and
    on the whole image again when no pose is found that way; ``"none"``: the whole image."""
    roi_margin_px: int = 40
    """Pixels added around the textured region (ORB drops keypoints within 31 px of a crop's edge)."""
    retry_min_inliers: int = 150
    """Coarse-to-fine only: a pose with fewer inliers than this (a view unlike every database
    view, e.g. the object tilted between two resting poses, as at Table I's P4/P5) is estimated
    again with ``retry_coarse_views`` views matched, and the result with more inliers is kept;
    0: never. Upright views of a 1024 px image have far more inliers and never pay for it; on the
    tilted positions the retry lowers the mean error (both in ``docs/benchmarks.md``, pose
    estimation)."""
    retry_coarse_views: int = 4
    """Views matched in that second attempt."""
    max_correspondences: int = 1024
    """Correspondences are padded (or cut, keeping the best matches) to this many, so one
    compiled RANSAC serves every frame."""
    seed: int = 0
    """Seed of the RANSAC key when none is passed."""

    def __post_init__(self) -> None:
        if self.matcher not in ("jax", "opencv"):
            raise ValueError(f"matcher must be 'jax' or 'opencv', got {self.matcher!r}")
        if self.roi not in ("texture", "none"):
            raise ValueError(f"roi must be 'texture' or 'none', got {self.roi!r}")
        if int(self.roi_margin_px) < 0:
            raise ValueError(f"roi_margin_px must be >= 0, got {self.roi_margin_px!r}")
        if self.match_word_bits not in (0, 32, 64):
            raise ValueError(f"match_word_bits must be 0 (by the CPU), 32 or 64, got {self.match_word_bits!r}")
        if int(self.vote_stride) < 1:
            raise ValueError(f"vote_stride must be >= 1, got {self.vote_stride!r}")
        if int(self.retry_min_inliers) < 0 or int(self.retry_coarse_views) < 1:
            raise ValueError("retry_min_inliers must be >= 0 and retry_coarse_views >= 1, got "
                             f"{self.retry_min_inliers!r}, {self.retry_coarse_views!r}")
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


_ROWS = 32
"""Database entries per step of the matcher's running minimum; the coarse entries and every view's
entries are padded to a multiple of it."""


def _nearest(words: jax.Array, valid: jax.Array, query_words_t: jax.Array, stride: int, big,
             second: bool) -> tuple[jax.Array, jax.Array | None]:
    """The smallest (and, with ``second``, second-smallest) packed ``distance * stride + index``
    key of each query over a set of database entries.

    Args:
      words: (M, W) uint32 or uint64 entry words (W = 8 or 4), M a multiple of ``_ROWS``;
        valid: (M,) bool.
      query_words_t: (W, Q) the query words, transposed and contiguous.

    Returns:
      k1, k2: (Q,) int32 (``big`` where there are fewer valid entries; k2 None without ``second``).
    """
    M, Q = words.shape[0], query_words_t.shape[1]
    blocks_w = words.reshape(M // _ROWS, _ROWS, words.shape[1])
    blocks_v = valid.reshape(M // _ROWS, _ROWS)
    rows = jnp.arange(_ROWS, dtype=jnp.int32)

    # A running (first, second) minimum over blocks of rows: one pass over the distances. Two
    # reductions over the (M, Q) keys (min, then min of the rest) cost twice the popcounts, fused
    # or materialised, and XLA's variadic reduce does not vectorise on the CPU; one jnp.min over
    # all rows is slower than this loop too (docs/benchmarks.md, single frame).
    def block(i, carry):
        k1, k2 = carry
        # int32 whatever JAX's x64 flag (64-bit words trace under it; the loop index is int64 then).
        first = i.astype(jnp.int32) * _ROWS
        key = jnp.where(blocks_v[i][:, None], hamming_distances(blocks_w[i], query_words_t) * stride
                        + (first + rows)[:, None], big)
        for r in range(_ROWS):
            if second:
                k2 = jnp.minimum(k2, jnp.maximum(k1, key[r]))
            k1 = jnp.minimum(k1, key[r])
        return k1, k2

    init = (jnp.full((Q,), big, jnp.int32), jnp.full((Q,), big, jnp.int32) if second else jnp.zeros((), jnp.int32))
    k1, k2 = jax.lax.fori_loop(0, M // _ROWS, block, init)
    return k1, (k2 if second else None)


def _pad_rows(n: int) -> int:
    return max(_ROWS, -(-n // _ROWS) * _ROWS)


@functools.partial(jax.jit, static_argnames=("top_views",))
def _coarse_to_fine(query_words_t, query_valid, vote_words_t, vote_valid, coarse_words, coarse_valid, coarse_view,
                    view_words, view_valid, ratio, max_distance, *, top_views: int):
    """Coarse-to-fine matching of one image's descriptors against the database, in one program.

    Args:
      query_words_t: (W, Q) query descriptor words (uint32, W = 8, or uint64, W = 4, traced with
        JAX's x64 flag), transposed; query_valid: (Q,) bool.
      vote_words_t: (W, P) the queries that vote (a contiguous subset); vote_valid: (P,) bool.
      coarse_words: (C, W) words of the voting subsample, padded to a multiple of ``_ROWS``;
        coarse_valid: (C,) bool; coarse_view: (C,) int32 their views.
      view_words: (V, M, W) every view's words, padded to M (a multiple of ``_ROWS``);
        view_valid: (V, M) bool.
      ratio, max_distance: the ratio test and the largest Hamming distance (traced).

    Returns:
      ``view`` (Q,) int32 the view of each query's match (-1: none) and ``slot`` (Q,) int32 its
      index among that view's entries.
    """
    V, M = view_valid.shape
    C = coarse_words.shape[0]
    big = jnp.int32(2**31 - 1)
    # Pack (distance, index) into one int32 so a single min finds both (distance <= 256).
    stride_c = 1 << max(1, (C - 1).bit_length())
    stride_m = 1 << max(1, (M - 1).bit_length())
    # Votes: the coarse entry nearest each voter, if close enough, votes for its view.
    k, _ = _nearest(coarse_words, coarse_valid, vote_words_t, stride_c, big, second=False)
    good = vote_valid & (k < big) & ((k // stride_c) <= max_distance)
    votes = jax.ops.segment_sum(good.astype(jnp.int32), coarse_view[jnp.where(good, k % stride_c, 0)], num_segments=V)
    # The most-voted views, ties to the lower index (as a stable sort would); none without votes.
    _, top = jax.lax.top_k(votes * V + (V - 1 - jnp.arange(V, dtype=jnp.int32)), top_views)
    top_ok = votes[top] > 0
    # Fine: each top view's two nearest entries per query, the ratio test per view.
    k1, k2 = jax.vmap(functools.partial(_nearest, stride=stride_m, big=big, second=True), in_axes=(0, 0, None))(
        view_words[top], view_valid[top], query_words_t)  # (T, Q)
    d1, d2 = k1 // stride_m, k2 // stride_m
    ok = ((k1 < big) & (k2 < big) & (d1 <= max_distance) & (d1.astype(jnp.float32) < ratio * d2.astype(jnp.float32))
          & query_valid[None, :] & top_ok[:, None])
    d1 = jnp.where(ok, d1, 1 << 20)
    t = jnp.argmin(d1, axis=0)  # the view with the closest accepted match; ties: the better-voted
    q = jnp.arange(d1.shape[1], dtype=jnp.int32)
    found = d1[t, q] < (1 << 20)
    return jnp.where(found, top[t], -1).astype(jnp.int32), (k1[t, q] % stride_m).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=("n",))
def _split_keys(key: jax.Array, *, n: int) -> jax.Array:
    return jax.random.split(key, n)


@functools.partial(jax.jit, static_argnames=("seed", "n"))
def _call_keys(calls: jax.Array, *, seed: int, n: int) -> jax.Array:
    # One program for what were three eager dispatches per frame (key, fold_in, split); the seed
    # static as it was a Python int before (any int jax.random.key takes), one per estimator.
    return jax.random.split(jax.random.fold_in(jax.random.key(seed), calls), n)


class PoseEstimator:
    """Estimate an object's pose from images against one :class:`Database`."""

    def __init__(self, database: Database, config: EstimatorConfig | None = None):
        self.database = database
        self.config = config if config is not None else EstimatorConfig()
        self._calls = 0
        cfg = self.config
        if cfg.coarse_views == 0:
            self.index = DescriptorIndex(database.descriptors, cfg.match)
            return
        # Coarse index: an even subsample of every view; fine matching runs per view (exact Hamming).
        V = len(database.T_cam_obj_views)
        order = np.argsort(database.view_index, kind="stable")
        starts = np.searchsorted(database.view_index[order], np.arange(V + 1))
        self._view_entries = [order[starts[v]:starts[v + 1]] for v in range(V)]
        picks = [e[np.linspace(0, len(e) - 1, min(len(e), cfg.coarse_per_view)).astype(int)] if len(e) else e
                 for e in self._view_entries]
        self._coarse_entries = np.concatenate(picks) if picks else np.zeros(0, np.int64)
        if cfg.matcher == "opencv":
            self.index = DescriptorIndex(database.descriptors[self._coarse_entries], cfg.match)
            self._bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)
            return
        # The database on the device once: coarse words, every view's words padded to M.
        self._word_bits = int(cfg.match_word_bits) or popcount_word_bits()
        bits = self._word_bits
        M = _pad_rows(max((len(e) for e in self._view_entries), default=1))
        words = np.zeros((V, M, 256 // bits), np.uint32 if bits == 32 else np.uint64)
        valid = np.zeros((V, M), bool)
        self._slot_entry = np.zeros((V, M), np.int64)
        for v, e in enumerate(self._view_entries):
            words[v, : len(e)] = descriptor_words(database.descriptors[e], bits)
            valid[v, : len(e)] = True
            self._slot_entry[v, : len(e)] = e
        C = len(self._coarse_entries)
        coarse_words = np.zeros((_pad_rows(C), words.shape[2]), words.dtype)
        coarse_words[:C] = descriptor_words(database.descriptors[self._coarse_entries], bits)
        coarse_view = np.zeros(len(coarse_words), np.int32)
        coarse_view[:C] = database.view_index[self._coarse_entries]
        with x64(bits == 64):  # without the flag JAX would cut uint64 words to 32 bits
            self._view_words, self._view_valid = jnp.asarray(words), jnp.asarray(valid)
            self._coarse_words, self._coarse_view = jnp.asarray(coarse_words), jnp.asarray(coarse_view)
            self._coarse_valid = jnp.asarray(np.arange(len(coarse_words)) < C)
        self._top_views = min(int(cfg.coarse_views), V)
        # Queries padded to one count so a single program serves every frame.
        self._q_pad = max(1, int(cfg.orb.num_features))

    def _match(self, desc: np.ndarray, top_views: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Query indices and database indices of the accepted matches (``top_views``: views
        matched in the fine stage; None: ``config.coarse_views``, and the first attempt's votes)."""
        cfg = self.config
        db = self.database
        if cfg.coarse_views == 0:
            return match_descriptors(self.index, desc, db.points_obj, cfg.match)
        if len(desc) == 0 or len(self._coarse_entries) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        V = len(db.T_cam_obj_views)
        stride = int(cfg.vote_stride) if top_views is None else 1
        top_views = min(int(cfg.coarse_views if top_views is None else top_views), V)
        if cfg.matcher == "jax":
            return self._match_jax(desc, top_views, stride)
        nn, dist = self.index.knn(desc, 1)
        good = (nn[:, 0] >= 0) & (dist[:, 0] <= cfg.match.max_distance)
        votes = np.bincount(db.view_index[self._coarse_entries[nn[good, 0]]], minlength=V)
        top = np.argsort(-votes, kind="stable")[:top_views]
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

    def _match_jax(self, desc: np.ndarray, top_views: int, vote_stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        Q = len(desc)
        q_pad = max(self._q_pad, Q)
        bits = self._word_bits
        words_t = np.zeros((256 // bits, q_pad), np.uint32 if bits == 32 else np.uint64)
        words_t[:, :Q] = descriptor_words(desc, bits).T
        valid = np.zeros(q_pad, bool)
        valid[:Q] = True
        # Voters as their own contiguous array: a strided slice inside the program keeps XLA from
        # vectorising the vote's popcounts (1.5x slower).
        vote_t, vote_valid = np.ascontiguousarray(words_t[:, ::vote_stride]), np.ascontiguousarray(valid[::vote_stride])
        with x64(bits == 64):
            view, slot = _coarse_to_fine(words_t, valid, vote_t, vote_valid, self._coarse_words, self._coarse_valid,
                                         self._coarse_view, self._view_words, self._view_valid,
                                         np.float32(cfg.match.ratio), np.int32(cfg.match.max_distance),
                                         top_views=top_views)
        view, slot = np.asarray(view)[:Q], np.asarray(slot)[:Q]
        q_idx = np.flatnonzero(view >= 0)
        return q_idx, self._slot_entry[view[q_idx], slot[q_idx]]

    def _detect(self, image: np.ndarray, use_roi: bool = True):
        """ORB keypoints (N, 2), descriptors (N, 32), whether a crop was used, and the time (ms)."""
        t0 = time.perf_counter()
        img = check_image(image)
        gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        box = None
        if use_roi and self.config.roi == "texture":
            box = texture_roi(gray, margin_px=int(self.config.roi_margin_px))
            if box is not None and (box[2] - box[0]) * (box[3] - box[1]) >= 0.8 * gray.size:
                box = None  # nearly the whole image: no gain
        points_px, desc = detect_orb(gray, self.config.orb, roi=box)
        return points_px, desc, box is not None, 1e3 * (time.perf_counter() - t0)

    def _pairs(self, points_px: np.ndarray, desc: np.ndarray, top_views: int | None = None):
        """Matched 2-D/3-D pairs padded to ``max_correspondences``: px, obj, mask, count, time (ms)."""
        t0 = time.perf_counter()
        q_idx, db_idx = self._match(desc, top_views)
        N = int(self.config.max_correspondences)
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
        return px, obj, mask, M, 1e3 * (time.perf_counter() - t0)

    def correspondences(self, image: np.ndarray, use_roi: bool = True):
        """The 2-D/3-D pairs :meth:`estimate` would hand to RANSAC for one (H, W, 3) or (H, W) uint8
        image (first attempt only; ``use_roi=False``: ORB on the whole image).

        Returns:
          ``px`` (N, 2) float64 pixels, ``obj`` (N, 3) float64 metres (object frame), ``mask`` (N,)
          bool (false for padding; N = ``config.max_correspondences``), the number of keypoints,
          the number of matches, and the stage times ``{"orb", "match"}`` in milliseconds.
        """
        points_px, desc, _, t_orb = self._detect(image, use_roi)
        px, obj, mask, M, t_match = self._pairs(points_px, desc)
        return px, obj, mask, len(points_px), M, {"orb": t_orb, "match": t_match}

    def _keys(self, key, n: int) -> jax.Array:
        """(n,) RANSAC keys: split from ``key``, or from the seed and the call count when None."""
        calls = self._calls
        self._calls += 1
        if key is None:
            return _call_keys(np.uint32(calls), seed=int(self.config.seed), n=n)
        return _split_keys(key, n=n)

    @full_precision
    def estimate(self, image: np.ndarray, K: np.ndarray, key: jax.Array | None = None) -> EstimateResult:
        """Estimate ``T_cam_obj`` from one (H, W, 3) uint8 image taken with intrinsics ``K`` (3, 3).

        Raises:
          ValueError: an image that is not (H, W) or (H, W, 3) uint8 or is smaller than
            :data:`MIN_IMAGE_PX` on a side (:func:`check_image`), or a ``K`` of the wrong shape,
            with NaN or inf, or not a pinhole matrix (:func:`check_camera_matrix`). Failure to
            find the object is not an error: ``ok`` is False and ``status`` says why.
        """
        K = check_camera_matrix(K)
        return self.estimate_batch([check_image(image)], K, key=key)[0]

    def _ransac(self, frames, K, keys):
        # The arrays are ours (shapes, dtypes, a finite K checked by the caller): the compiled
        # single-program RANSAC directly, without ransac_epnp's validation and reshapes
        # (a dozen small dispatches, which cost a CPU noticeable time per frame; docs/benchmarks.md).
        # numpy arrays straight into the program (each jnp.asarray is a dispatch of its own).
        dtype = np.dtype(jnp.result_type(float))
        est = ransac_single_program(
            np.stack([f["obj"] for f in frames]).astype(dtype), np.stack([f["px"] for f in frames]).astype(dtype),
            np.asarray(K, dtype), keys, np.stack([f["mask"] for f in frames]), self.config.ransac)
        return jax.tree_util.tree_map(np.array, est)  # writable copies (a second attempt fills rows in)

    def _attempt(self, frames, idx, K, keys, est, redo):
        """Re-estimate frames ``idx`` with ``redo(frame) -> frame`` and keep, per frame, the
        attempt with more inliers (a failed pose counts as none)."""
        if not idx:
            return
        new = [redo(frames[i]) for i in idx]
        t0 = time.perf_counter()
        est2 = self._ransac(new, K, keys[np.asarray(idx)])
        t_ransac = 1e3 * (time.perf_counter() - t0) / len(idx)
        for j, i in enumerate(idx):
            old, n = frames[i], new[j]
            for stage in ("orb", "match"):
                n["times"][stage] = old["times"][stage] + n["times"].get(stage, 0.0)
            n["times"]["ransac"] = old["times"]["ransac"] + t_ransac
            better = bool(est2.ok[j]) and (not bool(est.ok[i]) or est2.num_inliers[j] > est.num_inliers[i])
            if better:
                frames[i] = n
                for f in dataclasses.fields(est):
                    getattr(est, f.name)[i] = getattr(est2, f.name)[j]
            else:
                old["times"] = n["times"]

    @full_precision
    def estimate_batch(self, images, K: np.ndarray, key: jax.Array | None = None) -> list[EstimateResult]:
        """Estimate poses from many images (one camera ``K``); RANSAC runs on all of them in one call.

        Second attempts, for the frames that need them (their timings include every attempt):
        with ``config.roi == "texture"`` a frame whose cropped features give no pose is estimated
        again from the whole image; with coarse-to-fine matching a pose with fewer than
        ``config.retry_min_inliers`` inliers is estimated again against ``retry_coarse_views`` views."""
        cfg = self.config
        K = check_camera_matrix(K)
        images = [check_image(img, f"images[{i}]") for i, img in enumerate(images)]
        if not images:
            return []
        t_start = time.perf_counter()
        frames = []
        for img in images:
            points_px, desc, cropped, t_orb = self._detect(img)
            px, obj, mask, M, t_match = self._pairs(points_px, desc)
            frames.append({"points_px": points_px, "desc": desc, "cropped": cropped, "px": px, "obj": obj,
                           "mask": mask, "matches": M, "times": {"orb": t_orb, "match": t_match}})
        keys = self._keys(key, len(images))
        t0 = time.perf_counter()
        est = self._ransac(frames, K, keys)
        t_ransac = 1e3 * (time.perf_counter() - t0) / len(images)
        for f in frames:
            f["times"]["ransac"] = t_ransac

        def whole_image(i):
            def redo(f):
                points_px, desc, _, t_orb = self._detect(images[i], use_roi=False)
                px, obj, mask, M, t_match = self._pairs(points_px, desc)
                return {"points_px": points_px, "desc": desc, "cropped": False, "px": px, "obj": obj, "mask": mask,
                        "matches": M, "times": {"orb": t_orb, "match": t_match}}
            return redo

        # The crop lost the object (or part of it): the whole image, as without a crop.
        for i in [i for i, f in enumerate(frames) if f["cropped"] and not bool(est.ok[i])]:
            self._attempt(frames, [i], K, keys, est, whole_image(i))

        def more_views(f):
            px, obj, mask, M, t_match = self._pairs(f["points_px"], f["desc"], cfg.retry_coarse_views)
            return {**f, "px": px, "obj": obj, "mask": mask, "matches": M, "times": {"match": t_match}}

        if cfg.coarse_views > 0 and cfg.retry_coarse_views > cfg.coarse_views and cfg.retry_min_inliers > 0:
            weak = [i for i in range(len(frames)) if int(est.num_inliers[i]) < cfg.retry_min_inliers]
            self._attempt(frames, weak, K, keys, est, more_views)
        total = 1e3 * (time.perf_counter() - t_start) / len(images)
        out = []
        for i, f in enumerate(frames):
            ok = bool(est.ok[i])
            T = np.eye(4)
            if ok:
                T[:3, :3] = est.R[i]
                T[:3, 3] = est.t[i]
            out.append(EstimateResult(
                T_cam_obj=T, ok=ok, status=PoseStatus(int(est.status[i])), num_keypoints=len(f["points_px"]),
                num_matches=int(f["matches"]), num_inliers=int(est.num_inliers[i]),
                timings_ms={"orb": f["times"]["orb"], "match": f["times"]["match"], "ransac": f["times"]["ransac"],
                            "total": total},
            ))
        return out

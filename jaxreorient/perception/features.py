"""Host-side image features (OpenCV): ORB keypoints and descriptors, FLANN LSH and brute-force
Hamming k-nearest-neighbour matching, and a ratio test that knows the database is multi-view.

A keypoint of the object shows up in many database views taken 5 degrees apart, with nearly
the same descriptor each time. The classic ratio test (best vs second-best neighbour) would then
reject exactly the good matches, because the runner-up is the *same* surface point seen from the
next view. :func:`match_descriptors` therefore compares the best neighbour with the best one whose
3-D point lies farther than ``same_point_m`` from it (a different surface point).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import platform

import cv2
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["OrbConfig", "MatchConfig", "detect_orb", "texture_roi", "DescriptorIndex", "match_descriptors",
           "descriptor_words", "hamming_distances", "popcount_word_bits"]


@dataclasses.dataclass(frozen=True)
class OrbConfig:
    """ORB detector settings (OpenCV ``ORB_create``)."""

    num_features: int = 1000
    """Keypoints kept per image (the strongest by Harris score)."""
    scale_factor: float = 1.2
    """Pyramid decimation ratio."""
    num_levels: int = 8
    """Pyramid levels."""
    fast_threshold: int = 12
    """FAST corner threshold (intensity units)."""

    def __post_init__(self) -> None:
        if int(self.num_features) < 1:
            raise ValueError(f"num_features must be >= 1, got {self.num_features!r}")
        if not self.scale_factor > 1.0:
            raise ValueError(f"scale_factor must be > 1, got {self.scale_factor!r}")
        if int(self.num_levels) < 1:
            raise ValueError(f"num_levels must be >= 1, got {self.num_levels!r}")

    def create(self) -> cv2.ORB:
        """A new OpenCV ORB detector with these settings (:func:`detect_orb` keeps one per config)."""
        return cv2.ORB_create(
            nfeatures=int(self.num_features), scaleFactor=float(self.scale_factor), nlevels=int(self.num_levels),
            fastThreshold=int(self.fast_threshold),
        )


@dataclasses.dataclass(frozen=True)
class MatchConfig:
    """Descriptor matching settings."""

    method: str = "flann"
    """``"flann"`` (FLANN LSH, the paper's choice) or ``"bruteforce"`` (exact Hamming)."""
    ratio: float = 0.8
    """Lowe's ratio test: keep a match when best distance < ratio x runner-up distance."""
    k: int = 8
    """Neighbours retrieved per query (the runner-up is searched among them)."""
    same_point_m: float = 0.01
    """Neighbours whose 3-D points lie closer than this to the best one's count as the same
    surface point seen from another view, and are skipped when finding the runner-up (metres)."""
    max_distance: int = 80
    """Matches with a Hamming distance above this are dropped (bits out of 256)."""
    lsh_tables: int = 6
    """FLANN LSH: number of hash tables."""
    lsh_key_bits: int = 12
    """FLANN LSH: key size in bits."""
    lsh_multi_probe: int = 1
    """FLANN LSH: multi-probe level."""
    flann_checks: int = 50
    """FLANN search: leaves to check."""

    def __post_init__(self) -> None:
        if self.method not in ("flann", "bruteforce"):
            raise ValueError(f"method must be 'flann' or 'bruteforce', got {self.method!r}")
        if not (0.0 < self.ratio <= 1.0):
            raise ValueError(f"ratio must lie in (0, 1], got {self.ratio!r}")
        if int(self.k) < 2:
            raise ValueError(f"k must be >= 2 for the ratio test, got {self.k!r}")
        if not self.same_point_m >= 0.0:
            raise ValueError(f"same_point_m must be >= 0, got {self.same_point_m!r}")


@functools.lru_cache(maxsize=16)
def _detector(config: OrbConfig) -> cv2.ORB:
    # Creating the detector costs as much as a small crop's detection; configs are frozen, hashable.
    return config.create()


def detect_orb(gray_or_rgb: np.ndarray, config: OrbConfig = OrbConfig(), mask: np.ndarray | None = None,
               roi: tuple[int, int, int, int] | None = None):
    """ORB on one image.

    Args:
      gray_or_rgb: (H, W) or (H, W, 3) uint8 image.
      mask: optional (H, W) bool; keypoints only where True.
      roi: optional ``(x0, y0, x1, y1)`` pixel box (end exclusive): ORB runs on that crop only
        (the pyramid of a crop is what makes it cheaper, unlike a mask) and the keypoints are
        returned in full-image pixels. Keypoints within ORB's border (31 px) of the crop's edges
        are lost, so leave a margin around the region of interest.

    Returns:
      ``points_px`` (N, 2) float32 keypoint centres (pixels, OpenCV convention) and
      ``descriptors`` (N, 32) uint8; N may be 0.
    """
    img = np.asarray(gray_or_rgb)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(f"image must be (H, W) or (H, W, 3) uint8, got {img.shape} {img.dtype}")
    gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    m = None
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != gray.shape:
            raise ValueError(f"mask shape {mask.shape} differs from the image's {gray.shape}")
        m = mask.astype(np.uint8) * 255
    offset = np.zeros(2, np.float32)
    if roi is not None:
        x0, y0, x1, y1 = (int(v) for v in roi)
        H, W = gray.shape
        if not (0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H):
            raise ValueError(f"roi {tuple(roi)} must satisfy 0 <= x0 < x1 <= {W} and 0 <= y0 < y1 <= {H}")
        gray = gray[y0:y1, x0:x1]
        m = None if m is None else m[y0:y1, x0:x1]
        offset = np.array([x0, y0], np.float32)
    kps, desc = _detector(config).detectAndCompute(gray, m)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
    return cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32) + offset, desc


def texture_roi(gray: np.ndarray, margin_px: int = 40, scale: int = 4, rel_threshold: float = 4.0,
                min_threshold: float = 4.0) -> tuple[int, int, int, int] | None:
    """The box around the image's textured region: where a textured object lies on an untextured
    table (the ORB keypoints lie there anyway), found on a shrunk image, so far cheaper than ORB
    on the whole image (timing in ``docs/benchmarks.md``, pose estimation).

    High-pass energy ``|I - blur(I)|`` of the image shrunk ``scale`` times, averaged over 2 x 2
    blocks, above ``max(min_threshold, rel_threshold x median)``; blocks grown by two, grouped in
    connected components, and the box around the components that hold at least 30% of the
    largest one's texture (a thin edge of an untextured thing, e.g. the arm's base, is left out
    unless it touches the object). ``margin_px`` pixels are added on every side.

    Args:
      gray: (H, W) uint8 image.

    Returns:
      ``(x0, y0, x1, y1)`` (end exclusive) or None when nothing is textured.
    """
    g = np.asarray(gray)
    if g.dtype != np.uint8 or g.ndim != 2:
        raise ValueError(f"gray must be an (H, W) uint8 image, got {g.shape} {g.dtype}")
    if int(scale) != scale or scale < 1:
        raise ValueError(f"scale must be an integer >= 1, got {scale!r}")
    scale = int(scale)
    H, W = g.shape
    b = 2 * scale
    if H < 4 * b or W < 4 * b:
        return None
    # Halvings first: OpenCV's area resize by exactly 2 takes a fast path, and two of them cost a
    # seventh of one resize by 4 (the same block means up to rounding; docs/benchmarks.md).
    small, s = g, scale
    while s % 2 == 0:
        small = cv2.resize(small, (small.shape[1] // 2, small.shape[0] // 2), interpolation=cv2.INTER_AREA)
        s //= 2
    if s > 1:
        small = cv2.resize(small, (W // scale, H // scale), interpolation=cv2.INTER_AREA)
    energy = cv2.absdiff(small, cv2.blur(small, (5, 5)))
    energy = cv2.resize(energy, (W // b, H // b), interpolation=cv2.INTER_AREA)
    # The median of uint8 energies from their histogram (np.median sorts, which is slower).
    cdf = np.cumsum(np.bincount(energy.ravel(), minlength=256))
    median = float(np.searchsorted(cdf, (energy.size + 1) // 2))
    threshold = max(float(min_threshold), float(rel_threshold) * median)
    textured = (energy > threshold).astype(np.uint8)
    if not textured.any():
        return None
    n, labels, stats, _ = cv2.connectedComponentsWithStats(cv2.dilate(textured, np.ones((5, 5), np.uint8)),
                                                           connectivity=8)
    mass = np.bincount(labels.ravel(), weights=textured.ravel(), minlength=n)[1:]
    keep = np.flatnonzero(mass >= 0.3 * mass.max()) + 1
    x0 = int(stats[keep, cv2.CC_STAT_LEFT].min()) * b - margin_px
    y0 = int(stats[keep, cv2.CC_STAT_TOP].min()) * b - margin_px
    x1 = int((stats[keep, cv2.CC_STAT_LEFT] + stats[keep, cv2.CC_STAT_WIDTH]).max()) * b + margin_px
    y1 = int((stats[keep, cv2.CC_STAT_TOP] + stats[keep, cv2.CC_STAT_HEIGHT]).max()) * b + margin_px
    return max(0, x0), max(0, y0), min(W, x1), min(H, y1)


def descriptor_words(descriptors: np.ndarray, bits: int = 32) -> np.ndarray:
    """(N, 32) uint8 ORB descriptors -> (N, 256 // bits) uint32 (``bits=32``) or uint64 (``bits=64``)
    words, the same 256 bits for the popcount kernels (:func:`hamming_distances`)."""
    d = np.ascontiguousarray(descriptors)
    if d.dtype != np.uint8 or d.ndim != 2 or d.shape[1] != 32:
        raise ValueError(f"descriptors must be (N, 32) uint8 ORB descriptors, got {d.shape} {d.dtype}")
    if bits not in (32, 64):
        raise ValueError(f"bits must be 32 or 64, got {bits!r}")
    return d.view(np.uint32 if bits == 32 else np.uint64).reshape(len(d), 256 // bits)


def _cpu_flags() -> set[str]:
    """The CPU's feature flags as Linux lists them (empty where /proc/cpuinfo is not readable)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


@functools.cache
def popcount_word_bits() -> int:
    """The word width (32 or 64 bits) of the Hamming kernels' popcounts on JAX's default backend.

    64 on an x86-64 CPU without a vector popcount instruction (``avx512_vpopcntdq``), or with
    XLA told to leave AVX-512 out (``--xla_cpu_max_isa`` below it in ``XLA_FLAGS``): four words
    per descriptor instead of eight, and (as we read it) one instruction to sum a 64-bit word's
    byte counts. 32 elsewhere: with the instruction, on accelerators, and on CPUs it was not
    measured on or whose flags are unknown (``docs/benchmarks.md``, single frame). Read once per
    process.
    """
    if jax.default_backend() != "cpu" or platform.machine().lower() not in ("x86_64", "amd64"):
        return 32
    flags = _cpu_flags()
    if not flags:
        return 32
    isa = ""
    for part in os.environ.get("XLA_FLAGS", "").split():
        if part.startswith("--xla_cpu_max_isa="):
            isa = part.split("=", 1)[1].upper()
    capped = bool(isa) and not isa.startswith(("AVX512", "AMX"))
    return 64 if capped or "avx512_vpopcntdq" not in flags else 32


def hamming_distances(words_a: jax.Array, words_b_t: jax.Array) -> jax.Array:
    """Hamming distances between two sets of 256-bit descriptors (a JAX kernel, traceable).

    Args:
      words_a: (A, W) uint32 or uint64 descriptor words (:func:`descriptor_words`; uint64 needs
        JAX's x64 flag where it is traced).
      words_b_t: (W, B) the other set's words of the same width, *transposed* (each word's row
        contiguous).

    Returns:
      (A, B) int32 distances (bits). Written as a sum of W elementwise popcounts over rows of
      ``words_b_t`` rather than a reduction over a word axis: XLA then fuses it into one loop
      vectorised along B, faster per pair than OpenCV's brute-force matcher; transposing inside
      the kernel instead is several times slower (both in ``docs/benchmarks.md``, pose
      estimation).
    """
    # Summed in the words' own type (at most 256: no overflow), converted once: for 64-bit words
    # a conversion per word cost more than the popcounts it follows.
    acc = jax.lax.population_count(words_a[:, 0, None] ^ words_b_t[0][None, :])
    for w in range(1, words_a.shape[1]):
        acc = acc + jax.lax.population_count(words_a[:, w, None] ^ words_b_t[w][None, :])
    return acc.astype(jnp.int32)


class DescriptorIndex:
    """A k-NN index over database descriptors (D, 32) uint8, FLANN LSH or exact Hamming."""

    def __init__(self, descriptors: np.ndarray, config: MatchConfig = MatchConfig()):
        d = np.ascontiguousarray(descriptors)
        if d.dtype != np.uint8 or d.ndim != 2 or d.shape[1] != 32:
            raise ValueError(f"descriptors must be (D, 32) uint8 ORB descriptors, got {d.shape} {d.dtype}")
        self.descriptors = d
        self.config = config
        if config.method == "flann":
            index_params = dict(algorithm=6, table_number=config.lsh_tables, key_size=config.lsh_key_bits,
                                multi_probe_level=config.lsh_multi_probe)  # 6 = FLANN_INDEX_LSH
            self._matcher = cv2.FlannBasedMatcher(index_params, dict(checks=config.flann_checks))
            self._matcher.add([d])
            self._matcher.train()
        else:
            self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)
            self._matcher.add([d])

    def __len__(self) -> int:
        return len(self.descriptors)

    def knn(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(Q, 32) uint8 queries -> (Q, k) database indices and Hamming distances (-1 / 1e9 where
        fewer than k neighbours were found)."""
        q = np.ascontiguousarray(query)
        Q = len(q)
        idx = np.full((Q, k), -1, np.int64)
        dist = np.full((Q, k), 1e9, np.float64)
        if Q == 0 or len(self.descriptors) == 0:
            return idx, dist
        for i, row in enumerate(self._matcher.knnMatch(q, k=min(k, len(self.descriptors)))):
            for j, m in enumerate(row[:k]):
                idx[i, j] = m.trainIdx
                dist[i, j] = m.distance
        return idx, dist


def match_descriptors(
    index: DescriptorIndex,
    query: np.ndarray,
    points_obj_db: np.ndarray,
    config: MatchConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Match query descriptors to the database with the multi-view-aware ratio test.

    Args:
      index: the database's descriptor index.
      query: (Q, 32) uint8 descriptors of the test image.
      points_obj_db: (D, 3) the database entries' 3-D points (object frame, metres).

    Returns:
      ``query_idx`` (M,) and ``db_idx`` (M,) int64 of the accepted matches.
    """
    cfg = config if config is not None else index.config
    nn, dist = index.knn(query, cfg.k)
    if len(nn) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    best = nn[:, 0]
    valid = best >= 0
    p_best = points_obj_db[np.where(valid, best, 0)]
    p_all = points_obj_db[np.where(nn >= 0, nn, 0)]
    different = (np.linalg.norm(p_all - p_best[:, None], axis=-1) > cfg.same_point_m) & (nn >= 0)
    different[:, 0] = False
    has_runner = different.any(axis=1)
    runner = np.where(has_runner, dist[np.arange(len(nn)), np.argmax(different, axis=1)], np.inf)
    # No different surface point among the k neighbours: all k agree, so the match is unambiguous.
    keep = valid & (dist[:, 0] <= cfg.max_distance) & (dist[:, 0] < cfg.ratio * runner)
    q_idx = np.flatnonzero(keep)
    return q_idx, best[q_idx]

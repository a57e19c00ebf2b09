"""RANSAC around EPnP (paper Sec. IV-B), with hypotheses generated and scored in parallel.

Each round draws ``batch`` minimal samples, solves them all at once (vmap; EPnP as the paper,
or Lambda Twist P3P with ``minimal_solver="p3p"``) and scores every hypothesis against all
correspondences; rounds run in a ``lax.while_loop`` that stops by the standard confidence rule
(checked after every round on the best inlier ratio so far) or at ``max_iters`` hypotheses. The
samples are a fixed function of the key (a counter-based hash of its words, drawn inside the
loop), so results are deterministic per key. EPnP on the consensus set (weights = inlier mask; or
Levenberg–Marquardt from the best hypothesis, ``fit="lm"``), ``refits`` re-fits on the re-scored
inliers and an optional Levenberg–Marquardt refinement follow. Many
problems (padded to one N with a mask) run in one call, vmapped; note that a batch runs as many
rounds as its slowest problem needs. Failure is data: a :class:`PoseStatus` code and ``ok``
mask, finite outputs always.

The stages of :func:`ransac_epnp` are public too (:func:`consensus_batch`, :func:`rescore_batch`,
:func:`finalize_batch`, :func:`ransac_single_program` and the :class:`Consensus` they hand on), for
callers that have validated their arrays already (the pose estimator) and for timing each stage
(``scripts/bench_pose.py``); they do no validation.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient._jax_setup import full_precision
from jaxreorient.geometry import project_orthonormal
from jaxreorient.perception.epnp import (
    PoseStatus,
    camera_coords,
    check_correspondences,
    check_intrinsics,
    epnp_batch,
    epnp_single,
    float_dtype,
    is_degenerate,
    mean_pixel_error,
    normalise_pixels,
    refine_batch,
    refine_single,
    squared_pixel_errors,
)
from jaxreorient.perception.p3p import p3p_single, pixel_bearings

__all__ = [
    "PoseStatus",
    "PoseEstimate",
    "RansacConfig",
    "ransac_epnp",
    "Consensus",
    "consensus_batch",
    "rescore_batch",
    "finalize_batch",
    "ransac_single_program",
]


def _is_number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


@dataclasses.dataclass(frozen=True)
class RansacConfig:
    """RANSAC settings; the defaults are the paper's (Sec. VI). Sizes are static (changing them
    recompiles), thresholds are traced (sweeping them does not)."""

    max_iters: int = 1000
    """Static. Most hypotheses drawn (the paper's 1000 RANSAC iterations)."""
    inlier_px: float = 2.5
    """Traced. Reprojection distance (pixels) within which a correspondence is an inlier."""
    confidence: float = 0.95
    """Traced. Probability, in (0, 1), of drawing one all-inlier sample before stopping:
    stop after ``log(1 - confidence) / log(1 - w^sample_size)`` hypotheses, ``w`` the best
    inlier ratio so far."""
    min_correspondences: int = 12
    """Traced. Fewest valid correspondences accepted, and fewest inliers for ``ok``."""
    minimal_solver: str = "epnp"
    """Static. How a sample becomes a hypothesis: ``"epnp"`` (the paper's EPnP), or ``"p3p"``
    (:func:`jaxreorient.perception.p3p.p3p`, Lambda Twist on the sample's first three points; the
    others choose among its up to four poses, as OpenCV's ``SOLVEPNP_P3P`` in RANSAC does). P3P is
    pure arithmetic and its 4-point samples need fewer hypotheses by the stopping rule, so batched
    RANSAC is faster with it, on accelerators most, at the same median error (measurements in
    ``docs/benchmarks.md``, pose estimation). The fit on the consensus set is EPnP either way;
    EPnP stays the default, as the paper's."""
    sample_size: int | None = None
    """Static. Correspondences per hypothesis; ``None``: 5 for ``"epnp"``, 4 for ``"p3p"``. EPnP
    needs >= 4 and P3P >= 4 (three to solve, the rest to choose). 5 for EPnP, as OpenCV's
    EPnP-in-RANSAC: 6-point samples were no more accurate but need more hypotheses by the stopping
    rule (``docs/benchmarks.md``, pose estimation); 5 points still determine EPnP through its
    two-beta approximation (10 rows of M, a 2-D null space)."""
    batch: int = 32
    """Static. Hypotheses drawn and scored in parallel per round; the stopping rule is checked
    between rounds, so up to ``batch - 1`` more hypotheses than needed may be drawn. Small
    batches waste least on a CPU; on an accelerator with few problems per call, raise it."""
    fit: str = "epnp"
    """Static. The fit on the best hypothesis's consensus set: ``"epnp"`` (EPnP on it, the paper's
    and OpenCV's), or ``"lm"``: Levenberg–Marquardt (at most ``refine_iters`` steps) from the best
    hypothesis on it, LO-RANSAC's local optimisation as PoseLib does it, without EPnP (a third
    fewer kernels: faster for a single frame on a CPU at the same error, ``docs/benchmarks.md``,
    single frame); ``refine`` then re-scores and refines once more. ``"lm"`` takes no EPnP
    ``refits``."""
    refits: int = 1
    """Static. EPnP re-fits after the fit on the RANSAC inliers, each on the inliers of the
    previous fit (a local optimisation step, as in LO-RANSAC: the best minimal sample
    misclassifies points near the threshold). 0 is OpenCV's behaviour; 1 lowered the median
    rotation error on noisy scenes (``docs/benchmarks.md``, pose estimation)."""
    refine: bool = False
    """Static. Levenberg–Marquardt on the reprojection error over the final inliers after EPnP
    (the paper uses EPnP alone)."""
    refine_iters: int = 10
    """Static. Most Levenberg–Marquardt iterations (of ``refine``, and of ``fit="lm"``); fewer once
    a step moves the pose by under 1e-6 (radians, and that fraction of ``|t|``)."""

    @property
    def samples(self) -> int:
        """Correspondences per hypothesis: ``sample_size``, or the solver's default when it is
        None (resolved when read, so ``dataclasses.replace(cfg, minimal_solver=...)`` keeps it)."""
        if self.sample_size is not None:
            return int(self.sample_size)
        return 5 if self.minimal_solver == "epnp" else 4

    def __post_init__(self) -> None:
        if self.minimal_solver not in ("epnp", "p3p"):
            raise ValueError(f'RansacConfig.minimal_solver must be "epnp" or "p3p", got {self.minimal_solver!r}')
        if self.fit not in ("epnp", "lm"):
            raise ValueError(f'RansacConfig.fit must be "epnp" or "lm", got {self.fit!r}')
        if self.sample_size is not None and (not isinstance(self.sample_size, (int, np.integer))
                                             or isinstance(self.sample_size, bool)):
            raise ValueError(f"RansacConfig.sample_size is static and must be an int or None, got {self.sample_size!r}")
        for name in ("max_iters", "batch", "refits", "refine_iters"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool):
                raise ValueError(f"RansacConfig.{name} is static and must be an int, got {v!r}")
        if self.max_iters < 1:
            raise ValueError(f"RansacConfig.max_iters must be >= 1, got {self.max_iters}")
        if self.samples < 4:
            raise ValueError(f"RansacConfig.sample_size must be >= 4 ({self.minimal_solver}), got {self.sample_size}")
        if self.batch < 1:
            raise ValueError(f"RansacConfig.batch must be >= 1, got {self.batch}")
        if self.refine_iters < 0 or self.refits < 0:
            raise ValueError(
                f"RansacConfig.refits and refine_iters must be >= 0, got {self.refits}, {self.refine_iters}"
            )
        if self.fit == "lm" and (self.refits or self.refine_iters < 1):
            raise ValueError(f'RansacConfig(fit="lm") needs refits=0 and refine_iters >= 1, got {self.refits}, '
                             f"{self.refine_iters}")
        if not isinstance(self.refine, bool):
            raise ValueError(f"RansacConfig.refine is static and must be a bool, got {self.refine!r}")
        # Traced fields are checked only when they are plain numbers (not while jax rebuilds the
        # config from tracers or placeholders inside a transformation).
        if _is_number(self.inlier_px) and not (math.isfinite(self.inlier_px) and self.inlier_px > 0):
            raise ValueError(f"RansacConfig.inlier_px must be a positive number of pixels, got {self.inlier_px}")
        if _is_number(self.confidence) and not (0.0 < self.confidence < 1.0):
            raise ValueError(f"RansacConfig.confidence must lie in (0, 1), got {self.confidence}")
        if _is_number(self.min_correspondences) and not (
            float(self.min_correspondences).is_integer() and self.min_correspondences >= 4
        ):
            raise ValueError(
                f"RansacConfig.min_correspondences must be an integer >= 4, got {self.min_correspondences}"
            )


jax.tree_util.register_dataclass(
    RansacConfig,
    data_fields=["inlier_px", "confidence", "min_correspondences"],
    meta_fields=["max_iters", "minimal_solver", "sample_size", "batch", "fit", "refits", "refine", "refine_iters"],
)


@dataclasses.dataclass(frozen=True)
class PoseEstimate:
    """A RANSAC-EPnP result (a pytree; every field has the problem's batch shape ``...`` first)."""

    R: jax.Array
    """(..., 3, 3) ``R_cam_obj``: object-to-camera rotation (det +1), always finite."""
    t: jax.Array
    """(..., 3) ``t_cam_obj`` metres: the object origin in the camera frame, always finite."""
    inliers: jax.Array
    """(..., N) bool: valid correspondences within ``inlier_px`` of the returned pose (in front
    of the camera)."""
    num_inliers: jax.Array
    """(...,) int32: ``inliers.sum(-1)``."""
    ok: jax.Array
    """(...,) bool: ``status == PoseStatus.OK``."""
    status: jax.Array
    """(...,) int32 :class:`PoseStatus` code."""
    num_hypotheses: jax.Array
    """(...,) int32: hypotheses drawn before the stopping rule (or ``max_iters``) ended RANSAC."""
    rms_px: jax.Array
    """(...,) root-mean-square reprojection error (pixels) over the inliers; 0 if none."""


jax.tree_util.register_dataclass(
    PoseEstimate,
    data_fields=["R", "t", "inliers", "num_inliers", "ok", "status", "num_hypotheses", "rms_px"],
    meta_fields=[],
)


# ----------------------------------------------------------------------------------------------
# Kernels for one problem.


def _sample_distinct(u: jax.Array, n: jax.Array) -> jax.Array:
    """Distinct integers uniform in [0, n) by Floyd's algorithm, one per entry of ``u`` (s,)
    uniform [0, 1) draws (one random call for the whole batch keeps the program small).
    ``n`` is traced and must be >= s for the result to be meaningful (it is in range anyway)."""
    size = u.shape[0]
    n = jnp.asarray(n, jnp.int32)
    chosen: list[jax.Array] = []
    for i in range(size):
        j = n - (size - i)  # Floyd: draw from [0, j], take j itself if the draw is already taken
        r = jnp.minimum(jnp.floor(u[i] * (j + 1).astype(u.dtype)).astype(jnp.int32), j)
        r = jnp.maximum(r, 0)
        taken = jnp.any(jnp.stack([c == r for c in chosen])) if chosen else jnp.bool_(False)
        chosen.append(jnp.where(taken, jnp.maximum(j, 0), r))
    return jnp.stack(chosen)


def _mix32(h: jax.Array) -> jax.Array:
    """MurmurHash3's 32-bit finaliser (a bijection of uint32 with full avalanche)."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def _key_words(key: jax.Array) -> jax.Array:
    """(2,) uint32 seed words from a typed PRNG key's data (any implementation's word count)."""
    words = jax.random.key_data(key).reshape(-1).astype(jnp.uint32)
    k0, k1 = words[0], words[-1]
    for i in range(1, words.shape[0] - 1):
        k1 = _mix32(k1 ^ words[i])
    return jnp.stack([k0, _mix32(k1 + jnp.uint32(0x9E3779B9))])


def _uniform_draws(seed: jax.Array, rnd: jax.Array, shape: tuple[int, ...], dtype) -> jax.Array:
    """Uniform [0, 1) draws (24-bit resolution) for round ``rnd``: a counter-based hash of the
    key's words and each draw's index (two MurmurHash3 finalisers), so the draws of any round are
    a fixed function of the key, computed inside the loop by elementwise integer arithmetic. A
    PRNG call (threefry) costs a CPU a loop of its own, 0.1 ms per single-frame call (``docs/
    benchmarks.md``, single frame), and sampling needs no cryptographic quality."""
    size = math.prod(shape)
    counter = jnp.asarray(rnd, jnp.uint32) * jnp.uint32(size) + jnp.arange(size, dtype=jnp.uint32)
    h = _mix32(_mix32(counter ^ seed[0]) + seed[1])
    return ((h >> 8).astype(dtype) * (1.0 / (1 << 24))).reshape(shape)


def _needed_hypotheses(confidence, inlier_ratio, sample_size: int, max_iters: int):
    """The standard RANSAC bound ``log(1 - confidence) / log(1 - w^s)``, capped at ``max_iters``."""
    dtype = jnp.result_type(inlier_ratio, float)
    num = jnp.log(jnp.clip(1.0 - confidence, jnp.finfo(dtype).tiny, 1.0))
    p_good = jnp.clip(inlier_ratio, 0.0, 1.0) ** sample_size
    denom = jnp.log1p(-p_good)  # -inf when every point is an inlier: no more hypotheses
    k = jnp.where(denom < 0, num / jnp.where(denom < 0, denom, -1.0), jnp.inf)
    return jnp.minimum(jnp.ceil(k), float(max_iters))


@dataclasses.dataclass(frozen=True)
class Consensus:
    """What the RANSAC loop (:func:`consensus_batch`) hands to the final fit, per problem (a
    pytree; batched, every field gains a leading problem axis). No validation: built by the loop."""

    P: jax.Array  # (N, 3) object points, invalid rows zeroed
    uv: jax.Array  # (N, 2) pixels, invalid rows zeroed
    K: jax.Array  # (3, 3), identity if non-finite
    valid: jax.Array  # (N,) bool
    best_inliers: jax.Array  # (N,) bool, consensus set of the best hypothesis
    best_count: jax.Array  # () int32
    best_R: jax.Array  # (3, 3)
    best_t: jax.Array  # (3,)
    num_hypotheses: jax.Array  # () int32
    flags: jax.Array  # () int32 status from the input alone (OK, TOO_FEW, DEGENERATE, NON_FINITE)


jax.tree_util.register_dataclass(
    Consensus,
    data_fields=[f.name for f in dataclasses.fields(Consensus)],
    meta_fields=[],
)


def _inliers(P, uv, K, valid, R, t, inlier_px):
    """(N,) bool: valid, in front of the camera and within ``inlier_px`` after reprojection.

    Tested squared and multiplied through by the depth ``z`` (the last row of ``K`` is [0, 0, 1]):
    ``|K (R P + t) - z [u, v, 1]|^2 <= (inlier_px z)^2`` with ``z > 0``, which is ``|proj - uv| <=
    inlier_px``, with neither division nor square root, and elementwise (:func:`camera_coords`),
    so scoring a round of hypotheses is one fused loop (on a CPU 8x faster than the projection
    through ``pixel_errors``: ``docs/benchmarks.md``, single frame)."""
    X, Y, Z = camera_coords(P, R, t)
    du = K[0, 0] * X + K[0, 1] * Y + (K[0, 2] - uv[:, 0]) * Z
    dv = K[1, 1] * Y + (K[1, 2] - uv[:, 1]) * Z
    reach = inlier_px * Z
    return valid & (Z > 0) & (du * du + dv * dv <= reach * reach)


def _p3p_hypothesis(P_s, uv_s, K, ones):
    """A hypothesis from one sample by P3P: (s, 3), (s, 2) -> R, t, ok. Lambda Twist on the first
    three points; the lowest summed pixel error over the other ``s - 3`` picks among its poses.
    The sample comes from the consensus loop's sanitised points and ``K`` (finite), so the public
    kernel's finiteness checks are not repeated per hypothesis."""
    Rs, ts, valid = p3p_single(P_s[:3], pixel_bearings(uv_s[:3], K))
    err = jax.vmap(lambda R, t: mean_pixel_error(P_s[3:], uv_s[3:], R, t, K, ones[3:], 1.0))(Rs, ts)
    err = jnp.where(valid, err, jnp.inf)
    best = jnp.argmin(err)
    return Rs[best], ts[best], valid[best]


def _epnp_hypothesis(P_s, uv_s, K, ones, two_betas_only: bool):
    """A hypothesis from one sample by EPnP (one control-point layout): R, t, ok."""
    R, t, err = epnp_single(P_s, uv_s, K, ones, both_layouts=False, two_betas_only=two_betas_only)
    return R, t, err < jnp.finfo(err.dtype).max


def _consensus_single(points_obj, points_px, K, key, mask, cfg: RansacConfig) -> Consensus:
    """Input checks and the RANSAC loop for one problem."""
    dtype = points_obj.dtype
    n_slots = points_obj.shape[0]
    s = cfg.samples
    finite_rows = jnp.all(jnp.isfinite(points_obj), -1) & jnp.all(jnp.isfinite(points_px), -1)
    K_finite = jnp.all(jnp.isfinite(K))
    non_finite = jnp.any(mask & ~finite_rows) | ~K_finite
    valid = mask & finite_rows
    P = jnp.where(valid[:, None], points_obj, 0.0)
    uv = jnp.where(valid[:, None], points_px, 0.0)
    K = jnp.where(K_finite, K, jnp.eye(3, dtype=dtype))
    wv = valid.astype(dtype)
    n_valid = jnp.sum(valid, dtype=jnp.int32)
    too_few = (n_valid < jnp.asarray(cfg.min_correspondences)) | (n_valid < s)
    # Both checks in one batched call (the pixels as 3-vectors with a zero third coordinate: the
    # same spreads), which halves their cost on a CPU.
    xy = normalise_pixels(uv, K)
    points = jnp.stack([P, jnp.concatenate([xy, jnp.zeros_like(xy[:, :1])], axis=-1)])
    degenerate = jnp.any(jax.vmap(is_degenerate, in_axes=(0, None))(points, wv))
    flags = jnp.int32(PoseStatus.OK)
    flags = jnp.where(degenerate, jnp.int32(PoseStatus.DEGENERATE), flags)
    flags = jnp.where(too_few, jnp.int32(PoseStatus.TOO_FEW_CORRESPONDENCES), flags)
    flags = jnp.where(non_finite, jnp.int32(PoseStatus.NON_FINITE_INPUT), flags)

    inlier_px = jnp.asarray(cfg.inlier_px, dtype)
    confidence = jnp.asarray(cfg.confidence, dtype)
    # The valid slots in order (a sample index k < n_valid names the k-th); a stable argsort of
    # ~valid gives the same and cost a single frame's program 0.13 ms on a CPU.
    # Callers that pack the valid slots first (the pose estimator does) skip the compaction.
    packed = jnp.all(valid == (jnp.arange(n_slots) < n_valid))
    order = jax.lax.cond(packed, lambda v: jnp.arange(n_slots, dtype=jnp.int32),
                         lambda v: jnp.nonzero(v, size=n_slots, fill_value=0)[0].astype(jnp.int32), valid)
    max_rounds = -(-cfg.max_iters // cfg.batch)
    ones = jnp.ones((s,), dtype)
    if cfg.minimal_solver == "p3p":
        solve = jax.vmap(_p3p_hypothesis, in_axes=(0, 0, None, 0))
    else:
        # 5-point samples have an exactly two-dimensional null space: the two-beta solution alone.
        solve = jax.vmap(functools.partial(_epnp_hypothesis, two_betas_only=s == 5), in_axes=(0, 0, None, 0))
    score = jax.vmap(_inliers, in_axes=(None, None, None, None, 0, 0, None))
    seed = _key_words(key)

    def cond(state):
        rnd, _, _, _, _, needed = state
        return (rnd < max_rounds) & (rnd * cfg.batch < needed)

    def body(state):
        rnd, best_count, best_inl, best_R, best_t, _ = state
        u = _uniform_draws(seed, rnd, (cfg.batch, s), dtype)
        rows = order[jnp.clip(jax.vmap(_sample_distinct, in_axes=(0, None))(u, n_valid), 0, n_slots - 1)]
        Rs, ts, solved = solve(P[rows], uv[rows], K, jnp.broadcast_to(ones, rows.shape))  # (batch, ...)
        inl = score(P, uv, K, valid, Rs, ts, inlier_px)  # (batch, N)
        counts = jnp.sum(inl, axis=-1, dtype=jnp.int32)
        drawn = rnd * cfg.batch + jnp.arange(cfg.batch)
        # Hypotheses past max_iters, or from samples the solver could not solve, don't count.
        counts = jnp.where((drawn < cfg.max_iters) & solved, counts, -1)
        b = jnp.argmax(counts)  # ties: the earliest, as a sequential RANSAC would keep
        better = counts[b] > best_count
        best_count = jnp.where(better, counts[b], best_count)
        best_inl = jnp.where(better, inl[b], best_inl)
        best_R = jnp.where(better, Rs[b], best_R)
        best_t = jnp.where(better, ts[b], best_t)
        ratio = best_count.astype(dtype) / jnp.maximum(n_valid, 1).astype(dtype)
        needed = _needed_hypotheses(confidence, ratio, s, cfg.max_iters)
        return rnd + 1, best_count, best_inl, best_R, best_t, needed

    init = (
        jnp.int32(0),
        jnp.int32(0),
        jnp.zeros((n_slots,), bool),
        jnp.eye(3, dtype=dtype),
        jnp.zeros((3,), dtype),
        # No rounds when sampling is impossible or pointless (a batch runs as long as its slowest
        # problem, so these must not keep it busy): the status says why.
        jnp.where(too_few | degenerate, 0.0, float(cfg.max_iters)).astype(dtype),
    )
    rnd, best_count, best_inl, best_R, best_t, _ = jax.lax.while_loop(cond, body, init)
    if cfg.minimal_solver == "p3p":
        # P3P's R = Y X^-1 is orthonormal only to rounding; the best hypothesis may be returned.
        best_R = project_orthonormal(best_R)
    return Consensus(
        P=P,
        uv=uv,
        K=K,
        valid=valid,
        best_inliers=best_inl,
        best_count=best_count,
        best_R=best_R,
        best_t=best_t,
        num_hypotheses=jnp.minimum(rnd * cfg.batch, cfg.max_iters).astype(jnp.int32),
        flags=flags,
    )


def _finalize_single(c: Consensus, R1, t1, inlier_px, min_correspondences) -> PoseEstimate:
    """Keep the consensus-set fit unless it is broken (non-finite, or explaining under half the
    points the best minimal-sample hypothesis did: then that hypothesis is returned); count the
    inliers of the returned pose; set the status."""
    dtype = c.P.dtype
    inlier_px = jnp.asarray(inlier_px, dtype)
    inl1 = _inliers(c.P, c.uv, c.K, c.valid, R1, t1, inlier_px)
    n1 = jnp.sum(inl1, dtype=jnp.int32)
    use_final = (2 * n1 >= c.best_count) & jnp.all(jnp.isfinite(R1)) & jnp.all(jnp.isfinite(t1))
    R = jnp.where(use_final, R1, c.best_R)
    t = jnp.where(use_final, t1, c.best_t)
    inliers = jnp.where(use_final, inl1, c.best_inliers)
    num_inliers = jnp.sum(inliers, dtype=jnp.int32)
    sq = squared_pixel_errors(c.P, c.uv, R, t, c.K)
    rms = jnp.sqrt(jnp.where(inliers, sq, 0.0).sum() / jnp.maximum(num_inliers, 1))
    status = jnp.where(
        (c.flags == PoseStatus.OK) & (num_inliers < jnp.asarray(min_correspondences)),
        jnp.int32(PoseStatus.NO_CONSENSUS),
        c.flags,
    )
    return PoseEstimate(
        R=R,
        t=t,
        inliers=inliers,
        num_inliers=num_inliers,
        ok=status == PoseStatus.OK,
        status=status,
        num_hypotheses=c.num_hypotheses,
        rms_px=rms,
    )


# Four jitted stages rather than one program: the consensus loop does not depend on the
# refinement settings, and the final fit and refinement are exactly the public ``epnp`` and
# ``refine_pose`` cores, so each compiles once per shape and is shared (compiles dominate on CPU).


@functools.partial(jax.jit, static_argnames=("max_iters", "minimal_solver", "sample_size", "batch"))
def consensus_batch(
    points_obj, points_px, K, keys, mask, inlier_px, confidence, min_correspondences, *, max_iters, minimal_solver,
    sample_size, batch
):
    """The RANSAC hypothesis loop over B problems, jit-compiled (the first stage of
    :func:`ransac_epnp`, without its validation).

    Args:
      points_obj: (B, N, 3) metres; points_px: (B, N, 2) pixels; K: (3, 3) shared intrinsics.
      keys: (B,) typed PRNG keys; mask: (B, N) bool, false for padding.
      inlier_px (pixels), confidence, min_correspondences: traced, as in :class:`RansacConfig`.
      max_iters, minimal_solver, sample_size (resolved: :attr:`RansacConfig.samples`), batch:
        static, as in :class:`RansacConfig`.

    Returns:
      :class:`Consensus` with a leading B axis.
    """
    cfg = RansacConfig(
        max_iters=max_iters,
        minimal_solver=minimal_solver,
        inlier_px=inlier_px,
        confidence=confidence,
        min_correspondences=min_correspondences,
        sample_size=sample_size,
        batch=batch,
    )
    consensus = jax.vmap(_consensus_single, in_axes=(0, 0, None, 0, 0, None))
    return consensus(points_obj, points_px, K, keys, mask, cfg)


@jax.jit
def finalize_batch(consensus, R1, t1, inlier_px, min_correspondences):
    """The last stage of :func:`ransac_epnp`, jit-compiled: from a batched :class:`Consensus` and
    the fit on its inliers, R1 (B, 3, 3) and t1 (B, 3) metres, the returned pose (the fit, or the
    best hypothesis when the fit is broken), its inliers within ``inlier_px`` pixels and the status
    (``min_correspondences`` inliers for OK) -> :class:`PoseEstimate` with a leading B axis."""
    finalize = jax.vmap(_finalize_single, in_axes=(0, 0, 0, None, None))
    return finalize(consensus, R1, t1, inlier_px, min_correspondences)


@jax.jit
def rescore_batch(P, uv, K, valid, R, t, inlier_px):
    """Inliers of B poses, jit-compiled: P (B, N, 3) metres, uv (B, N, 2) pixels, K (3, 3),
    valid (B, N) bool, R (B, 3, 3), t (B, 3) metres -> (B, N) bool, valid correspondences in front
    of the camera within ``inlier_px`` pixels (the weights of a re-fit)."""
    score = jax.vmap(_inliers, in_axes=(0, 0, None, 0, 0, 0, None))
    return score(P, uv, K, valid, R, t, jnp.asarray(inlier_px, P.dtype))


def _ransac_flat(points_obj, points_px, K, keys, mask, cfg: RansacConfig) -> PoseEstimate:
    """(B, N, ...) problems -> PoseEstimate with leading B."""
    c = consensus_batch(
        points_obj,
        points_px,
        K,
        keys,
        mask,
        cfg.inlier_px,
        cfg.confidence,
        cfg.min_correspondences,
        max_iters=cfg.max_iters,
        minimal_solver=cfg.minimal_solver,
        sample_size=cfg.samples,
        batch=cfg.batch,
    )
    K_used = c.K[0]  # shared K; sanitised (identity if non-finite, then the status says so)
    dtype = c.P.dtype
    if cfg.fit == "lm":
        R1, t1 = refine_batch(c.best_R, c.best_t, c.P, c.uv, K_used, c.best_inliers.astype(dtype), cfg.refine_iters)
    else:
        R1, t1, _ = epnp_batch(c.P, c.uv, K_used, c.best_inliers.astype(dtype))
    for _ in range(cfg.refits):
        w = rescore_batch(c.P, c.uv, K_used, c.valid, R1, t1, cfg.inlier_px).astype(dtype)
        R1, t1, _ = epnp_batch(c.P, c.uv, K_used, w)
    if cfg.refine:
        w = rescore_batch(c.P, c.uv, K_used, c.valid, R1, t1, cfg.inlier_px).astype(dtype)
        R1, t1 = refine_batch(R1, t1, c.P, c.uv, K_used, w, cfg.refine_iters)
    return finalize_batch(c, R1, t1, cfg.inlier_px, cfg.min_correspondences)


def _fit_single(c: Consensus, cfg: RansacConfig):
    """The fits after the hypothesis loop, for one problem: EPnP (or LM, ``fit="lm"``) on the consensus set, ``refits``
    EPnP re-fits on re-scored inliers, then Levenberg–Marquardt on the re-scored inliers when
    ``refine``: R (3, 3), t (3,) metres. The kernels of :func:`_ransac_flat`'s stages."""
    dtype = c.P.dtype
    inlier_px = jnp.asarray(cfg.inlier_px, dtype)
    if cfg.fit == "lm":
        def session(i, Rt):
            # The first on the best hypothesis's consensus set, the second (refine) on the inliers
            # of the first: one loop, so the LM program is compiled (and cached by the CPU) once.
            w = jnp.where(i == 0, c.best_inliers, _inliers(c.P, c.uv, c.K, c.valid, *Rt, inlier_px))
            return refine_single(*Rt, c.P, c.uv, c.K, w.astype(dtype), cfg.refine_iters)

        return jax.lax.fori_loop(0, 2 if cfg.refine else 1, session, (c.best_R, c.best_t))
    else:
        R1, t1, _ = epnp_single(c.P, c.uv, c.K, c.best_inliers.astype(dtype))
    for _ in range(cfg.refits):
        w = _inliers(c.P, c.uv, c.K, c.valid, R1, t1, inlier_px).astype(dtype)
        R1, t1, _ = epnp_single(c.P, c.uv, c.K, w)
    if cfg.refine:
        w = _inliers(c.P, c.uv, c.K, c.valid, R1, t1, inlier_px).astype(dtype)
        R1, t1 = refine_single(R1, t1, c.P, c.uv, c.K, w, cfg.refine_iters)
    return R1, t1


def _ransac_problem(points_obj, points_px, K, key, mask, cfg: RansacConfig) -> PoseEstimate:
    """The whole of RANSAC for one problem: (N, 3), (N, 2), (3, 3), one key, (N,) -> PoseEstimate."""
    c = _consensus_single(points_obj, points_px, K, key, mask, cfg)
    R1, t1 = _fit_single(c, cfg)
    return _finalize_single(c, R1, t1, cfg.inlier_px, cfg.min_correspondences)


def _ransac_program(points_obj, points_px, K, keys, mask, cfg: RansacConfig) -> PoseEstimate:
    """(B, N, ...) problems -> PoseEstimate with leading B, in one program. One problem (a single
    frame) runs unbatched: a vmapped loop of one lane still pays for the batching (per-round
    selects on its whole state)."""
    if points_obj.shape[0] == 1:
        est = _ransac_problem(points_obj[0], points_px[0], K, keys[0], mask[0], cfg)
        return jax.tree_util.tree_map(lambda x: x[None], est)
    return jax.vmap(_ransac_problem, in_axes=(0, 0, None, 0, 0, None))(points_obj, points_px, K, keys, mask, cfg)


# The same stages as one program: one dispatch instead of five (faster per call on a CPU, where
# dispatches dominate a single problem; docs/benchmarks.md) at the price of its own compile.
# RansacConfig is a pytree whose sizes are static, so it is an ordinary argument here.
ransac_single_program = jax.jit(_ransac_program)
"""The stages of :func:`ransac_epnp` as one jit-compiled program, without its validation or
reshapes: ``(points_obj (B, N, 3) metres, points_px (B, N, 2) pixels, K (3, 3), keys (B,) typed
PRNG keys, mask (B, N) bool, config: RansacConfig)`` -> :class:`PoseEstimate` with a leading B
axis. The arrays must already have one floating dtype (``ransac_epnp(..., single_program=True)``
calls it after its checks). B = 1 runs unbatched (the pose estimator's single frame)."""


# ----------------------------------------------------------------------------------------------
# Public entry point.


def _as_keys(key, batch: tuple[int, ...]) -> jax.Array:
    """One typed key per problem: a key array of shape ``batch`` is used as given, a single key is
    split into ``prod(batch)`` keys (used directly when there is no batch)."""
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        typed = key
    elif key.dtype == jnp.uint32 and key.ndim >= 1 and key.shape[-1] == 2:
        typed = jax.random.wrap_key_data(key)
    else:
        raise ValueError(
            "key must be a jax.random.key(...) or jax.random.PRNGKey(...) array, "
            f"got dtype {key.dtype} shape {key.shape}"
        )
    if typed.shape == batch:
        return typed.reshape(-1)
    if typed.shape == ():
        n = math.prod(batch)
        return typed.reshape(1) if batch == () else jax.random.split(typed, n)
    raise ValueError(f"key must be a single key or have the batch shape {batch}, got key shape {typed.shape}")


@full_precision
def ransac_epnp(points_obj, points_px, K, key, config: RansacConfig | None = None, mask=None, *,
                single_program: bool = False) -> PoseEstimate:
    """Robust pose from 2-D/3-D correspondences: RANSAC over EPnP (or P3P) hypotheses, EPnP on the inliers.

    Args:
      points_obj: (..., N, 3) metres, object frame. Leading dimensions are independent problems
        solved in one call (vmap); pad sets of different sizes to one N with ``mask``.
      points_px: (..., N, 2) pixels (OpenCV convention, pixel centres at integers).
      K: (3, 3) intrinsics shared by all problems.
      key: a ``jax.random.key`` (split across the batch) or keys of the batch shape.
      config: :class:`RansacConfig`; ``None`` for the paper's settings.
      mask: (..., N) bool, false for padding; ``None``: all true.
      single_program: run RANSAC, the final fits and the status as one compiled program (one
        dispatch: faster per call for few problems on a CPU; a separate compile per shape),
        instead of stages shared with :func:`epnp`. The results are the same (poses to rounding:
        a single problem runs unbatched there).

    Returns:
      :class:`PoseEstimate` with batch shape ``...``. Never raises inside the computation: too few
      or degenerate or non-finite correspondences come back as ``status``/``ok``, with finite
      outputs. Raises ValueError here for wrong shapes, dtypes or a bad ``K``/config.
    """
    if config is None:
        config = RansacConfig()
    if not isinstance(config, RansacConfig):
        raise ValueError(f"config must be a RansacConfig, got {type(config).__name__}")
    points_obj, points_px, mask, batch = check_correspondences(points_obj, points_px, mask, "mask")
    if mask.dtype != jnp.bool_:
        raise ValueError(f"mask must be a bool array, got dtype {mask.dtype}")
    K = check_intrinsics(K)
    keys = _as_keys(key, batch)
    dtype = float_dtype(points_obj, points_px, K)
    n = points_obj.shape[-2]
    run = ransac_single_program if single_program else _ransac_flat
    est = run(
        points_obj.astype(dtype).reshape(-1, n, 3),
        points_px.astype(dtype).reshape(-1, n, 2),
        K.astype(dtype),
        keys,
        mask.reshape(-1, n),
        config,
    )
    return jax.tree_util.tree_map(lambda x: x.reshape(*batch, *x.shape[1:]), est)

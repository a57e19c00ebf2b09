"""Multi-view triangulation of database keypoints (beyond the paper): the true surface point without
a depth sensor.

The database views have known poses. Each view's ORB keypoints are matched to those of its
neighbouring views (the same resting pose, the nearest yaw steps at least 8 degrees away) under
the epipolar constraint those poses give, and every keypoint seen in two or more views is
triangulated by the linear DLT over all views that see it (Hartley & Zisserman, sec. 12.2),
batched over keypoints with ``vmap``; a wrong match in one view is outvoted by two-view
hypotheses through the keypoint's own view. A keypoint is kept only when the point reprojects
within ``max_reproj_px`` in every view used, the rays meet at an angle of at least
``min_angle_deg`` (depth is determined) and the point lies in front of every camera and inside the
bounding box grown by ``bbox_margin_m``; the others are dropped (how many: ``docs/benchmarks.md``,
pose estimation).

Camera convention (``docs/design.md``): OpenCV pinhole, pixel centres at integer coordinates;
``T_cam_obj`` (4, 4) maps object points into the camera frame.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.geometry import invert_T
from jaxreorient.perception.epnp import normalise_pixels
from jaxreorient.perception.features import descriptor_words, hamming_distances

__all__ = [
    "TriangulateConfig",
    "Triangulation",
    "fundamental_from_poses",
    "match_epipolar",
    "triangulate_points",
    "triangulate_view_keypoints",
    "refine_matches_lk",
]


@dataclasses.dataclass(frozen=True)
class TriangulateConfig:
    """How database keypoints are matched across views and triangulated."""

    neighbours: int = 4
    """Views each view is matched with: the nearest by relative rotation among the views of the
    same resting pose (4: the two yaw steps either side)."""
    max_view_angle_deg: float = 30.0
    """Neighbours whose rotation differs from the view's by more than this are not used (ORB
    descriptors stop matching reliably beyond about 30 degrees of viewpoint change)."""
    min_view_angle_deg: float = 8.0
    """Neighbours closer than this are not used: the depth error of a point grows as one over the
    sine of the baseline angle, so with 5-degree yaw steps the views 10 and 15 degrees away are the
    neighbours, not those 5 degrees away (more accurate poses at Table I's tilted positions:
    ``docs/benchmarks.md``, pose estimation)."""
    epipolar_px: float = 2.0
    """Largest distance (pixels) of a candidate match from the epipolar line of the keypoint,
    checked in both views."""
    ratio: float = 0.8
    """Ratio test among the candidates on the epipolar band: best < ratio x runner-up."""
    max_distance: int = 64
    """Largest Hamming distance (bits of 256) of a match."""
    max_reproj_px: float = 2.0
    """A triangulated point is kept only if it reprojects within this many pixels in every view
    used (a view whose match misses is dropped from the point's track first)."""
    min_angle_deg: float = 3.0
    """Smallest angle (degrees) between the rays of the views used: below it depth is ill-defined."""
    bbox_margin_m: float = 0.01
    """Points farther than this outside the object's bounding box are rejected (metres)."""
    refine: bool = False
    """Refine every match to sub-pixel by Lucas–Kanade tracking (:func:`refine_matches_lk`) when the
    view images are at hand (``build_database``). Off by default: the refined points lie closer to
    the rendered surface, yet the poses estimated from them were worse at the tilted Table I
    positions, also with ``lk_keep_unrefined=False`` (which drops points too; figures in
    ``docs/benchmarks.md``, pose estimation): a point triangulated from two ORB keypoints is where
    ORB puts the feature in every view, as it will in the test image, sub-pixel offsets of the
    pyramid levels included."""
    lk_window_px: int = 11
    """Lucas–Kanade window side (pixels)."""
    lk_levels: int = 1
    """Lucas–Kanade pyramid levels above the base."""
    lk_fb_px: float = 0.3
    """Forward-backward tolerance of a refined match (pixels)."""
    lk_keep_unrefined: bool = True
    """A match whose refinement fails keeps its keypoint position (True) or is dropped (False)."""
    min_views: int = 2
    """Fewest views (the keypoint's own included) a kept point must be consistent with. Two
    rays always meet within the epipolar tolerance, so a match of two different points (an
    occluding contour, a T-junction) passes at 2; a third view exposes most of them."""
    fallback: str = "drop"
    """Keypoints that cannot be triangulated: ``"drop"`` (left out of the database) or ``"bbox"``
    (back-projected onto the bounding box, as in the paper). Dropping is the default: on the tilted
    Table I positions the box points of the non-box objects cost more accuracy than the lost
    coverage. (Lifting them onto a plane fitted to the triangulated points around them was tried
    too, and was less accurate than dropping; figures in ``docs/benchmarks.md``, pose
    estimation.)"""

    def __post_init__(self) -> None:
        if not isinstance(self.neighbours, (int, np.integer)) or isinstance(self.neighbours, bool) or self.neighbours < 1:
            raise ValueError(f"TriangulateConfig.neighbours must be an int >= 1, got {self.neighbours!r}")
        if not (0.0 <= self.min_view_angle_deg < self.max_view_angle_deg <= 180.0):
            raise ValueError("TriangulateConfig needs 0 <= min_view_angle_deg < max_view_angle_deg <= 180, got "
                             f"{self.min_view_angle_deg!r}, {self.max_view_angle_deg!r}")
        for name in ("epipolar_px", "max_reproj_px"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"TriangulateConfig.{name} must be a positive number of pixels, got {v!r}")
        if not (0.0 < self.ratio <= 1.0):
            raise ValueError(f"TriangulateConfig.ratio must lie in (0, 1], got {self.ratio!r}")
        if not (0 <= int(self.max_distance) <= 256):
            raise ValueError(f"TriangulateConfig.max_distance must lie in [0, 256], got {self.max_distance!r}")
        if not (0.0 <= self.min_angle_deg < 90.0):
            raise ValueError(f"TriangulateConfig.min_angle_deg must lie in [0, 90), got {self.min_angle_deg!r}")
        if not (math.isfinite(self.bbox_margin_m) and self.bbox_margin_m >= 0):
            raise ValueError(f"TriangulateConfig.bbox_margin_m must be >= 0, got {self.bbox_margin_m!r}")
        if self.fallback not in ("drop", "bbox"):
            raise ValueError(f"TriangulateConfig.fallback must be 'drop' or 'bbox', got {self.fallback!r}")


@dataclasses.dataclass(frozen=True)
class Triangulation:
    """Result of :func:`triangulate_points` (a pytree; N points, V observation slots)."""

    points_obj: jax.Array
    """(N, 3) metres in the object frame; zeros where not ``ok``."""
    ok: jax.Array
    """(N,) bool: triangulated and every check passed."""
    used: jax.Array
    """(N, V) bool: the observations the point was triangulated from (all within
    ``max_reproj_px``); slot 0 is always among them when ``ok``."""
    reproj_px: jax.Array
    """(N, V) reprojection error (pixels) of the returned point in every slot (0 where masked)."""
    angle_rad: jax.Array
    """(N,) largest angle between the rays of the used views (radians)."""


jax.tree_util.register_dataclass(
    Triangulation, data_fields=["points_obj", "ok", "used", "reproj_px", "angle_rad"], meta_fields=[]
)


# ----------------------------------------------------------------------------------------------
# Kernels for one point.


def _dlt(xy_n: jax.Array, w: jax.Array, P: jax.Array) -> jax.Array:
    """Homogeneous linear triangulation of one point (a kernel: vmap it).

    Args:
      xy_n: (V, 2) normalised image coordinates; w: (V,) 0/1 weights; P: (V, 3, 4) ``[R | t]``
        of each view (object -> camera).

    Returns:
      (4,) homogeneous point, unit norm: the eigenvector of ``A^T A`` with the smallest
      eigenvalue, A the (2V, 4) stack of ``x P_3 - P_1`` and ``y P_3 - P_2`` (cv2.triangulatePoints'
      formulation, over any number of views).
    """
    rows_x = xy_n[:, 0:1] * P[:, 2] - P[:, 0]  # (V, 4)
    rows_y = xy_n[:, 1:2] * P[:, 2] - P[:, 1]
    A = jnp.concatenate([rows_x * w[:, None], rows_y * w[:, None]], axis=0)
    _, vecs = jnp.linalg.eigh(A.T @ A)
    return vecs[:, 0]


def _dehomogenise(X_h: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(4,) -> (3,) point and whether it is finite (not at infinity); double-where, no NaN."""
    w = X_h[3]
    finite = (jnp.abs(w) > 1e-9) & jnp.all(jnp.isfinite(X_h))
    X = X_h[:3] / jnp.where(finite, w, 1.0)
    return jnp.where(finite, X, 0.0), finite


def _reprojection(X: jax.Array, uv: jax.Array, K: jax.Array, P: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Pixel error (V,) and depth (V,) of object point X (3,) in every view."""
    Xc = P[:, :, :3] @ X + P[:, :, 3]  # (V, 3)
    z = Xc[:, 2]
    zs = jnp.where(z > 1e-9, z, 1.0)
    u = K[0, 0] * Xc[:, 0] / zs + K[0, 1] * Xc[:, 1] / zs + K[0, 2]
    v = K[1, 1] * Xc[:, 1] / zs + K[1, 2]
    err = jnp.sqrt((u - uv[:, 0]) ** 2 + (v - uv[:, 1]) ** 2)
    return jnp.where(z > 1e-9, err, jnp.inf), z


def _ray_angle(X: jax.Array, centres: jax.Array, w: jax.Array) -> jax.Array:
    """Largest angle (radians) between the rays from the weighted camera centres (V, 3) to X."""
    d = X - centres
    n = jnp.linalg.norm(d, axis=-1, keepdims=True)
    d = d / jnp.where(n > 1e-12, n, 1.0)
    cos = jnp.clip(d @ d.T, -1.0, 1.0)
    pair = (w[:, None] > 0) & (w[None, :] > 0)
    return jnp.arccos(jnp.min(jnp.where(pair, cos, 1.0)))


def _triangulate_single(uv, mask, K, P, centres, max_reproj_px, min_angle):
    """One point from up to V observations; slot 0 is the reference view and must be kept.

    Hypotheses: the two-view DLT of slot 0 with each other slot; the one whose point reprojects
    within ``max_reproj_px`` in the most slots wins (a wrong match in one neighbour cannot pull
    the point), then the DLT over all slots it explains is the result, checked again.
    """
    V = uv.shape[0]
    dtype = uv.dtype
    xy_n = normalise_pixels(uv, K)
    valid = mask & jnp.all(jnp.isfinite(uv), axis=-1)
    uv = jnp.where(valid[:, None], uv, 0.0)
    xy_n = jnp.where(valid[:, None], xy_n, 0.0)

    def support_of(w):
        X, finite = _dehomogenise(_dlt(xy_n, w, P))
        err, z = _reprojection(X, uv, K, P)
        inl = valid & (err <= max_reproj_px) & (z > 0) & finite
        return inl, jnp.sum(jnp.where(inl, err, 0.0))

    pair_w = (jnp.eye(V, dtype=dtype) + (jnp.arange(V) == 0)[None, :].astype(dtype))[1:]  # (V-1, V): slots {0, j}
    pair_w = jnp.minimum(pair_w, 1.0) * valid.astype(dtype)[None, :]
    inl, err_sum = jax.vmap(support_of)(pair_w)
    pair_ok = valid[1:] & valid[0] & inl[:, 0]
    count = jnp.where(pair_ok, jnp.sum(inl, axis=-1), 0)
    # Most slots explained; ties: the smaller total error.
    score = count.astype(dtype) * 1e6 - jnp.where(pair_ok, err_sum, 0.0)
    best = jnp.argmax(score)
    w_final = jnp.where(count[best] >= 2, inl[best], False).astype(dtype)
    X, finite = _dehomogenise(_dlt(xy_n, w_final, P))
    err, z = _reprojection(X, uv, K, P)
    used = (w_final > 0) & (err <= max_reproj_px) & (z > 0)
    angle = _ray_angle(X, centres, used.astype(dtype))
    ok = (finite & used[0] & (jnp.sum(used) >= 2) & jnp.all(jnp.where(w_final > 0, used, True))
          & (angle >= min_angle))
    return (jnp.where(ok, X, 0.0), ok, used & ok, jnp.where(valid & jnp.isfinite(err), err, 0.0),
            jnp.where(ok, angle, 0.0))


@jax.jit
def _triangulate_batch(points_px, mask, K, T_cam_obj, max_reproj_px, min_angle):
    P = T_cam_obj[..., :3, :]  # (N, V, 3, 4)
    centres = invert_T(T_cam_obj)[..., :3, 3]  # (N, V, 3) camera centres in the object frame
    kernel = jax.vmap(_triangulate_single, in_axes=(0, 0, None, 0, 0, None, None))
    X, ok, used, err, angle = kernel(points_px, mask, K, P, centres, max_reproj_px, min_angle)
    return Triangulation(points_obj=X, ok=ok, used=used, reproj_px=err, angle_rad=angle)


def _check_K(K) -> np.ndarray:
    Kn = np.asarray(K, np.float64)
    if Kn.shape != (3, 3) or not np.all(np.isfinite(Kn)) or Kn[0, 0] <= 0 or Kn[1, 1] <= 0:
        raise ValueError(f"K must be a finite (3, 3) matrix with positive focal lengths, got {Kn.tolist()}")
    return Kn


def triangulate_points(points_px, mask, K, T_cam_obj, *, max_reproj_px: float = 2.0,
                       min_angle_deg: float = 3.0) -> Triangulation:
    """Triangulate N points, each observed in up to V views with known poses (linear DLT, robust to
    one wrong observation per point by two-view hypotheses through the reference slot 0).

    Args:
      points_px: (N, V, 2) pixel observations (pixel centres at integers); slot 0 is the
        reference observation (the keypoint being lifted) and must be among the views used.
      mask: (N, V) bool, which slots hold an observation.
      K: (3, 3) intrinsics shared by every view.
      T_cam_obj: (V, 4, 4) or (N, V, 4, 4) pose of the object in each slot's camera.
      max_reproj_px: pixels; every view used must reproject within it. Traced.
      min_angle_deg: degrees; the smallest accepted largest angle between the used rays. Traced.

    Returns:
      :class:`Triangulation`. NaN-free: points that fail a check (fewer than two consistent
      views, rays too parallel, behind a camera, non-finite input) come back with ``ok`` false
      and zeros. Raises ValueError here for wrong shapes or a bad ``K``/pose.
    """
    points_px = np.asarray(points_px)
    mask = np.asarray(mask)
    if points_px.ndim != 3 or points_px.shape[2] != 2 or points_px.shape[1] < 2:
        raise ValueError(f"points_px must have shape (N, V, 2) with V >= 2, got {points_px.shape}")
    N, V = points_px.shape[:2]
    if mask.shape != (N, V) or mask.dtype != np.bool_:
        raise ValueError(f"mask must be a bool array of shape {(N, V)}, got {mask.dtype} {mask.shape}")
    Kn = _check_K(K)
    T = np.asarray(T_cam_obj, np.float64)
    if T.shape == (V, 4, 4):
        T = np.broadcast_to(T, (N, V, 4, 4))
    if T.shape != (N, V, 4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_cam_obj must be finite of shape {(V, 4, 4)} or {(N, V, 4, 4)}, got {np.shape(T_cam_obj)}")
    if not (math.isfinite(max_reproj_px) and max_reproj_px > 0):
        raise ValueError(f"max_reproj_px must be a positive number of pixels, got {max_reproj_px!r}")
    if not (0.0 <= min_angle_deg < 90.0):
        raise ValueError(f"min_angle_deg must lie in [0, 90), got {min_angle_deg!r}")
    dtype = jnp.result_type(float)
    return _triangulate_batch(jnp.asarray(points_px, dtype), jnp.asarray(mask), jnp.asarray(Kn, dtype),
                              jnp.asarray(T, dtype), jnp.asarray(max_reproj_px, dtype),
                              jnp.asarray(np.deg2rad(min_angle_deg), dtype))


# ----------------------------------------------------------------------------------------------
# Matching under the epipolar constraint.


def fundamental_from_poses(K: np.ndarray, T_cam_obj_a: np.ndarray, T_cam_obj_b: np.ndarray) -> np.ndarray:
    """(3, 3) fundamental matrix ``F_ba`` with ``x_b^T F_ba x_a = 0`` for pixels x (homogeneous) of
    one object point seen in view a and view b (same intrinsics ``K``)."""
    T_b_a = np.asarray(T_cam_obj_b) @ np.linalg.inv(np.asarray(T_cam_obj_a))
    R, t = T_b_a[:3, :3], T_b_a[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    K_inv = np.linalg.inv(K)
    return K_inv.T @ tx @ R @ K_inv


def _epipolar_distances(px_a, px_b, F_ba):
    """(A, B) larger of the two point-to-epipolar-line distances (pixels) for every pair."""
    ha = jnp.concatenate([px_a, jnp.ones_like(px_a[:, :1])], axis=1)  # (A, 3)
    hb = jnp.concatenate([px_b, jnp.ones_like(px_b[:, :1])], axis=1)  # (B, 3)
    la = ha @ F_ba.T  # (A, 3) epipolar lines in b of the points of a
    lb = hb @ F_ba  # (B, 3) epipolar lines in a of the points of b
    alg = jnp.abs(hb @ la.T).T  # (A, B) |x_b^T F x_a|
    na = jnp.maximum(jnp.linalg.norm(la[:, :2], axis=1), 1e-12)
    nb = jnp.maximum(jnp.linalg.norm(lb[:, :2], axis=1), 1e-12)
    return jnp.maximum(alg / na[:, None], alg / nb[None, :])


def _match_epipolar_single(words_a, px_a, valid_a, words_b_t, px_b, valid_b, F_ba, epipolar_px, ratio, max_distance):
    """Kernel for one view pair: (A,) index into b of each keypoint of a, or -1. ``words_b_t`` is
    (8, B), transposed (see :func:`hamming_distances`)."""
    big = jnp.int32(1 << 20)
    d = hamming_distances(words_a, words_b_t)  # (A, B)
    allowed = (_epipolar_distances(px_a, px_b, F_ba) <= epipolar_px) & valid_a[:, None] & valid_b[None, :]
    d = jnp.where(allowed, d, big)
    j = jnp.argmin(d, axis=1)
    rows = jnp.arange(d.shape[0])
    d1 = d[rows, j]
    d2 = jnp.min(d.at[rows, j].set(big), axis=1)
    i_back = jnp.argmin(d, axis=0)  # mutual check: a's best in b has a as its best in a
    ok = (d1 <= max_distance) & (d1.astype(jnp.float32) < ratio * d2.astype(jnp.float32)) & (i_back[j] == rows)
    return jnp.where(ok, j, -1).astype(jnp.int32)


@jax.jit
def _match_epipolar_batch(words_a, px_a, valid_a, words_b_t, px_b, valid_b, F_ba, epipolar_px, ratio, max_distance):
    kernel = jax.vmap(_match_epipolar_single, in_axes=(None, None, None, 0, 0, 0, 0, None, None, None))
    return kernel(words_a, px_a, valid_a, words_b_t, px_b, valid_b, F_ba, epipolar_px, ratio, max_distance)


def match_epipolar(desc_a, px_a, desc_b, px_b, F_ba, *, epipolar_px: float = 2.0, ratio: float = 0.8,
                   max_distance: int = 64) -> np.ndarray:
    """Match ORB keypoints of view a to view b where the epipolar geometry is known.

    Candidates are the keypoints of b within ``epipolar_px`` of the epipolar line (checked both
    ways); among them the Hamming-nearest wins if it passes the ratio test against the runner-up
    on the band, is within ``max_distance`` bits and is mutual.

    Args:
      desc_a: (A, 32) uint8; px_a: (A, 2) pixels; desc_b: (B, 32) uint8; px_b: (B, 2) pixels.
      F_ba: (3, 3) fundamental matrix, ``x_b^T F_ba x_a = 0`` (:func:`fundamental_from_poses`).

    Returns:
      (A,) int index into b, or -1 where no match.
    """
    F = np.asarray(F_ba, np.float64)
    if F.shape != (3, 3) or not np.all(np.isfinite(F)):
        raise ValueError(f"F_ba must be a finite (3, 3) matrix, got {F.shape}")
    wa, wb = descriptor_words(desc_a), descriptor_words(desc_b)
    pa, pb = np.asarray(px_a, np.float64), np.asarray(px_b, np.float64)
    if pa.shape != (len(wa), 2) or pb.shape != (len(wb), 2):
        raise ValueError(f"px_a/px_b must be (A, 2)/(B, 2) to match the descriptors, got {pa.shape}, {pb.shape}")
    if len(wa) == 0:
        return np.zeros(0, np.int64)
    if len(wb) == 0:
        return np.full(len(wa), -1, np.int64)
    dtype = jnp.result_type(float)
    out = _match_epipolar_batch(jnp.asarray(wa), jnp.asarray(pa, dtype), jnp.ones(len(wa), bool), jnp.asarray(wb.T)[None],
                                jnp.asarray(pb, dtype)[None], jnp.ones((1, len(wb)), bool), jnp.asarray(F, dtype)[None],
                                jnp.asarray(epipolar_px, dtype), jnp.asarray(ratio, jnp.float32),
                                jnp.asarray(int(max_distance), jnp.int32))
    return np.asarray(out[0], np.int64)


# ----------------------------------------------------------------------------------------------
# Database views.


def _rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    c = np.clip(0.5 * (np.einsum("...ij,...ij->...", R_a, R_b) - 1.0), -1.0, 1.0)
    return np.degrees(np.arccos(c))


def _neighbours(T_cam_obj_views: np.ndarray, view_condition: np.ndarray, config: TriangulateConfig) -> list[np.ndarray]:
    """Per view, the indices of its neighbours (same condition, nearest rotations in range)."""
    R = T_cam_obj_views[:, :3, :3]
    V = len(R)
    out = []
    for v in range(V):
        ang = _rotation_angle_deg(R[v][None], R)
        cand = np.flatnonzero((view_condition == view_condition[v]) & (ang >= config.min_view_angle_deg)
                              & (ang <= config.max_view_angle_deg))
        cand = cand[np.argsort(ang[cand], kind="stable")][: config.neighbours]
        out.append(cand)
    return out


@jax.jit
def _view_matches(words, words_t, px, valid, v, nb, nb_valid, F_nb, epipolar_px, ratio, max_distance):
    """(n, F) index of each keypoint of view v in each neighbour ``nb`` (n,), or -1 (one compiled
    program for every view: features padded to one count F, neighbours to n)."""
    return _match_epipolar_batch(words[v], px[v], valid[v], words_t[nb], px[nb], valid[nb] & nb_valid[:, None],
                                 F_nb, epipolar_px, ratio, max_distance)


@jax.jit
def _triangulate_view(obs, mask, T_slots, K, max_reproj_px, min_angle):
    """(F, 1 + n, 2) observations (slot 0: the keypoint itself) -> points, ok, used."""
    P = T_slots[:, :3, :]
    centres = invert_T(T_slots)[:, :3, 3]
    kernel = jax.vmap(_triangulate_single, in_axes=(0, 0, None, None, None, None, None))
    X, ok, used, _, _ = kernel(obs, mask, K, P, centres, max_reproj_px, min_angle)
    return X, ok, used


def refine_matches_lk(image_a: np.ndarray, image_b: np.ndarray, px_a: np.ndarray, px_b: np.ndarray,
                      window_px: int = 11, levels: int = 1, max_fb_px: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel correspondents in image b of pixels in image a (Lucas–Kanade, OpenCV), started
    from matched keypoints.

    ORB keypoints sit on their pyramid level's integer grid (up to 1.2^7 = 3.6 px apart at the
    top level) and two views rarely detect the same corner at the same sub-pixel spot: the
    triangulated depth then errs by that offset over the sine of the baseline. Tracking the patch
    around each pixel of a into b finds where *that* pixel went, more precisely than the keypoint
    pair (``docs/benchmarks.md``, pose estimation), so the point triangulated lies on a's ray.

    Args:
      image_a, image_b: (H, W) uint8 grey images. px_a: (M, 2) pixels in a; px_b: (M, 2) their
        matched keypoints in b (the starting guesses).
      window_px: LK window side (pixels; small, so the window stays on one surface).
      levels: LK pyramid levels above the base (the guess is within a few pixels).
      max_fb_px: forward-backward check: tracking the result back into a must land within this
        many pixels of ``px_a``, else the track is rejected.

    Returns:
      ``px_b_refined`` (M, 2) float64 and ``ok`` (M,) bool.
    """
    if len(px_a) == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    import cv2

    pa = np.ascontiguousarray(px_a, np.float32).reshape(-1, 1, 2)
    pb = np.ascontiguousarray(px_b, np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    win = (int(window_px), int(window_px))
    fwd, st_f, _ = cv2.calcOpticalFlowPyrLK(image_a, image_b, pa, pb.copy(), winSize=win, maxLevel=int(levels),
                                            criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    back, st_b, _ = cv2.calcOpticalFlowPyrLK(image_b, image_a, fwd, pa.copy(), winSize=win, maxLevel=int(levels),
                                             criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    fb = np.linalg.norm((back - pa).reshape(-1, 2), axis=1)
    ok = (st_f.ravel() == 1) & (st_b.ravel() == 1) & (fb <= max_fb_px) & np.all(np.isfinite(fwd.reshape(-1, 2)), axis=1)
    return fwd.reshape(-1, 2).astype(np.float64), ok


def triangulate_view_keypoints(points_px, descriptors, T_cam_obj_views, view_condition, K, bbox_size,
                               config: TriangulateConfig = TriangulateConfig(), images=None, progress=None):
    """Triangulate every database view's keypoints from its neighbouring views.

    Args:
      points_px: list over V views of (N_v, 2) float keypoint pixels.
      descriptors: list over V views of (N_v, 32) uint8 ORB descriptors.
      T_cam_obj_views: (V, 4, 4) each view's object pose in the camera.
      view_condition: (V,) int resting condition of each view (neighbours share it).
      K: (3, 3) intrinsics; bbox_size: (3,) metres, the object's bounding box ``[0, size]``.
      images: optional list over V views of (H, W) uint8 grey images; when given (and
        ``config.refine``), every match is refined to sub-pixel by :func:`refine_matches_lk`.
      progress: optional callable ``progress(n)`` after each view.

    Returns:
      Lists over views of ``points_obj`` (N_v, 3) float32 (zeros where not ok), ``ok`` (N_v,) bool
      and ``num_views`` (N_v,) int32, the views each point was triangulated from (0 where not ok).
    """
    V = len(points_px)
    T_views = np.asarray(T_cam_obj_views, np.float64)
    cond = np.asarray(view_condition)
    if len(descriptors) != V or T_views.shape != (V, 4, 4) or cond.shape != (V,):
        raise ValueError(f"need one descriptor set, pose and condition per view: {V} point sets, "
                         f"{len(descriptors)} descriptor sets, poses {T_views.shape}, conditions {cond.shape}")
    if not np.all(np.isfinite(T_views)):
        raise ValueError("T_cam_obj_views contains NaN or inf")
    if images is not None and len(images) != V:
        raise ValueError(f"images must hold one (H, W) uint8 image per view ({V}), got {len(images)}")
    refine = images is not None and config.refine
    Kn = _check_K(K)
    size = np.asarray(bbox_size, np.float64)
    counts = [len(p) for p in points_px]
    F = max(1, max(counts) if counts else 1)
    n = int(config.neighbours)
    words = np.zeros((V, F, 8), np.uint32)
    px = np.zeros((V, F, 2), np.float64)
    valid = np.zeros((V, F), bool)
    for v in range(V):
        k = counts[v]
        if np.asarray(descriptors[v]).shape != (k, 32):
            raise ValueError(f"view {v}: {k} keypoints but descriptors of shape {np.asarray(descriptors[v]).shape}")
        words[v, :k] = descriptor_words(descriptors[v])
        px[v, :k] = points_px[v]
        valid[v, :k] = np.all(np.isfinite(px[v, :k]), axis=1)
        if refine:
            img = np.asarray(images[v])
            if img.dtype != np.uint8 or img.ndim != 2:
                raise ValueError(f"images[{v}] must be an (H, W) uint8 grey image, got {img.shape} {img.dtype}")
    dtype = jnp.result_type(float)
    words_j, px_j, valid_j = jnp.asarray(words), jnp.asarray(px, dtype), jnp.asarray(valid)
    words_t_j = jnp.asarray(np.ascontiguousarray(words.transpose(0, 2, 1)))
    K_j = jnp.asarray(Kn, dtype)
    match_thr = [jnp.asarray(config.epipolar_px, dtype), jnp.asarray(config.ratio, jnp.float32),
                 jnp.asarray(int(config.max_distance), jnp.int32)]
    tri_thr = [jnp.asarray(config.max_reproj_px, dtype), jnp.asarray(np.deg2rad(config.min_angle_deg), dtype)]
    lo, hi = -config.bbox_margin_m, size + config.bbox_margin_m
    points_out, ok_out, views_out = [], [], []
    for v, nbrs in enumerate(_neighbours(T_views, cond, config)):
        k = counts[v]
        if k == 0 or len(nbrs) == 0:
            points_out.append(np.zeros((k, 3), np.float32))
            ok_out.append(np.zeros(k, bool))
            views_out.append(np.zeros(k, np.int32))
            if progress is not None:
                progress(1)
            continue
        nb = np.zeros(n, np.int32)
        nb[: len(nbrs)] = nbrs
        nb_valid = np.arange(n) < len(nbrs)
        F_nb = np.stack([fundamental_from_poses(Kn, T_views[v], T_views[w]) for w in nb])
        match = np.asarray(_view_matches(words_j, words_t_j, px_j, valid_j, jnp.int32(v), jnp.asarray(nb),
                                         jnp.asarray(nb_valid), jnp.asarray(F_nb, dtype), *match_thr))  # (n, F)
        obs = np.zeros((F, 1 + n, 2))
        mask = np.zeros((F, 1 + n), bool)
        obs[:, 0], mask[:, 0] = px[v], valid[v]
        for j in range(len(nbrs)):
            sel = np.flatnonzero(match[j] >= 0)
            target = px[nb[j]][match[j][sel]]
            if refine and len(sel):
                refined, good = refine_matches_lk(images[v], images[nb[j]], px[v][sel], target, config.lk_window_px,
                                                  config.lk_levels, config.lk_fb_px)
                if config.lk_keep_unrefined:
                    # A match LK cannot track stays as the keypoint pair (less accurate, but the
                    # database keeps its coverage: fewer points cost more pose accuracy than noisier ones).
                    target = np.where(good[:, None], refined, target)
                else:
                    sel, target = sel[good], refined[good]
            obs[sel, 1 + j] = target
            mask[sel, 1 + j] = True
        T_slots = np.concatenate([T_views[v][None], T_views[nb]])
        X, ok, used = _triangulate_view(jnp.asarray(obs, dtype), jnp.asarray(mask), jnp.asarray(T_slots, dtype), K_j,
                                        *tri_thr)
        X = np.asarray(X)[:k]
        n_used = np.asarray(used)[:k].sum(axis=1)
        ok = np.asarray(ok)[:k] & np.all((X >= lo) & (X <= hi), axis=1) & (n_used >= config.min_views)
        points_out.append(np.where(ok[:, None], X, 0.0).astype(np.float32))
        ok_out.append(ok)
        views_out.append(np.where(ok, n_used, 0).astype(np.int32))
        if progress is not None:
            progress(1)
    return points_out, ok_out, views_out


"""Back-projection of image points onto the object: Möller–Trumbore ray/triangle tests against the
bounding box (paper Sec. IV-B) or against the object's own triangle mesh (the paper's method with
the exact surface), and a depth-image variant (beyond the paper: the rendered surface).

Camera convention (``docs/design.md``): OpenCV pinhole, x right, y down, z forward, pixel centres at
integer coordinates; ``T_cam_obj`` (4, 4) maps object points into the camera frame.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxreorient.geometry import invert_T

__all__ = ["ray_triangle", "ray_mesh", "cast_rays_mesh", "backproject_to_box", "backproject_to_mesh",
           "backproject_depth", "pixel_rays_cam", "MESH_CHUNK_TRIANGLES"]

MESH_CHUNK_TRIANGLES = 256
"""Triangles tested per step of :func:`cast_rays_mesh` (memory grows with rays x chunk, not the mesh)."""


def _barycentric_tol(dtype) -> float:
    # Rays through a shared edge must hit at least one of its two triangles despite rounding.
    return 64.0 * float(jnp.finfo(dtype).eps)


def ray_triangle(origin: jax.Array, direction: jax.Array, triangle: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Möller–Trumbore intersection of one ray with one triangle (a kernel: vmap it).

    Args:
      origin: (3,) ray origin.
      direction: (3,) ray direction (any non-zero length).
      triangle: (3, 3) vertices, one per row, in the same frame as the ray.

    Returns:
      ``hit`` () bool, true when the ray meets the triangle (edges included) at ``t > 0``, and
      ``t`` () the ray parameter of the hit (``origin + t * direction``, in units of
      ``|direction|``); 0 when there is no hit. Rays parallel to the triangle's plane, and
      non-finite input, miss.
    """
    dtype = jnp.result_type(origin, direction, triangle)
    v0, v1, v2 = triangle[0], triangle[1], triangle[2]
    e1, e2 = v1 - v0, v2 - v0
    p = jnp.cross(direction, e2)
    det = jnp.dot(e1, p)
    # Parallel test relative to the sizes involved, so it is unit-free.
    scale = jnp.linalg.norm(e1) * jnp.linalg.norm(e2) * jnp.linalg.norm(direction)
    parallel = ~(jnp.abs(det) > 1e-12 * scale) | ~jnp.isfinite(det)
    inv_det = 1.0 / jnp.where(parallel, 1.0, det)  # double-where: no inf/NaN on the miss branch
    s = origin - v0
    u = jnp.dot(s, p) * inv_det
    q = jnp.cross(s, e1)
    v = jnp.dot(direction, q) * inv_det
    t = jnp.dot(e2, q) * inv_det
    tol = _barycentric_tol(dtype)
    hit = (~parallel) & (u >= -tol) & (v >= -tol) & (u + v <= 1.0 + tol) & (t > 0) & jnp.isfinite(t)
    return hit, jnp.where(hit, t, 0.0)


def ray_mesh(origin: jax.Array, direction: jax.Array, triangles: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Nearest hit of one ray with a triangle soup (e.g. the 12 triangles of a box).

    Args:
      origin: (3,); direction: (3,); triangles: (T, 3, 3), all in one frame.

    Returns:
      ``hit`` () bool and ``t`` () the smallest positive ray parameter over the triangles (0 if none).
    """
    hits, ts = jax.vmap(ray_triangle, in_axes=(None, None, 0))(origin, direction, triangles)
    t_min = jnp.min(jnp.where(hits, ts, jnp.inf))
    hit = jnp.any(hits)
    return hit, jnp.where(hit, t_min, 0.0)


def _chunked_triangles(triangles, chunk: int):
    """(T, 3, 3) -> (C, chunk, 3, 3), padded with all-zero triangles (degenerate: every ray misses)."""
    n = triangles.shape[0]
    c = -(-n // chunk)
    pad = c * chunk - n
    if pad:
        triangles = jnp.concatenate([triangles, jnp.zeros((pad, 3, 3), triangles.dtype)])
    return triangles.reshape(c, chunk, 3, 3)


@functools.partial(jax.jit, static_argnames=("chunk",))
def _cast_rays_mesh(origins, directions, triangles, chunk):
    chunks = _chunked_triangles(triangles, chunk)
    per_ray = jax.vmap(ray_mesh, in_axes=(0, 0, None))

    def step(best, tri):
        hit, t = per_ray(origins, directions, tri)
        return jnp.minimum(best, jnp.where(hit, t, jnp.inf)), None

    init = jnp.full(origins.shape[:1], jnp.inf, jnp.result_type(origins, directions, triangles))
    best, _ = jax.lax.scan(step, init, chunks)
    hit = jnp.isfinite(best) & jnp.all(jnp.isfinite(origins), -1) & jnp.all(jnp.isfinite(directions), -1)
    return hit, jnp.where(hit, best, 0.0)


def _check_triangles(triangles, name: str = "triangles_obj"):
    triangles = jnp.asarray(triangles)
    if triangles.ndim != 3 or triangles.shape[1:] != (3, 3) or triangles.shape[0] < 1:
        raise ValueError(f"{name} must have shape (T, 3, 3) with T >= 1, got {triangles.shape}")
    return triangles


def _check_chunk(chunk) -> int:
    if not (isinstance(chunk, (int, np.integer)) and int(chunk) >= 1):
        raise ValueError(f"chunk must be a positive int, got {chunk!r}")
    return int(chunk)


def cast_rays_mesh(origins, directions, triangles, *, chunk: int = MESH_CHUNK_TRIANGLES) -> tuple[jax.Array, jax.Array]:
    """Nearest hit of each of N rays with a triangle mesh of any size, ``chunk`` triangles at a time.

    :func:`ray_mesh` (Möller–Trumbore, :func:`ray_triangle`) over the triangles in chunks under
    ``lax.scan``, keeping each ray's nearest hit, so memory is O(N x chunk) for a mesh of any size.

    Args:
      origins: (N, 3) ray origins; directions: (N, 3) ray directions (any non-zero length);
        triangles: (T, 3, 3) vertices, all in one frame (e.g. metres in the object frame).
      chunk: triangles per scan step (static: a new value compiles anew).

    Returns:
      ``hit`` (N,) bool and ``t`` (N,) the smallest positive ray parameter (in units of
      ``|direction|``; 0 where the ray misses). NaN-free; non-finite rays miss.
    """
    origins, directions = jnp.asarray(origins), jnp.asarray(directions)
    if origins.ndim != 2 or origins.shape[1] != 3 or directions.shape != origins.shape:
        raise ValueError(f"origins and directions must both have shape (N, 3), got {origins.shape}, {directions.shape}")
    triangles = _check_triangles(triangles, "triangles")
    origins, directions, triangles = _as_float(origins, directions, triangles)
    return _cast_rays_mesh(origins, directions, triangles, _check_chunk(chunk))


def pixel_rays_cam(points_px: jax.Array, K: jax.Array) -> jax.Array:
    """(N, 2) pixels -> (N, 3) ray directions ``K^-1 [u, v, 1]`` in the camera frame (z = 1, so
    a ray parameter is a depth along the optical axis)."""
    fx, fy, skew, cx, cy = K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]
    y = (points_px[..., 1] - cy) / fy
    x = (points_px[..., 0] - cx - skew * y) / fx
    return jnp.stack([x, y, jnp.ones_like(x)], axis=-1)


@jax.jit
def _backproject_to_box(points_px, K, T_cam_obj, triangles_obj):
    T_obj_cam = invert_T(T_cam_obj)
    origin_obj = T_obj_cam[:3, 3]  # the camera centre in the object frame
    dirs_obj = pixel_rays_cam(points_px, K) @ T_obj_cam[:3, :3].T
    hit, t = jax.vmap(ray_mesh, in_axes=(None, 0, None))(origin_obj, dirs_obj, triangles_obj)
    hit = hit & jnp.all(jnp.isfinite(dirs_obj), axis=-1)
    points_obj = origin_obj + t[:, None] * dirs_obj
    return jnp.where(hit[:, None], points_obj, 0.0), hit


def _as_float(*arrays):
    dtype = jnp.result_type(float, *[jnp.asarray(a).dtype for a in arrays])
    return [jnp.asarray(a, dtype) for a in arrays]


def _check_common(points_px, K, T_cam_obj):
    points_px, K, T_cam_obj = jnp.asarray(points_px), jnp.asarray(K), jnp.asarray(T_cam_obj)
    if points_px.ndim != 2 or points_px.shape[1] != 2:
        raise ValueError(f"points_px must have shape (N, 2), got {points_px.shape}")
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    if T_cam_obj.shape != (4, 4):
        raise ValueError(f"T_cam_obj must have shape (4, 4), got {T_cam_obj.shape}")
    try:
        Kn = np.asarray(K, np.float64)
    except jax.errors.TracerArrayConversionError:
        Kn = None
    if Kn is not None and not (np.all(np.isfinite(Kn)) and Kn[0, 0] > 0 and Kn[1, 1] > 0):
        raise ValueError(f"K must be finite with positive focal lengths, got {Kn.tolist()}")
    return points_px, K, T_cam_obj


def backproject_to_box(points_px, K, T_cam_obj, triangles_obj) -> tuple[jax.Array, jax.Array]:
    """Cast a ray from the camera centre through each pixel and intersect it with the box.

    Args:
      points_px: (N, 2) pixel coordinates (u right, v down; pixel centres at integers).
      K: (3, 3) intrinsics.
      T_cam_obj: (4, 4) object pose in the camera (maps object points to camera points).
      triangles_obj: (T, 3, 3) triangles in the object frame, e.g. the (12, 3, 3) of
        :meth:`jaxreorient.spec.ObjectSpec.bbox_triangles_obj`.

    Returns:
      ``points_obj`` (N, 3) metres, the nearest hit in front of the camera in the object frame
      (zeros where the ray misses), and ``hit`` (N,) bool. NaN-free; non-finite pixels miss.
    """
    points_px, K, T_cam_obj = _check_common(points_px, K, T_cam_obj)
    triangles_obj = _check_triangles(triangles_obj)
    return _backproject_to_box(*_as_float(points_px, K, T_cam_obj, triangles_obj))


@functools.partial(jax.jit, static_argnames=("chunk",))
def _backproject_to_mesh(points_px, K, T_cam_obj, triangles_obj, chunk):
    T_obj_cam = invert_T(T_cam_obj)
    dirs_obj = pixel_rays_cam(points_px, K) @ T_obj_cam[:3, :3].T
    origins_obj = jnp.broadcast_to(T_obj_cam[:3, 3], dirs_obj.shape)
    hit, t = _cast_rays_mesh(origins_obj, dirs_obj, triangles_obj, chunk)
    points_obj = origins_obj + t[:, None] * dirs_obj
    return jnp.where(hit[:, None], points_obj, 0.0), hit


def backproject_to_mesh(points_px, K, T_cam_obj, triangles_obj, *,
                        chunk: int = MESH_CHUNK_TRIANGLES) -> tuple[jax.Array, jax.Array]:
    """Cast a ray from the camera centre through each pixel onto the object's own triangle mesh.

    The paper's Möller–Trumbore back-projection with the exact surface instead of the bounding box:
    :func:`backproject_to_box`'s rays, intersected by :func:`cast_rays_mesh` (``chunk`` triangles
    at a time, so a scan of 10^5 triangles fits in memory).

    Args:
      points_px: (N, 2) pixel coordinates (u right, v down; pixel centres at integers).
      K: (3, 3) intrinsics.
      T_cam_obj: (4, 4) object pose in the camera (maps object points to camera points).
      triangles_obj: (T, 3, 3) the object's triangles in the object frame, metres.
      chunk: triangles per scan step (static).

    Returns:
      ``points_obj`` (N, 3) metres, the nearest hit in front of the camera in the object frame
      (zeros where the ray misses), and ``hit`` (N,) bool. NaN-free; non-finite pixels miss.
    """
    points_px, K, T_cam_obj = _check_common(points_px, K, T_cam_obj)
    triangles_obj = _check_triangles(triangles_obj)
    return _backproject_to_mesh(*_as_float(points_px, K, T_cam_obj, triangles_obj), _check_chunk(chunk))


def _depth_nearest(depth, u, v):
    H, W = depth.shape
    col = jnp.floor(u + 0.5)
    row = jnp.floor(v + 0.5)
    inside = (col >= 0) & (col <= W - 1) & (row >= 0) & (row <= H - 1)
    c = jnp.clip(jnp.where(inside, col, 0), 0, W - 1).astype(jnp.int32)
    r = jnp.clip(jnp.where(inside, row, 0), 0, H - 1).astype(jnp.int32)
    z = depth[r, c]
    valid = inside & jnp.isfinite(z) & (z > 0)
    return jnp.where(valid, z, 0.0), valid


def _depth_bilinear(depth, u, v):
    H, W = depth.shape
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    u = jnp.where(inside, u, 0.0)
    v = jnp.where(inside, v, 0.0)
    c0 = jnp.clip(jnp.floor(u), 0, W - 1)
    r0 = jnp.clip(jnp.floor(v), 0, H - 1)
    fu, fv = u - c0, v - r0
    c0i, r0i = c0.astype(jnp.int32), r0.astype(jnp.int32)
    c1i, r1i = jnp.minimum(c0i + 1, W - 1), jnp.minimum(r0i + 1, H - 1)
    corners = jnp.stack([depth[r0i, c0i], depth[r0i, c1i], depth[r1i, c0i], depth[r1i, c1i]], -1)
    weights = jnp.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], -1)
    # A neighbour with zero weight may be invalid (image border, exact pixel centre); any other
    # invalid neighbour (hole, background at depth 0) invalidates the sample.
    good = jnp.isfinite(corners) & (corners > 0)
    valid = inside & jnp.all(good | (weights == 0), axis=-1)
    z = jnp.sum(jnp.where(good, corners, 0.0) * weights, axis=-1)
    return jnp.where(valid, z, 0.0), valid


@functools.partial(jax.jit, static_argnames=("interpolation",))
def _backproject_depth(points_px, depth, K, T_cam_obj, max_depth, interpolation):
    finite = jnp.all(jnp.isfinite(points_px), axis=-1)
    uv = jnp.where(finite[:, None], points_px, -1.0)
    sample = _depth_bilinear if interpolation == "bilinear" else _depth_nearest
    z, valid = sample(depth, uv[:, 0], uv[:, 1])
    valid = valid & finite & (z <= max_depth)
    points_cam = pixel_rays_cam(uv, K) * z[:, None]
    T_obj_cam = invert_T(T_cam_obj)
    points_obj = points_cam @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3]
    return jnp.where(valid[:, None], points_obj, 0.0), valid


def backproject_depth(
    points_px, depth, K, T_cam_obj, *, interpolation: str = "nearest", max_depth: float = float("inf")
) -> tuple[jax.Array, jax.Array]:
    """Lift pixels to 3-D object points with a depth image (the true surface, beyond the paper).

    Args:
      points_px: (N, 2) pixel coordinates (pixel centres at integers).
      depth: (H, W) metres along the optical axis (z, not ray length); 0, negative or non-finite
        entries are holes.
      K: (3, 3) intrinsics; T_cam_obj: (4, 4) object pose in the camera.
      interpolation: ``"nearest"`` (the pixel whose centre is nearest; safe at depth edges) or
        ``"bilinear"`` (sub-pixel; blends across an edge, so it is invalid next to holes).
      max_depth: metres; deeper samples (e.g. a renderer's far plane) are invalid. Traced.

    Returns:
      ``points_obj`` (N, 3) metres in the object frame (zeros where invalid) and ``valid`` (N,)
      bool: inside the image and a usable depth. NaN-free.
    """
    points_px, K, T_cam_obj = _check_common(points_px, K, T_cam_obj)
    depth = jnp.asarray(depth)
    if depth.ndim != 2 or min(depth.shape) < 1:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    if interpolation not in ("nearest", "bilinear"):
        raise ValueError(f"interpolation must be 'nearest' or 'bilinear', got {interpolation!r}")
    points_px, depth, K, T_cam_obj = _as_float(points_px, depth, K, T_cam_obj)
    return _backproject_depth(points_px, depth, K, T_cam_obj, jnp.asarray(max_depth, depth.dtype), interpolation)

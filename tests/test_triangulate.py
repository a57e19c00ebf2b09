"""Multi-view triangulation of database keypoints against independent references: OpenCV's
``triangulatePoints`` (two views) and a numpy SVD DLT (many views) on synthetic points, the
rendered depth back-projection on MuJoCo images, ``cv2.findFundamentalMat`` for the epipolar
geometry; bad input as status or ValueError.

Shapes are fixed (``N_POINTS`` points, ``V_SLOTS`` slots) so every test shares one compile."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxreorient.perception.database import Database, build_databases
from jaxreorient.perception.estimator import PoseEstimator
from jaxreorient.perception.triangulate import (
    TriangulateConfig,
    fundamental_from_poses,
    match_epipolar,
    triangulate_points,
)
from sim import CameraConfig, SimWorld
from sim.views import database_view_poses, render_database_views

# float64: these tests compare against cv2.triangulatePoints in float64.
pytestmark = pytest.mark.float64

K = np.array([[800.0, 0.0, 319.5], [0.0, 800.0, 319.5], [0.0, 0.0, 1.0]])  # 640 x 640
N_POINTS = 64
V_SLOTS = 5


def orbit_poses(rng, n_views: int, step_deg: float) -> np.ndarray:
    """(n_views, 4, 4) T_cam_obj of an object turned about its vertical axis in ``step_deg`` steps
    in front of a camera looking down at it, as the database views are."""
    R_tilt = Rotation.from_euler("x", -120, degrees=True).as_matrix()  # camera looks down 30 degrees
    yaw0 = rng.uniform(0, 360)
    out = []
    for k in range(n_views):
        T = np.eye(4)
        T[:3, :3] = R_tilt @ Rotation.from_euler("z", yaw0 + k * step_deg, degrees=True).as_matrix()
        T[:3, 3] = np.array([0.0, 0.0, 1.0]) - T[:3, :3] @ np.array([0.1, 0.1, 0.1])
        out.append(T)
    return np.stack(out)


def project(points_obj, T):
    X = points_obj @ T[:3, :3].T + T[:3, 3]
    return X[:, :2] / X[:, 2:] * K[0, 0] + K[0, 2]


def dlt_reference(uv_n: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Homogeneous DLT by numpy SVD: uv_n (V, 2) normalised coordinates, P (V, 3, 4)."""
    A = np.concatenate([uv_n[:, :1] * P[:, 2] - P[:, 0], uv_n[:, 1:] * P[:, 2] - P[:, 1]])
    X = np.linalg.svd(A)[2][-1]
    return X[:3] / X[3]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_views_match_cv2_triangulate_points(seed):
    rng = np.random.default_rng(seed)
    T = orbit_poses(rng, 2, rng.uniform(8, 25))
    P_obj = rng.uniform(0, 0.2, (N_POINTS, 3))
    uv = np.stack([project(P_obj, T[v]) + rng.normal(0, 0.3, (N_POINTS, 2)) for v in range(2)], axis=1)
    obs = np.zeros((N_POINTS, V_SLOTS, 2))
    obs[:, :2] = uv
    mask = np.zeros((N_POINTS, V_SLOTS), bool)
    mask[:, :2] = True
    res = triangulate_points(obs, mask, K, np.concatenate([T, np.broadcast_to(np.eye(4), (3, 4, 4))]),
                             max_reproj_px=3.0, min_angle_deg=1.0)
    # OpenCV's DLT on the same linear system: normalised coordinates, P = [R | t].
    uv_n = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, None).reshape(N_POINTS, 2, 2)
    X_h = cv2.triangulatePoints(T[0, :3], T[1, :3], uv_n[:, 0].T.copy(), uv_n[:, 1].T.copy())
    X_cv = (X_h[:3] / X_h[3]).T
    ok = np.asarray(res.ok)
    assert ok.all()
    np.testing.assert_allclose(np.asarray(res.points_obj), X_cv, atol=1e-6)
    assert np.asarray(res.used)[:, :2].all() and not np.asarray(res.used)[:, 2:].any()
    # With 0.3 px noise and 8-25 degrees of baseline the points are within a few mm of the truth.
    assert np.median(np.linalg.norm(X_cv - P_obj, axis=1)) < 4e-3


@pytest.mark.parametrize("seed", [3, 4])
def test_many_views_with_one_wrong_observation(seed):
    """Five views, one observation per point displaced by 20-40 px: the point equals the SVD DLT of
    the other four and the wrong slot is not used."""
    rng = np.random.default_rng(seed)
    T = orbit_poses(rng, V_SLOTS, 10.0)
    P_obj = rng.uniform(0, 0.2, (N_POINTS, 3))
    obs = np.stack([project(P_obj, T[v]) + rng.normal(0, 0.2, (N_POINTS, 2)) for v in range(V_SLOTS)], axis=1)
    bad = rng.integers(1, V_SLOTS, N_POINTS)  # never the reference slot 0
    direction = rng.normal(size=(N_POINTS, 2))
    obs[np.arange(N_POINTS), bad] += direction / np.linalg.norm(direction, axis=1, keepdims=True) * rng.uniform(20, 40, (N_POINTS, 1))
    mask = np.ones((N_POINTS, V_SLOTS), bool)
    res = triangulate_points(obs, mask, K, T, max_reproj_px=2.0, min_angle_deg=3.0)
    used = np.asarray(res.used)
    assert np.asarray(res.ok).all()
    assert not used[np.arange(N_POINTS), bad].any()
    assert used.sum(axis=1).min() == V_SLOTS - 1
    uv_n = (obs - K[:2, 2]) / K[0, 0]
    for i in range(0, N_POINTS, 7):
        keep = np.arange(V_SLOTS) != bad[i]
        ref = dlt_reference(uv_n[i, keep], T[keep, :3])
        np.testing.assert_allclose(np.asarray(res.points_obj)[i], ref, atol=1e-6)
    assert np.max(np.asarray(res.reproj_px)[used]) <= 2.0


def test_bad_observations_are_a_status_and_bad_shapes_raise():
    rng = np.random.default_rng(5)
    T = orbit_poses(rng, V_SLOTS, 10.0)
    P_obj = rng.uniform(0, 0.2, (N_POINTS, 3))
    obs = np.stack([project(P_obj, T[v]) for v in range(V_SLOTS)], axis=1)
    mask = np.ones((N_POINTS, V_SLOTS), bool)
    mask[0, 1:] = False  # one view only: depth undetermined
    obs[1, 0] = np.nan  # the reference observation is not finite
    mask[2, 2:] = False
    obs[2, 1] = obs[2, 0] + 60.0  # two views that disagree: no consistent pair
    T_same = T.copy()
    T_same[:] = T[0]  # every slot the same camera: parallel rays
    res = triangulate_points(obs, mask, K, T, max_reproj_px=2.0, min_angle_deg=3.0)
    res_same = triangulate_points(obs, np.ones_like(mask), K, T_same, max_reproj_px=2.0, min_angle_deg=3.0)
    for r in (res, res_same):
        for leaf in (r.points_obj, r.reproj_px, r.angle_rad):
            assert np.all(np.isfinite(np.asarray(leaf)))
    ok = np.asarray(res.ok)
    assert not ok[:3].any() and ok[3:].all()
    assert not np.asarray(res_same.ok).any()
    np.testing.assert_array_equal(np.asarray(res.points_obj)[:3], 0.0)
    with pytest.raises(ValueError, match="points_px must have shape"):
        triangulate_points(obs[:, :1], mask[:, :1], K, T[:1])
    with pytest.raises(ValueError, match="mask must be a bool array"):
        triangulate_points(obs, mask.astype(int), K, T)
    with pytest.raises(ValueError, match="T_cam_obj must be finite"):
        triangulate_points(obs, mask, K, np.full((V_SLOTS, 4, 4), np.nan))
    with pytest.raises(ValueError, match="K must be a finite"):
        triangulate_points(obs, mask, np.zeros((3, 3)), T)
    with pytest.raises(ValueError, match="fallback"):
        TriangulateConfig(fallback="depth")
    with pytest.raises(ValueError, match="neighbours"):
        TriangulateConfig(neighbours=0)


@pytest.mark.parametrize("seed", [6, 7])
def test_fundamental_matrix_agrees_with_opencv(seed):
    rng = np.random.default_rng(seed)
    T = orbit_poses(rng, 2, rng.uniform(5, 30))
    P_obj = rng.uniform(0, 0.2, (N_POINTS, 3))
    a, b = project(P_obj, T[0]), project(P_obj, T[1])
    F = fundamental_from_poses(K, T[0], T[1])
    ha, hb = np.c_[a, np.ones(N_POINTS)], np.c_[b, np.ones(N_POINTS)]
    lines = ha @ F.T
    dist = np.abs(np.sum(hb * lines, axis=1)) / np.linalg.norm(lines[:, :2], axis=1)
    assert dist.max() < 1e-6  # pixels
    F_cv, _ = cv2.findFundamentalMat(a, b, cv2.FM_8POINT)

    def unit(M):  # a fundamental matrix is defined up to scale and sign
        return M / np.linalg.norm(M) * np.sign(M.flat[np.argmax(np.abs(M))])

    np.testing.assert_allclose(unit(F), unit(F_cv), atol=1e-5)


@pytest.fixture(scope="module")
def juice_box_views():
    """The juice box standing upright, 24 views 15 degrees apart at 384 px, with depth."""
    with SimWorld("juice_box", camera=CameraConfig(width=384, height=384)) as world:
        poses = database_view_poses(world, yaw_step_deg=15.0, conditions=[0])
        views = list(render_database_views(world, poses))
        return views, world.spec, world.K, world.T_world_cam


def test_triangulated_points_agree_with_depth_backprojection(juice_box_views, tmp_path):
    """The same ORB keypoints lifted by the rendered depth (the reference) and by triangulation
    across neighbouring views, with and without the sub-pixel refinement."""
    views, spec, Kv, _ = juice_box_views
    dbs = build_databases(views, spec, Kv, methods=("depth", "triangulate"), triangulate=TriangulateConfig(refine=True))
    plain = build_databases(views, spec, Kv, methods=("triangulate",))
    depth = dbs["depth"]
    key = {(int(v), float(p[0]), float(p[1])): i for i, (v, p) in enumerate(zip(depth.view_index, depth.points_px))}
    # Measured: refined 55% kept, median 2.7 mm, 90th percentile 12 mm; keypoints alone 55%, 3.6, 18 mm
    # (a pixel is about 2 mm at this size and distance, the baseline 15-30 degrees).
    medians = []
    for db, median_mm, p90_mm, kept in ((dbs["triangulate"], 3.3, 15.0, 0.45), (plain["triangulate"], 4.5, 25.0, 0.45)):
        assert db.backproject == "triangulate" and kept * len(depth) < len(db) <= len(depth)
        ref = depth.points_obj[[key[(int(v), float(p[0]), float(p[1]))] for v, p in zip(db.view_index, db.points_px)]]
        err_mm = 1e3 * np.linalg.norm(db.points_obj - ref, axis=1)
        assert np.median(err_mm) < median_mm and np.percentile(err_mm, 90) < p90_mm, (np.median(err_mm),
                                                                                     np.percentile(err_mm, 90))
        medians.append(np.median(err_mm))
        # Every point reprojects onto its own keypoint (it lies on the keypoint's ray), checked by OpenCV.
        for v in (0, 11):
            sel = db.view_index == v
            T = db.T_cam_obj_views[v]
            px, _ = cv2.projectPoints(db.points_obj[sel].astype(np.float64), cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], Kv, None)
            assert np.abs(px.reshape(-1, 2) - db.points_px[sel]).max() < 2.0
    assert medians[0] < medians[1]  # the sub-pixel refinement brings the points closer to the surface
    db = plain["triangulate"]
    assert db.params["triangulate"]["refine"] is False
    back = Database.load(db.save(tmp_path / "tri.npz"), expected_object="juice_box")
    assert back.backproject == "triangulate" and len(back) == len(db)


def test_epipolar_matches_lie_on_their_lines(juice_box_views):
    views, _, Kv, _ = juice_box_views
    from jaxreorient.perception.features import detect_orb

    (pa, da), (pb, dbb) = (detect_orb(views[i].rgb, mask=views[i].mask) for i in (3, 4))
    F = fundamental_from_poses(Kv, views[3].T_cam_obj, views[4].T_cam_obj)
    m = match_epipolar(da, pa, dbb, pb, F, epipolar_px=2.0)
    sel = np.flatnonzero(m >= 0)
    assert len(sel) > 50
    ha, hb = np.c_[pa[sel], np.ones(len(sel))], np.c_[pb[m[sel]], np.ones(len(sel))]
    lines = ha @ F.T
    assert (np.abs(np.sum(hb * lines, axis=1)) / np.linalg.norm(lines[:, :2], axis=1)).max() <= 2.0 + 1e-6
    assert len(np.unique(m[sel])) == len(sel)  # mutual: one-to-one
    assert match_epipolar(da[:0], pa[:0], dbb, pb, F).shape == (0,)
    with pytest.raises(ValueError, match="F_ba"):
        match_epipolar(da, pa, dbb, pb, np.full((3, 3), np.inf))


def test_estimator_with_triangulated_database(juice_box_views):
    """The pose estimator on a triangulated database finds a yaw between two database views."""
    views, spec, Kv, T_world_cam = juice_box_views
    db = build_databases(views, spec, Kv, methods=("triangulate",))["triangulate"]
    rng = np.random.default_rng(8)
    with SimWorld("juice_box", camera=CameraConfig(width=384, height=384)) as world:
        T = spec.resting_pose(0, yaw=np.deg2rad(37.0))
        world.set_object_pose(T)
        frame = world.render(depth=False, segmentation=False)
    img = np.clip(frame.rgb + rng.normal(0, 3, frame.rgb.shape), 0, 255).astype(np.uint8)
    est = PoseEstimator(db).estimate(img, frame.K)
    T_true = np.linalg.inv(T_world_cam) @ T
    assert est.ok
    angle = np.degrees(Rotation.from_matrix(est.R.T @ T_true[:3, :3]).magnitude())
    assert angle < 1.5 and np.linalg.norm(est.t - T_true[:3, 3]) < 0.01

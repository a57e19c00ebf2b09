"""The simulated world against independent references: OpenCV projection, MuJoCo's ray caster,
and physics (resting poses of S stay put; unstable poses fall)."""

from __future__ import annotations

import cv2
import mujoco
import numpy as np
import pytest

from sim import OBJECT_NAMES, CameraConfig, SimWorld, make_object
from sim.camera import R_MJCAM_CVCAM, T_world_cvcam_from_mujoco

SMALL = CameraConfig(width=384, height=384)


@pytest.fixture(scope="module", params=OBJECT_NAMES)
def world(request):
    w = SimWorld(request.param, camera=SMALL)
    yield w
    w.close()


def _poses(w: SimWorld):
    """The nominal pose, each resting pose of S at another yaw, and a tilted pose in the air."""
    spec = w.spec
    poses = [spec.T_world_obj_nominal]
    for m in range(len(spec.standing_names)):
        poses.append(spec.resting_pose(m, yaw=0.7 + 0.9 * m))
    T = spec.resting_pose(0, yaw=-0.4)
    c, s = np.cos(0.5), np.sin(0.5)
    T[:3, :3] = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ T[:3, :3]
    T[2, 3] += 0.08
    poses.append(T)
    return poses


def _project(K, T_cam_world, points_world):
    rvec, _ = cv2.Rodrigues(T_cam_world[:3, :3])
    px, _ = cv2.projectPoints(points_world.reshape(-1, 1, 3), rvec, T_cam_world[:3, 3], K, None)
    return px.reshape(-1, 2)


def test_camera_conversion_is_the_documented_axis_flip():
    w = SimWorld("hammer", camera=SMALL)
    cam = w.model.camera("head").id
    T = T_world_cvcam_from_mujoco(w.data.cam_xpos[cam], w.data.cam_xmat[cam])
    # OpenCV z (optical axis) is MuJoCo's -z; y flips too; x is shared.
    mj = w.data.cam_xmat[cam].reshape(3, 3)
    np.testing.assert_allclose(T[:3, 2], -mj[:, 2])
    np.testing.assert_allclose(T[:3, 1], -mj[:, 1])
    np.testing.assert_allclose(T[:3, 0], mj[:, 0])
    np.testing.assert_allclose(R_MJCAM_CVCAM @ R_MJCAM_CVCAM, np.eye(3))
    # The camera looks at its configured target: it projects to the principal point.
    px = _project(w.K, np.linalg.inv(T), np.asarray([SMALL.target]))
    np.testing.assert_allclose(px[0], w.K[:2, 2], atol=1e-6)
    w.close()


def test_silhouette_inside_projected_bbox_and_known_points_land_on_object(world):
    spec = world.spec
    for T_world_obj in _poses(world):
        world.set_object_pose(T_world_obj)
        frame = world.render(depth=False)
        mask = frame.object_mask
        assert mask.sum() > 200, f"{spec.name}: object barely visible"
        T_cam_world = np.linalg.inv(frame.T_world_cam)
        corners_world = spec.bbox_corners_obj() @ T_world_obj[:3, :3].T + T_world_obj[:3, 3]
        hull = cv2.convexHull(_project(frame.K, T_cam_world, corners_world).astype(np.float32))
        ys, xs = np.nonzero(mask)
        dist = np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), True) for x, y in zip(xs[::7], ys[::7])])
        # Every silhouette pixel lies inside (or within a pixel of) the projected box.
        assert dist.min() > -1.0, f"{spec.name}: silhouette pixel {-dist.min():.2f} px outside the projected bbox"
        # Known object points are object pixels: (a) the centres of the box geoms' faces that face
        # the camera unoccluded; (b) for every geom of the object, where the ray from the camera
        # through its centre first meets the scene, when that is the object (MuJoCo's ray caster).
        # A pose always checks at least one such point (the object is in view), so this asserts.
        cam_pos = frame.T_world_cam[:3, 3]
        checked = 0

        def on_silhouette(p, what):
            nonlocal checked
            u, v = np.round(_project(frame.K, T_cam_world, p[None])[0]).astype(int)
            if not (0 <= u < SMALL.width and 0 <= v < SMALL.height):
                return  # out of the picture (a tall object's top)
            win = mask[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2]
            assert win.any(), f"{spec.name}: {what} projects off the silhouette"
            checked += 1

        geomid = np.zeros(1, np.int32)
        for gid in world.object_geom_ids:
            c = world.data.geom_xpos[gid]
            ray = (c - cam_pos) / np.linalg.norm(c - cam_pos)
            dist_hit = mujoco.mj_ray(world.model, world.data, cam_pos, ray, None, 1, -1, geomid)
            if dist_hit > 0 and geomid[0] in world.object_geom_ids:
                on_silhouette(cam_pos + dist_hit * ray, f"the ray hit on geom {geomid[0]}")
            if world.model.geom_type[gid] != mujoco.mjtGeom.mjGEOM_BOX:
                continue
            Rg, half = world.data.geom_xmat[gid].reshape(3, 3), world.model.geom_size[gid]
            for axis in range(3):
                for sign in (-1, 1):
                    n = sign * Rg[:, axis]
                    p = c + n * half[axis]
                    view = cam_pos - p
                    if n @ view / np.linalg.norm(view) < 0.5:
                        continue  # face seen too obliquely or from behind
                    dist_hit = mujoco.mj_ray(world.model, world.data, cam_pos, -view / np.linalg.norm(view), None, 1, -1,
                                             geomid)
                    if dist_hit < np.linalg.norm(view) - 1e-4:
                        continue  # occluded by another part
                    on_silhouette(p, f"face centre of geom {gid}")
        assert checked >= 1, f"{spec.name}: no known object point was checked in this pose"


def test_depth_matches_ray_casting(world):
    """Rendered depth at object pixels equals MuJoCo's ray caster (mj_ray) to 1 mm."""
    world.set_object_pose(world.spec.resting_pose(0, yaw=0.3))
    frame = world.render()
    inner = cv2.erode(frame.object_mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    ys, xs = np.nonzero(inner)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(xs), size=min(300, len(xs)), replace=False)
    K_inv = np.linalg.inv(frame.K)
    R_wc, p_wc = frame.T_world_cam[:3, :3], frame.T_world_cam[:3, 3]
    geomid = np.zeros(1, np.int32)
    errs = []
    for i in pick:
        ray_cam = K_inv @ np.array([xs[i], ys[i], 1.0])  # z = 1: distance along the ray per unit depth
        d_world = R_wc @ ray_cam
        dist = mujoco.mj_ray(world.model, world.data, p_wc, d_world / np.linalg.norm(d_world), None, 1, -1, geomid)
        assert geomid[0] in world.object_geom_ids
        z = dist / np.linalg.norm(ray_cam)
        errs.append(abs(z - frame.depth[ys[i], xs[i]]))
    assert np.max(errs) < 1e-3, f"{world.spec.name}: depth error {1000 * np.max(errs):.3f} mm"


def test_resting_poses_of_S_stay_put_and_tilted_pose_falls(world):
    spec = world.spec
    steps = int(round(2.0 / world.model.opt.timestep))
    for m in range(len(spec.standing_names)):
        for yaw in (0.0, 2.1):
            T0 = spec.resting_pose(m, yaw=yaw)
            world.set_object_pose(T0)
            world.step(steps)
            T1 = world.object_pose()
            ang = np.degrees(np.arccos(np.clip((np.trace(T0[:3, :3].T @ T1[:3, :3]) - 1) / 2, -1, 1)))
            drift_mm = 1000 * np.linalg.norm(T1[:3, 3] - T0[:3, 3])
            assert ang < 0.5 and drift_mm < 1.0, (
                f"{spec.name} resting pose {spec.standing_names[m]} yaw {yaw}: moved {ang:.3f} deg, {drift_mm:.3f} mm"
            )
    # Balanced on a bottom edge, tilted 35 degrees: physics must tip it over.
    T = spec.resting_pose(0)
    c, s = np.cos(np.deg2rad(35)), np.sin(np.deg2rad(35))
    T[:3, :3] = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ T[:3, :3]
    corners = spec.bbox_corners_obj() @ T[:3, :3].T + T[:3, 3]
    T[2, 3] -= corners[:, 2].min()
    world.set_object_pose(T)
    world.step(steps)
    T1 = world.object_pose()
    ang = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ T1[:3, :3]) - 1) / 2, -1, 1)))
    assert ang > 5.0, f"{spec.name}: tilted pose did not fall (moved {ang:.2f} deg)"


def test_random_reset_is_deterministic_and_rests():
    w = SimWorld("juice_box", camera=SMALL)
    T_a = w.reset(seed=11)
    lin, ang = w.object_speed()
    assert lin < 5e-3 and ang < 5e-2
    T_b = w.reset(seed=11)
    np.testing.assert_allclose(T_a, T_b, atol=1e-9)
    T_c = w.reset(seed=12)
    assert np.abs(T_a - T_c).max() > 1e-3
    assert (w.spec.bbox_corners_obj() @ T_a[:3, :3].T + T_a[:3, 3])[:, 2].min() > -2e-3
    w.close()


def test_textures_have_keypoints_on_the_object_at_full_resolution():
    """At 1024 x 1024 in the nominal pose ORB finds at least 300 keypoints on every object."""
    for name in OBJECT_NAMES:
        w = SimWorld(name)
        f = w.render(depth=False)
        kps = cv2.ORB_create(nfeatures=1000).detect(cv2.cvtColor(f.rgb, cv2.COLOR_RGB2GRAY), None)
        on = sum(bool(f.object_mask[int(round(k.pt[1])), int(round(k.pt[0]))]) for k in kps)
        assert on >= 300, f"{name}: only {on} ORB keypoints on the object"
        w.close()


def test_geometry_lies_in_the_bounding_box():
    for name in OBJECT_NAMES:
        w = SimWorld(name, camera=SMALL)
        T = w.object_pose()
        size = w.spec.bbox_size
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for gid in w.object_geom_ids:
            # MuJoCo's own bounding box of each geom, mapped into the object frame.
            centre, half = w.model.geom_aabb[gid][:3], w.model.geom_aabb[gid][3:]
            Rg, pg = w.data.geom_xmat[gid].reshape(3, 3), w.data.geom_xpos[gid]
            signs = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)]) * 2 - 1
            pts_world = (centre + signs * half) @ Rg.T + pg
            pts_obj = (pts_world - T[:3, 3]) @ T[:3, :3]
            assert pts_obj.min() > -1e-6 and np.all(pts_obj.max(0) < size + 1e-6), f"{name}: geom {gid} leaves the bbox"
            lo, hi = np.minimum(lo, pts_obj.min(0)), np.maximum(hi, pts_obj.max(0))
        # Tight: the geoms reach every face of the box (within 5 mm; geom boxes of tilted parts are loose).
        assert np.abs(lo).max() < 5e-3 and np.abs(hi - size).max() < 5e-3, f"{name}: bbox not tight {lo} {hi - size}"
        w.close()


@pytest.mark.parametrize(
    "bad, match",
    [
        ("unknown", "unknown object name 'spoon'"),
        ("below", "below the table"),
        ("nan", "NaN"),
        ("shape", r"shape \(4, 4\)"),
        ("rotation", "T_world_obj\[:3, :3\] is not a rotation matrix"),
    ],
)
def test_bad_input_is_refused_with_a_clear_error(bad, match):
    if bad == "unknown":
        with pytest.raises(ValueError, match=match):
            make_object("spoon")
        return
    w = SimWorld("drill", camera=SMALL)
    T = w.spec.T_world_obj_nominal.copy()
    if bad == "below":
        T[2, 3] = -0.05
    elif bad == "nan":
        T[0, 3] = np.nan
    elif bad == "shape":
        T = T[:3]
    elif bad == "rotation":
        T[:3, :3] *= 1.1
    with pytest.raises(ValueError, match=match):
        w.reset(T)
    w.close()


def test_world_arguments_are_validated():
    with pytest.raises(ValueError, match="fovy"):
        CameraConfig(fovy_deg=0.0)
    with pytest.raises(ValueError, match="timestep"):
        SimWorld("drill", timestep=-1.0)
    w = SimWorld("drill", camera=SMALL)
    with pytest.raises(ValueError, match="exactly one"):
        w.reset()
    with pytest.raises(ValueError, match="joint limits"):
        w.set_arm(np.full(7, 3.5))
    w.close()

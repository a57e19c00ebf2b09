"""The resting poses beyond S (sim.rest_poses) and the database views of them (sim.views).

Reference: MuJoCo itself. A kept pose is a settled drop, so released at rest in the simulated
world (its own physics: the arm, the table, the scene's solver) it must stay there; its up
direction must lie outside every condition of S and agree with the pose's rotation.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim import SimWorld, make_object
from sim.rest_poses import rest_poses_beyond_s
from sim.scene import CameraConfig
from sim.views import database_view_poses

TINY = CameraConfig(width=64, height=64)


@pytest.fixture(scope="module")
def chair_rests(tmp_path_factory):
    obj = make_object("chair")
    return obj, rest_poses_beyond_s(obj, drops=40, seed=5, min_share=0.05,
                                    cache_folder=tmp_path_factory.mktemp("drops"))


def _tilt_deg(R_world_obj, up_obj):
    return float(np.degrees(np.arccos(np.clip((R_world_obj @ up_obj)[2], -1.0, 1.0))))


def test_rest_poses_lie_outside_s_and_rest_in_mujoco(chair_rests):
    obj, rests = chair_rests
    spec = obj.spec
    assert rests, "a chair rests on its sides, which S (upright, on its back) leaves out"
    assert [r.share for r in rests] == sorted((r.share for r in rests), reverse=True)
    assert sum(r.share for r in rests) <= 1.0 + 1e-9 and min(r.share for r in rests) >= 0.05
    checked = 0
    with SimWorld(obj, camera=TINY) as world:
        for r in rests:
            assert np.linalg.norm(r.up_obj) == pytest.approx(1.0, abs=1e-9)
            assert (spec.standing_axes_obj @ r.up_obj).max() < np.cos(np.deg2rad(10.0))
            assert _tilt_deg(r.T_world_obj[:3, :3], r.up_obj) < 10.0
            T0 = r.T_world_obj.copy()
            T0[:2, 3] += np.array([0.55, 0.0])  # onto the workspace, a translation on a flat table
            T0[2, 3] += 0.002
            try:
                world.validate_object_pose(T0)
            except ValueError:
                continue  # its bounding box reaches below the table (an L-shape leaning): the world refuses it
            world.reset(T0, settle=False)
            world.settle()
            T1 = world.object_pose()
            moved = np.degrees(np.arccos(np.clip((np.trace(T0[:3, :3].T @ T1[:3, :3]) - 1) / 2, -1, 1)))
            assert moved < 5.0, f"rest pose with up {np.round(r.up_obj, 2)} moved {moved:.1f} deg in MuJoCo"
            checked += 1
    assert checked >= 2, "the chair's two sides rest with their box on the table"


def test_rest_poses_are_deterministic_and_cached(chair_rests, tmp_path):
    obj, rests = chair_rests
    again = rest_poses_beyond_s(obj, drops=40, seed=5, min_share=0.05, cache_folder=tmp_path)
    assert len(again) == len(rests)
    for a, b in zip(again, rests):
        np.testing.assert_allclose(a.T_world_obj, b.T_world_obj, atol=1e-9)
    assert list(tmp_path.glob("*.npz")), "the drops were cached"


@pytest.mark.parametrize("yaw_step_deg", [90.0, 120.0])
def test_database_views_of_rest_poses(chair_rests, yaw_step_deg):
    """Views of each rest pose at every yaw step, with conditions after S's, poses the world takes
    (box above the table top, centre above the nominal's) and the rest pose's up direction up."""
    obj, rests = chair_rests
    spec = obj.spec
    M = len(spec.standing_names)
    n = int(round(360.0 / yaw_step_deg))
    with SimWorld(obj, camera=TINY) as world:
        plain = database_view_poses(world, yaw_step_deg=yaw_step_deg)
        views = database_view_poses(world, yaw_step_deg=yaw_step_deg, rest_poses=rests)
        assert len(views) == len(plain) + n * len(rests)
        extra = views[len(plain):]
        centre_nominal = (spec.T_world_obj_nominal[:3, :3] @ (0.5 * spec.bbox_size) + spec.T_world_obj_nominal[:3, 3])[:2]
        for i, (cond, yaw, T) in enumerate(extra):
            k = i // n
            assert cond == M + k
            world.validate_object_pose(T)  # the world takes it (ValueError otherwise)
            assert _tilt_deg(T[:3, :3], rests[k].up_obj) < 10.0
            np.testing.assert_allclose((T[:3, :3] @ (0.5 * spec.bbox_size) + T[:3, 3])[:2], centre_nominal, atol=1e-9)


@pytest.mark.parametrize("kwargs, match", [
    ({"drops": 0}, "drops"),
    ({"min_share": 0.0}, "min_share"),
    ({"merge_deg": 90.0}, "merge_deg"),
])
def test_rest_poses_refuse_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        rest_poses_beyond_s(make_object("chair"), **kwargs)

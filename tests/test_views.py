"""The database's view poses (sim/views.py): the paper's protocol turns every resting pose about the
handle axis in fixed steps besides the yaw steps (Sec. VI-B; issue 16)."""

from __future__ import annotations

import types

import numpy as np
import pytest

from sim.objects import make_object, pose_from_nominal
from sim.views import database_view_poses


@pytest.mark.parametrize("name", ["drill", "hammer"])
@pytest.mark.parametrize("step,rng_deg,yaw_step", [(5.0, 60.0, 30.0), (10.0, 180.0, 90.0)])
def test_handle_views(name, step, rng_deg, yaw_step):
    spec = make_object(name).spec
    world = types.SimpleNamespace(spec=spec)
    plain = database_view_poses(world, 10.0)
    views = database_view_poses(world, 10.0, handle_step_deg=step, handle_range_deg=rng_deg,
                                handle_yaw_step_deg=yaw_step)
    M = len(spec.standing_names)
    n_rolls = 2 * int(rng_deg // step) - (1 if rng_deg == 180.0 else 0)  # +180 and -180 are one turn
    assert len(views) == len(plain) + M * round(360 / yaw_step) * n_rolls
    np.testing.assert_allclose(views[0][2], spec.T_world_obj_nominal, atol=1e-12)
    for m, yaw, T in views[len(plain):]:
        R_rest = spec.resting_rotation(m, yaw)
        # A turn about the object's x axis (the handle) from the resting pose: x is kept.
        np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], R_rest @ [1, 0, 0], atol=1e-9)
        z = (spec.bbox_corners_obj() @ T[:3, :3].T + T[:3, 3])[:, 2]
        assert z.min() == pytest.approx(0.0, abs=1e-9)  # its lowest corner on the table
    # Table I's P4 and P5 (roll about the handle, then yaw) are among the views of a 30-degree heading step.
    if yaw_step == 30.0 and step == 5.0:
        for rpy in ((30.0, 0.0, 30.0), (60.0, 0.0, 30.0)):
            T_p = pose_from_nominal(spec, rpy)
            assert min(np.abs(T[:3, :3] - T_p[:3, :3]).max() for _, _, T in views) < 1e-6


def test_handle_step_checked():
    world = types.SimpleNamespace(spec=make_object("drill").spec)
    with pytest.raises(ValueError, match="handle_step_deg"):
        database_view_poses(world, 10.0, handle_step_deg=0.0)
    with pytest.raises(ValueError, match="handle_range_deg"):
        database_view_poses(world, 10.0, handle_step_deg=5.0, handle_range_deg=200.0)

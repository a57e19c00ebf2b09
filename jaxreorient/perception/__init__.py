"""Pose estimation kernels (paper Sec. IV): ray/box and ray/mesh back-projection, EPnP, P3P and RANSAC in JAX.

Host-side parts (ORB features, matching, databases) build on these; everything here is jit-compiled
JAX with Python-side validation, NaN-free, batched over leading dimensions where documented.
"""

from jaxreorient.perception.epnp import epnp, project_points, refine_pose
from jaxreorient.perception.p3p import p3p
from jaxreorient.perception.ransac import PoseEstimate, PoseStatus, RansacConfig, ransac_epnp
from jaxreorient.perception.raycast import (
    backproject_depth,
    backproject_to_box,
    backproject_to_mesh,
    cast_rays_mesh,
    pixel_rays_cam,
    ray_mesh,
    ray_triangle,
)

__all__ = [
    "epnp",
    "p3p",
    "project_points",
    "refine_pose",
    "PoseEstimate",
    "PoseStatus",
    "RansacConfig",
    "ransac_epnp",
    "backproject_depth",
    "backproject_to_box",
    "backproject_to_mesh",
    "cast_rays_mesh",
    "pixel_rays_cam",
    "ray_mesh",
    "ray_triangle",
]

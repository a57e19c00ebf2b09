"""jaxreorient: vision-in-the-loop preparatory object reorientation in JAX.

The pipeline of the paper's Fig. 2, one package per stage: :mod:`jaxreorient.perception`
(database, matching, EPnP/RANSAC), :mod:`jaxreorient.algorithm1` and :mod:`jaxreorient.planning`
(Algorithm 1 with Generate and Evaluate, and beyond the paper the grasps around the handle),
:mod:`jaxreorient.kinematics` (arm FK/IK from MJCF), :mod:`jaxreorient.stability` (physics),
:mod:`jaxreorient.loop` (the episode), :mod:`jaxreorient.evaluation` (many poses at once).
``docs/design.md`` describes the layout and its conventions.
"""

import os as _os
import sys as _sys

if _sys.platform.startswith("linux"):
    # MuJoCo (imported for MJCF kinematics) picks its GL backend at import; headless EGL is the safe default.
    _os.environ.setdefault("MUJOCO_GL", "egl")

from jaxreorient import geometry  # noqa: E402
from jaxreorient._jax_setup import enable_compilation_cache
from jaxreorient.algorithm1 import SearchConfig, algorithm1_reference, reorientation_delta
from jaxreorient.evaluation import ErrorModel, PoseEvaluation, evaluate_poses, initialize_distributed
from jaxreorient.geometry import geodesic_angle, matrix_to_rpy, rpy_to_matrix
from jaxreorient.kinematics import Arm, IKConfig, IKResult
from jaxreorient.perception import PoseEstimate, PoseStatus, RansacConfig, epnp, p3p, ransac_epnp
from jaxreorient.planning import (
    GraspSearchConfig,
    GraspSearchResult,
    PlannerConfig,
    PlanResult,
    grasp_frame,
    plan_reorientation,
    plan_reorientation_batch,
    plan_reorientation_reference,
    search_grasp,
)
from jaxreorient.spec import ObjectSpec
from jaxreorient.world import Frame, World

__version__ = "0.1.0"


def __getattr__(name: str):
    # jaxreorient.stability (MuJoCo and MJX) loads on first use, so the rest imports without them.
    if name == "stability":
        import importlib

        return importlib.import_module("jaxreorient.stability")
    raise AttributeError(f"module 'jaxreorient' has no attribute {name!r}")

__all__ = [
    "geometry", "geodesic_angle", "matrix_to_rpy", "rpy_to_matrix",
    "SearchConfig", "algorithm1_reference", "reorientation_delta",
    "ErrorModel", "PoseEvaluation", "evaluate_poses", "initialize_distributed",
    "Arm", "IKConfig", "IKResult",
    "PoseEstimate", "PoseStatus", "RansacConfig", "epnp", "p3p", "ransac_epnp",
    "PlannerConfig", "PlanResult", "plan_reorientation", "plan_reorientation_batch", "plan_reorientation_reference",
    "GraspSearchConfig", "GraspSearchResult", "grasp_frame", "search_grasp",
    "ObjectSpec", "Frame", "World", "stability", "enable_compilation_cache", "__version__",
]

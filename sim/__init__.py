"""The simulated robot world: MuJoCo physics, EGL rendering, the paper's six objects, a 7-DoF arm."""

from sim.objects import DEFAULT_OBJECT, OBJECT_NAMES, make_object
from sim.scene import CameraConfig
from sim.world import SimWorld

__all__ = ["DEFAULT_OBJECT", "OBJECT_NAMES", "make_object", "CameraConfig", "SimWorld"]

"""The simulated robot world: MuJoCo physics, EGL rendering, the paper's six objects, a 7-DoF arm.

``sim.arm`` and ``sim.objects`` need only numpy; ``SimWorld`` and ``CameraConfig`` (MuJoCo
rendering, OpenCV textures) load on first use.
"""

from sim.objects import DEFAULT_OBJECT, OBJECT_NAMES, make_object

__all__ = ["DEFAULT_OBJECT", "OBJECT_NAMES", "make_object", "CameraConfig", "SimWorld"]


def __getattr__(name: str):
    if name == "SimWorld":
        from sim.world import SimWorld

        return SimWorld
    if name == "CameraConfig":
        from sim.scene import CameraConfig

        return CameraConfig
    raise AttributeError(f"module 'sim' has no attribute {name!r}")

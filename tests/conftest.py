"""Test configuration: float32 as users run, float64 only for the tests marked ``float64`` (they
compare against a float64 reference and say why); a persistent JAX compilation cache; headless GL.

``JAXREORIENT_TEST_X64=1`` runs every test in float64."""

from __future__ import annotations

import os
import sys

if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import jax

# float32, as users run (JAXREORIENT_TEST_X64=1 runs everything in float64).
jax.config.update("jax_enable_x64", os.environ.get("JAXREORIENT_TEST_X64", "") == "1")
# Compiles dominate the suite's run time: share them across runs and processes.
jax.config.update(
    "jax_compilation_cache_dir",
    os.environ.get("JAXREORIENT_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "jaxreorient", "jax")),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

import hypothesis  # noqa: E402

hypothesis.settings.register_profile("ci", max_examples=60, deadline=None, derandomize=True)
hypothesis.settings.register_profile("dev", max_examples=60, deadline=None)
hypothesis.settings.load_profile("ci" if os.environ.get("CI") else "dev")

import pytest  # noqa: E402

_ALL_X64 = jax.config.jax_enable_x64


def _marked_float64(node) -> bool:
    return node.get_closest_marker("float64") is not None


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """After each module, drop JAX's in-memory compiled programs (the persistent cache keeps them on
    disk). One process holding every program of the whole suite died inside XLA's compile or cache
    read after some 800 tests, in three full runs, at different tests each time (each XLA CPU
    program maps memory of its own; the kernel allows 65530 maps per process)."""
    yield
    jax.clear_caches()


@pytest.fixture(autouse=True, scope="module")
def _module_precision(request):
    """float64 for a module marked ``pytestmark = pytest.mark.float64``, before its module fixtures
    (an autouse fixture comes first in its scope), so that those fixtures build float64 arrays."""
    marks = getattr(request.module, "pytestmark", [])
    marks = marks if isinstance(marks, list) else [marks]
    x64 = _ALL_X64 or any(m.name == "float64" for m in marks)
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", x64)
    yield
    jax.config.update("jax_enable_x64", previous)


@pytest.fixture(autouse=True)
def _test_precision(request, _module_precision):
    """float64 for one test marked ``float64`` in a float32 module (its own arrays only: the
    module's fixtures were built in float32)."""
    if not _marked_float64(request.node) or jax.config.jax_enable_x64:
        yield
        return
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)


@pytest.fixture(scope="session")
def bbox_scene_model():
    """Factory ``make(spec) -> mujoco.MjModel``: the scene with the object replaced by one box, its
    bounding box (what the planner's collision check sees), for tests against MuJoCo's geometry."""
    import mujoco

    from sim.objects import Geom, SimObject
    from sim.scene import CameraConfig, build_scene_xml

    def make(spec):
        half = tuple(0.5 * spec.bbox_size)
        box = SimObject(spec.name + "_bbox", (Geom("bbox", "box", 0.5, size=half, pos=half),), spec)
        xml, assets = build_scene_xml(box, CameraConfig(width=64, height=64))
        return mujoco.MjModel.from_xml_string(xml, assets)

    return make

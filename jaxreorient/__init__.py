"""jaxreorient: vision-in-the-loop preparatory object reorientation in JAX."""

from jaxreorient import geometry
from jaxreorient.geometry import geodesic_angle, matrix_to_rpy, rpy_to_matrix
from jaxreorient.spec import ObjectSpec
from jaxreorient.world import Frame, World

__version__ = "0.1.0"

__all__ = ["geometry", "geodesic_angle", "matrix_to_rpy", "rpy_to_matrix", "ObjectSpec", "Frame", "World", "__version__"]

"""Bring your own object: a scanned or modelled object from a file, through the whole pipeline.

- :mod:`~jaxreorient.objects.shape`: :func:`load_shape` reads an MJCF body or a textured mesh file
  (OBJ, PLY, GLB, ...) into an :class:`ObjectShape` (visual meshes with textures, collision geoms,
  mass properties) in the file frame, metres.
- :mod:`~jaxreorient.objects.derive`: the resting poses of the collision hull with the true centre
  of mass, the object frame (``docs/design.md``), the default top-down G_f and its handle depth.
- :mod:`~jaxreorient.objects.card`: :class:`ObjectCard`, the versioned JSON that records it all
  once (:func:`derive_card`), and :meth:`ObjectCard.spec`, the :class:`~jaxreorient.ObjectSpec`.

Physics (confirming resting poses by dropping the object) is the caller's: the simulated world
passes ``sim.mesh_objects.confirm_resting_poses``.
"""

from jaxreorient.objects.card import CARD_FORMAT, CARD_SUFFIX, CARD_VERSION, ObjectCard, StandingPose, derive_card
from jaxreorient.objects.derive import (Gripper, RestingPose, grasp_handle_depth, grasp_width, object_frame,
                                        stable_poses, top_down_grasp)
from jaxreorient.objects.shape import (COLLISION_MODES, DEFAULT_DENSITY_KG_M3, DEFAULT_FRICTION, CollisionGeom,
                                       ObjectShape, VisualMesh, file_sha256, geom_triangles, load_shape)

__all__ = ["CARD_FORMAT", "CARD_SUFFIX", "CARD_VERSION", "ObjectCard", "StandingPose", "derive_card", "Gripper",
           "RestingPose", "grasp_handle_depth", "grasp_width", "object_frame", "stable_poses", "top_down_grasp",
           "COLLISION_MODES", "DEFAULT_DENSITY_KG_M3", "DEFAULT_FRICTION", "CollisionGeom", "ObjectShape",
           "VisualMesh", "file_sha256", "geom_triangles", "load_shape"]

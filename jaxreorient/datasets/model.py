"""An object known by its mesh (a dataset's model): the project's object frame derived from it
(``docs/design.md``: z up in the most probable resting pose, x along the longer side of the
footprint, origin at the bounding box's lowest corner) and the transform between the two frames."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from jaxreorient.spec import ObjectSpec

__all__ = ["ModelFrame", "model_frame"]


@dataclasses.dataclass(frozen=True)
class ModelFrame:
    """A mesh model and the object frame derived from it."""

    spec: ObjectSpec
    """The object (bounding box in the object frame, S from the mesh's stable poses, a top-down G_f)."""
    T_obj_model: np.ndarray
    """(4, 4) maps the model file's frame (metres) to the object frame."""
    triangles_model: np.ndarray
    """(T, 3, 3) the mesh's triangles in the model file's frame, metres."""
    points_model: np.ndarray
    """(N, 3) the mesh's vertices in the model file's frame, metres."""

    @property
    def triangles_obj(self) -> np.ndarray:
        """(T, 3, 3) the triangles in the object frame, metres."""
        return self.triangles_model @ self.T_obj_model[:3, :3].T + self.T_obj_model[:3, 3]


def model_frame(path: str | os.PathLike, name: str, unit_m: float = 1.0) -> ModelFrame:
    """Read a mesh (PLY, OBJ, ... through trimesh) whose units are ``unit_m`` metres (BOP: 0.001)
    and derive the object frame and spec from it (:func:`jaxreorient.objects.derive_card`, no
    physics confirmation; the grasp is not checked against a hand, as a dataset's object need
    not fit one: perception does not use it).

    Raises:
      ValueError: the file cannot be read or holds no usable mesh; the message names the file.
    """
    from jaxreorient.objects import Gripper, derive_card, load_shape

    shape = load_shape(path, scale=unit_m, collision="hull")
    card = derive_card(path, name, scale=unit_m, collision="hull", shape=shape,
                       gripper=Gripper(max_opening_m=float("inf")))
    points = shape.visual_points()
    return ModelFrame(spec=card.spec(), T_obj_model=np.asarray(card.T_obj_file, np.float64),
                      triangles_model=np.asarray(shape.triangles, np.float64), points_model=np.asarray(points, np.float64))

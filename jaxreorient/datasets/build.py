"""Feature databases from photos with known poses (a views file or a BOP scene), by any
back-projection of :func:`jaxreorient.perception.build_databases`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from jaxreorient.datasets.model import ModelFrame
from jaxreorient.datasets.views import ViewEntry, check_entries, database_views
from jaxreorient.perception.database import (
    BACKPROJECT_METHODS,
    Database,
    build_databases,
)
from jaxreorient.perception.features import OrbConfig
from jaxreorient.perception.triangulate import TriangulateConfig
from jaxreorient.spec import ObjectSpec

__all__ = ["build_from_entries"]


def build_from_entries(entries: Sequence[ViewEntry], spec: ObjectSpec, *, model: ModelFrame | None = None,
                       methods: Sequence[str] = ("bbox",), nominal_view: int = 0, orb: OrbConfig = OrbConfig(),
                       triangulate: TriangulateConfig = TriangulateConfig(), params: dict[str, Any] | None = None,
                       progress=None) -> dict[str, Database]:
    """One database per back-projection method from the photos ``entries``.

    Args:
      entries: the views; their poses are in ``model``'s frame when given, else in the object frame.
      spec: the object (``model.spec`` for a model).
      model: the object's mesh and its frame: poses are converted into the object frame, views
        without a mask take features inside the mesh's silhouette, ``"mesh"`` back-projects onto it,
        and the database records ``T_obj_model`` so that poses can be given back in the model's frame.
      methods: entries of ``BACKPROJECT_METHODS`` (``"mesh"`` needs ``model``, ``"depth"`` depth
        images in every view).
      nominal_view: index into ``entries`` of the view that shows the nominal pose.
      progress: optional ``progress(n)`` after each view (twice per view with ``"triangulate"``).

    Raises:
      ValueError: a bad method or entry (naming the entry's file), no views.
    """
    methods = tuple(methods)
    if not methods or any(m not in BACKPROJECT_METHODS for m in methods):
        raise ValueError(f"methods must be entries of {BACKPROJECT_METHODS}, got {methods!r}")
    if "mesh" in methods and model is None:
        raise ValueError("backproject='mesh' needs the object's mesh (a views file's \"model\" or a BOP dataset)")
    if not entries:
        raise ValueError("no views to build the database from (the selection is empty)")
    if not 0 <= int(nominal_view) < len(entries):
        raise ValueError(f"nominal_view must lie in 0..{len(entries) - 1}, got {nominal_view}")
    check_entries(entries, need_depth="depth" in methods)  # every entry, before any is loaded
    T_obj_model = None if model is None else model.T_obj_model
    views = database_views(entries, spec, T_obj_model, None if model is None else model.triangles_model,
                           need_depth="depth" in methods)
    extra = dict(params or {})
    if model is not None:
        extra["T_obj_model"] = np.asarray(model.T_obj_model, np.float64).tolist()
    return build_databases(views, spec, None, methods=methods, nominal_view=int(nominal_view), orb=orb,
                           triangulate=triangulate, params=extra, progress=progress,
                           triangles_obj=None if model is None else model.triangles_obj)

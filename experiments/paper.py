"""The paper's published numbers, in one place (Nguyen, Kanoulas, Caldwell, Tsagarakis, *Preparatory
Object Reorientation for Task-Oriented Grasping*): Table I (pose estimation), Table II
(reorientation success) and the time per step. The experiments import them from here.

Table I gives, per object and position P1-P5, the expected (roll, pitch, yaw) from nominal (the
same for every object: :data:`TABLE1_POSITIONS_DEG`), the estimated one, and per object the average
absolute errors over P1-P3 and P4-P5. The averages are kept as published: for some objects they
differ from the averages of the published estimates by up to 1.1 degrees (e.g. the juice box's yaw
over P1-P3: 3.3 published, 4.3 from the estimates).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["TABLE1_POSITIONS_DEG", "TABLE1_OBJECTS", "PAPER_TABLE1", "PAPER_TABLE2", "PAPER_MS_PER_STEP",
           "paper_table1_errors_deg", "paper_error_model"]

TABLE1_POSITIONS_DEG: dict[str, tuple[float, float, float]] = {
    "P1": (0.0, 0.0, 22.5), "P2": (0.0, 0.0, 50.0), "P3": (0.0, 0.0, 75.5),
    "P4": (30.0, 0.0, 30.0), "P5": (60.0, 0.0, 30.0),
}
"""Table I's expected (roll, pitch, yaw) from nominal of the five positions, degrees."""

PAPER_TABLE1: dict[str, dict] = {
    "juice_box": {"est": [(3.1, 5.3, 28.7), (1.5, 2.5, 53.3), (2.2, 3.5, 72.2), (24.3, 4.6, 36.7), (69.1, 6.3, 35.1)],
                  "p1_p3": (2.3, 3.8, 3.3), "p4_p5": (7.4, 5.5, 5.9)},
    "chair": {"est": [(6.2, 3.2, 23.1), (3.2, 4.6, 55.7), (3.6, 5.1, 71.8), (22.6, 5.3, 38.5), (67.1, 4.7, 37.2)],
              "p1_p3": (3.3, 3.2, 3.0), "p4_p5": (7.3, 5.0, 7.9)},
    "drill": {"est": [(6.1, 3.3, 31.0), (3.2, 0.3, 44.5), (5.6, 0.8, 78.0), (36.5, 3.5, 33.4), (53.4, 1.8, 21.6)],
              "p1_p3": (5.0, 1.5, 4.5), "p4_p5": (6.6, 2.7, 5.9)},
    "hammer": {"est": [(4.3, 6.1, 31.1), (2.6, 0.8, 47.6), (4.2, 3.9, 69.2), (38.5, 6.7, 25.7), (53.2, 5.1, 22.6)],
               "p1_p3": (3.7, 3.6, 4.8), "p4_p5": (7.7, 5.9, 5.9)},
    "watering_can": {"est": [(7.2, 4.2, 33.6), (2.4, 5.4, 56.7), (3.5, 4.3, 81.1), (34.5, 2.3, 37.3), (66.4, 2.1, 36.4)],
                     "p1_p3": (4.4, 4.6, 6.8), "p4_p5": (5.5, 2.2, 6.9)},
}
"""Table I per object: ``est``, the estimated (roll, pitch, yaw) at P1-P5 in degrees; ``p1_p3`` and
``p4_p5``, the published average absolute errors (roll, pitch, yaw) in degrees."""

TABLE1_OBJECTS: tuple[str, ...] = tuple(PAPER_TABLE1)
"""The objects Table I measures (all but the clothes stand)."""

PAPER_TABLE2: dict[str, tuple[float | None, float | None]] = {
    "juice_box": (60, 40), "chair": (60, 40), "clothes_stand": (None, 80), "drill": (80, 40),
    "hammer": (80, 40), "watering_can": (80, 40), "average": (72, 46.7),
}
"""Table II: success rate in % over 10 trials, (Case 1, Case 2) per object and on average (None: not
run in the paper)."""

PAPER_MS_PER_STEP = 45.0
"""The paper's time per loop step, estimation and planning together, milliseconds (about)."""


def paper_table1_errors_deg(objects: Sequence[str] | None = None) -> np.ndarray:
    """Table I's estimation errors, estimated minus expected (roll, pitch, yaw), degrees: (5 N, 3)
    for the N objects named (default: all five), positions P1-P5 per object.

    Raises:
      ValueError: an object Table I does not measure, or none named.
    """
    names = list(TABLE1_OBJECTS) if objects is None else [objects] if isinstance(objects, str) else list(objects)
    unknown = [n for n in names if n not in PAPER_TABLE1]
    if unknown or not names:
        raise ValueError(f"the paper's Table I measures {', '.join(TABLE1_OBJECTS)}; got "
                         f"{', '.join(map(repr, unknown)) if unknown else 'no object'}")
    expected = np.asarray(list(TABLE1_POSITIONS_DEG.values()), np.float64)
    return np.concatenate([np.asarray(PAPER_TABLE1[n]["est"], np.float64) - expected for n in names])


def paper_error_model(objects: Sequence[str] | None = None):
    """An :class:`jaxreorient.ErrorModel` fitted (:meth:`~jaxreorient.ErrorModel.from_errors`) to the
    paper's Table I errors of the named objects (default: all five measured). The paper reports no
    position errors, so the translation std is zero.

    Raises:
      ValueError: an object Table I does not measure, or none named.
    """
    from jaxreorient.evaluation import ErrorModel

    return ErrorModel.from_errors(paper_table1_errors_deg(objects))

"""How the pair's grasps are shown: each display's approach axis chosen by predicted coverage.

A display turns the object about the gripper's approach axis, so the faces that point along that
axis are seen edge-on only, and the faces under the fingers not at all. The pair's second grasp
covers part of what the first display saw: if its finger patches lie on faces the first display
saw edge-on, they stay unseen after the pair and cost a regrasp. The approach of each display can
be tilted toward the camera (the far side then shows too), and a top grasp's object can be turned
bottom-up toward it, at the same grasps; which of those helps depends on the object and the pair.

:func:`plan_pair_displays` predicts (Alg. 2) the map after display 1 for every approach option of
grasp 1, then the map after display 2 for every option of grasp 2 on each of those, and ranks the
first display's options by the best coverage the pair can then reach. Before the second display
the real map is known and :func:`choose_display` ranks that grasp's options on it. Non-default
options must beat the default by ``min_gain`` to be used (a tilted display is a longer move).
Units: m; poses in the map frame M (the object frame at initialisation) unless stated.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from robot.coverage import ConfidenceMap
from robot.coverage_predict import DisplayModel

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class DisplayOption:
    """One predicted way of showing a grasp."""

    index: int
    """Index into the grasp's approach options (0: its default display)."""
    approach_W: F64
    """Gripper +x in W during the display, unit (3,)."""
    predicted_observed: float
    """Eq. 4.17 observed fraction predicted after this display (for the first display of a pair:
    after the pair, with the second display's best option)."""


def _predict_one(
    cmap: ConfidenceMap, X_MG: F64, model: DisplayModel, confidences: bool
) -> tuple[float, F64 | None]:
    pred = cmap.predict_gain(X_MG[None], model, return_confidences=confidences)
    conf = None if pred.predicted_confidence is None else pred.predicted_confidence[0]
    return float(pred.predicted_observed[0]), conf


def _ranked(options: list[DisplayOption], min_gain: float) -> list[DisplayOption]:
    """Best first; a non-default option ranks above the default only when it beats it by ``min_gain``."""
    default = next((o.predicted_observed for o in options if o.index == 0), -np.inf)

    def key(o: DisplayOption) -> tuple[float, int]:
        v = o.predicted_observed
        if o.index != 0 and v < default + min_gain:
            v = default - 1e-9  # not worth the longer move: after the default
        return (-v, o.index)

    return sorted(options, key=key)


def choose_display(
    cmap: ConfidenceMap,
    X_MG: F64,
    approaches_W: Sequence[F64],
    model: Callable[[F64], DisplayModel],
    min_gain: float = 0.005,
) -> list[DisplayOption]:
    """The approach options of one grasp ``X_MG`` (4x4, M) ranked by the coverage predicted on ``cmap``
    after its display; ``model`` builds the display model of an approach (W)."""
    opts = [
        DisplayOption(i, np.asarray(a, dtype=np.float64), _predict_one(cmap, X_MG, model(a), False)[0])
        for i, a in enumerate(approaches_W)
    ]
    return _ranked(opts, min_gain)


def plan_pair_displays(
    cmap: ConfidenceMap,
    X_MG_first: F64,
    X_MG_second: F64,
    first_approaches_W: Sequence[F64],
    second_approaches_W: Sequence[F64],
    model: Callable[[F64], DisplayModel],
    min_gain: float = 0.005,
) -> list[DisplayOption]:
    """The first grasp's approach options ranked by the coverage predicted after the pair.

    For each option the map after display 1 is predicted voxel by voxel, and display 2 is predicted
    on it with each of the second grasp's options; an option scores the best of those. The object
    is assumed back at its pose between the displays (the place puts it where it was picked).
    """
    opts = []
    for i, a in enumerate(first_approaches_W):
        _, conf = _predict_one(cmap, X_MG_first, model(a), True)
        after = cmap.copy()
        assert conf is not None
        after.confidence = conf
        best = max(_predict_one(after, X_MG_second, model(b), False)[0] for b in second_approaches_W)
        opts.append(DisplayOption(i, np.asarray(a, dtype=np.float64), best))
    return _ranked(opts, min_gain)

"""Typed events the scan procedure emits, for the console (3D view, page, store) and logs.

Every event carries the object it concerns and the cell time. Arrays are in the world
frame W (m) unless a field says otherwise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass
class Event:
    """Base class of procedure events."""

    object_name: str
    """The object being scanned ('' for cell-level events)."""
    time_s: float
    """Cell time (s)."""

    @property
    def kind(self) -> str:
        """Snake-case event name, e.g. ``phase_changed``."""
        name = type(self).__name__
        return "".join("_" + c.lower() if c.isupper() else c for c in name).lstrip("_")


@dataclass
class PhaseChanged(Event):
    """The procedure entered a phase (``bin_pick``, ``observe``, ``grasp``, ``display``, ``place``, ...)."""

    phase: str
    grasp_index: int = -1


@dataclass
class CloudObserved(Event):
    """A planning cloud: ``source`` is ``bin`` or ``stage``."""

    source: str
    points: NDArray[np.float64]
    colors: NDArray[np.uint8] | None = None


@dataclass
class CandidatesScored(Event):
    """Grasp candidates with their costs (lower is better); ``valid`` after the filters."""

    purpose: str
    X_WG: NDArray[np.float64]
    cost: NDArray[np.float64]
    valid: NDArray[np.bool_]


@dataclass
class GraspsChosen(Event):
    """The grasp(s) chosen for a purpose (``display_pair``, ``display_second`` (the pair's second grasp
    re-chosen after the first display), ``bin_pick``, ``stable``, ``regrasp``, ``retry``)."""

    purpose: str
    X_WG: list[NDArray[np.float64]]
    costs: list[float]
    terms: dict[str, float] = field(default_factory=dict)


@dataclass
class FrameCaptured(Event):
    """A display frame was written to the scan dataset."""

    index: int
    grasp_index: int
    rgb: NDArray[np.uint8] | None = None
    depth_m: NDArray[np.float32] | None = None


@dataclass
class GraspOutcome(Event):
    """A grasp attempt ended (``success`` False: reason says why)."""

    purpose: str
    success: bool
    reason: str = ""
    width_m: float = 0.0


@dataclass
class Failure(Event):
    """Something went wrong and how it was handled (``retry``, ``repick``, ``skip``)."""

    reason: str
    action: str


@dataclass
class SlipDetected(Event):
    """During a display the camera stopped agreeing with the object where the grasp says it is: the
    object turned or slid in the fingers. The map took back that display's credit since the slip."""

    grasp_index: int
    depth_consistency: float
    """Share of checked rays that agreed on the frame that confirmed the slip."""
    observed_taken_back: float
    """Observed fraction (eq. 4.17) removed with the slipped frames' credit."""


@dataclass
class ObjectFinished(Event):
    """An object left the procedure: ``outcome`` is ``scanned`` or ``failed``."""

    outcome: str
    grasps_used: int
    retries: int
    sim_s: float
    dataset_dir: str | None = None
    reason: str = ""
    breakdown_s: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


EventSink = Callable[[Event], None]
"""Receives every event; must return quickly (the console queues them)."""

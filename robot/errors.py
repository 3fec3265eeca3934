"""Exception hierarchy of the robot library.

Every error the cell, the planners or the object loaders raise derives from
:class:`ScancellError`, so callers (the CLI, the server) can catch one type and
turn it into a clear message or an HTTP error.
"""

from __future__ import annotations


class ScancellError(Exception):
    """Base class of every error raised by scancell's libraries."""


class InvalidInputError(ScancellError, ValueError):
    """Input data (a mesh, a frame, a config value) is malformed or out of range."""


class MeshError(InvalidInputError):
    """A mesh file is missing, has no faces, or is not in metres."""


class UnknownNameError(ScancellError, KeyError):
    """A name (object, camera, backend, driver) is not registered."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else "unknown name"


class CellError(ScancellError):
    """The cell could not do what it was asked (hardware or simulator fault)."""


class EmergencyStop(CellError):
    """The cell was stopped by an emergency stop; motion was aborted."""


class PlanningError(ScancellError):
    """Inverse kinematics or motion planning found no solution."""


class UnreachableError(PlanningError):
    """A target pose has no collision-free inverse-kinematics solution within joint limits."""


class NoPathError(PlanningError):
    """No collision-free joint-space path was found within the time budget."""


class GraspError(ScancellError):
    """A grasp failed: the gripper closed on nothing or the object fell."""


class DatasetError(InvalidInputError):
    """A ScanDataset folder is missing files or holds inconsistent data."""

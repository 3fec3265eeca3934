"""What the planner's collision model knows about the objects in the cell.

The arm planner checks collisions against a MuJoCo model of the cell. Objects enter
that model through a :class:`WorldModel`: which bodies are objects, where they are,
and which one sits between the fingers. The simulated cell's world model reads the
simulator state (:class:`SimWorldModel`); a hardware cell would fill the same model
from perception (scanned hulls at registered poses). The scan pipeline itself never
reads it: grasps, object frames and dataset poses come from the cameras and kinematics.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from robot.collision import HeldObject
from robot.gripper import GripperGeometry
from robot.transforms import invert


class WorldModel(Protocol):
    """The objects of the planner's collision model."""

    def qpos(self) -> NDArray[np.float64]:
        """Full position vector of the collision model (objects at their current poses)."""
        ...

    def object_bodies(self) -> list[str]:
        """Bodies of the collision model that are graspable objects."""
        ...

    def held(self, X_WG: NDArray[np.float64], geometry: GripperGeometry) -> HeldObject | None:
        """The object between the fingers of a gripper at ``X_WG`` (its pose in G), or None."""
        ...


class SimWorldModel:
    """World model of the simulated cell, read from the simulator's state."""

    def __init__(self, cell: object) -> None:
        from robot.sim.cell import SimCell

        assert isinstance(cell, SimCell)
        self.cell = cell
        self._samples: dict[str, NDArray[np.float64]] = {}

    def _surface_samples(self, name: str) -> NDArray[np.float64]:
        """Evenly spread surface points of an object's mesh (O, m), cached."""
        if name not in self._samples:
            import trimesh

            mesh = self.cell.object_asset(name).mesh
            pts, _ = trimesh.sample.sample_surface_even(mesh, 3000, seed=0)
            self._samples[name] = np.vstack([np.asarray(pts), np.asarray(mesh.vertices)])
        return self._samples[name]

    def qpos(self) -> NDArray[np.float64]:
        """The simulator's qpos."""
        return np.asarray(self.cell.data.qpos, dtype=np.float64).copy()

    def object_bodies(self) -> list[str]:
        """Spawned objects."""
        return self.cell.object_names()

    def _X_WO(self, name: str) -> NDArray[np.float64]:
        from robot.sim.ground_truth import object_pose

        return object_pose(self.cell, name)

    def held(self, X_WG: NDArray[np.float64], geometry: GripperGeometry) -> HeldObject | None:
        """The object with the most surface inside the closing region at ``X_WG``."""
        lo, hi = geometry.closing_region
        best, best_n = None, 0
        X_GW = invert(X_WG)
        for name in self.object_bodies():
            X_GO = X_GW @ self._X_WO(name)
            pts = self._surface_samples(name)
            p = pts @ X_GO[:3, :3].T + X_GO[:3, 3]
            n = int(np.count_nonzero(np.all((p >= lo - 0.005) & (p <= hi + 0.005), axis=1)))
            if n > best_n:
                best, best_n = (name, X_GO), n
        if best is None:
            return None
        return HeldObject(best[0], best[1])

"""Geometry of the parallel-jaw gripper, independent of simulator or hardware.

The gripper frame G (the thesis' Darboux-frame convention, 4.1.1):

- origin at the centre of the palm face, where the fingers start;
- +x points away from the palm along the fingers (the approach direction);
- +y is the closing axis, from one finger to the other;
- +z = x cross y, across the finger pads.

Units are metres and newtons. The simulated gripper (:mod:`robot.sim.gripper`),
the grasp planner (:mod:`robot.grasping`), gripper masks in recon and the
coverage map all read their numbers from :class:`GripperGeometry`, so they agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class GripperGeometry:
    """A WSG-50-like parallel-jaw gripper (110 mm stroke)."""

    max_opening_m: float = 0.110
    """Largest distance between the two finger pads (stroke)."""
    finger_length_m: float = 0.070
    """Length of a finger along +x, from the palm face to the tip."""
    finger_thickness_m: float = 0.012
    """Finger size along the closing axis y."""
    finger_width_m: float = 0.025
    """Finger (pad) size along z."""
    palm_depth_m: float = 0.045
    """Palm size along x (the palm spans x in [-palm_depth, 0])."""
    palm_length_m: float = 0.150
    """Palm size along y."""
    palm_width_m: float = 0.050
    """Palm size along z."""
    flange_to_palm_m: float = 0.030
    """Distance from the arm flange to the back of the palm along the flange axis (adapter plate)."""
    max_force_n: float = 80.0
    """Largest grip force the fingers can apply."""
    default_force_n: float = 40.0
    """Grip force used when none is given."""

    @property
    def flange_to_G_m(self) -> float:
        """Distance from the flange to the origin of G along the approach axis."""
        return self.flange_to_palm_m + self.palm_depth_m

    @property
    def closing_region(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Axis-aligned box in G swept by the pads when fully open: (lower, upper) corners."""
        lo = np.array([0.0, -self.max_opening_m / 2, -self.finger_width_m / 2])
        hi = np.array([self.finger_length_m, self.max_opening_m / 2, self.finger_width_m / 2])
        return lo, hi

    def finger_boxes(
        self, opening_m: float | None = None
    ) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
        """Boxes (lower, upper corners in G) of the two fingers at an opening (default: fully open)."""
        w = self.max_opening_m if opening_m is None else float(opening_m)
        t = self.finger_thickness_m
        x0, x1 = 0.0, self.finger_length_m
        z0, z1 = -self.finger_width_m / 2, self.finger_width_m / 2
        left = (np.array([x0, -w / 2 - t, z0]), np.array([x1, -w / 2, z1]))
        right = (np.array([x0, w / 2, z0]), np.array([x1, w / 2 + t, z1]))
        return [left, right]

    def palm_box(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Box (lower, upper corners in G) of the palm."""
        return (
            np.array([-self.palm_depth_m, -self.palm_length_m / 2, -self.palm_width_m / 2]),
            np.array([0.0, self.palm_length_m / 2, self.palm_width_m / 2]),
        )

    def collision_boxes(
        self, opening_m: float | None = None
    ) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
        """Palm and finger boxes (in G) used for collision checks against a point cloud."""
        return [self.palm_box(), *self.finger_boxes(opening_m)]

    def grasp_center_G(self) -> NDArray[np.float64]:
        """Estimated object centre in G when grasped: 3/4 of the way to the fingertips (Alg. 3)."""
        return np.array([0.75 * self.finger_length_m, 0.0, 0.0])


WSG50 = GripperGeometry()
"""The default gripper of the cell."""

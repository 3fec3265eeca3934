"""The interface every scanning cell offers: the simulator today, hardware drivers later.

A cell owns one 7-DOF arm, one parallel-jaw gripper and a set of named fixed RGBD
cameras. Units are SI (rad, m, s, N); poses are ``X_WB`` 4x4 matrices in the world
frame W (see docs/conventions.md). Images follow OpenCV conventions.

The pipeline never sees more than this interface, so anything it does on the
simulated cell it can do on a real one. Ground truth (true object poses, true
masks) is *not* part of the interface: the simulator offers it separately
(:mod:`robot.sim.ground_truth`) for tests and benchmarks only.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class CameraInfo:
    """A fixed camera: its intrinsics and its pose in the world."""

    name: str
    """Name the cell knows the camera by (e.g. ``"scan"``, ``"bin"``)."""
    width: int
    """Image width in pixels."""
    height: int
    """Image height in pixels."""
    K: NDArray[np.float64]
    """3x3 pinhole intrinsics (OpenCV)."""
    X_WC: NDArray[np.float64]
    """Pose of the camera frame C (x right, y down, z forward) in the world, 4x4."""
    depth_min_m: float = 0.16
    """Closest valid depth (m); closer returns are invalid (0)."""
    depth_max_m: float = 3.0
    """Farthest valid depth (m); farther returns are invalid (0)."""


@dataclass
class RGBDFrame:
    """One capture from one camera."""

    rgb: NDArray[np.uint8]
    """HxWx3 uint8 RGB."""
    depth_m: NDArray[np.float32]
    """HxW float32 depth along the optical axis in metres; 0 where invalid."""
    time_s: float
    """Cell clock at capture (s): sim time in the simulator, wall time on hardware."""
    camera: str
    """Name of the camera that took it."""


@dataclass
class JointTrajectory:
    """A timed joint trajectory for the arm: positions at increasing times.

    The cell interpolates linearly between samples; planners emit samples dense
    enough (<= 10 ms apart) that this matches their continuous profile.
    """

    times_s: NDArray[np.float64]
    """(T,) sample times in seconds from the start, strictly increasing, first 0."""
    positions_rad: NDArray[np.float64]
    """(T, 7) joint positions in radians."""

    def __post_init__(self) -> None:
        self.times_s = np.asarray(self.times_s, dtype=np.float64)
        self.positions_rad = np.asarray(self.positions_rad, dtype=np.float64)
        if self.times_s.ndim != 1 or self.positions_rad.ndim != 2:
            raise ValueError("JointTrajectory needs times (T,) and positions (T, n)")
        if len(self.times_s) != len(self.positions_rad):
            raise ValueError(
                f"JointTrajectory has {len(self.times_s)} times but {len(self.positions_rad)} positions"
            )
        if len(self.times_s) > 1 and np.any(np.diff(self.times_s) <= 0):
            raise ValueError("JointTrajectory times must be strictly increasing")

    @property
    def duration_s(self) -> float:
        """Length of the trajectory in seconds."""
        return float(self.times_s[-1] - self.times_s[0]) if len(self.times_s) else 0.0

    def sample(self, t_s: float) -> NDArray[np.float64]:
        """Joint positions at time ``t_s`` (clamped to the ends), linear interpolation."""
        t = float(np.clip(t_s, self.times_s[0], self.times_s[-1]))
        i = int(np.searchsorted(self.times_s, t, side="right")) - 1
        i = min(max(i, 0), len(self.times_s) - 2) if len(self.times_s) > 1 else 0
        if len(self.times_s) == 1:
            return self.positions_rad[0].copy()
        t0, t1 = self.times_s[i], self.times_s[i + 1]
        a = (t - t0) / (t1 - t0)
        return (1 - a) * self.positions_rad[i] + a * self.positions_rad[i + 1]


@dataclass
class GripperState:
    """What the gripper reports."""

    width_m: float
    """Measured opening between the finger pads (m)."""
    force_n: float
    """Measured grip force (N), 0 when open."""
    holding: bool
    """True when the fingers stopped on something before closing fully."""


@dataclass
class ExecutionResult:
    """Outcome of executing a trajectory."""

    completed: bool
    """False when the motion was aborted (emergency stop, fault)."""
    duration_s: float
    """Cell time spent (s)."""
    frames: list[RGBDFrame] = field(default_factory=list)
    """Frames captured during the motion, when a capture was requested."""


FrameCallback = Callable[[RGBDFrame, NDArray[np.float64]], None]
"""Called for every frame captured during a motion with the frame and the joint positions at capture."""


class Cell(abc.ABC):
    """A scanning cell: one arm, one parallel-jaw gripper, fixed RGBD cameras."""

    #: number of arm joints
    n_joints: int = 7

    @abc.abstractmethod
    def joint_positions(self) -> NDArray[np.float64]:
        """Measured arm joint positions (rad), shape (7,)."""

    @abc.abstractmethod
    def joint_limits(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Lower and upper arm joint limits (rad), each (7,)."""

    @abc.abstractmethod
    def execute(
        self,
        trajectory: JointTrajectory,
        capture_camera: str | None = None,
        capture_hz: float = 30.0,
        on_frame: FrameCallback | None = None,
    ) -> ExecutionResult:
        """Follow ``trajectory`` with the position-controlled arm.

        When ``capture_camera`` is given, capture frames from it at ``capture_hz``
        (cell time) during the motion and pass each to ``on_frame``.
        """

    @abc.abstractmethod
    def gripper_state(self) -> GripperState:
        """Current gripper width, force and whether it holds something."""

    @abc.abstractmethod
    def gripper_open(self, width_m: float | None = None) -> GripperState:
        """Open the gripper to ``width_m`` (default: fully) and wait until it stops."""

    @abc.abstractmethod
    def gripper_close(self, force_n: float = 40.0) -> GripperState:
        """Close the gripper with a force limit (N) until it stops; report the width reached."""

    @abc.abstractmethod
    def cameras(self) -> dict[str, CameraInfo]:
        """The cell's cameras by name."""

    @abc.abstractmethod
    def capture(self, camera: str) -> RGBDFrame:
        """Capture one RGBD frame from the named camera."""

    @abc.abstractmethod
    def flange_pose(self, q: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """``X_WG``: pose of the gripper frame G in the world by forward kinematics (current q by default)."""

    @abc.abstractmethod
    def time_s(self) -> float:
        """The cell clock (s)."""

    def emergency_stop(self) -> None:  # pragma: no cover - default for cells without one
        """Stop all motion now. Later motions raise :class:`robot.errors.EmergencyStop` until reset."""
        raise NotImplementedError

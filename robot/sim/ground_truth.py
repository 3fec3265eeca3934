"""Ground truth of the simulated cell: true object poses and true masks.

Kept out of the :class:`robot.cell.Cell` interface on purpose: only tests and
benchmarks read it, never the pipeline (DESIGN.md). Poses are 4x4 ``X_WO`` in the
world frame W; the object frame O is the frame of the asset's meshes. Masks are
HxW uint8 images, 255 inside and 0 outside, from the noise-free segmentation render,
so they show only the visible part of each body.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from robot.errors import UnknownNameError
from robot.sim.cell import SimCell
from robot.sim.gripper import GRIPPER_BODIES
from robot.transforms import invert, make_pose, quat_wxyz_to_matrix


def _object_body(cell: SimCell, name: str) -> int:
    if name not in cell.object_names():
        raise UnknownNameError(f"no object named {name!r} in the cell")
    return int(cell.model.body(name).id)


def object_pose(cell: SimCell, name: str) -> NDArray[np.float64]:
    """``X_WO`` of the object ``name`` now (from its free joint, so current even mid-step)."""
    bid = _object_body(cell, name)
    adr = cell.model.jnt_qposadr[cell.model.body_jntadr[bid]]
    qpos = cell.data.qpos[adr : adr + 7]
    return make_pose(quat_wxyz_to_matrix(qpos[3:7]), qpos[:3])


def object_velocity(cell: SimCell, name: str) -> NDArray[np.float64]:
    """Linear (m/s, W) and angular (rad/s, W) velocity of the object's frame origin, (6,)."""
    bid = _object_body(cell, name)
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(cell.model, cell.data, mujoco.mjtObj.mjOBJ_BODY, bid, vel, 0)
    return np.concatenate([vel[3:], vel[:3]])


def robot_body_ids(cell: SimCell, include_arm: bool = False) -> NDArray[np.int64]:
    """Body ids of the gripper, plus the moving arm links 1-7 when ``include_arm`` (never the base)."""
    names = list(GRIPPER_BODIES)
    if include_arm:
        names += [f"lbr_iiwa_link_{i}" for i in range(1, 8)]
    return np.array([cell.model.body(n).id for n in names], dtype=np.int64)


def segmentation(cell: SimCell, camera: str) -> NDArray[np.int32]:
    """HxW int32 body ids seen by ``camera`` (-1 = background); see ``cell.model.body(i).name``."""
    out = cell.render(camera, rgb=False, depth=False, segmentation=True)
    assert out.body_ids is not None
    return out.body_ids


def true_masks(
    cell: SimCell, camera: str, name: str | None = None, include_arm: bool = False
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """(object_mask, gripper_mask) as uint8 0/255 HxW images for ``camera``.

    ``object_mask`` covers the visible pixels of the object ``name`` (all objects when
    None); ``gripper_mask`` those of the gripper palm and fingers (and the arm links when
    ``include_arm``).
    """
    ids = segmentation(cell, camera)
    if name is None:
        obj_ids = np.array([cell.model.body(n).id for n in cell.object_names()], dtype=np.int64)
    else:
        obj_ids = np.array([_object_body(cell, name)], dtype=np.int64)
    obj = np.isin(ids, obj_ids)
    grip = np.isin(ids, robot_body_ids(cell, include_arm))
    return (obj.astype(np.uint8) * 255, grip.astype(np.uint8) * 255)


def object_pose_in_camera(cell: SimCell, name: str, camera: str) -> NDArray[np.float64]:
    """``X_CO``: the object's pose in the OpenCV frame of ``camera`` (what a tracker estimates)."""
    return invert(cell.cameras()[camera].X_WC) @ object_pose(cell, name)


@dataclass
class GroundTruthFrame:
    """Ground truth that goes with one captured frame (a ScanDataset's ``ground_truth/``)."""

    time_s: float
    """Sim time of the frame (s)."""
    X_WO: NDArray[np.float64]
    """Object pose in W, 4x4."""
    X_CO: NDArray[np.float64]
    """Object pose in the camera frame (OpenCV), 4x4."""
    object_mask: NDArray[np.uint8]
    """Visible object pixels, uint8 0/255."""
    gripper_mask: NDArray[np.uint8]
    """Visible gripper pixels, uint8 0/255."""


def ground_truth_frame(cell: SimCell, camera: str, name: str, include_arm: bool = False) -> GroundTruthFrame:
    """Everything true about object ``name`` as ``camera`` sees it now (call right after a capture)."""
    X_WO = object_pose(cell, name)
    obj, grip = true_masks(cell, camera, name, include_arm)
    X_CO = invert(cell.cameras()[camera].X_WC) @ X_WO
    return GroundTruthFrame(cell.time_s(), X_WO, X_CO, obj, grip)

"""Prompted object masks: clicks on one or more frames, propagated to all frames through the poses.

The console calls :func:`segment_with_prompts` when the automatic masks fail: the positive
clicks on a frame seed a depth-continuous region there (cut at depth jumps, gripper pixels
and regions holding a negative click); its points, moved into the object frame O, are
projected into every other frame and seed the same region growing there. Masks are
(H, W) uint8 0/255; pixels (u, v) = (column, row).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from recon.segmentation import SegmenterConfig, back_project_C, gripper_mask, grow_region
from robot.gripper import WSG50
from robot.transforms import invert, transform_points

F64 = NDArray[np.float64]
Mask = NDArray[np.uint8]


@dataclass
class Prompt:
    """Clicks on one frame: pixels (u, v) on the object (positive) and off it (negative)."""

    frame: int
    """Frame index the clicks were made on."""
    positive: list[tuple[float, float]] = field(default_factory=list)
    """Pixels (u, v) on the object."""
    negative: list[tuple[float, float]] = field(default_factory=list)
    """Pixels (u, v) not on the object."""


def segment_with_prompts(
    dataset: Any,
    prompts: Sequence[Prompt],
    X_CO: Sequence[F64] | None = None,
    gripper_masks: Sequence[Mask] | None = None,
    config: SegmenterConfig | None = None,
    frames: Sequence[int] | None = None,
) -> list[Mask]:
    """Object masks of every frame of ``dataset`` from click prompts.

    On each prompted frame the positive clicks seed a depth-continuous region (cut at depth
    jumps, gripper pixels and components holding a negative click). Its points are moved
    into the object frame O with ``X_CO`` (default: the kinematic prior ``X_WC^-1 X_WG X_GO``)
    and, for every frame (or those in ``frames``), projected through that frame's pose:
    pixels whose points agree (``prompt_match_m``) seed the same region growing there.
    Returns uint8 0/255 masks, one per frame in order.
    """
    from recon.registration import prior_poses

    c = config or SegmenterConfig()
    K = np.asarray(dataset.K)
    H, W = dataset.height, dataset.width
    poses = list(X_CO) if X_CO is not None else prior_poses(dataset)
    geo = WSG50

    def grip_of(i: int, depth: NDArray[np.float32]) -> NDArray[np.bool_]:
        if gripper_masks is not None:
            return np.asarray(gripper_masks[i]) > 0
        rec = dataset.records[i]
        return gripper_mask(depth, K, dataset.X_WC, rec.X_WG_array, rec.gripper_width_m, geo) > 0

    def click_mask(points: list[tuple[float, float]]) -> NDArray[np.bool_]:
        m = np.zeros((H, W), dtype=bool)
        for u, v in points:
            m[int(np.clip(round(v), 0, H - 1)), int(np.clip(round(u), 0, W - 1))] = True
        return ndimage.binary_dilation(m, iterations=2)

    cloud_O: list[F64] = []
    negatives: dict[int, NDArray[np.bool_]] = {}
    for p in prompts:
        if not 0 <= p.frame < len(dataset):
            raise ValueError(f"prompt on frame {p.frame}: the dataset has {len(dataset)} frames")
        depth = dataset.depth(p.frame)
        neg = click_mask(p.negative)
        negatives[p.frame] = neg
        m = grow_region(depth, click_mask(p.positive), grip_of(p.frame, depth), c.prompt_edge_m)
        lab, _ = ndimage.label(m)
        bad = np.unique(lab[neg & m])
        m &= ~np.isin(lab, bad[bad > 0])
        pts_C = back_project_C(depth, K)[m]
        cloud_O.append(transform_points(invert(poses[p.frame]), pts_C))
    if not cloud_O or sum(len(x) for x in cloud_O) == 0:
        return [np.zeros((H, W), np.uint8) for _ in range(len(dataset))]
    from scipy.spatial import cKDTree

    tree = cKDTree(np.concatenate(cloud_O))
    out: list[Mask] = []
    for i in range(len(dataset)) if frames is None else frames:
        depth = dataset.depth(i)
        block = grip_of(i, depth)
        p_C = back_project_C(depth, K).reshape(-1, 3)
        valid = depth.reshape(-1) > 0
        dist = np.full(len(p_C), np.inf)
        dist[valid], _ = tree.query(
            transform_points(invert(poses[i]), p_C[valid]), distance_upper_bound=c.prompt_match_m
        )
        seeds = (dist < c.prompt_match_m).reshape(H, W)
        m = grow_region(depth, seeds, block, c.prompt_edge_m)
        if i in negatives:
            lab, _ = ndimage.label(m)
            bad = np.unique(lab[negatives[i] & m])
            m &= ~np.isin(lab, bad[bad > 0])
        out.append((m * 255).astype(np.uint8))
    return out

"""Grasp planning on point clouds (thesis chapter 4): candidates (4.1.1), costs (4.1.2, 4.3),
display grasp selection (Method 1, Method 2) and bin-pick / stable grasps (4.5.1).

Typical use::

    from robot.grasping import GraspConfig, select_display_grasps
    pair = select_display_grasps(object_cloud, GraspConfig(), feasible=ik_ok)
    pair.first.X_WG, pair.second.X_WG
"""

from robot.grasping.candidates import (
    CandidateSet,
    closing_region_mask,
    evaluate_poses,
    generate_candidates,
    gripper_collides,
)
from robot.grasping.config import DisplayMethod, GraspConfig
from robot.grasping.costs import ClosingStats
from robot.grasping.selection import (
    FeasibleFn,
    GraspCandidate,
    GraspPair,
    GraspSelection,
    NoGraspError,
    ScoredGrasps,
    centre_grasp,
    select_bin_pick_grasp,
    select_display_grasps,
    select_grasp_pair,
    select_sequential_grasp,
    select_stable_grasp,
)

__all__ = [
    "CandidateSet",
    "ClosingStats",
    "DisplayMethod",
    "FeasibleFn",
    "GraspCandidate",
    "GraspConfig",
    "GraspPair",
    "GraspSelection",
    "NoGraspError",
    "ScoredGrasps",
    "centre_grasp",
    "closing_region_mask",
    "evaluate_poses",
    "generate_candidates",
    "gripper_collides",
    "select_bin_pick_grasp",
    "select_display_grasps",
    "select_grasp_pair",
    "select_sequential_grasp",
    "select_stable_grasp",
]

"""How the pair's grasps are shown: predicted coverage of the pair (robot.display_choice).

A box in the map frame M, a side grasp shown first (turning about its approach, M's y) and a top
grasp second. The top grasp's turn about the approach matters: with its closing axis along M's y
its fingers cover the two faces the first display saw edge-on only, across it (M's x) they cover
faces the first display saw well. Every prediction is checked against a simulated display
(rendered depth of the true box, the gripper masked).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from robot.coverage import ConfidenceMap, object_pose_in_grasp
from robot.coverage_predict import DisplayModel, gripper_mask_from_geometry
from robot.display_choice import choose_display, plan_pair_displays
from robot.gripper import WSG50
from robot.transforms import make_pose, transform_points
from tests.robot.test_coverage import BOX_EXT, HW, SCAN_X_WC, K, MeshRenderer, box_mesh, grasp_X_MG

X_WO = make_pose(np.eye(3), [0.5, 0.0, BOX_EXT[2] / 2])
SIDE = grasp_X_MG([0, 1, 0], [1, 0, 0])  # approach along M's y, closing along M's x
TOP_ALONG = grasp_X_MG([0, 0, -1], [0, 1, 0])  # closing along the side grasp's turning axis
TOP_ACROSS = grasp_X_MG([0, 0, -1], [1, 0, 0])  # closing across it


def _fresh_map() -> ConfidenceMap:
    pts = np.asarray(box_mesh(BOX_EXT).sample_points_uniformly(40000).points)
    return ConfidenceMap.from_cloud(transform_points(X_WO, pts), None, X_WO)


def _display(approach_W: NDArray[np.float64]) -> DisplayModel:
    d = DisplayModel.in_front_of_camera(SCAN_X_WC, K)
    return DisplayModel.with_approach(d.X_WC, d.K, d.image_size, d.display_point_W, approach_W)


DEFAULT_SIDE = _display(np.array([1.0, 0.0, 0.0]))
DOWN = np.array([0.0, 0.0, -1.0])


def _simulate(m: ConfidenceMap, X_MG: NDArray[np.float64], display: DisplayModel) -> ConfidenceMap:
    """The display ``X_MG`` under ``display`` rendered and fused into a copy of ``m``."""
    renderer = MeshRenderer(box_mesh(BOX_EXT))
    out = m.copy()
    opening = float(m.predict_gain(X_MG, display).openings_m[0])
    for X_WG in display.gripper_poses(2 * m.config.n_predict_views):
        X = object_pose_in_grasp(X_WG, X_MG)
        mask = gripper_mask_from_geometry(K, SCAN_X_WC, X_WG, WSG50, opening, HW)
        out.update(renderer.depth(X, SCAN_X_WC), K, SCAN_X_WC, X, gripper_mask=mask)
    return out


def test_second_grasp_closing_across_the_first_turn_is_predicted_and_seen_to_add_more() -> None:
    after_first = _simulate(_fresh_map(), SIDE, DEFAULT_SIDE)
    down = _display(DOWN)
    pred = after_first.predict_gain(np.stack([TOP_ALONG, TOP_ACROSS]), down)
    assert pred.delta_observed[1] > pred.delta_observed[0] + 0.01
    seen_along = _simulate(after_first, TOP_ALONG, down).observed_fraction()
    seen_across = _simulate(after_first, TOP_ACROSS, down).observed_fraction()
    assert seen_across > seen_along + 0.01  # the simulation agrees with the prediction's order
    ranked = choose_display(after_first, TOP_ACROSS, [DOWN], lambda a: _display(a))
    assert ranked[0].predicted_observed == float(pred.predicted_observed[1])


def test_pair_plan_scores_each_first_display_by_the_best_second_and_prefers_the_default() -> None:
    m = _fresh_map()
    tilted = np.array([np.cos(0.5), -np.sin(0.5), 0.0])  # turned toward the camera (at -y)
    options = [np.array([1.0, 0.0, 0.0]), tilted]
    ranked = plan_pair_displays(m, SIDE, TOP_ACROSS, options, [DOWN], _display, min_gain=0.0)
    assert sorted(o.index for o in ranked) == [0, 1]
    assert ranked[0].predicted_observed >= ranked[1].predicted_observed
    for o in ranked:  # each score is display 1 predicted voxel by voxel, then display 2 on it
        first = m.predict_gain(SIDE, _display(o.approach_W), return_confidences=True)
        assert first.predicted_confidence is not None
        mid = m.copy()
        mid.confidence = first.predicted_confidence[0]
        second = mid.predict_gain(TOP_ACROSS, _display(DOWN))
        assert o.predicted_observed == float(second.predicted_observed[0])
    assert m.observed_fraction() == 0.0  # planning leaves the map alone
    # the same option twice: the default stays first; a margin no option can beat keeps the default
    same = plan_pair_displays(m, SIDE, TOP_ACROSS, [options[0], options[0]], [DOWN], _display)
    assert same[0].index == 0
    strict = plan_pair_displays(m, SIDE, TOP_ACROSS, options, [DOWN], _display, min_gain=1.0)
    assert strict[0].index == 0

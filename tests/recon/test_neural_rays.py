"""``bench.neural_rays``: which training pixels' rays cross a box, by the recipe's pixel classes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.neural_rays import box_entry, region_rays
from recon.backends import FusionInput

H = W = 64
K = np.array([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])


def _scene(X_CO: np.ndarray, gripper_depth: float) -> FusionInput:
    obj = np.zeros((H, W), np.uint8)
    obj[:, :30] = 255
    grip = np.zeros((H, W), np.uint8)
    grip[28:34, 20:50] = 255  # across the object's edge: the gripper takes precedence
    g = np.where(grip > 0, gripper_depth, 0.0).astype(np.float32)
    return FusionInput(
        K,
        [np.zeros((H, W, 3), np.uint8)],
        [np.ones((H, W), np.float32)],
        [obj],
        [grip],
        [X_CO],
        gripper_depths=[lambda: g],
    )


def test_box_entry_is_where_the_ray_enters_the_box_along_the_camera_z() -> None:
    """Against marching each pixel's ray in 0.1 mm steps through a box in a frame turned and moved
    against the camera's: the same pixels hit, entering at the same depth."""
    rng = np.random.default_rng(0)
    X_CO = np.eye(4)
    X_CO[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    X_CO[:3, 3] = [0.01, -0.02, 0.0]
    X_RO = np.eye(4)
    X_RO[:3, :3] = Rotation.from_euler("xyz", [10, 30, -20], degrees=True).as_matrix()
    X_RO[:3, 3] = [0.02, 0.0, -0.01]
    X_RC = X_RO @ np.linalg.inv(X_CO)
    c = X_RC[:3, :3] @ [0.0, 0.0, 1.0] + X_RC[:3, 3]  # 1 m along the camera's axis, in R
    lo, hi = (
        c - [0.06, 0.05, 0.07],
        c + np.array([0.05, 0.07, 0.08]),
    )  # a box there, turned against the camera
    scene = _scene(X_CO, 1.0)
    t = box_entry(scene, 0, X_RO, lo, hi)
    v, u = np.mgrid[0:H, 0:W]
    d_C = np.stack([u.ravel(), v.ravel(), np.ones(H * W)], 1) @ np.linalg.inv(K).T
    ts = np.arange(0.8, 1.25, 1e-4)
    brute = np.full(H * W, np.inf)
    for k in range(0, H * W, 512):  # chunks of pixels, every depth at once
        p = d_C[k : k + 512, None, :] * ts[None, :, None] @ X_RC[:3, :3].T + X_RC[:3, 3]
        inside = ((p >= lo) & (p <= hi)).all(-1)
        brute[k : k + 512] = np.where(inside.any(1), ts[inside.argmax(1)], np.inf)
    hit = np.isfinite(brute)
    assert 200 < hit.sum() < H * W  # the box covers part of the image
    np.testing.assert_array_equal(np.isfinite(t)[hit], True)
    # pixels the 0.1 mm march misses may only graze the box's corner
    assert np.isfinite(t).sum() - hit.sum() <= 4
    np.testing.assert_allclose(t[hit], brute[hit], atol=2e-4)


def test_region_rays_counts_each_class_of_pixel_crossing_the_box() -> None:
    """Camera looking along O's z at a box 0.9-1.1 m away, 0.1 m either side of the axis: the pixels
    within 11 of the centre in both directions cross it; the counts are the masks' pixels among them,
    the ring the 2 px the gripper mask is grown by, and every gripper pixel is behind the box's near
    face when the gripper lies at 1.0 m, none when it lies at 0.5 m."""
    lo, hi = np.array([-0.1, -0.1, 0.9]), np.array([0.1, 0.1, 1.1])
    foot = np.zeros((H, W), bool)
    foot[21:44, 21:44] = True  # |u - 32| <= 0.1 / 0.9 * 100
    obj = np.zeros((H, W), bool)
    obj[:, :30] = True
    grip = np.zeros((H, W), bool)
    grip[28:34, 20:50] = True
    ring = np.zeros((H, W), bool)
    ring[26:36, 18:52] = True
    ring[26, 18:20] = ring[26, 50:52] = ring[35, 18:20] = ring[35, 50:52] = False  # the dilation's corners
    ring[27, 18] = ring[27, 51] = ring[34, 18] = ring[34, 51] = False
    ring &= ~grip
    for g, behind in ((1.0, (foot & grip).sum()), (0.5, 0)):
        n = region_rays(_scene(np.eye(4), g), [0], np.eye(4), lo, hi, dilate_px=2, margin_m=0.005)
        assert n["object"] == (foot & obj & ~grip & ~ring).sum()
        assert n["background"] == (foot & ~obj & ~grip & ~ring).sum()
        assert n["ring_object"] == (foot & ring & obj).sum()
        assert n["ring_background"] == (foot & ring & ~obj).sum()
        assert n["gripper"] == (foot & grip).sum() > 0
        assert n["gripper_behind"] == behind
        assert (
            sum(n[k] for k in ("object", "background", "ring_object", "ring_background", "gripper"))
            == 23 * 23
        )
        assert (n["frames"], n["frames_crossed"]) == (1, 1)
    far = region_rays(
        _scene(np.eye(4), 1.0), [0], np.eye(4), lo - np.array([0, 0, 2.0]), hi - np.array([0, 0, 2.0])
    )
    assert far["frames_crossed"] == 0 and far["object"] == 0  # a box behind the camera


def test_top_elevation_is_how_steeply_the_camera_looks_down_onto_the_box_top() -> None:
    """A camera looking along O's z: a box whose top faces the camera is seen at 90 degrees; the
    same box turned 90 degrees about x shows its top edge-on (0); turned 60 degrees, at 30."""
    from bench.neural_rays import top_elevation_deg

    lo, hi = np.array([-0.05, -0.05, -0.05]), np.array([0.05, 0.05, 0.05])
    for turn, expected in ((180.0, 90.0), (90.0, 0.0), (120.0, 30.0)):
        X_RO = np.eye(4)  # R's +z (the top's normal) points back at the camera after the turn
        X_RO[:3, :3] = Rotation.from_euler("x", turn, degrees=True).as_matrix().T
        X_RO[:3, 3] = X_RO[:3, :3] @ [0.0, 0.0, -1.0]  # R's origin (the box's centre) at z = 1 m in O
        top = X_RO[:3, :3].T @ ([0, 0, hi[2]] - X_RO[:3, 3])  # the top face's centre in O
        X_CO = np.eye(4)
        X_CO[:3, 3] = [0.0, 0.0, 1.0] - top  # the camera sees the top's centre on its axis, 1 m away
        el = top_elevation_deg(_scene(X_CO, 1.0), [0], X_RO, lo, hi)
        assert el[0] == pytest.approx(expected, abs=1e-6)

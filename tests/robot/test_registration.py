"""Re-registration of the object before the second grasp (thesis 4.3.2) and the shifted grasp.

The object is a 6x9x15 cm box standing on the stage, seen by the cell's fixed stage cameras
(scan camera in front, two side cameras): only faces turned towards a camera are sampled,
with 1 mm noise along the viewing ray, so after a turn the cameras see *other* faces of the box.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from robot.errors import InvalidInputError, ScancellError
from robot.pointcloud import PointCloud
from robot.registration import (
    RegistrationConfig,
    RegistrationError,
    RegistrationResult,
    motion_magnitude,
    project_planar,
    register,
    shift_grasp_if_moved,
)
from robot.transforms import make_pose, rot_x, rot_z

BOX_SIZE_M = np.array([0.06, 0.09, 0.15])
STAGE_TOP_M = 0.12
CAMERAS_W = {
    "scan": (1.10, 0.0, 0.72),
    "stage_left": (0.62, 0.50, 0.58),
    "stage_right": (0.62, -0.50, 0.58),
}
ALL_CAMERAS = tuple(CAMERAS_W)
# One colour per face: -x, +x, -y, +y, -z, +z of the box frame.
FACE_RGB = np.array(
    [[220, 40, 40], [40, 200, 60], [40, 60, 220], [230, 210, 40], [200, 60, 200], [40, 200, 210]], np.uint8
)
X_WO0 = make_pose(rot_z(0.3), (0.55, 0.0, STAGE_TOP_M + BOX_SIZE_M[2] / 2))
"""The box before the first grasp: upright, centred on the stage, turned 0.3 rad."""

POS_TOL_M = 0.003
ANGLE_TOL_RAD = math.radians(2.0)


def observe_box(
    X_WO: np.ndarray,
    cameras: tuple[str, ...] = ALL_CAMERAS,
    n: int = 5000,
    noise_m: float = 0.001,
    colors: bool = True,
    seed: int = 0,
) -> PointCloud:
    """~``n`` world points on the faces of the box at ``X_WO`` that some camera sees (not the
    bottom, not faces seen at more than 75° from their normal), noisy along the viewing ray."""
    rng = np.random.default_rng(seed)
    h = BOX_SIZE_M / 2
    density = 3.0 * n / (2 * (h[0] * h[1] + h[0] * h[2] + h[1] * h[2]) * 4)
    pts, nrm, col = [], [], []
    for axis in range(3):
        a, b = (k for k in range(3) if k != axis)
        m = int(density * BOX_SIZE_M[a] * BOX_SIZE_M[b])
        for k, sign in enumerate((-1.0, 1.0)):
            p = rng.uniform(-h, h, size=(m, 3))
            p[:, axis] = sign * h[axis]
            normal = np.zeros(3)
            normal[axis] = sign
            pts.append(p)
            nrm.append(np.tile(normal, (m, 1)))
            col.append(np.tile(FACE_RGB[2 * axis + k], (m, 1)))
    p_W = np.concatenate(pts) @ X_WO[:3, :3].T + X_WO[:3, 3]
    n_W = np.concatenate(nrm) @ X_WO[:3, :3].T
    c = np.concatenate(col)
    seen = np.zeros(len(p_W), dtype=bool)
    ray = np.zeros_like(p_W)
    for name in cameras:
        to_cam = np.asarray(CAMERAS_W[name]) - p_W
        to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
        ok = (np.einsum("ij,ij->i", n_W, to_cam) > math.cos(math.radians(75.0))) & (n_W[:, 2] > -0.5) & ~seen
        ray[ok] = to_cam[ok]
        seen |= ok
    keep = rng.permutation(np.flatnonzero(seen))[:n]
    p_W = p_W[keep] + ray[keep] * rng.normal(0.0, noise_m, (len(keep), 1))
    rgb = np.clip(c[keep].astype(int) + rng.integers(-10, 11, (len(keep), 3)), 0, 255).astype(np.uint8)
    return PointCloud(p_W, None, rgb if colors else None)


def planar_motion(dx: float, dy: float, yaw: float, centre: np.ndarray) -> np.ndarray:
    """Turn by ``yaw`` about the world vertical through ``centre``, then slide by (dx, dy)."""
    X = make_pose(rot_z(yaw), centre - rot_z(yaw) @ centre)
    X[:2, 3] += (dx, dy)
    return X


def motion_error(result: RegistrationResult, X_true: np.ndarray) -> tuple[float, float]:
    """Position error at the moved box centre (m) and rotation error (rad)."""
    centre_new = (X_true @ X_WO0)[:3, 3]
    return motion_magnitude(result.X_motion @ np.linalg.inv(X_true), centre_new)


def timed_register(label: str, source: PointCloud, target: PointCloud, **kwargs) -> RegistrationResult:
    t0 = time.perf_counter()
    result = register(source, target, **kwargs)
    print(
        f"{label}: {1e3 * (time.perf_counter() - t0):.0f} ms for {len(source)}/{len(target)} points, "
        f"{result.method}, fitness {result.fitness:.2f}/{result.target_fitness:.2f}, "
        f"rmse {1e3 * result.inlier_rmse_m:.2f} mm, {result.n_candidates} candidates"
    )
    return result


C0 = X_WO0[:3, 3]
MOTIONS = {
    "2cm_25deg": planar_motion(0.02 * math.cos(1.0), 0.02 * math.sin(1.0), math.radians(25.0), C0),
    # Algorithm 3's half turn about the (estimated) held-object centre, landing a little off.
    "flip_180deg": planar_motion(0.004, -0.003, math.pi + math.radians(3.0), C0),
    "tiny_3mm_2deg": planar_motion(0.003 * math.cos(2.0), 0.003 * math.sin(2.0), math.radians(2.0), C0),
}


@pytest.fixture(scope="module")
def source_rgb() -> PointCloud:
    return observe_box(X_WO0, seed=1)


@pytest.fixture(scope="module")
def source_xyz() -> PointCloud:
    return observe_box(X_WO0, seed=1, colors=False)


@pytest.mark.parametrize("name", list(MOTIONS))
def test_planar_motions_recovered_with_colour_and_no_prior(source_rgb: PointCloud, name: str) -> None:
    X_true = MOTIONS[name]
    target = observe_box(X_true @ X_WO0, seed=2)
    result = timed_register(name, source_rgb, target)
    dt, da = motion_error(result, X_true)
    assert dt < POS_TOL_M and da < ANGLE_TOL_RAD, (name, dt, math.degrees(da), result.method)
    assert result.reliable and not result.ambiguous
    assert result.X_motion.shape == (4, 4) and result.X_motion.dtype == np.float64
    np.testing.assert_allclose(result.X_motion[2, :3], [0.0, 0.0, 1.0], atol=1e-12)  # planar: yaw only
    # The object pose follows the motion: X_WO_new = X_motion @ X_WO_old.
    X_WO_new = result.X_motion @ X_WO0
    assert np.linalg.norm(X_WO_new[:3, 3] - (X_true @ X_WO0)[:3, 3]) < POS_TOL_M


@pytest.mark.parametrize("name", list(MOTIONS))
def test_planar_motions_recovered_from_geometry_with_the_prior(source_xyz: PointCloud, name: str) -> None:
    """Without colour a half turn of a box looks like no turn: the robot's intended motion decides."""
    X_true = MOTIONS[name]
    target = observe_box(X_true @ X_WO0, seed=3, colors=False)
    # What the robot meant to do: nothing, or Algorithm 3's half turn (about a centre 6 mm off).
    yaw = math.pi if name.startswith("flip") else 0.0
    X_prior = planar_motion(0.0, 0.0, yaw, C0 + np.array([0.005, -0.004, 0.0]))
    result = timed_register(name + " (prior)", source_xyz, target, X_prior=X_prior)
    dt, da = motion_error(result, X_true)
    assert dt < POS_TOL_M and da < ANGLE_TOL_RAD, (name, dt, math.degrees(da), result.method)
    assert result.method.startswith("prior")


def test_six_dof_mode_and_ransac_recover_the_motion(source_rgb: PointCloud) -> None:
    X_true = MOTIONS["2cm_25deg"]
    target = observe_box(X_true @ X_WO0, seed=4)
    cfg = RegistrationConfig(planar=False, ransac="always")
    result = timed_register("6-DoF + RANSAC", source_rgb, target, config=cfg)
    dt, da = motion_error(result, X_true)
    assert dt < POS_TOL_M and da < ANGLE_TOL_RAD, (dt, math.degrees(da), result.method)
    names = set(result.details) | {m for d in result.details.values() for m in d["merged"]}
    assert "ransac" in names  # refined on its own or merged into a candidate it met


def test_partial_target_from_the_scan_camera_only(source_rgb: PointCloud) -> None:
    X_true = MOTIONS["2cm_25deg"]
    target = observe_box(X_true @ X_WO0, cameras=("scan",), seed=5)
    result = timed_register("scan camera only", source_rgb, target)
    dt, da = motion_error(result, X_true)
    assert dt < POS_TOL_M and da < ANGLE_TOL_RAD
    assert result.target_fitness > 0.8  # what the scan camera sees is all explained


def test_symmetric_look_alike_is_flagged_ambiguous_without_colour(source_xyz: PointCloud) -> None:
    X_true = MOTIONS["2cm_25deg"]
    target = observe_box(X_true @ X_WO0, seed=2, colors=False)
    result = register(source_xyz, target)
    dt, da = motion_error(result, X_true)
    assert dt < POS_TOL_M and da < ANGLE_TOL_RAD  # the tie goes to the smaller turn
    assert result.ambiguous  # ... but the half-turned box fitted as well


def test_unrelated_target_is_rejected(source_xyz: PointCloud) -> None:
    rng = np.random.default_rng(3)
    r = 0.05
    g = rng.normal(size=(12000, 3))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    centre = np.array([C0[0], C0[1], STAGE_TOP_M + r])
    seen = np.zeros(len(g), dtype=bool)
    for cam in CAMERAS_W.values():
        to_cam = np.asarray(cam) - (centre + r * g)
        seen |= np.einsum("ij,ij->i", g, to_cam / np.linalg.norm(to_cam, axis=1, keepdims=True)) > 0.26
    sphere = PointCloud(centre + r * g[seen][:5000] + rng.normal(0, 0.001, (min(5000, seen.sum()), 3)))
    with pytest.raises(RegistrationError, match="rejected"):
        register(source_xyz, sphere)
    result = register(source_xyz, sphere, RegistrationConfig(raise_on_reject=False))
    assert not result.reliable
    assert max(result.fitness, result.target_fitness) < RegistrationConfig().min_fitness
    assert issubclass(RegistrationError, ScancellError)


def test_bad_inputs() -> None:
    few = PointCloud(np.random.default_rng(0).normal(size=(5, 3)) * 0.01)
    with pytest.raises(InvalidInputError, match="too few points"):
        register(few, few)
    bad = PointCloud(np.full((100, 3), np.nan))
    with pytest.raises(InvalidInputError, match="non-finite"):
        register(bad, few)
    with pytest.raises(InvalidInputError):
        RegistrationConfig(voxel_size_m=0.0)
    with pytest.raises(InvalidInputError):
        RegistrationConfig(ransac="sometimes")  # type: ignore[arg-type]


def test_motion_magnitude_and_planar_projection() -> None:
    X = planar_motion(0.0, 0.0, math.pi, C0)  # half turn about the object: it stays in place
    dt, da = motion_magnitude(X, C0)
    assert dt < 1e-12 and da == pytest.approx(math.pi)
    assert motion_magnitude(X)[0] == pytest.approx(2 * np.linalg.norm(C0[:2]))  # the world origin moves
    tilted = make_pose(rot_z(0.4) @ rot_x(0.05), (0.01, 0.02, 0.0))
    P = project_planar(tilted, C0)
    np.testing.assert_allclose(P[:3, :3], rot_z(0.4), atol=1e-3)
    np.testing.assert_allclose(P[:3, :3] @ C0 + P[:3, 3], tilted[:3, :3] @ C0 + tilted[:3, 3], atol=1e-12)


def test_shift_grasp_moves_it_with_the_object() -> None:
    X_WG = make_pose(rot_z(0.7) @ rot_x(math.pi / 2), C0 + np.array([0.0, 0.0, 0.03]))
    X_motion = MOTIONS["2cm_25deg"]
    X_new, moved = shift_grasp_if_moved(X_WG, X_motion)
    assert moved
    np.testing.assert_allclose(X_new, X_motion @ X_WG, atol=1e-15)


def test_shift_grasp_keeps_it_below_the_thresholds() -> None:
    X_WG = make_pose(rot_z(0.7), C0)
    small = planar_motion(0.004, 0.003, math.radians(3.0), C0)  # 5 mm, 3°
    X_new, moved = shift_grasp_if_moved(X_WG, small)
    assert not moved
    np.testing.assert_array_equal(X_new, X_WG)
    assert X_new is not X_WG
    # A pure 12° turn about the grasp point moves it by 0 m but exceeds 10°.
    _, moved = shift_grasp_if_moved(X_WG, planar_motion(0.0, 0.0, math.radians(12.0), C0))
    assert moved
    # 12 mm of slide with no turn exceeds 1 cm.
    _, moved = shift_grasp_if_moved(X_WG, planar_motion(0.012, 0.0, 0.0, C0))
    assert moved
    # The tiny motion of the registration test is below both thresholds.
    assert not shift_grasp_if_moved(X_WG, MOTIONS["tiny_3mm_2deg"])[1]


def test_registered_motion_shifts_the_second_grasp(source_rgb: PointCloud) -> None:
    """End to end: register, then the planned second grasp follows the object."""
    X_true = MOTIONS["flip_180deg"]
    target = observe_box(X_true @ X_WO0, seed=6)
    X_WG2 = make_pose(rot_z(0.3) @ rot_x(math.pi / 2), C0 + np.array([-0.05, 0.0, 0.02]))
    X_new, moved = shift_grasp_if_moved(X_WG2, register(source_rgb, target).X_motion)
    assert moved
    dt, da = motion_magnitude(X_new @ np.linalg.inv(X_true @ X_WG2), X_new[:3, 3])
    assert dt < POS_TOL_M and da < ANGLE_TOL_RAD


def test_timing_per_registration(source_rgb: PointCloud) -> None:
    """Target: < 300 ms per registration of ~5k points (printed; asserted loosely on shared CPUs)."""
    target = observe_box(MOTIONS["2cm_25deg"] @ X_WO0, seed=7)
    register(source_rgb, target)  # warm up (open3d import, caches)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        register(source_rgb, target)
        times.append(time.perf_counter() - t0)
    print(f"register, 5k+5k points, defaults: median {1e3 * np.median(times):.0f} ms")
    assert np.median(times) < 1.5

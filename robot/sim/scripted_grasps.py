"""The scripted capture's grasps: top-down, at a rim, and from the side.

The scripted capture (:mod:`robot.sim.scripted_capture`) is a fixture: it knows the object's
mesh and the pose it rests at, so its grasps are computed from the mesh (posed in W) rather
than perceived. Each grasp function has the :data:`robot.sim.scripted_capture.GraspFn`
signature ``(asset, X_WO, cfg, max_opening_m, finger_length_m) -> X_WG`` and a ``kind``
attribute; it raises :class:`robot.errors.GraspError` when the object cannot be held that way.

Frames: W world (z up), G gripper (x the approach, from the palm face toward the fingertips;
y the closing axis; z across the pads), O object. Units: metres, radians.

- :func:`top_grasp`: approach straight down, closing across the narrower horizontal side. Its
  display turns the object about the vertical: the camera sees the sides, and into an opening
  at the top only as deep as its 32° look-down reaches (a mug's cavity: ~35 mm of 89).
- :func:`rim_grasp`: approach straight down, the fingers straddling the wall at the rim (bowls).
- :func:`side_grasp`: a horizontal approach at mid-height; its display turns the object about
  a horizontal axis, so the camera looks straight into an opening at the top (and at the bottom).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from robot.errors import GraspError
from robot.transforms import make_pose

F64 = NDArray[np.float64]

RIM_AZIMUTHS_RAD: tuple[float, ...] = (np.pi, 0.0, np.pi / 2, -np.pi / 2)
"""Rim grasp directions tried in turn (from the object's axis, about W's z): the robot's side first."""

_D = float(np.sqrt(0.5))

SIDE_APPROACHES_W: tuple[tuple[float, float, float], ...] = ((_D, -_D, 0.0), (_D, _D, 0.0))
"""Horizontal approach directions (W) a side grasp may take: diagonally away from the robot's base,
from its right, then from its left. Straight along +x the wrist centre would come within 0.33 m of
the shoulder at the stage's height, closer than the elbow's 120° limit allows (0.41 m); along ±y
the wrist and forearm, at the pads' height, lie over a bin's 0.12 m wall beside the stage (IK
solutions all rejected by the collision check for the mug); along -x the stage is out of reach."""

STAGE_YAWS_DEG: tuple[float, ...] = tuple(45.0 * k for k in range(8))
"""Turns of the object on the stage a side grasp plan may ask the script to place it at."""


def surface_points_W(asset: Any, X_WO: F64, n: int = 20000) -> F64:
    """Points (n + vertices, 3) spread over the object's surface, in W (fixed seed: grasps are deterministic)."""
    pts, _ = trimesh.sample.sample_surface(asset.mesh, n, seed=0)
    p = np.vstack([np.asarray(asset.mesh.vertices), np.asarray(pts)])
    return p @ X_WO[:3, :3].T + X_WO[:3, 3]


def _in_G(X_WG: F64, p_W: F64) -> F64:
    return (p_W - X_WG[:3, 3]) @ X_WG[:3, :3]


def closes_on_material(X_WG: F64, p_W: F64, geometry: Any, opening_m: float | None = None) -> bool:
    """Whether the pads, closing from ``opening_m`` (default fully open) at ``X_WG``, meet any of ``p_W``.

    The pads sweep the box between them (G: x along the fingers, y the closing axis, z across
    the pads); a grasp whose box holds no object point closes on nothing (a bowl's cavity).
    """
    w = geometry.max_opening_m if opening_m is None else float(opening_m)
    q = _in_G(X_WG, p_W)
    inside = (
        (q[:, 0] > 0.0)
        & (q[:, 0] < geometry.finger_length_m)
        & (np.abs(q[:, 1]) < w / 2)
        & (np.abs(q[:, 2]) < geometry.finger_width_m / 2)
    )
    return bool(inside.any())


def fingers_clear(X_WG: F64, p_W: F64, geometry: Any, margin_m: float = 0.002) -> bool:
    """Whether the open fingers and the palm at ``X_WG`` are clear of every object point (the approach)."""
    q = _in_G(X_WG, p_W)
    for lo, hi in geometry.collision_boxes():
        if np.any(np.all((q > lo - margin_m) & (q < hi + margin_m), axis=1)):
            return False
    return True


def top_grasp(asset: Any, X_WO: F64, cfg: Any, max_opening_m: float, finger_length_m: float) -> F64:
    """``X_WG`` of a top-down grasp closing across the object's narrower horizontal side; the
    fingertips reach ``cfg.grasp_depth_m`` below the top (capped by the finger length and 60 % of
    the height)."""
    p_W = transform_vertices(asset, X_WO)
    lo, hi = p_W.min(axis=0), p_W.max(axis=0)
    ext = hi - lo
    close_along_x = ext[0] <= ext[1]
    width = ext[0] if close_along_x else ext[1]
    if width > max_opening_m - 0.01:
        raise GraspError(
            f"{asset.name} is {width * 1e3:.0f} mm across its narrower side; the gripper opens {max_opening_m * 1e3:.0f} mm"
        )
    depth = min(cfg.grasp_depth_m, finger_length_m - 0.01, 0.6 * ext[2])
    y_axis = np.array([1.0, 0.0, 0.0]) if close_along_x else np.array([0.0, 1.0, 0.0])
    x_axis = np.array([0.0, 0.0, -1.0])
    R = np.stack([x_axis, y_axis, np.cross(x_axis, y_axis)], axis=1)
    centre = (lo + hi) / 2
    return make_pose(R, np.array([centre[0], centre[1], hi[2] - depth + finger_length_m]))


def transform_vertices(asset: Any, X_WO: F64) -> F64:
    """The mesh's vertices in W."""
    v = np.asarray(asset.mesh.vertices, dtype=np.float64)
    return v @ X_WO[:3, :3].T + X_WO[:3, 3]


def rim_grasp(
    asset: Any,
    X_WO: F64,
    geometry: Any,
    depth_m: float = 0.02,
    azimuth_rad: float = 0.0,
    band_m: float | None = None,
    gap_m: float = 0.004,
) -> F64:
    """``X_WG`` of a top-down grasp whose fingers straddle the object's wall at its rim.

    The rim is found from the mesh (posed by ``X_WO``): along the horizontal direction
    ``azimuth_rad`` (about W's z, from W's x) from the object's vertical axis (its bounding-box
    centre), the outermost wall within the pads' band below the top, i.e. the object points
    there within half a pad width of that direction, outermost cluster (radial gaps over
    ``gap_m`` split it). The grasp centre sits on the wall's mid-radius, the closing axis is
    radial and the fingertips reach ``depth_m`` below the top (capped by the finger length and
    60 % of the height): just enough to hold the wall. Raises :class:`robot.errors.GraspError`
    when there is no wall there, it is thicker than the stroke allows, or the open fingers
    would hit the object on the way down.
    """
    p_W = surface_points_W(asset, X_WO)
    lo, hi = p_W.min(axis=0), p_W.max(axis=0)
    depth = min(depth_m, geometry.finger_length_m - 0.01, 0.6 * float(hi[2] - lo[2]))
    band = depth if band_m is None else band_m
    c = (lo + hi) / 2
    u = np.array([np.cos(azimuth_rad), np.sin(azimuth_rad), 0.0])
    v = np.array([-u[1], u[0], 0.0])
    d = p_W - c
    s, t = d @ u, d @ v
    sel = (p_W[:, 2] > hi[2] - band) & (np.abs(t) < geometry.finger_width_m / 2) & (s > 0)
    if not sel.any():
        raise GraspError(f"{asset.name} has no rim at azimuth {np.degrees(azimuth_rad):.0f}°")
    r = np.sort(s[sel])[::-1]
    breaks = np.flatnonzero(-np.diff(r) > gap_m)
    r_out, r_in = float(r[0]), float(r[breaks[0]] if len(breaks) else r[-1])
    if r_out - r_in > geometry.max_opening_m - 0.02:
        raise GraspError(
            f"{asset.name}'s wall is {(r_out - r_in) * 1e3:.0f} mm thick at its rim; the gripper opens "
            f"{geometry.max_opening_m * 1e3:.0f} mm"
        )
    y_axis = u
    x_axis = np.array([0.0, 0.0, -1.0])
    R = np.stack([x_axis, y_axis, np.cross(x_axis, y_axis)], axis=1)
    centre = c + 0.5 * (r_in + r_out) * u
    X_WG = make_pose(R, np.array([centre[0], centre[1], hi[2] - depth + geometry.finger_length_m]))
    if not fingers_clear(X_WG, p_W, geometry):
        raise GraspError(
            f"the open fingers would hit {asset.name} at its rim (azimuth {np.degrees(azimuth_rad):.0f}°)"
        )
    return X_WG


def side_grasp(
    asset: Any,
    X_WO: F64,
    geometry: Any,
    approach_W: tuple[float, float, float] | F64 = (1.0, 0.0, 0.0),
    clearance_m: float = 0.006,
    support_clearance_m: float = 0.006,
    top_margin_m: float = 0.003,
) -> F64:
    """``X_WG`` of a grasp approaching horizontally along ``approach_W``, the pads level.

    The pads' band ends ``top_margin_m`` below the object's top (the arm behind a horizontal
    approach lies at the pads' height and must clear the bins' 0.12 m walls beside the stage: at a
    mug's mid-height its wrist hit them), raised if need be until the palm (``palm_width_m``
    across) stays ``support_clearance_m`` above the object's lowest point (the stage top). The
    palm face stops ``clearance_m`` before the object's nearest point in that band; the pads
    close (horizontally, across the approach) on what the fingers reach there, centred on it.
    Raises :class:`robot.errors.GraspError` when that is wider than the stroke allows, the
    fingers would close on nothing, or the open gripper would hit the object on the way in.
    """
    a = np.asarray(approach_W, dtype=np.float64).copy()
    a[2] = 0.0
    n = float(np.linalg.norm(a))
    if n < 1e-9:
        raise GraspError("a side grasp needs a horizontal approach direction")
    a /= n
    z = np.array([0.0, 0.0, 1.0])
    b = np.cross(z, a)  # closing axis; G's z = a x b = +z of W
    p_W = surface_points_W(asset, X_WO)
    lo, hi = p_W.min(axis=0), p_W.max(axis=0)
    h = max(
        float(hi[2]) - geometry.finger_width_m / 2 - top_margin_m,
        float(lo[2]) + geometry.palm_width_m / 2 + support_clearance_m,
    )
    band = np.abs(p_W[:, 2] - h) < geometry.finger_width_m / 2
    if h > hi[2] - 0.005 or not band.any():
        raise GraspError(
            f"{asset.name} is too low for a side grasp with a {geometry.palm_width_m * 1e3:.0f} mm palm"
        )
    s, t = p_W @ a, p_W @ b
    s_palm = float(s[band].min()) - clearance_m
    reach = band & (s < s_palm + geometry.finger_length_m - 0.005)
    t_lo, t_hi = float(t[reach].min()), float(t[reach].max())
    if t_hi - t_lo > geometry.max_opening_m - 0.01:
        raise GraspError(
            f"{asset.name} is {(t_hi - t_lo) * 1e3:.0f} mm across where a side grasp along "
            f"{np.round(a, 2).tolist()} holds it; the gripper opens {geometry.max_opening_m * 1e3:.0f} mm"
        )
    c0 = 0.5 * (lo + hi)
    p = c0 - (c0 @ a) * a - (c0 @ b) * b + s_palm * a + 0.5 * (t_lo + t_hi) * b
    p[2] = h
    X_WG = make_pose(np.stack([a, b, z], axis=1), p)
    if not fingers_clear(X_WG, p_W, geometry, margin_m=0.001):
        raise GraspError(
            f"the open gripper would hit {asset.name} on a side approach along {np.round(a, 2).tolist()}"
        )
    return X_WG


def open_top_depth_m(asset: Any, X_WO: F64, grid: int = 48) -> float:
    """Depth (m) of the deepest depression in the object's top seen straight down: the height map
    of first hits of a ``grid`` x ``grid`` raster of rays cast down over the footprint, less the
    same map with its pits filled from the border (morphological reconstruction by erosion). A
    mug's cavity gives ~0.09, a bowl's ~0.04-0.05, a can's recessed lid a few mm, a closed top or a
    bottle's shoulders below its neck (not enclosed) 0."""
    from skimage.morphology import reconstruction

    p_W = transform_vertices(asset, X_WO)
    lo, hi = p_W.min(axis=0), p_W.max(axis=0)
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], grid), np.linspace(lo[1], hi[1], grid), indexing="ij")
    origins = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, hi[2] + 0.01)], axis=1)
    mesh = trimesh.Trimesh(p_W, np.asarray(asset.mesh.faces), process=False)
    down = np.tile([0.0, 0.0, -1.0], (len(origins), 1))
    loc, ray, _ = mesh.ray.intersects_location(origins, down, multiple_hits=False)
    height = np.full(len(origins), float(lo[2]))
    height[ray] = loc[:, 2]
    hm = np.pad(height.reshape(grid, grid), 1, constant_values=float(lo[2]))
    seed = np.full_like(hm, float(hi[2]))
    seed[0, :], seed[-1, :], seed[:, 0], seed[:, -1] = hm[0, :], hm[-1, :], hm[:, 0], hm[:, -1]
    filled = reconstruction(seed, hm, method="erosion")
    return float(np.max(filled - hm))


def opening_hidden_from_top_display(asset: Any, X_WO: F64, look_down_rad: float) -> bool:
    """Whether an opening at the object's top is deeper than a top grasp's display shows: the camera
    looking down at ``look_down_rad`` sees into an opening about ``tan(look_down) x width`` deep
    (width: the footprint's narrower side), so a mug (89 mm deep, 80 mm wide: 50 mm seen at 32°)
    needs a side grasp, a bowl (45 of 160 mm) or a can's recessed lid does not."""
    p_W = transform_vertices(asset, X_WO)
    width = float(np.min(p_W.max(axis=0)[:2] - p_W.min(axis=0)[:2]))
    return open_top_depth_m(asset, X_WO) > np.tan(look_down_rad) * width


def _side(approach: tuple[float, float, float]) -> Any:
    def grasp(asset: Any, X_WO: F64, cfg: Any, max_opening_m: float, finger_length_m: float) -> F64:
        return side_grasp(asset, X_WO, cfg.cell.scene.gripper, approach)

    grasp.kind = "side"  # type: ignore[attr-defined]  # ScriptedCapture.grasp_kind
    return grasp


def side_grasp_plans(asset: Any, X_WO: F64, geometry: Any) -> list[tuple[str, float, Any]]:
    """(name, stage yaw deg, grasp function) of the side grasps the object's mesh allows over
    :data:`STAGE_YAWS_DEG` x :data:`SIDE_APPROACHES_W`, the palm's face nearest the object's
    centroid first: ``X_WO`` is the upright pose at
    yaw 0, each yaw turns the object about its vertical through its origin (the stage centre)
    before :func:`side_grasp` is tried (the mug's handle must not lie in the pads' reach)."""
    found: list[tuple[float, str, float, Any]] = []
    for yaw in STAGE_YAWS_DEG:
        t = np.deg2rad(yaw)
        X = X_WO.copy()
        X[:3, :3] = (
            np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])
            @ X_WO[:3, :3]
        )
        for a in SIDE_APPROACHES_W:
            try:
                X_WG = side_grasp(asset, X, geometry, a)
            except GraspError:
                continue
            reach = float((surface_points_W(asset, X).mean(axis=0) - X_WG[:3, 3]) @ X_WG[:3, 0])
            found.append((reach, f"side_{'right' if a[1] < 0 else 'left'}@{yaw:.0f}", yaw, _side(a)))
    # the palm nearest the object's centroid first: the pads then hold it across its middle (a
    # grasp from the mug's handle side would hold the body by a chord beyond the handle)
    return [(name, yaw, fn) for _, name, yaw, fn in sorted(found, key=lambda f: f[0])]


def scripted_grasp_plans(rim_depth_m: float = 0.02) -> list[tuple[str, Any]]:
    """(kind, grasp function) to try in order: the top grasp unless it would close on nothing, then
    rim grasps in :data:`RIM_AZIMUTHS_RAD` (side grasps: :func:`side_grasp_plans`)."""

    def top(asset: Any, X_WO: F64, cfg: Any, max_opening_m: float, finger_length_m: float) -> F64:
        X_WG = top_grasp(asset, X_WO, cfg, max_opening_m, finger_length_m)
        if not closes_on_material(X_WG, surface_points_W(asset, X_WO), cfg.cell.scene.gripper):
            raise GraspError(f"the top grasp of {asset.name} would close on nothing")
        return X_WG

    top.kind = "top"  # type: ignore[attr-defined]

    def rim(azimuth: float) -> Any:
        def grasp(asset: Any, X_WO: F64, cfg: Any, max_opening_m: float, finger_length_m: float) -> F64:
            return rim_grasp(asset, X_WO, cfg.cell.scene.gripper, rim_depth_m, azimuth)

        grasp.kind = "rim"  # type: ignore[attr-defined]  # ScriptedCapture.grasp_kind
        return grasp

    return [("top", top), *[(f"rim_{np.degrees(a):.0f}", rim(a)) for a in RIM_AZIMUTHS_RAD]]

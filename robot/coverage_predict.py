"""Regrasp prediction for the confidence map (thesis 4.3.3, Algorithm 2, eq. 4.17-4.19)
and the gripper occlusion models it shares with the map update (the image mask lives in
:mod:`robot.gripper_mask` and is re-exported here).

For a candidate grasp ``X_MG`` (the grasp in the map frame M, i.e. on the object as it
was when the map was made) the object is displayed by turning the wrist about the
gripper's approach axis +x_G. The display model gives the gripper pose ``X_WG(theta)``
for a wrist angle theta; Algorithm 2 samples N of them and puts the camera in the map
frame for each: the object (= map) is at ``X_WM = X_WG(theta) @ inv(X_MG)``, so

    X_MC(theta) = X_MG @ inv(X_WG(theta)) @ X_WC        (Alg. 2 lines 2-3)

and the camera pose in the gripper frame, ``X_GC(theta) = inv(X_WG(theta)) @ X_WC``, is
the same for every candidate.

Each view then applies Algorithm 1's logic voxel by voxel instead of pixel by pixel
(only voxels not yet seen can change eq. 4.17, so only they are tested): a voxel gains
``max(-n . d, 0)`` from a view when

- it faces the camera and projects into the image;
- it is not in the candidate's closing region (the thesis' occlusion model: those
  points are assumed hidden by the fingers for the whole display);
- the ray from the camera to the voxel first hits the map's splats within the hit
  radius of the voxel (self-occlusion, the same ray-cast scene and hit-radius test
  as Alg. 1);
- the segment from the camera to it does not pass through the palm or a finger box
  (fingers placed at the opening the candidate would close to).

The predicted confidences are ``min(c + sum_views w, 1)`` and the change of eq. 4.17
gives the costs 4.18 and 4.19.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from robot.errors import InvalidInputError
from robot.gripper import WSG50, GripperGeometry
from robot.gripper_mask import gripper_mask_from_geometry, project_box_polygon
from robot.transforms import invert

if TYPE_CHECKING:
    from robot.coverage import ConfidenceMap

__all__ = [
    "DisplayModel",
    "GraspPrediction",
    "display_cameras_M",
    "gripper_mask_from_geometry",
    "invert_batch",
    "predict_gain",
    "project_box_polygon",
]

Mat4 = NDArray[np.float64]
F64 = NDArray[np.float64]

_MAX_ENTRIES_PER_CHUNK = 50_000
"""(candidate, voxel) pairs evaluated at once: keeps the working arrays a few MB (cache-sized)."""


_SWEEP_RAD = math.radians(165.0)
"""Half-range of the cell's display sweep (0 -> +165 -> -165 -> 0 degrees)."""

# ----------------------------------------------------------------------------- display model


@dataclass(frozen=True, eq=False)
class DisplayModel:
    """Where the display turn holds the gripper in front of the scanning camera.

    Default pose model: at wrist angle theta the gripper's approach axis +x_G points
    along ``approach_W``, its closing axis +y_G is ``closing_W`` rotated by theta about
    the approach axis, and the grasp centre (:meth:`GripperGeometry.grasp_center_G`,
    where the object sits) is held at ``display_point_W``:
    ``X_WG(theta) = X_WG(0) @ Rot_x(theta)``. Pass ``pose_fn`` to use a planned display
    trajectory instead (theta -> X_WG, 4x4).
    """

    X_WC: Mat4
    """Scanning camera pose in the world (OpenCV frame), 4x4."""
    K: F64
    """Scanning camera intrinsics, 3x3 (px)."""
    image_size: tuple[int, int]
    """Image (height, width) in pixels."""
    display_point_W: F64
    """Where the grasp centre is held during the display (m, W), (3,)."""
    approach_W: F64
    """Gripper +x (approach, along the fingers) in W during the display, unit (3,)."""
    closing_W: F64
    """Gripper +y (closing axis) in W at theta = 0; made orthogonal to approach_W."""
    theta_range_rad: tuple[float, float] = (-_SWEEP_RAD, _SWEEP_RAD)
    """Wrist angles covered by the display sweep (rad); the cell's sweep is 0 -> +165 -> -165 -> 0 deg."""
    geometry: GripperGeometry = WSG50
    """Gripper whose palm and fingers occlude the object."""
    pose_fn: Callable[[float], Mat4] | None = None
    """Optional theta -> X_WG model replacing the default pose model."""

    @classmethod
    def in_front_of_camera(
        cls,
        X_WC: ArrayLike,
        K: ArrayLike,
        image_size: tuple[int, int] = (480, 640),
        distance_m: float = 0.45,
        approach_W: ArrayLike | None = None,
        up_W: ArrayLike = (0.0, 0.0, 1.0),
        geometry: GripperGeometry = WSG50,
        theta_range_rad: tuple[float, float] = (-_SWEEP_RAD, _SWEEP_RAD),
    ) -> DisplayModel:
        """Display point on the optical axis ``distance_m`` in front of the camera, approach
        axis horizontal and across the view (default: the camera's +x made horizontal) so
        that the wrist turn shows the faces around that axis; closing axis up at theta = 0."""
        X = np.asarray(X_WC, dtype=np.float64)
        z_C = X[:3, 2]
        up = np.asarray(up_W, dtype=np.float64)
        if approach_W is None:
            a = np.cross(z_C, up)
            a = a / np.linalg.norm(a) if np.linalg.norm(a) > 1e-9 else X[:3, 0]
        else:
            a = np.asarray(approach_W, dtype=np.float64)
        return cls(
            X_WC=X,
            K=np.asarray(K, dtype=np.float64),
            image_size=(int(image_size[0]), int(image_size[1])),
            display_point_W=X[:3, 3] + distance_m * z_C,
            approach_W=a / np.linalg.norm(a),
            closing_W=up,
            geometry=geometry,
            theta_range_rad=theta_range_rad,
        )

    @classmethod
    def with_approach(
        cls,
        X_WC: ArrayLike,
        K: ArrayLike,
        image_size: tuple[int, int],
        display_point_W: ArrayLike,
        approach_W: ArrayLike,
        geometry: GripperGeometry = WSG50,
    ) -> DisplayModel:
        """The display of a grasp shown with approach ``approach_W`` at ``display_point_W``: the
        closing axis at theta = 0 is horizontal (``up x approach``, with up = W's z, or W's x when
        the approach is near vertical)."""
        a = np.asarray(approach_W, dtype=np.float64)
        a = a / np.linalg.norm(a)
        up = np.array([1.0, 0.0, 0.0]) if abs(a[2]) > 0.5 else np.array([0.0, 0.0, 1.0])
        closing = np.cross(up, a)
        return cls(
            np.asarray(X_WC, dtype=np.float64),
            np.asarray(K, dtype=np.float64),
            (int(image_size[0]), int(image_size[1])),
            np.asarray(display_point_W, dtype=np.float64),
            a,
            closing / np.linalg.norm(closing),
            geometry=geometry,
        )

    def thetas(self, n: int) -> F64:
        """n wrist angles spread evenly over the sweep, ends included (rad)."""
        lo, hi = self.theta_range_rad
        return np.linspace(lo, hi, n) if n > 1 else np.array([0.5 * (lo + hi)])

    def X_WG(self, theta_rad: float) -> Mat4:
        """Gripper pose in the world at wrist angle ``theta_rad``."""
        if self.pose_fn is not None:
            return np.asarray(self.pose_fn(float(theta_rad)), dtype=np.float64)
        x = np.asarray(self.approach_W, dtype=np.float64)
        x = x / np.linalg.norm(x)
        y = np.asarray(self.closing_W, dtype=np.float64) - np.dot(self.closing_W, x) * x
        if np.linalg.norm(y) < 1e-9:
            y = np.cross(x, [1.0, 0.0, 0.0]) if abs(x[0]) < 0.9 else np.cross(x, [0.0, 1.0, 0.0])
        y = y / np.linalg.norm(y)
        R0 = np.stack([x, y, np.cross(x, y)], axis=1)
        c, s = np.cos(theta_rad), np.sin(theta_rad)
        R = R0 @ np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
        X = np.eye(4)
        X[:3, :3] = R
        X[:3, 3] = np.asarray(self.display_point_W, dtype=np.float64) - R @ self.geometry.grasp_center_G()
        return X

    def gripper_poses(self, n: int) -> NDArray[np.float64]:
        """(n, 4, 4) gripper poses X_WG at :meth:`thetas` (Alg. 2 line 1, GetYawDisplayTrajectory)."""
        return np.stack([self.X_WG(t) for t in self.thetas(n)])


def display_cameras_M(candidates_X_MG: ArrayLike, display: DisplayModel, n_views: int) -> NDArray[np.float64]:
    """Algorithm 2: camera poses in the map frame, (n, n_views, 4, 4),
    ``X_MC[i, k] = X_MG[i] @ inv(X_WG(theta_k)) @ X_WC``."""
    X_MG = np.asarray(candidates_X_MG, dtype=np.float64).reshape(-1, 4, 4)
    X_GC = np.stack([invert(X) @ display.X_WC for X in display.gripper_poses(n_views)])
    return np.einsum("nij,vjk->nvik", X_MG, X_GC)


# ----------------------------------------------------------------------------- prediction


@dataclass(frozen=True, eq=False)
class GraspPrediction:
    """Predicted outcome of displaying each candidate grasp (arrays are (n,))."""

    observed_now: float
    """Eq. 4.17 observed fraction of the map now."""
    predicted_observed: F64
    """Eq. 4.17 observed fraction after the candidate's predicted display."""
    delta_observed: F64
    """Delta percent_observed (as a fraction) of eq. 4.18, >= 0."""
    confidence_improvement_cost: F64
    """Eq. 4.18: -w_conf_improve * delta_observed."""
    individual_cost: F64
    """The caller's individual grasp costs (0 when none were given)."""
    additional_cost: F64
    """Eq. 4.19: w_individual * individual_cost + confidence_improvement_cost (lower is better)."""
    openings_m: F64
    """Finger opening assumed for each candidate (m)."""
    n_voxels_evaluated: int = 0
    """Unseen voxels actually tested per candidate (all of them, or the subset)."""
    predicted_confidence: F64 | None = None
    """(n, N) predicted confidences of all voxels, when asked for."""

    @property
    def best_index(self) -> int:
        """Index of the candidate with the lowest additional cost (eq. 4.19)."""
        return int(np.argmin(self.additional_cost))


def predict_gain(
    cmap: ConfidenceMap,
    candidates_X_MG: ArrayLike,
    display: DisplayModel,
    individual_costs: ArrayLike | None = None,
    openings_m: ArrayLike | None = None,
    return_confidences: bool = False,
) -> GraspPrediction:
    """Predict the gain of displaying each candidate grasp (Alg. 2 + Alg. 1 logic, eq. 4.17-4.19).

    ``candidates_X_MG`` (n, 4, 4) are grasp poses in the map frame M (m). Each is shown
    through ``config.n_predict_views`` wrist angles of ``display`` (see module doc for the
    visibility model). ``individual_costs`` (n,) are the grasp planner's individual grasp
    costs (eq. 4.9, lower is better). ``openings_m`` (n,) default to the width of the map
    between the fingers (twice the largest |y_G| in the closing region plus a voxel,
    at most the stroke). The map is not modified.

    Only voxels not yet seen are evaluated (at most ``config.predict_max_voxels`` of
    them, a fixed random subset whose count is scaled up), view after view; unless
    ``return_confidences`` is set (then all unseen voxels are evaluated), a voxel
    predicted above the threshold is not tested in later views (it cannot change
    eq. 4.17 any more).
    """
    cfg = cmap.config
    X_MG = np.asarray(candidates_X_MG, dtype=np.float64).reshape(-1, 4, 4)
    n = len(X_MG)
    indiv = (
        np.zeros(n)
        if individual_costs is None
        else np.asarray(individual_costs, dtype=np.float64).reshape(-1)
    )
    if len(indiv) != n:
        raise InvalidInputError(f"{n} candidates but {len(indiv)} individual costs")
    geom = display.geometry
    s = cfg.voxel_size_m
    tau = cfg.seen_threshold
    now = cmap.observed_fraction()
    unseen = np.flatnonzero(cmap.unseen_mask())
    n_unseen = len(unseen)
    cap = cfg.predict_max_voxels
    if cap is not None and not return_confidences and n_unseen > cap:
        # fixed subset (same for every candidate, so their ranking is not noise)
        unseen = np.sort(np.random.default_rng(0).choice(unseen, size=int(cap), replace=False))
    Nu = len(unseen)
    scale = n_unseen / max(Nu, 1)

    X_GC = np.stack([invert(X) @ display.X_WC for X in display.gripper_poses(int(cfg.n_predict_views))])
    K = np.asarray(display.K, dtype=np.float64)
    H, W = display.image_size
    lo_cl, hi_cl = geom.closing_region
    p_M = cmap.positions_M
    nU_M = cmap.normals_M[unseen]
    pU_V = cmap.positions_V[unseen]
    confU = cmap.confidence[unseen]

    newly = np.zeros(n)
    openings = np.zeros(n)
    pred_conf = np.repeat(cmap.confidence[None, :], n, axis=0) if return_confidences else None
    chunk = max(1, _MAX_ENTRIES_PER_CHUNK // max(Nu, cmap.n_voxels // 4, 1))
    for c0 in range(0, n, chunk):
        sl = slice(c0, min(n, c0 + chunk))
        X_GM = invert_batch(X_MG[sl])
        R_GM, t_GM = X_GM[:, :3, :3], X_GM[:, :3, 3]
        q_all = np.einsum("cij,nj->cin", R_GM, p_M) + t_GM[:, :, None]  # (m, 3, N) voxels in G
        inclose = _in_box(q_all, lo_cl, hi_cl)  # (m, N)
        if openings_m is None:
            ymax = np.where(inclose, np.abs(q_all[:, 1]), -np.inf).max(axis=1)
            op = np.where(np.isfinite(ymax), np.minimum(2 * ymax + s, geom.max_opening_m), geom.max_opening_m)
        else:
            op = np.broadcast_to(np.asarray(openings_m, dtype=np.float64).reshape(-1), (n,))[sl].copy()
        openings[sl] = op
        if Nu == 0:
            continue
        # Flat list of the (candidate, unseen voxel) pairs still worth testing; the closing
        # region is occluded for the whole display (thesis), so its voxels never enter.
        ci_a, ui_a = np.nonzero(~inclose[:, unseen])
        qa = q_all[ci_a, :, unseen[ui_a]]  # (E, 3) voxels in G
        na = np.einsum("eij,ej->ei", R_GM[ci_a], nU_M[ui_a])  # (E, 3) normals in G
        qx, qy, qz = qa[:, 0].copy(), qa[:, 1].copy(), qa[:, 2].copy()
        nx, ny, nz = na[:, 0].copy(), na[:, 1].copy(), na[:, 2].copy()
        ca, ga = confU[ui_a], np.zeros(len(ci_a))
        X_VG = np.einsum("ij,cjk->cik", cmap.X_VM, X_MG[sl])
        done = np.zeros(len(X_GM))  # pairs already predicted above the threshold, per candidate
        for X in X_GC:  # Alg. 2: one camera pose per view, the same in G for every candidate
            c, R_CG = X[:3, 3], X[:3, :3].T
            dx, dy, dz = qx - c[0], qy - c[1], qz - c[2]
            dist = np.sqrt(dx * dx + dy * dy + dz * dz)
            cosw = -(nx * dx + ny * dy + nz * dz) / np.maximum(dist, 1e-12)
            xc = R_CG[0, 0] * dx + R_CG[0, 1] * dy + R_CG[0, 2] * dz
            yc = R_CG[1, 0] * dx + R_CG[1, 1] * dy + R_CG[1, 2] * dz
            zc = R_CG[2, 0] * dx + R_CG[2, 1] * dy + R_CG[2, 2] * dz
            zs = np.where(zc > 1e-6, zc, 1.0)
            u = (K[0, 0] * xc + K[0, 1] * yc) / zs + K[0, 2]
            v = K[1, 1] * yc / zs + K[1, 2]
            ok = (cosw > 0) & (zc > 1e-6) & (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)
            e = np.flatnonzero(ok)
            if len(e) == 0:
                continue
            # Occlusion by the palm and the fingers: segment camera -> voxel against the boxes in G.
            e = e[~_segment_hits_gripper(c, qa[e], op[ci_a[e]], geom, 0.5 * s)]
            # Self-occlusion: ray cast in V from the camera to the voxel, hit within r (Alg. 1 test).
            o = (np.einsum("cij,j->ci", X_VG[:, :3, :3], c) + X_VG[:, :3, 3])[ci_a[e]]
            tgt = pU_V[ui_a[e]]
            d = tgt - o
            d /= np.sqrt(np.einsum("ei,ei->e", d, d))[:, None]
            t = cmap.raycaster.cast(o, d).astype(np.float64)
            miss = ~np.isfinite(t)
            off = o + np.where(miss, 0.0, t)[:, None] * d - tgt
            e = e[miss | (np.einsum("ei,ei->e", off, off) <= cfg.hit_radius**2)]
            ga[e] += np.minimum(cosw[e] * cfg.predict_frames_per_view, 1.0)
            if pred_conf is None:  # a pair predicted seen cannot change eq. 4.17 any more: drop it
                keep = ca + ga <= tau
                if keep.mean() < 0.9:
                    done += np.bincount(ci_a[~keep], minlength=len(done))
                    ci_a, ui_a, qa, ca, ga = ci_a[keep], ui_a[keep], qa[keep], ca[keep], ga[keep]
                    qx, qy, qz, nx, ny, nz = qx[keep], qy[keep], qz[keep], nx[keep], ny[keep], nz[keep]
        pred = np.minimum(ca + ga, 1.0)
        newly[sl] = done + np.bincount(ci_a[pred > tau], minlength=len(done))
        if pred_conf is not None:
            block = pred_conf[sl]  # a view
            block[ci_a, unseen[ui_a]] = pred

    delta = newly * scale / cmap.n_voxels
    cost_418 = -cfg.w_conf_improve * delta
    return GraspPrediction(
        observed_now=now,
        predicted_observed=now + delta,
        delta_observed=delta,
        confidence_improvement_cost=cost_418,
        individual_cost=indiv,
        additional_cost=cfg.w_individual * indiv + cost_418,
        openings_m=openings,
        n_voxels_evaluated=Nu,
        predicted_confidence=pred_conf,
    )


def invert_batch(X_AB: F64) -> F64:
    """Inverse of each rigid transform in a (n, 4, 4) stack."""
    R = X_AB[:, :3, :3]
    out = np.zeros_like(X_AB)
    out[:, :3, :3] = np.transpose(R, (0, 2, 1))
    out[:, :3, 3] = -np.einsum("nji,nj->ni", R, X_AB[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def _in_box(q: F64, lo: F64, hi: F64) -> NDArray[np.bool_]:
    """Points (..., 3, N) component-wise inside [lo, hi] -> (..., N)."""
    return np.asarray(
        (q[:, 0] >= lo[0])
        & (q[:, 0] <= hi[0])
        & (q[:, 1] >= lo[1])
        & (q[:, 1] <= hi[1])
        & (q[:, 2] >= lo[2])
        & (q[:, 2] <= hi[2])
    )


def _segment_hits_gripper(
    a: F64, b: F64, openings_m: F64, geom: GripperGeometry, end_margin_m: float
) -> NDArray[np.bool_]:
    """Slab test in G: does the segment from ``a`` (3,) to each ``b`` (E, 3) cross the palm or a
    finger box (fingers at ``openings_m`` (E,)) before ``end_margin_m`` short of b?"""
    E = len(b)
    hit = np.zeros(E, dtype=bool)
    if E == 0:
        return hit
    d = b - a
    L = np.sqrt(np.einsum("ei,ei->e", d, d))
    t_end = 1.0 - end_margin_m / np.maximum(L, 1e-9)
    d = np.where(np.abs(d) < 1e-12, 1e-12, d)
    inv = 1.0 / d
    half = openings_m / 2
    t = geom.finger_thickness_m
    x0, x1, zf = 0.0, geom.finger_length_m, geom.finger_width_m / 2
    plo, phi = geom.palm_box()
    boxes = [
        (plo[0], phi[0], plo[1], phi[1], plo[2], phi[2]),
        (x0, x1, -half - t, -half, -zf, zf),
        (x0, x1, half, half + t, -zf, zf),
    ]
    for bx0, bx1, by0, by1, bz0, bz1 in boxes:
        tx0, tx1 = (bx0 - a[0]) * inv[:, 0], (bx1 - a[0]) * inv[:, 0]
        ty0, ty1 = (by0 - a[1]) * inv[:, 1], (by1 - a[1]) * inv[:, 1]
        tz0, tz1 = (bz0 - a[2]) * inv[:, 2], (bz1 - a[2]) * inv[:, 2]
        tmin = np.maximum(np.maximum(np.minimum(tx0, tx1), np.minimum(ty0, ty1)), np.minimum(tz0, tz1))
        tmax = np.minimum(np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1)), np.maximum(tz0, tz1))
        hit |= (tmin <= tmax) & (tmax > 0.0) & (tmin < t_end)
    return hit

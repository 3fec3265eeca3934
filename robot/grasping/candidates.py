"""Grasp candidate sampling (thesis 4.1.1, after ten Pas et al., with the thesis' extra grid axes).

1. Origins: the points of the cloud voxel-downsampled at ``GraspConfig.origin_voxel_m`` (or N of
   them sampled at random).
2. Darboux frame at each origin p: x = -n (the palm faces away from the outward normal), y and
   z span the tangent plane (:func:`darboux_frames`).
3. Grid: rotations about x, y, z and translations along y, z, all expanded into one (M, 4, 4)
   array of poses X_WG (:func:`grid_transforms`, :func:`expand_grid`).
4. Back-off along -x until just before contact, vectorised over candidates and points in chunks
   (:func:`evaluate_poses`); keep poses whose closing region holds a point.

Back-off rule: the gripper approaches along +x from far behind, so every cloud point whose
(y, z) lies in the footprint of a gripper box must end up in front of that box's front face
(palm: x > 0; fingers: x > finger length). The back-off d is the smallest shift meeting this
(plus ``contact_clearance_m``); after it no point lies inside the palm or finger boxes at full
opening, nor in the corridor the gripper swept to get there, so condition (a) holds by
construction and condition (b) (closing region non-empty) is what rejects candidates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from robot.grasping.config import GraspConfig
from robot.grasping.costs import ClosingStats
from robot.gripper import WSG50, GripperGeometry
from robot.pointcloud import PointCloud, principal_axes, voxel_downsample
from robot.transforms import invert, make_pose, rot_x, rot_y, rot_z, transform_points

FloatArray = NDArray[np.float64]


@dataclass
class CandidateSet:
    """M collision-free grasp candidates on one object cloud (all arrays indexed by candidate)."""

    X_WG: FloatArray
    """(M, 4, 4) backed-off gripper poses in W."""
    origins_W: FloatArray
    """(M, 3) the cloud point each candidate's Darboux frame was sampled at (m, W)."""
    backoff_m: FloatArray
    """(M,) distance each pose was moved along its -x from the grid pose (m)."""
    stats: ClosingStats
    """Closing-region sums used by the costs."""
    n_generated: int
    """Grid poses evaluated before rejection."""

    def __len__(self) -> int:
        return len(self.X_WG)

    @property
    def x_axes(self) -> FloatArray:
        """(M, 3) approach axes G_x in W."""
        return self.X_WG[:, :3, 0]

    @property
    def y_axes(self) -> FloatArray:
        """(M, 3) closing axes G_y in W."""
        return self.X_WG[:, :3, 1]

    @property
    def z_axes(self) -> FloatArray:
        """(M, 3) pad axes G_z in W."""
        return self.X_WG[:, :3, 2]

    def subset(self, index: ArrayLike) -> CandidateSet:
        """Candidates selected by a mask or index array."""
        i = np.asarray(index)
        return CandidateSet(
            self.X_WG[i], self.origins_W[i], self.backoff_m[i], self.stats.subset(i), self.n_generated
        )


def darboux_frames(
    points: ArrayLike,
    normals: ArrayLike,
    z_hint: ArrayLike | None = None,
    z_fallback: ArrayLike | None = None,
) -> FloatArray:
    """(N, 4, 4) frames at (N, 3) points with x = -normal (palm facing the surface).

    z is ``z_hint`` (default world z) projected on the tangent plane, or ``z_fallback`` where the
    hint is within ~18° of the normal (default: a world axis away from the hint); y = z cross x.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    x = -n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    hint = np.array([0.0, 0.0, 1.0]) if z_hint is None else np.asarray(z_hint, dtype=np.float64)
    hint = hint / np.linalg.norm(hint)
    if z_fallback is None:
        alt = np.array([1.0, 0.0, 0.0]) if abs(hint[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    else:
        alt = np.asarray(z_fallback, dtype=np.float64) / np.linalg.norm(z_fallback)
    h = np.where((np.abs(x @ hint) > 0.95)[:, None], alt, hint)
    z = h - np.einsum("ij,ij->i", h, x)[:, None] * x
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    y = np.cross(z, x)
    X = np.tile(np.eye(4), (len(p), 1, 1))
    X[:, :3, 0], X[:, :3, 1], X[:, :3, 2], X[:, :3, 3] = x, y, z, p
    return X


def grid_transforms(cfg: GraspConfig) -> FloatArray:
    """(K, 4, 4) local offsets X_DG = Rx(a) Ry(b) Rz(c) T(0, y, z): rotate about the origin point,
    then translate along the rotated y and z. K is the product of the five grid sizes."""
    out = []
    for a in cfg.x_rotations_rad:
        for b in cfg.y_rotations_rad:
            for c in cfg.z_rotations_rad:
                R = rot_x(a) @ rot_y(b) @ rot_z(c)
                for dy in cfg.y_offsets_m:
                    for dz in cfg.z_offsets_m:
                        out.append(make_pose(R, R @ np.array([0.0, dy, dz])))
    return np.array(out)


def expand_grid(frames: FloatArray, grid: FloatArray) -> FloatArray:
    """All (N * K, 4, 4) poses frames[i] @ grid[k], origin-major."""
    return (frames[:, None] @ grid[None]).reshape(-1, 4, 4)


def select_origins(cloud: PointCloud, cfg: GraspConfig) -> PointCloud:
    """Candidate origins (4.1.1 step 1): the cloud on a ``cfg.origin_voxel_m`` voxel grid, each
    snapped to its nearest real point (keeping that point's normal); optionally N sampled."""
    vox = voxel_downsample(PointCloud(cloud.points), cfg.origin_voxel_m)
    _, idx = cKDTree(cloud.points).query(vox.points)
    idx = np.unique(idx)
    if cfg.num_origins is not None and cfg.num_origins < len(idx):
        idx = np.sort(np.random.default_rng(cfg.seed).choice(idx, cfg.num_origins, replace=False))
    return cloud.select(idx)


def _gripper_numbers(g: GripperGeometry) -> tuple[float, ...]:
    (_, phi), (_, (flo, fhi)) = g.palm_box(), g.finger_boxes()
    _, chi = g.closing_region
    return tuple(float(v) for v in (phi[1], phi[2], fhi[0], flo[1], fhi[1], fhi[2], chi[1], chi[2]))


def evaluate_poses(
    X_WG: ArrayLike,
    points: ArrayLike,
    normals: ArrayLike,
    *,
    gripper: GripperGeometry = WSG50,
    tau_normals: float = 0.9,
    clearance_m: float = 0.001,
    obstacles: ArrayLike | None = None,
    chunk_elements: int = 1 << 16,
    backoff: bool = True,
) -> tuple[FloatArray, FloatArray, ClosingStats]:
    """Back off M poses along their -x and gather closing-region sums over the object cloud.

    ``points``/``normals`` (P, 3) are the object (W, m / unit); ``obstacles`` (Q, 3) only push the
    gripper back. Returns (backed-off poses (M, 4, 4), back-off distances (M,) m, stats). A pose
    with no point in its footprint keeps back-off 0 and an empty closing region. The back-off may
    be negative (the pose moves forward to just before contact). ``backoff=False`` gives the
    stats of the poses as they are.
    """
    X = np.asarray(X_WG, dtype=np.float64).reshape(-1, 4, 4)
    obj = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    allp = (
        obj if obstacles is None else np.vstack([obj, np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)])
    )
    centre = obj.mean(axis=0)
    P, M = len(obj), len(X)
    # Homogeneous points so one GEMM gives q = R^T (p - t) per axis: (chunk, 4) @ (4, P).
    # Layout (chunk, P): reductions run along the contiguous axis. Masks are combined with
    # arithmetic, not np.where / nonzero, which are branchy and slow on random masks.
    ptsT = np.vstack([(allp - centre).T, np.ones((1, len(allp)))]).astype(np.float32)
    nrmT = nrm.T.astype(np.float32)
    palm_y, palm_z, L, f_in, f_out, f_z, c_y, c_z = _gripper_numbers(gripper)
    same_pad = c_z == f_z  # closing region z extent = pad width: reuse the pad mask
    eps = 1e-6  # float32 slack: a point on a box face counts as touching it (conservative)
    palm_y, palm_z, f_in, f_out, f_z = palm_y + eps, palm_z + eps, f_in - eps, f_out + eps, f_z + eps
    fingers_in_palm = f_out <= palm_y and f_z <= palm_z
    A = np.empty((M, 3, 4))
    A[:, :, :3] = np.transpose(X[:, :3, :3], (0, 2, 1))
    A[:, :, 3] = -np.einsum("mij,mi->mj", X[:, :3, :3], X[:, :3, 3] - centre)
    A32 = np.ascontiguousarray(np.transpose(A, (1, 0, 2)), dtype=np.float32)  # (3, M, 4)
    Y32 = np.ascontiguousarray(X[:, :3, 1], dtype=np.float32)
    big = np.float32(16.0)  # > any |x| of a centred cloud; keeps float32 resolution ~1 um
    back = np.zeros(M)
    n_cl, n_good = np.zeros(M, np.int64), np.zeros(M, np.int64)
    s2, se = np.zeros(M), np.zeros(M)
    step = max(8, chunk_elements // max(len(allp), 1))
    for s in range(0, M, step):
        e = min(M, s + step)
        nqx = -A32[0, s:e] @ ptsT  # -x of every point in each G, (chunk, P + Q)
        qy = np.abs(A32[1, s:e] @ ptsT)
        qz = np.abs(A32[2, s:e] @ ptsT)
        foot = qy <= palm_y
        foot &= qz <= palm_z
        pad = qz <= f_z
        fing = qy >= f_in
        fing &= qy <= f_out
        fing &= pad
        if not fingers_in_palm:
            foot |= fing
        # Back-off each point needs: past the palm face (x > 0) or past the fingertips (x > L).
        # Masked maxima without np.where: (v + big) * mask is 0 off the mask, v + big > 0 on it.
        shifted = nqx + big
        d_palm = np.multiply(shifted, foot).max(axis=1)
        d_fing = np.multiply(shifted, fing).max(axis=1)
        d = np.maximum(d_palm, d_fing + np.float32(L)) - big + np.float32(clearance_m)
        d[d < -big / 2] = 0.0
        if not backoff:
            d[:] = 0.0
        closing = (pad[:, :P] if same_pad else qz[:, :P] <= c_z + eps) & (qy[:, :P] <= c_y + eps)
        closing &= nqx[:, :P] >= (d - L)[:, None]
        if not backoff:  # after a back-off every footprint point already has x >= clearance
            closing &= nqx[:, :P] <= 0.0
        cf = closing.astype(np.float32)
        ny2 = np.square(Y32[s:e] @ nrmT)
        back[s:e] = d
        n_cl[s:e] = closing.view(np.uint8).sum(axis=1, dtype=np.int32)
        s2[s:e] = np.einsum("mp,mp->m", ny2, cf)
        se[s:e] = np.einsum("mp,mp->m", np.exp(ny2), cf)
        good = ny2 > np.float32(tau_normals**2)
        good &= closing
        n_good[s:e] = good.view(np.uint8).sum(axis=1, dtype=np.int32)
    Xb = X.copy()
    Xb[:, :3, 3] -= back[:, None] * X[:, :3, 0]
    return Xb, back, ClosingStats(P, n_cl, s2, se, n_good)


def generate_candidates(
    cloud: PointCloud,
    cfg: GraspConfig | None = None,
    gripper: GripperGeometry = WSG50,
    *,
    obstacles: ArrayLike | None = None,
    z_hint: ArrayLike | None = None,
    origins: PointCloud | None = None,
) -> CandidateSet:
    """Candidates on an object cloud with outward normals (4.1.1 steps 1-5).

    ``origins`` overrides :func:`select_origins`; ``z_hint`` steers the Darboux z (default: the
    cloud's first principal axis, so the x-rotation grid holds closings along the object's axes;
    bin picking passes the flat cluster's axis); ``obstacles`` (Q, 3) are extra collision points.
    """
    cfg = cfg or GraspConfig()
    if cloud.normals is None:
        raise ValueError("generate_candidates needs a cloud with normals")
    org = origins if origins is not None else select_origins(cloud, cfg)
    assert org.normals is not None
    if z_hint is None:  # tangent axes seeded along the object's principal axes (box faces align)
        _, axes, _ = principal_axes(cloud.points)
        frames = darboux_frames(org.points, org.normals, axes[0], axes[1])
    else:
        frames = darboux_frames(org.points, org.normals, z_hint)
    grid = grid_transforms(cfg)
    X = expand_grid(frames, grid)
    Xb, back, stats = evaluate_poses(
        X,
        cloud.points,
        cloud.normals,
        gripper=gripper,
        tau_normals=cfg.tau_normals,
        clearance_m=cfg.contact_clearance_m,
        obstacles=obstacles,
        chunk_elements=cfg.chunk_elements,
    )
    keep = np.nonzero(stats.n_closing >= max(cfg.min_closing_points, 1))[0]
    origin_pts = np.repeat(org.points, len(grid), axis=0)
    return CandidateSet(Xb[keep], origin_pts[keep], back[keep], stats.subset(keep), len(X))


def points_in_box(
    X_WG: ArrayLike, points: ArrayLike, box: tuple[FloatArray, FloatArray]
) -> NDArray[np.bool_]:
    """(P,) mask of W points inside a (lower, upper) box given in G."""
    q = transform_points(invert(np.asarray(X_WG, dtype=np.float64)), points)
    return np.all((q >= box[0]) & (q <= box[1]), axis=1)


def closing_region_mask(
    X_WG: ArrayLike, points: ArrayLike, gripper: GripperGeometry = WSG50
) -> NDArray[np.bool_]:
    """(P,) mask of the points in the gripper's closing region at pose X_WG (e.g. occluded points)."""
    return points_in_box(X_WG, points, gripper.closing_region)


def gripper_collides(
    X_WG: ArrayLike, points: ArrayLike, gripper: GripperGeometry = WSG50, opening_m: float | None = None
) -> bool:
    """Whether any point lies inside the palm or a finger box (default: fully open)."""
    return any(points_in_box(X_WG, points, b).any() for b in gripper.collision_boxes(opening_m))

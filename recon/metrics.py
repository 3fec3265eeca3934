"""Reconstruction metrics, as in the thesis' code: align, then Chamfer and F-score.

- Alignment: both meshes centred at their centroids; a global search over the 24
  axis-aligned rotations and the principal-axis rotations, each refined by a short
  point-to-plane ICP; the best (inlier RMSE) is refined by a fine ICP.
- Chamfer (mm): the mean of the two directional mean nearest-neighbour distances
  between ``n_samples`` surface samples of each mesh (1,000,000 by default).
- F-score at 1 mm and 2 mm: harmonic mean of precision (reconstruction samples within
  tau of the reference) and recall (reference samples within tau of the reconstruction).
- Normal consistency: mean |n_a . n_b| over nearest-neighbour pairs, both directions.
- Volume IoU: exact, from manifold3d booleans of the aligned closed meshes.

When the reconstruction marks which faces come from observed surface, the same scores
restricted to it (``seen_*``) tell accuracy where the object was seen apart from the
closing of unseen space. Meshes in metres; distances reported in millimetres.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

F64 = NDArray[np.float64]


@dataclass
class MetricsConfig:
    """Settings of :func:`evaluate`."""

    n_samples: int = 1_000_000
    """Surface samples per mesh for Chamfer and F-score."""
    thresholds_mm: tuple[float, ...] = (1.0, 2.0)
    """F-score thresholds (mm)."""
    align: bool = True
    """Register the reconstruction to the reference first (else compare as given)."""
    seed: int = 0
    """Sampling seed."""


REFINED_CANDIDATES = 3
"""Coarse alignment candidates (best first) that :func:`align` refines to the end."""
FINAL_ICP_M = 0.0015
"""Correspondence distance (m) of :func:`align`'s last ICP stage."""


def _sample(mesh: trimesh.Trimesh, n: int, seed: int) -> tuple[F64, F64, NDArray[np.int64]]:
    pts, fidx = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts), np.asarray(mesh.face_normals)[fidx], np.asarray(fidx)


def _icp(src: F64, dst: F64, dst_n: F64, X0: F64, dist: float, iters: int) -> tuple[F64, float]:
    import open3d as o3d

    reg = o3d.pipelines.registration
    a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst))
    b.normals = o3d.utility.Vector3dVector(dst_n)
    r = reg.registration_icp(
        a,
        b,
        dist,
        X0,
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(max_iteration=iters),
    )
    return np.asarray(r.transformation), float(r.inlier_rmse) + (1.0 - float(r.fitness)) * dist


def _candidate_rotations(src: F64, dst: F64) -> list[F64]:
    rots = [r for r in Rotation.create_group("O").as_matrix()]
    _, _, Vs = np.linalg.svd(src - src.mean(0), full_matrices=False)
    _, _, Vd = np.linalg.svd(dst - dst.mean(0), full_matrices=False)
    for signs in itertools.product((1.0, -1.0), repeat=3):
        R = Vd.T @ np.diag(signs) @ Vs
        if np.linalg.det(R) > 0:
            rots.append(R)
    return rots


def align(recon: trimesh.Trimesh, reference: trimesh.Trimesh, seed: int = 0) -> F64:
    """``X_RefRec``: the rigid transform that puts ``recon`` onto ``reference`` (global + ICP)."""
    src, _, _ = _sample(recon, 4000, seed)
    dst, dst_n, _ = _sample(reference, 20000, seed + 1)
    cs, cd = src.mean(0), dst.mean(0)
    size = float(np.linalg.norm(reference.extents))
    coarse = []
    for R in _candidate_rotations(src, dst):
        X0 = np.eye(4)
        X0[:3, :3] = R
        X0[:3, 3] = cd - R @ cs
        coarse.append(_icp(src, dst, dst_n, X0, 0.05 * size, 15))
    coarse.sort(key=lambda c: c[1])
    # the best few coarse candidates are refined down to FINAL_ICP_M and the best fit at that
    # distance wins: stopped at 3 mm, the YCB soup can's alignment stayed in a local minimum
    # 0.1 mm off in Chamfer and 0.11 in F1@1 (0.735 against 0.845), depending on which frame
    # the reconstruction came in
    fine, _, _ = _sample(recon, 30000, seed + 2)
    best, best_X = np.inf, coarse[0][0]
    for X, _ in coarse[:REFINED_CANDIDATES]:
        X, _ = _icp(fine, dst, dst_n, X, 0.01 * size, 50)
        for d in (0.003, FINAL_ICP_M):
            X, score = _icp(fine, dst, dst_n, X, d, 50)
        if score < best:
            best, best_X = score, X
    return best_X


def volume_iou(a: trimesh.Trimesh, b: trimesh.Trimesh) -> float | None:
    """Volume of the intersection over the union of two closed meshes (None if not manifold)."""
    import manifold3d

    def man(m: trimesh.Trimesh) -> Any:
        m = trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.faces), process=True)  # merge UV seams
        return manifold3d.Manifold(
            manifold3d.Mesh(
                vert_properties=np.asarray(m.vertices, np.float32), tri_verts=np.asarray(m.faces, np.uint32)
            )
        )

    try:
        A, B = man(a), man(b)
        if A.status() != manifold3d.Error.NoError or B.status() != manifold3d.Error.NoError:
            return None
        inter = (A ^ B).volume()
        return float(inter / max(A.volume() + B.volume() - inter, 1e-18))
    except Exception:
        return None


def _scores(dr: F64, rn: F64, dg: F64, gn: F64, nr: F64, ng: F64, thr: tuple[float, ...]) -> dict[str, float]:
    out = {"chamfer_mm": float((dr.mean() + dg.mean()) / 2 * 1e3)}
    for t in thr:
        p, r = float((dr < t * 1e-3).mean()), float((dg < t * 1e-3).mean())
        out[f"fscore_{t:g}mm"] = 2 * p * r / max(p + r, 1e-12)
        out[f"precision_{t:g}mm"], out[f"recall_{t:g}mm"] = p, r
    out["normal_consistency"] = float((np.abs((rn * nr).sum(1)).mean() + np.abs((gn * ng).sum(1)).mean()) / 2)
    return out


def evaluate(
    recon: trimesh.Trimesh,
    reference: trimesh.Trimesh,
    config: MetricsConfig | None = None,
    face_observed: NDArray[np.bool_] | None = None,
) -> dict[str, Any]:
    """Align ``recon`` to ``reference`` and score it (see the module docstring)."""
    c = config or MetricsConfig()
    X = align(recon, reference, c.seed) if c.align else np.eye(4)
    rec = recon.copy()
    rec.apply_transform(X)
    pr, nr, fr = _sample(rec, c.n_samples, c.seed + 3)
    pg, ng, _ = _sample(reference, c.n_samples, c.seed + 4)
    dr, ir = cKDTree(pg).query(pr, workers=-1)
    dg, ig = cKDTree(pr).query(pg, workers=-1)
    out: dict[str, Any] = _scores(dr, nr, dg, ng, ng[ir], nr[ig], c.thresholds_mm)
    out["volume_iou"] = volume_iou(rec, reference)
    out["X_ref_recon"] = X.tolist()
    if face_observed is not None:
        obs = np.asarray(face_observed, bool)[fr]
        keep_g = obs[ig]  # reference samples whose nearest reconstruction sample is observed
        if obs.any() and keep_g.any():
            seen = _scores(
                dr[obs], nr[obs], dg[keep_g], ng[keep_g], ng[ir[obs]], nr[ig[keep_g]], c.thresholds_mm
            )
            out.update({f"seen_{k}": v for k, v in seen.items()})
            out["seen_area_fraction"] = float(obs.mean())
    return out

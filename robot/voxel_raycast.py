"""Ray casting on the voxel confidence map (thesis Algorithm 1, "RaycastOnVoxelMap").

The pieces :meth:`robot.coverage.ConfidenceMap.update` (and the prediction in
:mod:`robot.coverage_predict`) are made of, all in the voxel-grid frame ``V`` of the map
(module doc of :mod:`robot.coverage`):

- :class:`SplatRaycaster`: an Open3D RaycastingScene over one square splat per voxel
  (through its position, normal to its normal, slightly larger than a voxel so
  neighbours overlap), built once per map;
- :class:`PixelRaySampler`: which pixel rays a frame casts (Alg. 1 line 3: the image
  box of the map, a strided pixel grid whose phase cycles from frame to frame, the
  map's silhouette and the gripper mask);
- :class:`VoxelNeighbourIndex`: grid cell -> voxel table giving the voxels within the
  hit radius of each hit point and their Alg. 1 weights ``max(-n . d, 0)``.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from robot.errors import InvalidInputError

if TYPE_CHECKING:
    from robot.coverage import CoverageConfig

F64 = NDArray[np.float64]
Mat4 = NDArray[np.float64]


def unit_vectors(v: F64, axis: int = -1) -> F64:
    """``v`` normalised along ``axis`` (vectors shorter than 1e-12 are left as they are)."""
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return np.asarray(v / np.where(n > 1e-12, n, 1.0), dtype=np.float64)


def pixel_rays_C(
    K: F64, image_size: tuple[int, int], stride: int, offset: tuple[int, int]
) -> tuple[NDArray[np.int64], NDArray[np.int64], F64]:
    """Strided pixel centres (u = column, v = row; integer coordinates are pixel centres)
    and unit ray directions in C, shape (len(v), len(u), 3)."""
    H, W = image_size
    us = np.arange(offset[0], W, stride, dtype=np.int64)
    vs = np.arange(offset[1], H, stride, dtype=np.int64)
    x = (us - K[0, 2]) / K[0, 0]
    y = (vs - K[1, 2]) / K[1, 1]
    d = np.empty((len(vs), len(us), 3))
    d[..., 0] = x[None, :] - (K[0, 1] / K[0, 0]) * y[:, None]  # skew, usually 0
    d[..., 1] = y[:, None]
    d[..., 2] = 1.0
    return us, vs, unit_vectors(d)


@functools.lru_cache(maxsize=32)
def _phase_order(stride: int) -> NDArray[np.int64]:
    """A fixed scrambled order of the stride^2 sub-pixel phases (consecutive frames far apart)."""
    return np.random.default_rng(stride).permutation(stride * stride)


def splat_mesh(
    positions_V: F64, normals_V: F64, half_m: float
) -> tuple[NDArray[np.float32], NDArray[np.uint32]]:
    """Two triangles per voxel: a square of half-size ``half_m`` through the voxel's
    position, perpendicular to its normal (frame V, m)."""
    n = normals_V
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t1 = unit_vectors(np.cross(n, a))
    t2 = np.cross(n, t1)
    corners = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * half_m
    v = (
        positions_V[:, None, :]
        + corners[None, :, 0:1] * t1[:, None, :]
        + corners[None, :, 1:2] * t2[:, None, :]
    )
    base = np.arange(len(n), dtype=np.uint32)[:, None] * 4
    tris = np.concatenate([base + np.array([0, 1, 2], np.uint32), base + np.array([0, 2, 3], np.uint32)])
    return v.reshape(-1, 3).astype(np.float32), tris.astype(np.uint32)


class SplatRaycaster:
    """Open3D RaycastingScene over the voxel splats (frame V)."""

    def __init__(self, positions_V: F64, normals_V: F64, half_m: float) -> None:
        import open3d as o3d

        self._o3d = o3d
        self._verts, self._tris = splat_mesh(positions_V, normals_V, half_m)  # kept alive
        self.n_triangles = len(self._tris)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor.from_numpy(self._verts), o3d.core.Tensor.from_numpy(self._tris)
        )

    def cast(self, origins_V: F64, dirs_V: F64) -> NDArray[np.float32]:
        """Distance along each unit ray to the first splat (inf on a miss)."""
        n = len(dirs_V)
        if n == 0:
            return np.zeros(0, dtype=np.float32)
        rays = np.empty((n, 6), dtype=np.float32)
        rays[:, :3] = origins_V
        rays[:, 3:] = dirs_V
        out = self.scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays))
        return np.asarray(out["t_hit"].numpy())


class PixelRaySampler:
    """The pixel rays one map casts frame after frame (Alg. 1 line 3).

    Keeps the number of frames sampled so far (the sub-pixel phase of the strided grid
    cycles with it) and a cache of the ray grids per intrinsics, image size, stride and
    phase.
    """

    def __init__(self) -> None:
        self._ray_cache: dict[tuple[Any, ...], tuple[Any, Any, F64]] = {}
        self.n_frames = 0

    def sample(
        self,
        positions_V: F64,
        X_VC: Mat4,
        K: F64,
        image_size: tuple[int, int],
        cfg: CoverageConfig,
        gripper_mask: NDArray[Any] | None,
    ) -> tuple[F64, NDArray[np.int64], NDArray[np.int64], int]:
        """Rays of the next frame: ``(d_C (n, 3) unit directions in C, pixel u (n,), pixel v (n,), stride)``.

        Rays go through every ``stride``-th pixel inside the image box of the map's voxels
        ``positions_V`` seen from the camera ``X_VC``, near the map's silhouette, and not
        set in ``gripper_mask`` (H, W, nonzero = gripper). The stride is
        ``cfg.pixel_stride``, or picked from the map's distance (``ray_spacing_voxels``).
        """
        H, W = image_size
        R_VC, c_V = X_VC[:3, :3], X_VC[:3, 3]

        # Region of interest: the image box of the map's bounding box (other rays miss).
        s = cfg.voxel_size_m
        half = cfg.splat_half_size_voxels * s
        lo_V, hi_V = positions_V.min(axis=0) - half, positions_V.max(axis=0) + half
        sel = (np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1
        corners_C = (np.where(sel == 1, hi_V, lo_V) - c_V) @ R_VC  # rows: R_CV @ (p - c)
        z = corners_C[:, 2]
        stride = cfg.pixel_stride
        if stride is None:
            zfar = float(max(z.max(), 1e-3))
            stride = max(1, int(cfg.ray_spacing_voxels * s * min(K[0, 0], K[1, 1]) / zfar))
        stride = int(stride)
        if cfg.cycle_stride_phase and stride > 1:
            perm = _phase_order(stride)
            phase = int(perm[self.n_frames % len(perm)])
            offset = (phase % stride, phase // stride)
        else:
            offset = (stride // 2, stride // 2)
        self.n_frames += 1
        key = (K.tobytes(), H, W, stride, offset)
        if key not in self._ray_cache:
            if len(self._ray_cache) > 64:
                self._ray_cache.clear()
            self._ray_cache[key] = pixel_rays_C(K, (H, W), stride, offset)
        us, vs, dirs_C = self._ray_cache[key]
        if np.all(z > 1e-3):
            uvw = corners_C @ K.T
            uv = uvw[:, :2] / uvw[:, 2:3]
            u0, u1 = np.searchsorted(us, [uv[:, 0].min() - 1, uv[:, 0].max() + 1])
            v0, v1 = np.searchsorted(vs, [uv[:, 1].min() - 1, uv[:, 1].max() + 1])
        elif np.all(z <= 1e-3):
            u0 = u1 = v0 = v1 = 0
        else:
            u0, u1, v0, v1 = 0, len(us), 0, len(vs)
        d_C = dirs_C[v0:v1, u0:u1].reshape(-1, 3)
        pix_u = np.broadcast_to(us[None, u0:u1], (v1 - v0, u1 - u0)).reshape(-1)
        pix_v = np.broadcast_to(vs[v0:v1, None], (v1 - v0, u1 - u0)).reshape(-1)
        # Keep only rays near the map's silhouette: mark each voxel's strided pixel and grow
        # the marks by the image size of a splat (+1 for rounding).
        z_near = float(((positions_V - c_V) @ R_VC[:, 2]).min())
        rad = int(np.ceil(1.5 * half * max(K[0, 0], K[1, 1]) / (max(z_near, 1e-3) * stride))) + 1
        if np.all(z > 1e-3) and len(d_C) and rad <= 64:
            uvw = ((positions_V - c_V) @ R_VC) @ K.T
            iu = np.rint((uvw[:, 0] / uvw[:, 2] - us[u0]) / stride).astype(np.int64)
            iv = np.rint((uvw[:, 1] / uvw[:, 2] - vs[v0]) / stride).astype(np.int64)
            occ = np.zeros((v1 - v0, u1 - u0), dtype=bool)
            inside = (iu >= 0) & (iu < u1 - u0) & (iv >= 0) & (iv < v1 - v0)
            occ[iv[inside], iu[inside]] = True
            occ = ndimage.binary_dilation(occ, structure=np.ones((2 * rad + 1, 2 * rad + 1), bool))
            keep = occ.reshape(-1)
            d_C, pix_u, pix_v = d_C[keep], pix_u[keep], pix_v[keep]
        if gripper_mask is not None and len(d_C):
            free = np.asarray(gripper_mask)[pix_v, pix_u] == 0
            d_C, pix_u, pix_v = d_C[free], pix_u[free], pix_v[free]
        return d_C, pix_u, pix_v, stride


class VoxelNeighbourIndex:
    """Index from grid cell to voxel id for the Alg. 1 hit-radius search.

    A dense table over the map's grid (padded by the hit radius), or sorted keys when the
    grid has more than ``max_dense_cells`` cells. Neighbours within the hit radius r come
    from the ``(2 ceil(r / voxel) + 1)^3`` cells around a hit (27 for r = one voxel).
    """

    def __init__(
        self,
        ijk: NDArray[np.int64],
        positions_V: F64,
        normals_V: F64,
        voxel_size_m: float,
        hit_radius_m: float,
        max_dense_cells: int,
    ) -> None:
        s = self._s = voxel_size_m
        self._r = hit_radius_m
        m = self._m = int(np.ceil(self._r / s))
        self._lo = ijk.min(axis=0) - m - 1
        self._dims = ijk.max(axis=0) - self._lo + m + 2
        self._strides = np.array([self._dims[1] * self._dims[2], self._dims[2], 1], dtype=np.int64)
        lin = (ijk - self._lo) @ self._strides
        if len(np.unique(lin)) != len(lin):
            raise InvalidInputError("two voxels of the map lie in the same grid cell")
        self.dense: NDArray[np.int32] | None = None
        """Dense cell -> voxel id table (-1: empty), None when the index uses sorted keys."""
        if int(np.prod(self._dims)) <= max_dense_cells:
            self.dense = np.full(int(np.prod(self._dims)), -1, dtype=np.int32)
            self.dense[lin] = np.arange(len(lin), dtype=np.int32)
        order = np.argsort(lin)
        self._sorted_lin, self._sorted_id = lin[order], order.astype(np.int64)
        self._pos_T = np.ascontiguousarray(positions_V.T / s)
        self._nrm_T = np.ascontiguousarray(normals_V.T)
        g = np.arange(-m, m + 1)
        off = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
        self._off_lin = off @ self._strides  # neighbour cells that can hold a voxel within r

    def lookup_lin(self, lin: NDArray[np.int64]) -> NDArray[np.signedinteger[Any]]:
        """Voxel id at each linear cell index, -1 where the cell is empty."""
        if self.dense is not None:
            return self.dense[lin]
        pos = np.clip(np.searchsorted(self._sorted_lin, lin), 0, len(self._sorted_lin) - 1)
        return np.where(self._sorted_lin[pos] == lin, self._sorted_id[pos], -1)

    def hit_weights(self, p_V: F64, d_V: F64) -> tuple[NDArray[np.int64], F64]:
        """Alg. 1 lines 10-15 for all hits at once: (voxel id, weight > 0) pairs for every
        voxel within the hit radius of a hit point ``p_V`` (n, 3) seen along ``d_V`` (n, 3)."""
        s = self._s
        f = p_V / s  # voxel units
        cell = np.clip(np.floor(f).astype(np.int64) - self._lo, self._m, self._dims - 1 - self._m)
        lin = (cell @ self._strides)[:, None] + self._off_lin[None, :]  # (n, 27) candidate cells
        ids = self.lookup_lin(lin).ravel()
        flat = np.flatnonzero(ids >= 0)
        vid, hit_idx = ids[flat], flat // lin.shape[1]
        P, Nv = self._pos_T, self._nrm_T  # (3, N) contiguous rows: fast 1-D gathers
        dx = P[0][vid] - f[hit_idx, 0]
        dy = P[1][vid] - f[hit_idx, 1]
        dz = P[2][vid] - f[hit_idx, 2]
        near = np.flatnonzero(dx * dx + dy * dy + dz * dz <= (self._r / s) ** 2)
        vid, hit_idx = vid[near], hit_idx[near]
        w = -(Nv[0][vid] * d_V[hit_idx, 0] + Nv[1][vid] * d_V[hit_idx, 1] + Nv[2][vid] * d_V[hit_idx, 2])
        keep = w > 0
        return vid[keep], w[keep]

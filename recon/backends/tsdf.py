"""Dense TSDF fusion with free-space carving, in the object frame O, on the CPU.

Every frame updates a dense voxel grid in O, vectorised over voxels: voxel centres are
moved into the camera with the tracked ``X_CO``, projected through ``K`` and compared
with the frame's depth.

- Object pixels fuse a truncated signed distance ``clip((d - z) / trunc, -1, 1)`` (and colour
  within the truncation band), gripper pixels are skipped.
- Free space is carved: a voxel in front of any valid depth (beyond the truncation) is
  empty, and so is a voxel seen through a pixel with no return that is not near the
  object mask; voxels inside the gripper's own volume are empty too.
- Voxels never observed (under the palm, the barely visible bottom) count as inside, so
  the zero level set is closed: observed surface where the object was seen, the carved
  (visual-hull) boundary elsewhere.

The voxel size follows the object's size: ``longest side / voxels_across`` clipped to
``[min_voxel_m, max_voxel_m]``; a thin-walled object (most of its points have a point seen from
the other side within ``thin_wall_m``: a bowl) is fused finer (``thin_voxel_m``, ``thin_trunc_m``).
The extracted surface is then moved onto the observed points seen from each side
(:mod:`recon.backends.snap`), which takes off the thickening a TSDF gives a thin wall. Units: metres.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from recon.backends import BackendResult, FusionInput, Progress, frame_points_O
from recon.backends.snap import SnapConfig, observed_points, snap_mesh, thin_wall_fraction
from robot.errors import InvalidInputError

F64 = NDArray[np.float64]


@dataclass
class TSDFConfig:
    """Settings of :class:`TSDFBackend`."""

    voxel_size_m: float | None = None
    """Voxel edge (m); None picks it from the object's size."""
    voxels_across: int = 110
    """With ``voxel_size_m`` None: voxels along the object's longest side."""
    min_voxel_m: float = 0.001
    """Smallest automatic voxel (m)."""
    max_voxel_m: float = 0.004
    """Largest automatic voxel (m)."""
    trunc_voxels: float = 4.0
    """Truncation distance in voxels."""
    min_trunc_m: float = 0.004
    """Smallest truncation distance (m); should exceed a few depth-noise sigmas."""
    margin_m: float = 0.0015
    """Grid margin (m) around the observed points. The grid's faces close what was never
    seen beyond them (e.g. the bottom is closed flat at the lowest observed points, as the
    thesis fills it from the bottommost points)."""
    max_frames: int = 80
    """Fuse at most this many frames, evenly spaced."""
    carve: bool = True
    """Carve free space and close the unseen space (watertight field)."""
    retire_trunc: float = 3.0
    """A voxel carved this many truncation distances in front of a surface is not visited again."""
    gripper_every: int = 20
    """Carve the gripper's own volume on every this many fused frames (held rigidly, it barely
    moves in O; each test costs a transform of the active grid: 6 was ~20 % of the stage)."""
    carve_no_return: bool = False
    """Also carve along pixels with no depth return away from the object mask (safe where the
    background is out of range; off by default, since drop-outs on the object would carve it)."""
    carve_guard_px: int = 3
    """Pixels with no depth return within this distance of the object mask are not carved."""
    max_voxels: int = 6_000_000
    """Refuse grids larger than this."""
    ray_carve: bool = False
    """Carve the free space along ``FusionInput.free_rays_O`` (the stage observation before the
    pick: it sees into a mug's opening that the palm covers during the display). Off: on the
    mug it opens only the part of the cavity the stage cameras see (F1@1 0.46 -> 0.50, volume
    IoU 0.29 -> 0.31) and the carved boundary inside it costs Chamfer (1.92 -> 2.38 mm)."""
    ray_carve_gap_m: float = 0.003
    """The last stretch (m) of each such ray before its surface point is left uncarved (noise,
    the residual misalignment of the two observations)."""
    ray_chunk: int = 2048
    """Rays carved per vectorised chunk (memory: chunk x steps x 3 floats)."""
    thin_fraction: float = 0.5
    """An object counts as thin-walled when at least this fraction of its observed points has a
    point within ``thin_wall_m`` seen from the other side (:func:`recon.backends.snap.thin_wall_fraction`;
    the YCB bowl 0.70; the L-block 0.33 from its inner corner, the cans 0.14-0.15, the boxes 0.12-0.13,
    the bottle, mug and generated bowl 0.02-0.05); it is then fused at ``thin_voxel_m`` / ``thin_trunc_m``."""
    thin_wall_m: float = 0.002
    """Largest distance (m) between the two sides of a thin wall."""
    thin_max_dot: float = -0.3
    """Two points are seen from opposite sides when their view directions' cosine is below this."""
    thin_voxel_m: float = 0.001
    """Largest voxel (m) of a thin-walled object (YCB bowl, 0.9 mm wall, Chamfer 1.03 -> 0.93 mm
    from the 1.44 mm its size gives, both with the snap)."""
    thin_trunc_m: float = 0.0025
    """Truncation (m) of a thin-walled object (the default 4 voxels, at least 4 mm, thickens the
    wall by millimetres; with the snap the rest of the thickening is taken off)."""
    thin_dilate_voxels: int = 1
    """A thin-walled object's inside is grown by this many voxels before marching cubes (a
    grey-scale erosion of the field over the 6-neighbour cross, iterated). Its wall (0.9 mm on the
    YCB bowl) is about a voxel thick, and where noise leaves no voxel inside, marching cubes opens
    a tunnel through it: the bowl's surface had genus 615, which made xatlas' charts take 95 s
    (4,900 charts) and both quadric decimations fold through the wall. Grown by one voxel: genus
    42, xatlas 4 s, decimated to 20k faces without crossing, but F1@1 0.817 -> 0.805 and Chamfer
    0.73 -> 0.87 mm (the snap takes most of the thickening off, not all). The 26-neighbour cube:
    genus 6, F1@1 0.78. 0: off."""
    snap: SnapConfig = field(default_factory=SnapConfig)
    """Move the extracted surface onto the observed points seen from each side
    (:mod:`recon.backends.snap`: a thin wall comes out of the TSDF thickened)."""

    def __post_init__(self) -> None:
        if isinstance(self.snap, dict):  # from asdict() (the pipeline creates backends by keyword)
            self.snap = SnapConfig(**self.snap)


def carve_rays(
    points: F64, origins: F64, origin: F64, vox: float, shape: tuple[int, int, int], gap_m: float, chunk: int
) -> NDArray[np.int64]:
    """Flat indices of the grid voxels (centres ``origin + ijk * vox``) that rays from ``origins`` to
    ``points`` cross before their last ``gap_m``: sampled every 0.7 voxel back from each point,
    as far as the grid's diagonal."""
    d = np.asarray(origins, np.float64) - np.asarray(points, np.float64)
    length = np.linalg.norm(d, axis=1)
    keep = length > gap_m
    P, u, length = np.asarray(points)[keep], d[keep] / length[keep, None], length[keep]
    reach = float(np.linalg.norm(np.asarray(shape) * vox))
    s = np.arange(gap_m, reach, 0.7 * vox)
    dims = np.asarray(shape)
    hit = np.zeros(int(np.prod(shape)), bool)
    for a in range(0, len(P), chunk):
        q = P[a : a + chunk, None, :] + u[a : a + chunk, None, :] * s[None, :, None]
        ok = s[None, :] < length[a : a + chunk, None]
        ijk = np.rint((q - origin) / vox).astype(np.int64)
        ok &= np.all((ijk >= 0) & (ijk < dims), axis=2)
        g = ijk[ok]
        hit[np.ravel_multi_index((g[:, 0], g[:, 1], g[:, 2]), shape)] = True
    return np.flatnonzero(hit)


def _largest_cluster(P: F64, cell_m: float) -> F64:
    """Points of the largest 26-connected component of their ``cell_m`` occupancy grid
    (drops stray mask pixels far from the object before the grid bounds are taken)."""
    ijk = np.floor((P - P.min(axis=0)) / cell_m).astype(np.int64)
    occ = np.zeros(tuple(ijk.max(axis=0) + 1), dtype=bool)
    occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    lab, n = ndimage.label(occ, structure=np.ones((3, 3, 3)))
    if n <= 1:
        return P
    sizes = ndimage.sum_labels(occ, lab, index=np.arange(1, n + 1))
    keep = lab[ijk[:, 0], ijk[:, 1], ijk[:, 2]] == int(np.argmax(sizes)) + 1
    return P[keep]


def object_points_O(
    inputs: FusionInput, idx: list[int], who: str, exclude_gripper: bool = False, per_frame: int = 3000
) -> F64:
    """About ``per_frame`` masked object points of each frame in ``idx``, in O (m), the largest
    5 mm-connected cluster of them; ``exclude_gripper`` also drops gripper-mask pixels. No point at
    all is an InvalidInputError (``who`` names the stage)."""
    pts = [p for p in (frame_points_O(inputs, i, per_frame, exclude_gripper)[0] for i in idx) if len(p)]
    if not pts:
        raise InvalidInputError(f"{who}: every object mask is empty (nothing to reconstruct)")
    return _largest_cluster(np.concatenate(pts), 0.005)


class TSDFBackend:
    """The ``tsdf`` backend (see the module docstring)."""

    def __init__(self, config: TSDFConfig) -> None:
        self.config = config

    def _grid(
        self,
        inputs: FusionInput,
        idx: list[int],
        thin: bool = False,
        bounds: tuple[F64, F64] | None = None,
        closed_box: tuple[F64, F64] | None = None,
    ) -> tuple[F64, float, tuple[int, int, int]]:
        c = self.config
        if bounds is None:
            P = object_points_O(inputs, idx, "fusion")
            lo, hi = np.percentile(P, 0.05, axis=0), np.percentile(P, 99.95, axis=0)
        else:
            lo, hi = (np.asarray(b, np.float64) for b in bounds)
        ref_lo, ref_hi = (lo, hi) if closed_box is None else closed_box
        size = float((np.asarray(ref_hi) - np.asarray(ref_lo)).max())
        vox = c.voxel_size_m or float(np.clip(size / c.voxels_across, c.min_voxel_m, c.max_voxel_m))
        if thin:
            vox = min(vox, c.thin_voxel_m)
        if bounds is None:
            lo = lo - c.margin_m
            hi = hi + c.margin_m
        shape = tuple(int(s) for s in np.ceil((hi - lo) / vox).astype(int) + 1)
        if int(np.prod(shape)) > c.max_voxels:
            vox *= (np.prod(shape) / c.max_voxels) ** (1 / 3) * 1.01
            shape = tuple(int(s) for s in np.ceil((hi - lo) / vox).astype(int) + 1)
        return lo, vox, (shape[0], shape[1], shape[2])

    def reconstruct(
        self,
        inputs: FusionInput,
        progress: Progress | None = None,
        *,
        bounds: tuple[F64, F64] | None = None,
        closed_box: tuple[F64, F64] | None = None,
    ) -> BackendResult:
        """Fuse the frames and extract the zero level set by marching cubes (vertices in O).

        ``bounds``: the grid's corners ``(lo, hi)`` in O (default: the masked points' 0.05-99.95
        percentiles plus ``margin_m``). ``closed_box``: unseen space counts as inside only within
        this box (default: everywhere in the grid); the voxel size then follows its size. The
        neural backend fuses its rendered frames with both (:mod:`recon.backends.neural_fusion`)."""
        from skimage.measure import marching_cubes

        c = self.config
        report = progress or (lambda f, s: None)
        t0 = time.perf_counter()
        n = len(inputs.depth_m)
        if n == 0:
            raise InvalidInputError("fusion: no frames")
        idx = sorted(set(np.linspace(0, n - 1, min(n, c.max_frames)).round().astype(int).tolist()))
        thin = thin_wall_fraction(*observed_points(inputs, idx, 1500), c.thin_wall_m, c.thin_max_dot)
        origin, vox, shape = self._grid(inputs, idx, thin >= c.thin_fraction, bounds, closed_box)
        trunc = c.thin_trunc_m if thin >= c.thin_fraction else max(c.trunc_voxels * vox, c.min_trunc_m)
        ii, jj, kk = np.meshgrid(*(np.arange(s, dtype=np.float32) for s in shape), indexing="ij")
        P = (
            np.stack([ii.ravel(), jj.ravel(), kk.ravel()], 1) * np.float32(vox) + origin.astype(np.float32)
        ).astype(np.float32)
        del ii, jj, kk
        N = len(P)
        tsdf = np.zeros(N, np.float32)
        weight = np.zeros(N, np.float32)
        free = np.zeros(N, np.uint16)
        col = np.zeros((N, 3), np.float32)
        colw = np.zeros(N, np.float32)
        K = inputs.K.astype(np.float32)
        H, W = inputs.depth_m[0].shape
        # spread the frame order so early frames carve most of the free space, then retire
        # voxels carved far from any surface: later frames only visit the rest
        order = [idx[j] for j in np.argsort((np.arange(len(idx)) * 0.6180339887) % 1.0)]
        # the voxels still visited (ids and centres, compacted as voxels retire: gathering the
        # centres of the active ids anew every frame was a fifth of the loop)
        active = np.arange(N)
        P_act = P
        for step, i in enumerate(order):
            X = inputs.X_CO[i].astype(np.float32)
            p = P_act @ X[:3, :3].T + X[:3, 3]
            z = p[:, 2]
            ok = z > 1e-3
            zs = np.where(ok, z, np.float32(1.0))
            u = np.rint(p[:, 0] / zs * K[0, 0] + K[0, 2]).astype(np.int32)
            v = np.rint(p[:, 1] / zs * K[1, 1] + K[1, 2]).astype(np.int32)
            ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
            loc = np.flatnonzero(ok)  # positions in the active arrays
            sel = active[loc]
            flat = v[loc] * W + u[loc]
            d = inputs.depth_m[i].reshape(-1)[flat]
            obj_img = inputs.object_masks[i] > 0
            obj = obj_img.reshape(-1)[flat]
            grip = (inputs.gripper_masks[i] > 0).reshape(-1)[flat]
            sdf = d - z[loc]
            upd = obj & ~grip & (d > 0) & (sdf > -trunc)
            su = sel[upd]
            tsdf[su] += np.clip(sdf[upd] / trunc, -1.0, 1.0)
            weight[su] += 1.0
            band = upd & (np.abs(sdf) < trunc)
            sb = sel[band]
            col[sb] += inputs.rgb[i].reshape(-1, 3)[flat[band]]
            colw[sb] += 1.0
            if c.carve:
                guard = (
                    obj
                    if not c.carve_no_return
                    else ndimage.binary_dilation(obj_img, iterations=c.carve_guard_px).reshape(-1)[flat]
                )
                nodepth = (d <= 0) & ~guard & ~grip if c.carve_no_return else np.zeros_like(obj)
                carve = ((d > 0) & (sdf > trunc)) | nodepth
                free[sel[carve]] += 1
                far = loc[((d > 0) & (sdf > c.retire_trunc * trunc)) | nodepth]
                retired = np.zeros(len(active), bool)
                retired[far] = weight[active[far]] == 0
                if inputs.gripper_volumes_O and step % c.gripper_every == 0:
                    ing = np.flatnonzero(inputs.gripper_volumes_O[i](P_act.astype(np.float64)))
                    free[active[ing]] += 1
                    retired[ing] = weight[active[ing]] == 0
                if retired.any():
                    stay = ~retired
                    active, P_act = active[stay], P_act[stay]
            report((step + 1) / len(idx), f"fusing frame {step + 1}/{len(idx)}")
        ray_carved = 0
        if c.carve and c.ray_carve and inputs.free_rays_O is not None and len(inputs.free_rays_O[0]):
            hit = carve_rays(*inputs.free_rays_O, origin, vox, shape, c.ray_carve_gap_m, c.ray_chunk)
            free[hit] += 1
            ray_carved = int((weight[hit] == 0).sum())
        seen = weight > 0
        field = np.ones(N, np.float32)
        field[seen] = tsdf[seen] / weight[seen]
        if c.carve:
            unseen_inside = ~seen & (free == 0)
            if closed_box is not None:
                unseen_inside &= ((closed_box[0] <= P) & (closed_box[1] >= P)).all(1)
            field[unseen_inside] = -1.0
        else:
            field[~seen] = 1.0
        vol = field.reshape(shape)
        observed_vox = seen & (np.abs(field) < 0.999)
        if thin >= c.thin_fraction and c.thin_dilate_voxels > 0:
            cube = ndimage.iterate_structure(ndimage.generate_binary_structure(3, 1), c.thin_dilate_voxels)
            vol = ndimage.minimum_filter(vol, footprint=cube, mode="nearest")
            # the grown surface lies up to that far from the voxels that saw it
            observed_vox = ndimage.binary_dilation(observed_vox.reshape(shape), structure=cube).reshape(-1)
        vol = np.pad(vol, 1, constant_values=1.0)
        if vol.min() >= 0 or vol.max() <= 0:
            raise InvalidInputError("fusion: the fused volume holds no surface (check masks and poses)")
        verts, faces, grad, _ = marching_cubes(vol, level=0.0, spacing=(vox, vox, vox), allow_degenerate=True)
        verts = verts - vox + origin  # undo the padding
        g = np.clip(np.rint((verts - origin) / vox).astype(int), 0, np.array(shape) - 1)
        gi = np.ravel_multi_index((g[:, 0], g[:, 1], g[:, 2]), shape)
        observed = observed_vox[gi]
        snap_counts: dict[str, int] = {}
        if c.snap.enabled and (thin >= c.thin_fraction or not c.snap.thin_only):
            # skimage's normals point down the field's gradient (inward here): outward is -grad
            pts, views = observed_points(inputs, idx, c.snap.per_frame)
            verts, snap_counts = snap_mesh(verts, faces, -grad, observed, pts, views, c.snap)
        colours = np.full((len(verts), 3), 128, np.uint8)
        has = colw[gi] > 0
        colours[has] = np.clip(col[gi[has]] / colw[gi[has], None], 0, 255).astype(np.uint8)
        info = {
            "voxel_size_m": vox,
            "trunc_m": trunc,
            "grid_shape": list(shape),
            "grid_origin_O": origin.tolist(),
            "frames_fused": len(idx),
            "seen_voxels": int(seen.sum()),
            "free_voxels": int((free > 0).sum()),
            "ray_carved_unseen_voxels": ray_carved,
            "snapped_vertices": snap_counts.get("snapped", 0),
            "snap": snap_counts,
            "thin_wall_fraction": thin,
            "wall_s": time.perf_counter() - t0,
        }
        return BackendResult(
            np.asarray(verts, np.float64), np.asarray(faces, np.int64), observed, colours, info
        )

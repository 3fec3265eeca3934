"""Gripper and object masks from what the robot knows, plus prompted masks.

- Gripper masks: the gripper's own geometry (palm, fingers at the measured opening and
  the adapter cylinder between flange and palm) ray-cast at its kinematic pose ``X_WG``
  through ``K`` and ``X_WC``; a pixel is gripper where the observed depth is not in front
  of the rendered gripper (so the finger hidden behind the object is not masked); a drop-out
  there is gripper unless the object mask takes it.
- Object masks (automatic): pixels whose back-projected point lies in the region around
  the grasp (a box in the gripper frame G), outside the gripper geometry grown by a
  margin; small blobs dropped, holes filled, edges optionally refined with GrabCut.
- Prompted masks: :mod:`recon.prompts` (clicks propagated through the tracked poses).

Masks are (H, W) uint8 0/255; depth is float32 metres (0 = invalid); pixels (u, v) = (column, row).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from robot.gripper import WSG50, GripperGeometry
from robot.transforms import invert, transform_points

F64 = NDArray[np.float64]
Mask = NDArray[np.uint8]


@dataclass
class SegmenterConfig:
    """Settings of :class:`Segmenter`."""

    region_lo_G: tuple[float, float, float] = (-0.005, -0.16, -0.16)
    """Lower corner (m, in the gripper frame G) of the region the held object can occupy."""
    region_hi_G: tuple[float, float, float] = (0.32, 0.16, 0.16)
    """Upper corner (m, in G) of that region."""
    gripper_margin_m: float = 0.003
    """Points within this distance (m) of the gripper geometry are not object."""
    gripper_depth_tol_m: float = 0.004
    """A gripper pixel whose observed depth is more than this (m) in front of the rendered gripper is occluded."""
    gripper_dilate_px: int = 0
    """Grow the saved gripper masks by this many pixels (fusion always grows them by ``fusion_dilate_px``)."""
    fill_invalid_px: int = 4
    """Invalid depth pixels take their nearest valid neighbour's depth within this many pixels."""
    attach_m: float = 0.02
    """A blob without a pixel between the fingers is kept when it comes this close (m) to one that has."""
    min_blob_fraction: float = 0.02
    """Object blobs smaller than this fraction of the largest are dropped."""
    grabcut: bool = True
    """Refine object-mask edges with OpenCV GrabCut (needs opencv-python-headless)."""
    grabcut_band_px: int = 3
    """Width (px) of the uncertain band GrabCut may flip on each side of the edge."""
    prompt_edge_m: float = 0.008
    """Depth jump (m) between neighbouring pixels that cuts a prompted region."""
    prompt_match_m: float = 0.004
    """A pixel agrees with the prompted object's points in O when it lies this close (m)."""


def _cylinder_x(radius_m: float, x0: float, x1: float) -> tuple[float, float, float]:
    return (radius_m, x0, x1)


def gripper_parts(
    geometry: GripperGeometry, opening_m: float | None
) -> tuple[list[tuple[F64, F64]], list[tuple[float, float, float]]]:
    """(boxes, cylinders) of the gripper in G: palm and finger boxes (lo, hi) and the adapter
    cylinder along x as (radius, x0, x1), all in metres."""
    cyl = [_cylinder_x(0.035, -geometry.flange_to_G_m, -geometry.palm_depth_m)]
    return geometry.collision_boxes(opening_m), cyl


def render_gripper_depth(
    K: F64,
    X_CG: F64,
    image_size: tuple[int, int],
    geometry: GripperGeometry = WSG50,
    opening_m: float | None = None,
    margin_m: float = 0.0,
) -> NDArray[np.float32]:
    """Depth (m, along the camera z, 0 = no gripper) of the gripper ray-cast at ``X_CG``.

    Every pixel ray is intersected with the palm/finger boxes and the adapter cylinder in
    G (slab test and quadratic), vectorised over pixels; parts grow by ``margin_m``.
    """
    H, W = image_size
    full = np.zeros((H, W), np.float32)
    box = _image_bbox(K, X_CG, geometry, opening_m, margin_m, (H, W))
    if box is None:
        return full
    v0, v1, u0, u1 = box
    v, u = np.mgrid[v0:v1, u0:u1]
    rays_C = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    rays_C = rays_C.reshape(-1, 3)
    X_GC = invert(X_CG)
    o = X_GC[:3, 3]
    d = rays_C @ X_GC[:3, :3].T  # ray directions in G; parameter t equals camera z
    t_best = np.full(len(d), np.inf)
    boxes, cyls = gripper_parts(geometry, opening_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        for lo, hi in boxes:
            t0 = (lo - margin_m - o) * inv
            t1 = (hi + margin_m - o) * inv
            near, far = np.minimum(t0, t1), np.maximum(t0, t1)
            # fmax/fmin skip the NaN of a ray parallel to a slab that starts on it (0 * inf)
            tn = np.fmax(np.fmax(near[:, 0], near[:, 1]), near[:, 2])
            tf = np.fmin(np.fmin(far[:, 0], far[:, 1]), far[:, 2])
            hit = (tn <= tf) & (tf > 0)
            t_best = np.where(hit, np.minimum(t_best, np.maximum(tn, 0)), t_best)
        for r, x0, x1 in cyls:
            r = r + margin_m
            a = d[:, 1] ** 2 + d[:, 2] ** 2
            b = 2 * (o[1] * d[:, 1] + o[2] * d[:, 2])
            c = o[1] ** 2 + o[2] ** 2 - r * r
            disc = b * b - 4 * a * c
            sq = np.sqrt(np.maximum(disc, 0))
            ts = np.stack([(-b - sq) / (2 * a), (-b + sq) / (2 * a)], 1)
            xs = o[0] + ts * d[:, 0:1]
            ok = (disc >= 0)[:, None] & (xs >= x0 - margin_m) & (xs <= x1 + margin_m) & (ts > 0)
            for xc in (x0 - margin_m, x1 + margin_m):  # end caps
                tc = (xc - o[0]) * inv[:, 0]
                yc, zc = o[1] + tc * d[:, 1], o[2] + tc * d[:, 2]
                cap = (tc > 0) & (yc * yc + zc * zc <= r * r)
                t_best = np.where(cap, np.minimum(t_best, tc), t_best)
            tside = np.where(ok, ts, np.inf).min(axis=1)
            t_best = np.minimum(t_best, tside)
    out = np.where(np.isfinite(t_best), t_best, 0.0).astype(np.float32)
    full[v0:v1, u0:u1] = out.reshape(v1 - v0, u1 - u0)
    return full


def gripper_depths(
    K: F64,
    X_CW: F64,
    X_WG: Sequence[F64],
    openings_m: Sequence[float | None],
    image_size: tuple[int, int],
    geometry: GripperGeometry = WSG50,
) -> list[Callable[[], NDArray[np.float32]]]:
    """Per frame, a function rendering the gripper's depth image at its kinematic pose ``X_WG[i]``
    (:func:`render_gripper_depth`, camera at ``X_CW``), evaluated only when called (a backend
    uses a subset of the frames): ``FusionInput.gripper_depths``."""
    return [
        partial(render_gripper_depth, K, X_CW @ X, image_size, geometry, w)
        for X, w in zip(X_WG, openings_m, strict=True)
    ]


def _image_bbox(
    K: F64,
    X_CG: F64,
    geometry: GripperGeometry,
    opening_m: float | None,
    margin_m: float,
    size: tuple[int, int],
) -> tuple[int, int, int, int] | None:
    """Pixel rows/columns [v0, v1) x [u0, u1) covering the gripper's image (whole image if it crosses z = 0)."""
    boxes, cyls = gripper_parts(geometry, opening_m)
    pts = []
    for lo, hi in boxes:
        lo, hi = lo - margin_m, hi + margin_m
        pts.append(
            np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        )
    for r, x0, x1 in cyls:
        r = r + margin_m
        for x in (x0 - margin_m, x1 + margin_m):
            pts.append(np.array([[x, y, z] for y in (-r, r) for z in (-r, r)]))
    p_C = transform_points(X_CG, np.concatenate(pts))
    H, W = size
    if np.any(p_C[:, 2] <= 1e-3):
        return 0, H, 0, W
    uv = p_C[:, :2] / p_C[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 1
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 2
    u0, u1, v0, v1 = max(u0, 0), min(u1, W), max(v0, 0), min(v1, H)
    if u1 <= u0 or v1 <= v0:
        return None
    return int(v0), int(v1), int(u0), int(u1)


def gripper_mask(
    depth_m: NDArray[np.float32],
    K: F64,
    X_WC: F64,
    X_WG: F64,
    opening_m: float | None,
    geometry: GripperGeometry = WSG50,
    depth_tol_m: float = 0.004,
    dilate_px: int = 0,
    rendered: NDArray[np.float32] | None = None,
) -> Mask:
    """Visible gripper pixels (uint8 0/255): rendered gripper not hidden behind observed depth.
    ``rendered``: :func:`render_gripper_depth` of this pose where the caller has it already."""
    g = (
        render_gripper_depth(K, invert(X_WC) @ X_WG, depth_m.shape, geometry, opening_m)  # type: ignore[arg-type]
        if rendered is None
        else rendered
    )
    hidden = (depth_m > 0) & (depth_m < g - depth_tol_m)
    m = (g > 0) & ~hidden
    if dilate_px > 0:
        m = ndimage.binary_dilation(m, iterations=dilate_px)
    return (m * 255).astype(np.uint8)


def fill_invalid(depth_m: NDArray[np.float32], max_px: int) -> NDArray[np.float32]:
    """Depth with invalid pixels (0) given their nearest valid neighbour's depth when it lies
    within ``max_px`` pixels (sensor drop-outs at edges and on dark patches)."""
    invalid = depth_m <= 0
    if max_px <= 0 or not invalid.any() or invalid.all():
        return depth_m
    dist, (ri, ci) = ndimage.distance_transform_edt(invalid, return_indices=True)
    out = depth_m[ri, ci]
    out[dist > max_px] = 0.0
    return np.asarray(out, dtype=np.float32)


def back_project_C(depth_m: NDArray[np.float32], K: F64) -> F64:
    """(H, W, 3) points in the camera frame C (m) for every pixel (z = 0 where invalid)."""
    H, W = depth_m.shape
    v, u = np.mgrid[0:H, 0:W]
    z = depth_m.astype(np.float64)
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)


def _inside_parts(
    p_G: F64, geometry: GripperGeometry, opening_m: float | None, margin: float
) -> NDArray[np.bool_]:
    boxes, cyls = gripper_parts(geometry, opening_m)
    inside = np.zeros(len(p_G), dtype=bool)
    for lo, hi in boxes:
        inside |= np.all((p_G >= lo - margin) & (p_G <= hi + margin), axis=1)
    for r, x0, x1 in cyls:
        rr = np.hypot(p_G[:, 1], p_G[:, 2])
        inside |= (rr <= r + margin) & (p_G[:, 0] >= x0 - margin) & (p_G[:, 0] <= x1 + margin)
    return inside


def _clean(m: NDArray[np.bool_], min_fraction: float) -> NDArray[np.bool_]:
    lab, n = ndimage.label(m)
    if n == 0:
        return m
    sizes = ndimage.sum_labels(np.ones_like(lab), lab, index=np.arange(1, n + 1))
    keep = np.zeros(n + 1, dtype=bool)
    keep[1:] = sizes >= min_fraction * sizes.max()
    return np.asarray(ndimage.binary_fill_holes(keep[lab]))


def _attached_blobs(
    obj: NDArray[np.bool_], seeds: NDArray[np.bool_], p_C: F64, attach_m: float
) -> NDArray[np.bool_]:
    """Blobs of ``obj`` holding a seed, plus blobs whose points come within ``attach_m`` (m)
    of those (parts of the object a finger in front splits off)."""
    from scipy.spatial import cKDTree

    lab, n = ndimage.label(obj, structure=np.ones((3, 3)))
    ids = np.unique(lab[seeds & obj])
    ids = ids[ids > 0]
    keep = np.isin(lab, ids)
    if n == len(ids) or not keep.any():
        return keep
    ref = p_C[keep][:: max(1, int(keep.sum()) // 4000)]
    tree = cKDTree(ref)
    for b in np.setdiff1d(np.arange(1, n + 1), ids):
        pts = p_C[lab == b]
        d, _ = tree.query(pts[:: max(1, len(pts) // 500)], distance_upper_bound=attach_m)
        if np.isfinite(d).any():
            keep |= lab == b
    return keep


def grabcut_refine(
    rgb: NDArray[np.uint8], mask: NDArray[np.bool_], forbid: NDArray[np.bool_], band_px: int
) -> NDArray[np.bool_]:
    """GrabCut on the mask's bounding box: sure object inside the eroded mask, sure background
    outside the dilated one and on ``forbid`` pixels (the gripper)."""
    import cv2

    if not mask.any():
        return mask
    vs, us = np.nonzero(mask)
    pad = 4 * band_px + 4
    v0, v1 = max(vs.min() - pad, 0), min(vs.max() + pad + 1, mask.shape[0])
    u0, u1 = max(us.min() - pad, 0), min(us.max() + pad + 1, mask.shape[1])
    m = mask[v0:v1, u0:u1]
    gc = np.full(m.shape, cv2.GC_PR_BGD, np.uint8)
    gc[ndimage.binary_dilation(m, iterations=band_px)] = cv2.GC_PR_FGD
    gc[ndimage.binary_erosion(m, iterations=band_px)] = cv2.GC_FGD
    gc[~ndimage.binary_dilation(m, iterations=2 * band_px)] = cv2.GC_BGD
    gc[forbid[v0:v1, u0:u1]] = cv2.GC_BGD
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    img = np.ascontiguousarray(rgb[v0:v1, u0:u1, ::-1])
    cv2.grabCut(img, gc, None, bgd, fgd, 2, cv2.GC_INIT_WITH_MASK)  # type: ignore[call-overload]
    out = mask.copy()
    out[v0:v1, u0:u1] = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    return out


class Segmenter:
    """Automatic gripper and object masks for frames held by a known gripper."""

    def __init__(self, config: SegmenterConfig, K: F64, X_WC: F64, geometry: GripperGeometry = WSG50) -> None:
        self.config, self.K, self.X_WC, self.geometry = config, np.asarray(K), np.asarray(X_WC), geometry

    def masks(
        self, rgb: NDArray[np.uint8], depth_m: NDArray[np.float32], X_WG: F64, opening_m: float | None
    ) -> tuple[Mask, Mask]:
        """(object mask, gripper mask) of one frame, uint8 0/255.

        The work runs on the crop holding the gripper's image and the pixels whose points
        fall in the grasp region (plus a margin), so its cost follows the object's size.
        """
        c = self.config
        H, W = depth_m.shape
        X_GC = invert(X_WG) @ self.X_WC
        lo, hi = np.asarray(c.region_lo_G), np.asarray(c.region_hi_G)
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        z_C = transform_points(invert(X_GC), corners)[:, 2]
        zr = (max(z_C.min(), 1e-3), z_C.max())
        st = 4  # the crop is found on every 4th pixel; its margin covers the stride
        sub = depth_m[::st, ::st]
        vs, us = np.nonzero((sub > zr[0]) & (sub < zr[1]))
        vs, us = vs * st, us * st
        z = depth_m[vs, us].astype(np.float64)
        p_C = np.stack([(us - self.K[0, 2]) * z / self.K[0, 0], (vs - self.K[1, 2]) * z / self.K[1, 1], z], 1)
        p_G = transform_points(X_GC, p_C)
        inside = np.all((p_G >= lo) & (p_G <= hi), axis=1)
        boxes = [_image_bbox(self.K, invert(X_GC), self.geometry, opening_m, 0.0, (H, W))]
        if inside.any():
            boxes.append(
                (
                    int(vs[inside].min()),
                    int(vs[inside].max()) + 1,
                    int(us[inside].min()),
                    int(us[inside].max()) + 1,
                )
            )
        boxes_ok = [b for b in boxes if b is not None]
        obj_full, grip_full = np.zeros((H, W), np.uint8), np.zeros((H, W), np.uint8)
        if not boxes_ok:
            return obj_full, grip_full
        m = 12
        v0, u0 = max(min(b[0] for b in boxes_ok) - m, 0), max(min(b[2] for b in boxes_ok) - m, 0)
        v1, u1 = min(max(b[1] for b in boxes_ok) + m, H), min(max(b[3] for b in boxes_ok) + m, W)
        Kc = self.K.copy()
        Kc[0, 2] -= u0
        Kc[1, 2] -= v0
        o, g = self._masks_crop(rgb[v0:v1, u0:u1], depth_m[v0:v1, u0:u1], Kc, X_GC, opening_m, zr)
        obj_full[v0:v1, u0:u1], grip_full[v0:v1, u0:u1] = o, g
        return obj_full, grip_full

    def _masks_crop(
        self,
        rgb: NDArray[np.uint8],
        depth_m: NDArray[np.float32],
        K: F64,
        X_GC: F64,
        opening_m: float | None,
        zr: tuple[float, float],
    ) -> tuple[Mask, Mask]:
        c = self.config
        lo, hi = np.asarray(c.region_lo_G), np.asarray(c.region_hi_G)
        X_WG = self.X_WC @ invert(X_GC)
        # a drop-out inside the gripper's silhouette is gripper unless the object claims it below:
        # filled from a nearer neighbour (the palm's front face) it would hide a patch of a face
        # seen at a grazing angle (a side grasp's palm: gripper IoU 0.963 -> 0.988)
        rendered = render_gripper_depth(K, invert(self.X_WC) @ X_WG, depth_m.shape, self.geometry, opening_m)  # type: ignore[arg-type]
        grip_raw = (
            gripper_mask(
                depth_m,
                K,
                self.X_WC,
                X_WG,
                opening_m,
                self.geometry,
                c.gripper_depth_tol_m,
                rendered=rendered,
            )
            > 0
        )
        depth_m = fill_invalid(np.ascontiguousarray(depth_m), c.fill_invalid_px)
        grip = gripper_mask(
            depth_m, K, self.X_WC, X_WG, opening_m, self.geometry, c.gripper_depth_tol_m, rendered=rendered
        )
        cand = (depth_m > zr[0]) & (depth_m < zr[1]) & (grip == 0)
        vs, us = np.nonzero(cand)
        z = depth_m[vs, us].astype(np.float64)
        p_C = np.stack([(us - K[0, 2]) * z / K[0, 0], (vs - K[1, 2]) * z / K[1, 1], z], 1)
        p_G = transform_points(X_GC, p_C)
        keep = np.all((p_G >= lo) & (p_G <= hi), axis=1)
        keep[keep] = ~_inside_parts(p_G[keep], self.geometry, opening_m, c.gripper_margin_m)
        obj = np.zeros(depth_m.shape, dtype=bool)
        obj[vs[keep], us[keep]] = True
        plausible = obj | (depth_m <= 0)  # GrabCut may only add pixels in the region or without depth
        # the held object passes between the fingers: seed pixels lie in the closing region
        w = self.geometry.max_opening_m if opening_m is None else float(opening_m)
        pk = p_G[keep]
        between = (
            (pk[:, 0] >= 0)
            & (pk[:, 0] <= self.geometry.finger_length_m)
            & (np.abs(pk[:, 1]) <= w / 2 + 0.003)
        )
        seeds = np.zeros(depth_m.shape, dtype=bool)
        seeds[vs[keep][between], us[keep][between]] = True
        obj = ndimage.binary_opening(obj, iterations=1)
        obj = _attached_blobs(obj, seeds, back_project_C(depth_m, K), c.attach_m)
        obj = _clean(obj, c.min_blob_fraction) & (grip == 0)
        if c.grabcut and obj.any():
            obj = grabcut_refine(rgb, obj, grip > 0, c.grabcut_band_px) & plausible
        g = (grip > 0) | (grip_raw & ~obj)
        if c.gripper_dilate_px > 0:
            g = ndimage.binary_dilation(g, iterations=c.gripper_dilate_px)
        return (obj * 255).astype(np.uint8), (g * 255).astype(np.uint8)


def grow_region(
    depth_m: NDArray[np.float32], seeds: NDArray[np.bool_], block: NDArray[np.bool_], edge_m: float
) -> NDArray[np.bool_]:
    """Pixels depth-connected (no jump above ``edge_m``) to a seed, outside ``block``."""
    d = depth_m
    valid = d > 0
    jump = np.zeros_like(valid)
    dy = np.abs(np.diff(d, axis=0)) > edge_m
    dx = np.abs(np.diff(d, axis=1)) > edge_m
    jump[1:] |= dy
    jump[:-1] |= dy
    jump[:, 1:] |= dx
    jump[:, :-1] |= dx
    region = valid & ~jump & ~block
    lab, _ = ndimage.label(region)
    ids = np.unique(lab[seeds & region])
    ids = ids[ids > 0]
    m = np.isin(lab, ids)
    m = ndimage.binary_dilation(m, iterations=1) & valid & ~block  # give back the cut edge pixels
    return np.asarray(ndimage.binary_fill_holes(m)) & ~block


def gripper_volume_O(
    X_OG: F64, opening_m: float | None, geometry: GripperGeometry = WSG50, margin_m: float = 0.0
) -> Callable[[F64], NDArray[np.bool_]]:
    """A test ``inside(p_O (N, 3) m) -> (N,) bool`` of the gripper's volume placed at ``X_OG``.

    Only the points inside the box in O around the parts (grown by the margin) are moved into G
    and tested part by part (the fusion tests every voxel of a 1.5M-voxel grid)."""
    X_GO = invert(X_OG)
    boxes, cyls = gripper_parts(geometry, opening_m)
    lo_G = np.min([lo for lo, _ in boxes] + [[x0, -r, -r] for r, x0, _ in cyls], axis=0) - margin_m
    hi_G = np.max([hi for _, hi in boxes] + [[x1, r, r] for r, _, x1 in cyls], axis=0) + margin_m
    corners = np.array([[(lo_G, hi_G)[b >> k & 1][k] for k in range(3)] for b in range(8)])
    c_O = transform_points(X_OG, corners)
    lo_O, hi_O = c_O.min(axis=0), c_O.max(axis=0)

    def inside(p_O: F64) -> NDArray[np.bool_]:
        p = np.asarray(p_O)
        out = np.zeros(len(p), dtype=bool)
        near = np.flatnonzero(np.all((p >= lo_O) & (p <= hi_O), axis=1))
        out[near] = _inside_parts(transform_points(X_GO, p[near]), geometry, opening_m, margin_m)
        return out

    return inside

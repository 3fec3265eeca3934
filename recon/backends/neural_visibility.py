"""What the frames of a neural-backend scan see: the object's box, the space no ray sees,
and which surface vertices some frame observed.

- :func:`object_box`: the box in O the field covers: the masked depth points (off the
  gripper) of the used frames, largest cluster, 0.2-99.8 percentiles, plus a margin (and,
  tighter, the box unseen space is filled in).
- :func:`unseen_voxels`: grid points that no camera ray (of the pixels whose ray crosses the
  box) reaches with transmittance above ``seen_transmittance`` through the trained field — the
  inside, the face the object stood on, the space under the fingers — which
  ``NeuralConfig.fill_unseen`` counts as inside (as the TSDF path counts unseen space).
- :func:`observed_vertices`: vertices that project into some frame's object mask, off the
  gripper, where the measured depth agrees (the same flags the TSDF backend returns).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from recon.backends import FusionInput
from recon.backends.tsdf import object_points_O
from robot.transforms import transform_points

if TYPE_CHECKING:
    from recon.backends.neural import NeuralConfig

F64 = NDArray[np.float64]


def object_box(
    inputs: FusionInput, idx: list[int], margin_m: float, margin_fraction: float, pct: float = 0.2
) -> tuple[F64, F64]:
    """Corners ``(lo, hi)`` in O of the box around the object points seen by frames ``idx``
    (``pct`` to ``100 - pct`` percentiles), grown by ``max(margin_m, margin_fraction * longest side)``."""
    P = object_points_O(inputs, idx, "neural", exclude_gripper=True)
    lo, hi = np.percentile(P, pct, axis=0), np.percentile(P, 100 - pct, axis=0)
    margin = max(margin_m, margin_fraction * float((hi - lo).max()))
    return lo - margin, hi + margin


def unseen_voxels(
    field: Any, pools: dict[str, Any], cams: tuple[Any, ...], c: NeuralConfig, chunk: int = 16384
) -> NDArray[np.bool_]:
    """Grid points (Nx, Ny, Nz) that no camera ray reaches with transmittance ``c.seen_transmittance``.

    The rays: up to ``c.visibility_rays`` of the pixels whose ray crosses the box (``pools["vis"]``,
    flat indices, evenly drawn), through the trained field; a ray of a grown gripper-mask pixel
    (``pools["gripper"]``) sees all the way to its measured depth and no farther (the camera measured
    that space free, where the field was not trained; the gripper is opaque), and one with no
    return is not cast (as :func:`recon.backends.neural_fusion.free_depth`); without depth
    supervision only the gripper mask's own pixels (``pools["measured_free"]``) do, and the ring the
    mask was grown by is rendered through the field like any other pixel. ``cams``: ``(K, X_OC, H, W, depth)`` as torch tensors. Unseen specks
    narrower than 3 voxels (gaps between the drawn rays) are dropped by a morphological opening.
    """
    import torch

    from recon.backends.neural_render import pixel_rays, sample_voxels

    K, X_OC, H, W, depth = cams
    dev = depth.device
    N = int(np.prod(field.shape))
    step = c.step_ratio * field.spacing
    seen = torch.zeros(N, device=dev)
    vis = pools["vis"]
    vis = vis[np.linspace(0, len(vis) - 1, min(len(vis), c.visibility_rays)).astype(np.int64)]
    free_px = torch.as_tensor(pools["measured_free"], device=dev).reshape(-1)
    for s in range(0, len(vis), chunk):
        pick = torch.as_tensor(vis[s : s + chunk], device=dev)
        d = depth[pick]
        fp = free_px[pick]
        # a gripper ray: the camera measured free space up to the finger, whatever the field (not
        # trained there) holds, so all of it is seen; with no return nothing is known of it (the
        # ring's rays without depth supervision: through the field, as any other)
        for rays_of, free in ((~fp, False), (fp & (d > 0), True)):
            p = pick[rays_of]
            if not len(p):
                continue
            f, pix = p // (H * W), p % (H * W)
            t_max = d[rays_of] if free else None
            flat, T = sample_voxels(field, pixel_rays(K, X_OC, f, pix % W, pix // W), step, t_max)
            seen.scatter_reduce_(0, flat, torch.ones_like(T) if free else T, reduce="amax")
    hidden = (seen < c.seen_transmittance).reshape(field.shape).cpu().numpy()
    return np.asarray(ndimage.binary_opening(hidden, iterations=1), bool)


def observed_vertices(
    verts: F64, inputs: FusionInput, idx: list[int], tol_m: float = 0.004, max_frames: int = 16
) -> NDArray[np.bool_]:
    """True for vertices some frame saw: in its object mask, off the gripper, depth within
    ``tol_m`` (checked on up to about ``max_frames`` of the frames ``idx``)."""
    seen = np.zeros(len(verts), bool)
    H, W = inputs.depth_m[0].shape
    K = inputs.K
    for i in idx[:: max(len(idx) // max_frames, 1)]:
        p = transform_points(inputs.X_CO[i], verts)
        z = np.where(p[:, 2] > 1e-3, p[:, 2], 1.0)
        u = np.rint(p[:, 0] / z * K[0, 0] + K[0, 2]).astype(int)
        v = np.rint(p[:, 1] / z * K[1, 1] + K[1, 2]).astype(int)
        ok = (p[:, 2] > 1e-3) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        uo, vo = u[ok], v[ok]
        d = inputs.depth_m[i][vo, uo]
        hit = (inputs.object_masks[i][vo, uo] > 0) & (inputs.gripper_masks[i][vo, uo] == 0)
        hit &= (d > 0) & (np.abs(d - p[ok, 2]) < tol_m)
        seen[np.flatnonzero(ok)[hit]] = True
    return seen

"""What the frames of a neural-backend scan see: the object's box, the space hidden behind
the gripper, and which surface vertices some frame observed.

- :func:`object_box`: the box in O the field covers: the masked depth points (off the
  gripper) of the used frames, largest cluster, 0.2-99.8 percentiles, plus a margin.
- :func:`hidden_by_gripper`: grid points that lie behind the gripper in some frame (along
  the gripper mask's core pixels, from their measured depth up to where the ray meets the
  trained density) and that no training ray reaches with transmittance above
  ``seen_transmittance`` — the space a single grasp never shows, which
  ``NeuralConfig.close_gripper_shadow`` counts as inside (as the TSDF path counts unseen space).
- :func:`observed_vertices`: vertices that project into some frame's object mask, off the
  gripper, where the measured depth agrees (the same flags the TSDF backend returns).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from recon.backends import FusionInput
from recon.backends.tsdf import object_points_O
from robot.transforms import transform_points

if TYPE_CHECKING:
    from recon.backends.neural import NeuralConfig

F64 = NDArray[np.float64]


def object_box(
    inputs: FusionInput, idx: list[int], margin_m: float, margin_fraction: float
) -> tuple[F64, F64]:
    """Corners ``(lo, hi)`` in O of the box around the object points seen by frames ``idx``,
    grown by ``max(margin_m, margin_fraction * longest side)``."""
    P = object_points_O(inputs, idx, "neural", exclude_gripper=True)
    lo, hi = np.percentile(P, 0.2, axis=0), np.percentile(P, 99.8, axis=0)
    margin = max(margin_m, margin_fraction * float((hi - lo).max()))
    return lo - margin, hi + margin


def hidden_by_gripper(
    field: Any, pools: dict[str, Any], cams: tuple[Any, ...], c: NeuralConfig, chunk: int = 16384
) -> NDArray[np.bool_]:
    """Grid points (Nx, Ny, Nz) behind the gripper in some frame that no training ray sees.

    ``pools``: the backend's flat pixel indices (``obj``, ``bg``: training pixels; ``grip``:
    gripper core pixels); ``cams``: ``(K, X_OC, H, W, depth)`` as torch tensors.
    """
    import torch

    from recon.backends.neural_render import pixel_rays, sample_voxels

    K, X_OC, H, W, depth = cams
    dev = depth.device
    N = int(np.prod(field.shape))
    step = c.step_ratio * field.spacing
    seen = torch.zeros(N, device=dev)
    used = np.concatenate([pools["obj"], pools["bg"]])
    used = used[np.linspace(0, len(used) - 1, min(len(used), c.visibility_rays)).astype(np.int64)]
    shadow = torch.zeros(N, dtype=torch.bool, device=dev)
    grip = pools["grip"][:: max(len(pools["grip"]) // c.visibility_rays, 1)]
    for s in range(0, len(used), chunk):
        pick = torch.as_tensor(used[s : s + chunk], device=dev)
        f, pix = pick // (H * W), pick % (H * W)
        flat, T, _ = sample_voxels(field, pixel_rays(K, X_OC, f, pix % W, pix // W), step)
        seen.scatter_reduce_(0, flat, T, reduce="amax")
    for s in range(0, len(grip), chunk):
        pick = torch.as_tensor(grip[s : s + chunk], device=dev)
        d = depth[pick]
        pick = pick[d > 0]
        f, pix = pick // (H * W), pick % (H * W)
        rays = pixel_rays(K, X_OC, f, pix % W, pix // W)
        flat, _, later = sample_voxels(field, rays, step, d[d > 0], c.mesh_level)
        shadow[flat[later]] = True
    return (shadow & (seen < c.seen_transmittance)).reshape(field.shape).cpu().numpy()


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

"""The surface of a trained field from the depth it renders (nerfstudio's ``ns-export tsdf``).

The density path (:meth:`recon.backends.neural.NeuralBackend._surface`) takes an iso-surface of
the density grid, which also turns every wall the field holds inside the object (a cut that
transparent gripper rays left, the inside of a fog) into surface. This path meshes what the field
shows from the cameras instead:

1. Up to ``max_frames`` of the training frames (evenly spaced) are rendered at every
   ``stride``-th pixel whose ray crosses the field's box (:func:`render_depth`, no gradients): a pixel the field renders at least ``opaque`` opaque is
   an object pixel at its *median* depth (where the accumulated opacity crosses ``opaque``,
   which does not blur a surface and the fog in front of it into a depth between them); a
   more transparent one sees free space through the whole box.
2. Those frames are fused by the TSDF backend (:class:`~recon.backends.tsdf.TSDFBackend`, its
   defaults: free-space carving, unseen space inside, snapping onto the rendered points) as it
   fuses a camera's frames, with the frames' gripper masks (grown as for training) left out:
   the fingers are in front of the object in those pixels whatever the field renders there. Those
   pixels carve at least the free space the camera measured in front of them (:func:`free_depth`;
   without depth supervision only in the gripper mask itself, not the ring it was grown by), as the
   TSDF path carves them, and beyond it what the field renders through the fingers.

So a floater the field holds off the object shows as surface where the views agree on it, a
surface cut by transparent rays shows as a hole where a camera looks into the cut, and what no
view sees stays inside, as the TSDF path does. Units: metres, poses ``X_CO`` as everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from recon.backends import BackendResult, FusionInput
from recon.backends.tsdf import TSDFBackend, TSDFConfig
from robot.errors import InvalidInputError
from robot.transforms import invert

F64 = NDArray[np.float64]


@dataclass
class RenderedDepth:
    """Per ray: accumulated opacity and median depth."""

    opacity: NDArray[np.float32]
    """(B,) accumulated opacity in [0, 1]."""
    depth: NDArray[np.float32]
    """(B,) camera-frame z (m) where the accumulated opacity first reaches the threshold; 0 where
    it never does."""
    t_far: NDArray[np.float32]
    """(B,) camera-frame z (m) where the ray leaves the field's box."""


def render_depth(
    field: Any, rays: Any, step_m: float, opaque: float = 0.5, occupancy: Any = None
) -> RenderedDepth:
    """Opacity and median depth of ``rays`` (:class:`~recon.backends.neural_render.Rays`) through
    ``field``, without gradients; samples in cells ``occupancy`` marks empty are skipped."""
    import torch

    from recon.backends.neural_render import ray_box

    with torch.no_grad():
        t_near, t_far = ray_box(rays, field.lo, field.hi)
        dt = step_m / rays.direction.norm(dim=-1)
        length = (t_far - t_near).clamp(min=0)
        B = rays.origin.shape[0]
        n_max = int(torch.ceil((length / dt).max()).item()) if B else 0
        if n_max == 0:
            z = np.zeros(B, np.float32)
            return RenderedDepth(z, z.copy(), t_far.cpu().numpy())
        k = torch.arange(n_max, device=rays.origin.device, dtype=torch.float32)
        t = t_near[:, None] + (k[None] + 0.5) * dt[:, None]  # (B, S)
        keep = t < t_far[:, None]
        p = rays.origin[:, None] + t[..., None] * rays.direction[:, None]
        if occupancy is not None:
            keep &= field.occupied_at(occupancy, p.reshape(-1, 3)).reshape(keep.shape)
        tau = torch.zeros(keep.shape, device=p.device)
        tau[keep] = field.query_density(p[keep]) * (step_m / field.unit_m)
        acc = 1.0 - torch.exp(-torch.cumsum(tau, dim=1))  # opacity accumulated up to each sample
        opacity = acc[:, -1]
        hit = opacity >= opaque
        first = torch.argmax((acc >= opaque).to(torch.int8), dim=1)
        depth = torch.where(hit, t.gather(1, first[:, None])[:, 0], torch.zeros_like(opacity))
        return RenderedDepth(opacity.cpu().numpy(), depth.cpu().numpy(), t_far.cpu().numpy())


def rendered_frames(
    field: Any,
    inputs: FusionInput,
    idx: list[int],
    pools: dict[str, Any],
    step_m: float,
    opaque: float = 0.5,
    max_frames: int = 30,
    stride: int = 2,
    chunk: int = 16384,
) -> FusionInput:
    """Up to ``max_frames`` of the frames ``idx`` (evenly spaced) as the trained field renders
    them (see the module docstring), every ``stride``-th pixel along both axes (the intrinsics
    scaled to match), as a :class:`FusionInput`: rendered depth, object masks where the field is
    opaque, the grown gripper masks of ``pools["gripper"]`` (one per frame of ``idx``), the
    frames' colour and poses. In the grown gripper masks (whose distances the fusion skips: it only
    carves in front of them) the depth is the farther of the field's and the free space the camera
    measured there (:func:`free_depth`): the fingers are in front of the object whatever the field
    renders, so a fog the field keeps in front of them is carved, and what it renders behind them
    (through their carved volume) is carved as before. Only in ``pools["measured_free"]``: without
    depth supervision the gripper mask itself (the camera sees the gripper there, whose surface kinematics also knows), not in the ring
    the masks were grown by, whose pixels are mostly the object's: their measured depth is depth of
    the object, which a recipe without depth supervision must not use (on the scripted scans the
    ring's depth alone took (iii)'s holes from 0.065 to 0.000 on the soup can and 0.138 to 0.050 on
    the bowl)."""
    import torch

    from recon.backends.neural_render import pixel_rays

    H, W = inputs.depth_m[0].shape
    keep = sorted(set(np.linspace(0, len(idx) - 1, min(len(idx), max_frames)).round().astype(int).tolist()))
    h, w = -(-H // stride), -(-W // stride)
    vis = pools["vis"]
    f_all, pix = vis // (H * W), vis % (H * W)
    slot = np.full(len(idx), -1)
    slot[keep] = np.arange(len(keep))
    u, v = pix % W, pix // W
    sel = (slot[f_all] >= 0) & (u % stride == 0) & (v % stride == 0)
    f_all, u, v = f_all[sel], u[sel], v[sel]
    out = (slot[f_all] * h + v // stride) * w + u // stride  # flat index into the rendered frames
    dev = field.lo.device
    K = torch.as_tensor(inputs.K, dtype=torch.float32, device=dev)
    X_OC = torch.as_tensor(np.stack([invert(inputs.X_CO[i]) for i in idx]), dtype=torch.float32, device=dev)
    occ = field.occupancy(1e-3)
    depth = np.zeros(len(keep) * h * w, np.float32)
    obj = np.zeros(len(keep) * h * w, bool)
    for s in range(0, len(out), chunk):
        sl = slice(s, s + chunk)
        rays = pixel_rays(
            K,
            X_OC,
            torch.as_tensor(f_all[sl], device=dev),
            torch.as_tensor(u[sl], device=dev),
            torch.as_tensor(v[sl], device=dev),
        )
        r = render_depth(field, rays, step_m, opaque, occ)
        hit = r.opacity >= opaque
        # transparent: free through the whole box (a return 1 cm behind its far side)
        depth[out[sl]] = np.where(hit, r.depth, r.t_far + 0.01)
        obj[out[sl]] = hit
    if not obj.any():
        raise InvalidInputError(
            f"neural: the trained field renders no pixel at least {opaque} opaque in {len(keep)} "
            "frames (no surface: check masks and poses)"
        )
    depth = depth.reshape(len(keep), h, w)
    obj = obj.reshape(len(keep), h, w)
    grip = np.asarray(pools["gripper"], bool)[keep][:, ::stride, ::stride]
    Ks = inputs.K.copy()
    Ks[:2] /= stride  # pixel (u', v') of the rendered frame is pixel (stride u', stride v')
    frames = [idx[k] for k in keep]
    free_px = np.asarray(pools["measured_free"], bool)[keep][:, ::stride, ::stride]
    for k, (i, where) in enumerate(zip(frames, free_px, strict=True)):
        # the fingers' pixels: at least the free space the camera measured
        if where.any():
            depth[k][where] = np.maximum(depth[k][where], free_depth(inputs, i, stride)[where])
    return FusionInput(
        Ks,
        [np.ascontiguousarray(inputs.rgb[i][::stride, ::stride]) for i in frames],
        list(depth),
        [((o & ~g) * 255).astype(np.uint8) for o, g in zip(obj, grip, strict=True)],
        [(g * 255).astype(np.uint8) for g in grip],
        [inputs.X_CO[i] for i in frames],
        [inputs.gripper_volumes_O[i] for i in frames] if inputs.gripper_volumes_O else [],
    )


def free_depth(inputs: FusionInput, i: int, stride: int = 1) -> NDArray[np.float32]:
    """How far (camera z, m; every ``stride``-th pixel) frame ``i``'s camera measured free space:
    its depth, no farther than the gripper's surface rendered from kinematics
    (``FusionInput.gripper_depths``, where it has one); 0 (nothing known) where the depth has no
    return (the kinematic surface cannot stand in there: it does not know whether the object is in
    front of the gripper, and carving to it cut into the soup can, where 13 % of the gripper pixels
    have no return).

    :func:`rendered_frames` carves at least this far in the gripper pixels: the field is trained
    without them (variant (iii)), so it may keep a fog in front of the fingers, and a fused depth
    from it alone carves only to the fog, leaving the space behind it unseen (counted inside). The
    TSDF path carves these pixels the same way, from the same depth."""
    d = np.asarray(inputs.depth_m[i], np.float32)[::stride, ::stride]
    if inputs.gripper_depths:
        g = np.asarray(inputs.gripper_depths[i](), np.float32)[::stride, ::stride]
        d = np.where(g > 0, np.minimum(d, g), d)
    return np.where(d > 0, d, np.float32(0.0)).astype(np.float32)


def fused_surface(
    field: Any,
    frames: FusionInput,
    closed_box: tuple[F64, F64] | None = None,
    tsdf: TSDFConfig | None = None,
) -> BackendResult:
    """The TSDF backend's surface of the field's rendered ``frames`` (:func:`rendered_frames`). The
    TSDF grid spans the field's box; unseen space counts as inside only within ``closed_box`` (as the
    density path's unseen fill, ``NeuralConfig.unseen_margin_m``): fog the field keeps where no ray
    carves it (under the object) must not move the closed face outwards."""
    box = (field.lo.cpu().numpy().astype(np.float64), field.hi.cpu().numpy().astype(np.float64))
    return TSDFBackend(tsdf or TSDFConfig()).reconstruct(frames, bounds=box, closed_box=closed_box)

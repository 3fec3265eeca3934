"""Rays and volume rendering for the neural backend, vectorised over rays and samples.

- Rays: pixel ``(u, v)`` of frame ``f`` leaves the camera centre ``p_OC`` along
  ``R_OC K^-1 [u, v, 1]``; the direction is not normalised, so the ray parameter ``t`` is
  the camera-frame depth ``z`` and compares directly with the depth images.
- Sampling: every ray is clipped to the grid box (slab test) and sampled at a fixed step
  (a fraction of a voxel, jittered once per batch); samples beyond the box exit are
  dropped, and so are samples in cells the occupancy grid marks empty (occupancy-guided
  sampling: after free space is carved only the samples near the surface are evaluated).
  A first pass without gradients (density only, cheap) finds where each ray turns opaque;
  samples behind that (transmittance below ``min_transmittance``) are not evaluated again,
  and colours are looked up only at samples whose weight exceeds ``min_weight`` (the
  others count as black: their share of the pixel is below ``min_weight``).
- Compositing: ``alpha_k = 1 - exp(-sigma_k * l_k)``, ``w_k = T_k alpha_k`` with the
  transmittance ``T_k = exp(-sum_{j<k} sigma_j l_j)``; colour ``sum w_k c_k``, opacity
  ``sum w_k``, expected depth ``sum w_k t_k`` (NeRF's quadrature).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from recon.backends.neural_field import GridField


@dataclass
class Rays:
    """A batch of rays in O."""

    origin: torch.Tensor
    """(B, 3) camera centres (m)."""
    direction: torch.Tensor
    """(B, 3) directions with unit camera-frame z."""


@dataclass
class Rendered:
    """What volume rendering returns per ray."""

    rgb: torch.Tensor
    """(B, 3) composited colour over a black background (add ``(1 - opacity) * C_bg``)."""
    opacity: torch.Tensor
    """(B,) accumulated opacity ``alpha_theta``."""
    depth: torch.Tensor
    """(B,) expected depth ``sum w t`` (m, camera z; add ``(1 - opacity) * t_far`` for a full ray)."""
    t_far: torch.Tensor
    """(B,) where the ray leaves the box."""
    samples: int
    """Samples the field was evaluated at."""
    distortion: torch.Tensor | None = None
    """(B,) Mip-NeRF 360's distortion of the ray's weights (in voxels; small when the weight
    sits at one point, large for a diffuse fog)."""


def pixel_rays(
    K: torch.Tensor, X_OC: torch.Tensor, frame: torch.Tensor, u: torch.Tensor, v: torch.Tensor
) -> Rays:
    """Rays through pixel centres ``(u, v)`` (columns, rows) of frames ``frame`` (B,), poses
    ``X_OC`` (F, 4, 4) of the camera in O, intrinsics ``K`` (3, 3)."""
    d_C = torch.stack(
        [
            (u.float() - K[0, 2]) / K[0, 0],
            (v.float() - K[1, 2]) / K[1, 1],
            torch.ones_like(u, dtype=torch.float32),
        ],
        -1,
    )
    X = X_OC[frame]
    return Rays(X[:, :3, 3], torch.einsum("bij,bj->bi", X[:, :3, :3], d_C))


def ray_box(rays: Rays, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit ``t`` of each ray through the box (``t_near >= t_far`` for a miss)."""
    inv = 1.0 / torch.where(
        rays.direction.abs() < 1e-9, torch.full_like(rays.direction, 1e-9), rays.direction
    )
    a = (lo - rays.origin) * inv
    b = (hi - rays.origin) * inv
    t_near = torch.minimum(a, b).amax(-1).clamp(min=1e-3)
    t_far = torch.maximum(a, b).amin(-1)
    return t_near, t_far


def render(
    field: GridField,
    rays: Rays,
    step_m: float,
    occupancy: torch.Tensor | None = None,
    jitter: bool = True,
    min_transmittance: float = 1e-3,
    min_weight: float = 1e-4,
    generator: torch.Generator | None = None,
    t_max: torch.Tensor | None = None,
) -> Rendered:
    """Volume-render ``rays`` through ``field`` (see the module docstring); the jitter draws
    from ``generator`` (a seeded one makes training repeatable). ``t_max`` (B,): each ray ends
    there (camera z, m) when it is before the box exit (``inf``: the box exit)."""
    t_near, t_far = ray_box(rays, field.lo, field.hi)
    if t_max is not None:
        t_far = torch.minimum(t_far, t_max)
    norm = rays.direction.norm(dim=-1)
    dt = step_m / norm  # step in t (camera z) that is step_m long along the ray
    length = (t_far - t_near).clamp(min=0)
    n_max = int(torch.ceil((length / dt).max()).item()) if len(length) else 0
    B = rays.origin.shape[0]
    dev = rays.origin.device
    if n_max == 0:
        z = torch.zeros(B, device=dev)
        return Rendered(torch.zeros(B, 3, device=dev), z, z, t_far, 0)
    k = torch.arange(n_max, device=dev, dtype=torch.float32)
    off = torch.rand((), device=dev, generator=generator) if jitter else torch.tensor(0.5, device=dev)
    t = t_near[:, None] + (k[None] + off) * dt[:, None]  # (B, S)
    valid = t < t_far[:, None]
    p = rays.origin[:, None] + t[..., None] * rays.direction[:, None]
    flat_p = p.reshape(-1, 3)
    keep = valid.reshape(-1)
    if occupancy is not None:
        keep = keep & field.occupied_at(occupancy, flat_p)
    ids = torch.nonzero(keep).squeeze(1)
    scale = step_m / field.unit_m
    col_ids = ids
    if min_transmittance > 0 and len(ids):
        # first pass without gradients (density only): drop the samples behind an opaque
        # stretch, and look colours up only where a sample's weight is not negligible
        with torch.no_grad():
            tau0 = torch.zeros(B * n_max, device=dev)
            tau0[ids] = field.query_density(flat_p[ids]) * scale
            tau0 = tau0.reshape(B, n_max)
            T0 = torch.exp(-(torch.cumsum(tau0, dim=1) - tau0)).reshape(-1)
            w0 = T0 * (1.0 - torch.exp(-tau0.reshape(-1)))
            ids = ids[T0[ids] > min_transmittance]
            col_ids = ids[w0[ids] > min_weight]
    n_eval = len(ids)
    tau = torch.zeros(B * n_max, device=dev)
    col = torch.zeros(B * n_max, 3, device=dev)
    if n_eval:
        tau = tau.index_put((ids,), field.query_density(flat_p[ids]) * scale)
    if len(col_ids):
        col = col.index_put((col_ids,), field.query_colour(flat_p[col_ids]))
    tau = tau.reshape(B, n_max)  # optical depth of each sample
    col = col.reshape(B, n_max, 3)
    cum = torch.cumsum(tau, dim=1)
    T = torch.exp(-(cum - tau))
    w = T * (1.0 - torch.exp(-tau))
    return Rendered(
        (w[..., None] * col).sum(1),
        w.sum(1),
        (w * t).sum(1),
        t_far.clamp(min=0),
        n_eval,
        distortion(w, t / dt[:, None] * scale, scale),
    )


def distortion(w: torch.Tensor, s: torch.Tensor, delta: float) -> torch.Tensor:
    """Mip-NeRF 360's distortion ``sum_ij w_i w_j |s_i - s_j| + sum_i w_i^2 delta / 3`` per ray,
    for weights ``w`` (B, S) at increasing positions ``s`` (B, S) with interval ``delta``,
    in O(S) with prefix sums."""
    cw = torch.cumsum(w, dim=1) - w  # weight before each sample
    cws = torch.cumsum(w * s, dim=1) - w * s
    return 2.0 * (w * (s * cw - cws)).sum(1) + (w * w).sum(1) * delta / 3.0


def render_image(
    field: GridField,
    K: NDArray[np.float64],
    X_OC: NDArray[np.float64],
    size: tuple[int, int],
    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
    step_m: float | None = None,
    chunk: int = 16384,
) -> NDArray[np.uint8]:
    """An (H, W, 3) uint8 rendering of the field from camera pose ``X_OC`` over ``background``."""
    H, W = size
    dev = field.lo.device
    vv, uu = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev), indexing="ij")
    u, v = uu.reshape(-1), vv.reshape(-1)
    Kt = torch.as_tensor(K, dtype=torch.float32, device=dev)
    Xt = torch.as_tensor(X_OC, dtype=torch.float32, device=dev)[None]
    bg = torch.tensor(background, dtype=torch.float32, device=dev)
    out = torch.empty(H * W, 3, device=dev)
    step = step_m or 0.5 * field.spacing
    with torch.no_grad():
        for s in range(0, H * W, chunk):
            sl = slice(s, s + chunk)
            rays = pixel_rays(Kt, Xt, torch.zeros_like(u[sl]), u[sl], v[sl])
            r = render(field, rays, step, None, jitter=False)
            out[sl] = r.rgb + (1 - r.opacity)[:, None] * bg
    return (out.clamp(0, 1).reshape(H, W, 3).cpu().numpy() * 255).round().astype(np.uint8)


def sample_voxels(
    field: GridField, rays: Rays, step_m: float, t_max: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every sample of ``rays`` inside the box (before ``t_max`` when given), without gradients:
    the flat index of its nearest grid point and the transmittance reaching it."""
    with torch.no_grad():
        t_near, t_far = ray_box(rays, field.lo, field.hi)
        if t_max is not None:
            t_far = torch.minimum(t_far, t_max)
        dt = step_m / rays.direction.norm(dim=-1)
        length = (t_far - t_near).clamp(min=0)
        dev = rays.origin.device
        n_max = int(torch.ceil((length / dt).max()).item()) if len(length) else 0
        if n_max == 0:
            return torch.zeros(0, dtype=torch.long, device=dev), torch.zeros(0, device=dev)
        k = torch.arange(n_max, device=dev, dtype=torch.float32)
        t = t_near[:, None] + (k[None] + 0.5) * dt[:, None]
        valid = t < t_far[:, None]
        p = rays.origin[:, None] + t[..., None] * rays.direction[:, None]
        sig = torch.zeros(valid.shape, device=dev)
        sig[valid] = field.query_density(p[valid])
        tau = sig * (step_m / field.unit_m)
        T = torch.exp(-(torch.cumsum(tau, dim=1) - tau))
        n = torch.tensor(field.shape, device=dev)
        ijk = torch.round((p[valid] - field.lo) / (field.hi - field.lo) * (n - 1)).long()
        ijk = torch.minimum(ijk.clamp(min=0), n - 1)
        flat = (ijk[:, 0] * n[1] + ijk[:, 1]) * n[2] + ijk[:, 2]
        return flat, T[valid]

"""A RealSense-D415-like depth noise model for rendered depth images.

Active stereo measures disparity ``d = f b / z`` (px) between two imagers ``b`` apart;
the model works in that domain:

- Gaussian disparity noise of std ``sigma_disparity_px``, so the depth std grows with
  the square of the distance: ``sigma_z = z^2 sigma_d / (f b)``;
- sub-pixel quantisation of the disparity to steps of ``subpixel_px`` (depth comes in
  discrete levels whose spacing also grows with ``z^2``);
- dropouts (depth 0) in a band a few pixels wide around depth discontinuities and at
  the silhouette against invalid pixels, partly random (stereo matching fails there);
- dropouts on grazing surfaces, whose normal (from depth gradients) is nearly
  perpendicular to the viewing ray;
- the valid range ``[min_depth_m, max_depth_m]``.

Depth is float32 metres along the optical axis (0 = invalid), in the OpenCV camera
frame of intrinsics ``K`` (the focal length ``K[0, 0]`` in px enters the disparity).
Everything is vectorised numpy; the result depends only on the inputs and ``rng``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass
class DepthNoiseConfig:
    """Parameters of the stereo depth noise model (defaults: D415 at 640x480)."""

    enabled: bool = True
    """When False, :func:`apply_depth_noise` returns the input unchanged."""
    baseline_m: float = 0.055
    """Stereo baseline (m): 55 mm on the D415, 50 mm on the D435."""
    sigma_disparity_px: float = 0.05
    """Std of the Gaussian disparity error (px)."""
    subpixel_px: float = 1.0 / 8.0
    """Disparity quantisation step (px)."""
    min_depth_m: float = 0.16
    """Closer returns are invalid (0)."""
    max_depth_m: float = 3.0
    """Farther returns are invalid (0)."""
    edge_jump_m: float = 0.015
    """A neighbour depth difference above this (m), or above ``edge_jump_rel * z``, is an edge."""
    edge_jump_rel: float = 0.03
    """Relative depth jump that counts as an edge."""
    edge_width_px: int = 2
    """Half-width of the dropout band around edges (px)."""
    edge_drop_prob: tuple[float, float] = (0.9, 0.35)
    """Drop probability on the edge pixel itself and at ``edge_width_px`` from it (linear between)."""
    grazing_start_deg: float = 72.0
    """Angle between surface normal and ray where dropouts start."""
    grazing_full_deg: float = 80.0
    """Angle beyond which every pixel drops (probability ramps linearly from the start)."""


def _dilate(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Binary dilation by one pixel with a 3x3 square (numpy slices only)."""
    out = mask.copy()
    out[1:, :] |= mask[:-1, :]
    out[:-1, :] |= mask[1:, :]
    row = out.copy()
    out[:, 1:] |= row[:, :-1]
    out[:, :-1] |= row[:, 1:]
    return out


def edge_mask(depth_m: NDArray[np.floating], jump_m: float, jump_rel: float) -> NDArray[np.bool_]:
    """Valid pixels next to a depth discontinuity or to an invalid (0) pixel (4-neighbourhood).

    A neighbour pair is a discontinuity when its depths differ by more than
    ``max(jump_m, jump_rel * nearer depth)``; both pixels of the pair are marked.
    """
    z = np.asarray(depth_m, dtype=np.float32)
    edge = np.zeros(z.shape, dtype=bool)
    for a, b, edge_a, edge_b in (
        (z[:, 1:], z[:, :-1], edge[:, 1:], edge[:, :-1]),
        (z[1:, :], z[:-1, :], edge[1:, :], edge[:-1, :]),
    ):
        threshold = np.maximum(np.float32(jump_m), np.float32(jump_rel) * np.minimum(a, b))
        jump = (a <= 0) | (b <= 0) | (np.abs(a - b) > threshold)
        edge_a |= jump  # views into ``edge``
        edge_b |= jump
    return edge & (z > 0)


def _normal_terms(
    z: NDArray[np.float32], K: NDArray[np.floating]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """|n . r| and |n| |r| per pixel (up to the common factor z), see :func:`grazing_angle_deg`."""
    h, w = z.shape
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    rx = ((np.arange(w, dtype=np.float32) - cx) / fx)[None, :]
    ry = ((np.arange(h, dtype=np.float32) - cy) / fy)[:, None]
    z_v, z_u = np.gradient(z)
    a = z_u / np.float32(fy)
    b = z_v / np.float32(fx)
    c = z / np.float32(fx * fy)
    nz = a * rx + b * ry + c
    norms = np.sqrt((a * a + b * b + nz * nz) * (rx * rx + ry * ry + 1.0))
    return np.abs(c), norms


def grazing_angle_deg(depth_m: NDArray[np.floating], K: NDArray[np.floating]) -> NDArray[np.float32]:
    """Per-pixel angle (deg) between the surface normal (from depth gradients) and the viewing ray.

    With the ray ``r = ((u - cx)/fx, (v - cy)/fy, 1)`` and ``P = z r``, the normal
    ``dP/du x dP/dv`` is ``z (-a, -b, a r_x + b r_y + c)`` with ``a = z_u / fy``,
    ``b = z_v / fx`` and ``c = z / (fx fy)``, and its dot product with ``r`` is ``z c``.
    Invalid pixels (z <= 0) get 90.
    """
    z = np.asarray(depth_m, dtype=np.float32)
    dot, norms = _normal_terms(z, K)
    cos = dot / np.maximum(norms, np.float32(1e-20))
    angle = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
    angle[z <= 0] = 90.0
    return angle


def _grazing_drop_prob(z: NDArray[np.float32], K: NDArray[np.floating], start_deg: float, full_deg: float):
    """Dropout probability from the grazing angle, ramping from ``start_deg`` to ``full_deg``."""
    dot, norms = _normal_terms(z, K)
    steep = dot < np.float32(np.cos(np.radians(start_deg))) * norms  # angle > start, no arccos needed
    prob = np.zeros(z.shape, dtype=np.float32)
    cos = dot[steep] / np.maximum(norms[steep], np.float32(1e-20))
    angle = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
    prob[steep] = np.clip((angle - start_deg) / max(full_deg - start_deg, 1e-6), 0.0, 1.0)
    return prob


def apply_depth_noise(
    depth_m: NDArray[np.floating],
    K: NDArray[np.floating],
    rng: np.random.Generator,
    config: DepthNoiseConfig | None = None,
) -> NDArray[np.float32]:
    """Return a noisy copy of ``depth_m`` (HxW float32 m, 0 = invalid) seen with intrinsics ``K``.

    With ``config.enabled`` False the input array itself is returned unchanged.
    """
    cfg = config or DepthNoiseConfig()
    if not cfg.enabled:
        return depth_m  # type: ignore[return-value]
    z = np.asarray(depth_m, dtype=np.float32)
    valid = z > 0
    fb = np.float32(float(K[0, 0]) * cfg.baseline_m)  # px * m

    # Dropouts decided on the clean geometry; random numbers only where a pixel may drop.
    prob = np.zeros(z.shape, dtype=np.float32)
    if cfg.edge_width_px >= 0:
        band = edge_mask(z, cfg.edge_jump_m, cfg.edge_jump_rel)
        p_near, p_far = cfg.edge_drop_prob
        prob[band] = p_near
        for k in range(1, cfg.edge_width_px + 1):
            grown = _dilate(band)
            prob[grown & ~band] = p_near + (p_far - p_near) * k / cfg.edge_width_px
            band = grown
    p_graze = _grazing_drop_prob(z, K, cfg.grazing_start_deg, cfg.grazing_full_deg)
    # Independent causes: P(drop) = 1 - (1 - p_edge)(1 - p_graze).
    prob = 1.0 - (1.0 - prob) * (1.0 - p_graze)
    maybe = valid & (prob > 0)
    drop = np.zeros(z.shape, dtype=bool)
    drop[maybe] = rng.random(int(maybe.sum()), dtype=np.float32) < prob[maybe]

    # Disparity noise and sub-pixel quantisation on the pixels that survive.
    ok = valid & ~drop
    disparity = fb / z[ok]
    if cfg.sigma_disparity_px > 0:
        disparity += np.float32(cfg.sigma_disparity_px) * rng.standard_normal(
            disparity.shape, dtype=np.float32
        )
    if cfg.subpixel_px > 0:
        step = np.float32(cfg.subpixel_px)
        disparity = np.round(disparity / step) * step
    depth = np.where(disparity > 0, fb / np.maximum(disparity, np.float32(1e-6)), 0.0).astype(np.float32)
    depth[(depth < cfg.min_depth_m) | (depth > cfg.max_depth_m)] = 0.0
    out = np.zeros(z.shape, dtype=np.float32)
    out[ok] = depth
    return out

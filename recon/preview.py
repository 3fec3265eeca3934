"""Pictures people would rather look at than read: a scan's contact sheet, a reconstructed mesh
beside its reference (numpy point-splat renders, no GPU or display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw

from recon.dataset import ScanDataset


def colorize_depth(
    depth_m: NDArray[np.float32], near_m: float | None = None, far_m: float | None = None
) -> NDArray[np.uint8]:
    """Depth (m) as a turbo-like RGB image; invalid pixels black."""
    valid = depth_m > 0
    if not np.any(valid):
        return np.zeros((*depth_m.shape, 3), np.uint8)
    lo = float(np.percentile(depth_m[valid], 1)) if near_m is None else near_m
    hi = float(np.percentile(depth_m[valid], 99)) if far_m is None else far_m
    t = np.clip((depth_m - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    # a compact polynomial approximation of the turbo colormap
    r = 0.1357 + t * (4.5974 - t * (42.3277 - t * (130.5887 - t * (150.5666 - t * 58.1375))))
    g = 0.0914 + t * (2.1856 + t * (4.8052 - t * (14.0195 - t * (4.2109 + t * 2.7747))))
    b = 0.1067 + t * (12.5925 - t * (60.1097 - t * (109.0745 - t * (88.5066 - t * 26.8183))))
    rgb = (np.clip(np.stack([r, g, b], axis=-1), 0, 1) * 255).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def contact_sheet(dataset: ScanDataset, out_path: Path | str, n: int = 8, thumb_width: int = 320) -> Path:
    """Write a PNG grid of ``n`` evenly spaced frames (colour above, depth below) and return its path."""
    out = Path(out_path)
    idx = np.linspace(0, len(dataset) - 1, num=min(n, len(dataset))).round().astype(int)
    scale = thumb_width / dataset.width
    tw, th = thumb_width, round(dataset.height * scale)
    cols = min(4, len(idx))
    rows = int(np.ceil(len(idx) / cols))
    label_h = 18
    sheet = Image.new("RGB", (cols * tw, rows * (2 * th + label_h)), (24, 24, 24))
    draw = ImageDraw.Draw(sheet)
    for k, i in enumerate(idx):
        r, c = divmod(k, cols)
        x0, y0 = c * tw, r * (2 * th + label_h)
        rec = dataset.records[i]
        draw.text((x0 + 4, y0 + 3), f"#{i}  t={rec.time_s:.2f}s  {rec.phase}", fill=(230, 230, 230))
        sheet.paste(Image.fromarray(dataset.rgb(i)).resize((tw, th)), (x0, y0 + label_h))
        sheet.paste(
            Image.fromarray(colorize_depth(dataset.depth(i))).resize((tw, th)), (x0, y0 + label_h + th)
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    return out


def _view_rotation(elev_deg: float, azim_deg: float) -> NDArray[np.float64]:
    """Rows: the image's right, up and toward-the-viewer axes for a view from (elevation, azimuth) about z."""
    e, a = np.radians(elev_deg), np.radians(azim_deg)
    back = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    right = np.array([-np.sin(a), np.cos(a), 0.0])
    return np.stack([right, np.cross(back, right), back])


def render_mesh(
    mesh: Any,
    elev_deg: float,
    azim_deg: float,
    centre: NDArray[np.float64],
    half_extent_m: float,
    size: int = 280,
    samples: int = 250_000,
    seed: int = 0,
) -> NDArray[np.uint8]:
    """An orthographic picture of ``mesh`` (a trimesh, textured, vertex-coloured or plain) seen
    from (elevation, azimuth) in degrees, ``half_extent_m`` around ``centre`` filling the image:
    dense surface samples with their colour, Lambert-shaded by a light at the viewer, z-buffered
    (nearest sample per pixel), small gaps filled from the nearest neighbour. Background white."""
    import trimesh
    from scipy import ndimage

    try:
        pts, fidx, cols = trimesh.sample.sample_surface(mesh, samples, sample_color=True, seed=seed)
        rgb = np.asarray(cols)[:, :3].astype(np.float64)
    except (AttributeError, ValueError, IndexError):
        pts, fidx = trimesh.sample.sample_surface(mesh, samples, seed=seed)
        rgb = np.full((len(pts), 3), 185.0)
    R = _view_rotation(elev_deg, azim_deg)
    q = (np.asarray(pts) - centre) @ R.T
    n = np.asarray(mesh.face_normals)[fidx] @ R.T
    shade = 0.35 + 0.65 * np.abs(n[:, 2])
    u = np.floor((q[:, 0] / half_extent_m + 1) / 2 * size).astype(np.int64)
    v = np.floor((1 - q[:, 1] / half_extent_m) / 2 * size).astype(np.int64)
    ok = (u >= 0) & (u < size) & (v >= 0) & (v < size)
    pix, depth, c = v[ok] * size + u[ok], -q[ok, 2], rgb[ok] * shade[ok, None]
    order = np.lexsort((depth, pix))  # by pixel, nearest first
    pix, c = pix[order], c[order]
    first = np.r_[True, pix[1:] != pix[:-1]]
    flat_img = np.zeros((size * size, 3))
    flat_hit = np.zeros(size * size, bool)
    flat_img[pix[first]] = c[first]
    flat_hit[pix[first]] = True
    img, hit = flat_img.reshape(size, size, 3), flat_hit.reshape(size, size)
    # fill one-pixel gaps between samples (inside the silhouette only) from the nearest hit pixel
    closed = ndimage.binary_closing(hit, iterations=2)
    _, (iy, ix) = ndimage.distance_transform_edt(~hit, return_indices=True)
    img[closed & ~hit] = img[iy, ix][closed & ~hit]
    out = np.full((size, size, 3), 255.0)
    out[closed] = img[closed]
    return np.clip(out, 0, 255).astype(np.uint8)


def mesh_comparison(
    reference: Any,
    reconstruction: Any,
    out_path: Path | str,
    title: str = "",
    views: tuple[tuple[float, float], ...] = ((25.0, -60.0), (25.0, 60.0), (-35.0, 180.0)),
    size: int = 280,
) -> Path:
    """A PNG with the reference (top row) and the reconstruction (bottom row, already placed in the
    reference's frame) seen from the same ``views`` (elevation, azimuth in degrees) at the same scale."""
    lo = np.minimum(reference.bounds[0], reconstruction.bounds[0])
    hi = np.maximum(reference.bounds[1], reconstruction.bounds[1])
    centre, half = (lo + hi) / 2, 0.58 * float(np.max(hi - lo))
    label_h, left = 22, 110
    sheet = Image.new("RGB", (left + len(views) * size, label_h + 2 * size), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    draw.text((6, 5), title, fill=(20, 20, 20))
    for r, (name, mesh) in enumerate((("reference", reference), ("reconstruction", reconstruction))):
        draw.text((6, label_h + r * size + size // 2), name, fill=(20, 20, 20))
        for k, (e, a) in enumerate(views):
            img = render_mesh(mesh, e, a, centre, half, size=size)
            sheet.paste(Image.fromarray(img), (left + k * size, label_h + r * size))
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    return out


def image_grid(images: list[Path], out_path: Path | str, cols: int = 2, width: int = 900) -> Path:
    """Stack the PNGs ``images`` into a grid ``cols`` wide (each scaled to ``width`` pixels)."""
    if not images:
        raise ValueError("image_grid: no images")
    tiles = []
    for p in images:
        im = Image.open(p).convert("RGB")
        tiles.append(im.resize((width, round(im.height * width / im.width))))
    th = max(t.height for t in tiles)
    rows = int(np.ceil(len(tiles) / cols))
    sheet = Image.new("RGB", (cols * width, rows * th), (255, 255, 255))
    for k, t in enumerate(tiles):
        sheet.paste(t, ((k % cols) * width, (k // cols) * th))
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    return out

"""Pictures of a scan people would rather look at than read: the contact sheet."""

from __future__ import annotations

from pathlib import Path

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

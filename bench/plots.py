"""Pictures for benchmark notes: the confidence map (red confident, grey unseen, as in the thesis)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from robot.coverage import ConfidenceMap


def plot_confidence_maps(
    maps: list[tuple[str, Path]],
    out_png: Path,
    views: tuple[tuple[float, float], ...] = ((25, -60), (-25, 120)),
) -> Path:
    """One column per map (title, coverage .npz), one row per view; voxels coloured grey -> red by confidence."""
    fig = plt.figure(figsize=(4.2 * len(maps), 4.0 * len(views)))
    for c, (title, path) in enumerate(maps):
        cmap = ConfidenceMap.load(path)
        p = cmap.positions_M
        conf = np.clip(cmap.confidence, 0.0, 1.0)
        colors = np.stack([0.55 + 0.45 * conf, 0.55 * (1 - conf), 0.55 * (1 - conf)], axis=1)
        for r, (elev, azim) in enumerate(views):
            ax = fig.add_subplot(len(views), len(maps), r * len(maps) + c + 1, projection="3d")
            ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=colors, s=3, depthshade=False)
            ax.view_init(elev=elev, azim=azim)
            ax.set_box_aspect(np.ptp(p, axis=0) + 1e-6)
            ax.set_axis_off()
            if r == 0:
                ax.set_title(f"{title}\nobserved {cmap.observed_fraction():.1%}")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png

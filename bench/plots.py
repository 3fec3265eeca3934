"""Pictures for benchmark notes: the confidence map (red confident, grey unseen, as in the thesis)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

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


def plot_collision_pieces(asset_dir: Path | str, out_png: Path | str, title: str | None = None) -> Path:
    """The visual mesh beside its convex collision pieces (one colour each), from an asset folder."""
    import trimesh
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    folder = Path(asset_dir)
    pieces = sorted((folder / "collision").glob("*.obj"))
    visual = next(iter(sorted((folder / "visual").glob("*.obj"))), None)
    fig = plt.figure(figsize=(10, 5))
    cmap = plt.get_cmap("tab20")
    meshes: list[tuple[str, list[Any]]] = [
        ("visual mesh", [trimesh.load(visual, force="mesh")] if visual else []),
        (f"{len(pieces)} convex pieces", [trimesh.load(p, force="mesh") for p in pieces]),
    ]
    lo = np.min([m.bounds[0] for _, ms in meshes for m in ms], axis=0)
    hi = np.max([m.bounds[1] for _, ms in meshes for m in ms], axis=0)
    for k, (label, ms) in enumerate(meshes):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        for i, m in enumerate(ms):
            colour = (0.75, 0.75, 0.78, 1.0) if k == 0 else cmap(i % 20)
            ax.add_collection3d(
                Poly3DCollection(np.asarray(m.triangles), facecolor=colour, edgecolor=(0, 0, 0, 0.08), lw=0.2)
            )
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(hi - lo)
        ax.view_init(elev=28, azim=-60)
        ax.set_title(label)
        ax.set_axis_off()
    fig.suptitle(title or folder.name)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out


SEED_RATES = (
    ("hole_rate_true_pose", "whole surface", "o"),
    ("gripper_only_hole_rate_true_pose", "only the gripper's rays reach", "v"),
    ("elsewhere_hole_rate_true_pose", "elsewhere", "s"),
)
"""What :func:`plot_seed_holes` draws per seed: the row's key, its legend and marker."""


def plot_seed_holes(rows: list[dict[str, Any]], out_png: Path | str) -> Path:
    """:mod:`bench.neural_ablation` rows trained with several seeds (``seed`` set): one panel per
    object, per variant a dot per seed for each of :data:`SEED_RATES` (the hole rates at the true
    placement), so that a difference between two variants can be read against the seeds' spread."""
    seeded = [r for r in rows if "seed" in r]
    if not seeded:
        raise ValueError("plot_seed_holes: no row has a seed (run bench.neural_ablation --seeds N)")
    objects = list(dict.fromkeys(r["object"] for r in seeded))
    fig, axes = plt.subplots(1, len(objects), figsize=(4.0 * len(objects), 3.6), squeeze=False)
    for ax, obj in zip(axes[0], objects, strict=True):
        mine = [r for r in seeded if r["object"] == obj]
        variants = list(dict.fromkeys(r["variant"] for r in mine))
        for j, (key, label, marker) in enumerate(SEED_RATES):
            for x, v in enumerate(variants):
                ys = [
                    float(r[key]) for r in mine if r["variant"] == v and isinstance(r.get(key), int | float)
                ]
                xs = (
                    x + (j - 1) * 0.22 + np.linspace(-0.05, 0.05, len(ys))
                    if len(ys) > 1
                    else [x + (j - 1) * 0.22]
                )
                ax.scatter(xs, ys, marker=marker, color=f"C{j}", label=label if x == 0 else None, s=28)
        ax.set_xticks(range(len(variants)), variants)
        ax.set_title(obj)
        ax.set_ylabel("hole rate (5 mm), true placement")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="upper center", ncol=len(SEED_RATES), fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> None:
    """``python -m bench.plots seeds JSON [JSON ...] --out PNG``: :func:`plot_seed_holes` of
    :mod:`bench.neural_ablation` result files (their ``rows``)."""
    import argparse
    import json

    ap = argparse.ArgumentParser(description=main.__doc__)
    sub = ap.add_subparsers(dest="what", required=True)
    seeds = sub.add_parser("seeds", help="the hole rates of bench.neural_ablation --seeds runs, per seed")
    seeds.add_argument("json", nargs="+", type=Path)
    seeds.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    rows: list[dict[str, Any]] = []
    for p in args.json:
        try:
            rows += json.loads(p.read_text(encoding="utf-8"))["rows"]
        except (OSError, ValueError, KeyError) as exc:
            raise SystemExit(
                f"{p}: not a bench.neural_ablation result file ({type(exc).__name__}: {exc})"
            ) from exc
    try:
        print(plot_seed_holes(rows, args.out))
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc


if __name__ == "__main__":
    main()

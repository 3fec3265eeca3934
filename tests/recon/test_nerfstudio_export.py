"""``scancell export nerfstudio`` on the shared simulated scan: files, masks, depth and poses
agree with the scan and with the reconstructed surface."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer
from PIL import Image
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from recon.dataset import ScanDataset
from recon.mesh import load_mesh
from recon.pipeline import ReconResult


def test_export_nerfstudio_matches_the_scan_and_surface(
    scan_dir: Path, recon_run: ReconResult, tmp_path: Path
) -> None:
    from server.commands.export import register

    app = typer.Typer()
    register(app)
    out = tmp_path / "ns"
    run = recon_run.out_dir
    r = CliRunner().invoke(
        app, ["export", "nerfstudio", str(scan_dir), str(out), "--run", str(run), "--every", "8"]
    )
    assert r.exit_code == 0, r.output
    meta = json.loads((out / "transforms.json").read_text())
    ds = ScanDataset(scan_dir)
    assert len(meta["frames"]) == len(range(0, len(ds), 8))
    assert (meta["w"], meta["h"]) == (ds.width, ds.height)
    assert np.allclose([meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"]], ds.K[[0, 1, 0, 1], [0, 1, 2, 2]])
    surface = cKDTree(np.asarray(load_mesh(run / "fusion/raw.ply").vertices))
    for k, fr in enumerate(meta["frames"]):
        i = 8 * k
        rgba = np.asarray(Image.open(out / fr["file_path"]))
        keep = np.asarray(Image.open(out / fr["mask_path"]))
        depth = (
            np.asarray(Image.open(out / fr["depth_file_path"])).astype(np.float64)
            * meta["depth_unit_scale_factor"]
        )
        obj = np.asarray(Image.open(run / "segmentation/masks" / f"{i:06d}.png")) > 127
        grip = np.asarray(Image.open(run / "segmentation/gripper_masks" / f"{i:06d}.png")) > 127
        assert rgba.shape == (ds.height, ds.width, 4) and rgba.dtype == np.uint8
        assert np.array_equal(rgba[..., :3], ds.rgb(i))
        assert np.array_equal(rgba[..., 3] > 0, obj & ~grip)  # alpha: the object, never the gripper
        assert np.array_equal(keep == 0, grip)  # mask_path leaves the gripper out of the loss
        assert np.abs(depth - ds.depth(i)).max() <= 0.0006
        # object pixels back-projected with the exported pose (OpenGL camera axes: x right,
        # y up, looking down -z) land on the backend's surface in O
        vs, us = np.nonzero((rgba[..., 3] > 0) & (depth > 0))
        z = depth[vs, us]
        p_gl = np.stack([(us - meta["cx"]) * z / meta["fl_x"], -(vs - meta["cy"]) * z / meta["fl_y"], -z], 1)
        T = np.asarray(fr["transform_matrix"])
        p_O = p_gl @ T[:3, :3].T + T[:3, 3]
        d, _ = surface.query(p_O)
        assert np.median(d) < 0.002 and np.percentile(d, 90) < 0.004, (i, np.percentile(d, [50, 90]))

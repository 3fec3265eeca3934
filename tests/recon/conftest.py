"""One small simulated scan per test session, and one pipeline run on it, shared by the recon tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from recon.pipeline import ReconConfig, ReconResult, reconstruct


def fast_config() -> ReconConfig:
    """A lighter configuration so the whole recon test folder stays well under 90 s."""
    cfg = ReconConfig()
    cfg.segmentation.grabcut = False  # noise-free scan: the depth edges are exact
    cfg.tsdf.max_frames = 30
    cfg.tsdf.voxels_across = 70
    cfg.texture.resolution_px = 256
    cfg.texture.frames = 6
    cfg.mesh.target_faces = 8000
    return cfg


@pytest.fixture(scope="session")
def scan_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Scripted capture of the demo can at 10 Hz, noise off (about 85 frames)."""
    from robot.sim.scripted_capture import ScriptedCaptureConfig, run_scripted_capture

    root = tmp_path_factory.mktemp("recon_scan")
    os.environ["SCANCELL_CACHE_DIR"] = str(root / "cache")
    cfg = ScriptedCaptureConfig(object_source="can", depth_noise=False, capture_hz=10.0)
    return run_scripted_capture(cfg, root / "scan_can").dataset_dir


@pytest.fixture(scope="session")
def recon_run(scan_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> ReconResult:
    """The pipeline run on :func:`scan_dir` with :func:`fast_config`."""
    return reconstruct(scan_dir, tmp_path_factory.mktemp("recon_out") / "run", fast_config())

"""The full bin-to-bin loop on two generated objects (slow: about two minutes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from recon.dataset import ScanDataset
from robot.events import Event, GraspsChosen, ObjectFinished
from robot.procedure import approach_bucket, reaches_around
from robot.sim.scan_run import SimRunConfig, run_sim
from robot.transforms import make_pose, rot_y

pytestmark = pytest.mark.slow


def test_loop_scans_two_objects_into_the_output_bin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SCANCELL_CACHE_DIR", str(tmp_path / "cache"))
    events: list[Event] = []
    result = run_sim(SimRunConfig(objects=("box", "can"), seed=0), tmp_path / "scans", events.append)
    assert result.final_location == {"box": "output_bin", "can": "output_bin"}
    scanned = [r for r in result.reports if r.outcome == "scanned"]
    assert len(scanned) == 2
    assert sorted(r.extra["sim_object"] for r in scanned) == ["box", "can"]
    for r in scanned:
        assert r.dataset_dir is not None
        ds = ScanDataset(r.dataset_dir)
        grasps = {rec.grasp_index for rec in ds.records}
        assert {0, 1} <= grasps, "frames of both displays of the pair"
        assert grasps == set(range(len(ds.meta.grasps))), "and of every regrasp"
        assert 2 <= len(ds.meta.grasps) <= 4 and all("X_GO_estimate" in g for g in ds.meta.grasps)
        assert ds.has_ground_truth()
        assert r.extra["pair_abs_dot"] <= 0.3, "near-perpendicular display grasps"
        # the more vertical grasp of the pair goes second (4.5.2)
        X1, X2 = (np.asarray(g["X_WG"]) for g in ds.meta.grasps[:2])
        assert -X2[2, 0] >= -X1[2, 0] - 1e-9
        # the confidence map is stored with the scan; regrasps stop once eq. 4.17 holds or the budget is spent
        cov = ds.meta.extra["coverage"]
        assert (r.dataset_dir / "coverage.npz").is_file()
        assert cov["observed_final"] >= cov["observed_after_pair"]
        assert cov["observed_final"] >= 0.95 or len(ds.meta.grasps) == 4
    kinds = {e.kind for e in events}
    assert {
        "phase_changed",
        "cloud_observed",
        "candidates_scored",
        "grasps_chosen",
        "frame_captured",
    } <= kinds
    finished = [e for e in events if isinstance(e, ObjectFinished)]
    assert len(finished) == len(result.reports)
    assert any(isinstance(e, GraspsChosen) and e.purpose == "display_pair" for e in events)


def test_grasp_direction_helpers() -> None:
    down = make_pose(rot_y(np.pi / 2), [0.5, 0.0, 0.3])  # G's x along -z of W
    assert approach_bucket(down) == 5
    toward_base = make_pose(rot_y(0.0) @ np.diag([-1.0, -1.0, 1.0]), [0.5, 0.0, 0.3])  # x along -x of W
    assert reaches_around(toward_base)
    assert not reaches_around(down)

"""ScanDataset round trip and bad-input handling."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from recon.dataset import (
    FrameRecord,
    ScanDataset,
    ScanDatasetWriter,
    ScanMeta,
    depth_to_png_mm,
    png_mm_to_depth,
)
from robot.errors import DatasetError


def _meta(w: int = 32, h: int = 24) -> ScanMeta:
    K = [[30.0, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]]
    return ScanMeta(object_name="box", camera_name="scan", K=K, X_WC=np.eye(4).tolist(), width=w, height=h)


def _record(t: float) -> FrameRecord:
    return FrameRecord(
        index=0,
        time_s=t,
        q=[0.0] * 7,
        X_WG=np.eye(4).tolist(),
        gripper_width_m=0.05,
        grasp_index=0,
        phase="display",
    )


def _write(root: Path, n: int = 3) -> Path:
    rng = np.random.default_rng(0)
    with ScanDatasetWriter(root, _meta()) as w:
        for i in range(n):
            rgb = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
            depth = rng.uniform(0.3, 0.9, (24, 32)).astype(np.float32)
            depth[0, 0] = 0.0
            w.add_frame(
                rgb, depth, _record(i / 30), gt_X_WO=np.eye(4), gt_object_mask=np.zeros((24, 32), np.uint8)
            )
    return root


def test_round_trip(tmp_path: Path) -> None:
    root = _write(tmp_path / "scan")
    ds = ScanDataset(root)
    assert len(ds) == 3
    assert ds.meta.complete and ds.meta.n_frames == 3
    assert ds.rgb(1).shape == (24, 32, 3)
    d = ds.depth(2)
    assert d.dtype == np.float32 and d[0, 0] == 0.0 and 0.29 < d[1, 1] < 0.91
    assert ds.has_ground_truth()
    np.testing.assert_allclose(ds.gt_X_WO(0), np.eye(4))
    np.testing.assert_allclose(ds.K, np.asarray(_meta().K))
    assert [r.index for r in ds.records] == [0, 1, 2]
    assert not list(tmp_path.glob(".scan.partial-*"))


def test_depth_millimetre_quantisation() -> None:
    d = np.array([[0.0, 0.5004, 1.2346, 70.0]], dtype=np.float32)
    mm = depth_to_png_mm(d)
    assert mm.tolist() == [[0, 500, 1235, 0]]
    np.testing.assert_allclose(png_mm_to_depth(mm), [[0.0, 0.5, 1.235, 0.0]], atol=1e-6)


def test_crash_leaves_nothing_that_looks_complete(tmp_path: Path) -> None:
    root = tmp_path / "scan"
    with pytest.raises(RuntimeError), ScanDatasetWriter(root, _meta()) as w:
        w.add_frame(np.zeros((24, 32, 3), np.uint8), np.zeros((24, 32), np.float32), _record(0))
        raise RuntimeError("simulated crash")
    assert not root.exists()
    assert not list(tmp_path.iterdir())


def test_refuses_to_overwrite(tmp_path: Path) -> None:
    root = _write(tmp_path / "scan")
    with pytest.raises(DatasetError, match="already exists"):
        ScanDatasetWriter(root, _meta())


def test_wrong_frame_shape_is_named(tmp_path: Path) -> None:
    w = ScanDatasetWriter(tmp_path / "scan", _meta())
    with pytest.raises(DatasetError, match="frame 0: rgb"):
        w.add_frame(np.zeros((10, 10, 3), np.uint8), np.zeros((24, 32), np.float32), _record(0))
    w.abort()


def test_bad_inputs_are_named(tmp_path: Path) -> None:
    root = _write(tmp_path / "scan")
    (root / "depth" / "000001.png").write_bytes(b"not a png")
    ds = ScanDataset(root)
    with pytest.raises(DatasetError, match=r"000001\.png.*corrupt"):
        ds.depth(1)
    (root / "rgb" / "000002.png").unlink()
    with pytest.raises(DatasetError, match="2 rgb frames, 3 depth frames"):
        ScanDataset(root)
    (root / "cam_K.txt").write_text("1 2\n3 4\n")
    with pytest.raises(DatasetError, match="3x3"):
        ScanDataset(root)
    meta = json.loads((root / "meta.json").read_text())
    del meta["K"]
    (root / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="lacks K"):
        ScanDataset(root)
    with pytest.raises(DatasetError, match="does not exist"):
        ScanDataset(tmp_path / "nope")

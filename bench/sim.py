"""Speed of the digital twin: rendering, physics during the display, one captured full turn.

    python -m bench.sim --json bench/results/sim.json [--object box]

Figures:
- ``render_fps``: RGB + depth + segmentation renders of the 640x480 scanning camera per second
  (the object held at the display pose), target >= 15;
- ``physics_realtime_factor``: sim seconds per wall second of the wrist sweep with no capture,
  holding the object, target >= 5;
- ``capture_wall_s`` / ``capture_sim_s``: one full captured turn (30 Hz, D415-like noise on,
  ground truth and PNG writing included).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from bench.report import write_results
from robot.sim.scripted_capture import ScriptedCapture, ScriptedCaptureConfig


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=Path("bench/results/sim.json"))
    ap.add_argument("--object", default="box", help="demo object name or mesh path")
    ap.add_argument("--renders", type=int, default=120)
    args = ap.parse_args(argv)

    cap = ScriptedCapture(ScriptedCaptureConfig(object_source=args.object, depth_noise=True))
    try:
        cap.pick()
        sweep = cap.to_display()
        # rendering: RGB + depth + segmentation of the scan camera, at the display pose
        cap.cell.render("scan")  # warm-up (context creation)
        t = time.perf_counter()
        for _ in range(args.renders):
            cap.cell.render("scan", rgb=True, depth=True, segmentation=True)
        render_fps = args.renders / (time.perf_counter() - t)
        t = time.perf_counter()
        for _ in range(args.renders):
            cap.cell.capture("scan")
        capture_fps = args.renders / (time.perf_counter() - t)
        # physics only: the same sweep with no camera
        dry_wall = cap.sweep_without_capture(sweep)
        rtf = sweep.duration_s / dry_wall
        # one captured full turn, written as a dataset
        with tempfile.TemporaryDirectory() as tmp:
            writer, wall, follow = cap.display(sweep, Path(tmp) / "scan")
            n = writer.n_frames
            writer.close()
        results = {
            "object": args.object,
            "render_fps": render_fps,
            "capture_fps_with_noise": capture_fps,
            "physics_realtime_factor": rtf,
            "capture_wall_s": wall,
            "capture_sim_s": sweep.duration_s,
            "capture_frames": n,
            "follow_error_mm": follow * 1e3,
            "timestep_s": float(cap.cell.model.opt.timestep),
        }
    finally:
        cap.close()
    targets = {"render_fps": 15.0, "physics_realtime_factor": 5.0}
    rows = [
        {
            "figure": k,
            "value": float(np.round(v, 3)) if isinstance(v, float) else v,
            "target": targets.get(k, ""),
        }
        for k, v in results.items()
    ]
    write_results(args.json, "bench.sim", results, rows)


if __name__ == "__main__":
    main()

"""Import a scan recorded elsewhere in the BundleSDF layout as a ScanDataset.

Input layout: ``rgb/*.png``, ``depth/*.png`` (uint16 mm), ``cam_K.txt`` (3x3), optional
``masks/*.png`` and ``ob_in_cam/*.txt`` (4x4 ``X_CO``). There are no robot kinematics: the
frames get ``X_WG`` = identity and grasp index -1, meta.json has no grasps and
``X_WC`` = identity, so the pipeline tracks model-free (frame-to-model registration) or
uses the given poses, and takes the given masks.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
from PIL import Image

from recon.dataset import SCHEMA_VERSION, FrameRecord, read_matrix, write_matrix
from robot.errors import DatasetError


def import_bundlesdf(
    src: Path | str, dst: Path | str, object_name: str | None = None, overwrite: bool = False
) -> Path:
    """Copy the BundleSDF folder ``src`` into a new ScanDataset at ``dst``; returns ``dst``.

    Raises DatasetError naming the file when K is not 3x3, frames are missing, or the
    counts of rgb, depth, masks and poses differ.
    """
    s, d = Path(src), Path(dst)
    if not s.is_dir():
        raise DatasetError(f"{s}: folder does not exist")
    K = read_matrix(s / "cam_K.txt", (3, 3))
    rgb = sorted((s / "rgb").glob("*.png")) + sorted((s / "rgb").glob("*.jpg"))
    depth = sorted((s / "depth").glob("*.png"))
    if not rgb:
        raise DatasetError(f"{s / 'rgb'}: no frames")
    if len(rgb) != len(depth):
        raise DatasetError(f"{s}: {len(rgb)} rgb frames and {len(depth)} depth frames differ")
    for sub, ext in (("masks", "png"), ("ob_in_cam", "txt")):
        if (s / sub).is_dir():
            n = len(list((s / sub).glob(f"*.{ext}")))
            if n != len(rgb):
                raise DatasetError(f"{s / sub}: {n} files for {len(rgb)} frames")
    if d.exists():
        if not overwrite:
            raise DatasetError(f"{d}: already exists (pass overwrite=True to replace it)")
        shutil.rmtree(d)
    stage = d.parent / f".{d.name}.partial"
    shutil.rmtree(stage, ignore_errors=True)
    for sub in ("rgb", "depth"):
        (stage / sub).mkdir(parents=True)
    try:
        with Image.open(rgb[0]) as im:
            w, h = im.size
    except OSError as exc:
        raise DatasetError(f"{rgb[0]}: frame 0 is corrupt ({exc})") from exc
    lines = []
    for i, (r, z) in enumerate(zip(rgb, depth, strict=True)):
        if r.suffix == ".png":
            shutil.copyfile(r, stage / "rgb" / f"{i:06d}.png")
        else:
            Image.open(r).convert("RGB").save(stage / "rgb" / f"{i:06d}.png")
        shutil.copyfile(z, stage / "depth" / f"{i:06d}.png")
        rec = FrameRecord(i, float(i) / 30.0, [0.0] * 7, np.eye(4).tolist(), 0.0, -1, "imported")
        lines.append(rec.to_json())
    for sub, ext in (("masks", "png"), ("ob_in_cam", "txt")):
        if (s / sub).is_dir():
            (stage / sub).mkdir()
            for i, f in enumerate(sorted((s / sub).glob(f"*.{ext}"))):
                shutil.copyfile(f, stage / sub / f"{i:06d}.{ext}")
    (stage / "frames.jsonl").write_text("\n".join(lines) + "\n", encoding="utf-8")
    write_matrix(stage / "cam_K.txt", K)
    meta = {
        "schema_version": SCHEMA_VERSION,
        "object_name": object_name or s.name,
        "camera_name": "imported",
        "K": K.tolist(),
        "X_WC": np.eye(4).tolist(),
        "width": w,
        "height": h,
        "simulated": False,
        "grasps": [],
        "extra": {"source": "bundlesdf", "imported_from": str(s)},
        "n_frames": len(rgb),
        "complete": True,
    }
    (stage / "meta.json").write_text(json.dumps(meta, indent=2), encoding="utf-8")
    stage.replace(d)
    return d

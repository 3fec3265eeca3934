"""GLB preview, report.json and the zip bundle of an Asset folder."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from PIL import Image

from recon.uv_bake import atomic_write


def write_glb(
    path: Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    uvs: np.ndarray | None = None,
    texture: Image.Image | None = None,
) -> Path:
    """Write a textured GLB preview (metres, frame O; glTF is y-up, the geometry is not rotated)."""
    visual = None
    if uvs is not None and texture is not None:
        visual = trimesh.visual.TextureVisuals(uv=np.asarray(uvs), image=texture)
    mesh = trimesh.Trimesh(np.asarray(vertices), np.asarray(faces), visual=visual, process=False)
    data = mesh.export(file_type="glb")
    atomic_write(Path(path), data if isinstance(data, bytes) else str(data).encode())
    return Path(path)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def write_report(folder: Path, report: dict[str, Any]) -> Path:
    """Write ``<folder>/report.json`` (numpy values and paths made JSON-ready, NaN as null)."""
    path = Path(folder) / "report.json"
    atomic_write(path, json.dumps(_jsonable(report), indent=2, sort_keys=False).encode())
    return path


def read_report(folder: Path) -> dict[str, Any]:
    """The report.json of an asset folder ({} when it has none)."""
    path = Path(folder) / "report.json"
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}


def write_bundle(folder: Path, zip_path: Path | None = None) -> Path:
    """Zip the asset folder (every file, paths relative to it); default ``<folder>/<folder name>.zip``."""
    folder = Path(folder)
    out = Path(zip_path) if zip_path is not None else folder / f"{folder.name}.zip"
    tmp = out.with_name(f".{out.name}.tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.rglob("*")):
            if (
                p.is_file()
                and p.resolve() not in (out.resolve(), tmp.resolve())
                and not p.name.startswith(".")
            ):
                zf.write(p, p.relative_to(folder).as_posix())
    tmp.replace(out)
    return out

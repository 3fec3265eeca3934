"""Scan -> textured, watertight visual mesh: stages chained, each resumable from disk.

Stages and their outputs under the run folder ``out``::

    masks/000000.png gripper_masks/...    segmentation  (object and gripper masks, uint8 0/255)
    ob_in_cam/000000.txt tracking.json    tracking      (X_CO per frame, BundleSDF style)
    fusion/raw.ply fusion/observed.npy    fusion        (backend surface in O, observed flags)
    mesh/mesh.ply mesh/mesh.json          mesh          (closed, decimated, canonical frame O')
    visual/<name>.obj .mtl .png .glb      texture
    config.json report.json stages/<stage>.json

A stage writes into a hidden staging folder and renames it into place, then records a
marker ``stages/<stage>.json`` with the hash of its inputs (dataset fingerprint, its
config section, the hashes of the stages it reads). A rerun skips every stage whose
marker matches, so a crashed or killed run resumes at the stage it stopped in, and a
changed config redoes only the stages it reaches. Progress goes to ``progress(fraction,
message)`` over the whole run; per-stage wall times land in report.json.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from PIL import Image

from recon.backends import BACKENDS, FusionInput
from recon.backends.neural import NeuralConfig
from recon.backends.tsdf import TSDFConfig
from recon.dataset import (
    INITIAL_OBSERVATION,
    ScanDataset,
    read_initial_observation,
    read_initial_rays,
    read_matrix,
    write_matrix,
)
from recon.mesh import MeshConfig, build_mesh, load_mesh
from recon.prompts import Prompt, segment_with_prompts
from recon.registration import has_kinematics
from recon.segmentation import Segmenter, SegmenterConfig, gripper_depths, gripper_volume_O
from recon.texture import TextureConfig, bake, write_visual
from recon.tracking import Tracker, TrackerConfig
from robot.errors import DatasetError
from robot.transforms import invert, transform_points

Progress = Callable[[float, str], None]
STAGES = ("segmentation", "tracking", "fusion", "mesh", "texture")
"""Stage names in run order."""
_WEIGHTS = {"segmentation": 0.3, "tracking": 0.2, "fusion": 0.3, "mesh": 0.05, "texture": 0.15}
PIPELINE_VERSION = 1
"""Bumped when a stage's output format or algorithm changes (invalidates old markers)."""


@dataclass
class ReconConfig:
    """Everything :func:`reconstruct` does, section by section (saved as config.json)."""

    backend: str = "tsdf"
    """Reconstruction backend name in :data:`recon.backends.BACKENDS`."""
    segmentation: SegmenterConfig = field(default_factory=SegmenterConfig)
    """Automatic gripper/object masks."""
    prompts: list[Prompt] = field(default_factory=list)
    """Click prompts; when given, object masks come from :func:`segment_with_prompts`."""
    use_dataset_masks: bool = True
    """Without kinematics, take object masks from the dataset's masks/ folder when present."""
    tracking: TrackerConfig = field(default_factory=TrackerConfig)
    """Kinematic prior + ICP tracking."""
    tsdf: TSDFConfig = field(default_factory=TSDFConfig)
    """The ``tsdf`` backend."""
    neural: NeuralConfig = field(default_factory=NeuralConfig)
    """The ``neural`` backend."""
    mesh: MeshConfig = field(default_factory=MeshConfig)
    """Mesh clean-up, closing and decimation."""
    texture: TextureConfig = field(default_factory=TextureConfig)
    """Texture baking."""
    texture_enabled: bool = True
    """Bake a texture (else vertex colours only)."""
    workers: int = 2
    """Threads that segment frames in parallel (capped by the CPU count; results do not depend on it)."""


@dataclass
class ReconResult:
    """Where a run put its outputs and what it measured."""

    out_dir: Path
    report: dict[str, Any]
    """The contents of report.json."""
    ran: list[str]
    """Stages that ran (not resumed from disk) in this call."""


def _hash(*parts: Any) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def dataset_fingerprint(ds: ScanDataset) -> str:
    """Hash of meta.json, frames.jsonl and the names and sizes of the frame files."""
    files = [ds.root / "meta.json", ds.root / "frames.jsonl"]
    listing = [
        (p.name, p.stat().st_size)
        for sub in ("rgb", "depth", "masks")
        if (ds.root / sub).is_dir()
        for p in sorted((ds.root / sub).glob("*.png"))
    ]
    return _hash([f.read_text(encoding="utf-8") for f in files if f.exists()], listing)


class _Run:
    def __init__(self, ds: ScanDataset, out: Path, cfg: ReconConfig, progress: Progress) -> None:
        self.ds, self.out, self.cfg, self.progress = ds, out, cfg, progress
        self.hashes: dict[str, str] = {}
        self.timings: dict[str, float] = {}
        self.info: dict[str, Any] = {}
        self.ran: list[str] = []
        self.fp = dataset_fingerprint(ds)
        self.done = 0.0

    def stage(
        self, name: str, section: Any, deps: tuple[str, ...], fn: Callable[[Path], dict[str, Any]]
    ) -> None:
        key = _hash(PIPELINE_VERSION, name, self.fp, section, [self.hashes[d] for d in deps])
        self.hashes[name] = key
        marker = self.out / "stages" / f"{name}.json"
        w = _WEIGHTS[name]
        if marker.is_file() and (self.out / name).exists():
            m = json.loads(marker.read_text(encoding="utf-8"))
            if m.get("hash") == key:
                self.timings[name] = float(m.get("wall_s", 0.0))
                self.info[name] = m.get("info", {})
                self.done += w
                self.progress(self.done, f"{name}: up to date")
                return
        stage_dir = self.out / f".{name}.partial"
        shutil.rmtree(stage_dir, ignore_errors=True)
        stage_dir.mkdir(parents=True)
        base = self.done

        def sub(f: float, msg: str) -> None:
            self.progress(base + w * min(max(f, 0.0), 1.0), f"{name}: {msg}")

        self._sub = sub
        t0 = time.perf_counter()
        info = fn(stage_dir)
        wall = time.perf_counter() - t0
        final = self.out / name
        shutil.rmtree(final, ignore_errors=True)
        stage_dir.replace(final)
        marker.parent.mkdir(parents=True, exist_ok=True)
        tmp = marker.with_suffix(".tmp")
        tmp.write_text(
            json.dumps({"hash": key, "wall_s": wall, "info": info}, indent=2, default=float), encoding="utf-8"
        )
        tmp.replace(marker)
        self.timings[name], self.info[name] = wall, info
        self.ran.append(name)
        self.done += w
        self.progress(self.done, f"{name}: done in {wall:.1f} s")


def _png(path: Path, a: np.ndarray) -> None:
    Image.fromarray(a).save(path, compress_level=1)


def _read_masks(folder: Path, n: int, what: str) -> list[np.ndarray]:
    out = []
    for i in range(n):
        p = folder / f"{i:06d}.png"
        if not p.is_file():
            raise DatasetError(f"{p}: {what} of frame {i} is missing")
        try:
            a = np.asarray(Image.open(p))
        except OSError as exc:
            raise DatasetError(f"{p}: {what} of frame {i} is corrupt ({exc})") from exc
        out.append(((a if a.ndim == 2 else a[..., 0]) > 127).astype(np.uint8) * 255)
    return out


def reconstruct(
    dataset: ScanDataset | Path | str,
    out_dir: Path | str,
    config: ReconConfig | None = None,
    progress: Progress | None = None,
) -> ReconResult:
    """Run (or resume) the pipeline on ``dataset`` into ``out_dir``; returns the report.

    Raises :class:`robot.errors.DatasetError` naming the file or frame on bad input; the
    outputs of stages that finished stay in place, so a rerun after the fix resumes.
    """
    cfg = config or ReconConfig()
    ds = dataset if isinstance(dataset, ScanDataset) else ScanDataset(dataset)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2, default=str), encoding="utf-8")
    report = progress or (lambda f, s: None)
    run = _Run(ds, out, cfg, report)
    n, kin = len(ds), has_kinematics(ds)
    name = ds.meta.object_name or "object"
    t_all = time.perf_counter()

    def seg_stage(d: Path) -> dict[str, Any]:
        (d / "masks").mkdir()
        (d / "gripper_masks").mkdir()
        seg = Segmenter(cfg.segmentation, ds.K, ds.X_WC)

        def frame_masks(i: int) -> tuple[np.ndarray, np.ndarray]:
            rec, depth = ds.records[i], ds.depth(i)
            if not np.any(depth > 0):
                raise DatasetError(
                    f"{ds.root / 'depth' / f'{i:06d}.png'}: frame {i} has no valid depth (all zero)"
                )
            if kin:
                return seg.masks(ds.rgb(i), depth, rec.X_WG_array, rec.gripper_width_m)
            return np.zeros(depth.shape, np.uint8), np.zeros(depth.shape, np.uint8)

        # frames are independent; PNG decoding, GrabCut and most of numpy release the GIL
        grips, objs = [], []
        pool = ThreadPoolExecutor(max_workers=max(1, min(cfg.workers, os.cpu_count() or 1)))
        try:
            for i, (o, g) in enumerate(pool.map(frame_masks, range(n))):
                objs.append(o)
                grips.append(g)
                run._sub(0.8 * (i + 1) / n, f"frame {i + 1}/{n}")
        finally:
            pool.shutdown(wait=True, cancel_futures=True)  # a bad frame: the rest are not started
        if cfg.prompts:
            objs = segment_with_prompts(ds, cfg.prompts, gripper_masks=grips, config=cfg.segmentation)
        elif not kin and cfg.use_dataset_masks and (ds.root / "masks").is_dir():
            objs = _read_masks(ds.root / "masks", n, "object mask")
        empty = [i for i, o in enumerate(objs) if not o.any()]
        if len(empty) == n:
            raise DatasetError(f"{ds.root}: every object mask is empty (give masks/ or click prompts)")
        for i in range(n):
            _png(d / "masks" / f"{i:06d}.png", objs[i])
            _png(d / "gripper_masks" / f"{i:06d}.png", grips[i])
        return {"empty_mask_frames": empty, "kinematics": kin, "prompted": bool(cfg.prompts)}

    run.stage("segmentation", [asdict(cfg.segmentation), [asdict(p) for p in cfg.prompts]], (), seg_stage)
    objs = _read_masks(out / "segmentation" / "masks", n, "object mask")
    grips = _read_masks(out / "segmentation" / "gripper_masks", n, "gripper mask")

    def track_stage(d: Path) -> dict[str, Any]:
        (d / "ob_in_cam").mkdir()
        given = ds.root / "ob_in_cam"
        if not kin and given.is_dir():
            files = sorted(given.glob("*.txt"))
            if len(files) != n:
                raise DatasetError(f"{given}: {len(files)} poses for {n} frames")
            poses = [read_matrix(f, (4, 4)) for f in files]
            methods = ["given"] * n
            slips: list[int] = []
            aligned: dict[str, Any] = {}
            initial: dict[str, Any] = {}
        else:
            res = Tracker(cfg.tracking).track(ds, objs, progress=run._sub)
            poses, methods, slips = res.X_CO, res.method, res.slips
            aligned = {str(g): a for g, a in res.grasp_alignment.items()}
            initial = res.initial_alignment
        for i, X in enumerate(poses):
            write_matrix(d / "ob_in_cam" / f"{i:06d}.txt", X)
        counts = {m: methods.count(m) for m in sorted(set(methods))}
        return {
            "methods": counts,
            "slips": slips,
            "model_free": not kin,
            "grasp_alignment": aligned,
            "initial_alignment": initial,
        }

    init_file = ds.root / INITIAL_OBSERVATION
    init_sig = (
        hashlib.sha256(init_file.read_bytes()).hexdigest()[:16] if kin and init_file.is_file() else None
    )
    run.stage("tracking", [asdict(cfg.tracking), init_sig], ("segmentation",), track_stage)
    X_CO = [read_matrix(out / "tracking" / "ob_in_cam" / f"{i:06d}.txt", (4, 4)) for i in range(n)]

    sections = {"tsdf": asdict(cfg.tsdf), "neural": asdict(cfg.neural)}  # each backend's own settings

    def fusion_stage(d: Path) -> dict[str, Any]:
        backend = BACKENDS.create(cfg.backend, **sections.get(cfg.backend, {}))
        # the tsdf backend fuses at most max_frames evenly spaced frames: decode only those
        # (the PNG decode of every frame was ~a third of the stage)
        use = (
            sorted(set(np.linspace(0, n - 1, min(n, cfg.tsdf.max_frames)).round().astype(int).tolist()))
            if cfg.backend == "tsdf"
            else list(range(n))
        )
        vols: list[Callable[[np.ndarray], np.ndarray]] = []
        depths: list[Callable[[], np.ndarray]] = []
        if kin:
            X_CW = invert(ds.X_WC)
            vols = [
                gripper_volume_O(
                    invert(X_CO[i]) @ X_CW @ ds.records[i].X_WG_array, ds.records[i].gripper_width_m
                )
                for i in use
            ]
            recs = [ds.records[i] for i in use]
            depths = gripper_depths(
                ds.K, X_CW, [r.X_WG_array for r in recs], [r.gripper_width_m for r in recs], objs[0].shape
            )
        rays = None
        if kin and (run.info.get("tracking", {}).get("initial_alignment") or {}).get("applied"):
            # the tracked O is the initial observation's (tracking re-estimated grasp 0 from it)
            got, init = read_initial_rays(ds.root), read_initial_observation(ds.root)
            if got is not None and init is not None:
                X_OW = invert(init[2])
                rays = (transform_points(X_OW, got[0]), transform_points(X_OW, got[1]))
        inputs = FusionInput(
            ds.K,
            [ds.rgb(i) for i in use],
            [ds.depth(i) for i in use],
            [objs[i] for i in use],
            [grips[i] for i in use],
            [X_CO[i] for i in use],
            gripper_volumes_O=vols,
            free_rays_O=rays,
            gripper_depths=depths,
        )
        res = backend.reconstruct(inputs, progress=run._sub)
        trimesh.Trimesh(res.vertices, res.faces, vertex_colors=res.vertex_colors, process=False).export(
            d / "raw.ply"
        )
        np.save(d / "observed.npy", res.vertex_observed)
        return res.info

    run.stage("fusion", [cfg.backend, sections.get(cfg.backend, {})], ("tracking",), fusion_stage)

    def mesh_stage(d: Path) -> dict[str, Any]:
        raw = load_mesh(out / "fusion" / "raw.ply")
        observed = np.load(out / "fusion" / "observed.npy")
        res = build_mesh(np.asarray(raw.vertices), np.asarray(raw.faces), observed, cfg.mesh)
        res.mesh.export(d / "mesh.ply")
        np.save(d / "observed.npy", res.vertex_observed)
        info = {**res.checks, "X_OOc": res.X_OOc.tolist()}
        (d / "mesh.json").write_text(json.dumps(info, indent=2, default=float), encoding="utf-8")
        return info

    run.stage("mesh", asdict(cfg.mesh), ("fusion",), mesh_stage)
    mesh_info = run.info["mesh"]
    X_OOc = np.asarray(mesh_info["X_OOc"])

    def texture_stage(d: Path) -> dict[str, Any]:
        mesh = load_mesh(out / "mesh" / "mesh.ply")
        idx = np.linspace(0, n - 1, min(n, cfg.texture.frames)).round().astype(int)
        frames = [(ds.rgb(i), ds.depth(i), objs[i], grips[i], X_CO[i] @ X_OOc) for i in idx]
        if cfg.texture_enabled:
            tex = bake(mesh, frames, ds.K, cfg.texture, progress=run._sub)
            files = write_visual(mesh, tex, d, name)
            return {**files, "texel_coverage": tex.coverage}
        mesh.export(d / f"{name}.glb")
        return {"glb": f"{name}.glb"}

    run.stage("texture", [cfg.texture_enabled, asdict(cfg.texture)], ("mesh",), texture_stage)
    rep = {
        "dataset": str(ds.root),
        "object": name,
        "frames": n,
        "backend": cfg.backend,
        "stages": run.info,
        "stage_wall_s": run.timings,
        "recon_wall_s": float(sum(run.timings.values())),
        "call_wall_s": time.perf_counter() - t_all,
        "resumed": [s for s in STAGES if s not in run.ran],
        "watertight": bool(mesh_info.get("ok")),
        "frame": {
            "name": "O' (canonical)",
            "origin": "volume centroid of the mesh",
            "axes": "parallel to O, the object frame of grasp 0's X_GO estimate (the gripper frame's "
            "axes at grasp time, through X_GO; re-estimated from the initial observation where the "
            "dataset has one); without kinematics, the first camera's axes",
            "X_OOc": X_OOc.tolist(),
        },
        "visual": {k: f"texture/{v}" for k, v in run.info["texture"].items() if isinstance(v, str)},
        "config": asdict(cfg),
    }
    (out / "report.json").write_text(json.dumps(rep, indent=2, default=str), encoding="utf-8")
    report(1.0, "done")
    return ReconResult(out, rep, run.ran)

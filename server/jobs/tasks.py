"""The job code: what a ``reconstruct``, ``asset`` or ``validate`` job does.

The same functions run in the embedded queue's child processes and (scale-out) in
Celery workers. A job reports progress through :class:`JobContext`, which also raises
:class:`JobCancelled` at the next report once the operator asked to cancel, so a job
stops between (or inside) stages with every finished stage kept on disk. Outputs are
written to a staging folder and renamed into place; the Asset row is inserted once per
job (a unique constraint), so a job re-run after a crash never makes a second asset.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import traceback
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy.engine import Engine
from sqlmodel import Session, select

from storage import ArtifactStore, Asset, Job, Scan, crud


class JobCancelled(Exception):
    """The operator cancelled the job."""


class JobLost(JobCancelled):
    """The row stopped being this worker's (a reaper took the worker for dead and re-queued it)."""


class JobError(Exception):
    """A job failed for a reason the operator should read (bad input, missing file)."""


@dataclass
class JobContext:
    """What a job needs: its row id, the store and the artifact area."""

    engine: Engine
    store: ArtifactStore
    job_id: int
    span: tuple[float, float] = (0.0, 1.0)
    worker: str | None = None
    """``host:pid`` that claimed the job (Celery workers); when set, a report on a row that is no
    longer this worker's raises :class:`JobLost`."""

    def progress(self, fraction: float, stage: str = "", log: str | None = None) -> None:
        """Report ``fraction`` of the current span; raise JobCancelled if cancel was requested."""
        lo, hi = self.span
        with Session(self.engine, expire_on_commit=False) as s:
            job = crud.report_progress(s, self.job_id, lo + (hi - lo) * fraction, stage, log)
            if self.worker is not None and (job.status != "running" or job.worker != self.worker):
                raise JobLost(f"job {self.job_id} is no longer run by {self.worker} (now {job.worker})")
            if job.cancel_requested:
                raise JobCancelled(f"job {self.job_id} cancelled during {stage or 'start'}")

    def sub(self, lo: float, hi: float) -> JobContext:
        """A context whose 0-1 maps to ``lo``-``hi`` of this one."""
        a, b = self.span
        return JobContext(
            self.engine, self.store, self.job_id, (a + (b - a) * lo, a + (b - a) * hi), self.worker
        )

    def callback(self, stage: str) -> Callable[[float, str], None]:
        """A ``progress(fraction, message)`` callback for the libraries."""
        last = [-1.0]

        def cb(f: float, msg: str) -> None:
            if f - last[0] >= 0.01 or f >= 1.0:
                last[0] = f
                self.progress(f, stage, f"{stage}: {msg}" if msg else None)

        return cb

    def job(self) -> Job:
        with Session(self.engine, expire_on_commit=False) as s:
            return crud.get(s, Job, self.job_id)


def _asset_config(cfg: dict[str, Any], provenance: dict[str, Any], default_density: float) -> Any:
    from recon.asset import AssetConfig
    from recon.collision import CollisionConfig

    a = dict(cfg.get("asset", {}))
    mass = a.get("mass_kg")
    density = a.get("density_kg_m3") or (None if mass else default_density)
    col = CollisionConfig(**a.get("collision", {}))
    return AssetConfig(
        name=a.get("name"),
        mass_kg=mass,
        mass_source=a.get("mass_source", "given"),
        density_kg_m3=density,
        collision=col,
        validate=bool(a.get("validate", True)),
        allow_convex_hull=bool(a.get("allow_convex_hull", False)),
        provenance=provenance,
    )


def _publish_asset(
    ctx: JobContext, mesh: Path, cfg: dict[str, Any], scan_id: int | None, object_id: int | None
) -> dict[str, Any]:
    from recon.asset import build_asset

    with Session(ctx.engine, expire_on_commit=False) as s:
        existing = s.exec(select(Asset).where(Asset.job_id == ctx.job_id)).first()
        if existing is not None:  # a re-run after the row was written: nothing left to do
            return {"asset_id": existing.id, "resumed": True}
    acfg = _asset_config(
        cfg, {"job_id": ctx.job_id, "scan_id": scan_id, "config": cfg}, cfg.get("density", 400.0)
    )
    name = acfg.name or (mesh.stem if mesh.stem not in ("mesh", "visual") else f"object_{ctx.job_id}")
    acfg.name = "".join(c if c.isalnum() or c in "_-" else "_" for c in name)
    final = ctx.store.area("assets") / f"{acfg.name}-job{ctx.job_id}"
    # one staging folder per run: a run taken for dead (and still writing) never writes into this one's
    for stale in ctx.store.area("assets").glob(f".{final.name}.*partial"):
        shutil.rmtree(stale, ignore_errors=True)
    staging = ctx.store.area("assets") / f".{final.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.partial"
    result = build_asset(mesh, staging, acfg, progress=ctx.callback("asset"))
    ctx.progress(0.98, "publish")
    ctx.store.publish_dir(staging, final)
    files = sorted(p.relative_to(final).as_posix() for p in final.rglob("*") if p.is_file())
    rep = result.report
    metrics = {
        "collision": {
            k: rep["collision"].get(k) for k in ("method", "n_pieces", "hull_volume_ratio", "max_distance_m")
        },
        "mass_kg": rep["inertia"]["mesh"]["mass_kg"],
        "validation": {
            k: (v.get("valid") if isinstance(v, dict) else v)
            for k, v in dict(rep.get("validation", {})).items()
            if k != "config"
        },
        "recon": cfg.get("_recon_metrics", {}),
    }
    with Session(ctx.engine, expire_on_commit=False) as s:
        asset = crud.create_asset(
            s,
            acfg.name,
            ctx.store.relative(final),
            ctx.job_id,
            scan_id=scan_id,
            object_id=object_id,
            metrics=metrics,
            files=files,
        )
        if object_id is not None:
            obj = s.get(crud.Object, object_id)
            if obj is not None:
                obj.status = "asset_ready"
                s.add(obj)
                s.commit()
    return {"asset_id": asset.id, "folder": asset.folder, "urdf": result.urdf.name}


def run_reconstruct(ctx: JobContext) -> dict[str, Any]:
    """Scan -> recon pipeline (resumable in jobs/<id>/recon) -> asset."""
    from recon.backends.neural import neural_config
    from recon.pipeline import ReconConfig, reconstruct
    from recon.prompts import Prompt

    job = ctx.job()
    cfg = dict(job.config)
    with Session(ctx.engine, expire_on_commit=False) as s:
        if job.scan_id is None:
            raise JobError("a reconstruct job needs a scan")
        scan = crud.get(s, Scan, job.scan_id)
    if not scan.dataset_dir:
        raise JobError(f"scan {scan.id} has no dataset folder")
    dataset = ctx.store.resolve(scan.dataset_dir)
    if not (dataset / "meta.json").is_file():
        raise JobError(f"scan {scan.id}: dataset {scan.dataset_dir} is missing or incomplete (no meta.json)")
    rcfg = ReconConfig(backend=cfg.get("backend", "tsdf"))
    rcfg.prompts = [Prompt(**p) for p in cfg.get("prompts", [])]
    if cfg.get("neural"):  # the neural backend's settings (recon.backends.neural.NeuralConfig fields)
        if not isinstance(cfg["neural"], dict):
            raise JobError(f"config.neural must be an object of NeuralConfig fields, got {cfg['neural']!r}")
        rcfg.neural = neural_config(cfg["neural"])
    out = ctx.store.area("jobs") / str(ctx.job_id) / "recon"
    ctx.progress(0.0, "reconstruct", f"reconstruct {scan.dataset_dir} with {rcfg.backend}")
    res = reconstruct(dataset, out, rcfg, progress=ctx.sub(0.0, 0.7).callback("reconstruct"))
    mesh = None
    for rel in dict(res.report.get("visual", {})).values():
        if str(rel).endswith(".obj") and (out / str(rel)).is_file():
            mesh = out / str(rel)
    if mesh is None:
        raise JobError(f"reconstruction wrote no textured mesh under {out}")
    cfg["_recon_metrics"] = {
        k: res.report.get(k) for k in ("watertight", "stages_wall_s", "n_frames") if k in res.report
    }
    cfg.setdefault("asset", {}).setdefault("name", scan.name or f"scan{scan.id}")
    sub = ctx.sub(0.7, 1.0)
    return _publish_asset(sub, mesh, cfg, scan.id, scan.object_id) | {"recon_dir": ctx.store.relative(out)}


def run_asset(ctx: JobContext) -> dict[str, Any]:
    """An uploaded mesh -> asset."""
    job = ctx.job()
    cfg = dict(job.config)
    if "mesh" not in cfg:
        raise JobError("an asset job needs config.mesh (a path under the data directory)")
    mesh = ctx.store.resolve(cfg["mesh"], must_exist=True)
    return _publish_asset(ctx, mesh, cfg, None, cfg.get("object_id"))


def run_validate(ctx: JobContext) -> dict[str, Any]:
    """Re-run the drop tests of an existing asset folder."""
    from recon.asset import revalidate

    job = ctx.job()
    folder = ctx.store.resolve(str(job.config.get("folder", "")), must_exist=True)
    ctx.progress(0.1, "validate")
    out = revalidate(folder)
    return {"validation": json.loads(json.dumps(out, default=str))}


EFFECTS_DIR = "effects"
"""Folder (under the data directory) of the append-only logs that record each run of a handler."""


def run_checksum(ctx: JobContext) -> dict[str, Any]:
    """sha256 of every file of a folder (config ``folder``, relative to the data directory).

    A light job (queue ``light``). Each time it actually runs it appends ``<job_id> <pid>``
    to ``<data_dir>/effects/checksum.log``, so a test can count runs by their effect.
    """
    job = ctx.job()
    rel = str(job.config.get("folder", ""))
    folder = ctx.store.resolve(rel, must_exist=True)
    if not folder.is_dir():
        raise JobError(f"checksum: {rel} is not a folder")
    ctx.progress(0.0, "checksum")
    sums: dict[str, str] = {}
    for p in sorted(q for q in folder.rglob("*") if q.is_file()):
        h = hashlib.sha256()
        with open(p, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
        sums[p.relative_to(folder).as_posix()] = h.hexdigest()
    effects = ctx.store.resolve(EFFECTS_DIR)
    effects.mkdir(exist_ok=True)
    fd = os.open(effects / "checksum.log", os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, f"{ctx.job_id} {os.getpid()}\n".encode())
    finally:
        os.close(fd)
    return {"folder": rel, "n_files": len(sums), "sha256": sums}


HANDLERS: dict[str, Callable[[JobContext], dict[str, Any]]] = {
    "reconstruct": run_reconstruct,
    "asset": run_asset,
    "validate": run_validate,
    "checksum": run_checksum,
}
"""Job kind -> the function that runs it."""


def execute(
    engine: Engine,
    store: ArtifactStore,
    job_id: int,
    worker: str | None = None,
    heartbeat_s: float | None = None,
) -> str:
    """Run a claimed (``running``) job to its end; returns the final status. Never raises for a job's own error.

    ``worker`` (the ``host:pid`` that claimed it: Celery workers) turns on ownership checks: a job
    re-queued under this worker's feet (a reaper took it for dead) is left to its new runner and
    ``"lost"`` is returned instead of finishing it twice; and an error reaching the database
    (``OperationalError``) is raised, not recorded, so the task is retried instead of the job failed.
    ``heartbeat_s`` refreshes the row's ``heartbeat_at`` from a thread that often while it runs, so
    reapers on other machines can tell a slow job from a dead worker.
    """
    if heartbeat_s and worker:
        from server.jobs.claims import Heartbeat

        with Heartbeat(engine, job_id, worker, heartbeat_s):
            return _execute(engine, store, job_id, worker)
    return _execute(engine, store, job_id, worker)


def _owner(s: Session, job_id: int, worker: str | None) -> bool:
    if worker is None:
        return True
    row = crud.get(s, Job, job_id)
    s.refresh(row)
    return row.status == "running" and row.worker == worker


def _execute(engine: Engine, store: ArtifactStore, job_id: int, worker: str | None) -> str:
    from sqlalchemy.exc import InterfaceError, OperationalError

    ctx = JobContext(engine, store, job_id, worker=worker)
    job = ctx.job()
    if worker is not None and (job.status != "running" or job.worker != worker):
        return "lost"
    handler = HANDLERS.get(job.kind)
    try:
        if handler is None:
            raise JobError(f"unknown job kind {job.kind!r}")
        result = handler(ctx)
    except JobLost:
        return "lost"
    except JobCancelled as exc:
        with Session(engine, expire_on_commit=False) as s:
            if not _owner(s, job_id, worker):
                return "lost"
            crud.finish_job(s, job_id, "cancelled", str(exc))
        return "cancelled"
    except Exception as exc:
        from robot.errors import ScancellError

        if worker is not None and isinstance(exc, OperationalError | InterfaceError):
            raise  # the database is unreachable: the Celery task retries (and takes its own row back)

        known = isinstance(exc, JobError | ScancellError | ValueError | FileNotFoundError)
        msg = f"{type(exc).__name__}: {exc}" if known else traceback.format_exc()
        with Session(engine, expire_on_commit=False) as s:
            if not _owner(s, job_id, worker):
                return "lost"
            crud.report_progress(s, job_id, ctx.job().progress, log=msg.splitlines()[-1])
            crud.finish_job(s, job_id, "failed", msg)
        return "failed"
    with Session(engine, expire_on_commit=False) as s:
        if not _owner(s, job_id, worker):
            return "lost"
        crud.finish_job(s, job_id, "succeeded", result=result, asset_id=result.get("asset_id"))
    return "succeeded"

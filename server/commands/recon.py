"""``scancell reconstruct``, ``scancell eval`` and ``scancell import``: scan -> textured mesh, scores, import.

Wired into :mod:`server.cli` with :func:`register`. Library errors print as one line and
exit with status 2 (bad input) or 1 (anything else), like the rest of the CLI.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer


def reconstruct_command(
    dataset: Annotated[Path, typer.Argument(help="ScanDataset folder")],
    out: Annotated[Path, typer.Option("--out", help="run folder (resumes a run already there)")],
    backend: Annotated[str, typer.Option(help="reconstruction backend (see recon.backends)")] = "tsdf",
    target_faces: Annotated[int, typer.Option(help="decimate to about this many triangles")] = 20000,
    neural: Annotated[
        list[str] | None,
        typer.Option(
            "--neural",
            help="a neural backend setting FIELD=VALUE (NeuralConfig; VALUE as JSON, else a string); repeatable",
        ),
    ] = None,
) -> None:
    """Reconstruct a scan into a textured, watertight mesh (resumes finished stages)."""
    from recon.backends.neural import neural_config
    from recon.pipeline import ReconConfig, reconstruct
    from server.cli import _errors, _progress

    cfg = ReconConfig(backend=backend)
    cfg.mesh.target_faces = target_faces
    with _errors():
        cfg.neural = neural_config(_settings(neural or []))
        with _progress(f"reconstruct {dataset.name}") as update:
            res = reconstruct(dataset, out, cfg, progress=update)
    rep = res.report
    for stage, wall in rep["stage_wall_s"].items():
        typer.echo(f"{stage:13s} {wall:7.1f} s{'  (resumed)' if stage in rep['resumed'] else ''}")
    typer.echo(f"watertight: {rep['watertight']}")
    for key, rel in rep["visual"].items():
        typer.echo(f"{key}: {res.out_dir / rel}")
    typer.echo(f"report: {res.out_dir / 'report.json'}")


def _settings(items: list[str]) -> dict[str, object]:
    """``["iterations=800", "alpha_transparent=false"]`` -> ``{"iterations": 800, ...}``."""
    from recon.backends.neural import parse_settings
    from robot.errors import InvalidInputError

    try:
        return parse_settings(items)
    except InvalidInputError as exc:
        raise typer.BadParameter(str(exc).removeprefix("neural: "), param_hint="--neural") from exc


def eval_command(
    reference: Annotated[Path, typer.Option("--reference", help="reference mesh (m)")],
    mesh: Annotated[Path, typer.Option("--mesh", help="reconstructed mesh (m)")],
    samples: Annotated[int, typer.Option(help="surface samples per mesh")] = 1_000_000,
    no_align: Annotated[bool, typer.Option("--no-align", help="compare as given, no registration")] = False,
    json_out: Annotated[Path | None, typer.Option("--json", help="also write the scores here")] = None,
) -> None:
    """Align a reconstruction to a reference and print Chamfer, F-score, normal consistency, volume IoU."""
    from recon.mesh import load_mesh
    from recon.metrics import MetricsConfig, evaluate
    from server.cli import _errors

    with _errors():
        rec, ref = load_mesh(mesh), load_mesh(reference)
        scores = evaluate(rec, ref, MetricsConfig(n_samples=samples, align=not no_align))
    for k, v in scores.items():
        if not isinstance(v, list):
            typer.echo(f"{k:22s} {v:.4f}" if isinstance(v, float) else f"{k:22s} {v}")
    if json_out is not None:
        json_out.write_text(json.dumps(scores, indent=2), encoding="utf-8")


def import_command(
    source: Annotated[Path, typer.Argument(help="folder in the BundleSDF layout (rgb/, depth/, cam_K.txt)")],
    out: Annotated[Path, typer.Option("--out", help="ScanDataset folder to create")],
    name: Annotated[str | None, typer.Option(help="object name (default: the folder's name)")] = None,
    overwrite: Annotated[bool, typer.Option(help="replace an existing dataset folder")] = False,
) -> None:
    """Import a scan recorded elsewhere; `scancell reconstruct` then tracks it model-free."""
    from recon.bundlesdf import import_bundlesdf
    from server.cli import _errors

    with _errors():
        root = import_bundlesdf(source, out, name, overwrite=overwrite)
    typer.echo(str(root))


def register(app: typer.Typer) -> None:
    """Add ``reconstruct``, ``eval`` and ``import`` to ``app``."""
    app.command("reconstruct")(reconstruct_command)
    app.command("eval")(eval_command)
    app.command("import")(import_command)

"""``scancell asset`` and ``scancell validate``: build a simulatable asset, validate an asset folder.

Wired into :mod:`server.cli` with :func:`register`. Library errors print as one line and
exit with status 2 (bad input) or 1 (anything else), like the rest of the CLI.
"""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path
from typing import Annotated, Any

import typer

from robot.errors import InvalidInputError


def _mesh_from_dataset(dataset: Path, out: Path) -> Path:
    """Reconstruct a ScanDataset with :func:`recon.pipeline.reconstruct` beside ``out``; the mesh it wrote."""
    if not (dataset / "meta.json").is_file():
        raise InvalidInputError(f"{dataset}: neither a mesh file nor a scan dataset folder (no meta.json)")
    if importlib.util.find_spec("recon.pipeline") is None:
        raise InvalidInputError(
            f"{dataset} is a scan dataset, but recon.pipeline (scan -> mesh) is not available in this "
            "version: pass a mesh file (OBJ/GLB/PLY/STL, metres) instead"
        )
    pipeline = importlib.import_module("recon.pipeline")
    from server.cli import _progress

    with _progress(f"reconstruct {dataset.name}") as update:
        result: Any = pipeline.reconstruct(dataset, out.parent / f"{out.name}.recon", progress=update)
    visual = {str(k): str(v) for k, v in dict(result.report.get("visual", {})).items()}
    for suffix in (".obj", ".glb"):
        for rel in visual.values():
            if rel.endswith(suffix) and (Path(result.out_dir) / rel).is_file():
                return Path(result.out_dir) / rel
    mesh = Path(result.out_dir) / "mesh" / "mesh.ply"
    if mesh.is_file():
        return mesh
    raise InvalidInputError(f"recon.pipeline wrote no mesh under {result.out_dir}")


def asset_command(
    source: Annotated[
        Path, typer.Argument(help="scan dataset folder or mesh file (OBJ/GLB/PLY/STL, metres)")
    ],
    out: Annotated[Path, typer.Option("--out", help="asset folder to write")],
    name: Annotated[str | None, typer.Option(help="asset name (default: the file's stem)")] = None,
    mass_kg: Annotated[float | None, typer.Option(help="object mass (kg), measured or given")] = None,
    mass_source: Annotated[str, typer.Option(help="label of --mass-kg: measured or given")] = "given",
    density: Annotated[float | None, typer.Option(help="density (kg/m^3) when no mass is known")] = None,
    collision: Annotated[str, typer.Option(help="coacd, vhacd, primitives or convex_hull")] = "coacd",
    threshold: Annotated[float, typer.Option(help="CoACD concavity threshold")] = 0.08,
    max_hulls: Annotated[int, typer.Option(help="cap on convex pieces")] = 64,
    max_hull_vertices: Annotated[int, typer.Option(help="cap on vertices per piece")] = 64,
    timeout_s: Annotated[
        float, typer.Option(help="decomposition time bound (s); then the convex hull")
    ] = 120.0,
    inertia: Annotated[
        str, typer.Option(help="inertia the asset uses: mesh, or identified (simulated robot)")
    ] = "mesh",
    identify: Annotated[
        bool, typer.Option(help="also identify the inertia with the simulated robot (both are reported)")
    ] = False,
    hydroelastic: Annotated[
        bool, typer.Option(help="compliant-hydroelastic collision in the SDFormat file")
    ] = False,
    validate: Annotated[
        bool, typer.Option(help="drop tests in MuJoCo, PyBullet (and Drake if installed)")
    ] = True,
    allow_convex_hull: Annotated[
        bool, typer.Option(help="use the convex hull of a mesh that cannot be repaired")
    ] = False,
) -> None:
    """Build a simulatable asset (collision, inertia, URDF/SDFormat/MJCF, GLB, zip, report.json)."""
    from recon.asset import AssetConfig, build_asset
    from recon.collision import CollisionConfig
    from recon.export import ContactConfig
    from server.cli import _errors, _progress

    with _errors():
        mesh = _mesh_from_dataset(source, out) if source.is_dir() else source
        cfg = AssetConfig(
            name=name,
            mass_kg=mass_kg,
            mass_source=mass_source,
            density_kg_m3=density,
            inertia_source=inertia,
            collision=CollisionConfig(
                method=collision,
                threshold=threshold,
                max_hulls=max_hulls,
                max_hull_vertices=max_hull_vertices,
                timeout_s=timeout_s,
            ),
            contact=ContactConfig(hydroelastic=hydroelastic),
            validate=validate,
            allow_convex_hull=allow_convex_hull,
            provenance={"source_kind": "dataset" if source.is_dir() else "mesh", "source": str(source)},
        )
        if identify or inertia == "identified":
            from recon.identification import identify_in_sim

            with _progress("identification (simulated robot)") as update:
                update(0.1, "pick and excitation")
                cfg.identified = identify_in_sim(str(mesh), mass_kg=mass_kg, density_kg_m3=density).inertial_O
                update(1.0, "done")
        with _progress(f"asset {mesh.name}") as update:
            result = build_asset(mesh, out, cfg, progress=update)
    rep = result.report
    col = rep["collision"]
    typer.echo(f"asset:      {result.folder.resolve()}")
    typer.echo(f"urdf:       {result.urdf.name}   sdf: {result.sdf.name}   mjcf: {result.mjcf.name}")
    typer.echo(
        f"collision:  {col['method']} {col['n_pieces']} pieces, hull/mesh volume {col['hull_volume_ratio']:.3f}, "
        f"max distance {col['max_distance_m'] * 1e3:.2f} mm{'  (' + col['reason'] + ')' if col['reason'] else ''}"
    )
    typer.echo(f"mass:       {rep['inertia']['mesh']['mass_kg']:.4g} kg ({rep['inertia']['used']} inertia)")
    if "validation" in rep:
        v = rep["validation"]
        typer.echo(
            f"validation: mujoco {v['valid_mujoco']}  pybullet {v['valid_pybullet']}  drake {v['valid_drake']}"
        )
    if result.bundle is not None:
        typer.echo(f"bundle:     {result.bundle.resolve()}")


def validate_command(
    asset_dir: Annotated[Path, typer.Argument(help="asset folder (with <name>.urdf)")],
) -> None:
    """Drop-test an asset folder in MuJoCo, PyBullet (and Drake if installed); results go into report.json."""
    from recon.asset import revalidate
    from server.cli import _errors, _progress

    with _errors():
        if not asset_dir.is_dir():
            raise InvalidInputError(f"{asset_dir}: not a folder")
        with _progress(f"validate {asset_dir.name}") as update:
            update(0.1, "drop tests")
            v = revalidate(asset_dir)
            update(1.0, "done")
    for key in ("mujoco", "mujoco_mjcf", "pybullet", "drake", "urdf_parse"):
        r = v.get(key, {})
        detail = r.get("error") or r.get("skipped") or ""
        typer.echo(f"{key:12s} {r.get('valid')!s:6s} {detail}")
    if not (
        v["valid_mujoco"] and v["valid_pybullet"] and v["valid_urdf_parse"] and v["valid_drake"] is not False
    ):
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add the ``asset`` and ``validate`` commands to ``app``."""
    app.command("asset")(asset_command)
    app.command("validate")(validate_command)

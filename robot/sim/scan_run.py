"""Run the autonomous scan loop on the digital twin: fill the input bin, scan until it is empty.

This wires :class:`robot.procedure.ScanProcedure` to a :class:`~robot.sim.cell.SimCell`:
the planner's collision model reads the simulator (:class:`robot.world_model.SimWorldModel`)
and each dataset gets the simulator's ground truth under ``ground_truth/``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from robot.arm_planner import ArmPlanner, ArmPlannerConfig
from robot.collision import HeldObject
from robot.events import EventSink
from robot.perception import WorkspaceLayout
from robot.procedure import ObjectReport, ProcedureConfig, ScanProcedure
from robot.sim.arm import ARM_ACCELERATION_LIMITS, ARM_JOINTS, ARM_VELOCITY_LIMITS
from robot.sim.cell import SimCell, SimCellConfig
from robot.sim.demo_objects import demo_object_names
from robot.sim.ground_truth import object_pose, true_masks
from robot.sim.objects import prepare_object
from robot.sim.scene import SceneConfig, bin_pose
from robot.world_model import SimWorldModel


@dataclass
class SimRunConfig:
    """A simulated run."""

    objects: tuple[str, ...] = ("box", "can")
    """Demo object names or mesh paths to put in the input bin."""
    masses_kg: tuple[float | None, ...] = ()
    """Mass per object (aligned with ``objects``; None or missing: the demo object's own, else
    from ``density_kg_m3``)."""
    density_kg_m3: float = 400.0
    """Density of a mesh object whose mass is not given."""
    seed: int = 0
    """Seed of the bin placement, depth noise and textures."""
    depth_noise: bool = True
    """D415-like depth noise on all cameras."""
    cell: SimCellConfig = field(default_factory=SimCellConfig)
    """The simulated cell."""
    procedure: ProcedureConfig = field(default_factory=ProcedureConfig)
    """The scan loop."""
    settle_s: float = 1.5
    """Sim time for the dropped objects to come to rest."""


def layout_of(scene: SceneConfig) -> WorkspaceLayout:
    """The furniture layout perception uses, from the scene configuration."""
    return WorkspaceLayout(
        scene.stage_center_xy_m,
        scene.stage_size_m,
        scene.input_bin_center_xy_m,
        scene.output_bin_center_xy_m,
        scene.bin_inner_size_m,
        scene.bin_wall_m,
        scene.stage_rim_m,
    )


class SimGroundTruth:
    """Ground-truth hook: true pose and masks of the held object (tests and bench only)."""

    def __init__(self, cell: SimCell) -> None:
        self.cell = cell

    def __call__(
        self, camera: str, held: HeldObject | None
    ) -> tuple[NDArray[np.float64], NDArray[np.uint8], NDArray[np.uint8]] | None:
        if held is None:
            return None
        obj, grip = true_masks(self.cell, camera, held.body)
        return object_pose(self.cell, held.body), obj, grip


def fill_bin(
    cell: SimCell,
    sources: Sequence[str],
    rng: np.random.Generator,
    seed: int = 0,
    masses_kg: Sequence[float | None] = (),
    density_kg_m3: float = 400.0,
) -> list[str]:
    """Drop the objects into the input bin, one layer each; returns their names."""
    names = []
    for i, src in enumerate(sources):
        mass = masses_kg[i] if i < len(masses_kg) else None
        is_demo = src in demo_object_names()
        density = None if (mass is not None or is_demo) else density_kg_m3
        asset = prepare_object(src, seed=seed, mass_kg=mass, density_kg_m3=density)
        if asset.name in cell.object_names():
            asset = prepare_object(
                src, name=f"{asset.name}_{i}", seed=seed, mass_kg=mass, density_kg_m3=density
            )
        cell.add_object(asset, bin_pose(cell.config.scene, asset, rng, layer=i))
        names.append(asset.name)
    return names


@dataclass
class SimRunResult:
    """Reports per object and where each ended up (ground truth)."""

    reports: list[ObjectReport]
    final_location: dict[str, str]
    """Per spawned object: ``output_bin``, ``input_bin``, ``stage`` or ``elsewhere``."""
    sim_object: dict[str, str]
    """Procedure name -> simulator object name (from the first dataset frame's held object)."""
    wall_s: float


def where_is(cell: SimCell, name: str) -> str:
    """Which container an object is in, from its true position."""
    p = object_pose(cell, name)[:3, 3]
    sc = cell.config.scene
    half = np.asarray(sc.bin_inner_size_m[:2]) / 2
    for label, c in (("output_bin", sc.output_bin_center_xy_m), ("input_bin", sc.input_bin_center_xy_m)):
        if np.all(np.abs(p[:2] - np.asarray(c)) <= half + 0.01) and p[2] < sc.bin_inner_size_m[2] + 0.1:
            return label
    if np.all(np.abs(p[:2] - np.asarray(sc.stage_center_xy_m)) <= np.asarray(sc.stage_size_m[:2]) / 2 + 0.03):
        return "stage"
    return "elsewhere"


def run_sim(cfg: SimRunConfig, out_dir: Path | str, sink: EventSink | None = None) -> SimRunResult:
    """Fill the bin, run the loop until the bin is empty, report where everything went."""
    t0 = time.perf_counter()
    cell_cfg = cfg.cell
    cell_cfg.seed = cfg.seed
    for noise in cell_cfg.depth_noise.values():
        noise.enabled = cfg.depth_noise
    cell = SimCell(cell_cfg)
    try:
        names = fill_bin(
            cell, cfg.objects, np.random.default_rng(cfg.seed), cfg.seed, cfg.masses_kg, cfg.density_kg_m3
        )
        cell.settle(cfg.settle_s)
        planner = ArmPlanner(
            cell.model,
            cell.data.qpos,
            ArmPlannerConfig(ARM_JOINTS, ARM_VELOCITY_LIMITS, ARM_ACCELERATION_LIMITS),
        )
        world = SimWorldModel(cell)
        held_names: dict[str, str] = {}

        def tap(event: object) -> None:
            from robot.events import GraspOutcome

            if isinstance(event, GraspOutcome) and event.success and event.object_name not in held_names:
                X = cell.flange_pose()
                h = world.held(X, cell.config.scene.gripper)
                if h is not None:
                    held_names[event.object_name] = h.body
            if sink is not None:
                sink(event)  # type: ignore[arg-type]

        proc = ScanProcedure(
            cell,
            planner,
            world,
            layout_of(cell.config.scene),
            out_dir,
            cfg.procedure,
            tap,
            SimGroundTruth(cell),
        )
        reports = proc.run(max_objects=2 * len(names) + 2)
        final = {n: where_is(cell, n) for n in names}
        for r in reports:
            if r.name in held_names:
                r.extra["sim_object"] = held_names[r.name]
        return SimRunResult(reports, final, held_names, time.perf_counter() - t0)
    finally:
        cell.close()

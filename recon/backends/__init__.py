"""Reconstruction backends, registered by name in :data:`BACKENDS`.

A backend turns tracked, masked RGBD frames (:class:`FusionInput`) into a raw surface in
the object frame O (:class:`BackendResult`); :mod:`recon.mesh` cleans and closes it.
``tsdf`` (CPU, numpy) is built in; other backends (neural, ...) register beside it and
stay listed when their optional dependency is missing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from robot.registry import Registry
from robot.transforms import invert, transform_points

Progress = Callable[[float, str], None]


@dataclass
class FusionInput:
    """What a backend fuses: per frame colour, depth, masks and the tracked pose."""

    K: NDArray[np.float64]
    """3x3 intrinsics (px)."""
    rgb: list[NDArray[np.uint8]]
    """HxWx3 uint8 colour frames."""
    depth_m: list[NDArray[np.float32]]
    """HxW float32 depth (m, 0 = invalid)."""
    object_masks: list[NDArray[np.uint8]]
    """HxW uint8 0/255 object masks."""
    gripper_masks: list[NDArray[np.uint8]]
    """HxW uint8 0/255 gripper masks (excluded from fusion, never carved)."""
    X_CO: list[NDArray[np.float64]]
    """Tracked object pose in the camera per frame, 4x4."""
    gripper_volumes_O: list[Callable[[NDArray[np.float64]], NDArray[np.bool_]]] = field(default_factory=list)
    """Per frame, a test ``inside(p_O (N, 3)) -> (N,) bool`` of the gripper's volume in O
    (known to be empty of object), or an empty list when unknown."""
    free_rays_O: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
    """``(points, origins)`` (N, 3) in O of rays seen free up to a surface point before the scan
    (the object on the stage, seen from above where the palm later covers it), or None."""
    gripper_depths: list[Callable[[], NDArray[np.float32]]] = field(default_factory=list)
    """Per frame, a function returning the gripper's depth image rendered at its kinematic pose
    (HxW float32, m along the camera z, 0 = no gripper; :func:`recon.segmentation.render_gripper_depth`),
    or an empty list when unknown. A visible gripper pixel's ray is free of object up to there."""


@dataclass
class BackendResult:
    """A raw surface in O and the backend's volume, for the mesh stage."""

    vertices: NDArray[np.float64]
    """(V, 3) vertices in O (m)."""
    faces: NDArray[np.int64]
    """(F, 3) triangles."""
    vertex_observed: NDArray[np.bool_]
    """(V,) True where the surface comes from observed depth, False where it closes unseen space."""
    vertex_colors: NDArray[np.uint8] | None = None
    """(V, 3) fused colours, when the backend keeps them."""
    info: dict[str, Any] = field(default_factory=dict)
    """Backend facts for report.json (voxel size, grid shape, timings)."""


class Backend(Protocol):
    """A reconstruction backend."""

    def reconstruct(self, inputs: FusionInput, progress: Progress | None = None) -> BackendResult:
        """Fuse the frames into a surface in O."""
        ...


BACKENDS: Registry[Backend] = Registry[Backend]("reconstruction backend")
"""Backends by name: ``BACKENDS.create("tsdf", **config_fields)``."""


def frame_points_O(
    inputs: FusionInput, i: int, per_frame: int, exclude_gripper: bool
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """About ``per_frame`` masked object points of frame ``i`` back-projected into O (m; gripper-mask
    pixels dropped when ``exclude_gripper``), and ``X_OC`` of that frame (its camera's pose in O)."""
    K = inputs.K
    d, m = inputs.depth_m[i], inputs.object_masks[i] > 0
    if exclude_gripper:
        m &= inputs.gripper_masks[i] == 0
    vs, us = np.nonzero(m & (d > 0))
    X_OC = invert(inputs.X_CO[i])
    if len(vs) == 0:
        return np.zeros((0, 3)), X_OC
    sel = slice(None, None, max(len(vs) // per_frame, 1))
    z = d[vs[sel], us[sel]].astype(np.float64)
    p_C = np.stack([(us[sel] - K[0, 2]) * z / K[0, 0], (vs[sel] - K[1, 2]) * z / K[1, 1], z], 1)
    return transform_points(X_OC, p_C), X_OC


@BACKENDS.register("tsdf", requires=("numpy", "skimage"))
def _make_tsdf(**kwargs: Any) -> Backend:
    """Dense TSDF with free-space carving on the CPU (numpy); closes unseen space."""
    from recon.backends.tsdf import TSDFBackend, TSDFConfig

    return TSDFBackend(TSDFConfig(**kwargs))


@BACKENDS.register("neural", requires=("torch", "skimage"), extra="neural")
def _make_neural(**kwargs: Any) -> Backend:
    """Voxel-grid radiance field trained in O with the thesis' recipe (5.2); CUDA when present."""
    from recon.backends.neural import NeuralBackend, NeuralConfig

    return NeuralBackend(NeuralConfig(**kwargs))

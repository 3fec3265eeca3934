"""An object ready to be spawned in the simulator (shared contract of objects.py and scene.py).

All geometry is in the object frame O, in metres. The visual OBJ carries UVs and
refers to one PNG texture; collision geometry is a list of convex pieces.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from numpy.typing import NDArray


@dataclass
class ObjectAsset:
    """A textured object with convex collision pieces and a mass."""

    name: str
    """Object name (unique within a scene; letters, digits, '_' and '-')."""
    mesh: trimesh.Trimesh
    """The visual mesh in O (metres); also the reference for ground truth."""
    visual_obj_path: Path
    """OBJ with UVs (metres, frame O) that MuJoCo loads as the visual geom."""
    texture_png_path: Path | None
    """PNG texture of the visual OBJ, or None for an untextured object."""
    collision_pieces: list[tuple[NDArray[np.float64], NDArray[np.int64]]]
    """Convex pieces as (vertices (V, 3) in O, faces (F, 3))."""
    mass_kg: float
    """Total mass."""
    content_hash: str
    """Hash of the source mesh content (the convex decomposition cache key)."""
    friction: float = 0.8
    """Sliding friction coefficient of the object's surface."""
    metadata: dict[str, object] = field(default_factory=dict)
    """Free-form information (source path, generator parameters)."""

    @property
    def extents_m(self) -> NDArray[np.float64]:
        """Axis-aligned size of the mesh in O (m)."""
        return np.asarray(self.mesh.extents, dtype=np.float64)

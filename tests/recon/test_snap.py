"""Snapping the fused surface onto the points seen from each side (recon.backends.snap)."""

from __future__ import annotations

import numpy as np

from recon.backends.snap import SnapConfig, snap_to_points, thin_wall_fraction


def _wall(rng: np.random.Generator, n: int = 40000, wall_m: float = 0.0009) -> tuple[np.ndarray, np.ndarray]:
    """Points on both faces of a 40 x 40 mm wall ``wall_m`` thick (its faces at z = +-wall/2),
    each face seen by a camera on its own side, with 0.2 mm noise; and their view directions."""
    xy = rng.uniform(-0.02, 0.02, (n, 2))
    side = np.where(rng.random(n) < 0.5, 1.0, -1.0)
    P = np.column_stack([xy, side * wall_m / 2 + rng.normal(0, 2e-4, n)])
    cam = np.column_stack([rng.uniform(-0.1, 0.1, (n, 2)), side * 0.4])
    V = cam - P
    return P, V / np.linalg.norm(V, axis=1, keepdims=True)


def test_thickened_sheets_go_back_onto_their_own_side() -> None:
    rng = np.random.default_rng(0)
    P, V = _wall(rng)
    # the TSDF's two sheets, 1.5 mm outside each face, normals outward
    g = np.stack(np.meshgrid(np.linspace(-0.015, 0.015, 30), np.linspace(-0.015, 0.015, 30)), -1).reshape(
        -1, 2
    )
    top = np.column_stack([g, np.full(len(g), 0.00045 + 0.0015)])
    bottom = np.column_stack([g, np.full(len(g), -0.00045 - 0.0015)])
    verts = np.concatenate([top, bottom])
    normals = np.concatenate([np.tile([0, 0, 1.0], (len(g), 1)), np.tile([0, 0, -1.0], (len(g), 1))])
    out, moved = snap_to_points(verts, normals, P, V, SnapConfig())
    assert moved.all()
    assert np.abs(out[: len(g), 2] - 0.00045).max() < 2e-4
    assert np.abs(out[len(g) :, 2] + 0.00045).max() < 2e-4
    assert np.allclose(out[:, :2], verts[:, :2])  # along the normal only


def test_vertices_without_points_stay() -> None:
    rng = np.random.default_rng(1)
    P, V = _wall(rng)
    verts = np.array([[0.0, 0.0, 0.02], [0.05, 0.05, 0.0]])  # far above the wall, beside it
    out, moved = snap_to_points(verts, np.array([[0, 0, 1.0], [0, 0, 1.0]]), P, V, SnapConfig())
    assert not moved.any() and np.array_equal(out, verts)


def test_thin_wall_fraction_tells_a_wall_from_a_solid() -> None:
    rng = np.random.default_rng(2)
    P, V = _wall(rng)
    assert thin_wall_fraction(P, V, 0.002, -0.3) > 0.8
    # a 40 mm cube's faces, each seen from outside
    n = 30000
    face = rng.integers(0, 6, n)
    ax, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    C = rng.uniform(-0.02, 0.02, (n, 3))
    C[np.arange(n), ax] = sign * 0.02
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), ax] = sign
    assert thin_wall_fraction(C, nrm, 0.002, -0.3) < 0.1

"""Snapping the fused surface onto the points seen from each side (recon.backends.snap)."""

from __future__ import annotations

import numpy as np
import trimesh

from recon.backends.snap import SnapConfig, snap_mesh, snap_to_points, thin_wall_fraction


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


def _union_of(a: trimesh.Trimesh, b: trimesh.Trimesh) -> trimesh.Trimesh:
    """The two meshes as one (vertices and faces side by side, nothing merged)."""
    return trimesh.Trimesh(
        np.concatenate([a.vertices, b.vertices]),
        np.concatenate([a.faces, b.faces + len(a.vertices)]),
        process=False,
    )


def _shell_case(
    misregistration_m: float,
) -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray, np.ndarray, float]:
    """A closed spherical shell 0.9 mm thick (outer face at R = 30 mm) as a TSDF gives it, each
    sheet 1.5 mm outside its face (the outer sheet an icosphere, the inner one an inverted
    icosphere inside it), and points on both faces seen from their own side with 0.2 mm noise:
    the inner face's points are pushed outward by up to ``misregistration_m`` (frames of the two
    sides tracked apart), by nothing at the bottom (z = -R) rising linearly in z to all of it at
    the top, so for a value above the 0.9 mm wall they lie beyond the outer face's over the upper
    part and the snapped sheets there would pass each other, crossing where they meet."""
    rng = np.random.default_rng(3)
    R, wall, thick = 0.03, 0.0009, 0.0015
    outer = trimesh.creation.icosphere(4, R + thick)
    inner = trimesh.creation.icosphere(4, R - wall - thick)
    inner.invert()
    mesh = _union_of(outer, inner)
    n = 120000
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    side = rng.random(n) < 0.5  # True: the outer face, seen from outside
    r = np.where(side, R, R - wall + misregistration_m * (1 + u[:, 2]) / 2) + rng.normal(0, 2e-4, n)
    P = u * r[:, None]
    views = np.where(side[:, None], u, -u)
    normals = np.asarray(mesh.vertex_normals)
    return mesh, normals, P, views, R - wall / 2


def test_the_two_sheets_of_a_wall_never_pass_each_other() -> None:
    """With the inner face's points beyond the outer face's over the upper part, the old snap put
    the inner sheet outside the outer one there (the sheets crossing around z = -R/4, 4 % of
    the area; the asset stage refuses >= 0.1 %); now the inner stops short of the medial surface."""
    from recon.inertia import self_intersection_area

    mesh, normals, P, V, medial = _shell_case(0.0024)
    F = np.asarray(mesh.faces)
    out, counts = snap_mesh(
        np.asarray(mesh.vertices), F, normals, np.ones(len(normals), bool), P, V, SnapConfig()
    )
    assert counts["snapped"] > 0.9 * len(normals)
    assert counts["medial_limited"] > 0.2 * len(normals)  # the inner sheet's upper part
    r = np.linalg.norm(out, axis=1)
    n_outer = len(mesh.vertices) // 2
    cfg = SnapConfig()
    # each sheet on its own side of the medial surface, at least half the gap from it
    assert r[:n_outer].min() >= medial + cfg.medial_gap_m / 2 - 5e-5
    assert r[n_outer:].max() <= medial - cfg.medial_gap_m / 2 + 5e-5
    assert self_intersection_area(trimesh.Trimesh(out, F, process=False))[0] == 0


def test_snap_of_a_shell_still_lands_on_both_faces() -> None:
    """Correctly registered sides: each sheet goes onto its own face (the medial limit does not bind)."""
    mesh, normals, P, V, _medial = _shell_case(0.0)
    out, counts = snap_mesh(
        np.asarray(mesh.vertices),
        np.asarray(mesh.faces),
        normals,
        np.ones(len(normals), bool),
        P,
        V,
        SnapConfig(),
    )
    r = np.linalg.norm(out, axis=1)
    n_outer = len(mesh.vertices) // 2
    assert np.abs(r[:n_outer] - 0.03).max() < 1.5e-4
    assert np.abs(r[n_outer:] - (0.03 - 0.0009)).max() < 1.5e-4
    assert counts["medial_limited"] == 0 and counts["crossing_reduced"] == 0


def test_crossing_edges_finds_what_the_exact_test_finds() -> None:
    from recon.crossing import crossing_edges, crossing_vertices
    from recon.inertia import self_intersection_area

    sphere = trimesh.creation.icosphere(4, 0.05)
    assert len(crossing_edges(sphere.vertices, sphere.faces)[0]) == 0
    a = trimesh.creation.box((0.02, 0.02, 0.02))
    b = a.copy()
    b.apply_translation((0.01, 0.005, 0.003))
    both = _union_of(a, b)
    E, _f = crossing_edges(both.vertices, both.faces)
    assert len(E) > 0
    pairs = self_intersection_area(both)[0]
    assert pairs > 0
    # every flagged vertex belongs to a face the exact test flags, and the reverse
    import open3d as o3d

    om = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(both.vertices)),
        o3d.utility.Vector3iVector(np.asarray(both.faces)),
    )
    exact = np.unique(np.asarray(om.get_self_intersecting_triangles()))
    on_exact = np.zeros(len(both.vertices), dtype=np.bool_)
    on_exact[np.asarray(both.faces)[exact].ravel()] = True
    flagged = crossing_vertices(both.vertices, both.faces)
    assert np.array_equal(flagged, on_exact)


def _undo_full(verts: np.ndarray, faces: np.ndarray, normals: np.ndarray, shift: np.ndarray, rounds: int):
    """:func:`undo_crossings` as it was before the local re-check: every edge cast every round."""
    from recon.crossing import crossing_vertices, vertex_adjacency

    s = np.array(shift, float)
    ring = vertex_adjacency(len(s), faces)
    for r in range(rounds):
        bad = crossing_vertices(verts + s[:, None] * normals, faces) & (s != 0)
        if not bad.any():
            return s
        bad |= (ring @ bad.astype(float)) > 0
        bad &= s != 0
        s[bad] = 0.0 if r == rounds - 1 else 0.5 * s[bad]
    return s


def test_undoing_crossings_recasts_only_near_edges_and_gets_the_same() -> None:
    """The inner sheet of the shell pushed out through the outer one over its upper part: the local
    re-check of :func:`undo_crossings` halves exactly the shifts the full re-check halves, and the
    result no longer crosses itself."""
    from recon.backends.snap import undo_crossings
    from recon.crossing import crossing_area_fraction, unique_edges

    mesh, normals, _P, _V, _medial = _shell_case(0.0)
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    n_outer = len(V) // 2
    shift = np.zeros(len(V))
    z = V[n_outer:, 2] / 0.03
    shift[n_outer:] = np.where(z > 0.3, -0.0045 * z, 0.0)  # inner normals point in; 3.9 mm gap: crosses above
    shift[:n_outer] = -0.0005
    assert crossing_area_fraction(V + shift[:, None] * normals, F) > 0.01
    s, reduced, left = undo_crossings(V, F, normals, shift, 8)
    np.testing.assert_array_equal(s, _undo_full(V, F, normals, shift, 8))
    assert reduced > 0 and left == 0
    assert crossing_area_fraction(V + s[:, None] * normals, F) == 0.0
    # the edges, each once: as numpy's unique rows
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    np.testing.assert_array_equal(unique_edges(F), np.unique(e, axis=0))


def test_untangle_smooths_out_a_local_fold_through_a_wall_and_leaves_a_clean_mesh() -> None:
    """Four vertices of a 0.9 mm shell's outer sheet pushed 1.4 mm in, through the inner sheet (as a
    decimation's collapse folds a thin wall): :func:`untangle` moves only the vertices around them,
    and the shell no longer crosses itself; a mesh that does not cross is returned as it was."""
    from recon.crossing import crossing_area_fraction, untangle

    outer = trimesh.creation.icosphere(4, 0.03)
    inner = trimesh.creation.icosphere(4, 0.0291)
    inner.apply_transform(trimesh.transformations.rotation_matrix(0.03, [1, 2, 3]))  # not radially aligned
    inner.invert()
    shell = _union_of(outer, inner)
    V, F = np.array(shell.vertices), np.asarray(shell.faces)
    clean, moved = untangle(V, F)
    assert moved == 0 and np.array_equal(clean, V)
    top = np.argsort(-V[: len(outer.vertices), 2])[:4]
    V[top] *= (0.03 - 0.0014) / 0.03
    assert crossing_area_fraction(V, F) > 0
    out, moved = untangle(V, F)
    assert crossing_area_fraction(out, F) == 0.0
    assert 0 < moved < 0.03 * len(V)  # the fold, the sheet under it, two rings around
    far = np.ones(len(V), bool)
    far[top] = False
    far &= np.linalg.norm(V - V[top].mean(axis=0), axis=1) > 0.01
    assert np.array_equal(out[far], V[far])

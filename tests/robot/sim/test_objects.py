"""Tests of the object layer: demo objects, mesh loading, visual export, mass, convex decomposition."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import trimesh
from PIL import Image

from robot.errors import InvalidInputError, MeshError, UnknownNameError
from robot.gripper import WSG50
from robot.sim import objects
from robot.sim.demo_objects import DEMO_OBJECTS, demo_mesh, demo_object_names, generate_demo_object
from robot.sim.object_asset import ObjectAsset
from robot.sim.objects import load_mesh, merged_geometry, prepare_object

REPO = Path(__file__).resolve().parents[3]
# Nominal bounds (lower, upper corner) in O, metres: base centre at the origin, bottom at z = 0.
BOUNDS = {
    "box": ((-0.03, -0.045, 0.0), (0.03, 0.045, 0.15)),
    "can": ((-0.033, -0.033, 0.0), (0.033, 0.033, 0.10)),
    "bottle": ((-0.03, -0.03, 0.0), (0.03, 0.03, 0.20)),
    "bowl": ((-0.075, -0.075, 0.0), (0.075, 0.075, 0.05)),
    "mug": ((-0.04, -0.04, 0.0), (0.079, 0.04, 0.095)),
    "l_block": ((-0.05, -0.035, 0.0), (0.05, 0.035, 0.04)),
}


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def bowl(cache: Path) -> ObjectAsset:
    return prepare_object("bowl", cache_dir=cache)


# ----------------------------------------------------------------------------- demo objects


def test_demo_names_and_unknown_name() -> None:
    assert set(BOUNDS) <= set(demo_object_names())
    with pytest.raises(UnknownNameError, match="l_block"):
        demo_mesh("teapot")
    with pytest.raises(UnknownNameError, match="box"):
        prepare_object("teapot")


@pytest.mark.parametrize("name", list(BOUNDS))
def test_demo_object_is_watertight_textured_sized_and_graspable(name: str) -> None:
    mesh = demo_mesh(name)
    geom = merged_geometry(mesh)
    assert geom.is_watertight and geom.is_winding_consistent and geom.volume > 0
    assert len(geom.split(only_watertight=False)) == 1
    np.testing.assert_allclose(geom.bounds, BOUNDS[name], atol=1e-3)
    assert min(geom.extents) <= 0.090 < WSG50.max_opening_m
    uv = mesh.visual.uv
    assert uv is not None and uv.shape == (len(mesh.vertices), 2) and uv.min() >= 0 and uv.max() <= 1
    image = np.asarray(mesh.visual.material.image)
    assert image.shape == (1024, 1024, 3)
    packed = (image.astype(np.uint32) * [65536, 256, 1]).sum(axis=2)
    assert len(np.unique(packed)) > 5000  # rich, not a flat colour
    density = DEMO_OBJECTS[name].mass_kg / geom.volume
    assert 100 < density < 3000


def test_bowl_and_mug_have_real_cavities_and_the_mug_a_handle() -> None:
    bowl, mug = merged_geometry(demo_mesh("bowl")), merged_geometry(demo_mesh("mug"))
    assert not bowl.contains([[0.0, 0.0, 0.02]])[0] and bowl.contains([[0.072, 0.0, 0.047]])[0]
    assert bowl.volume < 0.3 * bowl.convex_hull.volume
    handle_centre = [0.04 + 0.008 + 0.025, 0.0, 0.05]
    assert not mug.contains([[0.0, 0.0, 0.05]])[0] and mug.contains([handle_centre])[0]
    assert not mug.contains([[0.055, 0.0, 0.05]])[0]  # the hole of the handle


def test_generation_is_deterministic_across_processes_and_seeds(tmp_path: Path) -> None:
    a = generate_demo_object("l_block", tmp_path / "a", seed=3)
    assert a == tmp_path / "a" / "l_block" / "l_block.obj"
    assert {p.suffix for p in a.parent.iterdir()} == {".obj", ".mtl", ".png"}
    code = "import sys; from robot.sim.demo_objects import generate_demo_object as g; g('l_block', sys.argv[1], seed=3)"
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "b")], check=True, cwd=REPO)
    for suffix in (".obj", ".mtl", ".png"):
        assert (
            a.with_suffix(suffix).read_bytes()
            == (tmp_path / "b" / "l_block" / f"l_block{suffix}").read_bytes()
        )
    c = generate_demo_object("l_block", tmp_path / "c", seed=4)
    img_a, img_c = (np.asarray(Image.open(p.with_suffix(".png")), dtype=float) for p in (a, c))
    assert np.abs(img_a - img_c).mean() > 20
    assert "vt " in a.read_text() and "map_Kd l_block.png" in a.with_suffix(".mtl").read_text()


def test_baked_texture_follows_the_obj_uv_convention() -> None:
    """A colour baked from the 3D position reads back (trimesh, OBJ convention) at each face's UV centroid."""
    geom = merged_geometry(demo_mesh("l_block"))
    vmap, uv_faces, uvs = objects.unwrap_uv(geom.vertices, geom.faces, 256)
    pos_faces = vmap[uv_faces]
    lo, ext = geom.bounds[0], geom.extents

    def colour(face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        p = np.einsum("kj,kjc->kc", bary, geom.vertices[pos_faces[face]])
        return np.rint((p - lo) / ext * 255).astype(np.uint8)

    image = objects.bake_texture(uvs, uv_faces, colour, 256)
    got = trimesh.visual.uv_to_color(uvs[uv_faces].mean(axis=1), Image.fromarray(image))[:, :3]
    want = (geom.vertices[pos_faces].mean(axis=1) - lo) / ext * 255
    assert np.median(np.abs(got - want)) < 3


# ----------------------------------------------------------------------------- loading


def test_load_mesh_errors(tmp_path: Path) -> None:
    with pytest.raises(MeshError, match="not found"):
        load_mesh(tmp_path / "missing.obj")
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\n")
    with pytest.raises(MeshError, match="no faces"):
        load_mesh(tmp_path / "points.obj")
    trimesh.creation.box(extents=(60.0, 90.0, 150.0)).export(tmp_path / "box_mm.stl")
    with pytest.raises(MeshError, match=r"box_mm\.stl.*millimetres"):
        load_mesh(tmp_path / "box_mm.stl")
    trimesh.creation.box(extents=(0.002, 0.002, 0.002)).export(tmp_path / "tiny.ply")
    with pytest.raises(MeshError, match="under 5 mm"):
        load_mesh(tmp_path / "tiny.ply")
    (tmp_path / "junk.glb").write_bytes(b"definitely not a glb")
    with pytest.raises(MeshError, match=r"junk\.glb"):
        load_mesh(tmp_path / "junk.glb")
    (tmp_path / "mesh.xyz").write_text("0 0 0\n")
    with pytest.raises(MeshError, match="unsupported"):
        load_mesh(tmp_path / "mesh.xyz")


def test_glb_keeps_the_texture(tmp_path: Path) -> None:
    demo_mesh("box").export(tmp_path / "box.glb")
    mesh = load_mesh(tmp_path / "box.glb")
    assert isinstance(mesh.visual, trimesh.visual.TextureVisuals) and mesh.visual.uv is not None
    np.testing.assert_allclose(mesh.bounds, BOUNDS["box"], atol=1e-6)


def test_vertex_coloured_ply_is_baked_into_a_texture(tmp_path: Path) -> None:
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    red = np.rint((sphere.vertices[:, 2] / 0.04 + 1) * 127.5).astype(np.uint8)
    sphere.visual.vertex_colors = np.stack([red, np.full_like(red, 40), 255 - red, np.full_like(red, 255)], 1)
    sphere.export(tmp_path / "ball.ply")
    asset = prepare_object(tmp_path / "ball.ply", mass_kg=0.05, cache_dir=tmp_path / "cache")
    assert asset.name == "ball" and asset.metadata["visual"]["colour_source"] == "vertex"  # type: ignore[index]
    assert asset.texture_png_path is not None and asset.texture_png_path.suffix == ".png"
    assert "vt " in asset.visual_obj_path.read_text()
    colours = np.asarray(asset.mesh.visual.vertex_colors)[:, 0].astype(float)  # sampled back from the PNG
    want = (asset.mesh.vertices[:, 2] / 0.04 + 1) * 127.5
    assert np.median(np.abs(colours - want)) < 6


# ----------------------------------------------------------------------------- prepare_object


def test_prepare_box_mass_from_density_and_mass(cache: Path) -> None:
    asset = prepare_object("box", density_kg_m3=250.0, cache_dir=cache)
    assert asset.mass_kg == pytest.approx(250.0 * 0.06 * 0.09 * 0.15, rel=1e-6)
    assert asset.metadata["volume_method"] == "mesh" and asset.mesh.is_watertight
    np.testing.assert_allclose(asset.metadata["com_O_m"], [0, 0, 0.075], atol=1e-9)  # type: ignore[arg-type]
    np.testing.assert_allclose(asset.extents_m, (0.06, 0.09, 0.15), atol=1e-6)
    assert prepare_object("box", mass_kg=0.3, cache_dir=cache).mass_kg == 0.3
    assert prepare_object("box", cache_dir=cache).mass_kg == DEMO_OBJECTS["box"].mass_kg
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(InvalidInputError, match="mass_kg"):
            prepare_object("box", mass_kg=bad, cache_dir=cache)
    with pytest.raises(InvalidInputError, match="density"):
        prepare_object("box", density_kg_m3=0.0, cache_dir=cache)
    with pytest.raises(InvalidInputError, match="letters"):
        prepare_object("box", name="my box!", cache_dir=cache)
    # the box is convex: one exact piece, whose volume is the box's
    ((v, f),) = asset.collision_pieces
    assert trimesh.Trimesh(v, f).volume >= 0.9 * asset.metadata["volume_m3"]  # type: ignore[operator]


def test_file_without_mass_or_density_and_open_meshes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    box = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    box.export(tmp_path / "cube.obj")
    with pytest.raises(InvalidInputError, match="give mass or density"):
        prepare_object(tmp_path / "cube.obj", cache_dir=tmp_path)
    in_memory = prepare_object(box, name="cube", mass_kg=0.2, cache_dir=tmp_path)
    assert in_memory.name == "cube" and in_memory.metadata["collision"]["reason"] == "mesh is convex"  # type: ignore[index]
    lidless = trimesh.Trimesh(box.vertices, box.faces[box.face_normals[:, 2] < 0.5])
    lidless.export(tmp_path / "open_box.stl")  # a quad hole: filled
    asset = prepare_object(tmp_path / "open_box.stl", density_kg_m3=1000.0, cache_dir=tmp_path)
    assert asset.texture_png_path is None and "vt " not in asset.visual_obj_path.read_text()
    assert asset.metadata["holes_filled"] and asset.metadata["volume_method"] == "mesh"
    assert asset.mass_kg == pytest.approx(1000.0 * 0.05**3)
    tube = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=32)
    tube = trimesh.Trimesh(tube.vertices, tube.faces[np.abs(tube.face_normals[:, 2]) < 0.5])  # no caps
    tube.export(tmp_path / "tube.ply")
    monkeypatch.setattr(objects, "_run_coacd", lambda *a, **k: [])  # keep the test fast
    asset = prepare_object(tmp_path / "tube.ply", density_kg_m3=1000.0, cache_dir=tmp_path)
    assert str(asset.metadata["volume_method"]).startswith("convex_hull")
    assert asset.mass_kg == pytest.approx(1000.0 * np.pi * 0.03**2 * 0.1, rel=0.02)
    assert asset.metadata["collision"]["method"] == "convex_hull"  # type: ignore[index]


def test_visual_obj_and_pieces_load_in_mujoco(cache: Path) -> None:
    asset = prepare_object("l_block", cache_dir=cache)
    assert asset.texture_png_path is not None and asset.mesh.is_watertight
    spec = mujoco.MjSpec()
    spec.add_mesh(name="visual", file=str(asset.visual_obj_path))
    tex = spec.add_texture(name="tex", type=mujoco.mjtTexture.mjTEXTURE_2D, file=str(asset.texture_png_path))
    mat = spec.add_material(name="mat")
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    body = spec.worldbody.add_body(name="obj")
    body.add_freejoint()
    body.add_geom(
        type=mujoco.mjtGeom.mjGEOM_MESH, meshname="visual", material="mat", contype=0, conaffinity=0
    )
    for i, (v, _) in enumerate(asset.collision_pieces):
        spec.add_mesh(name=f"col{i}", uservert=v.ravel().tolist())
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"col{i}")
    model = spec.compile()
    assert model.mesh_texcoordnum[0] > 0 and model.ntex == 1
    assert model.ngeom == 1 + len(asset.collision_pieces)


def _check_pieces(asset: ObjectAsset) -> float:
    total = 0.0
    for v, f in asset.collision_pieces:
        assert len(v) <= objects.MAX_PIECE_VERTICES and f.max() < len(v)
        piece = trimesh.Trimesh(v, f)
        hull = piece.convex_hull
        assert piece.volume == pytest.approx(hull.volume, rel=1e-6)  # convex and outward
        total += hull.volume
    return total


def test_decomposition_is_cached_and_identical(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    first = prepare_object("l_block", cache_dir=tmp_path)
    assert first.metadata["collision"]["method"] == "coacd"  # type: ignore[index]
    assert first.metadata["collision"]["cache_hit"] is False  # type: ignore[index]
    assert len(first.collision_pieces) >= 2
    assert _check_pieces(first) >= 0.9 * float(first.metadata["volume_m3"])  # type: ignore[arg-type]
    calls: list[int] = []

    def counting(*args: object, **kwargs: object) -> None:
        calls.append(1)
        raise AssertionError("CoACD must not run on a cache hit")

    monkeypatch.setattr(objects, "_run_coacd", counting)
    second = prepare_object("l_block", cache_dir=tmp_path)
    assert not calls and second.metadata["collision"]["cache_hit"] is True  # type: ignore[index]
    assert second.metadata["visual"]["cache_hit"] is True  # type: ignore[index]
    assert second.content_hash == first.content_hash and second.visual_obj_path == first.visual_obj_path
    assert len(second.collision_pieces) == len(first.collision_pieces)
    for (v1, f1), (v2, f2) in zip(first.collision_pieces, second.collision_pieces, strict=True):
        np.testing.assert_array_equal(v1, v2)
        np.testing.assert_array_equal(f1, f2)
    # no leftovers of the atomic writes
    assert not [p for p in tmp_path.rglob("*") if ".tmp" in p.name]


def test_coacd_failure_and_timeout_fall_back_to_the_hull(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def timeout(*args: object, **kwargs: object) -> None:
        raise TimeoutError("CoACD took longer than 1 s")

    monkeypatch.setattr(objects, "_run_coacd", timeout)
    a = prepare_object("l_block", cache_dir=tmp_path / "t")
    info = a.metadata["collision"]
    assert info["method"] == "convex_hull" and "longer" in info["reason"]  # type: ignore[index]
    assert len(a.collision_pieces) == 1 and not list((tmp_path / "t").rglob("collision.npz"))  # not cached

    def crash(*args: object, **kwargs: object) -> None:
        raise RuntimeError("boom")

    monkeypatch.setattr(objects, "_run_coacd", crash)
    b = prepare_object("l_block", cache_dir=tmp_path / "c")
    assert "boom" in b.metadata["collision"]["reason"]  # type: ignore[index]
    assert len(list((tmp_path / "c").rglob("collision.npz"))) == 1  # a deterministic failure is cached


def test_corrupt_cache_entry_is_recomputed(tmp_path: Path) -> None:
    first = prepare_object("box", cache_dir=tmp_path)
    npz = tmp_path / first.content_hash / "collision.npz"
    npz.write_bytes(npz.read_bytes()[:50])
    again = prepare_object("box", cache_dir=tmp_path)
    assert again.metadata["collision"]["cache_hit"] is False and len(again.collision_pieces) == 1  # type: ignore[index]


def test_bowl_pieces_keep_the_cavity(bowl: ObjectAsset) -> None:
    assert bowl.metadata["collision"]["method"] == "coacd" and len(bowl.collision_pieces) > 3  # type: ignore[index]
    _check_pieces(bowl)
    inner = np.array([[0.0, 0.0, 0.006 + 0.01], [0.0, 0.0, 0.035], [0.03, 0.0, 0.03]])
    for v, f in bowl.collision_pieces:
        assert not trimesh.Trimesh(v, f).contains(inner).any()
    lo, hi = np.array(BOUNDS["bowl"])
    for v, _ in bowl.collision_pieces:
        assert np.all(v >= lo - 2e-3) and np.all(v <= hi + 2e-3)


def test_large_textures_are_downsized(tmp_path: Path, cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    obj = generate_demo_object("l_block", tmp_path)
    monkeypatch.setattr(objects, "MAX_TEXTURE_PX", 256)
    asset = prepare_object(obj, mass_kg=0.1, cache_dir=cache)
    assert asset.name == "l_block" and asset.metadata["visual"]["colour_source"] == "texture"  # type: ignore[index]
    assert asset.texture_png_path is not None and Image.open(asset.texture_png_path).size == (256, 256)
    np.testing.assert_allclose(asset.mesh.bounds, BOUNDS["l_block"], atol=1e-6)

"""The ``neural`` backend: registry entry, and the acceptance scene (a textured sphere seen
from three dozen views with a fake gripper in front of part of it) trained on the CPU."""

from __future__ import annotations

import json
import shutil
from functools import partial
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from recon.backends import BACKENDS, FusionInput  # noqa: E402
from recon.backends.neural import NeuralConfig  # noqa: E402
from recon.mesh import build_mesh  # noqa: E402
from recon.pipeline import ReconResult, reconstruct  # noqa: E402
from tests.recon.scenes import look_at  # noqa: E402

R = 0.04
FINGERS = [  # fake gripper fingers in O (lo, hi), 8 mm off the sphere: they hide part of it from many views
    (np.array([-0.012, 0.048, -0.012]), np.array([0.012, 0.058, 0.075])),
    (np.array([-0.012, -0.058, -0.012]), np.array([0.012, -0.048, 0.075])),
]


def _box_t(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
    a, b = (lo - o) * inv, (hi - o) * inv
    tn, tf = np.minimum(a, b).max(-1), np.maximum(a, b).min(-1)
    return np.where((tn < tf) & (tn > 0), tn, np.inf)


def sphere_scene(n_views: int = 36, size: int = 128, f: float = 300.0, dist: float = 0.32) -> FusionInput:
    """Ray-cast frames of a checkered sphere (radius R at O's origin) behind two fake fingers,
    in front of a random block background; exact masks and depth (camera z)."""
    rng = np.random.default_rng(0)
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    vv, uu = np.mgrid[0:size, 0:size]
    d_C = np.stack([(uu - K[0, 2]) / f, (vv - K[1, 2]) / f, np.ones((size, size))], -1).reshape(-1, 3)
    rgbs, depths, objs, grips, X_CO, grip_depths = [], [], [], [], [], []
    elev = np.radians(np.resize([-35.0, -10.0, 15.0, 40.0, 65.0, 5.0], n_views))
    for phi, el in zip(np.linspace(0, 2 * np.pi, n_views, endpoint=False), elev, strict=True):
        X_OC = look_at(dist * np.array([np.cos(el) * np.cos(phi), np.cos(el) * np.sin(phi), np.sin(el)]))
        o, d = X_OC[:3, 3], d_C @ X_OC[:3, :3].T
        a, b, c = (d * d).sum(-1), (d * o).sum(-1), o @ o - R * R
        disc = b * b - a * c
        ts = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
        tg = np.minimum(*[_box_t(o, d, lo, hi) for lo, hi in FINGERS])
        on_s, on_g = np.isfinite(ts) & (ts <= tg), np.isfinite(tg) & (tg < ts)
        col = np.kron(rng.random((size // 8, size // 8, 3)), np.ones((8, 8, 1))).reshape(-1, 3)
        n = (o + ts[on_s, None] * d[on_s]) / R
        lat, lon = np.arcsin(np.clip(n[:, 2], -1, 1)), np.arctan2(n[:, 1], n[:, 0])
        chk = ((np.floor(lat / (np.pi / 6)) + np.floor(lon / (np.pi / 6))) % 2)[:, None] > 0
        col[on_s] = np.where(chk, [0.9, 0.4, 0.15], [0.15, 0.45, 0.9]) * (0.8 + 0.2 * n[:, 2:3] ** 2)
        col[on_g] = 0.2
        t = np.minimum(ts, tg)
        rgbs.append((np.clip(col, 0, 1) * 255).astype(np.uint8).reshape(size, size, 3))
        depths.append(np.where(np.isfinite(t), t, 0.8).astype(np.float32).reshape(size, size))
        objs.append((on_s * 255).astype(np.uint8).reshape(size, size))
        grips.append((on_g * 255).astype(np.uint8).reshape(size, size))
        X_CO.append(np.linalg.inv(X_OC))
        # the fingers' depth as the pipeline renders it from kinematics (camera z, 0 = none)
        grip_depths.append(np.where(np.isfinite(tg), tg, 0.0).astype(np.float32).reshape(size, size))

    def inside(p: np.ndarray) -> np.ndarray:
        return np.any([((p >= lo) & (p <= hi)).all(-1) for lo, hi in FINGERS], axis=0)

    return FusionInput(
        K,
        rgbs,
        depths,
        objs,
        grips,
        X_CO,
        [inside] * n_views,
        gripper_depths=[partial(np.asarray, g) for g in grip_depths],
    )


def test_neural_config_from_a_mapping_names_unknown_settings() -> None:
    from recon.backends.neural import neural_config
    from robot.errors import InvalidInputError

    assert neural_config({"iterations": 7}).iterations == 7
    with pytest.raises(InvalidInputError, match="itterations"):
        neural_config({"itterations": 7})


def test_settings_from_strings_read_json_values_and_name_a_malformed_item() -> None:
    """``parse_settings`` (the CLI's and the ablation bench's ``--neural FIELD=VALUE``)."""
    from recon.backends.neural import parse_settings
    from robot.errors import InvalidInputError

    got = parse_settings(["iterations=800", "alpha_transparent=false", "surface=density", " seed = 3"])
    assert got == {"iterations": 800, "alpha_transparent": False, "surface": "density", "seed": 3}
    for bad in ("resolution", "=3"):
        with pytest.raises(InvalidInputError, match=f"expected FIELD=VALUE, got '{bad}'"):
            parse_settings(["iterations=1", bad])


def test_neural_is_registered() -> None:
    assert "neural" in BACKENDS.names()
    from recon.backends.neural import NeuralBackend

    b = BACKENDS.create("neural", resolution=32, iterations=1)
    assert isinstance(b, NeuralBackend)
    assert b.config.alpha_transparent and b.config.exclude_gripper and b.config.depth_weight > 0


@pytest.mark.parametrize(
    ("sdf_beta", "surface"),
    [(0.0, "density"), (1.0, "density"), (0.0, "rendered_depth")],
    ids=["density", "sdf", "rendered_depth"],
)
def test_sphere_behind_fake_gripper_trains_fast_and_closed_within_2mm(sdf_beta: float, surface: str) -> None:
    from scipy.spatial import cKDTree
    from trimesh.sample import sample_surface

    # budgets with room under the 60 s line on a CPU half as fast as this one: CI took 67 s of
    # CPU for 500 density steps (47 s here); 300 steps take 31 s here and reach p99 1.0 mm.
    # SDF mode needs 400 (32 s here; at 250 its p99 radial error is 2.5 mm)
    iterations = 300 if sdf_beta == 0.0 else 400
    scene = sphere_scene()
    assert sum(
        int(((g > 0) & (o == 0)).sum()) for g, o in zip(scene.gripper_masks, scene.object_masks, strict=True)
    )
    backend = BACKENDS.create(
        "neural",
        resolution=64,
        coarse_resolution=32,
        iterations=iterations,
        rays_per_batch=1024,
        gripper_dilate_px=1,
        device="cpu",
        threads=1,
        sdf_beta=sdf_beta,
        surface=surface,
        surface_frames=36,  # the scene's 128 px frames: every frame, every pixel
        surface_stride=1,
    )
    res = backend.reconstruct(scene)
    # an iteration budget (no wall-clock cap), so the result does not depend on the load;
    # the CPU time it takes: ~31 s on this machine in density mode
    assert res.info["iterations"] == iterations and res.info["train_cpu_s"] < 60.0, res.info
    mesh = build_mesh(res.vertices, res.faces, res.vertex_observed)
    assert mesh.checks["ok"], mesh.checks  # closed, manifold, positive volume
    m = mesh.mesh.copy()
    m.apply_translation(mesh.X_OOc[:3, 3])  # back to O
    signed = np.linalg.norm(sample_surface(m, 20000, seed=0)[0], axis=1) - R
    assert abs(np.median(signed)) < 0.0005, np.median(signed)  # no systematic level offset
    radial = np.abs(signed)
    q = np.random.default_rng(1).normal(size=(20000, 3))
    q = q / np.linalg.norm(q, axis=1, keepdims=True) * R
    to_rec, _ = cKDTree(sample_surface(m, 100000, seed=2)[0]).query(q)
    assert np.percentile(radial, 99) < 0.002, np.percentile(radial, [50, 99, 100])
    assert np.percentile(to_rec, 99) < 0.002, np.percentile(to_rec, [50, 99, 100])


def test_recon_config_neural_section_reaches_the_backend(
    scan_dir: Path, recon_run: ReconResult, tmp_path: Path
) -> None:
    """``ReconConfig.neural`` configures the ``neural`` fusion stage (the run resumes the shared
    run's segmentation and tracking, so only a small field trains)."""
    from tests.recon.conftest import fast_config

    out = tmp_path / "run"
    for sub in ("segmentation", "tracking"):
        shutil.copytree(recon_run.out_dir / sub, out / sub)
        (out / "stages").mkdir(exist_ok=True)
        shutil.copy(recon_run.out_dir / "stages" / f"{sub}.json", out / "stages")
    cfg = fast_config()
    cfg.backend, cfg.texture_enabled = "neural", False
    cfg.neural = NeuralConfig(resolution=40, coarse_resolution=20, iterations=150, rays_per_batch=1024)
    res = reconstruct(scan_dir, out, cfg)
    rep = res.report
    assert set(rep["resumed"]) >= {"segmentation", "tracking"}, rep["resumed"]
    info = json.loads((out / "stages" / "fusion.json").read_text())["info"]
    assert info["iterations"] == 150 and max(info["grid_shape"]) == 40, info
    assert rep["backend"] == "neural" and rep["watertight"], rep


def test_a_start_shape_replaces_the_fog_and_is_checked() -> None:
    """``NeuralBackend(config, start=...)``: the field starts dense inside the shape and empty
    outside (``bench.neural_ablation --start reference``); SDF mode or a non-positive density is
    refused by name."""
    from recon.backends.neural import NeuralBackend
    from robot.errors import InvalidInputError

    def ball(p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p, axis=1) < R

    cfg = NeuralConfig(resolution=32, coarse_resolution=32, iterations=1, rays_per_batch=256, device="cpu")
    b = NeuralBackend(cfg, start=ball, start_density=(3.0, 0.001))
    b.reconstruct(sphere_scene(n_views=8, size=64))
    pts = torch.tensor(
        [[0.0, 0.0, 0.0], [0.0, 0.0, 0.6 * R], [0.8 * R, 0.8 * R, 0.0], [0.0, -0.8 * R, -0.8 * R]]
    )
    d = b.field.query_density(pts).detach().numpy()
    assert (d[:2] > 2.0).all() and (d[2:] < 0.01).all(), d  # one Adam step from (3, 0.001)
    fog = NeuralBackend(cfg)
    fog.reconstruct(sphere_scene(n_views=8, size=64))
    assert abs(float(fog.field.query_density(pts[:1]).detach()[0]) - cfg.init_density) < 0.05  # the fog start
    with pytest.raises(InvalidInputError, match="density mode"):
        NeuralBackend(NeuralConfig(sdf_beta=1.0), start=ball)
    with pytest.raises(InvalidInputError, match="must be > 0"):
        NeuralBackend(cfg, start=ball, start_density=(3.0, 0.0))
    with pytest.raises(InvalidInputError, match="one bool per point"):
        NeuralBackend(cfg, start=lambda p: ball(p)[:-1]).reconstruct(sphere_scene(n_views=8, size=64))

"""The neural backend's gripper pixels: which part of their rays trains (``gripper_free_space``),
and rays that end before the box exit (``render(..., t_max=...)``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from recon.backends import FusionInput  # noqa: E402
from recon.backends.neural import NeuralBackend, NeuralConfig, training_frames  # noqa: E402
from recon.backends.neural_render import Rays, render  # noqa: E402
from recon.backends.neural_visibility import object_box  # noqa: E402
from tests.recon.test_neural import sphere_scene  # noqa: E402
from tests.recon.test_neural_fusion import WALL_X, slab_field  # noqa: E402


def _pools(scene: FusionInput, **switches: object) -> tuple[dict[str, np.ndarray], list[int], NeuralConfig]:
    c = NeuralConfig(gripper_dilate_px=1, **switches)  # type: ignore[arg-type]
    idx = training_frames(len(scene.depth_m), c.max_frames)
    lo, hi = object_box(scene, idx, c.margin_m, c.margin_fraction)
    return NeuralBackend(c)._pools(scene, idx, lo, hi), idx, c


def test_gripper_pixels_train_as_free_space_up_to_the_rendered_gripper() -> None:
    scene = sphere_scene(n_views=6)
    pools, idx, c = _pools(scene, gripper_free_space=True)
    H, W = scene.depth_m[0].shape
    finite = np.isfinite(pools["bg_tmax"])
    free = pools["bg"][finite]
    assert len(free) == pools["gripper_free"] > 0
    frame, pix = free // (H * W), free % (H * W)
    grip = np.stack([scene.gripper_masks[i] > 0 for i in idx]).reshape(len(idx), -1)
    g = np.stack([scene.gripper_depths[i]() for i in idx]).reshape(len(idx), -1)
    # every visible gripper pixel whose ray crosses the box, and nothing else
    want = np.intersect1d(np.flatnonzero(grip.reshape(-1)), pools["vis"])
    np.testing.assert_array_equal(np.sort(free), want)
    # its ray ends the margin before the fingers' rendered surface (camera z)
    np.testing.assert_allclose(pools["bg_tmax"][finite], g[frame, pix] - c.gripper_free_margin_m, atol=1e-6)
    assert not np.isin(free, pools["obj"]).any()
    # the other transparent pixels run to the box exit and stay off the grown gripper mask
    rest = pools["bg"][~finite]
    assert not pools["gripper"].reshape(-1)[rest].any()


@pytest.mark.parametrize(
    "switches",
    [
        {"gripper_free_space": False},
        {"alpha_transparent": False},
        {"depth_weight": 0.0, "exclude_gripper": False},
    ],
    ids=["whole_ray_excluded", "no_transparent_pixels", "gripper_trains_as_background"],
)
def test_without_gripper_free_space_no_ray_is_cut_short(switches: dict[str, object]) -> None:
    scene = sphere_scene(n_views=6)
    pools, idx, _ = _pools(scene, **switches)
    assert pools["gripper_free"] == 0 and np.isinf(pools["bg_tmax"]).all()
    grip = np.flatnonzero(np.stack([scene.gripper_masks[i] > 0 for i in idx]).reshape(-1))
    in_bg = np.isin(grip, pools["bg"])
    if switches.get("exclude_gripper") is False:  # variant (ii): the whole ray trains as transparent
        assert in_bg[np.isin(grip, pools["vis"])].all()
    else:
        assert not in_bg.any()


def test_without_rendered_gripper_depths_the_whole_ray_is_excluded() -> None:
    scene = sphere_scene(n_views=6)
    scene.gripper_depths = []
    pools, _, _ = _pools(scene, gripper_free_space=True)
    assert pools["gripper_free"] == 0 and np.isinf(pools["bg_tmax"]).all()


def test_a_ray_cut_short_before_the_wall_sees_through() -> None:
    f = slab_field()
    origin = torch.tensor([[-0.3, 0.0, 0.0]] * 3)
    direction = torch.tensor([[1.0, 0.0, 0.0]] * 3)
    wall_t = 0.3 + WALL_X  # t along +x where the dense half starts
    t_max = torch.tensor([wall_t - 0.005, wall_t + 0.005, torch.inf])
    r = render(f, Rays(origin, direction), 0.0005, jitter=False, t_max=t_max)
    assert r.opacity[0] < 0.01 and r.opacity[1] > 0.99 and r.opacity[2] > 0.99
    np.testing.assert_allclose(r.t_far.numpy(), [wall_t - 0.005, wall_t + 0.005, 0.35], atol=1e-6)
    # the full ray is the ray without t_max
    full = render(f, Rays(origin, direction), 0.0005, jitter=False)
    np.testing.assert_allclose(r.opacity[2].item(), full.opacity[2].item(), atol=1e-7)


@pytest.mark.parametrize("sdf_beta", [None, 1.0], ids=["density", "sdf"])
def test_smoothing_does_not_reach_across_the_carved_gripper_volume(sdf_beta: float | None) -> None:
    """The gripper's own volume is carved (known empty) every step; the smoothness terms leave out
    every difference that touches it, so it does not drain the density next to it (what no ray
    holds there, the patch under a finger, keeps its value)."""
    from recon.backends.neural_field import GridField

    f = GridField(
        np.zeros(3), np.full(3, 0.009), (10, 10, 10), unit_m=0.001, init_density=0.5, sdf_beta=sdf_beta
    )
    if sdf_beta is not None:  # a plane s = x - 5 voxels: a distance, so the eikonal term is 0
        f.density_raw.data = (torch.arange(10.0)[:, None, None].expand(10, 10, 10) - 5.0)[None, None].clone()
    finger = torch.zeros(10, 10, 10, dtype=torch.bool)
    finger[7:] = True  # a slab of the grid the gripper occupies
    f.carve(finger)
    dens, col = f.regularisers(0)
    (dens + col).backward()
    assert f.density_raw.grad is not None
    # nothing outside the slab is pulled towards its emptied value
    assert float(f.density_raw.grad[0, 0][:7].abs().max()) < 1e-9
    assert dens.item() < 1e-9
    # without the record of what was carved, the same grid is smoothed across the slab's face
    f.density_raw.grad = None
    f.carved = None
    dens, _ = f.regularisers(0)
    dens.backward()
    assert float(f.density_raw.grad[0, 0][6].abs().max()) > 1e-3


def test_hidden_pixels_are_the_gripper_pixels_in_front_of_the_object() -> None:
    """``bench.neural_ablation.hidden_pixels``: the pixels where the fingers hide the sphere (the
    bench renders the field there, the thesis' figure 5.1 (h) against (i)) are gripper pixels whose
    ray goes on to meet the sphere, and they cover most of them (only rims are left out)."""
    from bench.neural_ablation import hidden_pixels
    from tests.recon.test_neural import R

    scene = sphere_scene(n_views=6, size=96, f=220.0)
    k = np.arange(200_000) + 0.5  # a Fibonacci sphere: even samples of the surface
    z = 1 - 2 * k / len(k)
    phi = np.pi * (1 + 5**0.5) * k
    pts = R * np.c_[np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z]
    H, W = scene.depth_m[0].shape
    vv, uu = np.mgrid[0:H, 0:W]
    covered, total = 0, 0
    for f in range(6):
        X_OC = np.linalg.inv(scene.X_CO[f])
        d = np.stack(
            [(uu - scene.K[0, 2]) / scene.K[0, 0], (vv - scene.K[1, 2]) / scene.K[1, 1], np.ones((H, W))], -1
        )
        d = d.reshape(-1, 3) @ X_OC[:3, :3].T
        o = X_OC[:3, 3]
        meets = ((d @ o) ** 2 - (d * d).sum(-1) * (o @ o - R * R) > 0).reshape(H, W)
        truth = meets & (scene.gripper_masks[f] > 0)
        hidden = hidden_pixels(scene, f, pts)
        assert not (hidden & ~truth).any()
        assert not (hidden & (scene.object_masks[f] > 0)).any()
        covered, total = covered + int(hidden.sum()), total + int(truth.sum())
    assert total > 0 and covered > 0.7 * total, (covered, total)


def test_gripper_only_is_the_surface_no_frame_sees_as_the_object() -> None:
    """``bench.neural_ablation.gripper_views``: a cap of the sphere that a fake finger 10 mm in front
    hides in every frame is reached by the gripper's rays only (``hidden`` and not ``seen``); the
    rest of the sphere, which object pixels show, is not; and once one frame shows the cap as the
    object, the part of it that frame faces is seen."""
    from bench.neural_ablation import gripper_views
    from tests.recon.test_neural import R

    scene = sphere_scene(n_views=6, size=96, f=220.0)
    k = np.arange(20_000) + 0.5  # a Fibonacci sphere
    z = 1 - 2 * k / len(k)
    phi = np.pi * (1 + 5**0.5) * k
    pts = R * np.c_[np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z]
    H, W = scene.depth_m[0].shape
    vv, uu = np.mgrid[0:H, 0:W]
    cap_z = 0.6 * R
    truth = [
        (m.copy(), g.copy(), d.copy())
        for m, g, d in zip(scene.object_masks, scene.gripper_masks, scene.depth_m, strict=True)
    ]
    facing = np.zeros((6, len(pts)))
    for f in range(6):
        X_OC = np.linalg.inv(scene.X_CO[f])
        o = X_OC[:3, 3]
        d = np.stack(
            [(uu - scene.K[0, 2]) / scene.K[0, 0], (vv - scene.K[1, 2]) / scene.K[1, 1], np.ones((H, W))], -1
        )
        d = d.reshape(-1, 3) @ X_OC[:3, :3].T
        a, b, c = (d * d).sum(-1), (d * o).sum(-1), o @ o - R * R
        t = (-b - np.sqrt(np.maximum(b * b - a * c, 0))) / a
        hit_z = (o[2] + t * d[:, 2]).reshape(H, W)
        on = scene.object_masks[f] > 0
        cap = on & (hit_z > cap_z)
        scene.gripper_masks[f] = np.where(cap, 255, 0).astype(np.uint8)  # the cap only, no fingers
        scene.object_masks[f] = np.where(on & ~cap, 255, 0).astype(np.uint8)
        scene.depth_m[f] = np.where(cap, scene.depth_m[f] - 0.01, scene.depth_m[f]).astype(np.float32)
        view = o - pts
        facing[f] = (view * pts).sum(1) / (np.linalg.norm(view, axis=1) * R)
    hidden, seen = gripper_views(pts, scene, list(range(6)))
    only = hidden & ~seen
    on_cap = pts[:, 2] > cap_z + 0.002
    faced = on_cap & (facing.max(0) > 0.3)
    assert faced.sum() > 500
    assert only[faced].mean() > 0.9
    # off the cap, a point some frame faces is seen (one no frame faces can be behind the cap's
    # pixels, and the scene's two fingers, no longer in the gripper masks, shade |y| > 0.03)
    rest = (pts[:, 2] < cap_z - 0.002) & (facing.max(0) > 0.3) & (np.abs(pts[:, 1]) < 0.02)
    assert rest.sum() > 3000 and only[rest].mean() < 0.01
    # frame 4 (65 degrees up) shows the cap as it is: what it faces is seen, and no longer only
    scene.object_masks[4], scene.gripper_masks[4], scene.depth_m[4] = truth[4]
    hidden, seen = gripper_views(pts, scene, list(range(6)))
    shown = on_cap & (facing[4] > 0.3)
    assert shown.sum() > 300
    assert seen[shown].mean() > 0.95 and (hidden & ~seen)[shown].mean() < 0.05


def test_true_placement_is_the_mean_of_the_true_poses_in_the_scan_frame() -> None:
    """``bench.neural_ablation.true_placement``: from the simulator's true object poses and the
    tracked ones, where the reference lies in O (tracking noise of a few mm / degrees averages out),
    and None without ground truth."""
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from bench.neural_ablation import true_placement
    from robot.transforms import invert

    rng = np.random.default_rng(3)
    X_ref_O = np.eye(4)  # maps points in O to the reference's frame
    X_ref_O[:3, :3] = Rotation.from_euler("xyz", [20, -35, 110], degrees=True).as_matrix()
    X_ref_O[:3, 3] = [0.01, -0.02, 0.03]
    X_WC = np.eye(4)
    X_WC[:3, 3] = [0.5, 0.0, 0.4]
    gt, X_CO = [], []
    for _ in range(40):
        X_WO = np.eye(4)
        X_WO[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        X_WO[:3, 3] = rng.normal(0, 0.1, 3)
        noise = np.eye(4)  # the tracking's error in O
        noise[:3, :3] = Rotation.from_rotvec(rng.normal(0, np.radians(1.0), 3)).as_matrix()
        noise[:3, 3] = rng.normal(0, 0.002, 3)
        gt.append(X_WO)
        # the tracked X_CO that maps O to the camera: X_CW X_WO X_ref_O, off by the noise
        X_CO.append(invert(X_WC) @ X_WO @ X_ref_O @ noise)
    ds = SimpleNamespace(has_ground_truth=lambda: True, gt_X_WO=lambda i: gt[i], X_WC=X_WC)
    X = true_placement(ds, SimpleNamespace(X_CO=X_CO), list(range(40)))  # type: ignore[arg-type]
    assert X is not None
    D = invert(X_ref_O) @ X  # identity when X maps O to the reference exactly
    assert np.linalg.norm(D[:3, 3]) < 0.001
    assert np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))) < 0.5
    np.testing.assert_allclose(X[:3, :3] @ X[:3, :3].T, np.eye(3), atol=1e-9)
    ds.has_ground_truth = lambda: False
    assert true_placement(ds, SimpleNamespace(X_CO=X_CO), [0]) is None  # type: ignore[arg-type]


def test_gripper_rays_see_the_measured_free_space_through_an_untrained_fog() -> None:
    """``unseen_voxels``: a gripper pixel's ray sees all the way to its measured depth whatever the
    field holds there (variant (iii) never trains it), and no farther; one with no return is not
    cast. In a dense fog no other ray gets past its first voxels."""
    from recon.backends.neural_field import GridField, inverse_softplus
    from recon.backends.neural_visibility import unseen_voxels

    scene = sphere_scene(n_views=6, size=64, f=150.0)
    f = GridField(np.full(3, -0.07), np.full(3, 0.07), (57, 57, 57), unit_m=0.0025)
    f.density_raw.data = torch.full((1, 1, 57, 57, 57), float(inverse_softplus(torch.tensor(5.0))))
    idx = list(range(6))
    c = NeuralConfig(gripper_dilate_px=0)
    pools = NeuralBackend(c)._pools(scene, idx, f.lo.numpy().astype(float), f.hi.numpy().astype(float))
    H, W = scene.depth_m[0].shape
    depth = torch.as_tensor(np.stack([scene.depth_m[i] for i in idx])).reshape(-1)
    cams = (
        torch.as_tensor(scene.K, dtype=torch.float32),
        torch.as_tensor(np.stack([np.linalg.inv(scene.X_CO[i]) for i in idx]), dtype=torch.float32),
        H,
        W,
        depth,
    )
    hidden = unseen_voxels(f, pools, cams, c).reshape(-1)
    pts = f.grid_points().reshape(-1, 3).numpy().astype(np.float64)
    front = np.zeros(len(pts), bool)  # in front of a finger (by two voxels), in some frame
    for i in idx:
        p = pts @ scene.X_CO[i][:3, :3].T + scene.X_CO[i][:3, 3]
        u = np.rint(p[:, 0] / p[:, 2] * scene.K[0, 0] + scene.K[0, 2]).astype(int)
        v = np.rint(p[:, 1] / p[:, 2] * scene.K[1, 1] + scene.K[1, 2]).astype(int)
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        d = np.zeros(len(pts))
        d[ok] = scene.depth_m[i][v[ok], u[ok]]
        g = np.zeros(len(pts), bool)
        g[ok] = scene.gripper_masks[i][v[ok], u[ok]] > 0
        front |= g & (p[:, 2] < d - 0.005) & (p[:, 2] > d - 0.02)
    assert front.sum() > 100
    assert not hidden[front].any()
    # without depth supervision the grown ring's rays go through the fog like any other: less is seen
    wide = NeuralConfig(gripper_dilate_px=3)
    wpools = NeuralBackend(wide)._pools(scene, idx, f.lo.numpy().astype(float), f.hi.numpy().astype(float))
    with_ring = unseen_voxels(f, wpools, cams, wide).reshape(-1)
    no_depth = NeuralConfig(gripper_dilate_px=3, depth_weight=0.0)
    npools = NeuralBackend(no_depth)._pools(
        scene, idx, f.lo.numpy().astype(float), f.hi.numpy().astype(float)
    )
    without_ring = unseen_voxels(f, npools, cams, no_depth).reshape(-1)
    assert not without_ring[front].any()  # the gripper mask's own free space is still seen
    assert (without_ring & ~with_ring).sum() > 50 and not (with_ring & ~without_ring).any()
    # no return in the gripper pixels: their rays are not cast, and the fog hides that space
    for i in idx:
        scene.depth_m[i] = np.where(scene.gripper_masks[i] > 0, 0.0, scene.depth_m[i]).astype(np.float32)
    depth = torch.as_tensor(np.stack([scene.depth_m[i] for i in idx])).reshape(-1)
    hidden = unseen_voxels(f, pools, (*cams[:4], depth), c).reshape(-1)
    assert hidden[front].mean() > 0.9


def test_seed_summary_is_the_mean_and_sample_sd_over_the_seeds_of_each_variant() -> None:
    """``bench.neural_ablation.seed_summary``: one row per object, variant and surface trained with
    two seeds or more (the tsdf row and a single-seed variant get none), the mean and the sample
    standard deviation (ddof 1) of each rate, a rate missing from some seed's row left out."""
    from bench.neural_ablation import seed_summary

    rows: list[dict[str, object]] = [
        {"object": "can", "variant": "tsdf", "surface": "tsdf", "hole_rate": 0.0}
    ]
    for seed, (hole, floater) in enumerate([(0.02, 0.1), (0.04, 0.3), (0.09, 0.2)]):
        rows.append(
            {
                "object": "can",
                "variant": "ii_alpha",
                "seed": seed,
                "surface": "rendered_depth",
                "hole_rate": hole,
            }
        )
        rows[-1]["floater_rate"] = floater if seed else "-"  # one seed lacks it
    rows.append(
        {"object": "can", "variant": "iii_gripper", "seed": 0, "surface": "rendered_depth", "hole_rate": 0.01}
    )
    (row,) = seed_summary(rows, ("hole_rate", "floater_rate"))
    assert (row["object"], row["variant"], row["surface"], row["seeds"]) == (
        "can",
        "ii_alpha",
        "rendered_depth",
        3,
    )
    assert row["hole_rate_mean"] == pytest.approx(0.05)
    assert row["hole_rate_sd"] == pytest.approx(np.std([0.02, 0.04, 0.09], ddof=1))
    assert "floater_rate_mean" not in row


def test_plot_seed_holes_draws_the_seeded_rows_and_refuses_rows_without_seeds(tmp_path: Path) -> None:
    """``bench.plots.plot_seed_holes`` writes one panel per object from the rows that have a seed
    (the tsdf row has none), and names the problem when no row has one."""
    from PIL import Image

    from bench.plots import main, plot_seed_holes

    rows: list[dict[str, object]] = [{"object": "can", "variant": "tsdf", "hole_rate_true_pose": 0.0}]
    for obj in ("can", "bowl"):
        for v in ("ii_alpha", "iii_gripper"):
            for seed in range(3):
                rows.append(
                    {
                        "object": obj,
                        "variant": v,
                        "seed": seed,
                        "hole_rate_true_pose": 0.03 + 0.01 * seed,
                        "gripper_only_hole_rate_true_pose": 0.1,
                        "elsewhere_hole_rate_true_pose": float("nan") if seed == 2 else 0.02,
                    }
                )
    png = plot_seed_holes(rows, tmp_path / "seeds.png")
    w, h = Image.open(png).size
    assert w > 1.8 * h  # two panels side by side
    with pytest.raises(ValueError, match="no row has a seed"):
        plot_seed_holes(rows[:1], tmp_path / "none.png")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json", encoding="utf-8")
    with pytest.raises(SystemExit, match=r"bad\.json: not a bench\.neural_ablation result file"):
        main(["seeds", str(bad), "--out", str(tmp_path / "x.png")])

"""The neural backend's rendered-depth surface (:mod:`recon.backends.neural_fusion`): median
depth through a known field, and the rendered frames it hands the TSDF backend."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from recon.backends.neural_field import GridField, inverse_softplus  # noqa: E402
from recon.backends.neural_fusion import render_depth, rendered_frames  # noqa: E402
from recon.backends.neural_render import Rays  # noqa: E402
from robot.errors import InvalidInputError  # noqa: E402
from tests.recon.test_neural import sphere_scene  # noqa: E402

LO, HI, N = np.full(3, -0.05), np.full(3, 0.05), 41  # 2.5 mm grid spacing
WALL_X = 0.01  # grid points beyond this x are dense


def slab_field() -> GridField:
    """Empty space (density ~5e-5 per voxel) for x <= WALL_X, 20 per voxel beyond."""
    f = GridField(LO, HI, (N, N, N), unit_m=0.0025)
    x = torch.linspace(-0.05, 0.05, N)[:, None, None].expand(N, N, N)
    raw = torch.where(x > WALL_X + 1e-6, inverse_softplus(20.0), -10.0)
    f.density_raw.data = raw[None, None].float().clone()
    return f


def test_median_depth_sits_on_the_wall_and_misses_are_transparent() -> None:
    f = slab_field()
    origin = torch.tensor([[-0.3, 0.0, 0.0], [-0.3, 0.02, -0.01], [0.0, -0.3, 0.0]])
    direction = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-0.5, 1.0, 0.0]])
    r = render_depth(f, Rays(origin, direction), step_m=0.0005)
    # rays 0 and 1 run along +x into the dense half: opaque, half-opacity at the wall's ramp
    # (density rises over the grid cell past WALL_X; 20 per voxel is opaque within 0.1 voxel of it)
    assert r.opacity[0] > 0.99 and r.opacity[1] > 0.99
    for k in (0, 1):
        hit_x = -0.3 + float(r.depth[k])  # unit x-direction: t is the distance along x
        assert WALL_X < hit_x < WALL_X + 0.0025, hit_x
    # ray 2 crosses the box only at x <= 0 (entering at y = -0.05, x = -0.125..): it sees nothing
    assert r.opacity[2] < 0.01 and r.depth[2] == 0.0
    # the occupancy grid only skips empty cells: the same depths with it
    r2 = render_depth(f, Rays(origin, direction), step_m=0.0005, occupancy=f.occupancy(1e-3))
    np.testing.assert_allclose(r2.depth, r.depth, atol=1e-6)


def test_rendered_frames_are_the_sphere_where_the_field_is_opaque() -> None:
    """A field that is the scene's sphere renders object masks equal to the true ones (off the
    gripper) and depth equal to the true depth, at the pixel stride asked for."""
    from recon.backends.neural import NeuralBackend, NeuralConfig

    scene = sphere_scene(n_views=6, size=64, f=150.0)
    f = GridField(np.full(3, -0.06), np.full(3, 0.06), (49, 49, 49), unit_m=0.0025)
    p = f.grid_points()
    inside = p.norm(dim=-1) < 0.04
    f.density_raw.data = torch.where(inside, inverse_softplus(50.0), -10.0)[None, None].float()
    cfg = NeuralConfig(gripper_dilate_px=0)
    idx = list(range(6))
    pools = NeuralBackend(cfg)._pools(scene, idx, f.lo.numpy().astype(float), f.hi.numpy().astype(float))
    out = rendered_frames(f, scene, idx, pools, step_m=0.0005, max_frames=3, stride=2)
    assert len(out.depth_m) == 3 and out.depth_m[0].shape == (32, 32)
    np.testing.assert_allclose(out.K[:2], scene.K[:2] / 2)
    for k, i in enumerate([0, 2, 5]):  # evenly spaced: frames 0, 2.5 -> 2, 5
        true_obj = (scene.object_masks[i] > 0)[::2, ::2]
        got = out.object_masks[k] > 0
        assert (got != true_obj).mean() < 0.03, (got != true_obj).mean()  # the rim's pixels
        both = got & true_obj
        err = np.abs(out.depth_m[k][both] - scene.depth_m[i][::2, ::2][both])
        assert np.median(err) < 0.001 and np.percentile(err, 90) < 0.003, np.percentile(err, [50, 90])
        np.testing.assert_array_equal(out.gripper_masks[k] > 0, (scene.gripper_masks[i] > 0)[::2, ::2])
        np.testing.assert_allclose(out.X_CO[k], scene.X_CO[i])


def test_without_gripper_exclusion_the_fingers_pixels_are_fused_as_rendered() -> None:
    """``exclude_gripper`` off (ablation variants (i)-(ii)): no gripper mask is used after training,
    so the rendered frames carry none and the sphere the field renders behind the fingers is
    object there (a cut the gripper rays left would be fused as a hole)."""
    from recon.backends.neural import NeuralBackend, NeuralConfig

    scene = sphere_scene(n_views=6, size=64, f=150.0)
    f = GridField(np.full(3, -0.06), np.full(3, 0.06), (49, 49, 49), unit_m=0.0025)
    inside = f.grid_points().norm(dim=-1) < 0.04
    f.density_raw.data = torch.where(inside, inverse_softplus(50.0), -10.0)[None, None].float()
    idx = list(range(6))
    lo, hi = f.lo.numpy().astype(float), f.hi.numpy().astype(float)
    outs = {}
    for exclude in (True, False):
        pools = NeuralBackend(NeuralConfig(gripper_dilate_px=0, exclude_gripper=exclude))._pools(
            scene, idx, lo, hi
        )
        outs[exclude] = rendered_frames(f, scene, idx, pools, step_m=0.0005, max_frames=3, stride=2)
    behind = 0
    for k, i in enumerate([0, 2, 5]):
        grip = (scene.gripper_masks[i] > 0)[::2, ::2]
        assert not (outs[False].gripper_masks[k] > 0).any()
        np.testing.assert_array_equal(outs[True].gripper_masks[k] > 0, grip)
        with_, without = outs[True].object_masks[k] > 0, outs[False].object_masks[k] > 0
        assert not (with_ & grip).any()
        np.testing.assert_array_equal(without & ~grip, with_)  # the same off the fingers
        behind += int((without & grip).sum())
    assert behind > 0  # the sphere behind the fingers is fused as object


def test_the_fingers_pixels_carve_at_least_the_measured_free_space() -> None:
    """With gripper exclusion, a rendered frame's gripper pixels (the grown masks) carry at least the
    measured depth (the fusion carves the free space in front of them) where the field keeps a fog
    in front of them, and the field's depth where it renders farther (through the fingers); the
    measured free space stops at the gripper from kinematics and is nothing where the depth has no
    return (the object may be in front of the gripper there)."""
    from recon.backends.neural import NeuralBackend, NeuralConfig
    from recon.backends.neural_fusion import free_depth

    scene = sphere_scene(n_views=6, size=64, f=150.0)
    f = GridField(np.full(3, -0.08), np.full(3, 0.08), (65, 65, 65), unit_m=0.0025)
    inside = f.grid_points().norm(dim=-1) < 0.04
    # a dense fog everywhere else: every ray renders opaque within a few mm of entering the box
    fog = inverse_softplus(3.0)
    f.density_raw.data = torch.where(inside, inverse_softplus(50.0), fog)[None, None].float()
    idx = list(range(6))
    lo, hi = f.lo.numpy().astype(float), f.hi.numpy().astype(float)
    pools = NeuralBackend(NeuralConfig(gripper_dilate_px=2))._pools(scene, idx, lo, hi)
    out = rendered_frames(f, scene, idx, pools, step_m=0.0005, max_frames=3, stride=2)
    for k, i in enumerate([0, 2, 5]):
        raw = (scene.gripper_masks[i] > 0)[::2, ::2]
        grown = out.gripper_masks[k] > 0
        assert raw.any() and (grown & ~raw).any()
        # the fingers' depth (the scene's kinematic depth is the same surface), and in the grown
        # ring the sphere's or the background's: not where the fog in front renders opaque
        measured = scene.depth_m[i][::2, ::2]
        np.testing.assert_allclose(out.depth_m[k][grown], measured[grown], atol=1e-6)
        off = ~grown & (out.object_masks[k] > 0)
        # elsewhere the field's depth: the fog in front of the sphere renders opaque first
        assert (out.depth_m[k][off] < measured[off] - 0.005).mean() > 0.5
    # without depth supervision only the gripper mask itself: the grown ring keeps the field's depth
    nd_pools = NeuralBackend(NeuralConfig(gripper_dilate_px=2, depth_weight=0.0))._pools(scene, idx, lo, hi)
    no_ring = rendered_frames(f, scene, idx, nd_pools, step_m=0.0005, max_frames=3, stride=2)
    for k, i in enumerate([0, 2, 5]):
        raw = (scene.gripper_masks[i] > 0)[::2, ::2]
        ring = (out.gripper_masks[k] > 0) & ~raw
        measured = scene.depth_m[i][::2, ::2]
        np.testing.assert_allclose(no_ring.depth_m[k][raw], measured[raw], atol=1e-6)
        assert (no_ring.depth_m[k][ring] < measured[ring] - 0.005).mean() > 0.5  # the fog's depth
    # a field that is the sphere and nothing else renders through the fingers: its depth stays there
    f.density_raw.data = torch.where(inside, inverse_softplus(50.0), -10.0)[None, None].float()
    clear = rendered_frames(f, scene, idx, pools, step_m=0.0005, max_frames=3, stride=2)
    for k, i in enumerate([0, 2, 5]):
        grown = clear.gripper_masks[k] > 0
        measured = scene.depth_m[i][::2, ::2]
        assert (clear.depth_m[k][grown] >= measured[grown] - 1e-6).all()
        assert (clear.depth_m[k][grown] > measured[grown] + 0.005).mean() > 0.5
    # a return beyond the gripper (a wrong depth) is cut at the gripper; no return: nothing
    raw = scene.gripper_masks[0] > 0
    g = scene.gripper_depths[0]()
    rows = np.flatnonzero(raw.any(1))
    far, none = raw.copy(), raw.copy()
    far[rows[len(rows) // 2] :] = False
    none[: rows[len(rows) // 2]] = False
    scene.depth_m[0] = np.where(far, g + 0.05, np.where(none, 0.0, scene.depth_m[0])).astype(np.float32)
    free = free_depth(scene, 0)
    np.testing.assert_allclose(free[far], g[far], atol=1e-6)
    assert (free[none] == 0).all()
    np.testing.assert_allclose(free[~raw], scene.depth_m[0][~raw], atol=1e-6)
    scene.gripper_depths = []  # without kinematics: the measured depth as it is
    free = free_depth(scene, 0)
    np.testing.assert_allclose(free[far], g[far] + 0.05, atol=1e-6)
    assert (free[none] == 0).all()


def test_a_field_that_renders_nothing_is_refused_by_name() -> None:
    from recon.backends.neural import NeuralBackend, NeuralConfig

    scene = sphere_scene(n_views=3, size=32, f=75.0)
    # a faint fog (0.01 per voxel: 13 % opacity along the box diagonal, the longest ray)
    f = GridField(np.full(3, -0.06), np.full(3, 0.06), (9, 9, 9), unit_m=0.015, init_density=0.01)
    pools = NeuralBackend(NeuralConfig())._pools(
        scene, [0, 1, 2], f.lo.numpy().astype(float), f.hi.numpy().astype(float)
    )
    with pytest.raises(InvalidInputError, match=r"renders no pixel at least 0\.5 opaque in 3 frames"):
        rendered_frames(f, scene, [0, 1, 2], pools, step_m=0.005)


def test_surface_settings_are_checked() -> None:
    from recon.backends.neural import NeuralConfig

    with pytest.raises(InvalidInputError, match="unknown surface 'marching'"):
        NeuralConfig(surface="marching")
    with pytest.raises(InvalidInputError, match="surface_opacity"):
        NeuralConfig(surface_opacity=1.5)
    with pytest.raises(InvalidInputError, match="surface_stride"):
        NeuralConfig(surface_stride=0)


def test_tsdf_grid_bounds_and_the_box_unseen_space_closes_in() -> None:
    """``TSDFBackend.reconstruct(bounds=, closed_box=)``: the grid spans ``bounds``; unseen space
    (the sphere's inside) counts as inside only within ``closed_box``."""
    import trimesh

    from recon.backends import BackendResult
    from recon.backends.snap import SnapConfig
    from recon.backends.tsdf import TSDFBackend, TSDFConfig

    scene = sphere_scene(n_views=12)
    lo, hi = np.full(3, -0.06), np.full(3, 0.06)
    backend = TSDFBackend(TSDFConfig(snap=SnapConfig(enabled=False)))
    full = backend.reconstruct(scene, bounds=(lo, hi), closed_box=(lo, hi))
    np.testing.assert_allclose(full.info["grid_origin_O"], lo)
    top_open = backend.reconstruct(scene, bounds=(lo, hi), closed_box=(lo, np.array([0.06, 0.06, 0.0])))

    def volume(r: BackendResult) -> float:
        return float(abs(trimesh.Trimesh(r.vertices, r.faces).volume))

    sphere = 4 / 3 * np.pi * 0.04**3
    assert abs(volume(full) / sphere - 1) < 0.1, volume(full) / sphere
    # above z = 0 only the truncation band inside the observed surface stays inside: a shell
    assert volume(top_open) / sphere < 0.75, volume(top_open) / sphere

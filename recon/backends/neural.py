"""The ``neural`` backend: the thesis' object-centric recipe (section 5.2) on a voxel-grid field.

A density + colour grid (:mod:`recon.backends.neural_field`) is fitted to the frames by
volume rendering (:mod:`recon.backends.neural_render`), in the object frame O: every
camera is placed by ``X_OC = X_CO^-1`` from tracking, so the moving object is a static
scene. The recipe, each part a switch of :class:`NeuralConfig`:

1. Object pixels: only pixels of the object mask train the object's colour (always on).
2. ``alpha_transparent``: every other pixel whose ray crosses the object's box trains too,
   with ground-truth opacity 0. Each iteration draws ``C_bg ~ U(0, 1)^3`` and composites
   both the target ``I = a I_rgb + (1 - a) C_bg`` (eq. 5.4) and the prediction
   ``I_theta = a_theta I_theta_rgb + (1 - a_theta) C_bg`` (eq. 5.5); the field can only
   match a colour it cannot predict by being transparent, so free space is emptied.
   Off, only object pixels train (over the same random background, so the comparison
   isolates the background pixels).
3. ``exclude_gripper``: gripper-mask pixels (grown by ``gripper_dilate_px``) leave the
   loss and the surface extraction; they take precedence over the object mask. Off, with 2.,
   they train as transparent and cut holes where the fingers hide the object. With ``gripper_free_space``
   (opt-in) only the part of a gripper pixel's ray behind the gripper's surface (rendered from
   kinematics) leaves it: the part in front trains as transparent, as 2. trains background.
4. ``depth_weight`` > 0: an L1 loss between the rendered and the measured depth on
   object pixels.

The field is a free density grid (``sdf_beta`` 0, the default), or with ``sdf_beta`` > 0 a signed
distance grid with VolSDF's Laplace density, which holds a surface from the first step (the
density grid stays a fog spread over the object's depth without depth supervision). Training: Adam on the
grids, coarse to fine, the eikonal term on the distance (density mode: total variation on the
density; neither across the gripper's emptied volume), rays sampled inside the object's box (from the masked depth points in O) and only in
cells the occupancy grid keeps. The surface is the ``s = 0`` surface (density mode: the
``mesh_level`` iso-surface of the density; marching cubes, padded with empty space, so it is closed), with the gripper's own
volume emptied, space no camera ray sees counted as inside (as the TSDF path does) and
enclosed cavities filled. Or (``surface = "rendered_depth"``) the field's rendered depth at the
training frames, fused by the TSDF backend (:mod:`~recon.backends.neural_fusion`): the surface
the cameras see of the field, without the walls it holds inside the object. Runs on CUDA when
available, with no change.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from recon.backends import BackendResult, FusionInput, Progress
from recon.backends.neural_visibility import object_box, observed_vertices, unseen_voxels
from robot.errors import InvalidInputError
from robot.transforms import invert, transform_points

F64 = NDArray[np.float64]


@dataclass
class NeuralConfig:
    """Settings of :class:`NeuralBackend` (defaults: the full recipe, variant (iv))."""

    resolution: int = 112
    """Final grid points along the box's longest side (cubic voxels)."""
    coarse_resolution: int = 56
    """Grid points along the longest side for the first ``upsample_at`` of the iterations."""
    upsample_at: float = 0.3
    """Fraction of the iterations after which the grid is refined to ``resolution``."""
    iterations: int = 2500
    """Adam steps."""
    rays_per_batch: int = 4096
    """Rays per step."""
    object_ray_fraction: float = 0.5
    """With ``alpha_transparent``: share of a batch drawn from object pixels (the rest from
    the other pixels whose rays cross the box)."""
    step_ratio: float = 0.6
    """Ray-marching step as a fraction of the current grid spacing."""
    lr_density: float = 0.5
    """Adam learning rate of the raw density grid."""
    lr_colour: float = 0.2
    """Adam learning rate of the raw colour grid."""
    lr_final_factor: float = 0.1
    """Learning rates decay exponentially to this factor at the last iteration."""
    tv_density: float = 0.01
    """Weight of the colour's total variation (times ``tv_colour_ratio``) and, in density mode, of the
    density's (on the raw density). In density mode without depth supervision 0.01 held the field
    to a soft fog (99.9 % of the grid below 1.1 per voxel on the cracker box's (iii)), so
    ``bench.neural_ablation`` runs all variants at 0.001 (docs/neural.md)."""
    tv_colour_ratio: float = 0.1
    """Colour TV weight relative to the density's."""
    distortion_weight: float = 0.002
    """Weight of the distortion loss (Mip-NeRF 360) on every ray: it concentrates each ray's
    weight at one point, so the field forms a surface instead of a diffuse fog (without depth
    supervision the fog stays below any fixed mesh level). 0: off."""
    tv_points: int = 65536
    """Grid points the TV and eikonal terms are evaluated at per iteration: a box of about this many,
    at a random place (:meth:`~recon.backends.neural_field.GridField.regularisers`; 0: the whole grid)."""
    init_density: float = 0.03
    """Density mode (``sdf_beta`` 0): starting density per (final) voxel, a uniform fog (3 %
    opacity per voxel). It is the prior of space no ray trains: the inside of the object and,
    without alpha-transparent training, the free space only background pixels see. At 0.01 the
    inside read as mostly transparent (40 % opaque through the box at 160 grid points), so (ii)/(iii) of the ablation rendered walls deep inside and
    holes (cracker box (ii) Chamfer 3.86 mm, floaters 0.262, holes 0.175); at 0.1 1200 steps did not
    carve the free space (fog opacity 0.18 on held-out frames, floaters 0.41); at 0.03 1.88 mm,
    0.095, 0.029, with the full recipe unchanged (0.82 mm against 0.80; session 10, docs/neural.md)."""
    sdf_beta: float = 0.0
    """SDF mode (VolSDF's density on the grid, :mod:`~recon.backends.neural_field`): the Laplace
    scale in final voxels over which the density steps from 0 to ``1 / sdf_beta``; 0 (the default):
    density mode (a free density grid, which without depth stays a fog spread over the object's
    depth). SDF mode gives (i)-(iii) of the ablation a real surface (cracker box Chamfer 5.4 -> 4.3
    mm) but (iv), the variant with depth that a user runs, got worse (0.89 -> 1.01 mm; soup can 0.74
    -> 0.93), so it is opt-in (session 6)."""
    lr_sdf: float = 0.2
    """SDF mode: Adam learning rate of the signed distance (final voxels per step)."""
    eikonal_weight: float = 0.01
    """SDF mode: weight of the eikonal term (in place of the density's total variation)."""
    alpha_transparent: bool = True
    """Train non-object pixels as transparent against a random background (eq. 5.4, 5.5)."""
    exclude_gripper: bool = True
    """Leave gripper-mask pixels out of the loss (gripper masks take precedence), and out of the
    surface extraction: the rendered frames' fusion skips them and their unseen-space rays end at
    the measured depth. Off, no gripper mask is used after training either (a scan without gripper
    masks, or variants (i)-(ii) of the ablation): what the field renders through the fingers is
    fused as it renders elsewhere, so a surface that transparent gripper rays cut shows as a hole."""
    gripper_dilate_px: int = 3
    """With ``exclude_gripper``: grow the gripper masks by this many pixels first."""
    gripper_free_space: bool = False
    """With ``exclude_gripper``: a pixel of the (ungrown) gripper mask trains as transparent along
    its ray up to ``gripper_free_margin_m`` before the gripper's surface rendered from kinematics
    (``FusionInput.gripper_depths``), and leaves the loss only behind it: the camera sees the
    gripper there, so no object is in front of it. Off (the default, or without the rendered
    depths): the whole ray leaves the loss, as the thesis excludes gripper pixels, and the free
    space only gripper rays cross keeps the starting fog (``init_density``). Opt-in: on the
    ablation's (iii) it did not remove holes (session 11, docs/neural.md: soup can 0.131 -> 0.127,
    bowl 0.117 -> 0.139 on the scripted scans; 0.010 either way on the scan loop's)."""
    gripper_free_margin_m: float = 0.005
    """The free stretch of a gripper pixel's ray ends this far (m, camera z) before the rendered
    gripper surface (more than the segmenter's ``gripper_depth_tol_m``: an object pixel up to that
    close in front of the gripper is labelled gripper)."""
    depth_weight: float = 0.02
    """Weight of the depth L1 loss (measured in final voxels); 0 turns depth supervision off."""
    max_frames: int = 60
    """Train on at most this many frames, evenly spaced."""
    margin_fraction: float = 0.05
    """Box margin around the observed points, as a fraction of their longest side."""
    margin_m: float = 0.006
    """Smallest box margin (m)."""
    prune_density: float = 0.002
    """Cells whose density (per voxel) stays below this within one cell are skipped when sampling."""
    prune_every: int = 100
    """Recompute the occupancy grid every this many iterations."""
    prune_after: int = 200
    """First iteration that uses the occupancy grid."""
    mesh_level: float = 0.5
    """Density mode: density per voxel of the extracted iso-surface (0.5: a voxel-long sample is 39%
    opaque); SDF mode extracts ``s = 0`` (density ``0.5 / sdf_beta``). In density mode the trained density rises over ~2 voxels at the surface; on the synthetic sphere the 1.0
    level sat 0.76 mm (0.46 voxel) inside the truth, 0.5 at 0.10 mm."""
    carve_gripper_volume: bool = True
    """Keep the gripper's own volume (known from kinematics) empty while training and when
    extracting the surface."""
    surface: str = "rendered_depth"
    """How the surface is taken from the trained field: ``rendered_depth`` (the default), the
    field's depth rendered at the training frames and fused by the TSDF backend
    (:mod:`~recon.backends.neural_fusion`, nerfstudio's ``ns-export tsdf``), which meshes what the
    cameras see of the field and not the walls it holds inside the object, unseen space inside
    within the ``unseen_margin_m`` box; or ``density``, the ``mesh_level`` iso-surface of the density
    grid (with the gripper volume, unseen space and cavities handled as below). The full recipe's
    Chamfer at 1200 steps (session 9): cracker box 0.80 mm against 1.10, soup can 0.79 against
    0.83, bowl 1.41 against 1.58 (docs/neural.md)."""
    surface_opacity: float = 0.5
    """With ``surface`` ``rendered_depth``: a pixel the field renders at least this opaque is
    surface, at the depth where its accumulated opacity reaches this value."""
    surface_frames: int = 30
    """With ``surface`` ``rendered_depth``: frames rendered and fused (evenly spaced over the
    training frames; on the cracker box 30 and 60 gave the same surface, Chamfer 0.717 / 0.723 mm)."""
    surface_stride: int = 2
    """With ``surface`` ``rendered_depth``: render every this many pixels along both axes (2: a
    quarter of the rays; the TSDF voxel is larger than two pixels at the scan's distance)."""
    fill_cavities: bool = True
    """Fill enclosed empty cavities of the occupancy before extracting the surface."""
    fill_unseen: bool = True
    """Count space no camera ray sees (:func:`~recon.backends.neural_visibility.unseen_voxels`) as
    inside, as the TSDF path does: it closes the face the object stood on and the patches under
    the fingers, which nothing trains."""
    unseen_margin_m: float = 0.0015
    """Unseen space is filled only within this margin of the observed points' box (0.05-99.95
    percentiles), as the TSDF grid's faces close what was never seen beyond them."""
    seen_transmittance: float = 0.5
    """A voxel counts as seen when some ray reaches it with this transmittance."""
    visibility_rays: int = 1_000_000
    """Rays rendered after training to find the seen voxels (evenly drawn)."""
    max_train_s: float = 0.0
    """Stop training after this many wall-clock seconds (the iterations done so far are kept);
    0: no cap, ``iterations`` alone sets the budget, so results do not depend on the load."""
    device: str = "auto"
    """``auto`` (CUDA when available, else CPU), ``cpu`` or ``cuda``."""
    threads: int = 1
    """torch CPU threads (0 leaves torch's setting). On a loaded 2-core machine one thread
    measured 4x faster than two (OpenMP threads spin waiting for each other)."""
    seed: int = 0
    """Seed of the ray sampling and backgrounds."""

    def __post_init__(self) -> None:
        if self.surface not in SURFACES:
            raise InvalidInputError(f"neural: unknown surface {self.surface!r}; known: {', '.join(SURFACES)}")
        if self.surface_frames < 1 or self.surface_stride < 1:
            raise InvalidInputError(
                f"neural: surface_frames and surface_stride must be >= 1, got "
                f"{self.surface_frames} and {self.surface_stride}"
            )
        if not 0.0 < self.surface_opacity < 1.0:
            raise InvalidInputError(f"neural: surface_opacity must be in (0, 1), got {self.surface_opacity}")


SURFACES = ("density", "rendered_depth")
"""The ways :class:`NeuralBackend` takes the surface from the trained field (``NeuralConfig.surface``)."""


def neural_config(values: Mapping[str, Any]) -> NeuralConfig:
    """A :class:`NeuralConfig` from a job's or the CLI's ``{field: value}`` (the rest default);
    an unknown field is an :class:`InvalidInputError` naming it and the known ones."""
    known = {f.name for f in fields(NeuralConfig)}
    bad = sorted(set(values) - known)
    if bad:
        raise InvalidInputError(
            f"neural: unknown setting(s) {', '.join(bad)}; known: {', '.join(sorted(known))}"
        )
    return NeuralConfig(**dict(values))


def parse_settings(items: Sequence[str]) -> dict[str, Any]:
    """``["iterations=800", "alpha_transparent=false"]`` -> ``{"iterations": 800, ...}`` (each VALUE
    read as JSON, else kept as a string), for :func:`neural_config`; an item without ``=`` or
    without a name is an :class:`InvalidInputError` naming it."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InvalidInputError(f"neural: expected FIELD=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def training_frames(n: int, max_frames: int) -> list[int]:
    """The frames the backend trains on: at most ``max_frames`` of ``n``, evenly spaced (the rest
    are held out, e.g. for :mod:`bench.neural_ablation`'s rendered-opacity floater measure)."""
    return sorted(set(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int).tolist()))


class NeuralBackend:
    """The ``neural`` backend (see the module docstring)."""

    def __init__(
        self,
        config: NeuralConfig,
        start: Callable[[F64], NDArray[np.bool_]] | None = None,
        start_density: tuple[float, float] = (3.0, 0.001),
    ) -> None:
        """``start`` (a diagnostic, off by default): the field starts as this shape instead of the
        uniform fog, density ``start_density[0]`` per voxel at the grid points ``start`` says are
        inside (points (N, 3) in O, m) and ``start_density[1]`` elsewhere (density mode only), so a
        benchmark can ask what the loss does from a known shape, e.g. the true one
        (``bench.neural_ablation --start reference``)."""
        if start is not None and config.sdf_beta > 0:
            raise InvalidInputError("neural: a start shape needs density mode (sdf_beta 0)")
        if start is not None and not all(d > 0 for d in start_density):
            raise InvalidInputError(f"neural: start densities must be > 0, got {start_density}")
        self.config = config
        self.start = start
        self.start_density = start_density
        self.field: Any = None
        """The trained :class:`~recon.backends.neural_field.GridField` after :meth:`reconstruct`."""
        self._trained: tuple[list[int], dict[str, Any], tuple[Any, ...]] | None = None
        """After :meth:`reconstruct`: the frames used, the pixel pools and the cameras (for :meth:`surface`)."""

    def _pools(self, inputs: FusionInput, idx: list[int], lo: F64, hi: F64) -> dict[str, Any]:
        """Per used frame: which pixels train as object / as transparent, and which rays cross the box
        (flat indices); the object masks, the grown gripper masks and the pixels whose measured free
        space the surface extraction uses (``measured_free``: the grown masks with depth supervision,
        the gripper masks themselves without; both empty without ``exclude_gripper``)."""
        c = self.config
        H, W = inputs.depth_m[0].shape
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        obj_idx, bg_idx, bg_tmax, vis_idx, alpha, gripd, freed = [], [], [], [], [], [], []
        free_space = c.exclude_gripper and c.gripper_free_space and bool(inputs.gripper_depths)
        for k, i in enumerate(idx):
            grip = inputs.gripper_masks[i] > 0
            obj = (inputs.object_masks[i] > 0) & ~grip  # gripper masks take precedence
            grown = (
                ndimage.binary_dilation(grip, iterations=c.gripper_dilate_px) if c.gripper_dilate_px else grip
            )
            excl = grown if c.exclude_gripper else np.zeros_like(grip)
            pc = transform_points(inputs.X_CO[i], corners)
            rect = np.zeros_like(grip)
            if (pc[:, 2] > 1e-3).all():
                u = pc[:, 0] / pc[:, 2] * inputs.K[0, 0] + inputs.K[0, 2]
                v = pc[:, 1] / pc[:, 2] * inputs.K[1, 1] + inputs.K[1, 2]
                u0, u1 = int(np.clip(np.floor(u.min()), 0, W)), int(np.clip(np.ceil(u.max()) + 1, 0, W))
                v0, v1 = int(np.clip(np.floor(v.min()), 0, H)), int(np.clip(np.ceil(v.max()) + 1, 0, H))
                rect[v0:v1, u0:u1] = True
            else:
                rect[:] = True
            base = k * H * W
            obj_idx.append(base + np.flatnonzero(obj & ~excl))
            if c.alpha_transparent:
                bg = np.flatnonzero(rect & ~obj & ~excl)
                bg_idx.append(base + bg)
                bg_tmax.append(np.full(len(bg), np.inf, np.float32))
                if free_space:
                    g = np.asarray(inputs.gripper_depths[i](), np.float32)
                    free = np.flatnonzero(rect & grip & (g > c.gripper_free_margin_m))
                    bg_idx.append(base + free)
                    bg_tmax.append(g.reshape(-1)[free] - np.float32(c.gripper_free_margin_m))
            vis_idx.append(base + np.flatnonzero(rect))
            alpha.append(obj)
            gripd.append(excl)
            # whose measured free space counts after training: with depth supervision the grown
            # masks', without it the gripper masks' own (the ring is mostly the object, its depth
            # the object's)
            freed.append(excl if c.depth_weight > 0 else grip & excl)
        return {
            "vis": np.concatenate(vis_idx),
            "gripper": np.stack(gripd),
            "measured_free": np.stack(freed),
            "obj": np.concatenate(obj_idx),
            "bg": np.concatenate(bg_idx) if bg_idx else np.zeros(0, np.int64),
            "bg_tmax": np.concatenate(bg_tmax) if bg_tmax else np.zeros(0, np.float32),
            "gripper_free": int(sum(np.isfinite(t).sum() for t in bg_tmax)),
            "alpha": np.stack(alpha),
        }

    def _start_field(self, field: Any) -> None:
        """Set the starting density grid from :attr:`start` (see :meth:`__init__`)."""
        import torch

        from recon.backends.neural_field import inverse_softplus

        assert self.start is not None
        pts = field.grid_points().reshape(-1, 3).cpu().numpy().astype(np.float64)
        inside = np.asarray(self.start(pts), bool)
        if inside.shape != (len(pts),):
            raise InvalidInputError(
                f"neural: the start shape answered {inside.shape} for {len(pts)} points; one bool per point expected"
            )
        inside = inside.reshape(field.shape)
        d_in, d_out = (inverse_softplus(d) for d in self.start_density)
        raw = np.where(inside, d_in, d_out).astype(np.float32)
        field.density_raw.data.copy_(torch.as_tensor(raw, device=field.density_raw.device)[None, None])

    def reconstruct(self, inputs: FusionInput, progress: Progress | None = None) -> BackendResult:
        """Train the field on the frames and extract its surface in O (see the module docstring)."""
        import torch

        from recon.backends.neural_field import GridField, grid_shape
        from recon.backends.neural_render import pixel_rays, render

        c = self.config
        report = progress or (lambda f, s: None)
        t0 = time.perf_counter()
        n = len(inputs.depth_m)
        if n == 0:
            raise InvalidInputError("neural: no frames")
        device = c.device if c.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
        if c.threads > 0:
            torch.set_num_threads(c.threads)
        gen = torch.Generator(device=device).manual_seed(c.seed)
        idx = training_frames(n, c.max_frames)
        lo, hi = object_box(inputs, idx, c.margin_m, c.margin_fraction)
        fine = grid_shape(hi - lo, c.resolution)
        vox = float((hi - lo).max()) / (c.resolution - 1)
        hi = lo + (np.array(fine) - 1) * vox
        coarse = grid_shape(hi - lo, c.coarse_resolution) if c.coarse_resolution < c.resolution else fine
        pools = self._pools(inputs, idx, lo, hi)
        if len(pools["obj"]) == 0:
            raise InvalidInputError("neural: no object pixels left to train on")
        H, W = inputs.depth_m[0].shape
        dev = torch.device(device)
        rgb = torch.as_tensor(np.stack([inputs.rgb[i] for i in idx]), device=dev).reshape(-1, 3)
        depth = torch.as_tensor(np.stack([inputs.depth_m[i] for i in idx]), device=dev).reshape(-1)
        alpha = torch.as_tensor(pools["alpha"], device=dev).reshape(-1)
        obj_pool = torch.as_tensor(pools["obj"], device=dev)
        bg_pool = torch.as_tensor(pools["bg"], device=dev)
        bg_tmax = torch.as_tensor(pools["bg_tmax"], device=dev)
        grip_free = pools["gripper_free"] > 0
        K = torch.as_tensor(inputs.K, dtype=torch.float32, device=dev)
        X_OC = torch.as_tensor(
            np.stack([invert(inputs.X_CO[i]) for i in idx]), dtype=torch.float32, device=dev
        )
        sdf = c.sdf_beta > 0
        field = GridField(
            lo,
            hi,
            coarse,
            unit_m=vox,
            init_density=c.init_density,
            device=dev,
            sdf_beta=c.sdf_beta if sdf else None,
        )
        if self.start is not None:
            self._start_field(field)
        lr_geom = c.lr_sdf if sdf else c.lr_density
        upsample_it = int(c.upsample_at * c.iterations) if coarse != fine else -1

        def make_opt() -> Any:
            return torch.optim.Adam(
                [
                    {"params": [field.density_raw], "lr": lr_geom},
                    {"params": [field.colour_raw], "lr": c.lr_colour},
                ],
                betas=(0.9, 0.99),
            )

        def gripper_mask() -> Any:
            """Grid points inside the gripper's own volume (known empty), or None."""
            if not (c.carve_gripper_volume and inputs.gripper_volumes_O):
                return None
            pts = field.grid_points().reshape(-1, 3).cpu().numpy().astype(np.float64)
            m = np.zeros(len(pts), bool)
            for i in idx[:: max(len(idx) // 8, 1)]:
                m |= inputs.gripper_volumes_O[i](pts)
            return torch.as_tensor(m.reshape(field.shape), device=dev)

        opt = make_opt()
        gmask = gripper_mask()
        B = c.rays_per_batch
        n_obj = int(B * c.object_ray_fraction) if len(bg_pool) else B
        occ = None
        t_train, cpu_train = time.perf_counter(), time.process_time()
        losses: list[float] = []
        samples = 0
        it = 0
        for it in range(c.iterations):
            if it == upsample_it:
                field.upsample(fine)
                opt = make_opt()
                gmask = gripper_mask()
                occ = None
            if it >= c.prune_after and (occ is None or it % c.prune_every == 0):
                occ = field.occupancy(c.prune_density)
            decay = c.lr_final_factor ** (it / max(c.iterations - 1, 1))
            for g, base in zip(opt.param_groups, (lr_geom, c.lr_colour), strict=True):
                g["lr"] = base * decay
            pick = obj_pool[torch.randint(len(obj_pool), (n_obj,), device=dev, generator=gen)]
            t_max = None
            if n_obj < B:
                bg_pick = torch.randint(len(bg_pool), (B - n_obj,), device=dev, generator=gen)
                pick = torch.cat([pick, bg_pool[bg_pick]])
                if grip_free:  # gripper pixels' rays end before the gripper
                    t_max = torch.cat([torch.full((n_obj,), torch.inf, device=dev), bg_tmax[bg_pick]])
            f, pix = pick // (H * W), pick % (H * W)
            rays = pixel_rays(K, X_OC, f, pix % W, pix // W)
            r = render(field, rays, c.step_ratio * field.spacing, occ, generator=gen, t_max=t_max)
            samples += r.samples
            a = alpha[pick].float()[:, None]
            bg = torch.rand(3, device=dev, generator=gen)
            target = a * (rgb[pick].float() / 255.0) + (1 - a) * bg  # eq. 5.4
            pred = r.rgb + (1 - r.opacity)[:, None] * bg  # eq. 5.5
            loss = ((pred - target) ** 2).mean()
            if c.depth_weight > 0:
                d = depth[pick]
                m = (a[:, 0] > 0) & (d > 0)
                if m.any():
                    d_pred = r.depth + (1 - r.opacity) * r.t_far
                    loss = loss + c.depth_weight * ((d_pred - d)[m].abs() / vox).mean()
            if c.distortion_weight > 0 and r.distortion is not None:
                loss = loss + c.distortion_weight * r.distortion.mean()
            w_geom = c.eikonal_weight if sdf else c.tv_density
            if w_geom > 0 or c.tv_density > 0:
                reg_geom, reg_col = field.regularisers(c.tv_points, gen)
                loss = loss + w_geom * reg_geom + c.tv_density * c.tv_colour_ratio * reg_col
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if gmask is not None:
                field.carve(gmask)
            losses.append(float(loss.detach()))
            if it % 50 == 0:
                report(0.9 * it / c.iterations, f"iteration {it}/{c.iterations}, loss {losses[-1]:.4f}")
            if c.max_train_s > 0 and time.perf_counter() - t_train > c.max_train_s:
                break
        if field.shape != fine:
            field.upsample(fine)
        train_s, train_cpu_s = time.perf_counter() - t_train, time.process_time() - cpu_train
        self.field = field
        report(0.92, "extracting the surface")
        self._trained = (idx, pools, (K, X_OC, H, W, depth))
        surf = self.surface(inputs)
        info = {
            "voxel_size_m": vox,
            "grid_shape": list(fine),
            "grid_origin_O": lo.tolist(),
            "frames_used": len(idx),
            "iterations": it + 1,
            "train_s": train_s,
            "train_cpu_s": train_cpu_s,
            "samples_per_ray": samples / max(B * (it + 1), 1),
            "final_loss": float(np.mean(losses[-50:])) if losses else None,
            "device": device,
            "object_pixels": len(pools["obj"]),
            "background_pixels": len(pools["bg"]) - pools["gripper_free"],
            "gripper_free_pixels": pools["gripper_free"],
            "recipe": {
                "alpha_transparent": c.alpha_transparent,
                "exclude_gripper": c.exclude_gripper,
                "gripper_free_space": grip_free,
                "depth_weight": c.depth_weight,
            },
            "surface": c.surface,
            **surf.info,
            "wall_s": time.perf_counter() - t0,
        }
        return BackendResult(surf.vertices, surf.faces, surf.vertex_observed, surf.vertex_colors, info)

    def surface(self, inputs: FusionInput, how: str | None = None) -> BackendResult:
        """The surface in O of the field :meth:`reconstruct` trained on ``inputs`` (the same
        inputs), taken as ``how`` says (one of :data:`SURFACES`; default ``config.surface``);
        ``info`` holds what the extraction counted. Lets a caller compare both ways on one field."""
        how = how or self.config.surface
        if how not in SURFACES:
            raise InvalidInputError(f"neural: unknown surface {how!r}; known: {', '.join(SURFACES)}")
        if self.field is None or self._trained is None:
            raise InvalidInputError("neural: no trained field (call reconstruct first)")
        idx, pools, cams = self._trained
        if how == "rendered_depth":
            out = self._fused_surface(self.field, inputs, idx, pools)
        else:
            out = self._surface(self.field, inputs, idx, pools, cams)
        verts, faces, observed, colours, info = out
        return BackendResult(verts, faces, observed, colours, info)

    def _fused_surface(
        self, field: Any, inputs: FusionInput, idx: list[int], pools: dict[str, Any]
    ) -> tuple[F64, NDArray[np.int64], NDArray[np.bool_], NDArray[np.uint8] | None, dict[str, Any]]:
        """``surface = "rendered_depth"``: the TSDF backend's surface of the rendered frames."""
        from recon.backends.neural_fusion import fused_surface, rendered_frames

        c = self.config
        t0 = time.perf_counter()
        step = c.step_ratio * field.spacing
        frames = rendered_frames(
            field,
            inputs,
            idx,
            pools,
            step,
            c.surface_opacity,
            c.surface_frames,
            c.surface_stride,
        )
        closed = object_box(inputs, idx, c.unseen_margin_m, 0.0, pct=0.05) if c.fill_unseen else None
        res = fused_surface(field, frames, closed)
        colours = _vertex_colours(field, res.vertices)
        observed = observed_vertices(res.vertices, inputs, idx)
        opaque_px = int(sum(int((m > 0).sum()) for m in frames.object_masks))
        info = {
            "surface_fusion": {
                k: res.info[k] for k in ("voxel_size_m", "grid_shape", "seen_voxels", "wall_s")
            },
            "rendered_object_pixels": opaque_px,
            "surface_s": time.perf_counter() - t0,
        }
        return res.vertices, res.faces, observed, colours, info

    def _surface(
        self, field: Any, inputs: FusionInput, idx: list[int], pools: dict[str, Any], cams: tuple[Any, ...]
    ) -> tuple[F64, NDArray[np.int64], NDArray[np.bool_], NDArray[np.uint8] | None, dict[str, Any]]:
        import torch
        from skimage.measure import marching_cubes

        c = self.config
        with torch.no_grad():
            dens = field.density().cpu().numpy().astype(np.float32)
            pts = field.grid_points().reshape(-1, 3).cpu().numpy().astype(np.float64)
        shape = dens.shape
        vox = field.unit_m
        level = 0.5 / c.sdf_beta if c.sdf_beta > 0 else c.mesh_level  # SDF mode: the s = 0 surface
        lo = field.lo.cpu().numpy().astype(np.float64)
        carved = 0
        if c.carve_gripper_volume and inputs.gripper_volumes_O:
            grip = np.zeros(len(pts), bool)
            for i in idx[:: max(len(idx) // 8, 1)]:
                grip |= inputs.gripper_volumes_O[i](pts)
            carved = int(grip.sum())
            dens.reshape(-1)[grip] = 0.0
        unseen = 0
        if c.fill_unseen:
            hidden = unseen_voxels(field, pools, cams, c)
            if c.carve_gripper_volume and inputs.gripper_volumes_O:
                hidden &= ~grip.reshape(shape)
            t_lo, t_hi = object_box(inputs, idx, c.unseen_margin_m, 0.0, pct=0.05)
            hidden &= ((pts >= t_lo) & (pts <= t_hi)).all(1).reshape(shape)
            unseen = int((hidden & (dens <= level)).sum())
            dens[hidden] = np.maximum(dens[hidden], 2.0 * level)
        occ = dens > level
        filled = 0
        if c.fill_cavities:
            full = ndimage.binary_fill_holes(occ)
            filled = int((full & ~occ).sum())
            dens[full & ~occ] = 2.0 * level
        vol = np.pad(dens, 1, constant_values=0.0)
        if vol.max() <= level:
            raise InvalidInputError("neural: the trained field holds no surface (check masks and poses)")
        verts, faces, _, _ = marching_cubes(vol, level=level, spacing=(vox, vox, vox), allow_degenerate=True)
        verts = np.asarray(verts, np.float64) - vox + lo
        colours = _vertex_colours(field, verts)
        observed = observed_vertices(verts, inputs, idx)
        return (
            verts,
            np.asarray(faces, np.int64),
            observed,
            colours,
            {
                "occupied_voxels": int(occ.sum()),
                "gripper_voxels_emptied": carved,
                "cavity_voxels_filled": filled,
                "unseen_voxels_filled": unseen,
            },
        )


def _vertex_colours(field: Any, verts: F64) -> NDArray[np.uint8]:
    """The field's colour at surface vertices (V, 3) in O, as uint8 RGB."""
    import torch

    with torch.no_grad():
        p = torch.as_tensor(verts, dtype=torch.float32, device=field.lo.device)
        col = field.query_colour(p)
    return np.asarray((col.clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8))

"""Ablation of the thesis' object-centric recipe (5.2) on the ``neural`` backend.

    python -m bench.neural_ablation [--objects DIR] [--quick] --json bench/results/neural_ablation.json

Each object (``--objects DIR``: one sub-folder per textured mesh in metres; default: the
generated demo objects) is captured once by the scripted scan (as :mod:`bench.recon`) and
reconstructed once with the default pipeline (``tsdf``), which also gives the masks and the
tracked poses. The same frames, masks and poses then train four ``neural`` variants:

- ``i_mask_only``: object-mask pixels only;
- ``ii_alpha``: + alpha-transparent training (every other pixel whose ray crosses the box
  trains as transparent against a random background, eq. 5.4, 5.5);
- ``iii_gripper``: + gripper-mask pixels left out of the loss;
- ``iv_depth``: + depth supervision (the full recipe, the backend's default).

Per variant and per way of taking the surface from the trained field (``--surface``, default
both, one row each: ``density``, the density grid's iso-surface; ``rendered_depth``, the depth
the field renders at the training frames fused by the TSDF backend, :mod:`recon.backends.neural_fusion`):
``floater_rate`` (share of the reconstructed surface, area-sampled, more than
5 mm from the reference), ``hole_rate`` (share of the reference surface more than 5 mm
from the reconstruction), both on the backend's raw surface (before the mesh stage keeps
the largest component, which would hide detached floaters) placed by the registration of
the finished mesh, and ``floater_out_rate``, the floaters outside the reference (density in free
space, not walls left inside the object, such as the tunnel (ii)'s transparent gripper rays cut);
``chamfer_mm`` of the finished (cleaned, closed) mesh as in
:mod:`bench.recon`; ``train_s``; and, a second floater measure that also sees what stays below
the mesh level (a fog), ``fog_opacity`` / ``fog_px_rate``: the opacity the field renders on
held-out frames where they see no object (:func:`rendered_fog`); a hole measure aimed at what (iii)
adds, ``gripper_hole_rate``: the hole rate over the reference surface some training frame sees
behind the gripper (:func:`gripper_views`), and ``gripper_only_share`` / ``gripper_only_hole_rate``
/ ``elsewhere_hole_rate``: how much of the reference only the gripper's rays reach, the one part
where (ii) and (iii) differ without a contest, and the holes there and elsewhere
(:func:`surface_rates`). Every rate also with the reference placed by the simulator's true poses
(``*_true_pose``, :func:`true_placement`), which no variant's surface moves. The TSDF row gives the
same scores for comparison.
``--masks truth`` trains the variants on the simulator's true masks instead of the pipeline's
(which leave a few % of each frame's object pixels out, and (ii)-(iv) train those as transparent).
``--png`` writes renders of the four trained fields side by side (two training views).
``--variants`` trains only the named ones (also :data:`EXTRA_VARIANTS`' ``iii_free_space``);
``--seeds N`` trains each variant with seeds 0..N-1 (the training's chance only, on the same scan:
the yardstick a difference between variants is read against) and adds their mean and standard
deviation per variant (:func:`seed_summary`), and a picture of the hole rates per seed
(``--png``/``neural_ablation_seeds.png``, :func:`bench.plots.plot_seed_holes`). ``--neural
FIELD=VALUE`` (repeatable) sets any :class:`NeuralConfig` field for every variant (the variants' own
switches win, and ``--seeds`` the seed). ``--init-density`` sets the fog every variant's grid starts
from (default: the backend's), the prior of the space no ray trains (docs/neural.md); ``--start
reference`` (a diagnostic, with ground truth) starts them from the reference's true shape instead
(:func:`reference_solid`, ``NeuralBackend(start=...)``): what the loss does from the right geometry,
apart from where training from the fog lands. ``--capture
loop`` scans with the scan loop (two display grasps and regrasps, :func:`bench.recon.capture_by_loop`) instead of the scripted single
grasp. Per variant also the held-out object pixels' rendered opacity, holes and PSNR
(:func:`rendered_object`), and the thesis' own picture of what (iii) fixes (its figure 5.1, (h)
against (i)) as a number: the opacity the field renders where the gripper hides the object in
training frames, and the share of those pixels rendered less than half opaque
(``hidden_opacity``, ``hidden_hole_px_rate``, :func:`rendered_hidden`); the raw surfaces are kept
under ``--work`` (``surfaces_LABEL/``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import trimesh
from PIL import Image, ImageDraw
from scipy import ndimage
from scipy.spatial import cKDTree

from bench.objects import object_sources
from bench.recon import _reference, capture_by_loop, capture_object
from bench.report import markdown_table, write_results
from recon.backends import FusionInput
from recon.backends.neural import (
    SURFACES,
    NeuralBackend,
    NeuralConfig,
    neural_config,
    parse_settings,
    training_frames,
)
from recon.dataset import ScanDataset, read_matrix
from recon.mesh import MeshConfig, build_mesh, load_mesh
from recon.metrics import MetricsConfig, evaluate
from recon.pipeline import ReconConfig, _read_masks, reconstruct
from recon.segmentation import gripper_depths, gripper_volume_O
from robot.errors import InvalidInputError
from robot.transforms import invert, transform_points

VARIANTS: dict[str, dict[str, Any]] = {
    "i_mask_only": {"alpha_transparent": False, "exclude_gripper": False, "depth_weight": 0.0},
    "ii_alpha": {"alpha_transparent": True, "exclude_gripper": False, "depth_weight": 0.0},
    "iii_gripper": {"alpha_transparent": True, "exclude_gripper": True, "depth_weight": 0.0},
    "iv_depth": {"alpha_transparent": True, "exclude_gripper": True},
}
"""Recipe switches per variant (the rest of :class:`NeuralConfig` is shared)."""

EXTRA_VARIANTS: dict[str, dict[str, Any]] = {
    "iii_free_space": {
        "alpha_transparent": True,
        "exclude_gripper": True,
        "gripper_free_space": True,
        "depth_weight": 0.0,
    },
}
"""Variants ``--variants`` can name beyond the four (not run by default): ``iii_free_space``, (iii)
with the gripper pixels' rays trained as transparent in front of the rendered gripper
(``NeuralConfig.gripper_free_space``)."""

CAPTURES = ("scripted", "loop")
"""How :func:`run_object` scans an object (``--capture``)."""


def fusion_input(ds: ScanDataset, run: Path, masks: str = "pipeline") -> FusionInput:
    """The backend input of a finished pipeline run: frames, its masks (``masks="truth"``: the
    simulator's true object and gripper masks from ``ground_truth/`` instead) and tracked poses."""
    n = len(ds)
    seg = run / "segmentation" if masks == "pipeline" else ds.root / "ground_truth"
    objs = _read_masks(seg / "masks", n, "object mask")
    grips = _read_masks(seg / "gripper_masks", n, "gripper mask")
    X_CO = [read_matrix(run / "tracking/ob_in_cam" / f"{i:06d}.txt", (4, 4)) for i in range(n)]
    X_CW = invert(ds.X_WC)
    vols = [
        gripper_volume_O(invert(X) @ X_CW @ r.X_WG_array, r.gripper_width_m)
        for X, r in zip(X_CO, ds.records, strict=True)
    ]
    depths = gripper_depths(
        ds.K, X_CW, [r.X_WG_array for r in ds.records], [r.gripper_width_m for r in ds.records], objs[0].shape
    )
    return FusionInput(
        ds.K,
        [ds.rgb(i) for i in range(n)],
        [ds.depth(i) for i in range(n)],
        objs,
        grips,
        X_CO,
        vols,
        gripper_depths=depths,
    )


def _pixels_of(
    inputs: FusionInput, f: int, points_O: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where frame ``f`` sees points (N, 3) in O: pixel columns, rows, camera z, and which of them
    are in front of the camera and inside the image (the others' pixels are meaningless)."""
    H, W = inputs.depth_m[f].shape
    K = inputs.K
    p = transform_points(inputs.X_CO[f], points_O)
    z = np.where(p[:, 2] > 1e-3, p[:, 2], 1.0)
    u = np.rint(p[:, 0] / z * K[0, 0] + K[0, 2]).astype(int)
    v = np.rint(p[:, 1] / z * K[1, 1] + K[1, 2]).astype(int)
    ok = (p[:, 2] > 1e-3) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    return u, v, p[:, 2], ok


def gripper_views(
    points_O: np.ndarray, inputs: FusionInput, frames: list[int], margin_m: float = 0.003
) -> tuple[np.ndarray, np.ndarray]:
    """How ``frames`` see points (N, 3) in O: ``hidden``, some frame sees the point behind the
    gripper (it projects into the gripper mask at a depth more than ``margin_m`` beyond the measured
    one: the finger in front; the points variant (ii) trains as transparent along the finger's
    rays), and ``seen``, some frame sees it as the object (in the object mask, off the gripper mask,
    within ``margin_m`` of the measured depth: the points an object pixel holds in every variant)."""
    hidden = np.zeros(len(points_O), bool)
    seen = np.zeros(len(points_O), bool)
    for i in frames:
        u, v, z, inside = _pixels_of(inputs, i, points_O)
        ok = np.flatnonzero(inside)
        d = inputs.depth_m[i][v[ok], u[ok]]
        grip = inputs.gripper_masks[i][v[ok], u[ok]] > 0
        hidden[ok[grip & (d > 0) & (z[ok] > d + margin_m)]] = True
        obj = (inputs.object_masks[i][v[ok], u[ok]] > 0) & ~grip
        seen[ok[obj & (d > 0) & (np.abs(z[ok] - d) <= margin_m)]] = True
    return hidden, seen


def surface_rates(
    raw: trimesh.Trimesh,
    reference: trimesh.Trimesh,
    X_ref_raw: np.ndarray,
    samples: int,
    tol_m: float = 0.005,
    inputs: FusionInput | None = None,
    frames: list[int] | None = None,
) -> dict[str, float]:
    """Floater and hole rates (area-sampled, ``tol_m``) of a raw surface placed by ``X_ref_raw``
    (``floater_out_rate``: the floaters outside the reference, in free space);
    with ``inputs`` and ``frames`` also ``gripper_hole_rate``: the hole rate over the reference
    surface some of those frames see behind the gripper (:func:`gripper_views`), and the share
    of the reference that is (``gripper_hidden_share``); ``gripper_only_share``, the share of the
    reference that only the gripper's rays reach (hidden behind it in some frame, seen as the object
    in none, :func:`gripper_views`), and the hole rates over it (``gripper_only_hole_rate``) and over
    the rest (``elsewhere_hole_rate``). There nothing but the gripper's rays trains the surface: (ii)
    cuts it, (iii) leaves it to the unseen fill; elsewhere object pixels hold the surface in both
    variants (against (ii)'s gripper rays where the point is also hidden). So (ii)'s holes there,
    ``gripper_only_share`` at most, are what (iii) removes without a contest."""
    r = raw.copy()
    r.apply_transform(X_ref_raw)
    pr = trimesh.sample.sample_surface(r, samples, seed=0)[0]
    pg, fg = trimesh.sample.sample_surface(reference, samples, seed=1)[:2]
    dr, jr = cKDTree(pg).query(pr, workers=-1)
    dg, _ = cKDTree(pr).query(pg, workers=-1)
    # a floater sample outside the reference (off the nearest reference point along its face's
    # outward normal) is density in free space; one inside is a wall the field left in the
    # object, e.g. where gripper rays trained as transparent cut a tunnel through it
    outside = ((pr - pg[jr]) * reference.face_normals[fg[jr]]).sum(1) > 0
    out = {
        "floater_rate": float((dr > tol_m).mean()),
        "floater_out_rate": float(((dr > tol_m) & outside).mean()),
        "hole_rate": float((dg > tol_m).mean()),
    }
    if inputs is not None and frames:
        hid, seen = gripper_views(transform_points(invert(X_ref_raw), pg), inputs, frames)
        only = hid & ~seen
        out["gripper_hidden_share"] = float(hid.mean())
        out["gripper_hole_rate"] = float((dg[hid] > tol_m).mean()) if hid.any() else float("nan")
        out["gripper_only_share"] = float(only.mean())
        out["gripper_only_hole_rate"] = float((dg[only] > tol_m).mean()) if only.any() else float("nan")
        out["elsewhere_hole_rate"] = float((dg[~only] > tol_m).mean()) if (~only).any() else float("nan")
    return out


STARTS = ("fog", "reference")
"""What every variant's field starts as: ``fog``, the backend's uniform ``init_density``; ``reference``
(a diagnostic, it needs ground truth), the true shape (:func:`reference_solid`): what the loss does
from the right geometry, apart from how training finds it."""


def reference_solid(
    reference: trimesh.Trimesh, X_ref_O: np.ndarray, pitch_m: float = 0.0007
) -> Callable[[np.ndarray], np.ndarray]:
    """The inside of the reference as a test on points (N, 3) in O, the reference placed by
    ``X_ref_O`` (maps O to the reference's frame): the surface voxelised at ``pitch_m`` and its
    enclosed voxels filled (the YCB meshes are not watertight, so ``contains`` is unreliable; an
    open shape such as the bowl keeps its wall only)."""
    vox = reference.voxelized(pitch_m)
    solid = ndimage.binary_fill_holes(vox.matrix)

    def inside(points_O: np.ndarray) -> np.ndarray:
        ijk = np.round(vox.points_to_indices(transform_points(X_ref_O, points_O))).astype(int)
        ok = ((ijk >= 0) & (ijk < np.array(solid.shape))).all(1)
        out = np.zeros(len(ijk), bool)
        out[ok] = solid[tuple(ijk[ok].T)]
        return out

    return inside


def true_placement(ds: ScanDataset, inputs: FusionInput, frames: list[int]) -> np.ndarray | None:
    """``X_ref_O`` (4x4) from the simulator's true object poses: where the reference truly lies in
    the scan's frame O, averaged over ``frames`` (each frame gives ``X_WO_true^-1 X_WC X_CO``, which
    differ by the tracking error: translations averaged, rotations by the nearest rotation to their
    mean), or None without ground truth. It uses no reconstruction, so no variant's surface moves
    it (the registration of a surface with a bulge moves the reference towards the bulge)."""
    if not ds.has_ground_truth():
        return None
    Xs = np.stack([invert(ds.gt_X_WO(i)) @ ds.X_WC @ inputs.X_CO[i] for i in frames])
    U, _, Vt = np.linalg.svd(Xs[:, :3, :3].sum(0))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, Xs[:, :3, 3].mean(0)
    return X


def score(
    verts: np.ndarray,
    faces: np.ndarray,
    observed: np.ndarray,
    reference: trimesh.Trimesh,
    samples: int,
    inputs: FusionInput | None = None,
    frames: list[int] | None = None,
) -> dict[str, Any]:
    """Mesh stage + metrics of a raw backend surface in O (with ``inputs`` and ``frames``, also the
    hole rate behind the gripper, see :func:`surface_rates`)."""
    t0 = time.perf_counter()
    res = build_mesh(verts, faces, observed, MeshConfig())
    t1 = time.perf_counter()
    sc = evaluate(res.mesh, reference, MetricsConfig(n_samples=samples))
    print(
        f"  score: {len(faces)} raw faces, mesh {t1 - t0:.1f} s, metrics {time.perf_counter() - t1:.1f} s",
        flush=True,
    )
    X_ref_raw = np.asarray(sc["X_ref_recon"]) @ invert(res.X_OOc)
    row = {
        "chamfer_mm": sc["chamfer_mm"],
        "fscore_1mm": sc.get("fscore_1mm"),
        "fscore_2mm": sc.get("fscore_2mm"),
        "volume_iou": sc.get("volume_iou"),
        "watertight": bool(res.checks.get("ok")),
    }
    raw = trimesh.Trimesh(verts, faces, process=False)
    row.update(surface_rates(raw, reference, X_ref_raw, samples, inputs=inputs, frames=frames))
    row["X_ref_raw"] = X_ref_raw.tolist()
    return row


def _held_out(backend: NeuralBackend, inputs: FusionInput, views: int) -> list[int]:
    """``views`` frames the backend did not train on, evenly spread over the held-out ones."""
    n = len(inputs.X_CO)
    held = sorted(set(range(n)) - set(training_frames(n, backend.config.max_frames)))
    if not held:
        return []
    return [held[int(k)] for k in np.linspace(0, len(held) - 1, views + 2)[1:-1].round()]


def _render_pixels(
    backend: NeuralBackend, inputs: FusionInput, f: int, pixels: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rendered opacity (P,) and colour over black (P, 3) of frame ``f``'s pixels (P, 2) (rows,
    columns), and which of them have a ray that crosses the field's box (the others render
    transparent)."""
    import torch

    from recon.backends.neural_render import Rays, pixel_rays, ray_box, render

    field, c = backend.field, backend.config
    dev = field.lo.device
    K = torch.as_tensor(inputs.K, dtype=torch.float32, device=dev)
    X = torch.as_tensor(invert(inputs.X_CO[f]), dtype=torch.float32, device=dev)[None]
    v = torch.as_tensor(pixels[:, 0], device=dev)
    u = torch.as_tensor(pixels[:, 1], device=dev)
    op, rgb, crosses = np.zeros(len(pixels)), np.zeros((len(pixels), 3)), np.zeros(len(pixels), bool)
    with torch.no_grad():
        rays = pixel_rays(K, X, torch.zeros_like(u), u, v)
        t_near, t_far = ray_box(rays, field.lo, field.hi)
        hit = torch.nonzero(t_near < t_far).squeeze(1)
        crosses[hit.cpu().numpy()] = True
        for s0 in range(0, len(hit), 16384):
            sl = hit[s0 : s0 + 16384]
            r = render(
                field,
                Rays(rays.origin[sl], rays.direction[sl]),
                c.step_ratio * field.spacing,
                None,
                jitter=False,
            )
            op[sl.cpu().numpy()] = r.opacity.cpu().numpy()
            rgb[sl.cpu().numpy()] = r.rgb.cpu().numpy()
    return op, rgb, crosses


def rendered_fog(
    backend: NeuralBackend, inputs: FusionInput, views: int = 3, object_px: int = 2, gripper_px: int = 3
) -> dict[str, float]:
    """Opacity the trained field renders where a held-out frame (one the backend did not train
    on) sees no object: over the pixels whose ray crosses the field's box, outside the object
    mask grown by ``object_px`` and the gripper mask grown by ``gripper_px`` (the same pixels for
    every variant). ``fog_opacity``: their mean rendered opacity; ``fog_px_rate``: the share of
    them rendered more than half opaque. A floater or fog off the object shows here even where
    it stays below the mesh level (``floater_rate`` sees only the extracted surface)."""
    frames = _held_out(backend, inputs, views)
    if not frames:
        return {"fog_opacity": float("nan"), "fog_px_rate": float("nan")}
    ops = []
    for f in frames:
        out = ndimage.binary_dilation(inputs.object_masks[f] > 0, iterations=object_px)
        out |= ndimage.binary_dilation(inputs.gripper_masks[f] > 0, iterations=gripper_px)
        op, _, crosses = _render_pixels(backend, inputs, f, np.argwhere(~out))
        ops.append(op[crosses])
    op = np.concatenate(ops)
    return {"fog_opacity": float(op.mean()), "fog_px_rate": float((op > 0.5).mean())}


def rendered_object(
    backend: NeuralBackend, inputs: FusionInput, views: int = 3, object_px: int = 2, gripper_px: int = 3
) -> dict[str, float]:
    """How the trained field renders the object where a held-out frame sees it: over its object
    mask shrunk by ``object_px``, off its gripper mask grown by ``gripper_px`` (the same pixels for
    every variant). ``object_opacity``: their mean rendered opacity; ``object_hole_px_rate``: the
    share rendered less than half opaque (a hole in the rendering, also where the extracted surface
    closes it); ``object_psnr``: the PSNR (dB) of the rendered colour against the frame's. Aimed at
    what (ii)'s transparent gripper rays do to surface the fingers hide in other frames (a speckled,
    part-transparent texture) where ``hole_rate`` (5 mm) sees no hole; on the scan loop's soup can
    (session 11) it is small: opacity 0.997 against (iii)'s 0.999, PSNR 23.2 against 23.7 dB."""
    frames = _held_out(backend, inputs, views)
    if not frames:
        return {
            "object_opacity": float("nan"),
            "object_hole_px_rate": float("nan"),
            "object_psnr": float("nan"),
        }
    ops, errs = [], []
    for f in frames:
        obj = ndimage.binary_erosion(inputs.object_masks[f] > 0, iterations=object_px)
        obj &= ~ndimage.binary_dilation(inputs.gripper_masks[f] > 0, iterations=gripper_px)
        px = np.argwhere(obj)
        op, rgb, _ = _render_pixels(backend, inputs, f, px)
        ops.append(op)
        errs.append(((rgb - inputs.rgb[f][px[:, 0], px[:, 1]] / 255.0) ** 2).mean(1))
    op, err = np.concatenate(ops), np.concatenate(errs)
    return {
        "object_opacity": float(op.mean()),
        "object_hole_px_rate": float((op < 0.5).mean()),
        "object_psnr": float(-10.0 * np.log10(max(err.mean(), 1e-12))),
    }


def hidden_pixels(
    inputs: FusionInput, f: int, points_O: np.ndarray, rim_px: int = 2, in_front_m: float = 0.002
) -> np.ndarray:
    """(H, W) bool: frame ``f``'s pixels where the gripper hides the object: inside the object's
    whole silhouette (``points_O``, dense samples of the placed reference surface in O, projected
    and closed over the gaps between them, its rim of ``rim_px`` left out), in the gripper mask, off
    the object mask (grown over each other's edges by one pixel), and measured at least
    ``in_front_m`` in front of the reference's nearest depth there (the gripper is in front: not a
    pixel where the reference, placed by one registration for the whole scan, misses the frame's
    object)."""
    u, v, z, ok = _pixels_of(inputs, f, points_O)
    near = np.full(inputs.depth_m[f].shape, np.inf)
    np.minimum.at(near, (v[ok], u[ok]), z[ok])
    whole = np.isfinite(near)
    near = ndimage.minimum_filter(near, size=5)  # over the gaps between the samples
    whole = ndimage.binary_erosion(ndimage.binary_closing(whole, iterations=2), iterations=rim_px)
    d = inputs.depth_m[f]
    hidden = whole & (inputs.gripper_masks[f] > 0) & ~(inputs.object_masks[f] > 0)
    hidden &= (d > 0) & (d < near - in_front_m)
    return ndimage.binary_erosion(hidden, iterations=1)


def rendered_hidden(
    backend: NeuralBackend, inputs: FusionInput, points_O: np.ndarray, views: int = 8
) -> dict[str, float]:
    """How the trained field renders the object where the gripper hides it (the thesis' figure 5.1
    (h) against (i)): over :func:`hidden_pixels` of ``views`` training frames (evenly spaced), the
    mean rendered opacity (``hidden_opacity``; the gripper's own volume is held empty, so the ray
    passes the fingers) and the share rendered less than half opaque (``hidden_hole_px_rate``, a
    hole in the picture: (ii) trains these very pixels as transparent, (iii) leaves them out).
    ``points_O``: the reference surface placed in O (the same placement for every variant)."""
    train = training_frames(len(inputs.X_CO), backend.config.max_frames)
    ops = []
    for f in train[:: max(len(train) // views, 1)][:views]:
        px = np.argwhere(hidden_pixels(inputs, f, points_O))
        if len(px):
            ops.append(_render_pixels(backend, inputs, f, px)[0])
    if not ops:
        return {"hidden_opacity": float("nan"), "hidden_hole_px_rate": float("nan"), "hidden_px": 0}
    op = np.concatenate(ops)
    return {
        "hidden_opacity": float(op.mean()),
        "hidden_hole_px_rate": float((op < 0.5).mean()),
        "hidden_px": len(op),
    }


def renders(
    backends: dict[str, NeuralBackend], inputs: FusionInput, path: Path, views: int = 2, tile: int = 256
) -> Path:
    """The trained fields of the variants side by side (rows: views, columns: variants), white background."""
    from recon.backends.neural_render import render_image

    n = len(inputs.X_CO)
    frames = [int(i) for i in np.linspace(0, n - 1, views + 2)[1:-1].round()]
    H, W = inputs.depth_m[0].shape
    rows = []
    for f in frames:
        m = inputs.object_masks[f] > 0
        vs, us = np.nonzero(m) if m.any() else (np.array([0, H - 1]), np.array([0, W - 1]))
        c = ((vs.min() + vs.max()) // 2, (us.min() + us.max()) // 2)
        half = int(max(vs.max() - vs.min(), us.max() - us.min()) * 0.8) + 10
        v0, u0 = max(c[0] - half, 0), max(c[1] - half, 0)
        crop = (slice(v0, min(v0 + 2 * half, H)), slice(u0, min(u0 + 2 * half, W)))
        size = (crop[0].stop - v0, crop[1].stop - u0)
        K = inputs.K.copy()
        K[0, 2] -= u0  # render the crop only
        K[1, 2] -= v0
        imgs = [np.ascontiguousarray(inputs.rgb[f][crop])]
        imgs += [render_image(b.field, K, invert(inputs.X_CO[f]), size) for b in backends.values()]
        # every tile the same size, whatever the crop (it is clipped at the image border)
        tiles = [np.asarray(Image.fromarray(i).resize((tile, tile))) for i in imgs]
        rows.append(np.concatenate(tiles, 1))
    sheet = Image.fromarray(np.concatenate(rows, 0))
    draw = ImageDraw.Draw(sheet)
    tw = rows[0].shape[1] // (len(backends) + 1)
    for k, name in enumerate(["frame", *backends]):
        draw.text((k * tw + 4, 4), name, fill=(0, 0, 0))
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path


def run_object(
    label: str,
    source: str,
    work: Path,
    cfg: NeuralConfig,
    samples: int,
    png_dir: Path | None,
    masks: str = "pipeline",
    both_surfaces: bool = True,
    variants: list[str] | None = None,
    capture: str = "scripted",
    seeds: tuple[int, ...] = (0,),
    start: str = "fog",
) -> list[dict[str, Any]]:
    """Capture, reconstruct with tsdf, train the four variants and score them (``masks``: see
    :func:`fusion_input`; the tsdf row always uses the pipeline's): one row per variant and surface
    (``cfg.surface``, and with ``both_surfaces`` also the other way of :data:`SURFACES`, taken from
    the same trained field; ``variants``: the names of :data:`VARIANTS` and :data:`EXTRA_VARIANTS` to
    train, default the four of :data:`VARIANTS`; ``seeds``: each variant is trained once per seed, the
    training's only source of chance, ray batches and background colours; a row per seed, the
    renders from the first; ``start``: see :data:`STARTS`)."""
    if start not in STARTS:
        raise ValueError(f"unknown start {start!r}; known: {', '.join(STARTS)}")
    scan = work / f"scan_{label}" if capture == "scripted" else work / f"scan_{label}_loop"
    if not (scan / "meta.json").is_file():
        if capture == "scripted":
            capture_object(label, source, scan)
        else:
            capture_by_loop(label, source, scan)
    ds = ScanDataset(scan)
    run = work / f"recon_{label}" if capture == "scripted" else work / f"recon_{label}_loop"
    t0 = time.perf_counter()
    rep = reconstruct(ds, run, ReconConfig(texture_enabled=False)).report  # no texture: scored on geometry
    ref = _reference(source)
    raw = load_mesh(run / "fusion/raw.ply")
    inputs = fusion_input(ds, run, masks)
    frames = training_frames(len(ds), cfg.max_frames)  # the frames every variant trains on
    rows = [
        {
            "object": label,
            "variant": "tsdf",
            "surface": "tsdf",
            "masks": "pipeline",
            "capture": capture,
            **score(
                np.asarray(raw.vertices),
                np.asarray(raw.faces),
                np.load(run / "fusion/observed.npy"),
                ref,
                samples,
                inputs,
                frames,
            ),
            "train_s": float(rep["stage_wall_s"].get("fusion", time.perf_counter() - t0)),
        }
    ]
    X_true = true_placement(ds, inputs, frames)
    if X_true is not None:  # the tsdf row at the true placement too
        rows[0].update(
            {
                f"{k}_true_pose": v
                for k, v in surface_rates(raw, ref, X_true, samples, inputs=inputs, frames=frames).items()
            }
        )
    print(rows[-1], flush=True)
    # the reference surface where the tsdf row placed it, for the pixels the gripper hides
    ref_O = transform_points(
        invert(np.asarray(rows[0]["X_ref_raw"])),  # X_ref_raw maps O to the reference's frame
        np.asarray(trimesh.sample.sample_surface(ref, 400_000, seed=0)[0]),
    )
    shape = None
    if start == "reference":
        if X_true is None:
            raise ValueError(f"{scan}: --start reference needs the simulator's true poses (ground_truth/)")
        shape = reference_solid(ref, X_true)
    # the raw surfaces, for a look at where their floaters and holes are (work/surfaces_LABEL/)
    keep = work / (f"surfaces_{label}" if capture == "scripted" else f"surfaces_{label}_loop")
    keep.mkdir(exist_ok=True)
    trained: dict[str, NeuralBackend] = {}
    surfaces = [cfg.surface] + [h for h in SURFACES if h != cfg.surface] if both_surfaces else [cfg.surface]
    known = {**VARIANTS, **EXTRA_VARIANTS}
    chosen = VARIANTS if variants is None else {k: v for k, v in known.items() if k in variants}
    for name, switches in chosen.items():
        for seed in seeds:
            vc = NeuralConfig(**{**asdict(cfg), **switches, "seed": seed})
            b = NeuralBackend(vc, start=shape)
            t0 = time.perf_counter()
            res = b.reconstruct(
                inputs, progress=lambda f, s: print(f"    {s}", flush=True) if "00/" in s else None
            )
            print(
                f"  {name} (seed {seed}): reconstruct {time.perf_counter() - t0:.1f} s {res.info}", flush=True
            )
            trained.setdefault(name, b)
            tag = name if seed == seeds[0] else f"{name}_seed{seed}"
            fog = {
                **rendered_fog(b, inputs),
                **rendered_object(b, inputs),
                **rendered_hidden(b, inputs, ref_O),
            }
            for how in surfaces:
                t1 = time.perf_counter()
                surf = res if how == vc.surface else b.surface(inputs, how)
                # the extraction's wall time (for the trained surface: all of reconstruct but training)
                surface_s = (
                    res.info["wall_s"] - res.info["train_s"] if surf is res else time.perf_counter() - t1
                )
                mesh = trimesh.Trimesh(surf.vertices, surf.faces, process=False)
                mesh.export(keep / f"{tag}_{how}_{masks}.ply")
                row = {
                    "object": label,
                    "variant": name,
                    "seed": seed,
                    "surface": how,
                    "masks": masks,
                    "capture": capture,
                    "start": start,
                    **score(surf.vertices, surf.faces, surf.vertex_observed, ref, samples, inputs, frames),
                }
                # the same rates with the reference placed as for the tsdf row: every variant shares the
                # poses, so this placement does not depend on how well a poor surface registers
                tsdf_pose = surface_rates(
                    mesh,
                    ref,
                    np.asarray(rows[0]["X_ref_raw"]),
                    samples,
                    inputs=inputs,
                    frames=frames,
                )
                row.update({f"{k}_tsdf_pose": v for k, v in tsdf_pose.items()})
                if X_true is not None:
                    true_pose = surface_rates(
                        mesh,
                        ref,
                        X_true,
                        samples,
                        inputs=inputs,
                        frames=frames,
                    )
                    row.update({f"{k}_true_pose": v for k, v in true_pose.items()})
                row.update(fog)
                row.update({k: res.info[k] for k in ("train_s", "train_cpu_s", "iterations")})
                row["surface_s"] = surface_s
                row["samples_per_ray"] = res.info["samples_per_ray"]
                rows.append(row)
                print(row, flush=True)
    if png_dir is not None:
        try:  # a failed picture must not lose the rows
            suffix = ("" if masks == "pipeline" else f"_{masks}_masks") + (
                "" if capture == "scripted" else "_loop"
            )
            png = renders(trained, inputs, png_dir / f"neural_ablation_{label}{suffix}.png")
            print(f"  renders: {png}", flush=True)
        except Exception as exc:
            print(f"  renders failed: {type(exc).__name__}: {exc}", flush=True)
    return rows


SUMMARY_KEYS = (
    "hole_rate",
    "hole_rate_true_pose",
    "floater_rate",
    "floater_rate_true_pose",
    "gripper_only_hole_rate_true_pose",
    "elsewhere_hole_rate_true_pose",
    "hidden_hole_px_rate",
    "chamfer_mm",
)
"""The rates :func:`seed_summary` gives the spread of."""


def seed_summary(rows: list[dict[str, Any]], keys: tuple[str, ...] = SUMMARY_KEYS) -> list[dict[str, Any]]:
    """Per object, variant and surface trained with two seeds or more: the mean and the sample standard
    deviation over the seeds of each of ``keys`` (the spread that training's chance alone gives the
    same scan, the yardstick a difference between two variants is read against)."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in rows:
        if "seed" in r:
            groups.setdefault((r["object"], r["variant"], r["surface"]), []).append(r)
    out = []
    for (obj, variant, surface), rs in groups.items():
        if len(rs) < 2:
            continue
        row: dict[str, Any] = {"object": obj, "variant": variant, "surface": surface, "seeds": len(rs)}
        for k in keys:
            v = np.array([r[k] for r in rs if isinstance(r.get(k), int | float)], float)
            if len(v) == len(rs):
                row[f"{k}_mean"], row[f"{k}_sd"] = float(v.mean()), float(v.std(ddof=1))
        out.append(row)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", type=Path, default=None, help="folder with one sub-folder per object mesh")
    ap.add_argument("--json", type=Path, default=Path("bench/results/neural_ablation.json"))
    ap.add_argument("--png", type=Path, default=Path("docs/img"), help="folder for the side-by-side renders")
    ap.add_argument("--quick", action="store_true", help="the first object only")
    ap.add_argument("--only", default=None, help="comma-separated object names")
    ap.add_argument("--samples", type=int, default=300_000, help="surface samples per mesh")
    ap.add_argument("--resolution", type=int, default=NeuralConfig.resolution)
    ap.add_argument("--iterations", type=int, default=NeuralConfig.iterations)
    ap.add_argument("--rays", type=int, default=NeuralConfig.rays_per_batch)
    ap.add_argument("--max-train-s", type=float, default=NeuralConfig.max_train_s)
    ap.add_argument(
        "--tv-density",
        type=float,
        default=0.001,
        help="TV weight of every variant: the colour's and, in density mode (sdf_beta 0), the density's"
        " (there the backend's default 0.01 kept (i)-(iii) a soft fog)",
    )
    ap.add_argument(
        "--init-density",
        type=float,
        default=NeuralConfig.init_density,
        help="starting density per voxel of every variant's grid (density mode): the prior that space"
        " no ray trains keeps",
    )
    ap.add_argument(
        "--variants",
        default=None,
        help=f"comma-separated variants to train (default the four: {', '.join(VARIANTS)}; also"
        f" {', '.join(EXTRA_VARIANTS)})",
    )
    ap.add_argument(
        "--sdf-beta",
        type=float,
        default=NeuralConfig.sdf_beta,
        help="the field of every variant: 0 a density grid (the backend's default), > 0 a signed distance"
        " grid with VolSDF's density at this Laplace scale (voxels)",
    )
    ap.add_argument(
        "--masks",
        choices=("pipeline", "truth"),
        default="pipeline",
        help="masks the variants train on: the pipeline's segmentation, or the simulator's true masks",
    )
    ap.add_argument(
        "--surface",
        choices=(*SURFACES, "both"),
        default="both",
        help="how each variant's surface is taken from its field: the density iso-surface, the fused"
        " rendered depth (recon.backends.neural_fusion), or both from the same field (one row each;"
        " the backend's default first)",
    )
    ap.add_argument(
        "--start",
        choices=STARTS,
        default="fog",
        help="what every variant's field starts as: the backend's uniform fog, or (a diagnostic, needs the"
        " simulator's ground truth) the reference's true shape, dense inside and empty outside",
    )
    ap.add_argument(
        "--capture",
        choices=CAPTURES,
        default="scripted",
        help="how each object is scanned: the scripted single top grasp and wrist turn (bench.recon), or"
        " the autonomous scan loop (two near-perpendicular display grasps and regrasps, the product's scan)",
    )
    ap.add_argument(
        "--neural",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a NeuralConfig setting for every variant (VALUE as JSON, else a string; repeatable); the"
        " variants' own switches (alpha_transparent, exclude_gripper, depth_weight, ...) win",
    )
    ap.add_argument(
        "--seeds",
        type=int,
        default=1,
        help="train each variant with seeds 0..N-1 (a row per seed and a mean / sd summary per variant)",
    )
    ap.add_argument("--stack-every", type=float, default=0.0, help="dump stacks every S seconds (0: off)")
    ap.add_argument("--work", type=Path, default=None, help="keep scans and runs here (default: a temp dir)")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.stack_every > 0:  # where a stage hangs: every thread's stack to stderr
        import faulthandler

        faulthandler.dump_traceback_later(args.stack_every, repeat=True)
    objs = object_sources(args.objects)
    if args.only:
        keep = set(args.only.split(","))
        objs = [o for o in objs if o[0] in keep]
    if args.quick:
        objs = objs[:1]
    variants = args.variants.split(",") if args.variants else None
    unknown = sorted(set(variants or ()) - set(VARIANTS) - set(EXTRA_VARIANTS))
    if unknown:
        ap.error(f"unknown variant(s) {', '.join(unknown)}; known: {', '.join([*VARIANTS, *EXTRA_VARIANTS])}")
    cfg = NeuralConfig(
        resolution=args.resolution,
        coarse_resolution=args.resolution // 2,
        iterations=args.iterations,
        rays_per_batch=args.rays,
        max_train_s=args.max_train_s,
        tv_density=args.tv_density,
        init_density=args.init_density,
        sdf_beta=args.sdf_beta,
        surface=NeuralConfig.surface if args.surface == "both" else args.surface,
    )
    try:
        cfg = neural_config({**asdict(cfg), **parse_settings(args.neural)})
    except InvalidInputError as exc:
        ap.error(str(exc))
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench_neural_") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for label, source in objs:
            print(f"== {label}", flush=True)
            try:
                rows.extend(
                    run_object(
                        label,
                        source,
                        work,
                        cfg,
                        args.samples,
                        args.png,
                        args.masks,
                        args.surface == "both",
                        variants,
                        args.capture,
                        tuple(range(args.seeds)),
                        args.start,
                    )
                )
            except Exception as exc:
                rows.append({"object": label, "error": f"{type(exc).__name__}: {exc}"})
                print(rows[-1], flush=True)
    targets = {"iv_chamfer_vs_tsdf": 1.5, "train_s": 600.0}
    summary = seed_summary(rows)
    write_results(
        args.json,
        "neural_ablation",
        {"rows": rows, "seed_summary": summary, "config": asdict(cfg), "targets": targets},
        rows,
    )
    if summary:
        table = markdown_table(summary)
        with args.json.with_suffix(".md").open("a", encoding="utf-8") as fh:
            fh.write(f"\n## Over the seeds\n\n{table}\n")
        print(f"\nover the seeds:\n{table}")
        if args.png is not None:
            from bench.plots import plot_seed_holes

            try:  # after the results are written: a failed picture must not lose them
                print(f"  seeds: {plot_seed_holes(rows, args.png / 'neural_ablation_seeds.png')}")
            except Exception as exc:
                print(f"  seeds plot failed: {type(exc).__name__}: {exc}", flush=True)


if __name__ == "__main__":
    main()

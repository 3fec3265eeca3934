"""Which training pixels' rays cross a region of the object, by what the recipe does with them.

    python -m bench.neural_rays --work W --object 005_tomato_soup_can --box X0,Y0,Z0,X1,Y1,Z1

Reads a :mod:`bench.neural_ablation` work folder (``W/scan_OBJECT``, ``W/recon_OBJECT``: its scan and
pipeline run) and counts, over the frames the ``neural`` backend trains on, the pixels whose ray
crosses an axis-aligned box given in the reference mesh's frame (metres; the reference placed in O
by the simulator's true poses, :func:`bench.neural_ablation.true_placement`), split as
``NeuralBackend._pools`` splits pixels:

- ``object``: object-mask pixels off the grown gripper mask (object rays in every variant);
- ``background``: the other pixels off the grown gripper mask (transparent from (ii) on);
- ``ring_object`` / ``ring_background``: pixels of the ring the gripper mask is grown by
  (``gripper_dilate_px``), on / off the object mask (transparent in (ii), left out from (iii) on);
- ``gripper``: the gripper mask itself (transparent in (ii), left out from (iii) on), and of it
  ``gripper_behind``: the pixels whose gripper, rendered from kinematics, lies more than
  ``margin_m`` beyond where the ray enters the box (the part of the ray that
  ``gripper_free_space`` trains as transparent reaches into the box).

A region that only object rays cross is placed by the photometric fit alone in (iii): what decides
between a recessed face and a cap over it (docs/neural.md). Prints the counts as JSON (``label``: the
object), with ``top_elevation_deg``: the least, median and greatest angle at which the frames look
down onto the box's top face (:func:`top_elevation_deg`).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
from scipy import ndimage

from recon.backends import FusionInput
from robot.transforms import invert

CLASSES = ("object", "background", "ring_object", "ring_background", "gripper", "gripper_behind")
"""The pixel classes :func:`region_rays` counts (see the module docstring)."""


def pixel_classes(inputs: FusionInput, f: int, dilate_px: int) -> dict[str, np.ndarray]:
    """Frame ``f``'s pixels (flat bool, H*W) in each class but ``gripper_behind``, as
    ``NeuralBackend._pools`` splits them (the gripper mask takes precedence over the object's)."""
    grip = inputs.gripper_masks[f] > 0
    obj = (inputs.object_masks[f] > 0) & ~grip
    grown = ndimage.binary_dilation(grip, iterations=dilate_px) if dilate_px > 0 else grip
    ring = grown & ~grip
    return {
        "object": (obj & ~grown).ravel(),
        "background": (~obj & ~grown).ravel(),
        "ring_object": (ring & obj).ravel(),
        "ring_background": (ring & ~obj).ravel(),
        "gripper": grip.ravel(),
    }


def box_entry(inputs: FusionInput, f: int, X_RO: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per pixel of frame ``f`` (flat, H*W), the camera depth (m along the camera z) at which its ray
    enters the box ``[lo, hi]`` given in the frame ``R`` (``X_RO`` maps points in O to R), inf where
    the ray misses it (the backend's slab test, :func:`recon.backends.neural_render.ray_box`, every
    pixel at once, in float64)."""
    import torch

    from recon.backends.neural_render import Rays, ray_box

    H, W = inputs.depth_m[f].shape
    v, u = np.mgrid[0:H, 0:W]
    d_C = np.stack([u.ravel(), v.ravel(), np.ones(H * W)], 1) @ np.linalg.inv(inputs.K).T  # camera z = 1
    X_RC = X_RO @ invert(inputs.X_CO[f])
    d = torch.as_tensor(d_C @ X_RC[:3, :3].T)  # the ray o + t d reaches camera depth t
    o = torch.as_tensor(X_RC[:3, 3]).expand_as(d)
    t_near, t_far = ray_box(
        Rays(o, d), torch.as_tensor(lo, dtype=d.dtype), torch.as_tensor(hi, dtype=d.dtype)
    )
    return np.where((t_far > t_near).numpy(), t_near.numpy(), np.inf)


def region_rays(
    inputs: FusionInput,
    frames: list[int],
    X_RO: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    dilate_px: int = 3,
    margin_m: float = 0.005,
) -> dict[str, int]:
    """Over ``frames``, how many pixels of each class of :data:`CLASSES` have a ray crossing the box
    ``[lo, hi]`` (metres, in the frame ``X_RO`` maps O to), and ``frames`` / ``frames_crossed``."""
    out = dict.fromkeys(CLASSES, 0)
    crossed = 0
    for f in frames:
        t = box_entry(inputs, f, X_RO, np.asarray(lo, float), np.asarray(hi, float))
        hit = np.isfinite(t)
        crossed += int(hit.any())
        cls = pixel_classes(inputs, f, dilate_px)
        for k, m in cls.items():
            out[k] += int((hit & m).sum())
        if inputs.gripper_depths:
            g = np.asarray(inputs.gripper_depths[f](), np.float64).ravel()
            out["gripper_behind"] += int((hit & cls["gripper"] & (g > t + margin_m)).sum())
    return {**out, "frames": len(frames), "frames_crossed": crossed}


def top_elevation_deg(
    inputs: FusionInput, frames: list[int], X_RO: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """Per frame, how steeply the camera looks down onto the box's top face (the plane ``z = hi[2]``
    of R, facing +z): the angle (degrees) between the face's plane and the line of sight to the
    face's centre, positive when the camera sees the face's front (90 straight down onto it)."""
    c = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]])
    out = []
    for f in frames:
        X_CR = inputs.X_CO[f] @ invert(X_RO)
        p = X_CR[:3, :3] @ c + X_CR[:3, 3]  # the face's centre in the camera
        out.append(np.degrees(np.arcsin(-(p / np.linalg.norm(p)) @ X_CR[:3, 2])))
    return np.array(out)


def main(argv: list[str] | None = None) -> None:
    from bench.neural_ablation import fusion_input, true_placement
    from recon.backends.neural import NeuralConfig, training_frames
    from recon.dataset import ScanDataset

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="a bench.neural_ablation --work folder")
    ap.add_argument("--object", required=True, help="the object's name (scan_NAME, recon_NAME under --work)")
    ap.add_argument("--box", required=True, help="X0,Y0,Z0,X1,Y1,Z1: the box in the reference's frame (m)")
    ap.add_argument("--dilate-px", type=int, default=NeuralConfig.gripper_dilate_px)
    ap.add_argument("--margin-m", type=float, default=NeuralConfig.gripper_free_margin_m)
    args = ap.parse_args(argv)
    try:
        box = np.array([float(x) for x in args.box.split(",")])
    except ValueError:
        ap.error(f"--box {args.box!r}: six comma-separated numbers expected")
    if box.shape != (6,) or (box[3:] <= box[:3]).any():
        ap.error(f"--box {args.box!r}: six numbers X0,Y0,Z0,X1,Y1,Z1 with X0 < X1, Y0 < Y1, Z0 < Z1 expected")
    scan, run = args.work / f"scan_{args.object}", args.work / f"recon_{args.object}"
    for p in (scan / "meta.json", run / "tracking"):
        if not p.exists():
            raise SystemExit(f"{p}: missing (run bench.neural_ablation --work {args.work} first)")
    ds = ScanDataset(scan)
    inputs = fusion_input(ds, run)
    frames = training_frames(len(ds), NeuralConfig.max_frames)
    X_RO = true_placement(ds, inputs, frames)  # maps points in O to the reference's frame
    if X_RO is None:
        raise SystemExit(f"{scan}: no ground truth (the simulator's poses) to place the reference by")
    counts = region_rays(inputs, frames, X_RO, box[:3], box[3:], args.dilate_px, args.margin_m)
    el = top_elevation_deg(inputs, frames, X_RO, box[:3], box[3:])
    top = {"top_elevation_deg": [round(float(q), 1) for q in np.percentile(el, [0, 50, 100])]}
    print(json.dumps({"label": args.object, "box_m": box.tolist(), **counts, **top}))


if __name__ == "__main__":
    main()

"""ScanDataset: one folder per scan, in the BundleSDF-compatible layout of DESIGN.md.

Layout::

    meta.json          schema version, object, camera, K, X_WC, grasps, timings, ...
    cam_K.txt          3x3 intrinsics
    rgb/000000.png     HxWx3 uint8 RGB
    depth/000000.png   uint16 depth in millimetres (0 = invalid)
    frames.jsonl       one JSON object per frame (time, q, X_WG, gripper width, grasp, phase)
    initial_observation.npz   optional: the object on the stage before grasp 0 (points_W, colors,
                       X_WO_estimate, optional origins_W), the observation grasp 0's X_GO
                       estimate came from
    masks/ gripper_masks/ ob_in_cam/      written by recon
    ground_truth/      simulator only: ob_in_world/000000.txt, masks/, gripper_masks/

A :class:`ScanDatasetWriter` writes into a hidden staging folder beside the target
and renames it into place in :meth:`ScanDatasetWriter.close`, so a crash never
leaves a folder that looks complete. :class:`ScanDataset` reads and checks one.
Depth is float32 metres in memory and uint16 millimetres on disk.
"""

from __future__ import annotations

import json
import shutil
import threading
import time
import uuid
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from robot.errors import DatasetError

SCHEMA_VERSION = 1
"""Version of the on-disk layout written by this module."""

INITIAL_OBSERVATION = "initial_observation.npz"
"""Optional file in a dataset's root: the object's observation before grasp 0."""


def write_initial_observation(
    folder: Path | str,
    points_W: NDArray[Any],
    colors: NDArray[Any],
    X_WO_estimate: NDArray[Any],
    origins_W: NDArray[Any] | None = None,
) -> Path:
    """Write ``initial_observation.npz`` into ``folder``: the object as the cell saw it before
    grasp 0, in W (metres), with its colours (uint8) and ``X_WO_estimate``, the 4x4 pose the
    estimate gave the object then (so that grasp 0's ``X_GO_estimate = X_WG^-1 X_WO_estimate``);
    optionally ``origins_W`` (N, 3), the centre of the camera that saw each point (the space
    between them was free then: see :func:`read_initial_rays`)."""
    P = np.asarray(points_W, dtype=np.float32)
    C = np.asarray(colors)
    X = np.asarray(X_WO_estimate, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or C.shape != P.shape or X.shape != (4, 4):
        raise DatasetError(
            f"initial observation: expected points_W (N, 3), colors (N, 3) and a 4x4 X_WO_estimate, "
            f"got {P.shape}, {C.shape}, {X.shape}"
        )
    arrays: dict[str, Any] = {"points_W": P, "colors": C.astype(np.uint8), "X_WO_estimate": X}
    if origins_W is not None:
        Og = np.asarray(origins_W, dtype=np.float32)
        if Og.shape != P.shape:
            raise DatasetError(f"initial observation: origins_W {Og.shape} does not match points_W {P.shape}")
        arrays["origins_W"] = Og
    path = Path(folder) / INITIAL_OBSERVATION
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)
    return path


def read_initial_rays(folder: Path | str) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """``(points_W, origins_W)`` of the initial observation (finite ones), or None where the dataset
    has no initial observation or it was written without camera origins."""
    path = Path(folder) / INITIAL_OBSERVATION
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            if "origins_W" not in z.files:
                return None
            P, Og = np.asarray(z["points_W"]), np.asarray(z["origins_W"])
    except (OSError, KeyError, ValueError) as exc:
        raise DatasetError(f"{path}: not a readable initial observation ({exc})") from exc
    if P.shape != Og.shape or P.ndim != 2 or P.shape[1] != 3:
        raise DatasetError(f"{path}: origins_W {Og.shape} does not match points_W {P.shape}")
    ok = np.all(np.isfinite(P), axis=1) & np.all(np.isfinite(Og), axis=1)
    return P[ok].astype(np.float64), Og[ok].astype(np.float64)


def read_initial_observation(
    folder: Path | str,
) -> tuple[NDArray[np.float64], NDArray[np.uint8], NDArray[np.float64]] | None:
    """``(points_W, colors, X_WO_estimate)`` from ``folder/initial_observation.npz`` (finite points
    only), or None when the dataset has none; a file that cannot be read is a DatasetError naming it."""
    path = Path(folder) / INITIAL_OBSERVATION
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            P, C, X = (np.asarray(z[k]) for k in ("points_W", "colors", "X_WO_estimate"))
    except (OSError, KeyError, ValueError) as exc:
        raise DatasetError(f"{path}: not a readable initial observation ({exc})") from exc
    if (
        P.ndim != 2
        or P.shape[1] != 3
        or C.shape != P.shape
        or X.shape != (4, 4)
        or not np.all(np.isfinite(X))
    ):
        raise DatasetError(f"{path}: expected points_W (N, 3), colors (N, 3) and a finite 4x4 X_WO_estimate")
    ok = np.all(np.isfinite(P), axis=1)
    return P[ok].astype(np.float64), C[ok].astype(np.uint8), X.astype(np.float64)


def _frame_name(index: int, ext: str) -> str:
    return f"{index:06d}.{ext}"


def _save_png(path: Path, array: NDArray[Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    if array.dtype == np.uint16:
        Image.fromarray(array).save(tmp, format="PNG", compress_level=1)
    else:
        Image.fromarray(array).save(tmp, format="PNG", compress_level=1)
    tmp.replace(path)


def depth_to_png_mm(depth_m: NDArray[np.floating[Any]]) -> NDArray[np.uint16]:
    """float metres -> uint16 millimetres (rounded; invalid and out-of-range -> 0)."""
    d = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    mm = np.rint(d * 1000.0)
    mm[(mm < 0) | (mm > 65535)] = 0
    return mm.astype(np.uint16)


def png_mm_to_depth(depth_mm: NDArray[Any]) -> NDArray[np.float32]:
    """uint16 millimetres -> float32 metres."""
    return np.asarray(depth_mm, dtype=np.float32) / 1000.0


def write_matrix(path: Path, M: NDArray[np.float64]) -> None:
    """Write a matrix as whitespace-separated text (the BundleSDF style)."""
    tmp = path.with_name(path.name + ".tmp")
    np.savetxt(tmp, np.asarray(M, dtype=np.float64), fmt="%.10g")
    tmp.replace(path)


def read_matrix(path: Path, shape: tuple[int, int]) -> NDArray[np.float64]:
    """Read a text matrix and check its shape; DatasetError naming the file otherwise."""
    if not path.is_file():
        raise DatasetError(f"{path}: file is missing")
    try:
        M = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DatasetError(f"{path}: not a numeric matrix ({exc})") from exc
    if M.shape != shape:
        raise DatasetError(
            f"{path}: expected a {shape[0]}x{shape[1]} matrix, found {M.shape[0]}x{M.shape[1]}"
        )
    if not np.all(np.isfinite(M)):
        raise DatasetError(f"{path}: matrix holds NaN or inf")
    return M


@dataclass
class FrameRecord:
    """What the robot knew when a frame was captured (one line of frames.jsonl)."""

    index: int
    """Frame number, from 0."""
    time_s: float
    """Cell time at capture (s)."""
    q: list[float]
    """Arm joint positions (rad)."""
    X_WG: list[list[float]]
    """Gripper pose in the world from forward kinematics, 4x4."""
    gripper_width_m: float
    """Measured gripper opening (m)."""
    grasp_index: int
    """Which grasp of the scan holds the object (0-based); -1 when not held."""
    phase: str
    """Procedure phase, e.g. ``"display"``."""

    def to_json(self) -> str:
        """One JSON line."""
        return json.dumps(self.__dict__, separators=(",", ":"))

    @property
    def X_WG_array(self) -> NDArray[np.float64]:
        """``X_WG`` as a 4x4 array."""
        return np.asarray(self.X_WG, dtype=np.float64)


@dataclass
class ScanMeta:
    """Contents of meta.json."""

    object_name: str
    """Name of the scanned object."""
    camera_name: str
    """Camera the frames come from."""
    K: list[list[float]]
    """3x3 intrinsics."""
    X_WC: list[list[float]]
    """Camera pose in the world, 4x4."""
    width: int
    """Image width (px)."""
    height: int
    """Image height (px)."""
    capture_hz: float = 30.0
    """Nominal capture rate in cell time (Hz)."""
    simulated: bool = True
    """True when the frames come from the simulator."""
    grasps: list[dict[str, Any]] = field(default_factory=list)
    """Grasps executed: index, X_WG at grasp, X_GO estimate when known, outcome."""
    timings: dict[str, float] = field(default_factory=dict)
    """Durations of the scan's phases (s)."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Anything else (cell config, object mass, software versions)."""
    schema_version: int = SCHEMA_VERSION
    """Layout version."""
    n_frames: int = 0
    """Number of frames (filled in when the writer closes)."""
    complete: bool = False
    """True once the writer closed cleanly."""

    def to_dict(self) -> dict[str, Any]:
        """Plain dict for JSON."""
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: Path) -> ScanMeta:
        """Parse and check a meta.json dict."""
        required = ("object_name", "camera_name", "K", "X_WC", "width", "height")
        missing = [k for k in required if k not in d]
        if missing:
            raise DatasetError(f"{source}: meta.json lacks {', '.join(missing)}")
        if int(d.get("schema_version", 1)) > SCHEMA_VERSION:
            raise DatasetError(
                f"{source}: schema_version {d['schema_version']} is newer than this scancell reads"
            )
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        meta = cls(**known)
        if np.asarray(meta.K).shape != (3, 3):
            raise DatasetError(f"{source}: K in meta.json is not 3x3")
        if np.asarray(meta.X_WC).shape != (4, 4):
            raise DatasetError(f"{source}: X_WC in meta.json is not 4x4")
        return meta


class ScanDatasetWriter:
    """Writes a ScanDataset; PNG encoding runs on a small thread pool beside the caller."""

    def __init__(self, root: Path | str, meta: ScanMeta, overwrite: bool = False, workers: int = 2) -> None:
        self.root = Path(root)
        if self.root.exists() and not overwrite:
            raise DatasetError(f"{self.root}: already exists (pass overwrite=True to replace it)")
        self.meta = meta
        self.stage = self.root.parent / f".{self.root.name}.partial-{uuid.uuid4().hex[:8]}"
        for sub in (
            "rgb",
            "depth",
            "ground_truth/ob_in_world",
            "ground_truth/masks",
            "ground_truth/gripper_masks",
        ):
            (self.stage / sub).mkdir(parents=True, exist_ok=True)
        write_matrix(self.stage / "cam_K.txt", np.asarray(meta.K))
        self._frames = open(self.stage / "frames.jsonl", "w", encoding="utf-8")  # noqa: SIM115 - closed in close()/abort()
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="scan-writer")
        self._pending: list[Future[None]] = []
        self._lock = threading.Lock()
        self.n_frames = 0
        self._overwrite = overwrite
        self._closed = False

    def add_frame(
        self,
        rgb: NDArray[np.uint8],
        depth_m: NDArray[np.floating[Any]],
        record: FrameRecord,
        gt_X_WO: NDArray[np.float64] | None = None,
        gt_object_mask: NDArray[np.uint8] | None = None,
        gt_gripper_mask: NDArray[np.uint8] | None = None,
    ) -> int:
        """Queue one frame; returns its index. Ground truth is for simulated scans only."""
        if self._closed:
            raise DatasetError(f"{self.root}: writer already closed")
        h, w = self.meta.height, self.meta.width
        if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
            raise DatasetError(
                f"frame {self.n_frames}: rgb must be {h}x{w}x3 uint8, got {rgb.shape} {rgb.dtype}"
            )
        if depth_m.shape != (h, w):
            raise DatasetError(f"frame {self.n_frames}: depth must be {h}x{w}, got {depth_m.shape}")
        i = self.n_frames
        record.index = i
        self._frames.write(record.to_json() + "\n")
        jobs: list[tuple[Path, NDArray[Any]]] = [
            (self.stage / "rgb" / _frame_name(i, "png"), np.ascontiguousarray(rgb)),
            (self.stage / "depth" / _frame_name(i, "png"), depth_to_png_mm(depth_m)),
        ]
        if gt_object_mask is not None:
            jobs.append((self.stage / "ground_truth/masks" / _frame_name(i, "png"), gt_object_mask))
        if gt_gripper_mask is not None:
            jobs.append((self.stage / "ground_truth/gripper_masks" / _frame_name(i, "png"), gt_gripper_mask))
        if gt_X_WO is not None:
            write_matrix(self.stage / "ground_truth/ob_in_world" / _frame_name(i, "txt"), gt_X_WO)
        for path, arr in jobs:
            self._pending.append(self._pool.submit(_save_png, path, arr))
        self._pending = [f for f in self._pending if not f.done() or f.exception() is not None]
        self.n_frames += 1
        return i

    def set_initial_observation(
        self,
        points_W: NDArray[Any],
        colors: NDArray[Any],
        X_WO_estimate: NDArray[Any],
        origins_W: NDArray[Any] | None = None,
    ) -> None:
        """Store the object's observation before grasp 0 (see :func:`write_initial_observation`)."""
        if self._closed:
            raise DatasetError(f"{self.root}: writer already closed")
        write_initial_observation(self.stage, points_W, colors, X_WO_estimate, origins_W)

    def close(self) -> Path:
        """Finish writing, mark complete and move the folder into place. Returns the dataset root."""
        if self._closed:
            return self.root
        self._frames.close()
        self._pool.shutdown(wait=True)
        for f in self._pending:
            f.result()  # re-raise any encoding error
        if self.n_frames == 0:
            self.abort()
            raise DatasetError(f"{self.root}: no frames were captured")
        self.meta.n_frames = self.n_frames
        self.meta.complete = True
        self.meta.extra.setdefault("written_at", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        tmp = self.stage / "meta.json.tmp"
        tmp.write_text(json.dumps(self.meta.to_dict(), indent=2), encoding="utf-8")
        tmp.replace(self.stage / "meta.json")
        if self.root.exists():
            shutil.rmtree(self.root)
        self.stage.replace(self.root)
        self._closed = True
        return self.root

    def abort(self) -> None:
        """Drop everything written so far."""
        self._closed = True
        if not self._frames.closed:
            self._frames.close()
        self._pool.shutdown(wait=True, cancel_futures=True)
        shutil.rmtree(self.stage, ignore_errors=True)

    def __enter__(self) -> ScanDatasetWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class ScanDataset:
    """A ScanDataset folder opened for reading; checks what it reads and names the culprit."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: dataset folder does not exist")
        meta_path = self.root / "meta.json"
        if not meta_path.is_file():
            raise DatasetError(f"{meta_path}: missing (not a ScanDataset, or an unfinished one)")
        try:
            self.meta = ScanMeta.from_dict(json.loads(meta_path.read_text(encoding="utf-8")), meta_path)
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{meta_path}: not valid JSON ({exc})") from exc
        self.K = (
            read_matrix(self.root / "cam_K.txt", (3, 3))
            if (self.root / "cam_K.txt").exists()
            else (np.asarray(self.meta.K, dtype=np.float64))
        )
        self.X_WC = np.asarray(self.meta.X_WC, dtype=np.float64)
        self.records = self._read_records()
        n_rgb = len(list((self.root / "rgb").glob("*.png")))
        n_depth = len(list((self.root / "depth").glob("*.png")))
        if not (n_rgb == n_depth == len(self.records)):
            raise DatasetError(
                f"{self.root}: {n_rgb} rgb frames, {n_depth} depth frames and {len(self.records)} "
                "lines in frames.jsonl differ"
            )

    def _read_records(self) -> list[FrameRecord]:
        path = self.root / "frames.jsonl"
        if not path.is_file():
            raise DatasetError(f"{path}: missing")
        out = []
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            if not line.strip():
                continue
            try:
                out.append(FrameRecord(**json.loads(line)))
            except (json.JSONDecodeError, TypeError) as exc:
                raise DatasetError(f"{path}:{lineno}: bad frame record ({exc})") from exc
        return out

    def __len__(self) -> int:
        return len(self.records)

    @property
    def width(self) -> int:
        """Image width (px)."""
        return int(self.meta.width)

    @property
    def height(self) -> int:
        """Image height (px)."""
        return int(self.meta.height)

    def _read_png(self, path: Path, frame: int) -> NDArray[Any]:
        if not path.is_file():
            raise DatasetError(f"{path}: frame {frame} is missing")
        try:
            with Image.open(path) as im:
                arr = np.asarray(im)
        except OSError as exc:
            raise DatasetError(f"{path}: frame {frame} is corrupt ({exc})") from exc
        if arr.shape[:2] != (self.height, self.width):
            raise DatasetError(
                f"{path}: frame {frame} is {arr.shape[1]}x{arr.shape[0]}, expected {self.width}x{self.height}"
            )
        return arr

    def rgb(self, i: int) -> NDArray[np.uint8]:
        """Colour frame ``i``, HxWx3 uint8."""
        arr = self._read_png(self.root / "rgb" / _frame_name(i, "png"), i)
        if arr.ndim == 2:
            arr = np.repeat(arr[..., None], 3, axis=2)
        return np.ascontiguousarray(arr[..., :3]).astype(np.uint8)

    def depth(self, i: int) -> NDArray[np.float32]:
        """Depth frame ``i`` in metres, float32 (0 = invalid)."""
        return png_mm_to_depth(self._read_png(self.root / "depth" / _frame_name(i, "png"), i))

    def mask(self, i: int, kind: str = "masks") -> NDArray[np.uint8]:
        """A mask of frame ``i`` from ``masks``, ``gripper_masks`` or ``ground_truth/masks``..."""
        arr = self._read_png(self.root / kind / _frame_name(i, "png"), i)
        return (
            (arr > 127).astype(np.uint8) * 255
            if arr.ndim == 2
            else (arr[..., 0] > 127).astype(np.uint8) * 255
        )

    def has_ground_truth(self) -> bool:
        """True when the simulator wrote ground truth for every frame."""
        return len(list((self.root / "ground_truth/ob_in_world").glob("*.txt"))) == len(self)

    def gt_X_WO(self, i: int) -> NDArray[np.float64]:
        """True object pose of frame ``i`` (simulator only; for tests and bench/)."""
        return read_matrix(self.root / "ground_truth/ob_in_world" / _frame_name(i, "txt"), (4, 4))

    def ob_in_cam(self, i: int) -> NDArray[np.float64]:
        """Tracked ``X_CO`` of frame ``i`` written by recon."""
        return read_matrix(self.root / "ob_in_cam" / _frame_name(i, "txt"), (4, 4))

    def frames(self) -> Iterator[tuple[FrameRecord, NDArray[np.uint8], NDArray[np.float32]]]:
        """Iterate (record, rgb, depth) over all frames."""
        for rec in self.records:
            yield rec, self.rgb(rec.index), self.depth(rec.index)

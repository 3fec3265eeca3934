"""The confidence map in the scan loop: online updates during displays and regrasp choice.

:class:`CoverageTracker` owns one object's :class:`~robot.coverage.ConfidenceMap`. During
a display it updates the map with every captured frame, using the pose the robot knows
(``X_WO = X_WG(q) @ X_GO`` from kinematics and the grasp) and the gripper mask projected
from the gripper's geometry (Alg. 1). Between grasps it predicts, for many candidate
grasps at once, how much each would add (Alg. 2) and picks the best by eq. 4.19
(Method 2.5). Units: m, rad; poses in the world W, the map frame M is the object frame
at initialisation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robot.cell import CameraInfo
from robot.coverage import ConfidenceMap, CoverageConfig, FrameGain
from robot.coverage_predict import DisplayModel, GraspPrediction, gripper_mask_from_geometry
from robot.events import Event, EventSink, SlipDetected
from robot.gripper import WSG50, GripperGeometry
from robot.inhand_registration import InHandConfig, InHandResult, align_in_hand, observed_points_G
from robot.pointcloud import PointCloud
from robot.transforms import invert


@dataclass
class CoverageUpdated(Event):
    """The confidence map changed: observed fraction (eq. 4.17) and, every few frames, the voxels."""

    observed_fraction: float
    grasp_index: int
    positions_W: NDArray[np.float64] | None = None
    confidence: NDArray[np.float64] | None = None


@dataclass
class RegraspConfig:
    """Method 2.5: extra grasps while the map says surface is unseen."""

    enabled: bool = True
    """Run the regrasp loop after the pair."""
    max_display_grasps: int = 4
    """Display grasps in all, the pair included (the grasp budget)."""
    min_predicted_gain: float = 0.005
    """Candidates predicted to add less than this fraction are not worth a regrasp."""
    bottom_display_tilts_deg: tuple[float, ...] = (25.0, 50.0)
    """Regrasp candidates that approach from above are also predicted (and may be shown) with the
    approach pointing toward the display camera, tilted down by these angles (deg; empty: off). The
    camera looks down, so their default display (approach down, turning about the vertical) never
    shows the object's bottom; pointing at the camera level or up is out of the arm's reach there."""
    max_failed_regrasps: int = 2
    """Regrasps whose pick did not hold (nothing recorded) are replanned without them this often."""
    max_display_checks: int = 40
    """Regrasps whose display pose is checked for IK, best predicted first."""
    publish_every: int = 10
    """Attach voxel arrays to every n-th CoverageUpdated event."""
    slip_detection: bool = False
    """Watch each display frame's depth consistency for slips (below). Off by default: in the twin the
    consistency of correct grasps of round objects (bottle) is only 0.4-0.6 with this statistic, so
    it took back good credit; the box and the synthetic tests separate well (0.9-1.0 vs < 0.5)."""
    slip_consistency: float = 0.5
    """A display frame whose depth agrees with the map at the assumed pose on fewer than this share of
    its checked rays is inconsistent (:attr:`robot.coverage.FrameGain.depth_consistency`)."""
    slip_frames: int = 15
    """This many inconsistent frames in a row mean the object slipped: the credit since the last
    consistent frame is taken back and the rest of that display adds nothing (the pose is unknown);
    the regrasp loop re-observes and registers the object before its next grasp."""
    slip_min_rays: int = 50
    """Frames with fewer checked rays say nothing about a slip."""
    coverage: CoverageConfig = field(default_factory=CoverageConfig)
    """The confidence map."""
    model_every: int = 8
    """Every n-th display frame adds its object points (in O, at the measured ``X_GO``) to the
    object model the regrasp loop registers the re-observed object against (0: no model)."""
    model_voxel_m: float = 0.003
    """Voxel edge of that model (m)."""
    inhand: InHandConfig = field(default_factory=InHandConfig)
    """Each display grasp's ``X_GO`` corrected from its first frames against the map
    (:mod:`robot.inhand_registration`) before they update it."""


_Pending = tuple[NDArray[np.float32], float, NDArray[np.float64], float, int, NDArray[np.uint8]]
"""A display frame buffered until its grasp's in-hand alignment: depth, time, X_WG, opening, grasp
index and the gripper mask (rasterised once, used by the alignment and by the map update)."""


class CoverageTracker:
    """One object's confidence map and its history."""

    def __init__(
        self,
        cloud: PointCloud,
        X_WO0: NDArray[np.float64],
        camera: CameraInfo,
        config: RegraspConfig,
        sink: EventSink,
        name: str,
        geometry: GripperGeometry = WSG50,
    ) -> None:
        self.config = config
        self.camera = camera
        self.geometry = geometry
        self.sink = sink
        self.name = name
        self.map = ConfidenceMap.from_cloud(cloud.points, cloud.normals, X_WO0, config.coverage)
        self.history: list[tuple[float, float]] = [(0.0, 0.0)]
        """(cell time s, observed fraction) after each update."""
        self._frames = 0
        self.observed_after_pair: float | None = None
        self._checkpoint = self.map.confidence.copy()
        self._inconsistent = 0
        self.slipped_grasps: set[int] = set()
        """Display grasps during which a slip was detected."""
        self.alignments: dict[int, InHandResult] = {}
        """Per display grasp: the in-hand correction of its ``X_GO`` (accepted or not)."""
        self._model: list[NDArray[np.float64]] = []
        self._pending: list[_Pending] = []
        self._pending_X_GO = np.eye(4)

    @property
    def observed(self) -> float:
        """Observed fraction now (eq. 4.17)."""
        return self.map.observed_fraction()

    def fully_seen(self) -> bool:
        """Eq. 4.17 holds."""
        return self.map.is_fully_seen()

    def update(
        self,
        depth_m: NDArray[np.float32],
        time_s: float,
        X_WG: NDArray[np.float64],
        X_GO: NDArray[np.float64],
        opening_m: float,
        grasp_index: int,
    ) -> float:
        """Alg. 1 for one display frame, with the robot's pose knowledge; returns the observed fraction.

        With in-hand alignment on, the first :attr:`InHandConfig.frames` frames of a grasp wait
        until its ``X_GO`` is corrected from them (:meth:`grasp_offset`), then all use the result."""
        if self.config.inhand.enabled and grasp_index not in self.alignments:
            X = np.asarray(X_WG, dtype=np.float64)
            self._pending.append((depth_m, time_s, X, opening_m, grasp_index, self._mask(X, opening_m)))
            self._pending_X_GO = np.asarray(X_GO, dtype=np.float64)
            if len(self._pending) >= self.config.inhand.frames:
                self.finish_grasp(grasp_index)
            return self.observed
        return self._apply(
            depth_m, time_s, X_WG, self.grasp_offset(grasp_index, X_GO), opening_m, grasp_index
        )

    def grasp_offset(self, grasp_index: int, X_GO: NDArray[np.float64]) -> NDArray[np.float64]:
        """``X_GO`` of the grasp as the map uses it: the in-hand correction when one was accepted."""
        res = self.alignments.get(grasp_index)
        return res.X_GO if res is not None and res.accepted else np.asarray(X_GO, dtype=np.float64)

    def finish_grasp(self, grasp_index: int) -> InHandResult | None:
        """Correct the grasp's ``X_GO`` from the buffered frames and apply them (also when the display
        ended with fewer frames than configured). None when nothing was buffered."""
        frames = [f for f in self._pending if f[4] == grasp_index]
        self._pending = []
        if not frames:
            return self.alignments.get(grasp_index)
        res = self._align(frames, self._pending_X_GO)
        self.alignments[grasp_index] = res
        for depth, t, X_WG, opening, k, mask in frames:
            self._apply(depth, t, X_WG, res.X_GO, opening, k, mask)
        return res

    def _mask(self, X_WG: NDArray[np.float64], opening_m: float) -> NDArray[np.uint8]:
        cam = self.camera
        return gripper_mask_from_geometry(
            cam.K, cam.X_WC, X_WG, self.geometry, opening_m, (cam.height, cam.width), dilate_px=3.0
        )

    def _align(
        self,
        frames: list[_Pending],
        X_GO: NDArray[np.float64],
    ) -> InHandResult:
        cfg, cam = self.config.inhand, self.camera
        pts_M = self.map.positions_M
        centre_M = pts_M.mean(axis=0)
        radius = float(np.linalg.norm(pts_M - centre_M, axis=1).max()) + cfg.crop_margin_m
        centre_G = X_GO[:3, :3] @ centre_M + X_GO[:3, 3]
        P = [
            observed_points_G(depth, cam.K, cam.X_WC, X_WG, mask, centre_G, radius, cfg.pixel_step)
            for depth, _, X_WG, _, _, mask in frames[:: max(cfg.frame_step, 1)]
        ]
        return align_in_hand(np.vstack(P), pts_M, self.map.normals_M, X_GO, cfg)

    def _apply(
        self,
        depth_m: NDArray[np.float32],
        time_s: float,
        X_WG: NDArray[np.float64],
        X_GO: NDArray[np.float64],
        opening_m: float,
        grasp_index: int,
        mask: NDArray[np.uint8] | None = None,
    ) -> float:
        cam = self.camera
        mask = self._mask(X_WG, opening_m) if mask is None else mask
        X_WO = X_WG @ X_GO
        if grasp_index not in self.slipped_grasps:
            gain = self.map.update(depth_m, cam.K, cam.X_WC, X_WO, mask, (cam.height, cam.width))
            self._watch_slip(gain, time_s, grasp_index)
            if self.config.model_every > 0 and self._frames % self.config.model_every == 0:
                self._add_to_model(depth_m, X_WG, X_GO, mask)
        frac = self.observed
        self.history.append((time_s, frac))
        self._frames += 1
        publish = self._frames % max(self.config.publish_every, 1) == 0
        arrays = self.map.to_arrays(X_WO) if publish else None
        self.sink(
            CoverageUpdated(
                self.name,
                time_s,
                frac,
                grasp_index,
                None if arrays is None else arrays.positions_W,
                None if arrays is None else arrays.confidence,
            )
        )
        return frac

    def _add_to_model(
        self,
        depth_m: NDArray[np.float32],
        X_WG: NDArray[np.float64],
        X_GO: NDArray[np.float64],
        mask: NDArray[np.uint8],
    ) -> None:
        pts_M = self.map.positions_M
        centre_M = pts_M.mean(axis=0)
        radius = float(np.linalg.norm(pts_M - centre_M, axis=1).max()) + 0.01
        cam = self.camera
        p_G = observed_points_G(
            depth_m, cam.K, cam.X_WC, X_WG, mask, X_GO[:3, :3] @ centre_M + X_GO[:3, 3], radius, 3
        )
        self._model.append(p_G @ invert(X_GO)[:3, :3].T + invert(X_GO)[:3, 3])

    def model_points(self) -> NDArray[np.float64]:
        """The object as the displays saw it, in O (m; one point per ``model_voxel_m`` voxel), at
        the measured grasp offsets; the stage cloud's voxels while no display frame was added."""
        if not self._model:
            return self.map.positions_M.copy()
        P = np.vstack([self.map.positions_M[~self.map.is_bottom], *self._model])
        _, first = np.unique(
            np.floor(P / self.config.model_voxel_m).astype(np.int64), axis=0, return_index=True
        )
        return P[np.sort(first)]

    def _watch_slip(self, gain: FrameGain, time_s: float, grasp_index: int) -> None:
        """Detect a slip from the depth consistency; take back the credit of the slipped frames."""
        cfg = self.config
        c = gain.depth_consistency
        if not cfg.slip_detection or c is None or gain.n_depth_checked < cfg.slip_min_rays:
            return
        if c >= cfg.slip_consistency:
            self._inconsistent = 0
            self._checkpoint = self.map.confidence.copy()
            return
        self._inconsistent += 1
        if self._inconsistent < cfg.slip_frames:
            return
        taken_back = float(self.map.observed_fraction())
        self.map.confidence = self._checkpoint.copy()
        self.slipped_grasps.add(grasp_index)
        self._inconsistent = 0
        self.sink(SlipDetected(self.name, time_s, grasp_index, c, taken_back - self.map.observed_fraction()))

    def display_model(
        self, approach_W: NDArray[np.float64], display_point_W: NDArray[np.float64]
    ) -> DisplayModel:
        """How a grasp with this display approach is shown to the camera."""
        cam = self.camera
        return DisplayModel.with_approach(
            cam.X_WC, cam.K, (cam.height, cam.width), display_point_W, approach_W, self.geometry
        )

    def predict(
        self,
        X_WG: NDArray[np.float64],
        X_WO_now: NDArray[np.float64],
        individual_cost: NDArray[np.float64],
        display_approach: NDArray[np.float64],
        display_point_W: NDArray[np.float64],
    ) -> GraspPrediction:
        """Alg. 2 for candidates (n, 4, 4) in W on the object now at ``X_WO_now``; candidates sharing a
        display approach (rows of ``display_approach``) are predicted together."""
        X_MG = np.einsum("ij,njk->nik", invert(X_WO_now), X_WG)
        n = len(X_WG)
        delta = np.zeros(n)
        cost4_19 = np.zeros(n)
        keys = [tuple(np.round(a, 3)) for a in display_approach]
        for key in sorted(set(keys)):
            idx = np.array([i for i, k in enumerate(keys) if k == key])
            pred = self.map.predict_gain(
                X_MG[idx], self.display_model(np.asarray(key), display_point_W), individual_cost[idx]
            )
            delta[idx] = pred.delta_observed
            cost4_19[idx] = pred.additional_cost
        return GraspPrediction(
            self.observed,
            self.observed + delta,
            delta,
            cost4_19 - individual_cost,
            individual_cost,
            cost4_19,
            np.zeros(n),
        )

    def summary(self) -> dict[str, Any]:
        """Figures for the dataset's meta.json."""
        patch = self.map.largest_unobserved_patch()
        return {
            "observed_after_pair": self.observed_after_pair,
            "observed_final": self.observed,
            "fully_seen": self.fully_seen(),
            "n_voxels": int(self.map.n_voxels),
            "voxel_size_m": float(self.map.config.voxel_size_m),
            "history": [
                [round(t, 3), round(f, 4)] for t, f in self.history[:: max(len(self.history) // 200, 1)]
            ],
            "largest_unobserved_patch": None
            if patch is None
            else {
                "n_voxels": patch.n_voxels,
                "area_m2": patch.area_m2,
                "centroid_M": patch.centroid_M.tolist(),
                "mean_normal_M": patch.mean_normal_M.tolist(),
            },
        }

    def save(self, folder: Path, filename: str = "coverage.npz") -> Path:
        """Write the map (positions, normals, confidences) as ``filename`` in ``folder``."""
        path = folder / filename
        self.map.save(path)
        return path

"""Offscreen rendering of the named MuJoCo cameras: RGB, metric depth and body segmentation.

One pass with MuJoCo's segmentation colouring gives body ids and the depth buffer, a
second normal pass gives colour; the scene is updated once for both. Shadows,
reflections and multisampling are off (``vis.quality.offsamples = 0``), which is what
makes 640x480 RGB + depth + segmentation run at interactive rates (see DESIGN.md).

Camera conventions: MuJoCo cameras look along their -z with +y up; :func:`camera_pose`
returns ``X_WC`` in the OpenCV convention (x right, y down, z forward). Intrinsics
assume square pixels and the principal point at the image centre, with pixel centres
at integer coordinates: ``cx = (W - 1) / 2``, ``cy = (H - 1) / 2``.

Needs an OpenGL backend: set ``MUJOCO_GL=egl`` (headless) before importing mujoco.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
from numpy.typing import NDArray

from robot.cell import CameraInfo
from robot.errors import UnknownNameError

_FLIP_YZ = np.diag([1.0, -1.0, -1.0])


@dataclass
class RenderOutput:
    """What one camera sees (arrays HxW, row 0 at the top of the image)."""

    rgb: NDArray[np.uint8] | None
    """HxWx3 uint8 RGB, or None when not requested."""
    depth_m: NDArray[np.float32] | None
    """HxW float32 depth along the optical axis (m); 0 on background / beyond the far plane."""
    body_ids: NDArray[np.int32] | None
    """HxW int32 MuJoCo body id of the geom seen at each pixel; -1 on background."""


def camera_id(model: mujoco.MjModel, camera: str) -> int:
    """MuJoCo id of the camera named ``camera``; raises :class:`UnknownNameError`."""
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cid < 0:
        raise UnknownNameError(f"no camera named {camera!r}")
    return int(cid)


def camera_intrinsics(model: mujoco.MjModel, camera: str, width: int, height: int) -> NDArray[np.float64]:
    """3x3 OpenCV intrinsics of a MuJoCo camera rendered at ``width`` x ``height`` pixels."""
    cid = camera_id(model, camera)
    f = (height / 2.0) / np.tan(np.radians(float(model.cam_fovy[cid])) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def camera_pose(model: mujoco.MjModel, data: mujoco.MjData, camera: str) -> NDArray[np.float64]:
    """``X_WC`` (4x4, OpenCV camera frame) of a camera from ``data`` (after kinematics)."""
    cid = camera_id(model, camera)
    X = np.eye(4)
    X[:3, :3] = data.cam_xmat[cid].reshape(3, 3) @ _FLIP_YZ
    X[:3, 3] = data.cam_xpos[cid]
    return X


def camera_info(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    camera: str,
    depth_min_m: float = 0.16,
    depth_max_m: float = 3.0,
) -> CameraInfo:
    """:class:`CameraInfo` of a camera at its model resolution (640x480 when not set)."""
    cid = camera_id(model, camera)
    res = model.cam_resolution[cid]
    width, height = (int(res[0]), int(res[1])) if res[0] > 1 and res[1] > 1 else (640, 480)
    return CameraInfo(
        name=camera,
        width=width,
        height=height,
        K=camera_intrinsics(model, camera, width, height),
        X_WC=camera_pose(model, data, camera),
        depth_min_m=depth_min_m,
        depth_max_m=depth_max_m,
    )


class Renderer:
    """Renders named cameras of one model. Not thread-safe; one OpenGL context each."""

    def __init__(
        self, model: mujoco.MjModel, width: int = 640, height: int = 480, max_geom: int = 2000
    ) -> None:
        """Create the GL context (``width`` x ``height`` px) and upload ``model``'s meshes/textures."""
        from mujoco.rendering.classic.gl_context import GLContext

        self.width, self.height = int(width), int(height)
        self._gl = GLContext(self.width, self.height)
        self._gl.make_current()
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._option = mujoco.MjvOption()
        for group in range(6):  # render groups 0-2 (visuals), hide 3-5 (collision geoms, sites)
            self._option.geomgroup[group] = 1 if group <= 2 else 0
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._max_geom = max_geom
        self._ctx: mujoco.MjrContext | None = None
        self.set_model(model)

    def set_model(self, model: mujoco.MjModel) -> None:
        """Switch to a (re)compiled model; re-uploads its assets to the GPU."""
        if model.vis.global_.offwidth < self.width or model.vis.global_.offheight < self.height:
            raise ValueError("model offscreen buffer is smaller than the render size")
        self._gl.make_current()
        if self._ctx is not None:
            self._ctx.free()
        self.model = model
        self._scene = mujoco.MjvScene(model, maxgeom=self._max_geom)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._ids = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._depth = np.empty((self.height, self.width), dtype=np.float32)

    def render(
        self,
        data: mujoco.MjData,
        camera: str,
        rgb: bool = True,
        depth: bool = True,
        segmentation: bool = True,
    ) -> RenderOutput:
        """Render ``camera`` in the state ``data`` (kinematics must be current)."""
        assert self._ctx is not None
        self._gl.make_current()
        self._camera.fixedcamid = camera_id(self.model, camera)
        scn = self._scene
        mujoco.mjv_updateScene(
            self.model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, scn
        )
        depth_m: NDArray[np.float32] | None = None
        body_ids: NDArray[np.int32] | None = None
        rgb_out: NDArray[np.uint8] | None = None
        if segmentation:
            # Pass 1: segment colours (geom ids) and the depth buffer.
            scn.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
            scn.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
            mujoco.mjr_render(self._rect, scn, self._ctx)
            scn.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
            scn.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
            mujoco.mjr_readPixels(self._ids, self._depth if depth else None, self._rect, self._ctx)
            ids = self._ids[::-1].astype(np.int32)
            seg = ids[..., 0] | (ids[..., 1] << 8) | (ids[..., 2] << 16)  # segid + 1, 0 = background
            lut = np.full(scn.ngeom + 2, -1, dtype=np.int32)
            geom_body = self.model.geom_bodyid
            for k in range(scn.ngeom):
                g = scn.geoms[k]
                if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.segid + 1 < len(lut):
                    lut[g.segid + 1] = geom_body[g.objid]
            body_ids = lut[np.clip(seg, 0, len(lut) - 1)]
            if depth:
                depth_m = self._linear_depth(self._depth[::-1])
                depth_m[seg == 0] = 0.0
        if rgb or (depth and depth_m is None):
            # Pass 2 (or the only pass): colour, and the depth buffer when pass 1 did not run.
            mujoco.mjr_render(self._rect, scn, self._ctx)
            want_depth = depth and depth_m is None
            mujoco.mjr_readPixels(self._rgb, self._depth if want_depth else None, self._rect, self._ctx)
            if rgb:
                rgb_out = np.ascontiguousarray(self._rgb[::-1])
            if want_depth:
                depth_m = self._linear_depth(self._depth[::-1])
        return RenderOutput(rgb=rgb_out, depth_m=depth_m, body_ids=body_ids)

    def _linear_depth(self, z_buffer: NDArray[np.float32]) -> NDArray[np.float32]:
        """Metric depth (m) from MuJoCo's reversed-Z depth buffer (1 = near, 0 = far)."""
        extent = self.model.stat.extent
        near = self.model.vis.map.znear * extent
        far = self.model.vis.map.zfar * extent
        c = np.float32(near / (far - near))  # reversed Z: z_buffer = (near / z) * (far - z) / (far - near)
        d = np.float32(far * near / (far - near))
        z = d / (z_buffer + c)
        z[z_buffer <= 0] = 0.0  # cleared to the far plane: nothing there
        z[z >= 0.999 * far] = 0.0
        return z

    def close(self) -> None:
        """Free the GPU resources and the GL context."""
        if self._ctx is not None:
            self._gl.make_current()
            self._ctx.free()
            self._ctx = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None  # type: ignore[assignment]

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""Fast offscreen rendering of MuJoCo scenes for batches of environments.

One OpenGL context, one ``MjrContext`` and one ``MjvScene`` serve a whole batch: the
scene of env i is built from env i's own model and data (``mjv_updateScene``), and
drawn with GPU-side meshes uploaded once (all envs of a task load the same XML, so
their meshes are the same). Shadows, reflections, skybox and multisampling are off and
the offscreen buffer is sized to the image.

On these CPU-only machines OpenGL is Mesa's software rasteriser, whose cost is
dominated by vertex work: the Sawyer arm's meshes have ~67k triangles. Meshes above
``mesh_max_faces`` triangles are therefore simplified for rendering only (quadric
decimation with ``fast-simplification``); physics, contacts and inertia keep the
original meshes. The simplified vertices stay in the original mesh frame, so every geom
is drawn exactly where the physics puts it. At 64x64 pixels the difference is not
visible, and rendering is ~3x faster.

Headless machines: MUJOCO_GL defaults to ``egl`` when there is no DISPLAY.
"""

from __future__ import annotations

import atexit
import copy
import logging
import weakref
from typing import Sequence, cast

import mujoco  # noqa: E402  (after eventsae.envs.gl)
import numpy as np

from eventsae.envs.base import CameraConfig  # noqa: E402
from eventsae.envs.gl import gl_backend  # sets MUJOCO_GL before mujoco is imported

log = logging.getLogger(__name__)

_GL_HINT = (
    "headless machines need EGL (Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) "
    "or OSMesa (MUJOCO_GL=osmesa, apt-get install libosmesa6); with a display use MUJOCO_GL=glfw"
)


def _gl_context(width: int, height: int):
    backend = gl_backend()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        elif backend in ("glfw", "glx", "enable", "enabled", "on", "true", "1"):
            from mujoco.glfw import GLContext
        else:
            raise RuntimeError(f"unsupported MUJOCO_GL={backend!r}; use egl, osmesa or glfw")
        return GLContext(width, height)
    except Exception as exc:  # the GL libraries raise many kinds of errors
        raise RuntimeError(f"cannot create an OpenGL context with MUJOCO_GL={backend!r} ({exc!r}); {_GL_HINT}") from exc


_LIVE: "weakref.WeakSet[BatchRenderer]" = weakref.WeakSet()
_HOOKED = False


def _close_all() -> None:
    for r in list(_LIVE):
        try:
            r.close()
        except Exception:  # interpreter shutdown: the GL display may already be gone
            pass


def _register_close_all() -> None:
    # Registered once the GL module (mujoco.egl, imported lazily by _gl_context) has
    # registered its own atexit hook, so this one runs first: contexts are freed while the
    # EGL display still exists (otherwise interpreter exit prints EGL errors).
    global _HOOKED
    if not _HOOKED:
        atexit.register(_close_all)
        _HOOKED = True


_DECIMATED: dict[tuple[str, int], list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]] = {}


def _simplified_meshes(model: mujoco.MjModel, key: str, max_faces: int):
    """[(mesh id, vertices [V,3], faces [F,3], vertex normals [V,3])] for meshes above max_faces."""
    cache_key = (key, max_faces)
    if cache_key in _DECIMATED:
        return _DECIMATED[cache_key]
    import fast_simplification

    out = []
    for i in range(model.nmesh):
        nf = int(model.mesh_facenum[i])
        if nf <= max_faces or model.mesh_texcoordadr[i] >= 0:
            continue
        va, nv, fa = int(model.mesh_vertadr[i]), int(model.mesh_vertnum[i]), int(model.mesh_faceadr[i])
        verts = model.mesh_vert[va:va + nv].astype(np.float64)
        faces = model.mesh_face[fa:fa + nf].astype(np.int64)
        # without return_collapses, simplify returns (points, triangles); its annotation covers both forms
        v2, f2 = cast("tuple[np.ndarray, np.ndarray]", fast_simplification.simplify(verts, faces, target_count=max_faces))
        f2 = np.asarray(f2, np.int32)
        fn = np.cross(v2[f2[:, 1]] - v2[f2[:, 0]], v2[f2[:, 2]] - v2[f2[:, 0]])  # area-weighted
        normals = np.zeros_like(v2)
        for k in range(3):
            np.add.at(normals, f2[:, k], fn)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        out.append((i, v2.astype(np.float32), f2, normals.astype(np.float32)))
    _DECIMATED[cache_key] = out
    return out


def render_model(model: mujoco.MjModel, key: str, max_faces: int | None, size: int) -> mujoco.MjModel:
    """A copy of ``model`` for uploading to the GL context: offscreen buffer ``size``, no
    multisampling, meshes above ``max_faces`` triangles simplified in place (same mesh
    frame, fewer vertices/faces; the arrays keep their length, the counts shrink)."""
    rm = copy.deepcopy(model)
    rm.vis.global_.offwidth = max(size, 1)
    rm.vis.global_.offheight = max(size, 1)
    rm.vis.quality.offsamples = 0
    if max_faces is not None:
        for i, v, f, n in _simplified_meshes(model, key, max_faces):
            va, fa, na = int(rm.mesh_vertadr[i]), int(rm.mesh_faceadr[i]), int(rm.mesh_normaladr[i])
            rm.mesh_vert[va:va + len(v)] = v
            rm.mesh_vertnum[i] = len(v)
            rm.mesh_normal[na:na + len(n)] = n
            rm.mesh_normalnum[i] = len(n)
            rm.mesh_face[fa:fa + len(f)] = f
            rm.mesh_facenormal[fa:fa + len(f)] = f  # one normal per vertex, same indices
            rm.mesh_facenum[i] = len(f)
    return rm


def _free_camera_frame(cam: CameraConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(position, right, up, forward) of MuJoCo's free camera for ``cam`` (world frame)."""
    az, el = np.deg2rad(cam.azimuth), np.deg2rad(cam.elevation)
    forward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    up = np.array([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)])
    right = np.cross(forward, up)
    pos = np.asarray(cam.lookat, np.float64) - cam.distance * forward
    return pos, right, up, forward


class BatchRenderer:
    """Renders env i of a batch (its model and data) into uint8 [size, size, 3], upright."""

    def __init__(self, model: mujoco.MjModel, size: int, camera: CameraConfig, *, key: str,
                 mesh_max_faces: int | None = 1000, geom_groups: Sequence[int] | None = None):
        """``geom_groups``: the geom groups drawn (None: MuJoCo's default, groups 0-2); robosuite scenes
        draw (1, 2), leaving out the collision geoms of group 0."""
        self.size = int(size)
        self.camera = camera
        self._closed = False
        rm = render_model(model, key, mesh_max_faces, self.size)
        self._gl = _gl_context(self.size, self.size)
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(rm, mujoco.mjtFontScale.mjFONTSCALE_50)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        if self._ctx.offWidth < self.size or self._ctx.offHeight < self.size:
            raise RuntimeError(f"offscreen buffer {self._ctx.offWidth}x{self._ctx.offHeight} smaller than {self.size}")
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 4 * (model.ngeom + model.nsite)))
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
            self._scene.flags[flag] = 0
        self._opt = mujoco.MjvOption()
        if geom_groups is not None:
            self._opt.geomgroup[:] = [1 if g in set(geom_groups) else 0 for g in range(len(self._opt.geomgroup))]
        self._cam = mujoco.MjvCamera()
        if camera.name is None:
            self._cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            self._cam.lookat[:] = camera.lookat
            self._cam.distance = camera.distance
            self._cam.azimuth = camera.azimuth
            self._cam.elevation = camera.elevation
        else:
            cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera.name)
            if cam_id < 0:
                names = [model.camera(k).name for k in range(model.ncam)]
                raise ValueError(f"camera {camera.name!r} not in the model; valid: {names}")
            self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            self._cam.fixedcamid = cam_id
        self._rect = mujoco.MjrRect(0, 0, self.size, self.size)
        self._buf = np.empty((self.size, self.size, 3), np.uint8)
        self.fovy = float(model.vis.global_.fovy if camera.name is None else model.cam_fovy[self._cam.fixedcamid])
        _LIVE.add(self)
        _register_close_all()

    def render(self, model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray,
               markers: Sequence[tuple[np.ndarray, float, Sequence[float]]] = ()) -> np.ndarray:
        """Draw ``data`` into ``out`` (uint8 [size, size, 3]); ``markers``: (xyz, radius, rgba)
        spheres drawn unlit on top of the scene."""
        if self._closed:
            raise RuntimeError("renderer is closed")
        self._gl.make_current()
        mujoco.mjv_updateScene(model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        for pos, radius, rgba in markers:
            if self._scene.ngeom >= self._scene.maxgeom:
                raise RuntimeError("scene is full; cannot add markers")
            g = self._scene.geoms[self._scene.ngeom]
            mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_SPHERE, np.array([radius, 0, 0], np.float64),
                                np.asarray(pos, np.float64), np.eye(3).ravel(), np.asarray(rgba, np.float32))
            g.emission = 1.0
            self._scene.ngeom += 1
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(self._buf, None, self._rect, self._ctx)
        img = self._buf[::-1]  # OpenGL rows start at the bottom
        if self.camera.rotate_180:
            img = img[::-1, ::-1]
        if self.camera.flip_vertical:
            img = img[::-1]
        out[...] = img
        return out

    def project(self, points: np.ndarray, data: mujoco.MjData | None = None) -> np.ndarray:
        """World points [..., 3] -> continuous pixel coordinates [..., 2] as (column, row) of the
        returned image (pixel (r, c) covers [c, c+1) x [r, r+1)); NaN for points behind the camera."""
        p = np.asarray(points, np.float64)
        if self.camera.name is None:
            pos, right, up, forward = _free_camera_frame(self.camera)
        else:
            if data is None:
                raise ValueError("projecting through a named camera needs the env's data")
            k = self._cam.fixedcamid
            pos = np.asarray(data.cam_xpos[k], np.float64)
            xmat = np.asarray(data.cam_xmat[k], np.float64).reshape(3, 3)
            right, up, forward = xmat[:, 0], xmat[:, 1], -xmat[:, 2]
        d = p - pos
        xc, yc, zc = d @ right, d @ up, d @ forward
        f = (self.size / 2) / np.tan(np.deg2rad(self.fovy) / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            col = self.size / 2 + f * xc / zc
            row = self.size / 2 - f * yc / zc
        out = np.stack([col, row], -1)
        out[zc <= 0] = np.nan
        if self.camera.rotate_180:
            out = self.size - out
        if self.camera.flip_vertical:
            out[..., 1] = self.size - out[..., 1]
        return out

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._gl.make_current()
            self._ctx.free()
        finally:
            self._gl.free()
        _LIVE.discard(self)

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL libraries may already be gone
            pass

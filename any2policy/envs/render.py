"""Offscreen RGB-D rendering of MuJoCo cameras, one GL context per environment.

Why not ``mujoco.Renderer`` or gymnasium's renderer: we need RGB *and* depth of the same camera from
one ``mjr_render`` (half the cost of two renders), and we need each environment to own its GL context
and make it current before every render. With OSMesa every context created in a process is a
different framebuffer, and a renderer that does not switch contexts silently draws through the last
one created (measured: wrong images, no error, see ``docs/environment.md``).

One shortcut a CPU renderer needs: Meta-World's Sawyer meshes have ~68k triangles, and on llvmpipe their
vertex work is nearly all of a frame (measured at 128x128: 17 ms per scene render, 1.6 ms with no geoms
drawn). :func:`simplify_render_meshes` gives the renderer at most ``mesh_faces`` triangles per mesh
(default 800: 4.9 ms, the mean image change 0.6 grey levels). It rewrites only the triangle lists that
rendering reads; vertices, normals, convex hulls and every physics quantity are left alone, so the
simulation is bit-identical (tested).

Two corrections a real RGB-D driver would also make:

* Upright images. Meta-World's ``corner*`` cameras are defined with their image "up" axis pointing
  down in the world, so they render rolled by 180 degrees. :func:`make_cameras_upright` rotates such
  cameras 180 degrees about their optical axis *in the model*, so the image, the intrinsics and the
  camera frame stay consistent (a flip of the pixels alone would leave the camera frame rolled).
* Metric depth. OpenGL's depth buffer is a non-linear (here reversed-Z) value in [0, 1];
  :func:`zbuffer_to_metres` turns it into distance along the optical axis in metres using the
  model's clip planes (``vis.map.znear/zfar`` times ``stat.extent``), as a depth camera reports it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from any2policy.common.mujoco_setup import fast_cpu_visuals, setup_mujoco

setup_mujoco()  # must run before mujoco / metaworld are imported (MUJOCO_GL, torch._dynamo order)
import mujoco


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of two (w, x, y, z) quaternions."""
    out = np.empty(4)
    mujoco.mju_mulQuat(out, np.asarray(a, np.float64), np.asarray(b, np.float64))
    return out


def camera_up_in_world(model: mujoco.MjModel, data: mujoco.MjData, cam_id: int) -> np.ndarray:
    """The world direction of the image's "up" (camera +y axis), [3]."""
    return data.cam_xmat[cam_id].reshape(3, 3)[:, 1].copy()


def make_cameras_upright(model: mujoco.MjModel, data: mujoco.MjData, names: list[str]) -> list[str]:
    """Roll every fixed camera in `names` whose image up-axis points below the horizon by 180 degrees.

    Only world-fixed cameras are touched (tracking cameras on the robot legitimately look down).
    Returns the names of the cameras that were corrected. Needs ``mj_forward`` to have run.
    """
    fixed: list[str] = []
    roll_180_about_z = np.array([0.0, 0.0, 0.0, 1.0])  # (w, x, y, z): 180 deg about the optical axis
    for name in names:
        cid = model.camera(name).id
        if model.cam_bodyid[cid] != 0 or model.cam_mode[cid] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
            continue
        if camera_up_in_world(model, data, cid)[2] < 0:
            model.cam_quat[cid] = _quat_mul(model.cam_quat[cid], roll_180_about_z)
            fixed.append(name)
    if fixed:
        mujoco.mj_forward(model, data)
    return fixed


def aim_camera(model: mujoco.MjModel, data: mujoco.MjData, name: str, eye, target, fovy: float) -> None:
    """Place world-fixed camera `name` at `eye` (m, world), looking at `target`, image up towards +z,
    with vertical field of view `fovy` (degrees). MuJoCo cameras look along their -z axis, y up."""
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    back = eye - target
    back /= np.linalg.norm(back)  # the camera's +z (it looks along -z)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([right, up, back], 1).ravel())  # columns: the camera's x, y, z in world
    cid = model.camera(name).id
    model.cam_pos[cid], model.cam_quat[cid], model.cam_fovy[cid] = eye, quat, fovy
    mujoco.mj_forward(model, data)


def intrinsics(model: mujoco.MjModel, cam_name: str, width: int, height: int) -> np.ndarray:
    """Pinhole K [3, 3] of a MuJoCo camera rendered at width x height.

    MuJoCo's ``fovy`` is the full vertical field of view in degrees and pixels are square, so
    f = (H / 2) / tan(fovy / 2) for both axes. The principal point is the image centre in the ROS
    convention where pixel (0, 0)'s centre has coordinates (0, 0): c = (size - 1) / 2.
    """
    fovy = np.deg2rad(model.cam_fovy[model.camera(cam_name).id])
    f = 0.5 * height / np.tan(0.5 * fovy)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def zbuffer_to_metres(zbuf: np.ndarray, model: mujoco.MjModel) -> np.ndarray:
    """Reversed-Z depth buffer [H, W] in [0, 1] (1 = near plane, 0 = far plane) -> metres along the axis.

    With near n and far f, reversed-Z stores d = n (f - z) / (z (f - n)); solving for z gives
    z = n f / (n + d (f - n)). Far-plane pixels (d = 0, nothing hit) become 0 = "no return", the
    convention of ROS depth images.
    """
    extent = model.stat.extent
    near, far = model.vis.map.znear * extent, model.vis.map.zfar * extent
    d = zbuf.astype(np.float64)
    z = near * far / (near + d * (far - near))
    z[d <= 0.0] = 0.0
    return z.astype(np.float32)


# (mesh digest, max_faces) -> simplified faces [k, 3] (indices into the mesh's own vertices). Decimating
# the Sawyer takes ~0.4 s; every environment of a process reuses the result.
_SIMPLIFIED: dict[tuple[str, int], np.ndarray] = {}


def _simplified_faces(verts: np.ndarray, faces: np.ndarray, max_faces: int) -> np.ndarray:
    """Quadric decimation of one mesh to <= max_faces triangles whose corners are *original* vertices.

    Open3D's decimation moves vertices; each new vertex is snapped to the nearest original one, so the
    faces can index the mesh's existing vertex (and normal) arrays, and the degenerate triangles the
    snapping makes are dropped. verts [V, 3], faces [F, 3] -> [k, 3] int32.
    """
    key = (hashlib.sha1(verts.tobytes() + faces.tobytes()).hexdigest(), max_faces)
    if key not in _SIMPLIFIED:
        import open3d as o3d
        from scipy.spatial import cKDTree

        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts.astype(np.float64)),
                                         o3d.utility.Vector3iVector(faces.astype(np.int32)))
        small = mesh.simplify_quadric_decimation(target_number_of_triangles=max_faces)
        used = np.unique(faces)  # snap only to vertices some face uses (they have a normal)
        snap = used[cKDTree(verts[used]).query(np.asarray(small.vertices))[1]]
        tri = snap[np.asarray(small.triangles)]
        keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
        _SIMPLIFIED[key] = tri[keep].astype(np.int32)
    return _SIMPLIFIED[key]


def simplify_render_meshes(model: mujoco.MjModel, max_faces: int) -> int:
    """Cut every mesh of `model` with more than `max_faces` triangles down to about that many, in place.

    Only what rendering reads changes: ``mesh_face`` / ``mesh_facenormal`` / ``mesh_facetexcoord`` rows
    and ``mesh_facenum``. Vertices, normals, texture coordinates, convex hulls (collisions), inertias and
    masses stay as compiled. Ray casts against these meshes (``mj_ray``, rangefinders) become
    inaccurate (measured on the arm: median 0.6 mm, 10 % of rays > 2.7 cm off the rendered depth); nothing
    in the suite casts rays at the robot. Call before an ``MjrContext`` is made from the
    model (it uploads the meshes once). Returns the number of triangles left in all meshes.
    """
    if max_faces <= 0:
        return int(model.mesh_facenum.sum())
    for mid in range(model.nmesh):
        nf = int(model.mesh_facenum[mid])
        if nf <= max_faces:
            continue
        va, nv, fa = model.mesh_vertadr[mid], model.mesh_vertnum[mid], model.mesh_faceadr[mid]
        faces = model.mesh_face[fa:fa + nf].copy()
        small = _simplified_faces(model.mesh_vert[va:va + nv], faces, max_faces)
        # A vertex's normal / texture coordinate: the one an original face gives it at one of its corners.
        corner_of = np.zeros(nv, np.int64)
        corner_of[faces.reshape(-1)] = np.arange(faces.size)
        corner = corner_of[small]  # [k, 3] flat index of an original corner at each new corner's vertex
        k = len(small)
        model.mesh_face[fa:fa + k] = small
        model.mesh_facenormal[fa:fa + k] = model.mesh_facenormal[fa:fa + nf].reshape(-1)[corner]
        if model.mesh_texcoordnum[mid] > 0:
            model.mesh_facetexcoord[fa:fa + k] = model.mesh_facetexcoord[fa:fa + nf].reshape(-1)[corner]
        model.mesh_facenum[mid] = k
    return int(model.mesh_facenum.sum())


@dataclass
class RenderConfig:
    """What to render: cameras, their size, and which of them also give depth."""

    width: int = 128  # image width in pixels
    height: int = 128  # image height in pixels
    max_geom: int = 2000  # scene buffer size (Meta-World scenes have a few hundred geoms)
    mesh_faces: int = 800  # triangles per mesh the renderer draws (simplify_render_meshes); 0 = all


class RGBDRenderer:
    """Renders named MuJoCo cameras of one model to RGB uint8 [H, W, 3] and depth float32 metres [H, W].

    Owns its GL context and makes it current before each render, so several renderers (several
    environments) can be used interleaved in one process.
    """

    def __init__(self, model: mujoco.MjModel, cfg: RenderConfig):
        self.model, self.cfg = model, cfg
        fast_cpu_visuals(model)
        simplify_render_meshes(model, cfg.mesh_faces)  # before MjrContext: it uploads the meshes
        # The offscreen framebuffer is sized from the model; grow it if the request is larger.
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, cfg.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, cfg.height)
        self._gl = mujoco.GLContext(cfg.width, cfg.height)
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=cfg.max_geom)
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, cfg.width, cfg.height)
        self._rgb = np.empty((cfg.height, cfg.width, 3), np.uint8)
        self._zbuf = np.empty((cfg.height, cfg.width), np.float32)

    def render(self, data: mujoco.MjData, camera: str, depth: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """One camera: (rgb [H, W, 3] uint8, depth [H, W] float32 m or None). Arrays are fresh copies."""
        self._gl.make_current()  # see the module docstring: never trust the "current" context
        self._cam.fixedcamid = self.model.camera(camera).id
        mujoco.mjv_updateScene(self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(self._rgb, self._zbuf if depth else None, self._rect, self._ctx)
        # OpenGL's rows start at the bottom of the image.
        rgb = np.flipud(self._rgb).copy()
        return rgb, (zbuffer_to_metres(np.flipud(self._zbuf), self.model) if depth else None)

    def close(self) -> None:
        if self._gl is not None:
            self._gl.make_current()  # MjrContext.free deletes GL objects of whatever context is current
            self._ctx.free()
            self._gl.free()
            self._gl = None

    def __del__(self):  # GL resources are process-wide; free them even if close() was forgotten
        try:
            self.close()
        except Exception:  # noqa: BLE001, S110  (interpreter shutdown: the GL library may already be gone)
            pass


# ROS optical frame (x right, y down, z forward) -> MuJoCo camera frame (x right, y up, looking along -z).
OPTICAL_TO_MUJOCO = np.diag([1.0, -1.0, -1.0])


def camera_extrinsics(model: mujoco.MjModel, data: mujoco.MjData, cam_name: str) -> np.ndarray:
    """4x4 transform from the camera's optical frame (the frame depth unprojects into) to the world."""
    cid = model.camera(cam_name).id
    T = np.eye(4)
    T[:3, :3] = data.cam_xmat[cid].reshape(3, 3) @ OPTICAL_TO_MUJOCO
    T[:3, 3] = data.cam_xpos[cid]
    return T

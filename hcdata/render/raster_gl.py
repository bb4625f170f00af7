"""The one place that talks to pyrender: exact per-pixel triangle ids, offscreen (EGL).

Each draw writes (triangle index + 1) into the colour buffer under pyrender's SEG flag, which
turns MSAA off, so ids are exact and never blended. All other passes (depth, normals, albedo,
part labels) are computed from those ids on the CPU by :mod:`hcdata.render.shading`, which keeps every
pass pixel-consistent with every other.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hcdata import geometry

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("PYGLET_HEADLESS", "1")

SHADER_DIR = Path(__file__).with_name("shaders")
MAX_FACES = (1 << 24) - 2  # ids are 24-bit, 0 is background


class RenderBackendError(RuntimeError):
    """Offscreen OpenGL is not available."""


def _pyrender():
    try:
        import pyrender  # noqa: PLC0415 - heavy, and needs the EGL env vars set first
    except Exception as e:  # pragma: no cover - depends on the machine's GL stack
        raise RenderBackendError(
            f"cannot import pyrender with PYOPENGL_PLATFORM={os.environ.get('PYOPENGL_PLATFORM')}: {e}. "
            "Install libegl1 libgl1 libgl1-mesa-dri (make setup does)."
        ) from e
    return pyrender


def _read_color(renderer) -> np.ndarray:
    from OpenGL import GL

    w, h = renderer._main_fb_dims
    GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, renderer._main_fb)
    # RGBA so that each pixel is one little-endian uint32: R | G << 8 | B << 16 | A << 24.
    buf = GL.glReadPixels(0, 0, w, h, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE)
    return np.frombuffer(buf, "<u4").reshape(h, w)[::-1]


class _KCamera:
    """A pyrender camera whose projection is exactly the OpenCV K (via hcdata.geometry)."""

    def __new__(cls, K: np.ndarray, width: int, height: int, znear: float, zfar: float):
        pyrender = _pyrender()

        class KCamera(pyrender.camera.Camera):
            def get_projection_matrix(self, width=None, height=None):
                return geometry.intrinsics_to_gl_projection(self.K, self.w, self.h, self.znear, self.zfar)

        cam = KCamera(znear=znear, zfar=zfar)
        cam.K, cam.w, cam.h = np.asarray(K, float), width, height
        return cam


class FaceIdRenderer:
    """One OffscreenRenderer reused for every view of every mesh (the expensive part is the
    EGL context and the shader compile, ~0.1–0.6 s, so never recreate it per view)."""

    def __init__(self, width: int, height: int):
        pyrender = _pyrender()
        self._pr = pyrender
        self.width, self.height = width, height
        try:
            self._r = pyrender.OffscreenRenderer(width, height)
        except Exception as e:  # pragma: no cover - machine dependent
            raise RenderBackendError(f"cannot create an offscreen EGL context: {e}") from e
        # Our face-id shaders replace pyrender's SEG program.
        renderer = self._r._renderer
        renderer._program_cache = pyrender.shader_program.ShaderProgramCache(shader_dir=str(SHADER_DIR))
        # pyrender reads back and linearizes the depth buffer on every render (~half the GL
        # time at 512²); we only need the id colours (pyrender 0.1.45 internals, pinned).
        renderer._read_main_framebuffer = lambda scene, flags: (_read_color(renderer), None)
        # pyrender draws into a 4-sample framebuffer and resolves it by a blit. MSAA is off under
        # SEG (one id per pixel, sampled at its centre, in every sample), so drawing into the
        # single-sample framebuffer gives the same ids for a quarter of the raster memory and
        # no blit; tests/test_render_gl.py compares the two.
        configure = renderer._configure_forward_pass_viewport

        def single_sample(flags):
            from OpenGL import GL

            configure(flags)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, renderer._main_fb)

        renderer._configure_forward_pass_viewport = single_sample
        self.scene = pyrender.Scene(bg_color=np.zeros(4))
        self._cam_node = None
        self._meshes: dict[str, tuple[object, int]] = {}

    def set_mesh(self, key: str, vertices: np.ndarray, faces: np.ndarray, double_sided: bool) -> None:
        """Upload a mesh (positions only). Double-sided meshes get reversed copies of every
        face (ids F..2F-1), since SEG drawing always culls back faces."""
        self.remove_mesh(key)
        faces = np.asarray(faces, dtype=np.int64)
        n = len(faces)
        if double_sided:
            faces = np.concatenate([faces, faces[:, ::-1]])
        if len(faces) > MAX_FACES:
            raise ValueError(f"mesh has {len(faces)} faces; the id pass holds at most {MAX_FACES}")
        prim = self._pr.Primitive(positions=np.asarray(vertices, np.float32),
                                  indices=faces.astype(np.uint32), mode=4)
        node = self.scene.add(self._pr.Mesh([prim]))
        self._meshes[key] = (node, n)

    def remove_mesh(self, key: str) -> None:
        if key in self._meshes:
            self.scene.remove_node(self._meshes.pop(key)[0])

    def face_ids(self, key: str, K: np.ndarray, w2c: np.ndarray, znear: float = 0.01,
                 zfar: float = 20.0) -> np.ndarray:
        """H×W int32 triangle index per pixel, -1 on background (reversed copies folded back)."""
        node, n_faces = self._meshes[key]
        if self._cam_node is not None:
            self.scene.remove_node(self._cam_node)
        cam = _KCamera(K, self.width, self.height, znear, zfar)
        self._cam_node = self.scene.add(cam, pose=geometry.opencv_to_opengl_pose(w2c))
        packed, _ = self._r.render(self.scene, flags=self._pr.RenderFlags.SEG, seg_node_map={node: 255})
        ids = (packed & 0xFFFFFF).astype(np.int32) - 1
        back = ids >= n_faces
        ids[back] -= n_faces
        return ids

    def close(self) -> None:
        if self._r is not None:
            self._r.delete()
            self._r = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

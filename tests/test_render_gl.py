"""The id pass drawn into the single-sample framebuffer equals pyrender's own path (a 4-sample
framebuffer resolved by a blit), pixel for pixel."""
import numpy as np

from hcdata import geometry
from hcdata.render.raster_gl import FaceIdRenderer
from hcdata.render.rig import RigConfig, build_cameras
from hcdata.render.run import normalization_for
from hcdata.synth import make_human


def _pyrender_path(fr: FaceIdRenderer) -> None:
    """Put back pyrender's framebuffer (4 samples) and read it the way pyrender resolves it."""
    from OpenGL import GL

    renderer = fr._r._renderer
    renderer._configure_forward_pass_viewport = type(renderer)._configure_forward_pass_viewport.__get__(renderer)

    def read(scene, flags):
        w, h = renderer._main_fb_dims
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, renderer._main_fb_ms)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, renderer._main_fb)
        GL.glBlitFramebuffer(0, 0, w, h, 0, 0, w, h, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, renderer._main_fb)
        buf = GL.glReadPixels(0, 0, w, h, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE)
        return np.frombuffer(buf, "<u4").reshape(h, w)[::-1], None

    renderer._read_main_framebuffer = read


def test_single_sample_ids_equal_pyrender_multisample_path():
    h = make_human(7, template="smplx_neutral")
    v = geometry.transform_points(normalization_for(h["scan_vertices"]).matrix, h["scan_vertices"])
    cams = build_cameras(RigConfig(width=96, height=72), v, None)[::3]
    with FaceIdRenderer(96, 72) as r:  # one GL context per process: our path first, then pyrender's
        ids = {}
        for path in ("ours", "pyrender"):
            if path == "pyrender":
                _pyrender_path(r)
            for double in (False, True):
                r.set_mesh("m", v, h["faces"], double_sided=double)
                for c in cams:
                    ids[path, double, c.name] = r.face_ids("m", c.K, c.w2c)
    for (path, double, name), a in ids.items():
        if path == "ours":
            assert (a >= 0).sum() > 200
            assert np.array_equal(a, ids["pyrender", double, name]), (double, name)

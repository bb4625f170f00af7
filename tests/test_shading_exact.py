"""hcdata.render.shading against an independent float64 reference, pixel by pixel.

The reference intersects each foreground pixel's ray with the triangle the id pass found there
by Möller–Trumbore in float64 (its own derivation: edge vectors and triple products, not the
projective per-face coefficients shading uses), then clips, renormalizes and interpolates the
corner normals the way docs/render.md describes.
"""
import numpy as np
import pytest
import trimesh

from hcdata import format as fmt, geometry
from hcdata.render import shading
from hcdata.render.raster_gl import FaceIdRenderer


def reference(surf, ids, K, w2c):
    ys, xs = np.nonzero(ids >= 0)
    f = ids[ys, xs]
    C = geometry.camera_center(w2c)
    d = (w2c[:3, :3].T @ np.linalg.inv(K) @ np.stack([xs + 0.5, ys + 0.5, np.ones(len(xs))])).T
    tri = surf.vertices[surf.faces[f]]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    pv = np.cross(d, e2)
    det = (e1 * pv).sum(1)
    tv = C - tri[:, 0]
    qv = np.cross(tv, e1)
    b1, b2, t = (tv * pv).sum(1) / det, (d * qv).sum(1) / det, (e2 * qv).sum(1) / det
    b = np.clip(np.stack([1 - b1 - b2, b1, b2], 1), 0, 1)
    b /= b.sum(1, keepdims=True)
    n = (b[:, :, None] * surf.vertex_normals[surf.faces[f]]).sum(1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n[(n * d).sum(1) > 0] *= -1  # the side facing the camera
    return t, b, n  # t: camera z, since d has camera z 1


def scene(open_mesh: bool):
    """A jittered icosphere (cut open: seen partly from behind) under a random rigid motion, and
    cameras with off-centre principal points on a non-square image."""
    rng = np.random.default_rng(3)
    m = trimesh.creation.icosphere(subdivisions=3)
    v = m.vertices * (1 + 0.08 * rng.standard_normal((len(m.vertices), 1)))
    f = m.faces
    if open_mesh:
        f = f[m.triangles_center[:, 2] < 0.35]  # a cap removed: the inside shows through
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    v = v @ (q * np.sign(np.linalg.det(q))).T * 0.8 + rng.uniform(-0.1, 0.1, 3)
    cams = []
    for k, eye in enumerate([(0.3, 0.4, 2.6), (-2.2, 0.9, 1.1), (1.0, -0.5, -2.4)]):
        w2c = geometry.look_at(np.array(eye), np.zeros(3))
        K = np.array([[88.0 + 9 * k, 0, 41.3 + 3 * k], [0, 91.0, 29.8 - 2 * k], [0, 0, 1]])
        cams.append((K, w2c))
    return shading.Surface.from_arrays(v, f), cams


@pytest.mark.parametrize("open_mesh", [False, True])
@pytest.mark.parametrize("size", [(80, 60), (24, 18)])  # (w, h): more pixels than faces, and fewer
def test_intersect_and_normals_match_float64_reference(open_mesh, size):
    surf, cams = scene(open_mesh)
    w, h = size
    r = FaceIdRenderer(w, h)
    try:
        r.set_mesh("m", surf.vertices, surf.faces, double_sided=open_mesh)
        for K, w2c in cams:
            K = K * np.array([[w / 80], [h / 60], [1]])
            ids = r.face_ids("m", K, w2c)
            hits = shading.intersect(surf, ids, K, w2c)
            assert hits.mask.sum() > 50 if w > 40 else hits.mask.sum() > 5
            t, b, n_ref = reference(surf, ids, K, w2c)
            n = shading.normals(surf, hits)
            assert np.abs(hits.depth - t).max() < 2e-5
            assert np.abs(hits.bary - b).max() < 1e-3
            assert np.abs(n - n_ref).max() < 2e-4
            stored, stored_ref = fmt.encode("normal", n), fmt.encode("normal", n_ref)
            assert np.abs(stored.astype(int) - stored_ref.astype(int)).max() <= 8
            assert np.allclose(hits.points, hits.rays * t[:, None] + geometry.camera_center(w2c), atol=1e-4)
            pts_ref = geometry.unproject_depth(K, w2c, shading.scatter(hits, t, 0.0))[hits.mask]
            assert np.abs(hits.points - pts_ref).max() < 1e-4
            vd = hits.view_dirs
            assert np.allclose(np.linalg.norm(vd, axis=1), 1, atol=1e-5)
            assert np.allclose(vd, (pts_ref - geometry.camera_center(w2c))
                               / np.linalg.norm(pts_ref - geometry.camera_center(w2c), axis=1, keepdims=True), atol=1e-4)
            if open_mesh:
                assert (np.einsum("ij,ij->i", n_ref, surf.face_normals[hits.face]) < 0).any()  # insides seen
    finally:
        r.close()


def test_labels_take_the_nearest_corner():
    surf, cams = scene(False)
    surf = shading.Surface.from_arrays(surf.vertices, surf.faces,
                                       vertex_labels=np.arange(len(surf.vertices)).astype(np.uint8))
    K, w2c = cams[0]
    with FaceIdRenderer(80, 60) as r:
        r.set_mesh("m", surf.vertices, surf.faces, double_sided=False)
        hits = shading.intersect(surf, r.face_ids("m", K, w2c), K, w2c)
    b = hits.bary.copy()
    b[::7, 1] = b[::7, 0]  # ties: the first corner wins, as np.argmax
    hits.bary = b
    expect = surf.vertex_labels[surf.faces[hits.face, np.argmax(b, axis=1)]]
    assert np.array_equal(shading.labels(surf, hits), expect)

"""Robust triangulation (hcdata/fit/triangulate.py) on hand-built 2D keypoints: exact cameras,
one view of garbage, one view read left/right mirrored, and a skeleton whose every view swapped."""
from __future__ import annotations

import numpy as np

from hcdata import geometry
from hcdata.fit.keypoints import COCO, FLIP, Keypoints2D
from hcdata.fit.triangulate import dlt, project, triangulate
from hcdata.renders import Camera


def skeleton() -> np.ndarray:
    """17 COCO points of a 1.75 m person facing +z, their left at +x (metres, feet at y=-0.87)."""
    p = {"nose": (0, 0.72, 0.10), "left_eye": (0.03, 0.75, 0.08), "right_eye": (-0.03, 0.75, 0.08),
         "left_ear": (0.07, 0.73, 0.0), "right_ear": (-0.07, 0.73, 0.0),
         "left_shoulder": (0.18, 0.52, 0), "right_shoulder": (-0.18, 0.52, 0),
         "left_elbow": (0.28, 0.25, 0.02), "right_elbow": (-0.28, 0.25, -0.03),
         "left_wrist": (0.32, 0.0, 0.08), "right_wrist": (-0.33, 0.0, -0.05),
         "left_hip": (0.10, 0.0, 0), "right_hip": (-0.10, 0.0, 0), "left_knee": (0.11, -0.44, 0.06),
         "right_knee": (-0.11, -0.44, -0.02), "left_ankle": (0.12, -0.82, -0.02), "right_ankle": (-0.12, -0.82, 0.03)}
    return np.array([p[n] for n in COCO], float)


def ring(n=12, size=256) -> list[Camera]:
    K = geometry.intrinsics(39.6, size, size)
    out = []
    for i in range(n):
        az = 2 * np.pi * i / n
        eye = 2.8 * np.array([np.sin(az), 0.1, np.cos(az)])
        out.append(Camera(f"v{i}", "fit", K, geometry.look_at(eye, np.zeros(3)), size, size))
    return out


def observe(cams, X, noise=0.5, seed=0):
    rng = np.random.default_rng(seed)
    P = np.stack([c.K @ c.w2c[:3] for c in cams])
    uv, _ = project(P, X)
    return [Keypoints2D(uv[v] + rng.normal(0, noise, uv[v].shape), np.full(len(X), 0.9), 1.0)
            for v in range(len(cams))]


def test_dlt_exact_on_clean_views():
    cams, X = ring(), skeleton()
    P = np.stack([c.K @ c.w2c[:3] for c in cams])
    uv, _ = project(P, X)
    assert np.abs(dlt(P, uv, np.ones(uv.shape[:2])) - X).max() < 1e-6


def test_one_wrong_view_and_one_mirrored_view():
    cams, X = ring(), skeleton()
    dets = observe(cams, X)
    rng = np.random.default_rng(1)
    dets[3] = Keypoints2D(rng.uniform(0, 256, (17, 2)), np.full(17, 0.95), 1.0)  # garbage, confident
    dets[7] = Keypoints2D(dets[7].xy[list(FLIP)], dets[7].conf, 1.0)  # a back view read mirrored
    tri = triangulate(cams, dets)
    assert tri.valid.all()
    err = np.linalg.norm(tri.points - X, axis=1)
    assert err.max() < 0.01, err  # 1 cm; the noise is 0.5 px
    assert tri.swapped[7] and not any(s for i, s in enumerate(tri.swapped) if i != 7)
    assert (tri.n_inliers <= 11).all()  # the garbage view never votes as a whole
    # the naive solution (every view, as read) is pulled off by the two bad views
    P = np.stack([c.K @ c.w2c[:3] for c in cams])
    naive = dlt(P, np.stack([d.xy for d in dets]), np.stack([d.conf for d in dets]))
    assert np.linalg.norm(naive - X, axis=1).max() > 0.05


def test_every_view_mirrored_is_relabelled_by_the_face():
    cams, X = ring(), skeleton()
    dets = [Keypoints2D(d.xy[list(FLIP)], d.conf, 1.0) for d in observe(cams, X)]
    tri = triangulate(cams, dets)
    assert tri.mirrored
    assert np.linalg.norm(tri.points - X, axis=1).max() < 0.01


def test_no_detections_gives_nothing_valid():
    tri = triangulate(ring(), [None] * 12)
    assert not tri.valid.any()


def test_low_confidence_points_are_left_out():
    cams, X = ring(), skeleton()
    dets = observe(cams, X)
    for d in dets:
        d.conf[COCO.index("left_wrist")] = 0.05
    tri = triangulate(cams, dets)
    assert not tri.valid[COCO.index("left_wrist")] and tri.valid.sum() == 16


def test_scan_normals_oriented_by_the_skeleton():
    """A tube around one bone: outward, inward-wound and randomly wound samples all come out
    pointing away from the bone."""
    from hcdata.fit.normals import orient_normals

    X = skeleton()
    valid = np.ones(17, bool)
    a, b = X[COCO.index("left_hip")], X[COCO.index("left_knee")]
    rng = np.random.default_rng(0)
    t = rng.uniform(0.2, 0.8, 500)
    axis = (b - a) / np.linalg.norm(b - a)
    u = np.cross(axis, [0, 0, 1.0])
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    ang = rng.uniform(0, 2 * np.pi, 500)
    radial = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * w
    pts = a + t[:, None] * (b - a) + 0.06 * radial
    for normals, how in ((radial, "kept"), (-radial, "flipped"),
                         (radial * rng.choice([-1, 1], 500)[:, None], "per point")):
        out, got = orient_normals(pts, normals, X, valid)
        assert got == how and ((out * radial).sum(1) > 0.99).all()

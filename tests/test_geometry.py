"""The camera convention, by round trips and consistency (no snapshots)."""
import numpy as np
import pytest

from hcdata import geometry
from hcdata.render.rig import RigConfig, build_cameras


def random_pose(rng):
    eye = rng.normal(size=3)
    eye = eye / np.linalg.norm(eye) * rng.uniform(2, 4)
    return geometry.look_at(eye, rng.normal(size=3) * 0.2)


def test_look_at_is_opencv():
    w2c = geometry.look_at([0, 0, 3], [0, 0, 0])
    K = geometry.intrinsics(40, 100, 100)
    # world +Y (up) appears above the image centre (smaller v), world +X to the right
    (u_up, v_up), = geometry.project(K, w2c, np.array([[0, 0.5, 0]]))[0]
    (u_r, v_r), = geometry.project(K, w2c, np.array([[0.5, 0, 0]]))[0]
    assert v_up < 50 and abs(u_up - 50) < 1e-9
    assert u_r > 50 and abs(v_r - 50) < 1e-9
    assert geometry.project(K, w2c, np.zeros((1, 3)))[1][0] == pytest.approx(3.0)
    assert geometry.is_rotation(w2c[:3, :3])


def test_project_unproject_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(5):
        w2c = random_pose(rng)
        K = geometry.intrinsics(rng.uniform(20, 60), 64, 48)
        depth = rng.uniform(1, 3, (48, 64))
        world = geometry.unproject_depth(K, w2c, depth)
        uv, z = geometry.project(K, w2c, world.reshape(-1, 3))
        iy, ix = np.mgrid[0:48, 0:64]
        assert np.allclose(uv[:, 0], ix.ravel() + 0.5)
        assert np.allclose(uv[:, 1], iy.ravel() + 0.5)
        assert np.allclose(z, depth.ravel())


def test_invert_rigid_and_gl_pose():
    rng = np.random.default_rng(1)
    w2c = random_pose(rng)
    assert np.allclose(geometry.invert_rigid(w2c) @ w2c, np.eye(4))
    pose = geometry.opencv_to_opengl_pose(w2c)
    # OpenGL camera looks down its -z; OpenCV's +z: same world direction
    assert np.allclose(-pose[:3, 2], w2c[2, :3])
    assert np.allclose(pose[:3, 1], -w2c[1, :3])  # GL up = -OpenCV y
    assert np.allclose(pose[:3, 3], geometry.camera_center(w2c))


def test_gl_projection_matches_K():
    """A point projected by K and by the OpenGL matrix (+ viewport flip) lands on one pixel."""
    rng = np.random.default_rng(2)
    w2c = random_pose(rng)
    K = np.array([[70.0, 0, 30.0], [0, 75.0, 22.0], [0, 0, 1]])
    P = geometry.intrinsics_to_gl_projection(K, 64, 48, 0.1, 10)
    pts = rng.normal(size=(20, 3)) * 0.3
    uv, _ = geometry.project(K, w2c, pts)
    V = np.linalg.inv(geometry.opencv_to_opengl_pose(w2c))
    clip = (P @ V @ np.c_[pts, np.ones(20)].T).T
    ndc = clip[:, :3] / clip[:, 3:]
    u_gl = (ndc[:, 0] + 1) / 2 * 64
    v_gl = (1 - ndc[:, 1]) / 2 * 48  # GL rows go up, image rows down
    assert np.allclose(u_gl, uv[:, 0]) and np.allclose(v_gl, uv[:, 1])


def test_rig_36_views_no_duplicates_and_fit():
    rng = np.random.default_rng(3)
    verts = rng.uniform(-1, 1, (2000, 3)) * np.array([0.4, 1.0, 0.2])
    cams = build_cameras(RigConfig(width=64, height=64), verts)
    assert len(cams) == 36 and len({c.name for c in cams}) == 36
    for tier in ("full", "upper", "face"):
        az = [c.azimuth_deg for c in cams if c.tier == tier]
        assert len(az) == 12 and len(set(np.round(az, 6))) == 12
        assert all(0 <= a < 360 for a in az)
    for c in cams:
        assert geometry.is_rotation(c.w2c[:3, :3])
    full = [c for c in cams if c.tier == "full"]
    for c in full:
        uv, z = geometry.project(c.K, c.w2c, verts)
        assert (z > 0).all() and uv.min() > 0.03 * 64 and uv.max() < 64 * 0.97


def test_rig_config_round_trip_and_validation():
    cfg = RigConfig()
    again = RigConfig.from_json(cfg.to_json())
    assert again == cfg
    bad = cfg.to_json()
    bad["tiers"][0]["half_height"] = 0.3  # both framing modes set
    with pytest.raises(ValueError, match="exactly one"):
        RigConfig.from_json(bad).validate()

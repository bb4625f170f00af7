"""The rasterizer against references that share no code with it.

- projection of off-axis, stretched, rotated Gaussians: a numpy derivation (scipy rotation from
  the quaternion, Jacobian of the pinhole map by central differences, EWA covariance), checked
  through the rendered alpha of each pixel;
- SH: the 3DGS definition's basis values written out per coefficient, and the constants from
  the real-SH normalisation formulas;
- footprint: an opacity-1 Gaussian whose 1/255 contour lies just beyond the 0.99-capped radius.
"""
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hcmodel.cameras import look_at_w2c
from hcmodel.render import eval_sh, rasterize
from hcmodel.render.projection import project_gaussians


def numpy_projection(mean, quat_wxyz, scale, K, w2c, eps2d=0.3):
    """(pixel mean, 2D covariance) by an independent route."""
    R_obj = Rotation.from_quat([quat_wxyz[1], quat_wxyz[2], quat_wxyz[3], quat_wxyz[0]]).as_matrix()
    cov3 = R_obj @ np.diag(np.asarray(scale) ** 2) @ R_obj.T
    Rc, t = w2c[:3, :3], w2c[:3, 3]

    def pix(p_world):
        p = Rc @ p_world + t
        return np.array([K[0, 0] * p[0] / p[2] + K[0, 2], K[1, 1] * p[1] / p[2] + K[1, 2]])

    # d pixel / d world by central differences (the Jacobian chain J W, numerically)
    h = 1e-6
    JW = np.stack([(pix(mean + h * e) - pix(mean - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
    return pix(mean), JW @ cov3 @ JW.T + eps2d * np.eye(2)


def off_axis_scene():
    rng = np.random.default_rng(0)
    W, H = 48, 40
    K = np.array([[52.0, 0, 23.1], [0, 47.0, 21.4], [0, 0, 1]])
    w2c = look_at_w2c((0.6, 0.4, -2.4), target=(0.05, -0.1, 0.0), dtype=torch.float64).numpy()
    gs = []
    for _ in range(6):   # means off the optical axis, strongly anisotropic, random rotations
        mean = rng.uniform(-0.35, 0.35, 3)
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        scale = rng.uniform(0.01, 0.12, 3) * np.array([3.0, 1.0, 0.3])
        gs.append((mean, quat, scale))
    return W, H, K, w2c, gs


def test_projection_against_numpy_derivation():
    W, H, K, w2c, gs = off_axis_scene()
    tK, tw = torch.tensor(K)[None, None], torch.tensor(w2c)[None, None]
    means = torch.tensor(np.stack([g[0] for g in gs]))[None]
    quats = torch.tensor(np.stack([g[1] for g in gs]))[None]
    scales = torch.tensor(np.stack([g[2] for g in gs]))[None]
    proj = project_gaussians(means, quats, scales, torch.ones(1, len(gs), dtype=torch.float64),
                             tK, tw, W, H)
    for i, (mean, quat, scale) in enumerate(gs):
        mu, cov = numpy_projection(mean, quat, scale, K, w2c)
        np.testing.assert_allclose(proj.means2d[0, 0, i].numpy(), mu, atol=1e-8)
        a, b, c = proj.conics[0, 0, i].numpy()
        np.testing.assert_allclose(np.array([[a, b], [b, c]]), np.linalg.inv(cov), rtol=1e-6, atol=1e-9)
        assert abs(cov[0, 1]) > 0.05 * math.sqrt(cov[0, 0] * cov[1, 1])   # really off-diagonal


@pytest.mark.parametrize("backend", ["torch", "dense"])
def test_rendered_alpha_of_single_gaussians_matches_numpy(backend):
    """Each Gaussian alone: alpha at every pixel centre = o exp(-½ dᵀ Σ₂⁻¹ d) (cap, 1/255 cut)."""
    W, H, K, w2c, gs = off_axis_scene()
    ys, xs = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    for mean, quat, scale in gs:
        o = 0.8
        out = rasterize(torch.tensor(mean)[None, None], torch.tensor(quat)[None, None],
                        torch.tensor(scale)[None, None], torch.tensor([[o]], dtype=torch.float64),
                        torch.ones(1, 1, 3, dtype=torch.float64), torch.tensor(K)[None, None],
                        torch.tensor(w2c)[None, None], W, H, backend=backend)
        mu, cov = numpy_projection(mean, quat, scale, K, w2c)
        d = np.stack([xs - mu[0], ys - mu[1]], -1)
        power = -0.5 * np.einsum("...i,ij,...j->...", d, np.linalg.inv(cov), d)
        want = np.minimum(0.99, o * np.exp(power))
        want = np.where(want >= 1 / 255, want, 0.0)
        assert want.max() > 0.5
        np.testing.assert_allclose(out["alpha"][0, 0, 0].numpy(), want, atol=1e-6)


# 3DGS's eval_sh (forward.cu / sh_utils.py), one coefficient at a time
def sh_3dgs(deg, sh, d):
    C0 = 0.28209479177387814
    C1 = 0.4886025119029199
    C2 = [1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
          0.5462742152960396]
    C3 = [-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
          -0.4570457994644658, 1.445305721320277, -0.5900435899266435]
    x, y, z = d
    r = C0 * sh[0]
    if deg > 0:
        r = r - C1 * y * sh[1] + C1 * z * sh[2] - C1 * x * sh[3]
    if deg > 1:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        r = (r + C2[0] * xy * sh[4] + C2[1] * yz * sh[5] + C2[2] * (2 * zz - xx - yy) * sh[6]
             + C2[3] * xz * sh[7] + C2[4] * (xx - yy) * sh[8])
    if deg > 2:
        r = (r + C3[0] * y * (3 * xx - yy) * sh[9] + C3[1] * xy * z * sh[10]
             + C3[2] * y * (4 * zz - xx - yy) * sh[11] + C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[12]
             + C3[4] * x * (4 * zz - xx - yy) * sh[13] + C3[5] * z * (xx - yy) * sh[14]
             + C3[6] * x * (xx - 3 * yy) * sh[15])
    return np.maximum(r + 0.5, 0.0)


def test_sh_constants_from_normalisation():
    pi = math.pi
    exact = [1 / (2 * math.sqrt(pi)), math.sqrt(3 / (4 * pi)), 0.5 * math.sqrt(15 / pi),
             0.25 * math.sqrt(5 / pi), 0.25 * math.sqrt(15 / pi), 0.25 * math.sqrt(35 / (2 * pi)),
             0.5 * math.sqrt(105 / pi), 0.25 * math.sqrt(21 / (2 * pi)), 0.25 * math.sqrt(7 / pi),
             0.25 * math.sqrt(105 / pi)]
    from hcmodel.render import sh as S
    ours = [S.SH_C0, S.SH_C1, S.SH_C2[0], S.SH_C2[2], S.SH_C2[4], -S.SH_C3[0], S.SH_C3[1],
            -S.SH_C3[2], S.SH_C3[3], S.SH_C3[5]]
    np.testing.assert_allclose(ours, exact, rtol=1e-15)


@pytest.mark.parametrize("deg", [0, 1, 2, 3])
def test_sh_eval_matches_3dgs_per_coefficient(deg):
    rng = np.random.default_rng(deg)
    k = (deg + 1) ** 2
    dirs = rng.normal(size=(20, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    for j in range(k):   # one coefficient at a time: catches reordered bands and sign flips
        sh = np.zeros((k, 3))
        sh[j] = [0.7, -0.4, 0.2]
        got = eval_sh(deg, torch.tensor(sh)[None].expand(20, k, 3), torch.tensor(dirs)).numpy()
        want = np.stack([sh_3dgs(deg, sh, d) for d in dirs])
        np.testing.assert_allclose(got, want, atol=1e-14, err_msg=f"coefficient {j}")


def test_opacity_one_footprint_reaches_the_1_255_contour():
    """alpha = min(0.99, o e^{-r²/2σ²}) >= 1/255 out to r = σ sqrt(2 ln(255 o)); for o = 1 that
    is beyond the 0.99-opacity radius. A pixel centre in between (tile size 1: a pixel is
    dropped exactly when it is outside the binning radius) must be drawn by the tile backend
    just as by the dense one, with the value of the formula. Stretched along x (an isotropic
    one gets a slightly inflated radius from the eigenvalue clamp, which would hide the bug)."""
    f, z, s = 100.0, 1.0, 0.1
    sigma = math.sqrt((f * s / z) ** 2 + 0.3)     # along x; 0.05 along y and z
    r_capped, r_true = sigma * math.sqrt(2 * math.log(0.99 * 255)), sigma * math.sqrt(2 * math.log(255))
    dist = 0.5 * (r_capped + r_true)               # pixel 0's centre sits at this distance
    W, H = int(dist) + 8, 1
    cx = 0.5 + dist                                 # the mean projects to (cx, 0.5)
    K = torch.tensor([[f, 0, cx], [0, f, 0.5], [0, 0, 1]], dtype=torch.float64)[None, None]
    w2c = torch.eye(4, dtype=torch.float64)[None, None]
    args = (torch.tensor([[[0.0, 0.0, z]]], dtype=torch.float64),
            torch.tensor([[[1.0, 0, 0, 0]]], dtype=torch.float64),
            torch.tensor([[[s, s / 2, s / 2]]], dtype=torch.float64), torch.ones(1, 1, dtype=torch.float64),
            torch.ones(1, 1, 3, dtype=torch.float64), K, w2c, W, H)
    want = math.exp(-0.5 * dist ** 2 / sigma ** 2)
    assert 1 / 255 < want < 1 / (0.99 * 255)
    dense = rasterize(*args, backend="dense")["alpha"][0, 0, 0, 0, 0]
    tiles = rasterize(*args, backend="torch", tile_size=1)["alpha"][0, 0, 0, 0, 0]
    assert math.isclose(float(dense), want, rel_tol=1e-9)
    assert math.isclose(float(tiles), want, rel_tol=1e-9)

"""Tests of hcmodel.render: tile rasterizer vs brute force, analytic cases, gradients."""
import math

import pytest
import torch

from hcmodel.cameras import intrinsics, look_at_w2c
from hcmodel.render import eval_sh, gsplat_available, rasterize, rgb_to_sh0
from hcmodel.render.sh import sh_basis

OUT_KEYS = ("rgb", "alpha", "depth", "normal", "features")


def ring_cameras(V, W, H, radius=2.5, focal_scale=1.2, dtype=torch.float32):
    K = intrinsics(focal_scale * W, W, H, dtype).expand(V, 3, 3)
    w2c = torch.stack([look_at_w2c((radius * math.sin(2 * math.pi * v / V), 0.3,
                                    -radius * math.cos(2 * math.pi * v / V)), dtype=dtype)
                       for v in range(V)])
    return K, w2c


def random_scene(B, N, V, W, H, F=4, sh_degree=3, dtype=torch.float64, seed=0, spread=1.0):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(B, N, 3, generator=g, dtype=dtype) - 0.5) * spread
    quats = torch.randn(B, N, 4, generator=g, dtype=dtype)
    quats = quats / quats.norm(dim=-1, keepdim=True)
    scales = torch.rand(B, N, 3, generator=g, dtype=dtype) * 0.06 + 0.005
    opac = torch.rand(B, N, generator=g, dtype=dtype)
    sh = torch.randn(B, N, (sh_degree + 1) ** 2, 3, generator=g, dtype=dtype) * 0.3
    feats = torch.randn(B, N, F, generator=g, dtype=dtype)
    K, w2c = ring_cameras(V, W, H, dtype=dtype)
    return dict(means=means, quats=quats, scales=scales, opacities=opac, colors=sh,
                features=feats, K=K.expand(B, V, 3, 3).clone(), w2c=w2c.expand(B, V, 4, 4).clone())


def render(scene, W, H, **kw):
    return rasterize(scene["means"], scene["quats"], scene["scales"], scene["opacities"],
                     scene["colors"], scene["K"], scene["w2c"], W, H,
                     features=scene.get("features"), **kw)


def test_tiles_match_bruteforce_values():
    W, H = 40, 27  # not multiples of the tile size
    sc = random_scene(2, 300, 3, W, H)
    tiled = render(sc, W, H, backend="torch", background=0.3)
    dense = render(sc, W, H, backend="dense", background=0.3)
    assert tiled["rgb"].shape == (2, 3, 3, H, W)
    assert tiled["alpha"].shape == (2, 3, 1, H, W)
    assert tiled["features"].shape == (2, 3, 4, H, W)
    assert tiled["alpha"].max() > 0.99  # scene is opaque somewhere: early stop is exercised
    for k in OUT_KEYS:
        torch.testing.assert_close(tiled[k], dense[k], atol=1e-10, rtol=0)


def test_small_chunks_and_segments_do_not_change_result():
    W, H = 32, 32
    sc = random_scene(1, 200, 2, W, H, seed=3)
    a = render(sc, W, H, backend="torch")
    b = render(sc, W, H, backend="torch", chunk_elems=1, tile_size=8)
    for k in OUT_KEYS:
        torch.testing.assert_close(a[k], b[k], atol=1e-10, rtol=0)


def test_tiles_match_bruteforce_gradients():
    W, H = 24, 20
    sc = random_scene(1, 60, 2, W, H, seed=1)
    names = ("means", "quats", "scales", "opacities", "colors", "features")
    weights = {k: torch.randn(1, 2, 20, H, W, dtype=torch.float64) for k in ("w",)}["w"]
    grads = {}
    for backend in ("torch", "dense"):
        leaf = {k: (v.clone().requires_grad_(True) if k in names else v) for k, v in sc.items()}
        out = render(leaf, W, H, backend=backend)
        stacked = torch.cat([out[k] for k in OUT_KEYS], dim=2)  # 3+1+1+3+4 = 12 channels
        (stacked * weights[:, :, :12]).sum().backward()
        grads[backend] = {k: leaf[k].grad for k in names}
    for k in names:
        assert grads["torch"][k].abs().max() > 0
        torch.testing.assert_close(grads["torch"][k], grads["dense"][k], atol=1e-9, rtol=1e-7)


def test_gradcheck_tiny_scene():
    """Finite differences on a case without discontinuities (all alphas well above 1/255)."""
    W, H = 8, 6
    K = intrinsics(10.0, W, H, torch.float64)[None, None]
    w2c = look_at_w2c((0.0, 0.0, -3.0), dtype=torch.float64)[None, None]
    means = torch.tensor([[[0.05, -0.02, 0.0], [-0.08, 0.06, 0.3], [0.0, 0.1, -0.2]]], dtype=torch.float64)
    quats = torch.tensor([[[1.0, 0.1, -0.2, 0.05], [0.9, 0.0, 0.3, 0.1], [0.7, 0.2, 0.1, -0.3]]],
                         dtype=torch.float64)
    scales = torch.tensor([[[1.2, 0.9, 0.5], [1.0, 1.3, 0.7], [0.8, 1.1, 0.9]]], dtype=torch.float64)
    opac = torch.tensor([[0.6, 0.5, 0.7]], dtype=torch.float64)
    sh = torch.randn(1, 3, 4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 0.2
    feats = torch.randn(1, 3, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))

    def fn(means, quats, scales, opac, sh, feats):
        out = rasterize(means, quats, scales, opac, sh, K, w2c, W, H, features=feats,
                        backend="torch", background=0.2)
        return tuple(out[k] for k in OUT_KEYS)

    with torch.no_grad():
        a = fn(means, quats, scales, opac, sh, feats)[1]
    assert a.min() > 0.05 and a.max() < 0.99
    inputs = [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, sh, feats)]
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5)


def single_gaussian(mean, scale, opacity, rgb, dtype=torch.float64):
    means = torch.tensor([[mean]], dtype=dtype)
    quats = torch.tensor([[[1.0, 0.0, 0.0, 0.0]]], dtype=dtype)
    scales = torch.tensor([[scale]], dtype=dtype)
    opac = torch.tensor([[opacity]], dtype=dtype)
    sh0 = rgb_to_sh0(torch.tensor(rgb, dtype=dtype))[None, None, None]   # [1,1,1,3]
    return means, quats, scales, opac, sh0


def test_isotropic_gaussian_analytic_footprint():
    W, H, f, z, s, o = 33, 29, 40.0, 2.0, 0.1, 0.8
    K = torch.tensor([[f, 0, 15.3], [0, f, 13.7], [0, 0, 1]], dtype=torch.float64)[None, None]
    w2c = torch.eye(4, dtype=torch.float64)[None, None]
    g = single_gaussian([0.0, 0.0, z], [s, s, s], o, [0.2, 0.5, 0.9])
    out = rasterize(*g, K, w2c, W, H, backend="torch")
    sigma2 = (f * s / z) ** 2 + 0.3                 # EWA footprint + 3DGS dilation
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64) + 0.5,
                            torch.arange(W, dtype=torch.float64) + 0.5, indexing="ij")
    r2 = (xs - 15.3) ** 2 + (ys - 13.7) ** 2
    expected = (o * torch.exp(-0.5 * r2 / sigma2)).clamp(max=0.99)
    expected = torch.where(expected >= 1 / 255, expected, torch.zeros_like(expected))
    torch.testing.assert_close(out["alpha"][0, 0, 0], expected, atol=1e-12, rtol=0)
    torch.testing.assert_close(out["rgb"][0, 0], torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)
                               [:, None, None] * expected, atol=1e-12, rtol=0)
    covered = expected > 0
    torch.testing.assert_close(out["depth"][0, 0, 0][covered], torch.full_like(expected[covered], z))
    assert (out["depth"][0, 0, 0][~covered] == 0).all()


def test_blending_equation_and_depth_order():
    W = H = 16
    K = intrinsics(30.0, W, H, torch.float64)[None, None]
    w2c = torch.eye(4, dtype=torch.float64)[None, None]
    red = single_gaussian([0.0, 0.0, 2.0], [0.5, 0.5, 0.5], 0.6, [1.0, 0.0, 0.0])
    blue = single_gaussian([0.0, 0.0, 3.0], [0.75, 0.75, 0.75], 0.7, [0.0, 0.0, 1.0])
    both = [torch.cat([a, b], dim=1) for a, b in zip(red, blue)]
    out = rasterize(*both, K, w2c, W, H, backend="torch")
    a_red = rasterize(*red, K, w2c, W, H, backend="torch")["alpha"]
    a_blue = rasterize(*blue, K, w2c, W, H, backend="torch")["alpha"]
    torch.testing.assert_close(out["rgb"][:, :, 0:1], a_red)                  # front: c a
    torch.testing.assert_close(out["rgb"][:, :, 2:3], a_blue * (1 - a_red))   # back: c a (1 - a_front)
    torch.testing.assert_close(out["alpha"], 1 - (1 - a_red) * (1 - a_blue))
    torch.testing.assert_close(out["depth"] * out["alpha"], 2.0 * a_red + 3.0 * a_blue * (1 - a_red))
    # swap depths: now blue is in front (same footprints because scale/z is unchanged)
    red_back = single_gaussian([0.0, 0.0, 3.0], [0.75, 0.75, 0.75], 0.6, [1.0, 0.0, 0.0])
    blue_front = single_gaussian([0.0, 0.0, 2.0], [0.5, 0.5, 0.5], 0.7, [0.0, 0.0, 1.0])
    swapped = rasterize(*[torch.cat([a, b], 1) for a, b in zip(red_back, blue_front)], K, w2c, W, H)
    ab = rasterize(*blue_front, K, w2c, W, H)["alpha"]
    ar = rasterize(*red_back, K, w2c, W, H)["alpha"]
    torch.testing.assert_close(swapped["rgb"][:, :, 0:1], ar * (1 - ab))


def test_features_use_colour_weights_and_background_only_on_rgb():
    W, H = 20, 20
    sc = random_scene(1, 80, 2, W, H, seed=5)
    rgb = torch.rand(1, 80, 3, dtype=torch.float64)
    sc["colors"] = rgb
    sc["features"] = rgb.clone()
    out = render(sc, W, H, background=0.0)
    torch.testing.assert_close(out["features"], out["rgb"], atol=1e-12, rtol=0)
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    out_bg = render(sc, W, H, background=bg)
    torch.testing.assert_close(out_bg["rgb"], out["rgb"] + (1 - out["alpha"]) * bg[:, None, None])
    torch.testing.assert_close(out_bg["features"], out["features"])


def test_low_opacity_gaussians_are_dropped():
    W = H = 12
    K = intrinsics(20.0, W, H, torch.float64)[None, None]
    w2c = torch.eye(4, dtype=torch.float64)[None, None]
    faint = rasterize(*single_gaussian([0, 0, 2.0], [0.6] * 3, 0.0049, [1, 1, 1]), K, w2c, W, H)
    kept = rasterize(*single_gaussian([0, 0, 2.0], [0.6] * 3, 0.0051, [1, 1, 1]), K, w2c, W, H)
    assert faint["alpha"].max() == 0
    assert kept["alpha"].max() > 0.005


def test_normals_face_camera():
    W = H = 12
    K = intrinsics(20.0, W, H, torch.float64)[None, None]
    w2c = torch.eye(4, dtype=torch.float64)[None, None]
    # a disc in the z = 2 plane, thin along z; rotated by 180 deg about x (normal flips)
    for quat in ([1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]):
        g = list(single_gaussian([0, 0, 2.0], [0.5, 0.4, 0.001], 0.9, [1, 1, 1]))
        g[1] = torch.tensor([[quat]], dtype=torch.float64)
        out = rasterize(*g, K, w2c, W, H)
        n = out["normal"][0, 0] / out["alpha"][0, 0].clamp_min(1e-12)
        covered = out["alpha"][0, 0, 0] > 0
        torch.testing.assert_close(n[:, covered], torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
                                   [:, None].expand(3, int(covered.sum())), atol=1e-9, rtol=0)


def test_sh_basis_is_orthonormal_and_degree0_is_constant():
    n = 20000  # Fibonacci sphere quadrature
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (3 - math.sqrt(5)) * i
    r = (1 - z * z).sqrt()
    dirs = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1)
    Y = sh_basis(3, dirs)
    gram = Y.T @ Y * (4 * math.pi / n)
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=2e-3, rtol=0)
    sh = torch.zeros(n, 16, 3, dtype=torch.float64)
    sh[:, 0] = rgb_to_sh0(torch.tensor([0.1, 0.4, 0.8], dtype=torch.float64))
    torch.testing.assert_close(eval_sh(3, sh, dirs), torch.tensor([0.1, 0.4, 0.8], dtype=torch.float64)
                               .expand(n, 3))


def test_sh_is_view_dependent_per_camera():
    W = H = 8
    sc = random_scene(1, 30, 2, W, H, sh_degree=1, seed=2)
    out = render(sc, W, H)
    sc0 = dict(sc, colors=sc["colors"].clone())
    sc0["colors"][:, :, 1:] = 0
    out0 = render(sc0, W, H)
    assert (out["rgb"] - out0["rgb"]).abs().max() > 1e-3


@pytest.mark.cuda
@pytest.mark.skipif(not gsplat_available(), reason="needs a CUDA device and gsplat")
def test_gsplat_parity():
    W, H = 64, 48
    sc = random_scene(2, 2000, 3, W, H, F=8, dtype=torch.float32)
    sc = {k: v.cuda() for k, v in sc.items()}
    ref = render(sc, W, H, backend="torch", background=0.5)
    out = render(sc, W, H, backend="gsplat", background=0.5)
    for k in OUT_KEYS:
        diff = (out[k] - ref[k]).abs()
        assert diff.mean() < 1e-4 and diff.max() < 2e-2, (k, diff.mean().item(), diff.max().item())

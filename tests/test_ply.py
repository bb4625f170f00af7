"""The PLY read back the way the 3DGS reference loads it (scene/gaussian_model.py load_ply):
exp(scale), sigmoid(opacity), f_rest reshaped (N, 3, K-1) then transposed, rot = (w, x, y, z)."""
import numpy as np
import torch

from hcmodel.ply import gaussian_arrays, read_ply, write_ply


def test_ply_readback_like_3dgs(tmp_path):
    g = torch.Generator().manual_seed(0)
    N, K, F = 7, 16, 5
    means = torch.randn(N, 3, generator=g)
    quats = torch.nn.functional.normalize(torch.randn(N, 4, generator=g), dim=-1)
    scales = torch.rand(N, 3, generator=g) * 0.02 + 5e-4
    opac = torch.rand(N, generator=g) * 0.9 + 0.05
    sh = torch.randn(N, K, 3, generator=g)
    feats = torch.randn(N, F, generator=g)
    cls = torch.randint(0, 28, (N,), generator=g)
    path = write_ply(tmp_path / "g.ply", gaussian_arrays(means, quats, scales, opac, sh, feats, cls))
    c = read_ply(path)
    xyz = np.stack([c["x"], c["y"], c["z"]], 1)
    np.testing.assert_allclose(xyz, means.numpy(), rtol=1e-6)
    np.testing.assert_allclose(np.exp(np.stack([c[f"scale_{i}"] for i in range(3)], 1)), scales.numpy(),
                               rtol=1e-5)
    np.testing.assert_allclose(1 / (1 + np.exp(-c["opacity"])), opac.numpy(), rtol=1e-5)
    dc = np.stack([c[f"f_dc_{i}"] for i in range(3)], 1)
    rest = np.stack([c[f"f_rest_{i}"] for i in range(3 * (K - 1))], 1)
    assert f"f_rest_{3 * (K - 1)}" not in c
    rest = rest.reshape(N, 3, K - 1).transpose(0, 2, 1)              # 3DGS: [N, K-1, 3]
    np.testing.assert_allclose(dc, sh[:, 0].numpy(), rtol=1e-6)
    np.testing.assert_allclose(rest, sh[:, 1:].numpy(), rtol=1e-6)
    np.testing.assert_allclose(np.stack([c[f"rot_{i}"] for i in range(4)], 1), quats.numpy(), rtol=1e-5,
                               atol=1e-7)
    np.testing.assert_array_equal(c["class_id"], cls.numpy().astype(np.uint8))
    np.testing.assert_allclose(np.stack([c[f"feat_{i}"] for i in range(F)], 1), feats.numpy(), rtol=1e-6)
    assert all((c[a] == 0).all() for a in ("nx", "ny", "nz"))

"""L_dist weighting by token coverage and model.min_opacity in the training/eval renders."""
import math

import numpy as np
import pytest
import torch

from hcmodel.cameras import intrinsics, look_at_w2c
from hcmodel.config import tiny_config
from hcmodel.losses import Objective, RenderForward, coverage_weighted_distance
from hcmodel.network import HumanCrafter
from hcmodel.render import rasterize


def test_coverage_weighted_distance_by_hand():
    g = torch.Generator().manual_seed(0)
    pred, target = torch.randn(1, 2, 5, 2, 3, generator=g), torch.randn(1, 2, 5, 2, 3, generator=g)
    alpha = (torch.rand(1, 2, 1, 8, 12, generator=g) > 0.4).float()     # tokens of 4 x 4 px
    num = den = 0.0
    for t in range(2):
        for i in range(2):
            for j in range(3):
                c = float(alpha[0, t, 0, 4 * i:4 * i + 4, 4 * j:4 * j + 4].mean())
                p, q = pred[0, t, :, i, j].numpy(), target[0, t, :, i, j].numpy()
                num += c * (1 - p @ q / (np.linalg.norm(p) * np.linalg.norm(q)))
                den += c
    got = coverage_weighted_distance(pred, target, alpha)
    assert math.isclose(float(got), num / den, rel_tol=1e-5)


def _edge_token_grad(coverage):
    """|dL/d pred| of a token covered ``coverage`` whose premultiplied feature is coverage x e,
    beside a fully covered token; scaled by the total coverage (the loss's normaliser)."""
    e = torch.tensor([1.0, 0.3, -0.2])
    target = torch.tensor([0.2, 1.0, 0.1])
    pred = torch.stack([e, coverage * e], -1).reshape(1, 1, 3, 1, 2).requires_grad_(True)
    tgt = torch.stack([target, target], -1).reshape(1, 1, 3, 1, 2)
    second = torch.zeros(100)
    second[:round(coverage * 100)] = 1                          # the second 10 x 10 token
    alpha = torch.cat([torch.ones(10, 10), second.view(10, 10)], 1).reshape(1, 1, 1, 10, 20)
    loss = coverage_weighted_distance(pred, tgt, alpha)
    (grad,) = torch.autograd.grad(loss, pred)
    return float(grad[0, 0, :, 0, 1].norm()) * (1 + coverage)


def test_edge_tokens_do_not_amplify_gradients():
    """Unweighted 1 - cos gives |dL/dw| ~ 1/coverage on partly covered tokens (cos is scale
    invariant, the premultiplied feature is coverage x e); weighting by coverage cancels it."""
    g1, g01, g001 = (_edge_token_grad(c) for c in (1.0, 0.1, 0.01))
    assert g1 > 0
    assert g01 == pytest.approx(g1, rel=1e-4) and g001 == pytest.approx(g1, rel=1e-4)


def _batch(V=1, T=2, S=16):
    g = torch.Generator().manual_seed(0)
    K = intrinsics(1.2 * S, S, S).expand(1, V + T, 3, 3).clone()
    w2c = torch.stack([look_at_w2c((2.5 * math.sin(a), 0.2, -2.5 * math.cos(a)))
                       for a in torch.linspace(0, 2 * math.pi, V + T + 1)[:-1].tolist()])[None]
    return {"images": torch.rand(1, V, 3, S, S, generator=g), "K": K[:, :V], "w2c": w2c[:, :V],
            "body_prior": torch.zeros(1, V, 0, S, S), "target_K": K[:, V:], "target_w2c": w2c[:, V:],
            "target_images": torch.rand(1, T, 3, S, S, generator=g),
            "target_alpha": torch.zeros(1, T, 1, S, S),
            "target_labels": torch.full((1, T, S, S), 255, dtype=torch.long)}


def test_empty_tokens_do_not_change_l_dist():
    torch.manual_seed(0)
    model = HumanCrafter(tiny_config(["model.body_prior=none"]))
    batch = _batch()
    batch["target_alpha"][..., :8, :] = 1.0                           # top half of each view
    obj = Objective(tiny_config().loss)
    with torch.no_grad():
        pred = RenderForward(model)(batch)
        _, terms = obj(pred, batch)
        pred["dino_pred"][..., 2:, :] = torch.randn_like(pred["dino_pred"][..., 2:, :])  # empty rows
        _, terms2 = obj(pred, batch)
        pred["dino_pred"][..., :2, :] *= -1                            # covered rows
        _, terms3 = obj(pred, batch)
    assert terms["dist"] == terms2["dist"] and terms3["dist"] != terms["dist"]


def test_min_opacity_removes_gaussians_from_training_renders():
    """RenderForward's renders equal rendering only the Gaussians at or above model.min_opacity
    (selected by hand, rendered with no threshold)."""
    torch.manual_seed(0)
    model = HumanCrafter(tiny_config(["model.body_prior=none"]))
    with torch.no_grad():   # spread the opacities so that a threshold cuts through them
        model.decoder.bias[4 * 16:5 * 16] = torch.linspace(-4, 4, 16)
    batch = _batch()
    with torch.no_grad():
        g = model(batch["images"], batch["K"], batch["w2c"]).gaussians
        thr = float(g.opacities.median())
        model.cfg.min_opacity = thr
        got = RenderForward(model, with_dino_target=False)(batch)["render"]
        keep = g.opacities[0] >= thr
        assert 0.3 < float(keep.float().mean()) < 0.7
        want = rasterize(g.means[:, keep], g.quats[:, keep], g.scales[:, keep],
                         g.opacities[:, keep], g.sh[:, keep], batch["target_K"],
                         batch["target_w2c"], 16, 16, features=g.features[:, keep], min_opacity=0.0)
        everything = rasterize(g.means, g.quats, g.scales, g.opacities, g.sh, batch["target_K"],
                               batch["target_w2c"], 16, 16, features=g.features, min_opacity=0.0)
    for k in ("rgb", "alpha", "features"):
        torch.testing.assert_close(got[k], want[k])
    assert (everything["alpha"] - got["alpha"]).abs().max() > 1e-3

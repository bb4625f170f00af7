"""The training objective, term by term, against sums written out by hand (issue 13: it had no
test of its own, only the learning test)."""
import math

import pytest
import torch

from hcmodel.config import LossConfig
from hcmodel.losses import IGNORE, Objective


def _pred_batch():
    """B=1, T=2 target views of 2x2 pixels, C=3 classes, DINO dim 2 on a 1x1 grid."""
    rgb = torch.tensor([0.0, 0.5, 1.0, 0.25]).reshape(1, 1, 1, 2, 2).expand(1, 2, 3, 2, 2).clone()
    rgb[0, 1] += 0.1
    gt = torch.full((1, 2, 3, 2, 2), 0.5)
    alpha = torch.tensor([1.0, 0.0, 0.5, 1.0]).reshape(1, 1, 1, 2, 2).expand(1, 2, 1, 2, 2).clone()
    gt_alpha = torch.ones(1, 2, 1, 2, 2)
    logits = torch.zeros(1, 2, 3, 2, 2)
    logits[0, 0, :, 0, 0] = torch.tensor([2.0, 0.0, 0.0])
    logits[0, 0, :, 0, 1] = torch.tensor([0.0, 1.0, 0.0])
    labels = torch.full((1, 2, 2, 2), IGNORE, dtype=torch.long)
    labels[0, 0, 0, 0] = 0   # logit 2 on the right class
    labels[0, 0, 0, 1] = 2   # logit 0 of (0, 1, 0): the wrong class has the larger logit
    dino_pred = torch.tensor([[1.0, 0.0], [1.0, 1.0]]).reshape(1, 2, 2, 1, 1)
    dino_target = torch.tensor([[0.0, 1.0], [2.0, 2.0]]).reshape(1, 2, 2, 1, 1)
    pred = {"render": {"rgb": rgb, "alpha": alpha}, "logits": logits, "dino_pred": dino_pred,
            "dino_target": dino_target}
    batch = {"target_images": gt, "target_alpha": gt_alpha, "target_labels": labels}
    return pred, batch


def hand_terms():
    # mse: view 0 has per-pixel differences (-.5, 0, .5, -.25) in each of 3 channels, view 1
    # the same + .1; mean of the squares over all 24 values
    d0 = [-0.5, 0.0, 0.5, -0.25]
    mse = (3 * sum(x * x for x in d0) + 3 * sum((x + 0.1) ** 2 for x in d0)) / 24
    mask = 2 * (0 + 1 + 0.25 + 0) / 8   # alpha - 1 = (0, -1, -.5, 0), both views
    # cross entropy over the two labelled pixels: -log softmax
    ce0 = -(2.0 - math.log(math.exp(2) + 1 + 1))
    ce1 = -(0.0 - math.log(1 + math.e + 1))
    seg = (ce0 + ce1) / 2
    # 1 - cos: view 0 orthogonal (1), view 1 parallel (0)
    dist = (1.0 + 0.0) / 2
    return {"mse": mse, "mask": mask, "seg": seg, "dist": dist}


def test_each_term_matches_the_hand_computation():
    pred, batch = _pred_batch()
    total, terms = Objective(LossConfig(lpips=0.0))(pred, batch)
    want = hand_terms()
    for k, v in want.items():
        assert terms[k].item() == pytest.approx(v, rel=1e-6, abs=1e-7), k
    assert terms["labelled_px"].item() == 2


def test_total_is_the_weighted_sum():
    pred, batch = _pred_batch()
    c = LossConfig(mse=1.0, mask=0.7, lpips=0.0, dist=0.3, seg=2.0)
    total, _ = Objective(c)(pred, batch)
    w = hand_terms()
    assert total.item() == pytest.approx(w["mse"] + 0.7 * w["mask"] + 0.3 * w["dist"] + 2.0 * w["seg"], rel=1e-6)


def test_no_labels_and_no_dino_drop_their_terms_but_keep_gradients():
    pred, batch = _pred_batch()
    batch["target_labels"][:] = IGNORE
    pred["dino_target"] = None
    for k in ("logits", "dino_pred"):
        pred[k] = pred[k].clone().requires_grad_(True)
    total, terms = Objective(LossConfig(lpips=0.0))(pred, batch)
    assert "seg" not in terms and "dist" not in terms and terms["labelled_px"].item() == 0
    w = hand_terms()
    assert total.item() == pytest.approx(w["mse"] + w["mask"], rel=1e-6)
    total.backward()  # every head still gets a (zero) gradient: DDP needs no unused-parameter scan
    assert pred["logits"].grad is not None and not pred["logits"].grad.any()
    assert pred["dino_pred"].grad is not None

"""A lifted mask against the view's pre-labels (compose.with_projection, state/agreement.py):
where they disagree, the candidate whose boundary follows the image wins."""
from __future__ import annotations

import types

import numpy as np

from annotate.engines import Prediction
from annotate.state import agreement
from annotate.state.compose import with_projection


def scene():
    """A 64² person (all alpha) of grey cloth with a red square (rows/cols 20-39) on it."""
    rgb = np.full((64, 64, 3), 120, np.uint8)
    rgb[20:40, 20:40] = (200, 30, 30)
    alpha = np.ones((64, 64), bool)
    square = np.zeros((64, 64), bool)
    square[20:40, 20:40] = True
    shifted = np.roll(square, 12, axis=1)  # half off the red square (IoU 8/32 → 0.25... of it)
    return rgb, alpha, square, shifted


def lifted(mask):
    return types.SimpleNamespace(mask=mask, mask_input=np.zeros((256, 256), np.float32))


def pred_of(*masks):
    return Prediction(list(masks), np.zeros(len(masks)), np.zeros((len(masks), 256, 256), np.float32), 0)


def test_score_prefers_the_boundary_on_the_image_edge():
    rgb, alpha, square, shifted = scene()
    t = agreement.image_terms(rgb, alpha)
    assert agreement.score(t, square) > agreement.score(t, shifted) + 1.0
    assert agreement.score(t, alpha) == agreement.NEUTRAL  # no boundary inside the person


def test_lifted_mask_yields_to_the_prelabel_that_agrees_with_the_image():
    rgb, alpha, square, shifted = scene()
    t = agreement.image_terms(rgb, alpha)
    # SAM's answer = the projection (they agree), both off the red square; the pre-label is it
    p = with_projection(pred_of(shifted), lifted(shifted), alpha, square, lambda: t)
    assert p.n == 3 and p.best == 2
    assert np.array_equal(p.mask(p.best), square)
    # a pre-label that agrees with the lifted choice changes nothing (no image test needed)
    near = np.roll(square, 2, axis=1)
    p = with_projection(pred_of(square), lifted(square), alpha, near, lambda: 1 / 0)
    assert p.best == 0
    # no pre-label: the old rule (SAM's answer kept where it agrees with the projection)
    p = with_projection(pred_of(square), lifted(shifted), alpha, None, lambda: 1 / 0)
    assert p.n == 2 and p.best == 1


def test_lifted_mask_kept_where_it_agrees_with_the_image_better():
    rgb, alpha, square, shifted = scene()
    t = agreement.image_terms(rgb, alpha)
    p = with_projection(pred_of(square), lifted(square), alpha, shifted, lambda: t)
    assert p.best == 0

"""Which of SAM's multimask candidates a click on a class means.

SAM answers one point with up to three nested candidates (part, object, whole) plus the
single-mask output, and picks by predicted IoU; on a person that is often the whole person (a
click on a jacket gives candidate 4 of 4, the silhouette). The class the annotator labels says
more: a jacket is a part of the person, not all of it, and where the pre-labels (garment prior,
body parts, a Sapiens model) put the class is where its mask should be. Evidence per candidate k:

* ``iou_pred``: SAM's predicted IoU (the tie-breaker it always was);
* agreement with the class's pre-label region (IoU), when the pre-labels hold the class;
* the share of the candidate the pre-labels give to *other* classes (what other classes already
  hold), minus the class's own share: a candidate spilling over the face when Hair is clicked;
* size: a candidate covering more of the person than the class can (``MAX_SHARE``) is penalized.

**Growing** (``at``, the clicked pixel, given where the pre-labels call it another class D: the
click asks for C beyond its pre-label region, which already shows C, issue 26): a candidate's
agreement with C's region says nothing then (the whole person agrees best with it); what counts
is its *new* part (outside C's region): penalized by the share of it the pre-labels give to
classes other than C and D (a Lower_Clothing click where the prior says Upper_Clothing may
take Upper_Clothing, not the legs), and a candidate without the clicked pixel is out. Measured on devdata (docs/label_effort.md).

Only static evidence (the pre-label map of the view, the scan mask), so a label map stays a pure
function of the prompts (an object's mask never depends on the order other objects were made).
The "next mask" key still cycles all candidates.
"""
from __future__ import annotations

import numpy as np

from hcdata.classes import CLASS_ID, IGNORE

# The most of a person's silhouette one class can plausibly cover in a view.
MAX_SHARE = {CLASS_ID[n]: s for n, s in {
    "Apparel": 0.85, "Upper_Clothing": 0.6, "Lower_Clothing": 0.6, "Torso": 0.5, "Hair": 0.35,
    "Face_Neck": 0.3}.items()}
DEFAULT_MAX_SHARE = 0.2  # limbs, hands, feet, shoes, socks, lips, teeth, tongue
W_PRIOR, W_OTHER, W_SIZE = 1.0, 1.0, 2.0
GROW = True  # False: a click's pixel is not weighed (the choice before issue 26, for benchmarks)


def candidate_scores(masks, iou_pred: np.ndarray, cls: int, alpha: np.ndarray,
                     prelabel: np.ndarray | None = None, min_region: int = 16,
                     at: tuple[int, int] | None = None) -> np.ndarray:
    """Score per candidate (higher is better); ``masks`` a K-sequence of H×W bool (or a callable
    i -> mask), ``prelabel`` the view's pre-label map (class ids, 255 unknown) or None. ``at``:
    the clicked pixel (row, col); where the pre-labels give it another class, the click grows
    the class out of its pre-label region (module docstring: "growing")."""
    k = len(iou_pred)
    get = masks if callable(masks) else (lambda i: masks[i])
    alpha = alpha.astype(bool)
    n_alpha = max(int(alpha.sum()), 1)
    region = others = None
    if prelabel is not None:
        region = (prelabel == cls) & alpha
        if int(region.sum()) < min_region:
            region = None
        others = (prelabel != cls) & (prelabel != IGNORE) & alpha
    cap = MAX_SHARE.get(int(cls), DEFAULT_MAX_SHARE)
    out = np.asarray(iou_pred, np.float64).copy()
    if GROW and prelabel is not None and at is not None and prelabel[at] != cls:
        spill = others & (prelabel != prelabel[at])  # classes the click did not touch
        own = region if region is not None else np.zeros_like(alpha)
        for i in range(k):
            m = get(i) & alpha
            new = m & ~own
            n = int(new.sum())
            if not m[at] or n == 0:
                out[i] -= 10.0
                continue
            out[i] -= W_SIZE * max(0.0, int(m.sum()) / n_alpha - cap)
            out[i] -= W_OTHER * int((new & spill).sum()) / n
        return out
    for i in range(k):
        m = get(i) & alpha
        n = int(m.sum())
        if n == 0:
            out[i] -= 10.0  # an empty candidate is never the answer to a positive click
            continue
        share = n / n_alpha
        out[i] -= W_SIZE * max(0.0, share - cap)
        if region is not None:
            inter = int((m & region).sum())
            out[i] += W_PRIOR * inter / (n + int(region.sum()) - inter)
            out[i] -= W_OTHER * max(0.0, int((m & others).sum()) / n - inter / n)
    return out


def choose(pred, cls: int, alpha: np.ndarray, prelabel: np.ndarray | None = None,
           at: tuple[int, int] | None = None) -> int:
    """The candidate of a Prediction a click on ``cls`` means (see module docstring); engines
    without candidate scores (classical) keep their own pick."""
    if pred.n <= 1 or not np.any(pred.scores):
        return pred.best
    if pred.n == 4 and pred.best == 0:
        return 0  # several points: SAM's single-mask output (the points resolve the ambiguity)
    first = 1 if pred.n == 4 else 0  # one point: among the three multimask outputs
    s = candidate_scores(lambda i: pred.mask(i + first), pred.scores[first:], cls, alpha, prelabel, at=at)
    return first + int(np.argmax(s))

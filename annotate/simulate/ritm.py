"""A simulated annotator with the protocol of interactive-segmentation papers (RITM, SimpleClick).

For one class in one view, each next click goes to the interior-most point of the largest error
region: the connected components (8-connectivity) of the false negatives (ground truth is the
class, the label map is not) and of the false positives (the label map says the class, ground
truth does not) are ranked by pixel count; inside the largest, the click lands on the maximum of
the exact Euclidean distance transform of the region padded by one background pixel (so the image
border counts as a boundary, as in RITM's ``get_next_points``). Ties go to the first pixel in
row-major order. A click in a false-negative region is positive, in a false-positive one
negative. The class stops when its IoU reaches the target or after ``cap`` clicks (20 in the
papers); a capped class counts the cap.

:func:`simulate_view` runs that loop for every ground-truth class of a view on a label map
composed like annotate's (docs/annotate.md, "Overlap priority"): a start map (empty, pre-labels
or fused labels), then one mask per clicked class in order of its latest click, so the fix the
annotator just made is on top. A class's mask comes from the engine (annotate.engines'
``predict``) fed with its automatic prompt points (propagated from other views; they cost no
click), the simulated clicks, and as ``mask_input`` the class's known mask (first call) or the
previous call's low-res logits (the chain SAM's own predictor uses).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from hcdata.classes import IGNORE

from annotate.engines import Embedding, Engine
from annotate.engines.choice import choose
from annotate.views.surface import mask_input_logits

from annotate.simulate.regions import Click, iou, next_click
from annotate.simulate.scan import ScanClick

CAP = 20  # clicks per class per view (NoC papers)


@dataclass
class ClassPrompt:
    """What is known about one class in a view before the annotator clicks it."""

    points: list[Click] = field(default_factory=list)  # automatic points (propagated)
    mask: np.ndarray | None = None  # H×W bool known mask, given as mask_input on the first call
    apply: bool = False  # predict the class's mask from the prompt before any click
    box: np.ndarray | None = None  # (x0, y0, x1, y1) around the known mask, for SAM engines


@dataclass
class ViewResult:
    labels: np.ndarray  # H×W uint8 final label map
    clicks: dict[int, int]  # clicks spent per ground-truth class
    iou: dict[int, float]  # final IoU per ground-truth class (on the composed map)
    capped: list[int]  # classes that used the cap without reaching the target
    # per threshold, per class: clicks until its IoU first reached the threshold (the cap if it
    # never did): NoC at lower thresholds from the same click sequence, as RITM counts them
    reached: dict[float, dict[int, int]] = field(default_factory=dict)
    engine_failures: int = 0  # predict calls the engine raised on


class _Object:
    """One class's prompt chain in a view."""

    def __init__(self, prompt: ClassPrompt, cls: int = -1, evidence: np.ndarray | None = None,
                 choice: bool = True):
        self.prompt, self.cls, self.evidence, self.choice = prompt, cls, evidence, choice
        self.clicks: list[Click] = []
        self.low: np.ndarray | None = None
        self.mask: np.ndarray | None = None
        self.failures = 0  # clicks the engine raised on (the mask stays as it was)

    def predict(self, engine: Engine, emb: Embedding, region: np.ndarray) -> None:
        pts = self.prompt.points + self.clicks
        if not any(p.positive for p in pts):
            self.mask = np.zeros(region.shape, bool)  # the tool shows nothing without a positive
            return
        coords = np.array([[p.x, p.y] for p in pts], np.float64)
        labels = np.array([1.0 if p.positive else 0.0 for p in pts], np.float32)
        mask_input = self.low
        if mask_input is None and self.prompt.mask is not None and engine.family in ("sam", "sam2"):
            mask_input = mask_input_logits(self.prompt.mask, np.ones_like(self.prompt.mask, bool), engine.family)
        try:
            sam = engine.family != "classical"
            box = {"box": self.prompt.box} if sam and self.prompt.box is not None else {}
            pred = engine.predict(emb, coords, labels, mask_input if sam else None, region, **box)
        except cv2.error:
            # GrabCut asserts when a negative seed disc covers every positive seed (no
            # foreground samples left): the tool shows no new mask, the click still counted.
            self.failures += 1
            if self.mask is None:
                self.mask = np.zeros(region.shape, bool)
            return
        if engine.family != "classical" and self.cls >= 0 and self.choice:
            pred.best = choose(pred, self.cls, region, self.evidence)  # as annotate's session does
        self.mask = pred.mask(pred.best) & region
        if engine.family != "classical":
            self.low = pred.low_res[pred.best]


def compose(start: np.ndarray, alpha: np.ndarray, objects: dict[int, _Object]) -> np.ndarray:
    """Start map, minus the start's pixels of every class that has a mask, then the masks in
    order (later wins); 0 outside the scan mask."""
    lab = start.copy()
    for c, ob in objects.items():
        if ob.mask is not None:
            lab[lab == c] = IGNORE
    for c, ob in objects.items():
        if ob.mask is not None:
            lab[ob.mask] = c
    lab[~alpha] = 0
    return lab


def simulate_view(engine: Engine, emb: Embedding, alpha: np.ndarray, gt: np.ndarray,
                  start: np.ndarray, prompts: dict[int, ClassPrompt] | None = None,
                  target: float = 0.85, cap: int = CAP, on_click=None,
                  thresholds: tuple[float, ...] = (), evidence: np.ndarray | None = None,
                  choice: bool = True) -> ViewResult:
    """Label one view: every ground-truth class (largest first) clicked until its IoU on the
    composed label map reaches ``target`` or ``cap`` clicks. ``gt`` uses IGNORE (255) for
    unknown pixels, which are not scored. ``on_click(cls, click, labels)`` is called after each
    click with the composed map (for propagation and budget snapshots). ``evidence``: the view's
    pre-label map, which the candidate choice reads (engines/choice.py), as annotate's session
    reads its pre-label layer; ``choice=False``: SAM's own pick by predicted IoU (what a
    per-image SAM tool shows)."""
    alpha = alpha.astype(bool)
    valid = alpha & (gt != IGNORE)
    prompts = dict(prompts or {})
    objects: dict[int, _Object] = {}
    for c, p in prompts.items():
        if p.apply:
            ob = objects[c] = _Object(p, c, evidence, choice)
            ob.predict(engine, emb, alpha)
    lab = compose(start, alpha, objects)
    classes, counts = np.unique(gt[valid], return_counts=True)
    order = [int(c) for c in classes[np.lexsort((classes, -counts))]]
    clicks: dict[int, int] = {}
    capped = []
    reached: dict[float, dict[int, int]] = {t: {} for t in thresholds}
    for c in order:
        g = gt == c
        n = 0
        while True:
            now = iou(lab == c, g, valid)
            for t in thresholds:
                if now >= t:
                    reached[t].setdefault(c, n)
            if now >= target:
                break
            if n >= cap:
                capped.append(c)
                break
            click = next_click(lab == c, g, valid)
            if click is None:
                break
            ob = objects.pop(c, None) or _Object(prompts.get(c, ClassPrompt()), c, evidence, choice)
            objects[c] = ob  # the class just clicked goes on top
            ob.clicks.append(click)
            ob.predict(engine, emb, alpha)
            n += 1
            lab = compose(start, alpha, objects)
            if on_click is not None:
                on_click(c, click, lab)
        clicks[c] = n
        for t in thresholds:
            reached[t].setdefault(c, cap)  # stopped (cap or target) before reaching t
    ious = {c: iou(lab == c, gt == c, valid) for c in order}
    failures = sum(ob.failures for ob in objects.values())
    return ViewResult(lab, clicks, ious, capped, reached, failures)


class RitmAnnotator:
    """The per-object protocol through the real session, as a strategy of simulate_session:
    views in ``ann.views`` order; in each, every ground-truth class largest first, clicked by
    :func:`next_click` (largest 8-connected false-negative / false-positive region of the class,
    positive / negative) until its IoU in that view reaches ``target`` or ``per_class`` clicks.
    ``fuse``: a view is marked done (its labels fill the others' unlabelled pixels,
    prompts.DEFAULT_FILL) when the annotator moves on from it."""

    undo = False

    def __init__(self, target: float = 0.9, per_class: int = CAP, fuse: bool = False):
        self.target, self.per_class, self.fuse = target, per_class, fuse
        self.vi, self.done_classes, self.count = 0, set(), {}

    def next(self, ann, truth, maps):
        while self.vi < len(ann.views):
            v = ann.views[self.vi]
            gt, valid = truth.gt[v], truth.valid[v]
            classes, counts = np.unique(gt[valid], return_counts=True)
            for c in [int(c) for c in classes[np.lexsort((classes, -counts))]]:
                if c in self.done_classes:
                    continue
                lab = maps[v] == c
                if self.count.get(c, 0) >= self.per_class or iou(lab, gt == c, valid) >= self.target:
                    self.done_classes.add(c)
                    continue
                k = next_click(lab, gt == c, valid)
                if k is None:
                    self.done_classes.add(c)
                    continue
                self.count[c] = self.count.get(c, 0) + 1
                return ScanClick(v, k.x, k.y, k.positive, c, 0.0)
            if self.fuse:
                ann.set_done(v, True)
                maps.update({u: ann.labels(u) for u in ann.views})
            self.vi, self.done_classes, self.count = self.vi + 1, set(), {}
        return None

    def told(self, c, undone: bool) -> None:
        pass

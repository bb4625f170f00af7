"""Simulated annotators labelling a whole scan through the real session (:class:`Annotation`).

The driver (:func:`simulate_session`) asks an annotator strategy for its next action, performs
it through ``Annotation.click`` / ``Annotation.stroke`` (no flags by default: the UI's defaults,
prompts.DEFAULT_CARRY; ``propagate=False`` makes a per-image tool, nothing reaches other views),
re-reads the label maps and scores the scan: mIoU over the classes of its ground truth, IoU
pooled over the views. Strategies (annotate/simulate/):

* ``plain`` (plain.py): the largest wrong region, no undo, no brush: what a person who knows
  nothing of the tool's layers does;
* ``oracle`` (oracle.py): the region whose fix raises the scan mIoU most, undo of a click that
  made it worse, optionally the lifted brush;
* ``ritm`` (ritm.py): the per-object protocol of the interactive-segmentation papers, view after
  view, class after class, each to an IoU target.

A strategy has ``undo`` (whether the driver undoes an action that lowered the scan mIoU),
``next(ann, truth, maps)`` (the next ScanClick / ScanStroke, or None when it has nothing left)
and ``told(action, undone)`` (what became of it).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from hcdata.classes import IGNORE, NUM_CLASSES

CAP = 60  # clicks per scan (the cap the effort goal's first measurement used)


@dataclass
class Truth:
    """Ground truth of a scan's views: class maps (IGNORE = not scored) and the scored pixels."""

    gt: dict[str, np.ndarray]
    valid: dict[str, np.ndarray]

    @classmethod
    def from_maps(cls, gt: dict[str, np.ndarray], alpha: dict[str, np.ndarray],
                  min_class_px: int = 0) -> "Truth":
        """``min_class_px``: a class with fewer ground-truth pixels than this over all the
        views is not scored (its pixels become IGNORE): a 2-px wrist sliver of a scan's labels
        otherwise weighs in its mIoU as much as the hair (0: every class is scored)."""
        g = {v: np.where(alpha[v], m, IGNORE).astype(np.uint8) for v, m in gt.items()}
        if min_class_px > 0:
            counts = sum(np.bincount(m.ravel(), minlength=256) for m in g.values())
            few = np.flatnonzero((counts > 0) & (counts < min_class_px))
            few = few[few != IGNORE]
            if len(few):
                g = {v: np.where(np.isin(m, few), IGNORE, m).astype(np.uint8) for v, m in g.items()}
        return cls(g, {v: alpha[v].astype(bool) & (g[v] != IGNORE) for v in g})


def confusion(truth: Truth, maps: dict[str, np.ndarray]) -> np.ndarray:
    """NUM_CLASSES × 256 pixel counts (ground truth × label map) pooled over the views."""
    conf = np.zeros((NUM_CLASSES, 256), np.int64)
    for v, g in truth.gt.items():
        ok = truth.valid[v]
        conf += np.bincount(g[ok].astype(np.int64) * 256 + maps[v][ok],
                            minlength=NUM_CLASSES * 256).reshape(NUM_CLASSES, 256)
    return conf


def miou(conf: np.ndarray) -> float:
    """Mean over the classes present in the ground truth of their pooled IoU."""
    present = np.flatnonzero(conf.sum(1))
    inter = conf[present, present].astype(np.float64)
    union = conf[present].sum(1) + conf[:, present].sum(0) - inter
    return float(np.mean(inter / union)) if len(present) else 1.0


@dataclass
class ScanClick:
    view: str
    x: float
    y: float
    positive: bool
    cls: int
    gain: float  # the region's exact gain in scan mIoU, were it fixed
    undone: bool = False  # the click lowered the scan mIoU and the annotator undid it


@dataclass
class ScanStroke:
    """A brush stroke (annotate's layer 5, on top of every mask) over one error region."""

    view: str
    cls: int
    radius: float
    points: list[list[float]]
    gain: float
    undone: bool = False
    first: tuple[int, int] = (0, 0)  # the region's first pixel (row, col): not painted twice












@dataclass
class SessionRun:
    curve: list[float]  # scan mIoU after 0, 1, 2, ... actions
    clicks: list = field(default_factory=list)  # the actions: ScanClick, or ScanStroke (brush)
    seconds_per_click: list[float] = field(default_factory=list)  # action + relabel of all views

    def noc(self, target: float, cap: int) -> int:
        """Actions until the scan mIoU first reached ``target`` (``cap`` when it never did)."""
        return next((i for i, m in enumerate(self.curve) if m >= target), cap)

    def at(self, budget: int) -> float:
        return self.curve[min(budget, len(self.curve) - 1)]

    @property
    def strokes(self) -> int:
        return sum(isinstance(c, ScanStroke) for c in self.clicks)


def simulate_session(ann, truth: Truth, target: float = 0.85, cap: int = CAP,
                     click_kwargs: dict | None = None, undo: bool = True, brush: bool = False,
                     on_click=None, annotator="oracle", on_step=None) -> SessionRun:
    """Act on the scan until its mIoU over ``ann.views`` reaches ``target`` or ``cap`` actions.
    ``annotator``: "oracle" (default; with ``undo`` and ``brush``), "plain", "ritm", or a
    strategy object. ``click_kwargs`` go to every ``ann.click`` (none: the UI's defaults;
    ``propagate=False``: nothing carried, a per-image tool). Every stroke counts as one action.
    ``on_click(action, score)`` is called after each action; ``on_step(action, before, after,
    reply)`` before its undo is decided, with the label maps of every view before and after it
    and the session's reply (bench/diag_clicks.py)."""
    strat = make_annotator(annotator, undo=undo, brush=brush) if isinstance(annotator, str) else annotator
    maps = {v: ann.labels(v) for v in ann.views}
    run = SessionRun([miou(confusion(truth, maps))])
    lift = (click_kwargs or {}).get("lift", (click_kwargs or {}).get("propagate", True))
    while run.curve[-1] < target and len(run.clicks) < cap:
        c = strat.next(ann, truth, maps)
        if c is None:
            break
        t0 = time.perf_counter()
        if isinstance(c, ScanStroke):
            reply = ann.stroke(c.view, c.cls, c.radius, c.points, lift=bool(lift))
        else:
            reply = ann.click(c.view, c.x, c.y, c.positive, c.cls, **(click_kwargs or {}))
        new = {v: ann.labels(v) for v in ann.views}
        run.seconds_per_click.append(time.perf_counter() - t0)
        if on_step is not None:
            on_step(c, maps, new, reply)
        run.clicks.append(c)
        score = miou(confusion(truth, new))
        if strat.undo and score < run.curve[-1]:
            ann.undo(c.view)  # the action still counts; the undo key costs none
            c.undone = True
            run.curve.append(run.curve[-1])
        else:
            maps = new
            run.curve.append(score)
        strat.told(c, c.undone)
        if on_click is not None:
            on_click(c, run.curve[-1])
    return run


def make_annotator(name: str, undo: bool = True, brush: bool = False, **kw):
    """A strategy by name: "oracle" (undo, brush as given), "plain", "ritm"."""
    if name == "oracle":
        from annotate.simulate.oracle import OracleAnnotator
        return OracleAnnotator(undo=undo, brush=brush)
    if name == "plain":
        from annotate.simulate.plain import PlainAnnotator
        return PlainAnnotator(**kw)
    if name == "ritm":
        from annotate.simulate.ritm import RitmAnnotator
        return RitmAnnotator(**kw)
    raise ValueError(f"annotator {name!r}: plain, oracle or ritm")

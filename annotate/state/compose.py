"""Prompts -> masks -> label maps: the layer order of docs/annotate.md ("Overlap priority").

Layers of a view's label map, lowest first:
  1. outside the scan mask (alpha == 0): 0 (Background), never changed;
  2. body prior: the ``parts`` pass inside the scan mask (255 where no body part);
  3. propagated prior: labels warped from the views in ``prior_from`` (their own layers 4-5
     plus body prior, never their propagated prior, so there is no recursion);
  4. one mask per (class, object), in order of the object's first point; where masks overlap, the
     later object wins unless the earlier one's own click is nearer (overlap.py);
  5. brush strokes in order; the eraser puts back layers 1-3 under it.
Masks and strokes are clipped to the scan mask. Holes and disconnected parts are kept as is.
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np

from hcdata.classes import IGNORE, body_prior_labels

from annotate.engines import Prediction
from annotate.engines.choice import choose
from annotate.state import agreement, edits, overlap, reach
from annotate.state.strokes import stroke_mask  # also imported from here (annotate.session, tests)


class _LRU(OrderedDict):
    def __init__(self, capacity: int):
        super().__init__()
        self.capacity = capacity

    def get(self, key, default=None):
        if key in self:
            self.move_to_end(key)
            return self[key]
        return default

    def put(self, key, value):
        self[key] = value
        self.move_to_end(key)
        while len(self) > self.capacity:
            self.popitem(last=False)



class Crop:
    """A mask stored as its bounding box: painting it costs the object's size, not the image's
    (a hand is 20×30 px of a 512² view)."""

    __slots__ = ("m", "shape", "x0", "y0")

    def __init__(self, mask: np.ndarray):
        self.shape = mask.shape
        ys = np.flatnonzero(mask.any(1))
        xs = np.flatnonzero(mask.any(0))
        if len(ys):
            self.y0, self.x0 = int(ys[0]), int(xs[0])
            self.m = np.ascontiguousarray(mask[ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1])
        else:
            self.y0 = self.x0 = 0
            self.m = np.zeros((0, 0), bool)

    def window(self, arr: np.ndarray) -> np.ndarray:
        h, w = self.m.shape
        return arr[self.y0:self.y0 + h, self.x0:self.x0 + w]

    def full(self) -> np.ndarray:
        out = np.zeros(self.shape, bool)
        self.window(out)[...] = self.m
        return out


def _packed(mask: np.ndarray) -> Crop:
    return Crop(mask)


def _unpacked(p: Crop) -> np.ndarray:
    return p.full()


def prompt_chain(pts: list[dict]) -> tuple:
    """An object's prompts as a hashable chain: (x, y, positive) per point, ("box", x0, y0, x1, y1)
    per box. Rounded to 1/1000 px so equal prompts from a file and from the UI are one key."""
    out = []
    for p in pts:
        if "box" in p:
            out.append(("box", *(round(float(v), 3) for v in p["box"])))
        else:
            out.append((round(p["x"], 3), round(p["y"], 3), bool(p["positive"])))
    return tuple(out)


def chain_inputs(chain: tuple, lifted=None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """coords N×2, labels N (1/0) and the latest box (or None) of a chain; a lifted element
    ("lift", view, digest) or a pre-label head ("pre", cls) stands for its sampled points
    (``lifted(el)`` gives them)."""
    pts = []
    box = None  # the latest box: a box prompt, or a lifted mask's box
    for c in chain:
        if c[0] in ("lift", "pre"):
            lp = lifted(c)
            pts.extend((x, y, True) for x, y in lp.points)
            if lp.box is not None:  # a carried box yields to a positive click outside it
                box = edits.box_for_clicks(lp.box, chain)
        elif c[0] == "box":
            box = np.array(c[1:], np.float64)
        else:
            pts.append(c)
    coords = np.array([c[:2] for c in pts], np.float64).reshape(-1, 2)
    labels = np.array([1.0 if c[2] else 0.0 for c in pts], np.float32)
    return coords, labels, box


# A lifted object's mask in a view nobody has clicked yet: SAM decodes the projected mask's
# prompt, and its answer is kept only where it agrees with the projection (IoU at least this);
# else the projection itself is the mask. Small parts (a foot, an ankle of skin) come back from
# SAM as the shoe or the whole leg, and the annotator never sees the views they land in.
LIFT_AGREE = 0.5


PRE_AGREE = 0.5  # a lifted choice this far from the view's pre-label region of its class (IoU)
# is weighed against it by agreement with the view's image (agreement.py)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return int((a & b).sum()) / max(int((a | b).sum()), 1)


def with_projection(pred: Prediction, lp, region: np.ndarray, pre: np.ndarray | None = None,
                    terms=None, family: str = "sam") -> Prediction:
    """``pred`` (SAM's answer to a lifted prompt ``lp``) with the projected mask itself as one
    more candidate, the chosen one when SAM's choice disagrees with it (IoU < LIFT_AGREE); the
    "next mask" key cycles through it too. ``pre``: the view's pre-label region of the class
    (or None), one more candidate; where the choice so far disagrees with it (IoU < PRE_AGREE),
    SAM's answer, the projection and the pre-label region are ranked by agreement with the
    view's image (``terms()``: agreement.image_terms of the view) and the best is chosen."""
    from annotate.views.surface import mask_input_logits

    proj = lp.mask & region
    m = pred.mask(pred.best)
    n = pred.n
    choice = pred.best if _iou(m, proj) >= LIFT_AGREE else n
    extra = [lp.mask_input[None].astype(pred.low_res.dtype)]
    if pre is not None:
        extra.append(mask_input_logits(pre, region, family)[None].astype(pred.low_res.dtype))
        chosen = m if choice == pred.best else proj
        if _iou(chosen, pre) < PRE_AGREE:
            t = terms()
            ranked = [(agreement.score(t, c), -k, i) for k, (i, c) in
                      enumerate(((choice, chosen), (n if choice == pred.best else pred.best,
                                                     proj if choice == pred.best else m), (n + 1, pre)))]
            choice = max(ranked)[2]
    low = np.concatenate([pred.low_res] + extra, 0)
    extra_masks = {n: proj, n + 1: pre}
    return Prediction(None, np.append(pred.scores, [0.0] * len(extra)), low, choice,
                      make=lambda i: extra_masks[i] if i >= n else pred.mask(i), n=n + len(extra))


class ObjectMasks:
    """One object's result for its current chain: candidate count, SAM's pick, and the candidate
    masks made so far, bit-packed (an object costs H·W/8 bytes, not a K×H×W prediction)."""

    __slots__ = ("best", "chain", "held", "low", "n", "packed")

    def __init__(self, chain: tuple, pred: Prediction, idx: int):
        self.chain, self.n, self.best = chain, pred.n, pred.best
        self.packed = {idx % pred.n: _packed(pred.mask(idx % pred.n))}
        # The chain's last low-res logits: the next click on this object starts from them
        # whatever the prefix cache evicted (so a long session never re-runs whole chains).
        # (a copy: a view would keep all K candidates' logits alive)
        self.low = pred.low_res[pred.best].copy() if pred.low_res is not None else None
        self.held = getattr(pred, "held", None)  # compose's mask of the chain (SAM engines)


class Composer:
    """Mixin of Annotation: masks per object and the composed label maps (cached).

    Caches hold results, never inputs: every cached value equals what a cold start computes
    from prompts.json (the engines are deterministic), so evicting one only costs time.
    """

    OBJECT_PREFIXES = 256  # low-res logits and masks of click-chain prefixes (undo, extension)
    STROKE_MASKS = 4096

    def _init_caches(self) -> None:
        self._objects: dict[tuple[str, str], ObjectMasks] = {}
        self._low = _LRU(self.OBJECT_PREFIXES)
        self._recent = _LRU(self.OBJECT_PREFIXES)  # (view, key, chain) -> ObjectMasks: free undo
        self._stroke_masks = _LRU(self.STROKE_MASKS)
        self._labels: dict[str, np.ndarray] = {}
        self._own: dict[str, np.ndarray] = {}  # labels without the propagated prior
        self.last_share: dict[str, float] = {}  # labelled share per view, as last composed
        self._chains = _LRU(4096)  # (view, point ids) -> chain: prompts never change in place
        self._groups: dict[str, list] = {}  # view -> objects(view), until its prompts change
        self._removal_cands = _LRU(self.OBJECT_PREFIXES)  # (view, x, y) -> candidate Crops
        self._removals = _LRU(self.OBJECT_PREFIXES)  # (view, x, y, keep) -> Crop

    def plain_chain(self, view: str, pts: list[dict]) -> tuple:
        """prompt_chain, memoized on the points' ids (a stored prompt is never mutated)."""
        ids = (view, *(p.get("id") for p in pts))
        if None in ids:
            return prompt_chain(pts)
        hit = self._chains.get(ids)
        if hit is None:
            hit = prompt_chain(pts)
            self._chains.put(ids, hit)
        return hit

    @staticmethod
    def object_key(cls: int, obj: int = 0) -> str:
        return f"{cls}:{obj}"

    def objects(self, view: str) -> list[tuple[str, list[dict]]]:
        """(key, points) per (class, object) in order of first point: the overlap order."""
        hit = self._groups.get(view)
        if hit is None:
            groups: dict[str, list[dict]] = {}
            for p in self.state["views"][view]["points"]:
                groups.setdefault(self.object_key(p["class"], p.get("object", 0)), []).append(p)
            hit = self._groups[view] = list(groups.items())
        return hit

    def predict_object(self, view: str, pts: list[dict], known: ObjectMasks | None = None) -> Prediction | None:
        """The object's prediction: SAM is run along the click chain, feeding each step's
        low-res mask into the next (one decoder call per new click; prefixes are cached, and
        ``known``, the object's previous result, is a prefix too)."""
        chain = self.object_chain(view, pts)
        if not any(c[0] in ("box", "lift", "pre") or c[2] for c in chain):
            return None
        emb = self.embedding(view)
        region = self.pixels(view)["alpha"]

        def lifted(el):
            return self.pre_prompt(view, el[1]) if el[0] == "pre" else self.lift_prompt(view, el)

        keep = tuple(edits.positive_clicks(chain))

        def removal(x, y):
            return self.removal_at(view, x, y, keep)

        if self.engine.family == "classical":
            coords, labels, box = chain_inputs(chain, lifted)
            pred = self.engine.predict(emb, coords, labels, None, region, box=box)
            return edits.edited(pred, chain, removal, region)
        pre = self.base_labels(view) if self.use_prior else None  # read by the choice and the cut
        shown = self.class_region(view, pts, pre)  # what the pre-labels show as the class (reach)
        # the same when large enough to start an object: the lift choice's pre-label candidate
        pre_reg = shown if shown is not None and int(shown.sum()) >= edits.MIN_REGION else None
        reach_from = (shown if reach.BARE else pre_reg) if reach.applies(chain) else None
        # a step continues from the previous one's low-res logits and the mask it showed (what a
        # positive click may not take away again, reach.spill_step, and a negative click may not
        # grow, edits.within)
        start, low, held = 0, None, None
        for i in range(len(chain) - 1, 0, -1):
            if known is not None and known.low is not None and known.held is not None \
                    and known.chain == chain[:i]:
                start, low, held = i, known.low, known.held.full()
                break
            hit = self._low.get((view, chain[:i]))
            if hit is not None:
                start, (low, crop) = i, hit
                held = crop.full()
                break
        if start == 0 and chain[0][0] == "pre":  # the pre-label region is the first mask prompt
            start, low = 1, lifted(chain[0]).mask_input
        for i in range(start, len(chain)):
            coords, labels, box = chain_inputs(chain[: i + 1], lifted)
            if i == 0 and chain[0][0] == "lift":  # the source's projected mask as SAM's mask prompt
                low = lifted(chain[0]).mask_input
            pred = self.engine.predict(emb, coords, labels, low, region, box=box)
            # the candidate the class means (engines/choice.py); the chain continues from it
            pred.best = choose(pred, int(pts[0]["class"]), region, pre,
                               at=reach.first_click_pixel(chain, i, region.shape))
            pred = reach.limit_step(pred, chain, i, reach.reach_source(chain, reach_from, held), region,
                                    self.engine.family, pre)
            if i == 0 and chain[0][0] == "lift":
                pred = with_projection(pred, lifted(chain[0]), region, pre_reg,
                                       lambda: self.image_terms(view), self.engine.family)
            pred = edits.within(pred, chain, i, held)
            pred = reach.spill_step(pred, chain, i, int(pts[0]["class"]), pre, held, region,
                                    self.engine.family)
            low = pred.low_res[pred.best].copy()  # not a view: it would pin all K candidates
            held = pred.mask(pred.best)
            self._low.put((view, chain[: i + 1]), (low, Crop(held)))
        out = edits.edited(pred, chain, removal, region)
        out.held = Crop(held)  # the chain's own mask before the promises: the next step's `held`
        return out

    def object_chain(self, view: str, pts: list[dict]) -> tuple:
        """The object's chain: its prompts (lifted entries resolved); with
        edits.SEED_WITH_PRELABEL headed by ("pre", cls) when it is object 0 of a class the
        pre-labels hold and its first entry is a click."""
        chain = self.chain_of(view, pts)
        if (edits.SEED_WITH_PRELABEL and pts and "lift" not in pts[0] and int(pts[0].get("object", 0)) == 0
                and self.pre_prompt(view, int(pts[0]["class"])) is not None):
            return (("pre", int(pts[0]["class"])),) + chain
        return chain

    def pre_prompt(self, view: str, cls: int):
        """The pre-label region of ``cls`` in the view as a mask prompt (None: too small; none
        without the pre-label layer)."""
        px = self.pixels(view)
        pre = px.setdefault("pre", {})
        if cls not in pre:
            region = (self.base_labels(view) == cls) & px["alpha"] if self.use_prior else None
            pre[cls] = None if region is None else edits.pre_prompt(region, px["alpha"], self.engine.family)
        return pre[cls]

    def class_region(self, view: str, pts: list[dict], pre: np.ndarray | None) -> np.ndarray | None:
        """The pixels the view's pre-label map ``pre`` (None: pre-labels off) gives an object's
        class when it is object 0 (maybe none), else None: where its clicks reach from
        (reach.zone)."""
        if not edits.PROMISES or pre is None or not pts or int(pts[0].get("object", 0)) != 0:
            return None
        return (pre == int(pts[0]["class"])) & self.pixels(view)["alpha"]

    def image_terms(self, view: str) -> dict:
        px = self.pixels(view)
        if "terms" not in px:
            px["terms"] = agreement.image_terms(px["rgb"], px["alpha"])
        return px["terms"]

    def removal_at(self, view: str, x: float, y: float, keep: tuple) -> np.ndarray:
        """The region a negative click at (x, y) removes (edits.removal_region): one decoder
        call per point, cached."""
        pkey = (view, round(float(x), 3), round(float(y), 3))
        hit = self._removals.get(pkey + (keep,))
        if hit is None:
            cands = self._removal_cands.get(pkey)
            px = self.pixels(view)
            if cands is None:
                pred = self.engine.predict(self.embedding(view), np.array([[x, y]], np.float64),
                                           np.ones(1, np.float32), None, px["alpha"])
                cands = [Crop(pred.mask(i)) for i in range(pred.n)]
                self._removal_cands.put(pkey, cands)
            hit = Crop(edits.removal_region((c.full() for c in cands), x, y, keep, px["alpha"]))
            self._removals.put(pkey + (keep,), hit)
        return hit.full()

    def object_masks(self, view: str, key: str, pts: list[dict], idx: int | None) -> ObjectMasks | None:
        """The object's cached result, recomputed only when its chain changed (or a candidate
        not made yet is asked for: one decoder call through the prefix cache)."""
        chain = self.object_chain(view, pts)
        ent = self._objects.get((view, key))
        if ent is None or ent.chain != chain:
            ent = self._recent.get((view, key, chain))
            if ent is not None:
                self._objects[(view, key)] = ent
        if ent is not None and ent.chain == chain and (idx is None or idx % ent.n in ent.packed):
            return ent
        pred = self.predict_object(view, pts, known=self._objects.get((view, key)))
        if pred is None:
            self._objects.pop((view, key), None)
            return None
        want = pred.best if idx is None else idx
        if ent is not None and ent.chain == chain:
            ent.packed[want % ent.n] = _packed(pred.mask(want % pred.n))
            return ent
        ent = ObjectMasks(chain, pred, want)
        self._objects[(view, key)] = ent
        self._recent.put((view, key, chain), ent)
        return ent

    def masks(self, view: str) -> list[tuple[str, int, np.ndarray, int, int]]:
        """(key, class, mask, chosen index, n candidates) per object, in overlap order."""
        return [(k, c, crop.full(), i, n) for k, c, crop, i, n in self.mask_crops(view)]

    def mask_crops(self, view: str) -> list[tuple[str, int, Crop, int, int]]:
        """Like masks(), each mask as a Crop."""
        out = []
        choices = self.state["views"][view]["choices"]
        live = set()
        for key, pts in self.objects(view):
            live.add(key)
            ent = self.object_masks(view, key, pts, choices.get(key))
            if ent is None:
                continue
            idx = choices.get(key, ent.best) % ent.n
            if idx not in ent.packed:
                ent = self.object_masks(view, key, pts, idx)
            out.append((key, pts[0]["class"], ent.packed[idx], idx, ent.n))
        for k in [k for k in self._objects if k[0] == view and k[1] not in live]:
            del self._objects[k]  # objects whose points are all gone
        return out

    def stroke_crop(self, view: str, stroke: dict, shape) -> Crop:
        key = (view, stroke["id"], stroke["radius"], len(stroke["points"]), tuple(stroke["points"][-1]))
        hit = self._stroke_masks.get(key)
        if hit is None:
            hit = Crop(stroke_mask(stroke, shape) & self.pixels(view)["alpha"])
            self._stroke_masks.put(key, hit)
        return hit

    def stroke_mask_cached(self, view: str, stroke: dict, shape) -> np.ndarray:
        return self.stroke_crop(view, stroke, shape).full()

    # ------------------------------------------------------------ composing labels
    def base_labels(self, view: str) -> np.ndarray:
        """Layers 1-2: 0 outside the scan mask; inside, the pre-labels: a model's map (--prelabel),
        else the garment-aware prior pass, else the body part map (255 where none says)."""
        px = self.pixels(view)
        if "base" not in px:
            if self.use_prior and view in self.prelabels:  # a model's map (annotate/prelabel/sapiens.py)
                px["base"] = self.prelabels[view].copy()
            elif self.use_prior and px["parts"] is not None:
                px["base"] = body_prior_labels(px["alpha"], px["parts"], px.get("prior"))
            else:
                px["base"] = np.where(px["alpha"], IGNORE, 0).astype(np.uint8)
        return px["base"].copy()

    def _compose(self, view: str, propagated: bool) -> np.ndarray:
        px = self.pixels(view)
        vs = self.state["views"][view]
        lab = self.base_labels(view)
        if propagated and vs["prior_from"]:
            warped = self.propagated_prior(view)
            m = px["alpha"] & (warped != IGNORE)
            lab[m] = warped[m]
        base = lab.copy()
        crops = self.mask_crops(view)
        pre = px["base"]  # read only: the cached layers 1-2 (base_labels above), not a copy
        painted = []  # masks are already clipped to alpha; overlaps: the nearer click (overlap.py)
        for key, cls, crop, _i, _n in crops:
            chain = getattr(self._objects.get((view, key)), "chain", ())
            if chain and chain[0][0] == "pre":  # an object that started from the pre-labels owns them
                gone = (pre == cls) & (lab == cls)
                crop.window(gone)[...] &= ~crop.m
                lab[gone] = IGNORE  # docs/annotate.md: the layer beneath, else unlabelled
            painted.append((cls, crop, np.array(edits.positive_clicks(chain), np.float64).reshape(-1, 2)))
        overlap.paint_objects(lab, painted)
        for s in vs["strokes"]:
            crop = self._stroke_crop_any(view, s, lab.shape)
            if crop is None:
                continue
            win = crop.window(lab)
            win[crop.m] = crop.window(base)[crop.m] if s["class"] is None else s["class"]
        self._keep_promises(view, lab, base, crops)
        return lab

    def _stroke_crop_any(self, view: str, s: dict, shape):
        if "lift" in s:  # a stroke of another view, seen through the surface
            return self.lifted_stroke_crop(view, s)
        return self.stroke_crop(view, s, shape)  # clipped to alpha

    def _keep_promises(self, view: str, lab: np.ndarray, under: np.ndarray, crops) -> None:
        """Every own click keeps its promise in the composed map (edits.keep_promises)."""
        by_key = {k: c for k, _cls, c, _i, _n in crops}
        objs = dict(self.objects(view))

        def key_of(p):
            return self.object_key(p["class"], p.get("object", 0))

        def object_mask(p):
            c = by_key.get(key_of(p))
            return None if c is None else c.full()

        def removal(p):
            ent = self._objects.get((view, key_of(p)))
            chain = ent.chain if ent is not None else self.object_chain(view, objs.get(key_of(p), []))
            keep = tuple(edits.positive_clicks(chain))
            return self.removal_at(view, p["x"], p["y"], keep)

        def covers(s, iy, ix):
            c = self._stroke_crop_any(view, s, lab.shape)
            if c is None:
                return False
            h, w = c.m.shape
            return c.y0 <= iy < c.y0 + h and c.x0 <= ix < c.x0 + w and bool(c.m[iy - c.y0, ix - c.x0])

        vs = self.state["views"][view]
        edits.keep_promises(lab, under, vs["points"], vs["strokes"], object_mask, removal, covers)

    def own_labels(self, view: str) -> np.ndarray:
        with self.lock:
            if view not in self._own:
                self._own[view] = self._compose(view, propagated=False)
            return self._own[view]

    def has_labels(self, view: str) -> bool:
        return view in self._labels

    def labels(self, view: str) -> np.ndarray:
        """The view's label map (uint8 class ids, 255 = unlabelled)."""
        with self.lock:
            self.check_view(view)
            if view not in self._labels:
                if self.state["views"][view]["prior_from"]:
                    self._labels[view] = self._compose(view, propagated=True)
                else:
                    self._labels[view] = self.own_labels(view)
            return self._labels[view]


    def _invalidate(self, views) -> None:
        views = set(views)
        for v in views:
            self._groups.pop(v, None)
        # Own labels change with the view's prompts and with the sources its lifted entries name;
        # a view's propagated prior depends on its sources' own labels.
        own = views | self.lift_dependants(views)
        dependants = {v for v in self.views
                      if set(self.state["views"].get(v, {}).get("prior_from", [])) & own}
        for v in own:
            self._own.pop(v, None)
        for v in own | dependants:
            self._labels.pop(v, None)
            self._dirty.add(v)

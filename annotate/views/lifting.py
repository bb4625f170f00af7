"""Prompts lifted through the scan surface (issue 10): a view's mask or brush stroke, as prompts
and layers of the other views (annotate/views/surface.py does the geometry).

A lifted entry names its source and nothing else: ``{"lift": {"view": S}, "class", "object"}`` in
a target's points (first of its object) or ``{"lift": {"view": S, "stroke": id}, "class"}`` in
its strokes. What it means is recomputed from the source's current prompts, so label maps stay
a pure function of prompts.json, and a target follows its source as the source is corrected.
Sources contribute their own prompts only, never what was lifted into them: no recursion.
"""
from __future__ import annotations

import hashlib

import numpy as np

from annotate.views import surface
from annotate.state.compose import _LRU, _packed, _unpacked, prompt_chain


class _StoredPrompt:
    """A lifted prompt as the cache keeps it: the mask cropped to its box and the mask prompt
    as int8 signs (its logits are exactly +LOGIT, 0 and -LOGIT): about a tenth of the
    MaskPrompt's three full-size arrays (512 cached entries at 512² held 400 MB)."""

    __slots__ = ("box", "crop", "empty", "labels", "points", "signs")

    def __init__(self, lp: surface.MaskPrompt):
        self.points, self.labels, self.box, self.empty = lp.points, lp.labels, lp.box, lp.empty
        self.crop = _packed(lp.mask)
        self.signs = None
        if lp.mask_input is not None:
            signs = np.sign(lp.mask_input).astype(np.int8)
            if not np.array_equal(signs.astype(np.float32) * surface.LOGIT, lp.mask_input):
                raise ValueError("lifted mask prompt: logits other than 0 and ±LOGIT")
            self.signs = signs

    # Read like a MaskPrompt; the full-size arrays are made only when asked for (a decode step
    # of a lifted chain needs the points and the box, the first one the mask prompt too).
    seen = None  # not kept: only the mask prompt was made from it

    @property
    def mask(self) -> np.ndarray:
        return _unpacked(self.crop)

    @property
    def mask_input(self) -> np.ndarray | None:
        return None if self.signs is None else self.signs.astype(np.float32) * surface.LOGIT

    def prompt(self) -> surface.MaskPrompt:
        """The MaskPrompt again, full-size arrays made."""
        return surface.MaskPrompt(self.points, self.labels, self.mask, None, self.mask_input, self.box)


class Lifting:
    """Mixin of Annotation."""

    LIFTED = 512  # cached lifted prompts / stroke masks (bit-packed)

    def _init_lifting(self) -> None:
        self._lifted = _LRU(self.LIFTED)
        self._lift_index: dict[str, frozenset] = {}  # view -> the sources its lifted entries name
        self._surface = "unopened"  # the scan's triangles (surface.scan_surface), opened on first lift

    def lift_surface(self):
        if isinstance(self._surface, str):
            self._surface = surface.scan_surface(self.scan)
        return self._surface

    def _project(self, source: str, m: np.ndarray, view: str):
        return surface.project(self.scan, source, m, [view], self.depth_tol,
                               depth=lambda v: self.pixels(v)["depth"], surf=self.lift_surface())[view]

    def lift_source_mask(self, source: str, key: str) -> np.ndarray | None:
        """The source's mask of an object from its own prompts (lifted entries left out)."""
        own = [p for p in dict(self.objects(source)).get(key, []) if "lift" not in p]
        if not own:
            return None
        choices = self.state["views"][source]["choices"]
        full = dict(self.objects(source)).get(key, [])
        idx = choices.get(key) if len(own) == len(full) else None
        ent = self.object_masks(source, key if len(own) == len(full) else key + "#own", own, idx)
        if ent is None:
            return None
        i = (ent.best if idx is None else idx) % ent.n
        if i not in ent.packed:
            ent = self.object_masks(source, key if len(own) == len(full) else key + "#own", own, i)
        return _unpacked(ent.packed[i])

    def chain_of(self, view: str, pts: list[dict]) -> tuple:
        """prompt_chain with lifted entries resolved to ("lift", source, digest of its mask)."""
        if not self.lift_sources(view) or not any("lift" in p for p in pts):
            return self.plain_chain(view, pts)
        out = []
        for p in pts:
            if "lift" not in p:
                out.extend(prompt_chain([p]))
                continue
            src = p["lift"]["view"]
            key = self.object_key(p["class"], p.get("object", 0))
            m = self.lift_source_mask(src, key) if src in self.views else None
            if m is None:
                continue
            digest = hashlib.sha1(np.packbits(m).tobytes()).hexdigest()[:16]
            el = ("lift", src, digest)
            if (view, el) not in self._lifted:
                px = self.pixels(view)
                proj, seen = self._project(src, m, view)
                self._lifted.put((view, el), _StoredPrompt(surface.prompt_from_projection(
                    proj & px["alpha"], seen, self.engine.family)))
            if not self._lifted.get((view, el)).empty:
                out.append(el)
        return tuple(out)

    def lift_prompt(self, view: str, el: tuple) -> _StoredPrompt:
        """The lifted prompt of a chain element (read like a surface.MaskPrompt)."""
        return self._lifted.get((view, el))

    def lifted_stroke_crop(self, view: str, entry: dict):
        src, sid = entry["lift"]["view"], entry["lift"].get("stroke")
        if src not in self.views:
            return None
        s = next((s for s in self.state["views"][src]["strokes"] if s["id"] == sid and "lift" not in s), None)
        if s is None:
            return None
        key = ("stroke", view, src, sid, s["radius"], len(s["points"]))
        hit = self._lifted.get(key)
        if hit is None:
            sx, px = self.pixels(src), self.pixels(view)
            m = self.stroke_mask_cached(src, s, sx["alpha"].shape) & sx["alpha"]
            proj, _seen = self._project(src, m, view)
            hit = _packed(proj & px["alpha"])
            self._lifted.put(key, hit)
        return hit

    def lift_sources(self, view: str) -> frozenset:
        if view not in self._lift_index:
            vs = self.state["views"].get(view) or {"points": [], "strokes": []}
            self._lift_index[view] = frozenset(p["lift"]["view"] for p in vs["points"] + vs["strokes"]
                                               if "lift" in p)
        return self._lift_index[view]

    def lift_dependants(self, views: set[str]) -> set[str]:
        """Views holding lifted entries from any of ``views`` (an index: the views just edited
        are rescanned, the others answer from it)."""
        for v in views:
            self._lift_index.pop(v, None)
        return {v for v in self.views if self.lift_sources(v) & views}

    def propagate_mask(self, source: str, mask: np.ndarray, targets: list[str] | None = None,
                       include_done: bool = False) -> dict[str, surface.MaskPrompt]:
        """Prompts for the other views from a mask of ``source`` (the session's pixel cache;
        same result as surface.propagate_mask on the scan)."""
        targets = self.targets(source, include_done) if targets is None else targets
        return surface.propagate_mask(self.scan, source, mask, targets, self.depth_tol,
                                      self.engine.family, depth=lambda v: self.pixels(v)["depth"],
                                      surf=self.lift_surface())

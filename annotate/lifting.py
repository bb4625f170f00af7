"""Prompts lifted through the scan surface (issue 10): a view's mask or brush stroke, as prompts
and layers of the other views (annotate/surface.py does the geometry).

A lifted entry names its source and nothing else: ``{"lift": {"view": S}, "class", "object"}`` in
a target's points (first of its object) or ``{"lift": {"view": S, "stroke": id}, "class"}`` in
its strokes. What it means is recomputed from the source's current prompts, so label maps stay
a pure function of prompts.json, and a target follows its source as the source is corrected.
Sources contribute their own prompts only, never what was lifted into them: no recursion.
"""
from __future__ import annotations

import hashlib

import numpy as np

from . import surface
from .compose import _LRU, _packed, _unpacked, prompt_chain


class Lifting:
    """Mixin of Annotation."""

    LIFTED = 512  # cached lifted prompts / stroke masks (bit-packed)

    def _init_lifting(self) -> None:
        self._lifted = _LRU(self.LIFTED)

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
        lifted = [p for p in pts if "lift" in p]
        if not lifted:
            return prompt_chain(pts)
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
                px, sx = self.pixels(view), self.pixels(src)
                proj, seen = surface.project_mask((sx["cam"].K, sx["cam"].w2c, sx["depth"]), m,
                                                  (px["cam"].K, px["cam"].w2c, px["depth"]),
                                                  self.depth_tol)
                self._lifted.put((view, el), surface.prompt_from_projection(
                    proj & px["alpha"], seen, self.engine.family))
            if not self._lifted.get((view, el)).empty:
                out.append(el)
        return tuple(out)

    def lift_prompt(self, view: str, el: tuple) -> surface.MaskPrompt:
        return self._lifted.get((view, el))

    def lifted_stroke_mask(self, view: str, entry: dict, shape) -> np.ndarray | None:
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
            proj, _seen = surface.project_mask((sx["cam"].K, sx["cam"].w2c, sx["depth"]), m,
                                               (px["cam"].K, px["cam"].w2c, px["depth"]), self.depth_tol)
            hit = _packed(proj)
            self._lifted.put(key, hit)
        return _unpacked(hit)

    def lift_dependants(self, views: set[str]) -> set[str]:
        """Views holding lifted entries from any of ``views``."""
        out = set()
        for v in self.views:
            vs = self.state["views"].get(v)
            if vs and any(p.get("lift", {}).get("view") in views for p in vs["points"] + vs["strokes"]):
                out.add(v)
        return out

    def propagate_mask(self, source: str, mask: np.ndarray, targets: list[str] | None = None,
                       include_done: bool = False) -> dict[str, surface.MaskPrompt]:
        """Prompts for the other views from a mask of ``source`` (the session's pixel cache;
        same result as surface.propagate_mask on the scan)."""
        targets = self.targets(source, include_done) if targets is None else targets
        return surface.propagate_mask(self.scan, source, mask, targets, self.depth_tol,
                                      self.engine.family, depth=lambda v: self.pixels(v)["depth"])

"""Propagation between views: a click's 3D point, and label maps warped from finished views."""
from __future__ import annotations

import numpy as np

from annotate.views import consistency


class Propagation:
    """Mixin of Annotation: where a view's prompts and labels show up in the other views."""

    def targets(self, view: str, include_done: bool = False) -> list[str]:
        """The views a prompt made in ``view`` may reach: done views are locked until reopened."""
        return [v for v in self.views if v != view and (include_done or not self.is_done(v))]

    def propagate_point(self, view: str, x: float, y: float,
                        include_done: bool = False) -> dict[str, tuple[float, float]]:
        """Where the surface point under (x, y) of ``view`` is visible in the other (not done)
        views."""
        px = self.pixels(view)
        X = consistency.lift(px["cam"].K, px["cam"].w2c, px["depth"], x, y)
        if X is None:
            return {}
        out = {}
        for other in self.targets(view, include_done):
            o = self.pixels(other)
            hit = consistency.visible_at(o["cam"].K, o["cam"].w2c, o["depth"], X, self.depth_tol)
            if hit is not None:
                out[other] = hit
        return out


    def propagated_prior(self, view: str) -> np.ndarray:
        px = self.pixels(view)
        cam = px["cam"]
        srcs = sorted(self.state["views"][view]["prior_from"],
                      key=lambda s: -_view_cos(cam, self.scan.camera(s)))
        sources = [(self.scan.camera(s).K, self.scan.camera(s).w2c, self.pixels(s)["depth"],
                    self.own_labels(s)) for s in srcs]
        return consistency.warp_labels(cam.K, cam.w2c, px["depth"], sources, self.depth_tol)



def _view_cos(a, b) -> float:
    za, zb = a.w2c[2, :3], b.w2c[2, :3]  # viewing directions (camera z axes in world)
    return float(za @ zb)

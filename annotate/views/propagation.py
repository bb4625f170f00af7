"""Propagation between views: a click's 3D point, and label maps warped from finished views."""
from __future__ import annotations

import numpy as np

from hcdata.geometry import transform_points

from annotate.views import consistency

# A click's mask is lifted into the views that see its surface point at most this many times
# finer (pixels per metre there over pixels per metre in the clicked view); views that see it
# finer get the click as a point instead, decoded by SAM at their own resolution. A full-body
# view's mask is 6x coarser than a face view's: lifted there, each of its edge pixels becomes a
# 6x6 block, and a hand raised beside the face painted 11k px of face (devdata, camilo). None:
# every view gets the lifted mask (the tool before, for benchmarks). docs/label_effort.md.
LIFT_FINER: float | None = 2.0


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
        return {} if X is None else self._visible(view, X, include_done)

    def _visible(self, view: str, X: np.ndarray, include_done: bool = False) -> dict:
        """Where world point X is visible in the views a prompt of ``view`` may reach."""
        out = {}
        for other in self.targets(view, include_done):
            o = self.pixels(other)
            hit = consistency.visible_at(o["cam"].K, o["cam"].w2c, o["depth"], X, self.depth_tol)
            if hit is not None:
                out[other] = hit
        return out

    def finer_views(self, view: str, x: float, y: float) -> dict[str, tuple[float, float]]:
        """The (not done) views that see the surface point under (x, y) of ``view`` at least
        LIFT_FINER times finer, with the point's position there ({} when LIFT_FINER is None)."""
        if LIFT_FINER is None:
            return {}
        px = self.pixels(view)
        X = consistency.lift(px["cam"].K, px["cam"].w2c, px["depth"], x, y)
        if X is None:
            return {}
        s0 = pixels_per_metre(px["cam"], X)
        return {v: hit for v, hit in self._visible(view, X).items()
                if pixels_per_metre(self.pixels(v)["cam"], X) >= LIFT_FINER * s0}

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


def pixels_per_metre(cam, X: np.ndarray) -> float:
    """How many pixels a metre at world point X spans in the camera's image (fx over depth)."""
    z = float(transform_points(cam.w2c, np.asarray(X, np.float64)[None])[0, 2])  # camera depth
    return float(cam.K[0, 0]) / max(z, 1e-9)

"""Render a scan alone (no body) with the project's rig for keypoint detection.

    views = render_scan_views(scan_vertices_normalized, faces, surface, size=384)
    for cam, rgb, alpha in views: ...

Reuses hcdata.render (the same cameras, rasterizer and shading as `hcdata render`): a full-body
ring of 12 views at elevation 0 and a second ring of 8 at +20° (more baselines for the feet and
the head), framed from the scan's bounding box like `hcdata render --no-body`.
"""
from __future__ import annotations

import numpy as np

from hcdata.render.rig import RigConfig, TierConfig, build_cameras

FIT_TIERS = (TierConfig("fit0", "pelvis", global_scale=1.4, n_views=12),
             TierConfig("fit20", "pelvis", global_scale=1.4, n_views=8, elevation_deg=20.0,
                        azimuth_offset_deg=22.5))


def fit_rig(size: int) -> RigConfig:
    return RigConfig(width=size, height=size, tiers=list(FIT_TIERS))


def render_scan_views(surface, size: int = 384, double_sided: bool = True, renderer=None):
    """[(camera, rgb H×W×3 uint8, alpha H×W uint8)] for the fit rig around a normalized scan."""
    from hcdata.render.raster_gl import FaceIdRenderer
    from hcdata.render.run import render_views

    cams = build_cameras(fit_rig(size), surface.vertices)
    own = renderer is None
    r = FaceIdRenderer(size, size) if own else renderer
    try:
        out = [(cam, imgs["rgb"], imgs["alpha"]) for cam, imgs in
               render_views(r, surface, None, cams, ("alpha", "rgb"), double_sided)]
    finally:
        if own:
            r.close()
    return out

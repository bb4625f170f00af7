"""Render a scan alone (no body) with the project's rig for keypoint detection.

    views = render_scan_views(scan_vertices_normalized, faces, surface, size=384)
    for cam, rgb, alpha in views: ...

Reuses hcdata.render (the same cameras, rasterizer and shading as `hcdata render`): a full-body
ring of 12 views at elevation 0 and a second ring of 8 at +20° (more baselines for the feet and
the head), framed from the scan's bounding box like `hcdata render --no-body`. ``yaw_deg`` turns
the rig with the person (their facing, from a first triangulation): the cameras are built for
the scan turned to face +z and moved back with it, so every turn of a scan is seen from the
same angles and framed alike.
"""
from __future__ import annotations

import numpy as np

from hcdata.render.rig import RigConfig, TierConfig, build_cameras

FIT_TIERS = (TierConfig("fit0", "pelvis", global_scale=1.4, n_views=12),
             TierConfig("fit20", "pelvis", global_scale=1.4, n_views=8, elevation_deg=20.0,
                        azimuth_offset_deg=22.5))


def fit_rig(size: int) -> RigConfig:
    return RigConfig(width=size, height=size, tiers=list(FIT_TIERS))


def facing_turn(yaw_deg: float, centre: np.ndarray) -> np.ndarray:
    """4×4 turning a person who faces ``yaw_deg`` (about +Y, 0 = +z) to face +z about ``centre``."""
    a = np.radians(-yaw_deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, centre - R @ centre
    return M


def rig_cameras(vertices: np.ndarray, size: int, yaw_deg: float = 0.0) -> list:
    """The fit rig's cameras in the scan's frame, turned with a person facing ``yaw_deg``."""
    from dataclasses import replace

    if not yaw_deg:
        return build_cameras(fit_rig(size), vertices)
    v = np.asarray(vertices, np.float64)
    M = facing_turn(yaw_deg, (v.min(0) + v.max(0)) / 2)
    cams = build_cameras(fit_rig(size), v @ M[:3, :3].T + M[:3, 3])
    return [replace(c, w2c=np.asarray(c.w2c, np.float64) @ M) for c in cams]


def render_scan_views(surface, size: int = 384, double_sided: bool = True, renderer=None,
                      yaw_deg: float = 0.0):
    """[(camera, rgb H×W×3 uint8, alpha H×W uint8)] for the fit rig around a normalized scan."""
    from hcdata.render.raster_gl import FaceIdRenderer
    from hcdata.render.run import render_views

    cams = rig_cameras(surface.vertices, size, yaw_deg)
    own = renderer is None
    r = FaceIdRenderer(size, size) if own else renderer
    try:
        out = [(cam, imgs["rgb"], imgs["alpha"]) for cam, imgs in
               render_views(r, surface, None, cams, ("alpha", "rgb"), double_sided)]
    finally:
        if own:
            r.close()
    return out

"""Render stage: the 36-camera rig (rig), the one pyrender user drawing exact triangle ids
(raster_gl, shaders/), every pass shaded from those ids on the CPU (shading), the batch runner
with resume, parts and failures (run), and contact sheets (preview). Imports the contracts,
hcdata.scans and hcdata.body. docs/render.md has the details."""
from .run import RenderOptions, ScanResult, is_done, normalization_for, render_all, render_scan, select_part

__all__ = ["RenderOptions", "ScanResult", "is_done", "normalization_for", "render_all", "render_scan",
           "select_part"]

"""`hcdata fit`: fit a body to scans that come without one (docs/body.md, "Fitting a body").

keypoints.py (2D pose per view) -> triangulate.py (robust 3D keypoints) -> fitter.py (pose/shape
to keypoints, then to the scan surface) -> run.py (one scan folder: render, fit, report, store).
"""

"""Simulated annotators for the effort benchmark (bench/bench_scan_effort.py, docs/label_effort.md).

scan.py: the driver through the real session and the scan's score; plain.py, oracle.py, ritm.py:
the annotators (strategies); regions.py: where a click lands on an error region. ritm.py also
keeps the per-object protocol on a standalone composition (:func:`simulate_view`).
"""
from annotate.simulate.regions import Click, interior_points, iou, next_click  # noqa: F401
from annotate.simulate.ritm import ClassPrompt, simulate_view  # noqa: F401
from annotate.simulate.scan import (  # noqa: F401
    ScanClick,
    ScanStroke,
    Truth,
    confusion,
    make_annotator,
    miou,
    simulate_session,
)

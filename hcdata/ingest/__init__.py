"""Ingest stage: real multi-view captures (MVHumanNet, EasyMocap-style calibrated folders) into
the renders format. cameras.py (the two calibration formats, exactly to our convention),
crop.py (the three tiers as square crops, exact K), sources.py (frames of a capture folder),
entry.py (one frame -> one renders entry), run.py (workers, --part, resume), synthetic.py
(synthetic captures for tests and the bench). Imports the contracts, body and render.
docs/ingest.md has the rules."""
from .entry import CAPTURE_PASSES, IngestOptions, ingest_entry
from .run import ingest_all
from .sources import CaptureFrame, discover, parse_frames

__all__ = ["CAPTURE_PASSES", "CaptureFrame", "IngestOptions", "discover", "ingest_all", "ingest_entry",
           "parse_frames"]

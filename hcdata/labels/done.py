"""Is a scan's fusion up to date? (``hcdata labels fuse --skip-done``, the resume of job arrays.)
From what fuse left on disk: annotation/fusion.json fused the same input set, labels_fused/
exists, and no file of the input set is newer than fusion.json (fuse writes labels_fused/ and
then fusion.json, so a kill in between leaves the old record and the scan is fused again)."""
from __future__ import annotations

import json
from pathlib import Path

from .fuse import FUSION_FILE
from .labelsets import FUSED_DIR


def fused_up_to_date(scan_dir: Path, input_set: str = "labels") -> bool:
    scan_dir = Path(scan_dir)
    rec_path = scan_dir / "annotation" / FUSION_FILE
    try:
        if json.loads(rec_path.read_text()).get("input") != input_set or not (scan_dir / FUSED_DIR).is_dir():
            return False
        t = rec_path.stat().st_mtime_ns
        src = scan_dir / input_set
        return src.is_dir() and all(p.stat().st_mtime_ns <= t for p in src.iterdir())
    except (OSError, ValueError, AttributeError):
        return False

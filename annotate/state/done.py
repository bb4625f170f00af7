"""Has ``--auto`` already labelled a scan since it was rendered? (``--skip-done``, the resume of
job arrays.) Read from what the run left on disk: annotation/record.json says label_source auto,
it is not older than the render's meta.json, and every label map it lists exists and is not
newer than it (label maps are written before the record, so a run killed while writing them
leaves maps newer than the old record, and the scan is labelled again)."""
from __future__ import annotations

import json
from pathlib import Path

from hcdata import format as fmt

RECORD = Path("annotation") / "record.json"


def auto_labelled(scan_dir: Path) -> bool:
    scan_dir = Path(scan_dir)
    rec_path = scan_dir / RECORD
    try:
        rec = json.loads(rec_path.read_text())
        t_rec = rec_path.stat().st_mtime_ns
        if rec.get("label_source") != "auto" or t_rec < (scan_dir / fmt.META_FILE).stat().st_mtime_ns:
            return False
        labels = rec.get("labels") or {}
        if not labels:
            return False
        for rel in labels.values():
            p = scan_dir / rel
            if p.is_symlink() or not p.is_file() or p.stat().st_mtime_ns > t_rec:
                return False
    except (OSError, ValueError, AttributeError):
        return False
    return True

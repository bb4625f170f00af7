"""Row thumbnails: a one-view crop of the scan's contact sheet (hcdata/render/preview.py),
resized once and written to ``<report>/thumbs/<id>.png`` (re-made only when the scan's files
change: the row cache in collect.py decides)."""
from __future__ import annotations

from pathlib import Path

from hcdata import format as fmt
from hcdata.renders import RenderedScan

THUMB_CELL = 64
THUMB_PASSES = ("rgb", "parts")  # + labels when the scan has any (contact_sheet adds them)
_SHEET_HEADER, _SHEET_LEFT = 18, 110  # preview.contact_sheet's title row and view-name column


def write_thumb(scan_dir: Path, meta: dict, out_dir: Path, problems: list[str]) -> str | None:
    """Write the thumbnail; its path relative to out_dir, or None (the reason goes to problems)."""
    from hcdata.render.preview import contact_sheet

    try:
        scan = RenderedScan(scan_dir, meta)
        passes = [p for p in THUMB_PASSES if p in scan.passes]
        sheet = contact_sheet(scan, scan.view_names[:1], THUMB_CELL, passes)
        crop = sheet[_SHEET_HEADER:_SHEET_HEADER + THUMB_CELL, _SHEET_LEFT:]
        rel = f"thumbs/{scan.scan_id}.png"
        fmt.write_png(out_dir / rel, crop)
        return rel
    except (fmt.FormatError, KeyError, ValueError, OSError) as e:
        problems.append(f"thumbnail: {str(e).splitlines()[0]}")
        return None

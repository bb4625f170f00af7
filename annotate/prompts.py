"""The prompt file: the session's source of truth. Scan/view selection, validation of every
prompt read from a file or a request, and the empty per-view record."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from hcdata import format as fmt
from hcdata.classes import CLASS_ID, NUM_CLASSES
from hcdata.renders import RenderedScan

PROMPTS_FORMAT = "humancrafter-prompts"
PROMPTS_VERSION = 1
ANNOTATION_DIR = "annotation"
DEFAULT_N_VIEWS = 8
_SCAN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class AnnotationError(ValueError):
    """Bad input: unknown view, malformed prompts, a scan id that escapes the renders folder."""


def resolve_scan_dir(renders: Path, scan_id: str) -> Path:
    """renders/<scan_id>, refusing ids that are paths (``..``, ``/``, absolute, hidden)."""
    if not isinstance(scan_id, str) or not _SCAN_ID.match(scan_id) or ".." in scan_id:
        raise AnnotationError(f"scan id {scan_id!r}: only letters, digits, '.', '_', '-' "
                              "(no path separators, no leading dot)")
    root = Path(renders).resolve()
    d = (root / scan_id).resolve()
    if d.parent != root:
        raise AnnotationError(f"scan id {scan_id!r} escapes {root}")
    if not (d / fmt.META_FILE).is_file():
        raise AnnotationError(f"{d}: no finished scan there (meta.json missing)")
    return d


def select_views(scan: RenderedScan, spec: str | None = None) -> list[str]:
    """Views to label. Default: the full-body tier every 45° (8 views, the paper's count).

    ``spec``: None (default), "all", an integer N (N views evenly spread in azimuth over the
    full tier), or a comma-separated list of view names.
    """
    cams = scan.cameras
    if spec is not None and spec.strip().lower() == "all":
        return [c.name for c in cams]
    if spec is not None and not spec.strip().isdigit():
        names = [s.strip() for s in spec.split(",") if s.strip()]
        unknown = [n for n in names if n not in scan.view_names]
        if unknown or not names:
            raise AnnotationError(f"--views: unknown views {unknown}; the scan has {scan.view_names}")
        return list(dict.fromkeys(names))
    n = int(spec) if spec is not None else DEFAULT_N_VIEWS
    if n < 1:
        raise AnnotationError("--views N needs N >= 1")
    full = [c for c in cams if c.tier == "full"] or list(cams)
    if len(full) <= n:
        return [c.name for c in full]
    chosen: list[str] = []
    for k in range(n):  # nearest unused camera to each target azimuth
        target = 360.0 * k / n
        left = [c for c in full if c.name not in chosen]
        diff = [abs((c.azimuth_deg - target + 180.0) % 360.0 - 180.0) + 0.01 * abs(c.elevation_deg)
                for c in left]
        chosen.append(left[int(np.argmin(diff))].name)
    return chosen


def class_id(value) -> int:
    if isinstance(value, str):
        if value in CLASS_ID:
            return CLASS_ID[value]
        if value.isdigit():
            value = int(value)
        else:
            raise AnnotationError(f"unknown class {value!r}")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value \
            or not 0 <= int(value) < NUM_CLASSES:
        raise AnnotationError(f"class {value!r}: expected 0..{NUM_CLASSES - 1} or a class name")
    return int(value)


def empty_view() -> dict:
    return {"points": [], "strokes": [], "choices": {}, "prior_from": [], "done": False}


def _num(pid: str) -> int:
    m = re.search(r"(\d+)$", pid)
    return int(m.group(1)) if m else 0

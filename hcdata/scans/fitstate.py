"""What `hcdata fit` said about a scan: a refusal travels downstream (render warns and records
it in meta.json ``source.fit``; ``pack`` and ``report`` name it), so a scan without a body is
never taken for one that just needs ``hcdata fit`` (fit skips a refused scan)."""
from __future__ import annotations

import json
from pathlib import Path

from .discover import FIT_REPORT_FILE

# What to do about a refused scan: fit skips it as refused on every later run.
REFUSED_FIX = ("fix the scan and `hcdata fit --force` it (then render again), or exclude it "
               "(<renders>/exclude.txt)")


def _refused_report(scan_folder: str | Path) -> dict | None:
    """The body_fit.json in ``scan_folder`` when it records a refusal; None otherwise."""
    try:
        rep = json.loads((Path(scan_folder) / FIT_REPORT_FILE).read_text())
    except (OSError, ValueError, RecursionError):
        return None
    return rep if isinstance(rep, dict) and rep.get("status") == "refused" else None


def _reason(rec: dict) -> str:
    return " ".join(str(rec.get("reason") or "no reason given").split())[:300]


def fit_refusal(scan_folder: str | Path) -> str | None:
    """The reason `hcdata fit` refused the scan in ``scan_folder`` (its body_fit.json), or None
    (no report, a fitted scan, an unreadable report)."""
    rep = _refused_report(scan_folder)
    return None if rep is None else _reason(rep)


def meta_fit_refusal(meta: dict) -> str | None:
    """The fit refusal of a rendered scan without a body: meta.json ``source.fit`` (render
    records it), else the body_fit.json beside the source mesh when that folder is readable and
    the report is of the mesh rendered (same sha256) — a fit refused after the render."""
    if not isinstance(meta, dict) or meta.get("body"):
        return None
    src = meta.get("source") if isinstance(meta.get("source"), dict) else {}
    fit = src.get("fit")
    if isinstance(fit, dict) and fit.get("status") == "refused":
        return _reason(fit)
    mesh = src.get("mesh")
    if not isinstance(mesh, str) or not mesh:
        return None
    rep = _refused_report(Path(mesh).parent)  # read once: the reason and the mesh it is of
    if rep is None:
        return None
    rep_sha = rep.get("mesh_sha256")
    if src.get("mesh_sha256") and rep_sha and rep_sha != src.get("mesh_sha256"):
        return None  # the report is of another version of the mesh
    return _reason(rep)

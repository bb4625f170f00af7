"""The prompt file: the session's source of truth. Scan/view selection, validation of every
prompt read from a file or a request, and the empty per-view record."""
from __future__ import annotations

import json
import math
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
# What a click carries to the other views by default, everywhere (Annotation.click, the HTTP
# API, the UI's checkboxes): "lift" = the object's mask through the surface (lifting.py),
# "points" = the click's 3D point (propagation.py). docs/label_effort.md has the measurements.
DEFAULT_CARRY = "lift"
# Marking a view done fills the other (not done) views' unlabelled pixels from it (it joins
# their prior_from: the propagated-prior layer); reopening it takes it out again.
DEFAULT_FILL = True
_SCAN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
_PROMPT_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
STROKE_DECIMALS = 2  # stroke points are kept to 1/100 px: compact, and what is saved is what is drawn
MAX_STROKE_POINTS = 20000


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
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or int(value) != value or not 0 <= int(value) < NUM_CLASSES:
        raise AnnotationError(f"class {value!r}: expected 0..{NUM_CLASSES - 1} or a class name")
    return int(value)


def empty_view() -> dict:
    return {"points": [], "strokes": [], "choices": {}, "prior_from": [], "done": False}


def _num(pid: str) -> int:
    m = re.search(r"(\d+)$", pid)
    return int(m.group(1)) if m else 0


def finite(value, what: str) -> float:
    """A finite float, or AnnotationError (NaN and infinities never enter the state)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise AnnotationError(f"{what}: {value!r} is not a number") from None
    if not math.isfinite(v):
        raise AnnotationError(f"{what}: {value!r} is not a finite number")
    return v


def _reject_constant(name: str):
    raise ValueError(f"{name} is not valid JSON")


def loads_strict(text: str | bytes, where: str):
    """json.loads that refuses NaN/Infinity (Python accepts them by default)."""
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except ValueError as e:
        raise AnnotationError(f"{where}: not valid JSON ({e})") from None


def dumps_strict(obj) -> str:
    """Compact JSON; a non-finite number is a bug upstream, so it raises instead of writing NaN."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def prompt_id(value, what: str) -> str:
    s = str(value)
    if not _PROMPT_ID.match(s):
        raise AnnotationError(f"{what}: id {s[:80]!r} must be 1-64 letters, digits, '_', '.', '-'")
    return s


def in_image(x: float, y: float, w: int, h: int, what: str) -> None:
    if not (0 <= x <= w and 0 <= y <= h):
        raise AnnotationError(f"{what}: point ({x}, {y}) outside {w}×{h}")


def box_corners(box, w: int, h: int, what: str) -> list[float]:
    """[x0, y0, x1, y1] inside the image with x0 < x1, y0 < y1 (corners in any order given)."""
    if not isinstance(box, (list, tuple)) or len(box) != 4:
        raise AnnotationError(f"{what}: a box is [x0, y0, x1, y1]")
    x0, y0, x1, y1 = (finite(v, what) for v in box)
    x0, x1, y0, y1 = min(x0, x1), max(x0, x1), min(y0, y1), max(y0, y1)
    in_image(x0, y0, w, h, what)
    in_image(x1, y1, w, h, what)
    if x1 - x0 < 1 or y1 - y0 < 1:
        raise AnnotationError(f"{what}: box smaller than one pixel")
    return [x0, y0, x1, y1]


def stroke_points(points, w: int, h: int, what: str = "stroke") -> list[list[float]]:
    """Validated polyline: finite, inside the image, rounded to 1/100 px, repeats dropped."""
    if not isinstance(points, (list, tuple)) or not points:
        raise AnnotationError(f"{what}: needs a list of [x, y] points")
    if len(points) > MAX_STROKE_POINTS:
        raise AnnotationError(f"{what}: {len(points)} points, at most {MAX_STROKE_POINTS}")
    out: list[list[float]] = []
    for p in points:
        if not isinstance(p, (list, tuple)) or len(p) != 2:
            raise AnnotationError(f"{what}: point {p!r} is not [x, y]")
        x = round(finite(p[0], what), STROKE_DECIMALS)
        y = round(finite(p[1], what), STROKE_DECIMALS)
        in_image(x, y, w, h, what)
        if not out or out[-1] != [x, y]:
            out.append([x, y])
    return out


def parse_point(p, w: int, h: int, views, what: str, default_id: str) -> dict:
    """One point (or box) prompt from a file or request, validated."""
    if not isinstance(p, dict):
        raise AnnotationError(f"{what}: point {p!r} is not an object")
    if "lift" in p:  # a mask lifted from another view: names its source only
        src = p["lift"].get("view") if isinstance(p["lift"], dict) else None
        if src not in views:
            raise AnnotationError(f"{what}: 'lift' names unknown view {str(src)[:80]!r}")
        try:
            pt = {"id": prompt_id(p.get("id") or default_id, what), "lift": {"view": src},
                  "class": class_id(p["class"]), "object": int(finite(p.get("object", 0), what)),
                  "positive": True}
        except KeyError as e:
            raise AnnotationError(f"{what}: lifted prompt lacks {e}") from None
        if isinstance(p.get("from"), dict) and p["from"].get("view") in views:
            pt["from"] = {"view": p["from"]["view"], "id": prompt_id(p["from"].get("id"), what)}
        return pt
    try:
        pt = {"id": prompt_id(p.get("id") or default_id, what),
              "x": finite(p["x"], what) if "box" not in p else 0.0,
              "y": finite(p["y"], what) if "box" not in p else 0.0,
              "positive": bool(p.get("positive", True)),
              "class": class_id(p["class"]), "object": int(finite(p.get("object", 0), what))}
    except KeyError as e:
        raise AnnotationError(f"{what}: point {str(p)[:120]} lacks {e}") from None
    if "box" in p:
        pt["box"] = box_corners(p["box"], w, h, what)
        pt["x"], pt["y"] = (pt["box"][0] + pt["box"][2]) / 2, (pt["box"][1] + pt["box"][3]) / 2
        pt["positive"] = True
    in_image(pt["x"], pt["y"], w, h, what)
    if not 0 <= pt["object"] < 1000:
        raise AnnotationError(f"{what}: object {pt['object']} outside 0..999")
    src = p.get("from")
    if isinstance(src, dict):
        if src.get("view") not in views:
            raise AnnotationError(f"{what}: 'from' names unknown view {str(src.get('view'))[:80]!r}")
        pt["from"] = {"view": src["view"], "id": prompt_id(src.get("id"), what)}
    return pt


def parse_views(data, views: list[str], sizes: dict[str, tuple[int, int]],
                base: dict | None = None) -> tuple[dict, int]:
    """Prompt data -> (validated per-view state, next free id number).

    Accepts the saved file, ``{"views": {v: [points]}}`` or a bare ``{v: [points]}``; ``base``
    (per-view state) is extended instead of starting empty.
    """
    if not isinstance(data, dict):
        raise AnnotationError("prompts: expected a JSON object")
    vdata = data.get("views", data if "format" not in data else {})
    if not isinstance(vdata, dict):
        raise AnnotationError("prompts: 'views' must map view names to prompts")
    next_id = data.get("next_id", 1)
    next_id = next_id if isinstance(next_id, int) and not isinstance(next_id, bool) else 1
    new = {v: empty_view() for v in views} if base is None else base
    for view, vs in vdata.items():
        if view not in views:
            raise AnnotationError(f"prompts: view {str(view)[:80]!r} is not among the views being "
                                  f"labelled ({views}); pass --views")
        if isinstance(vs, list):
            vs = {"points": vs}
        if not isinstance(vs, dict):
            raise AnnotationError(f"prompts: view {view!r}: expected a list of points")
        w, h = sizes[view]
        out = new[view]
        what = f"prompts: view {view!r}"
        for p in vs.get("points", []):
            pt = parse_point(p, w, h, views, what, f"p{next_id}")
            next_id = max(next_id, _num(pt["id"]) + 1)
            out["points"].append(pt)
        for s in vs.get("strokes", []):
            if not isinstance(s, dict):
                raise AnnotationError(f"{what}: stroke {str(s)[:80]} is not an object")
            if "lift" in s:
                src = s["lift"].get("view") if isinstance(s["lift"], dict) else None
                if src not in views:
                    raise AnnotationError(f"{what}: 'lift' names unknown view {str(src)[:80]!r}")
                st = {"id": prompt_id(s.get("id") or f"s{next_id}", what),
                      "class": None if s.get("class") is None else class_id(s["class"]),
                      "lift": {"view": src, "stroke": prompt_id(s["lift"].get("stroke"), what)}}
                out["strokes"].append(st)
                next_id = max(next_id, _num(st["id"]) + 1)
                continue
            st = {"id": prompt_id(s.get("id") or f"s{next_id}", what),
                  "class": None if s.get("class") is None else class_id(s["class"]),
                  "radius": finite(s.get("radius", 5), what),
                  "points": stroke_points(s.get("points", []), w, h, what)}
            if not 0 < st["radius"] <= 256:
                raise AnnotationError(f"{what}: stroke radius {st['radius']} outside (0, 256]")
            out["strokes"].append(st)
            next_id = max(next_id, _num(st["id"]) + 1)
        choices = vs.get("choices") or {}
        if not isinstance(choices, dict):
            raise AnnotationError(f"{what}: 'choices' must be an object")
        out["choices"] = {}
        for k, c in choices.items():
            if not re.fullmatch(r"\d{1,2}:\d{1,3}", str(k)):
                raise AnnotationError(f"{what}: bad choice key {str(k)[:40]!r} (class:object)")
            out["choices"][str(k)] = int(finite(c, what))
        out["prior_from"] = [v for v in vs.get("prior_from", []) if v in views and v != view]
        out["done"] = bool(vs.get("done", False))
    return new, next_id

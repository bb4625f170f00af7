"""One scan's annotation: prompts -> masks -> label maps, with undo, propagation and autosave.

The prompts file is the source of truth; every label map is a pure function of it (plus the
renders and the engine), so a crash loses nothing and ``--prompts --no-ui`` replays it.

Layers of a view's label map, lowest first (docs/annotate.md, "Overlap priority"):
  1. outside the scan mask (alpha == 0): 0 (Background), never changed;
  2. body prior: the ``parts`` pass inside the scan mask (255 where no body part);
  3. propagated prior: labels warped from the views in ``prior_from`` (their own layers 4-5
     plus body prior, never their propagated prior, so there is no recursion);
  4. one mask per (class, object), in order of the object's first point: later objects win;
  5. brush strokes in order; the eraser puts back layers 1-3 under it.
Masks and strokes are clipped to the scan mask. Holes and disconnected parts are kept as is.
"""
from __future__ import annotations

import copy
import json
import threading
import time
from pathlib import Path

import numpy as np

from hcdata.classes import CLASS_NAMES
from hcdata.renders import load_scan

from . import consistency
from .compose import _LRU, Composer, stroke_mask
from .engines import Embedding, EmbeddingCache, Engine, image_sha256
from .persistence import Persistence
from .prompts import (
    ANNOTATION_DIR,
    DEFAULT_N_VIEWS,
    PROMPTS_FORMAT,
    PROMPTS_VERSION,
    AnnotationError,
    _num,
    empty_view,
    resolve_scan_dir,
    select_views,
)
from .prompts import class_id as _class_id
from .propagation import Propagation

IDLE_CAP_S = 120.0  # gaps longer than this between edits do not count as annotation time

__all__ = [
    "ANNOTATION_DIR",
    "DEFAULT_N_VIEWS",
    "PROMPTS_FORMAT",
    "PROMPTS_VERSION",
    "Annotation",
    "AnnotationError",
    "empty_view",
    "resolve_scan_dir",
    "select_views",
    "stroke_mask",
]


class Annotation(Composer, Propagation, Persistence):
    """State and logic of one scan's annotation; thread-safe (one lock around the state)."""

    def __init__(self, scan_dir: Path, engine: Engine, views: str | list[str] | None = None,
                 cache_dir: Path | None = None, prior: bool = True,
                 depth_tol: float = consistency.DEPTH_TOL, autosave: bool = True,
                 resume: bool = True):
        self.scan_dir = Path(scan_dir)
        self.scan = load_scan(self.scan_dir)
        self.engine = engine
        self.use_prior = prior
        self.depth_tol = depth_tol
        self.autosave = autosave
        self.ann_dir = self.scan_dir / ANNOTATION_DIR
        self.prompts_path = self.ann_dir / "prompts.json"
        self.record_path = self.ann_dir / "record.json"
        self.cache = EmbeddingCache(engine, cache_dir if cache_dir is not None
                                    else self.ann_dir / "cache")
        self.lock = threading.RLock()
        self._io_lock = threading.Lock()
        self._pred = _LRU(48)  # full predictions of the latest prompt sets
        self._low = _LRU(1024)  # low-res logits along each object's click chain
        self._labels: dict[str, np.ndarray] = {}
        self._own: dict[str, np.ndarray] = {}  # labels without the propagated prior
        self._pixels: dict[str, dict] = {}
        self.history: list[dict] = []
        self.future: list[dict] = []
        self._dirty: set[str] = set()
        self._writer: threading.Thread | None = None
        self._wake = threading.Event()
        self._stop = False
        self._last_edit = time.monotonic()
        self.progress = {"encoded": 0, "total": 0, "error": None}
        self._prompts_dirty = False
        self.defer_prompt_save = False  # the server sets it and calls save_pending per reply

        saved = None
        if resume and self.prompts_path.is_file():
            saved = json.loads(self.prompts_path.read_text())
        if isinstance(views, str) or views is None:
            if views is None and saved and saved.get("selected_views"):
                views = [v for v in saved["selected_views"] if v in self.scan.view_names]
            else:
                views = select_views(self.scan, views)
        self.views: list[str] = list(views)
        self.progress["total"] = len(self.views)
        for v in self.views:
            self.scan.camera(v)
        self.state = {"format": PROMPTS_FORMAT, "version": PROMPTS_VERSION,
                      "scan_id": self.scan.scan_id, "selected_views": self.views,
                      "next_id": 1, "views": {v: empty_view() for v in self.views}}
        if saved:
            self.load_prompts(saved, replace=True)
        self.record = self._load_record()

    # ------------------------------------------------------------ inputs per view
    def pixels(self, view: str) -> dict:
        """Decoded rgb / alpha / depth / parts and the camera of a view (cached)."""
        self.check_view(view)
        if view not in self._pixels:
            cam = self.scan.camera(view)
            d = {"cam": cam, "rgb": self.scan.read(view, "rgb"),
                 "alpha": self.scan.read(view, "alpha") > 0,
                 "depth": self.scan.read(view, "depth")}
            d["parts"] = self.scan.read(view, "parts") if "parts" in self.scan.passes else None
            self._pixels[view] = d
        return self._pixels[view]

    def check_view(self, view: str) -> None:
        if view not in self.views:
            raise AnnotationError(f"view {view!r} is not among the views being labelled")

    def embedding(self, view: str) -> Embedding:
        px = self.pixels(view)
        if "key" not in px:  # hash the image once, not on every click
            px["key"] = image_sha256(px["rgb"])
        return self.cache.get(px["rgb"], px["key"])

    def encode_all(self) -> None:
        """Encode every view once (the background job behind the UI's progress bar)."""
        self.progress = {"encoded": 0, "total": len(self.views), "error": None}
        for v in self.views:
            if self._stop:
                return
            try:
                self.embedding(v)
            except Exception as e:  # shown in the UI; clicks on that view will raise again
                self.progress["error"] = f"{v}: {e}"
            self.progress["encoded"] += 1

    # ------------------------------------------------------------ prompts file
    def load_prompts(self, data: dict, replace: bool = True) -> None:
        """Accepts the saved file, ``{"views": {v: [points]}}`` or a bare ``{v: [points]}``."""
        if not isinstance(data, dict):
            raise AnnotationError("prompts: expected a JSON object")
        views = data.get("views", data if "format" not in data else {})
        if not isinstance(views, dict):
            raise AnnotationError("prompts: 'views' must map view names to prompts")
        next_id = int(data.get("next_id", 1)) if isinstance(data.get("next_id", 1), int) else 1
        new = {v: empty_view() for v in self.views} if replace else copy.deepcopy(self.state["views"])
        for view, vs in views.items():
            if view not in self.views:
                raise AnnotationError(f"prompts: view {view!r} is not among the views being "
                                      f"labelled ({self.views}); pass --views")
            if isinstance(vs, list):
                vs = {"points": vs}
            if not isinstance(vs, dict):
                raise AnnotationError(f"prompts: view {view!r}: expected a list of points")
            h, w = self.scan.camera(view).height, self.scan.camera(view).width
            out = new[view]
            for p in vs.get("points", []):
                try:
                    x, y = float(p["x"]), float(p["y"])
                    pt = {"id": str(p.get("id") or f"p{next_id}"), "x": x, "y": y,
                          "positive": bool(p.get("positive", True)),
                          "class": _class_id(p["class"]), "object": int(p.get("object", 0))}
                except (KeyError, TypeError, ValueError) as e:
                    raise AnnotationError(f"prompts: view {view!r}: bad point {p!r} ({e})") from None
                if not (0 <= x <= w and 0 <= y <= h):
                    raise AnnotationError(f"prompts: view {view!r}: point ({x}, {y}) outside {w}×{h}")
                if isinstance(p.get("from"), dict):
                    pt["from"] = {"view": str(p["from"].get("view")), "id": str(p["from"].get("id"))}
                next_id = max(next_id, _num(pt["id"]) + 1)
                out["points"].append(pt)
            for s in vs.get("strokes", []):
                cls = None if s.get("class") is None else _class_id(s["class"])
                pts = [[float(a), float(b)] for a, b in s.get("points", [])]
                out["strokes"].append({"id": str(s.get("id") or f"s{next_id}"), "class": cls,
                                       "radius": float(s.get("radius", 5)), "points": pts})
                next_id = max(next_id, _num(out["strokes"][-1]["id"]) + 1)
            out["choices"] = {str(k): int(c) for k, c in (vs.get("choices") or {}).items()}
            out["prior_from"] = [v for v in vs.get("prior_from", []) if v in self.views and v != view]
            out["done"] = bool(vs.get("done", False))
        with self.lock:
            self.state["views"] = new
            self.state["next_id"] = next_id
            self._invalidate(self.views)

    def prompts(self) -> dict:
        with self.lock:
            return copy.deepcopy(self.state)

    def _new_id(self, prefix: str) -> str:
        i = self.state["next_id"]
        self.state["next_id"] = i + 1
        return f"{prefix}{i}"

    # ------------------------------------------------------------ edits (each one undoable)
    def _edit(self, views_touched) -> None:
        """Call after changing self.state: invalidates, counts time, autosaves."""
        now = time.monotonic()
        self.record["active_s"] = round(self.record.get("active_s", 0.0)
                                        + min(now - self._last_edit, IDLE_CAP_S), 3)
        self._last_edit = now
        self._invalidate(views_touched)
        self._prompts_dirty = True
        if self.autosave:
            if not self.defer_prompt_save:
                self.save_prompts()
            self._wake.set()

    def _snapshot(self) -> None:
        self.history.append(copy.deepcopy(self.state["views"]))
        del self.history[:-500]
        self.future.clear()

    def click(self, view: str, x: float, y: float, positive: bool, cls, obj: int = 0,
              propagate: bool = True) -> dict:
        """Add a point; with ``propagate`` also to every other view that sees its 3D point."""
        cls = _class_id(cls)
        with self.lock:
            self.check_view(view)
            cam = self.scan.camera(view)
            if not (0 <= x < cam.width and 0 <= y < cam.height):
                raise AnnotationError(f"point ({x}, {y}) outside the {cam.width}×{cam.height} view")
            self._snapshot()
            pid = self._new_id("p")
            pt = {"id": pid, "x": float(x), "y": float(y), "positive": bool(positive),
                  "class": cls, "object": int(obj)}
            vs = self.state["views"][view]
            vs["points"].append(pt)
            vs["choices"].pop(self.object_key(cls, obj), None)
            touched, added = [view], []
            if propagate:
                for other, (ox, oy) in self.propagate_point(view, x, y).items():
                    q = dict(pt, id=self._new_id("p"), x=ox, y=oy, **{"from": {"view": view, "id": pid}})
                    self.state["views"][other]["points"].append(q)
                    self.state["views"][other]["choices"].pop(self.object_key(cls, obj), None)
                    touched.append(other)
                    added.append({"view": other, "id": q["id"], "x": ox, "y": oy})
            self.record["n_clicks"] = self.record.get("n_clicks", 0) + 1
            self._edit(touched)
            return {"id": pid, "propagated": added}

    def delete_point(self, view: str, pid: str, with_propagated: bool = True) -> list[str]:
        """Remove one point; deleting a clicked point also removes the points it propagated."""
        with self.lock:
            self.check_view(view)
            if not any(p["id"] == pid for p in self.state["views"][view]["points"]):
                raise AnnotationError(f"view {view!r} has no point {pid!r}")
            self._snapshot()
            touched = []
            for v, vs in self.state["views"].items():
                keep = [p for p in vs["points"]
                        if not ((v == view and p["id"] == pid) or
                                (with_propagated and p.get("from", {}).get("id") == pid
                                 and p["from"].get("view") == view))]
                if len(keep) != len(vs["points"]):
                    vs["points"] = keep
                    touched.append(v)
            self._edit(touched)
            return touched

    def cycle_mask(self, view: str, cls, obj: int = 0, step: int = 1) -> int:
        """Show the next multi-mask candidate of an object; returns the chosen index."""
        cls = _class_id(cls)
        with self.lock:
            self.check_view(view)
            key = self.object_key(cls, obj)
            pts = dict(self.objects(view)).get(key)
            pred = self.predict_object(view, pts) if pts else None
            if pred is None:
                raise AnnotationError(f"view {view!r}: no mask for class {CLASS_NAMES[cls]} yet")
            self._snapshot()
            ch = self.state["views"][view]["choices"]
            ch[key] = (ch.get(key, pred.best) + step) % pred.n
            self._edit([view])
            return ch[key]

    def stroke(self, view: str, cls, radius: float, points: list) -> str:
        """Brush (class) or eraser (cls None) along a polyline of image points."""
        cls = None if cls is None else _class_id(cls)
        pts = [[float(a), float(b)] for a, b in points]
        if not pts or not 0 < float(radius) <= 256:
            raise AnnotationError("stroke: needs points and 0 < radius <= 256")
        with self.lock:
            self.check_view(view)
            self._snapshot()
            sid = self._new_id("s")
            self.state["views"][view]["strokes"].append(
                {"id": sid, "class": cls, "radius": float(radius), "points": pts})
            self.record["n_strokes"] = self.record.get("n_strokes", 0) + 1
            self._edit([view])
            return sid

    def set_done(self, view: str, done: bool) -> None:
        with self.lock:
            self.check_view(view)
            self._snapshot()
            self.state["views"][view]["done"] = bool(done)
            self._edit([])

    def set_prior_from(self, view: str, sources: list[str] | None = None) -> list[str]:
        """Fill the view's non-annotated pixels from other views (default: the done ones)."""
        with self.lock:
            self.check_view(view)
            if sources is None:
                sources = [v for v in self.views if v != view and self.state["views"][v]["done"]]
            for s in sources:
                self.check_view(s)
            self._snapshot()
            self.state["views"][view]["prior_from"] = [s for s in dict.fromkeys(sources) if s != view]
            self._edit([view])
            return self.state["views"][view]["prior_from"]

    def undo(self) -> list[str]:
        return self._restore(self.history, self.future)

    def redo(self) -> list[str]:
        return self._restore(self.future, self.history)

    def _restore(self, src: list, dst: list) -> list[str]:
        with self.lock:
            if not src:
                return []
            dst.append(copy.deepcopy(self.state["views"]))
            old, self.state["views"] = self.state["views"], src.pop()
            touched = [v for v in self.views if old[v] != self.state["views"][v]]
            self._edit(touched)
            return touched

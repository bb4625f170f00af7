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
import re
import threading
import time
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from hcdata import format as fmt
from hcdata.classes import CLASS_ID, CLASS_NAMES, IGNORE, NUM_CLASSES, body_prior_labels
from hcdata.renders import RenderedScan, load_scan

from . import consistency
from .engine import Embedding, EmbeddingCache, Engine, Prediction, image_sha256

PROMPTS_FORMAT = "humancrafter-prompts"
PROMPTS_VERSION = 1
ANNOTATION_DIR = "annotation"
DEFAULT_N_VIEWS = 8
IDLE_CAP_S = 120.0  # gaps longer than this between edits do not count as annotation time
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


def _class_id(value) -> int:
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


class _LRU(OrderedDict):
    def __init__(self, capacity: int):
        super().__init__()
        self.capacity = capacity

    def get(self, key, default=None):
        if key in self:
            self.move_to_end(key)
            return self[key]
        return default

    def put(self, key, value):
        self[key] = value
        self.move_to_end(key)
        while len(self) > self.capacity:
            self.popitem(last=False)


class Annotation:
    """State and logic of one scan's annotation; thread-safe (one lock around the state)."""

    def __init__(self, scan_dir: Path, engine: Engine, views: str | list[str] | None = None,
                 cache_dir: Path | None = None, prior: bool = True,
                 depth_tol: float = consistency.DEPTH_TOL, autosave: bool = True,
                 resume: bool = True):
        self.scan_dir = Path(scan_dir)
        self.scan = load_scan(self.scan_dir)
        self.engine = engine
        self.use_prior = prior
        self.prelabels: dict[str, np.ndarray] = {}  # view -> pre-label map from a model, if any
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
            d["prior"] = self.scan.read(view, "prior") if "prior" in self.scan.passes else None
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

    # ------------------------------------------------------------ masks
    @staticmethod
    def object_key(cls: int, obj: int = 0) -> str:
        return f"{cls}:{obj}"

    def objects(self, view: str) -> list[tuple[str, list[dict]]]:
        """(key, points) per (class, object) in order of first point: the overlap order."""
        groups: dict[str, list[dict]] = {}
        for p in self.state["views"][view]["points"]:
            groups.setdefault(self.object_key(p["class"], p.get("object", 0)), []).append(p)
        return list(groups.items())

    def predict_object(self, view: str, pts: list[dict]) -> Prediction | None:
        """The object's prediction: SAM is run along the click chain, feeding each step's
        low-res mask into the next (one decoder call per new click; prefixes are cached)."""
        if not any(p["positive"] for p in pts):
            return None
        chain = tuple((round(p["x"], 3), round(p["y"], 3), p["positive"]) for p in pts)
        key = (view, chain)
        hit = self._pred.get(key)
        if hit is not None:
            return hit
        emb = self.embedding(view)
        region = self.pixels(view)["alpha"]
        coords = np.array([c[:2] for c in chain], np.float64)
        labels = np.array([1.0 if c[2] else 0.0 for c in chain], np.float32)
        if self.engine.family == "classical":
            pred = self.engine.predict(emb, coords, labels, None, region)
        else:
            start, low = 0, None
            for i in range(len(chain) - 1, 0, -1):
                low = self._low.get((view, chain[:i]))
                if low is not None:
                    start = i
                    break
            for i in range(start, len(chain)):
                pred = self.engine.predict(emb, coords[: i + 1], labels[: i + 1], low, region)
                low = pred.low_res[pred.best]
                self._low.put((view, chain[: i + 1]), low)
        self._pred.put(key, pred)
        return pred

    def masks(self, view: str) -> list[tuple[str, int, np.ndarray, int, int]]:
        """(key, class, mask, chosen index, n candidates) per object, in overlap order."""
        out = []
        choices = self.state["views"][view]["choices"]
        for key, pts in self.objects(view):
            pred = self.predict_object(view, pts)
            if pred is None:
                continue
            idx = choices.get(key, pred.best) % pred.n
            out.append((key, pts[0]["class"], pred.mask(idx), idx, pred.n))
        return out

    # ------------------------------------------------------------ composing labels
    def base_labels(self, view: str) -> np.ndarray:
        """Layers 1-2: 0 outside the scan mask, the body part map inside (255 off the body)."""
        px = self.pixels(view)
        if "base" not in px:
            if self.use_prior and view in self.prelabels:  # a model's map (annotate/prelabel_sapiens.py)
                px["base"] = self.prelabels[view].copy()
            elif self.use_prior and px["parts"] is not None:
                px["base"] = body_prior_labels(px["alpha"], px["parts"], px["prior"])
            else:
                px["base"] = np.where(px["alpha"], IGNORE, 0).astype(np.uint8)
        return px["base"].copy()

    def _compose(self, view: str, propagated: bool) -> np.ndarray:
        px = self.pixels(view)
        vs = self.state["views"][view]
        lab = self.base_labels(view)
        if propagated and vs["prior_from"]:
            warped = self.propagated_prior(view)
            m = px["alpha"] & (warped != IGNORE)
            lab[m] = warped[m]
        base = lab.copy()
        for _key, cls, mask, _i, _n in self.masks(view):
            np.copyto(lab, np.uint8(cls), where=mask)  # masks are already clipped to alpha
        for s in vs["strokes"]:
            m = stroke_mask(s, lab.shape) & px["alpha"]
            lab[m] = base[m] if s["class"] is None else s["class"]
        return lab

    def own_labels(self, view: str) -> np.ndarray:
        with self.lock:
            if view not in self._own:
                self._own[view] = self._compose(view, propagated=False)
            return self._own[view]

    def labels(self, view: str) -> np.ndarray:
        """The view's label map (uint8 class ids, 255 = unlabelled)."""
        with self.lock:
            self.check_view(view)
            if view not in self._labels:
                if self.state["views"][view]["prior_from"]:
                    self._labels[view] = self._compose(view, propagated=True)
                else:
                    self._labels[view] = self.own_labels(view)
            return self._labels[view]

    def propagated_prior(self, view: str) -> np.ndarray:
        px = self.pixels(view)
        cam = px["cam"]
        srcs = sorted(self.state["views"][view]["prior_from"],
                      key=lambda s: -_view_cos(cam, self.scan.camera(s)))
        sources = [(self.scan.camera(s).K, self.scan.camera(s).w2c, self.pixels(s)["depth"],
                    self.own_labels(s)) for s in srcs]
        return consistency.warp_labels(cam.K, cam.w2c, px["depth"], sources, self.depth_tol)

    def _invalidate(self, views) -> None:
        views = set(views)
        # A view's propagated prior depends on its sources' own labels.
        dependants = {v for v in self.views
                      if set(self.state["views"].get(v, {}).get("prior_from", [])) & views}
        for v in views:
            self._own.pop(v, None)
        for v in views | dependants:
            self._labels.pop(v, None)
            self._dirty.add(v)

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

    def propagate_point(self, view: str, x: float, y: float) -> dict[str, tuple[float, float]]:
        """Where the surface point under (x, y) of ``view`` is visible in the other views."""
        px = self.pixels(view)
        X = consistency.lift(px["cam"].K, px["cam"].w2c, px["depth"], x, y)
        if X is None:
            return {}
        out = {}
        for other in self.views:
            if other == view:
                continue
            o = self.pixels(other)
            hit = consistency.visible_at(o["cam"].K, o["cam"].w2c, o["depth"], X, self.depth_tol)
            if hit is not None:
                out[other] = hit
        return out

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

    # ------------------------------------------------------------ saving
    def save_prompts(self) -> None:
        # Serialize under the state lock, write under the I/O lock only: a slow disk never
        # blocks a click, and writes stay in order (no older state lands after a newer one).
        with self._io_lock:
            with self.lock:
                self._prompts_dirty = False
                data = json.dumps(self.state, indent=1) + "\n"
            fmt.atomic_write_bytes(self.prompts_path, data.encode())

    def save_pending(self) -> None:
        """Write prompts.json if an edit is not on disk yet (the server calls it right after
        each reply, so the write is not on the click's latency path)."""
        if self._prompts_dirty and self.autosave:
            self.save_prompts()

    def _load_record(self) -> dict:
        rec = {}
        if self.record_path.is_file():
            try:
                rec = json.loads(self.record_path.read_text())
            except json.JSONDecodeError:
                rec = {}
        rec.setdefault("created", fmt.utc_now())
        rec.setdefault("active_s", 0.0)
        rec["sessions"] = rec.get("sessions", []) + [{"started": fmt.utc_now()}]
        return rec

    def write_record(self) -> None:
        with self._io_lock:
            with self.lock:
                data = json.dumps(self._update_record(), indent=1) + "\n"
            fmt.atomic_write_bytes(self.record_path, data.encode())

    def _update_record(self) -> dict:
        rec = self.record
        rec.update({"scan_id": self.scan.scan_id, "updated": fmt.utc_now(),
                    "engine": self.engine.describe(), "views": self.views,
                    "done": [v for v in self.views if self.state["views"][v]["done"]],
                    "n_points": {v: len(self.state["views"][v]["points"]) for v in self.views},
                    "prompts": str(self.prompts_path.relative_to(self.scan_dir)),
                    "labels": {v: str(fmt.label_path(Path("."), v)) for v in self.views}})
        rec["encode_s_per_view"] = {k[:16]: round(s, 4) for k, s in self.cache.encode_s.items()}
        rec["sessions"][-1]["ended"] = fmt.utc_now()
        return rec

    def write_labels(self, views=None) -> list[Path]:
        """Compose and write labels/<view>.png (atomic) for the given (default: dirty) views."""
        with self.lock:
            todo = list(self._dirty) if views is None else list(views)
            self._dirty.difference_update(todo)
        out = []
        for v in self.views:
            if v in todo:
                lab = self.labels(v)
                p = fmt.label_path(self.scan_dir, v)
                fmt.write_png(p, lab)
                out.append(p)
        return out

    def flush(self, all_views: bool = False, prompts: bool = True) -> list[Path]:
        """Everything to disk now: prompts, dirty (or all) label maps, the record."""
        if prompts:
            self.save_prompts()
        paths = self.write_labels(self.views if all_views else None)
        self.write_record()
        return paths

    def start_writer(self, interval: float = 0.5) -> None:
        """Background writer: label maps follow the prompts within ``interval`` seconds."""
        def run():
            while not self._stop:
                self._wake.wait(timeout=5.0)
                if self._stop:
                    break
                # Debounce: the click's reply goes out first, a burst of edits is one write.
                time.sleep(interval)
                self._wake.clear()
                try:
                    if self._dirty:
                        self.write_labels()
                        self.write_record()
                except Exception as e:  # keep autosaving; the next edit retries
                    print(f"annotate: autosave failed: {e}")
        self._writer = threading.Thread(target=run, name="annotate-writer", daemon=True)
        self._writer.start()

    def close(self) -> None:
        self._stop = True
        self._wake.set()
        if self._writer is not None:
            self._writer.join(timeout=10)
        self.flush()


def stroke_mask(stroke: dict, shape) -> np.ndarray:
    """Pixels whose centres lie within ``radius`` of the stroke's polyline."""
    m = np.zeros(shape, np.uint8)
    pts = np.asarray(stroke["points"], np.float64) - 0.5  # to pixel-index frame for cv2
    r = float(stroke["radius"])
    sh = 4  # cv2 sub-pixel shift bits
    P = np.round(pts * (1 << sh)).astype(np.int32)
    if len(P) == 1:
        cv2.circle(m, tuple(P[0]), int(round(r * (1 << sh))), 1, -1, cv2.LINE_8, sh)
    else:
        cv2.polylines(m, [P.reshape(-1, 1, 2)], False, 1, max(1, int(round(2 * r))), cv2.LINE_8, sh)
        for p in (P[0], P[-1]):
            cv2.circle(m, tuple(p), int(round(r * (1 << sh))), 1, -1, cv2.LINE_8, sh)
    return m.astype(bool)


def _num(pid: str) -> int:
    m = re.search(r"(\d+)$", pid)
    return int(m.group(1)) if m else 0


def _view_cos(a, b) -> float:
    za, zb = a.w2c[2, :3], b.w2c[2, :3]  # viewing directions (camera z axes in world)
    return float(za @ zb)

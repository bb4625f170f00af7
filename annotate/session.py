"""One scan's annotation: the state (prompts), the edits on it, and the objects that serve it.

The prompts file is the source of truth; every label map is a pure function of it (plus the
renders and the engine), so a crash loses nothing and ``--prompts --no-ui`` replays it. The work
is split by responsibility: ``prompts`` validates and parses, ``compose`` turns prompts into
masks and label maps, ``propagation`` moves prompts and labels between views, ``undo`` keeps
edits as deltas, ``persistence`` writes files. This module holds the state and the edits.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np

from hcdata.classes import CLASS_NAMES
from hcdata.renders import load_scan

from annotate.state import edits
from annotate.views import consistency
from annotate.state.compose import Composer, stroke_mask
from annotate.engines import Embedding, EmbeddingCache, Engine, image_sha256
from annotate.views.lifting import Lifting
from annotate.state.persistence import Persistence
from annotate.state.prompts import (
    ANNOTATION_DIR,
    DEFAULT_CARRY,
    DEFAULT_FILL,
    DEFAULT_N_VIEWS,
    PROMPTS_FORMAT,
    PROMPTS_VERSION,
    AnnotationError,
    box_corners,
    empty_view,
    finite,
    loads_strict,
    parse_views,
    resolve_scan_dir,
    select_views,
    stroke_points,
)
from annotate.state.prompts import class_id as _class_id
from annotate.views.propagation import Propagation
from annotate.state.undo import Entry, History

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


LITTLE = 0.01  # a click that changed less of the region it aimed at gets a hint in the UI


def changed_share(before: np.ndarray, after: np.ndarray, x: float, y: float) -> dict:
    """How much a click changed of the region it aimed at: the 4-connected region of the
    clicked pixel's label in the map as it was shown; ``share`` = changed pixels in that region
    / its size, ``pixels`` = changed pixels in the whole view; ``little`` below LITTLE."""
    iy, ix = edits.pixel_of(before.shape, x, y)
    same = (before == before[iy, ix]).astype(np.uint8)
    _n, comp = cv2.connectedComponents(same, connectivity=4)
    region = comp == comp[iy, ix]
    diff = before != after
    share = float((diff & region).sum()) / max(int(region.sum()), 1)
    return {"share": round(share, 5), "region": int(region.sum()), "pixels": int(diff.sum()),
            "little": share < LITTLE}


class Annotation(Composer, Lifting, Propagation, Persistence):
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
        self._init_caches()
        self._init_lifting()
        self._pixels: dict[str, dict] = {}
        self.history = History()
        self._tx: Entry | None = None
        self._dirty: set[str] = set()
        self._writer: threading.Thread | None = None
        self._wake = threading.Event()
        self._stop = False
        self._last_edit = time.monotonic()
        self.progress = {"encoded": 0, "total": 0, "error": None, "encoding": None, "ready": []}
        self._focus: str | None = None  # the view the annotator looks at (focus())
        self._init_persistence()
        self.defer_prompt_save = False  # the server sets it and calls save_pending per reply

        saved = None
        if resume and self.prompts_path.is_file():
            saved = loads_strict(self.prompts_path.read_bytes(), str(self.prompts_path))
        if isinstance(views, str) or views is None:
            if views is None and isinstance(saved, dict) and saved.get("selected_views"):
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
            try:
                self.load_prompts(saved, replace=True)
            except AnnotationError as e:
                raise AnnotationError(f"{self.prompts_path}: {e} (--fresh starts over)") from None
        self.record = self._load_record()

    # ------------------------------------------------------------ inputs per view
    def pixels(self, view: str) -> dict:
        """Decoded rgb / alpha / depth / parts and the camera of a view (cached)."""
        self.check_view(view)
        if view not in self._pixels:
            cam = self.scan.camera(view)
            d = {"cam": cam, "rgb": self.scan.read(view, "rgb"),
                 "alpha": self.scan.read(view, "alpha") > 0,
                 "depth": self.scan.surface_depth(view)}
            d["parts"] = self.scan.read(view, "parts") if "parts" in self.scan.passes else None
            d["prior"] = self.scan.read(view, "prior") if "prior" in self.scan.passes else None
            self._pixels[view] = d
        return self._pixels[view]

    def check_view(self, view: str) -> None:
        if view not in self.views:
            raise AnnotationError(f"view {str(view)[:80]!r} is not among the views being labelled")

    def size(self, view: str) -> tuple[int, int]:
        cam = self.scan.camera(view)
        return cam.width, cam.height

    def embedding(self, view: str) -> Embedding:
        px = self.pixels(view)
        if "key" not in px:  # hash the image once, not on every click
            px["key"] = image_sha256(px["rgb"])
        return self.cache.get(px["rgb"], px["key"])

    def encoded(self, view: str) -> bool:
        """Whether the view's embedding is ready (memory or disk): a click will not wait."""
        px = self.pixels(view)
        if "key" not in px:
            px["key"] = image_sha256(px["rgb"])
        return self.cache.ready(px["key"])

    def focus(self, view: str) -> None:
        """The annotator looks at ``view``: the background encoder does it next, then the views
        nearest to it (viewing directions), so the next view a user opens is likely ready."""
        if view in self.views:
            self._focus = view

    def encode_order(self, focus: str | None) -> list[str]:
        """Views in the order the background encoder takes them: ``focus`` (default the first
        view), then by angle between viewing directions, nearest first."""
        from annotate.views.propagation import _view_cos

        f = focus if focus in self.views else self.views[0]
        cam = self.scan.camera(f)
        return sorted(self.views, key=lambda v: (v != f, -_view_cos(cam, self.scan.camera(v)),
                                                 self.views.index(v)))

    def encode_all(self) -> None:
        """Encode every view once, in the order the annotator needs them (encode_order after
        every view: a view the user moves to jumps the queue). The UI shows ``progress``."""
        self.progress = {"encoded": 0, "total": len(self.views), "error": None,
                         "encoding": None, "ready": []}
        todo = set(self.views)
        while todo and not self._stop:
            v = next(u for u in self.encode_order(self._focus) if u in todo)
            todo.discard(v)
            self.progress["encoding"] = v
            try:
                self.embedding(v)
            except Exception as e:  # shown in the UI; clicks on that view will raise again
                self.progress["error"] = f"{v}: {e}"
            self.progress["encoded"] += 1
            self.progress["ready"] = [u for u in self.views if u not in todo]
        self.progress["encoding"] = None

    # ------------------------------------------------------------ prompts file
    def load_prompts(self, data: dict, replace: bool = True) -> None:
        """Accepts the saved file, ``{"views": {v: [points]}}`` or a bare ``{v: [points]}``."""
        import copy

        base = None if replace else copy.deepcopy(self.state["views"])
        new, next_id = parse_views(data, self.views, {v: self.size(v) for v in self.views}, base)
        with self.lock:
            self.state["views"] = new
            self.state["next_id"] = max(next_id, self.state["next_id"] if not replace else 1)
            self.history.clear()
            self._invalidate(self.views)
            self._prompts_changed(self.views)

    def prompts(self) -> dict:
        import copy

        with self.lock:
            return copy.deepcopy(self.state)

    def _new_id(self, prefix: str) -> str:
        i = self.state["next_id"]
        self.state["next_id"] = i + 1
        return f"{prefix}{i}"

    def is_done(self, view: str) -> bool:
        return bool(self.state["views"][view]["done"])

    # ------------------------------------------------------------ edits (each one undoable)
    def _begin(self, view: str | None, what: str) -> None:
        self._tx = Entry(view, what)

    def _op(self, op) -> None:
        """Record an operation already applied to the state."""
        self._tx.ops.append(op)

    def _add(self, view: str, lst: str, item: dict) -> None:
        self.state["views"][view][lst].append(item)
        self._op(("add", view, lst, item))

    def _remove(self, view: str, lst: str, index: int) -> None:
        item = self.state["views"][view][lst].pop(index)
        self._op(("remove", view, lst, index, item))

    def _set(self, view: str, field: str, key, value) -> None:
        from annotate.state.undo import get_field, set_field

        vs = self.state["views"][view]
        old = get_field(vs, field, key)
        if old == value:
            return
        set_field(vs, field, key, value)
        self._op(("set", view, field, key, old, value))

    def _commit(self) -> list[str]:
        """End an edit: history, invalidation, time count, autosave. Returns the views touched."""
        entry, self._tx = self._tx, None
        self.history.push(entry)
        touched = entry.views
        self._edit(touched)
        return touched

    def _edit(self, views_touched) -> None:
        now = time.monotonic()
        self.record["active_s"] = round(self.record.get("active_s", 0.0)
                                        + min(now - self._last_edit, IDLE_CAP_S), 3)
        self._last_edit = now
        self._invalidate(views_touched)
        self._prompts_changed(views_touched)
        if self.autosave:
            if not self.defer_prompt_save:
                self.save_prompts()
            self._wake.set()

    def _checked_prompt(self, view: str, x: float, y: float, positive: bool, box):
        """A point (or a box, which stands for its centre, positive) inside the view, or one error."""
        w, h = self.size(view)
        if box is not None:
            box = box_corners(box, w, h, "box")
            x, y, positive = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2, True
        if not (0 <= x < w and 0 <= y < h):
            raise AnnotationError(f"point ({x}, {y}) outside the {w}×{h} view")
        return x, y, positive, box

    def click(self, view: str, x: float, y: float, positive: bool, cls, obj: int = 0,
              propagate: bool = True, box=None, lift: bool | None = None) -> dict:
        """Add a point (or a box, corners [x0, y0, x1, y1]) and carry it to the other views
        (except views marked done: locked until reopened). Without flags it does what the UI
        does by default (prompts.DEFAULT_CARRY). ``lift``: the object's mask is lifted through
        the surface: every other (not done) view without prompts for the object gets a lifted
        entry (lifting.py), except the views that see the point LIFT_FINER times finer
        (propagation.py), which get the point; else, with ``propagate``, the point goes to
        every view that sees its 3D point. ``propagate=False`` alone carries nothing."""
        from annotate.state.undo import MISSING

        if lift is None:
            lift = bool(propagate) and DEFAULT_CARRY == "lift"

        cls = _class_id(cls)
        x, y = finite(x, "click x"), finite(y, "click y")
        obj = int(finite(obj, "object"))
        if not 0 <= obj < 1000:
            raise AnnotationError(f"object {obj} outside 0..999")
        with self.lock:
            self.check_view(view)
            x, y, positive, box = self._checked_prompt(view, x, y, positive, box)
            self._begin(view, "box" if box else "click")
            pid = self._new_id("p")
            pt = {"id": pid, "x": float(x), "y": float(y), "positive": bool(positive),
                  "class": cls, "object": obj}
            if box is not None:
                pt["box"] = box
            self._add(view, "points", pt)
            self._set(view, "choices", self.object_key(cls, obj), MISSING)
            added = []
            if lift:
                key = self.object_key(cls, obj)
                finer = self.finer_views(view, x, y) if box is None else {}
                for other in self.targets(view):
                    if other in finer:  # a view that sees the point much finer gets the point
                        added.append(self._carry_point(view, pt, other, *finer[other]))
                    elif key not in dict(self.objects(other)):
                        q = {"id": self._new_id("p"), "lift": {"view": view}, "class": cls,
                             "object": obj, "positive": True, "from": {"view": view, "id": pid}}
                        self._add(other, "points", q)
                        added.append({"view": other, "id": q["id"], "lift": True})
            elif propagate and box is None:
                for other, (ox, oy) in self.propagate_point(view, x, y).items():
                    added.append(self._carry_point(view, pt, other, ox, oy))
            self.record["n_clicks"] = self.record.get("n_clicks", 0) + 1
            before = self._labels.get(view)  # what the annotator saw (composed for the last reply)
            touched = self._commit()
            out = {"id": pid, "propagated": added, "touched": touched}
            if before is not None:
                out["changed"] = changed_share(before, self.labels(view), x, y)
            return out

    def _carry_point(self, view: str, pt: dict, other: str, ox: float, oy: float) -> dict:
        """Add the click ``pt`` of ``view`` to ``other`` at (ox, oy), carried (undoable there);
        the object's candidate choice there is reset. Inside an edit."""
        from annotate.state.undo import MISSING

        q = dict(pt, id=self._new_id("p"), x=ox, y=oy, **{"from": {"view": view, "id": pt["id"]}})
        self._add(other, "points", q)
        self._set(other, "choices", self.object_key(pt["class"], pt["object"]), MISSING)
        return {"view": other, "id": q["id"], "x": ox, "y": oy}

    def preview(self, view: str, x: float, y: float, positive: bool, cls, obj: int = 0, box=None):
        """The mask the object would get with one more point (or box), without changing anything:
        the UI's hover preview. H×W bool, or None when the object would have no mask."""
        cls = _class_id(cls)
        x, y = finite(x, "preview x"), finite(y, "preview y")
        with self.lock:
            self.check_view(view)
            x, y, positive, box = self._checked_prompt(view, x, y, positive, box)
            pts = list(dict(self.objects(view)).get(self.object_key(cls, int(obj)), []))
            pt = {"x": x, "y": y, "positive": bool(positive), "class": cls}
            if box is not None:
                pt["box"] = box
            pred = self.predict_object(view, pts + [pt])
            return None if pred is None else pred.mask(pred.best)

    def delete_point(self, view: str, pid: str, with_propagated: bool = True) -> list[str]:
        """Remove one point; deleting a clicked point also removes the points it propagated."""
        with self.lock:
            self.check_view(view)
            if not any(p["id"] == pid for p in self.state["views"][view]["points"]):
                raise AnnotationError(f"view {view!r} has no point {str(pid)[:80]!r}")
            self._begin(view, "delete")
            for v, vs in self.state["views"].items():
                for i in range(len(vs["points"]) - 1, -1, -1):
                    p = vs["points"][i]
                    if (v == view and p["id"] == pid) or (
                            with_propagated and p.get("from", {}).get("id") == pid
                            and p["from"].get("view") == view):
                        self._remove(v, "points", i)
            return self._commit()

    def cycle_mask(self, view: str, cls, obj: int = 0, step: int = 1) -> int:
        """Show the next multi-mask candidate of an object; returns the chosen index."""
        cls = _class_id(cls)
        with self.lock:
            self.check_view(view)
            key = self.object_key(cls, obj)
            pts = dict(self.objects(view)).get(key)
            ent = self.object_masks(view, key, pts, None) if pts else None
            if ent is None:
                raise AnnotationError(f"view {view!r}: no mask for class {CLASS_NAMES[cls]} yet")
            self._begin(view, "mask choice")
            ch = self.state["views"][view]["choices"]
            self._set(view, "choices", key, (ch.get(key, ent.best) + int(step)) % ent.n)
            self._commit()
            return ch[key]

    def stroke(self, view: str, cls, radius: float, points: list, lift: bool | None = None) -> str:
        """Brush (class) or eraser (cls None) along a polyline of image points; with ``lift``
        it also paints (or erases) the same surface in every other view that is not done.
        Without it, what the UI does by default (its "lift masks" box, prompts.DEFAULT_CARRY)."""
        if lift is None:
            lift = DEFAULT_CARRY == "lift"
        cls = None if cls is None else _class_id(cls)
        radius = finite(radius, "stroke radius")
        if not 0 < radius <= 256:
            raise AnnotationError("stroke: needs 0 < radius <= 256")
        with self.lock:
            self.check_view(view)
            pts = stroke_points(points, *self.size(view))
            self._begin(view, "stroke")
            sid = self._new_id("s")
            self._add(view, "strokes", {"id": sid, "class": cls, "radius": radius, "points": pts})
            if lift:
                for other in self.targets(view):
                    self._add(other, "strokes", {"id": self._new_id("s"), "class": cls,
                                                 "lift": {"view": view, "stroke": sid}})
            self.record["n_strokes"] = self.record.get("n_strokes", 0) + 1
            self._commit()
            return sid

    def set_done(self, view: str, done: bool, fill: bool | None = None) -> None:
        """Mark a view done (locked against propagated prompts) or reopen it. With ``fill``
        (default prompts.DEFAULT_FILL) a done view also fills the unlabelled pixels of every
        view not done (it joins their ``prior_from``), and reopening it takes it out again; one
        edit, one undo."""
        fill = DEFAULT_FILL if fill is None else bool(fill)
        with self.lock:
            self.check_view(view)
            self._begin(view, "done" if done else "reopen")
            self._set(view, "done", None, bool(done))
            if fill:
                for other in self.views:
                    if other == view:
                        continue
                    srcs = self.state["views"][other]["prior_from"]
                    if done and not self.is_done(other) and view not in srcs:
                        self._set(other, "prior_from", None, srcs + [view])
                    elif not done and view in srcs:
                        self._set(other, "prior_from", None, [s for s in srcs if s != view])
            self._commit()

    def set_prior_from(self, view: str, sources: list[str] | None = None) -> list[str]:
        """Fill the view's non-annotated pixels from other views (default: the done ones)."""
        with self.lock:
            self.check_view(view)
            if sources is None:
                sources = [v for v in self.views if v != view and self.state["views"][v]["done"]]
            if not isinstance(sources, list):
                raise AnnotationError("sources: a list of view names")
            for s in sources:
                self.check_view(s)
            self._begin(view, "fill from views")
            self._set(view, "prior_from", None, [s for s in dict.fromkeys(sources) if s != view])
            self._commit()
            return self.state["views"][view]["prior_from"]

    def drop_carried(self, view: str) -> dict | None:
        """Take back the latest change carried into ``view`` from another view (a lifted mask,
        a lifted stroke or a propagated point; the newest by id), in this view only: an edit
        of this view, so Ctrl+Z here brings it back. None when nothing was carried here."""
        with self.lock:
            self.check_view(view)
            vs = self.state["views"][view]
            items = [(edits.id_number(it.get("id")), lst, i) for lst in ("points", "strokes")
                     for i, it in enumerate(vs[lst]) if "lift" in it or "from" in it]
            if not items:
                return None
            _n, lst, i = max(items)
            item = vs[lst][i]
            self._begin(view, "drop carried")
            self._remove(view, lst, i)
            self._commit()
            src = item.get("from", item.get("lift", {})).get("view")
            return {"dropped": item["id"], "from": src}

    def undo(self, view: str | None = None) -> list[str]:
        """Undo the latest edit made in ``view`` (any view for None); returns the views it changed."""
        return self._step(self.history.undo, view)

    def redo(self, view: str | None = None) -> list[str]:
        return self._step(self.history.redo, view)

    def _step(self, fn, view) -> list[str]:
        with self.lock:
            entry = fn(self.state["views"], view)
            if entry is None:
                return []
            self.last_step = {"what": entry.what, "view": entry.view, "views": entry.views}
            self._edit(entry.views)
            return entry.views

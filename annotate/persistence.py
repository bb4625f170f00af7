"""Writing a session: prompts.json, record.json, labels/<view>.png (all atomic), autosave thread."""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path

from hcdata import format as fmt

from .prompts import dumps_strict


class Persistence:
    """Mixin of Annotation: everything that reaches the disk."""

    def _init_persistence(self) -> None:
        self._prompts_dirty = False
        self._view_json: dict[str, str] = {}  # each view's part of prompts.json, serialized
        self._item_json: dict[tuple, str] = {}  # (view, list, id) -> a point's / stroke's JSON

    def _prompts_changed(self, views) -> None:
        for v in views:
            self._view_json.pop(v, None)
        self._prompts_dirty = True

    def prompts_json(self) -> str:
        """prompts.json's text. Incremental: only views changed since the last save are
        serialized again, so a save costs the edit's size plus one concatenation."""
        with self.lock:
            parts = []
            for v in self.views:
                if v not in self._view_json:
                    self._view_json[v] = self._serialize_view(v)
                parts.append(f"{dumps_strict(v)}:{self._view_json[v]}")
            head = {k: val for k, val in self.state.items() if k != "views"}
            return dumps_strict(head)[:-1] + ',"views":{\n' + ",\n".join(parts) + "}}\n"

    def _serialize_view(self, v: str) -> str:
        """One view's JSON from its items' cached JSON: points and strokes are never changed in
        place (an edit adds or removes whole items), so each is serialized once."""
        vs = self.state["views"][v]
        lists = []
        for name in ("points", "strokes"):
            items = []
            for it in vs[name]:
                k = (v, name, it["id"])
                if k not in self._item_json:
                    self._item_json[k] = dumps_strict(it)
                items.append(self._item_json[k])
            lists.append(f'"{name}":[' + ",".join(items) + "]")
        rest = dumps_strict({k: val for k, val in vs.items() if k not in ("points", "strokes")})
        return "{" + ",".join(lists) + ("," + rest[1:] if rest != "{}" else "}")

    def save_prompts(self) -> None:
        # Serialize under the state lock, write under the I/O lock only: a slow disk never
        # blocks a click, and writes stay in order (no older state lands after a newer one).
        with self._io_lock:
            with self.lock:
                self._prompts_dirty = False
                data = self.prompts_json()
            fmt.atomic_write_bytes(self.prompts_path, data.encode())

    def save_pending(self) -> None:
        """Write prompts.json if an edit is not on disk yet (the server calls it right after
        each reply). With the background writer running, its saver thread does it at once, so
        a long session's save (it grows with the file) never delays the next request either."""
        if not (self._prompts_dirty and self.autosave):
            return
        if getattr(self, "_saver", None) is not None and self._saver.is_alive():
            self._save_now.set()
        else:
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

        def save():
            while not self._stop:
                if self._save_now.wait(timeout=5.0):
                    self._save_now.clear()  # edits made while saving trigger the next save
                    try:
                        if self._prompts_dirty:
                            self.save_prompts()
                    except Exception as e:  # the next edit retries; close() saves for sure
                        print(f"annotate: saving prompts failed: {e}")
        self._save_now = threading.Event()
        self._saver = threading.Thread(target=save, name="annotate-saver", daemon=True)
        self._saver.start()

    def close(self) -> None:
        self._stop = True
        self._wake.set()
        if getattr(self, "_saver", None) is not None:
            self._save_now.set()
            self._saver.join(timeout=10)
        if self._writer is not None:
            self._writer.join(timeout=10)
        self.flush()

"""Writing a session: prompts.json, record.json, labels/<view>.png (all atomic), autosave thread,
and the journal that makes an edit durable before the server acknowledges it.

Durability (docs/annotate.md): ``annotation/prompts.journal`` is append-only JSON lines, one
per :meth:`Persistence.make_durable`: ``{"seq", "head", "views": {view: its whole state}}`` for
the views changed since the previous line, written and fsynced before the reply goes out (edits
that arrive together share one line and one fsync). prompts.json carries ``journal_seq``, the
last edit it holds; a session opening the scan first folds every journal line with a larger
``seq`` into prompts.json (a torn last line was never acknowledged and is dropped), then
empties the journal. So kill -9 after a 200 loses nothing.

record.json carries ``labels_seq``, the last edit the label maps on disk hold (written after
the maps); readers of labels in hcdata (:mod:`hcdata.edits`) refuse a scan whose journal is not
empty or whose prompts.json holds a later edit than ``labels_seq``, until a session (``--no-ui``)
writes the maps again.
"""
from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

from hcdata import format as fmt
from hcdata import publish
from hcdata.edits import JOURNAL_FILE, read_seq

from annotate.state.prompts import AnnotationError, dumps_strict, loads_strict



def _durable_write(path: Path, data: bytes) -> None:
    """Atomic write whose content is on disk before it replaces ``path`` (fsync, then rename)."""
    import tempfile

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        fmt.honour_umask(fd)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def replay_journal(prompts_path: Path) -> int:
    """Fold ``prompts.journal`` into prompts.json (beside it) and empty the journal; the number
    of journal lines applied. A line that does not parse ends the replay (a torn last write)."""
    journal = prompts_path.with_name(JOURNAL_FILE)
    try:
        raw = journal.read_bytes()
    except FileNotFoundError:
        return 0
    base = loads_strict(prompts_path.read_bytes(), str(prompts_path)) if prompts_path.is_file() else {}
    if not isinstance(base, dict):
        raise AnnotationError(f"{prompts_path}: not a JSON object")
    seq = base.get("journal_seq", 0) if isinstance(base.get("journal_seq"), int) else 0
    applied = 0
    for line in raw.split(b"\n"):
        try:
            ent = json.loads(line)
            ok = isinstance(ent, dict) and isinstance(ent.get("seq"), int) and isinstance(ent.get("views"), dict) \
                and isinstance(ent.get("head"), dict)
        except (ValueError, RecursionError):
            ok = False
        if not ok:
            break  # a torn (never acknowledged) last line, or the end
        if ent["seq"] <= seq:
            continue
        views = base.get("views") if isinstance(base.get("views"), dict) else {}
        base.update(ent["head"])
        views.update(ent["views"])
        base["views"], base["journal_seq"], seq = views, ent["seq"], ent["seq"]
        applied += 1
    if applied:
        _durable_write(prompts_path, (dumps_strict(base) + "\n").encode())
    os.truncate(journal, 0)
    return applied


class Persistence:
    """Mixin of Annotation: everything that reaches the disk."""

    def _init_persistence(self) -> None:
        self._prompts_dirty = False
        self._view_json: dict[str, str] = {}  # each view's part of prompts.json, serialized
        self._item_json: dict[tuple, str] = {}  # (view, list, id) -> a point's / stroke's JSON
        # writes never follow a symlink (annotation/ -> elsewhere) out of the scan folder
        for d in (self.ann_dir, self.scan_dir / fmt.LABELS_DIR):
            try:
                publish.inside(self.scan_dir, d)
            except fmt.FormatError as e:
                raise AnnotationError(str(e)) from None
        self.journal_path = self.ann_dir / JOURNAL_FILE
        self._journal_lock = threading.Lock()
        self._journal_fd: int | None = None
        self._unjournaled: set[str] = set()
        replay_journal(self.prompts_path)  # edits acknowledged before a crash
        try:
            saved = json.loads(self.prompts_path.read_bytes()) if self.prompts_path.is_file() else {}
            seq = saved.get("journal_seq", 0) if isinstance(saved, dict) else 0
        except (ValueError, RecursionError):
            seq = 0  # reported by the session when it parses the file
        self._edit_seq = self._durable_seq = seq if isinstance(seq, int) and seq > 0 else 0
        # record.json's labels_seq (0 when absent): the last edit the label maps on disk hold
        self._labels_seq = max(read_seq(self.record_path, "labels_seq") or 0, 0)

    def _prompts_changed(self, views) -> None:
        for v in views:
            self._view_json.pop(v, None)
        self._unjournaled.update(views)
        self._edit_seq += 1
        self._prompts_dirty = True

    def make_durable(self) -> None:
        """Return once every edit made so far is on disk (journal line written and fsynced);
        the server calls it before acknowledging a POST. Concurrent callers share one line."""
        with self.lock:
            want = self._edit_seq
        if want <= self._durable_seq:
            return
        with self._journal_lock:
            if want <= self._durable_seq:
                return  # another request's line covered this edit
            with self.lock:
                seq = self._edit_seq
                views = [v for v in self.views if v in self._unjournaled]
                self._unjournaled.clear()
                parts = []
                for v in views:
                    if v not in self._view_json:
                        self._view_json[v] = self._serialize_view(v)
                    parts.append(f"{dumps_strict(v)}:{self._view_json[v]}")
                head = dumps_strict({k: val for k, val in self.state.items() if k != "views"})
            line = f'{{"seq":{seq},"head":{head},"views":{{{",".join(parts)}}}}}\n'.encode()
            if self._journal_fd is None:
                self.ann_dir.mkdir(parents=True, exist_ok=True)
                self._journal_fd = os.open(self.journal_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT
                                           | os.O_CLOEXEC | os.O_NOFOLLOW, 0o666 & ~fmt.UMASK)
            os.write(self._journal_fd, line)
            os.fsync(self._journal_fd)
            self._durable_seq = seq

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
                seq = self._edit_seq
                self.state["journal_seq"] = seq  # the journal lines this file already holds
                data = self.prompts_json()
            _durable_write(self.prompts_path, data.encode())
            with self._journal_lock:
                self._durable_seq = max(self._durable_seq, seq)
                if self._journal_fd is not None:
                    self._trim_journal(seq)

    def _trim_journal(self, seq: int) -> None:
        """Drop the journal lines prompts.json now holds (``seq`` and older; call holding the
        journal lock): empty it, or under a steady stream of edits keep only the newer lines,
        so the journal never grows with the session."""
        if self._edit_seq == seq:
            os.ftruncate(self._journal_fd, 0)  # every line is in prompts.json now
            return
        lines = [ln for ln in self.journal_path.read_bytes().split(b"\n") if ln]
        keep = []
        for ln in lines:
            try:
                if json.loads(ln)["seq"] > seq:
                    keep.append(ln)
            except (ValueError, KeyError, TypeError):
                pass
        if len(keep) < len(lines):
            _durable_write(self.journal_path, b"".join(k + b"\n" for k in keep))
            os.close(self._journal_fd)
            self._journal_fd = os.open(self.journal_path, os.O_WRONLY | os.O_APPEND | os.O_CLOEXEC | os.O_NOFOLLOW)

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
                    "labels": {v: str(fmt.label_path(Path("."), v)) for v in self.views},
                    "labels_seq": self._labels_seq})
        rec["encode_s_per_view"] = {k[:16]: round(s, 4) for k, s in self.cache.encode_s.items()}
        rec["sessions"][-1]["ended"] = fmt.utc_now()
        return rec

    def write_labels(self, views=None) -> list[Path]:
        """Compose and write labels/<view>.png (atomic) for the given (default: dirty) views."""
        with self.lock:
            todo = list(self._dirty) if views is None else list(views)
            self._dirty.difference_update(todo)
            # every view's map will hold at least this edit when no view is left dirty
            seq = self._edit_seq if not self._dirty else None
        out = []
        for v in self.views:
            if v in todo:
                lab = self.labels(v)
                p = fmt.label_path(self.scan_dir, v)
                fmt.write_png(p, lab)
                out.append(p)
        if seq is not None:
            self._labels_seq = max(self._labels_seq, seq)  # record.json says so next (write_record)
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
        with self._journal_lock:
            if self._journal_fd is not None:
                os.close(self._journal_fd)
                self._journal_fd = None

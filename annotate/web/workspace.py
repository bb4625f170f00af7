"""A renders folder as the server sees it: the scans it may open, and the open sessions.

One engine serves every scan. Sessions open on first use (the encoder and autosave threads start
then) and at most ``MAX_OPEN`` stay open: the least recently used one is flushed and closed, so a
day spent moving between scans does not grow the process.
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path

from hcdata import format as fmt
from hcdata.renders import SAFE_NAME, list_scans

from annotate.state.prompts import AnnotationError, resolve_scan_dir

MAX_OPEN = 3


class Workspace:
    def __init__(self, renders: Path | None, open_session, first=None, background: bool = True):
        """``open_session(scan_dir) -> Annotation``; ``first``: an open Annotation (single-scan
        servers and tests) or a scan id to open first."""
        self.renders = Path(renders) if renders is not None else None
        self._open_session = open_session
        self.background = background
        self._open: OrderedDict[str, object] = OrderedDict()
        self._lock = threading.Lock()
        self.engine = None
        self.first: str | None = None
        if first is not None and not isinstance(first, str):
            self.first = first.scan.scan_id
            self._open[self.first] = first
            self.engine = first.engine
        elif first is not None:
            self.first = first

    def scans(self) -> list[str]:
        """Scan ids this server may open: the open ones, and with a renders folder every finished
        scan whose folder name is a safe name (load_scan checks the rest when it opens)."""
        ids = list(self._open)
        if self.renders is not None:
            for p in list_scans(self.renders):
                if SAFE_NAME.fullmatch(p.name) and ".." not in p.name and p.name not in ids:
                    ids.append(p.name)
        return sorted(ids)

    def get(self, scan_id: str):
        """The open session of a scan (opening it if needed); KeyError for unknown ids."""
        with self._lock:
            if scan_id in self._open:
                self._open.move_to_end(scan_id)
                return self._open[scan_id]
        if self.renders is None or scan_id not in self.scans():
            raise KeyError(scan_id)
        try:
            ann = self._open_session(resolve_scan_dir(self.renders, scan_id))
        except fmt.FormatError as e:
            raise AnnotationError(str(e)) from None
        if self.engine is None:
            self.engine = ann.engine
        self.start(ann)
        with self._lock:
            self._open[scan_id] = ann
            closing = []
            while len(self._open) > MAX_OPEN:
                closing.append(self._open.popitem(last=False)[1])
        for old in closing:
            old.close()
        return ann

    def start(self, ann) -> None:
        if not self.background:
            return
        ann.defer_prompt_save = True
        threading.Thread(target=ann.encode_all, name="annotate-encoder", daemon=True).start()
        ann.start_writer()

    def sessions(self) -> list:
        with self._lock:
            return list(self._open.values())

    def close(self) -> None:
        for ann in self.sessions():
            ann.close()

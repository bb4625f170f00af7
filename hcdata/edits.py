"""Are a scan's label maps older than the labeller's acknowledged edits? (docs/format.md,
"The labeller's edit journal").

The labeller (``hcdata annotate``) acknowledges an edit once it is a line of
``annotation/prompts.journal`` (fsynced); ``prompts.json`` takes it a moment later and the label
maps a moment after that. A kill -9 in between leaves label maps that lack an acknowledged edit.
Every reader of a scan's labels (``labels fuse``, ``labels score``, ``pack``, ``report``) asks
:func:`stale_labels` first and refuses that scan, alone, in one line; running
``hcdata annotate --scan ID --no-ui`` replays the journal and writes the maps again. This module
reads the files only (hcdata never imports annotate).

The label maps are stale when
- ``annotation/prompts.journal`` is not empty (edits not yet folded into prompts.json), or
- ``prompts.json``'s ``journal_seq`` (the last edit it holds) is larger than
  ``record.json``'s ``labels_seq`` (the last edit the label maps hold; written after the maps).
A record without ``labels_seq`` (written before it existed) is taken as up to date.
"""
from __future__ import annotations

import json
from pathlib import Path

ANNOTATION_DIR = "annotation"
JOURNAL_FILE = "prompts.journal"
PROMPTS_FILE = "prompts.json"
RECORD_FILE = "record.json"


def _seq(path: Path, key: str) -> int | None:
    """An integer field of a JSON object file; None when the file or the field is absent or broken."""
    try:
        obj = json.loads(path.read_bytes())
    except (OSError, ValueError, RecursionError):
        return None
    v = obj.get(key) if isinstance(obj, dict) else None
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def stale_labels(scan_dir: str | Path) -> str | None:
    """None when the scan's label maps hold every acknowledged edit; else one line saying which
    scan, why, and the command that replays the edits."""
    scan_dir = Path(scan_dir)
    ann = scan_dir / ANNOTATION_DIR
    why = None
    try:
        size = (ann / JOURNAL_FILE).stat().st_size
    except FileNotFoundError:
        size = 0
    except OSError as e:
        why = f"{ann / JOURNAL_FILE} unreadable ({e.strerror})"
        size = 0
    if size:
        why = f"{ann / JOURNAL_FILE} holds {size} bytes of acknowledged edits"
    elif why is None:
        held = _seq(ann / PROMPTS_FILE, "journal_seq")
        drawn = _seq(ann / RECORD_FILE, "labels_seq")
        if held is not None and drawn is not None and held > drawn:
            why = f"{ann / PROMPTS_FILE} holds edit {held}, the label maps edit {drawn}"
    if why is None:
        return None
    return (f"labels of {scan_dir.name} are older than its edit journal ({why}): run "
            f"`hcdata annotate --renders {scan_dir.parent} --scan {scan_dir.name} --no-ui` to replay")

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

``labels_fused/`` derives from ``labels/``: :func:`stale_fused` says when the maps it was fused
from (``fusion.json`` ``input_sha256``) are no longer the ones on disk (an edit, an
``--auto`` run or a replay since the fusion).
"""
from __future__ import annotations

import json
from pathlib import Path

ANNOTATION_DIR = "annotation"
JOURNAL_FILE = "prompts.journal"
PROMPTS_FILE = "prompts.json"
RECORD_FILE = "record.json"
FUSION_FILE = "fusion.json"


def read_seq(path: Path, key: str) -> int | None:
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
        held = read_seq(ann / PROMPTS_FILE, "journal_seq")
        drawn = read_seq(ann / RECORD_FILE, "labels_seq")
        if held is not None and drawn is not None and held > drawn:
            why = f"{ann / PROMPTS_FILE} holds edit {held}, the label maps edit {drawn}"
    if why is None:
        return None
    return (f"labels of {scan_dir.name} are older than its edit journal ({why}): run "
            f"`hcdata annotate --renders {scan_dir.parent} --scan {scan_dir.name} --no-ui` to replay")


def input_digests(scan_dir: str | Path, input_set: str) -> dict[str, str]:
    """view -> sha256 of every ``<input_set>/<view>.png`` of the scan (what a fusion read)."""
    import hashlib

    d = Path(scan_dir) / input_set
    out = {}
    for p in sorted(d.glob("*.png")):
        out[p.stem] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def stale_fused(scan_dir: str | Path) -> str | None:
    """None when ``labels_fused/`` was fused from the label maps on disk now (or fusion.json
    does not say what it read: written before ``input_sha256``); else one line naming the
    scan and the command that fuses it again."""
    scan_dir = Path(scan_dir)
    try:
        rec = json.loads((scan_dir / ANNOTATION_DIR / FUSION_FILE).read_bytes())
    except (OSError, ValueError, RecursionError):
        return None
    if not isinstance(rec, dict) or not isinstance(rec.get("input_sha256"), dict):
        return None
    name = rec.get("input")
    if not isinstance(name, str) or not name.isidentifier():
        return None
    try:
        now = input_digests(scan_dir, name)
    except OSError as e:
        return f"{scan_dir / name}: unreadable ({e.strerror})"
    was = rec["input_sha256"]
    if now == was:
        return None
    changed = sorted(set(now) ^ set(was) | {v for v in set(now) & set(was) if now[v] != was[v]})
    return (f"labels_fused of {scan_dir.name} is older than its {name}/ ({len(changed)} map(s) changed "
            f"since the fusion: {', '.join(changed[:3])}{', ...' if len(changed) > 3 else ''}): run "
            f"`hcdata labels fuse {scan_dir.parent} --scan {scan_dir.name}` again")

"""Write the curation exclusion list (``<renders>/exclude.txt``) from the report's flags.

The file is the one ``hcdata pack`` reads (hcdata.shards.pack.read_exclude_list): one scan id
and a reason per line, ``#`` comments. Lines already there (written by hand or by an earlier
run) are kept as they are; flagged scans not yet listed are appended, each reason escaped as a
JSON string (hcdata.shards.pack.exclude_line) so that no reason can split its line.
"""
from __future__ import annotations

from pathlib import Path

from hcdata import format as fmt
from hcdata import publish
from hcdata.shards.pack import exclude_line, read_exclude_list

from .flags import FLAGS


def parse_flags(text: str) -> list[str]:
    names = [f.strip() for f in text.split(",") if f.strip()]
    bad = [f for f in names if f not in FLAGS]
    if bad or not names:
        raise ValueError(f"--exclude-flagged {text!r}: flags are {', '.join(FLAGS)}")
    return names


def write_exclusions(path: Path, rows: list[dict], flags: list[str]) -> list[str]:
    """Append every scan carrying one of ``flags`` (and not yet listed); the ids added. Holds
    the lock of the list's folder: two runs appending at once both keep their lines."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with publish.scan_lock(path.parent, "exclusion list"):
        return _append(path, rows, flags)


def _append(path: Path, rows: list[dict], flags: list[str]) -> list[str]:
    listed = read_exclude_list(path) if path.is_file() else {}  # checks the file (UTF-8, ids)
    old = path.read_bytes().decode("utf-8") if path.is_file() else ""
    added, lines = [], []
    for r in rows:
        hits = [(f, why) for f, why in r.get("flags", []) if f in flags]
        if hits and r["id"] not in listed:
            lines.append(exclude_line(r["id"], "; ".join(f"{f}: {why}" for f, why in hits)))
            added.append(r["id"])
    if not old:
        old = ("# Scans hcdata pack leaves out: <scan id> <reason>, one per line; '#' starts a comment;\n"
               "# a reason in double quotes is a JSON string.\n"
               "# Written by hcdata report --exclude-flagged; edit by hand as you like.\n")
    if lines:
        text = old + ("" if old.endswith("\n") else "\n") + "\n".join(lines) + "\n"
        fmt.atomic_write_bytes(path, text.encode())
    return added

"""`hcdata labels fuse|score` (docs/labels.md)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Column, Table

from .common import fail, out as _out, parse_part, say, share, text

labels_app = typer.Typer(help="Labels on the scan surface: fuse labelled views into all views, score label sets.",
                         no_args_is_help=True, add_completion=False)
DEFAULT_MAX_PIXELS = 10000  # per view; at 128² every interior pixel, at 512² about one in eight

RendersArg = Annotated[Path, typer.Argument(exists=True, file_okay=False, help="Renders folder (one sub-folder per scan).")]
ScanOpt = Annotated[Optional[list[str]], typer.Option("--scan", help="Only this scan id (repeatable).")]


def _scans(renders: Path, ids: list[str] | None) -> tuple[list[Path], int]:
    """The scan folders to work on, and how many entries could not be read (each named in one
    FAILED line: an unreadable folder or a symlink loop never ends the run)."""
    from ..format import FormatError
    from ..renders import scan_entries

    try:
        good, bad = scan_entries(renders)
    except FormatError as e:
        fail(str(e))
    found = {p.name: p for p in good}
    bad = [(n, why) for n, why in bad if not ids or n in ids]
    for n, why in bad:
        say(("FAILED", "red"), f" {n}: {renders / n}: {why}")
    if not ids:
        return list(found.values()), len(bad)
    ids = [i for i in ids if i not in dict(bad)]
    missing = []
    for i in ids:
        if i not in found:
            missing.append(i)
    if missing:
        fail((f"{renders}: no rendered scan {missing[0]!r}", "red"))
    # scan ids are matched against the folders found, never joined into a path
    return [found[i] for i in ids], len(bad)


def _f(x, digits: int = 4) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


@labels_app.command("fuse")
def fuse_command(
    renders: RendersArg,
    scan: ScanOpt = None,
    input_set: Annotated[str, typer.Option("--input", help="Label set to fuse (a folder of the scan).")] = "labels",
    max_pixels: Annotated[int, typer.Option("--max-pixels", min=0, help=(
        "Consistency: at most this many interior pixels per view, a seeded sample (0 = all; "
        "all pixels of 36 views at 512² take minutes, docs/labels.md)."))] = DEFAULT_MAX_PIXELS,
    part: Annotated[Optional[str], typer.Option("--part", metavar="I/N", help=(
        "Fuse only share i/n of the scans (0-based, as `hcdata render --part`), for job arrays."))] = None,
    skip_done: Annotated[bool, typer.Option("--skip-done", help=(
        "Skip scans fused since their input labels last changed (resume)."))] = False,
    keep_going: Annotated[bool, typer.Option("--keep-going", help=(
        "A scan that cannot be fused is one line and skipped; exit 0 (job arrays)."))] = False,
) -> None:
    """Fuse each scan's labelled views on its triangles and write labels_fused/ for all views
    plus annotation/fusion.json (per-view kept share, consistency, outlier views)."""
    from ..format import FormatError
    from ..labels.fuse import fuse_scan
    from ..labels.surface import LabelsError

    table = Table("scan", "labelled", "agreement", "consistency", "filled", "outliers", "s", title="fusion")
    from ..labels.done import fused_up_to_date

    dirs, failed = _scans(renders, scan)
    for d in share(dirs, parse_part(part)):
        if skip_done and fused_up_to_date(d, input_set):
            say(f"{d.name}: already fused (--skip-done)")
            continue
        try:
            r = fuse_scan(d, input_set, max_pixels=max_pixels or None)
        except (LabelsError, FormatError, OSError) as e:
            say(f"FAILED {d.name}: {e}", style="red")
            failed += 1
            continue
        table.add_row(text(d.name), str(len(r["labelled_views"])), _f(r["agreement"]), _f(r["consistency"]),
                      str(r["unseen_faces_filled"]), text(", ".join(r["outliers"]) or "-"), f"{r['seconds']:.2f}")
    _out.print(table)
    if failed and not keep_going:
        raise typer.Exit(1)


@labels_app.command("score")
def score_command(
    renders: RendersArg,
    scan: ScanOpt = None,
    labels: Annotated[Optional[list[str]], typer.Option("--labels", help=(
        "Label set(s) to score (repeatable; default: labels and labels_fused, those present)."))] = None,
    against: Annotated[Optional[list[str]], typer.Option("--against", help=(
        "Reference set(s) (repeatable; default: gt_labels). Any label folder or class pass (parts, prior)."))] = None,
    max_pixels: Annotated[int, typer.Option("--max-pixels", min=0, help=(
        "Consistency: at most this many interior pixels per view, a seeded sample (0 = all; "
        "all pixels of 36 views at 512² take minutes, docs/labels.md)."))] = DEFAULT_MAX_PIXELS,
) -> None:
    """Coverage, accuracy, mIoU and per-class IoU of label sets against references, per scan and
    overall, and every set's cross-view consistency (annotation/scores.json per scan)."""
    import numpy as np

    from ..format import FormatError
    from ..labels.labelsets import check_name
    from ..labels.score import score_scan, scores_from_confusion
    from ..labels.surface import LabelsError

    try:
        sets = [check_name(s) for s in (labels or ["labels", "labels_fused"])]
        refs = [check_name(s) for s in (against or ["gt_labels"])]
    except LabelsError as e:
        raise typer.BadParameter(str(e)) from None
    table = Table("scan", "set", "views", "consistency", "against", "coverage", "accuracy", "mIoU", title="label scores")
    totals: dict = {}
    cons: dict = {}
    dirs, failed = _scans(renders, scan)
    for d in dirs:
        try:
            r = score_scan(d, sets, refs, max_pixels=max_pixels or None)
        except (LabelsError, FormatError, OSError) as e:
            say(f"FAILED {d.name}: {e}", style="red")
            failed += 1
            continue
        for name, e in r["sets"].items():
            cons.setdefault(name, []).append(e["consistency"])
            rows = e["against"].items() or [("-", None)]
            for ref, s in rows:
                table.add_row(text(d.name), text(name), str(e["views"]), _f(e["consistency"]), text(ref),
                              *(("—",) * 3 if s is None else (_f(s["coverage"]), _f(s["accuracy"]), _f(s["miou"]))))
        for key, conf in r["confusion"].items():
            totals[key] = totals.get(key, 0) + conf
    for (name, ref), conf in sorted(totals.items()):
        s = scores_from_confusion(conf)
        c = [x for x in cons.get(name, []) if not math.isnan(x)]
        table.add_row(text(("all", "bold")), text(name), "", _f(float(np.mean(c)) if c else None), text(ref),
                      _f(s["coverage"]), _f(s["accuracy"]), _f(s["miou"]))
    _out.print(table)
    if totals:
        _per_class(totals)
    if failed:
        raise typer.Exit(1)


def _per_class(totals: dict) -> None:
    from ..classes import CLASS_NAMES
    from ..labels.score import scores_from_confusion

    keys = sorted(totals)
    per = {k: scores_from_confusion(totals[k])["per_class_iou"] for k in keys}
    # headers as Columns: rich takes a positional header that is not a str for a Column
    table = Table(Column("class"), *[Column(header=text(f"{a} vs {b}")) for a, b in keys],
                  title="per-class IoU, all scans")
    for c in CLASS_NAMES:
        if any(c in per[k] for k in keys):
            table.add_row(c, *[_f(per[k].get(c), 3) for k in keys])
    _out.print(table)

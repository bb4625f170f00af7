"""`hcdata report`: the dataset report and the exclusion list (docs/report.md)."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import say


def report_command(
    renders_dir: Annotated[Path, typer.Argument(help="Renders folder written by `hcdata render`.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Report folder: index.html, thumbs/, cache/ (reused by later runs).")] = Path("report"),
    shards: Annotated[Optional[Path], typer.Option("--shards", help="Shards folder (index.json): split and shard per scan.")] = None,
    exclude: Annotated[Optional[Path], typer.Option("--exclude", help=(
        "Exclusion list to show and to write with --exclude-flagged (one scan id and a reason per line). "
        "Default: RENDERS_DIR/exclude.txt, the file `hcdata pack` reads by default."))] = None,
    exclude_flagged: Annotated[Optional[str], typer.Option("--exclude-flagged", metavar="FLAGS", help=(
        "Comma-separated flags (misaligned, failed, unlabelled, inconsistent, untextured, duplicate, fit_refused, stale_labels): append "
        "every scan carrying one to the exclusion list, with its reason; lines already there are kept."))] = None,
    sheets: Annotated[bool, typer.Option("--sheets", help=(
        "Write every scan's full contact sheet to OUT/sheets/ (default: link renders/<id>/preview.png "
        "where `hcdata preview` wrote one, else show that command)."))] = False,
    workers: Annotated[int, typer.Option("--workers", "-j", min=1, help="Processes reading scans and making thumbnails.")] = 2,
) -> None:
    """Write a static HTML report of a renders folder: a row per scan with its flags and their
    reasons, dataset plots, links to contact sheets and to `hcdata annotate`. See docs/report.md.
    """
    from ..report.build import build_report
    from ..report.exclude import parse_flags, write_exclusions
    from ..shards.pack import default_exclude_path

    try:
        flags = parse_flags(exclude_flagged) if exclude_flagged is not None else None
        result = build_report(renders_dir, out, shards=shards, workers=workers, sheets=sheets, exclude=exclude)
        exclude = exclude or default_exclude_path(renders_dir)
        if flags:
            added = write_exclusions(exclude, result.rows, flags)
            say(f"{exclude}: {len(added)} scans added ({', '.join(flags)})")
            if added:  # show the new list on the page too
                result = build_report(renders_dir, out, shards=shards, workers=workers, sheets=sheets, exclude=exclude)
    except (ValueError, OSError, RuntimeError) as e:
        say(f"error: {e}", style="red")
        raise typer.Exit(2) from None
    for p in result.problems:
        say(f"problem: {p}", style="yellow")
    counts = ", ".join(f"{k} {v}" for k, v in result.flag_counts().items() if v) or "no flags"
    say(f"{len(result.rows)} scans ({counts}) in {result.seconds:.1f} s")
    typer.echo(str(result.page))

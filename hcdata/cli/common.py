"""What every `hcdata` command shares: the consoles, `--part`, progress bars and the one helper
that prints user data.

Anything read from data (scan ids, file names, camera names, reasons quoting them) may hold
rich markup such as ``[/red]``: printed with markup on it raises MarkupError or loses the
bracketed text. So user data goes through :func:`say` only, which never interprets markup;
styles come from the code, as (text, style) pieces.
"""
from __future__ import annotations

import sys
from typing import Union

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.text import Text

err = Console(stderr=True)
out = Console(width=None if sys.stdout.isatty() else 1000)  # a file gets the full width

Piece = Union[str, tuple]  # plain text, or (text, style)


def text(*pieces: Piece) -> Text:
    """A rich Text from plain pieces and (text, style) pieces; no piece is parsed as markup."""
    t = Text()
    for p in pieces:
        if isinstance(p, tuple):
            t.append(str(p[0]), style=p[1])
        else:
            t.append(str(p))
    return t


def say(*pieces: Piece, style: str | None = None, console: Console | None = None) -> None:
    """Print one message to stderr (or ``console``): user data verbatim, never as markup."""
    (console or err).print(text(*pieces), style=style, highlight=False, soft_wrap=True)


def fail(*pieces: Piece, code: int = 2) -> None:
    """One line on stderr, then exit with ``code``."""
    say(*pieces)
    raise typer.Exit(code)


def parse_part(part: str | None) -> tuple[int, int] | None:
    """``--part i/n`` (0-based share i of n, for job arrays) as (i, n); None without it."""
    if not part:
        return None
    try:
        i, n = (int(x) for x in part.split("/"))
    except ValueError:
        raise typer.BadParameter(f"--part {part!r}: expected i/n, e.g. 0/8") from None
    if not (n >= 1 and 0 <= i < n):
        raise typer.BadParameter(f"--part {part}: need 0 <= i < n")
    return i, n


def share(items, part: tuple[int, int] | None, key=lambda x: x.name) -> list:
    """The ``--part i/n`` share of ``items``: sorted by ``key`` (a folder's name), every n-th from
    i, as `hcdata render` splits scans (:func:`hcdata.render.select_part`); all of them without a part."""
    if part is None:
        return list(items)
    from ..render.run import select_part

    return select_part(items, part, key=key)


def progress(label: str, console: Console | None = None) -> Progress:
    """The progress bar of a long stage; the description column (a scan id) is not markup."""
    return Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                    TextColumn("{task.description}", markup=False), console=console or err)

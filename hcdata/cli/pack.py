"""`hcdata pack` and `hcdata verify` (docs/shards.md)."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from .. import format as fmt
from .common import say


def pack_command(
    renders_dirs: Annotated[Optional[list[Path]], typer.Argument(
        help=("Renders folder(s) written by `hcdata render` or `hcdata ingest` (one sub-folder per scan "
              "or capture entry); several are packed into the same shards, one after the other (ids must "
              "differ across them). Not needed with --merge."),
        show_default=False, metavar="RENDERS_DIR...")] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Shards folder (created; appended to on later runs).")] = Path("shards"),
    shard_mb: Annotated[float, typer.Option("--shard-mb", help="Close a shard once it reaches this size in MB; a scan is never split.")] = 1024.0,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Threads reading and decoding PNGs (one writer thread).")] = 1,
    part: Annotated[Optional[str], typer.Option("--part", metavar="I/N", help=(
        "Pack only part I of N (0-based; scans assigned by a hash of their id). Writes shards "
        "pIIIofNNN-*.h5 and its own manifest index.pIIIofNNN.json, so cluster jobs never collide; "
        "then run `hcdata pack --merge`."))] = None,
    val_ratio: Annotated[Optional[float], typer.Option("--val-ratio", help=(
        "Fraction of scans in val, by a hash of (seed, scan id): adding scans never moves old ones. "
        "Default: keep the manifest's (first run: 0.05)."))] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Seed of the hash split. Default: keep the manifest's (first run: 0).")] = None,
    val_list: Annotated[Optional[Path], typer.Option("--val-list", help=(
        "File of val scan ids, one per line (# comments allowed), e.g. THuman's 200 test ids; "
        "every other scan is train. Overrides --val-ratio/--seed and is kept in the manifest."))] = None,
    passes: Annotated[Optional[str], typer.Option("--passes", help=(
        f"Comma-separated passes to pack (default: all the scan has). Known: {', '.join(fmt.PASSES)}."))] = None,
    labels: Annotated[str, typer.Option("--labels", help=(
        "Label set to pack: default (labels_fused/ when present, else labels/), fused, manual or auto "
        "(labels/ when annotation/record.json says so; other scans are skipped as invalid). "
        "Recorded per scan as label_source in the manifest."))] = "default",
    compression: Annotated[str, typer.Option("--compression", help=(
        "HDF5 codec: auto (zstd-1 when hdf5plugin is installed, else lzf), none, lzf, gzip-<0..9>, "
        "zstd-<1..22>, blosc-<lz4|zstd>[-level], with optional +shuffle. Measurements: docs/shards.md."))] = "auto",
    repack_changed: Annotated[bool, typer.Option("--repack-changed", help=(
        "Scans whose renders changed since they were packed get a new copy in a new shard "
        "(default: report them only)."))] = False,
    exclude: Annotated[Optional[Path], typer.Option("--exclude", help=(
        "Exclusion list: one scan id and a reason per line (# comments), e.g. written by "
        "`hcdata report --exclude-flagged`. Listed scans are not packed (a packed one is dropped "
        "from the manifest); the list is recorded in index.json. Default: RENDERS_DIR/exclude.txt "
        "when it exists."))] = None,
    no_exclude: Annotated[bool, typer.Option("--no-exclude", help="Ignore any exclusion list.")] = False,
    merge: Annotated[bool, typer.Option("--merge", help=(
        "Only fold the part manifests (index.p*of*.json) into index.json, then exit. "
        "Idempotent; also done by every run without --part."))] = False,
    strict: Annotated[bool, typer.Option("--strict", help="Exit 1 when any scan was skipped as invalid or changed.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Pack rendered scans and ingested captures (one or several renders folders) into HDF5
    shards plus a manifest (shards/index.json) that records each entry's layout.

    Resumable and append-only: scans already packed are skipped, new ones go to new shards,
    a killed run leaves no half shard in the manifest. Incomplete or invalid scans are reported
    one line each and skipped.
    """
    from ..shards.pack import merge as merge_parts
    from ..shards.pack import pack

    try:
        if merge:
            reports = [merge_parts(out)]
        else:
            if not renders_dirs:
                raise typer.BadParameter("RENDERS_DIR is required (or use --merge)")
            reports = []
            for renders_dir in renders_dirs:  # each folder keeps its own default exclusion list
                if len(renders_dirs) > 1:
                    say(f"{renders_dir}:")
                reports.append(pack(
                    renders_dir, out, target_shard_mb=shard_mb, workers=workers, part=part,
                    val_ratio=val_ratio, seed=seed, val_list=val_list,
                    passes=[p.strip() for p in passes.split(",") if p.strip()] if passes else None,
                    progress=not quiet,
                    compression=None if compression == "auto" else compression, repack_changed=repack_changed,
                    exclude=False if no_exclude else exclude, labels=labels))
                _print_report(reports[-1])
    except (ValueError, OSError, RuntimeError) as e:
        if isinstance(e, typer.BadParameter):
            raise
        say(("error:", "red"), f" {' '.join(str(e).split())}")
        raise typer.Exit(2) from None
    if merge:
        _print_report(reports[0])
    if strict and any(r.invalid or r.changed for r in reports):
        raise typer.Exit(1)


def _print_report(report) -> None:
    for line in report.lines():
        style = "yellow" if line.startswith(("skipped", "changed", "removed", "merge:", "excluded", "warning")) else None
        say(line, style=style)


def verify_command(
    shards_dir: Annotated[Path, typer.Argument(help="Shards folder (with index.json) to check.")] = Path("shards"),
    quick: Annotated[bool, typer.Option("--quick", help="Checksums and schema only; skip per-pixel checks (label ids, depths).")] = False,
) -> None:
    """Check shards: checksums, schema and version, label ids (0..27 or 255), finite depths and
    cameras, orthonormal rotations, manifest consistency. One line per problem; exit 1 on any.
    """
    from ..shards.verify import excluded_scans, verify

    for sid, why in excluded_scans(shards_dir).items():
        say(f"excluded: {sid}: {why}", style="yellow")
    problems = verify(shards_dir, data=not quick)
    try:
        import json

        scans = json.loads((Path(shards_dir) / "index.json").read_text()).get("scans", {})
        no_body = sorted(k for k, e in scans.items() if "body_normal" not in e.get("passes", ())
                         and "body_depth" not in e.get("passes", ()))
        no_labels = sorted(k for k, e in scans.items() if not e.get("labelled_views"))
        for ids, what in ((no_body, "without a body prior (`hcdata fit`, then render)"),
                          (no_labels, "without labelled views")):
            if ids:
                say(f"note: {len(ids)} of {len(scans)} scans {what}: {', '.join(ids[:3])}"
                    f"{', ...' if len(ids) > 3 else ''}", style="yellow")
    except (OSError, ValueError, AttributeError):
        pass  # verify itself reports an unreadable manifest
    for p in problems:
        typer.echo(str(p))
    if problems:
        say((f"{len(problems)} problem(s)", "red"), f" in {shards_dir}")
        raise typer.Exit(1)
    say(("ok", "green"), f": {shards_dir}")

"""`hcdata ingest mvhumannet|multiview ROOT`: real multi-view captures -> renders entries
(docs/ingest.md)."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import parse_part, progress, say

ingest_app = typer.Typer(help="Ingest real multi-view captures (MVHumanNet, EasyMocap-style calibrated "
                              "folders) into the renders format (docs/ingest.md).", no_args_is_help=True)

Out = Annotated[Path, typer.Option("--out", "-o", help="Renders folder to write (entries next to rendered scans).")]
Frames = Annotated[Optional[str], typer.Option("--frames", help=(
    "Frames to ingest: all, a:b[:step] (b exclusive) or a list 0,5,75. MVHumanNet: the body index k "
    "(photo 5·(k+1)); multiview: the frame number (or position when frames are not numbers)."))]
Size = Annotated[int, typer.Option("--size", min=16, help="Side of every view in pixels.")]
Workers = Annotated[int, typer.Option("--workers", "-j", min=1, help="Worker processes, one renderer each.")]
Part = Annotated[Optional[str], typer.Option("--part", metavar="I/N", help=(
    "Only share I/N of the entries (0-based), for job arrays."))]
BodyModels = Annotated[Optional[Path], typer.Option("--body-models", exists=True, file_okay=False, help=(
    "SMPL/SMPL-X model files: use fitted params where no body mesh is stored."))]
Tiers = Annotated[str, typer.Option("--tiers", help="Comma-separated crop tiers: full, upper, face.")]
Force = Annotated[bool, typer.Option("--force", help="Ingest entries that are already finished again.")]
Strict = Annotated[bool, typer.Option("--strict", help="Exit 1 when any entry failed.")]


def _run(layout: str, root: Path, out: Path, frames, size, workers, part, body_models, tiers, force, strict):
    from ..ingest import IngestOptions, discover, ingest_all, parse_frames
    from ..scans import ScanError

    names = tuple(t.strip() for t in tiers.split(",") if t.strip())
    bad = [t for t in names if t not in ("full", "upper", "face")]
    if bad or not names:
        raise typer.BadParameter(f"--tiers {tiers!r}: choose from full, upper, face")
    try:
        select = parse_frames(frames)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None
    try:
        found = discover(root, layout, select, body_models)
    except (ScanError, OSError) as e:  # ScanError is a ValueError: a bad file, not a bad option
        say(("hcdata ingest: error:", "red"), f" {e}")
        raise typer.Exit(2) from None
    if not found:
        say(f"no frames found under {root}", style="yellow")
        raise typer.Exit(1 if strict else 0)
    opts = IngestOptions(size=size, tiers=names, body_models=body_models)
    counts = {"rendered": 0, "skipped": 0, "failed": 0, "busy": 0}
    with progress("ingest") as bar:
        task = bar.add_task("", total=None)

        def on_result(r, done, total):
            counts[r.status] += 1
            if r.status in ("failed", "busy"):
                say((r.status.upper(), "red"), f" {r.scan_id}: {r.reason}", console=bar.console)
            for w in (r.warnings if r.status == "rendered" else []):
                say(("warning", "yellow"), f" {r.scan_id}: {w}", console=bar.console)
            bar.update(task, total=total, completed=done, description=r.scan_id)

        try:
            ingest_all(found, out, opts, workers=workers, part=parse_part(part), force=force, on_result=on_result)
        except OSError as e:
            bar.stop()
            say(("hcdata ingest: error:", "red"), f" {e}")
            raise typer.Exit(1) from None
    say(f"{counts['rendered']} ingested, {counts['skipped']} already done, {counts['failed']} failed"
        + (f" (see {out / 'failures.json'})" if counts["failed"] else "")
        + (f", {counts['busy']} busy (another run is ingesting them)" if counts["busy"] else ""))
    if counts["busy"] or (strict and counts["failed"]):  # busy: this run did not finish its share
        raise typer.Exit(1)


@ingest_app.command("mvhumannet")
def mvhumannet_command(
    root: Annotated[Path, typer.Argument(exists=True, file_okay=False, help=(
        "An MVHumanNet outfit folder (camera_extrinsics.json, images_lr/, fmask_lr/, smplx/) or a folder of them."))],
    out: Out = Path("renders"), frames: Frames = None, size: Size = 512, workers: Workers = 1, part: Part = None,
    body_models: BodyModels = None, tiers: Tiers = "full,upper,face", force: Force = False, strict: Strict = False,
):
    """Every (outfit, frame) of MVHumanNet becomes one renders entry: each camera cropped into
    full / upper / face views, photo + mask + body passes, cameras exact (docs/ingest.md)."""
    _run("mvhumannet", root, out, frames, size, workers, part, body_models, tiers, force, strict)


@ingest_app.command("multiview")
def multiview_command(
    root: Annotated[Path, typer.Argument(exists=True, file_okay=False, help=(
        "A calibrated folder (intri.yml, extri.yml, images/<camera>/, masks/<camera>/, smplx/<frame>.obj) "
        "or a folder of them."))],
    out: Out = Path("renders"), frames: Frames = None, size: Size = 512, workers: Workers = 1, part: Part = None,
    body_models: BodyModels = None, tiers: Tiers = "full,upper,face", force: Force = False, strict: Strict = False,
):
    """Every frame of an EasyMocap-style calibrated capture (ZJU-MoCap, DNA-Rendering, HuMMan,
    studio captures) becomes one renders entry (docs/ingest.md)."""
    _run("multiview", root, out, frames, size, workers, part, body_models, tiers, force, strict)

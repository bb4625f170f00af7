"""The `hcdata` command line: render, ingest, preview, synth, annotate, labels, pack, verify, report."""
from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from annotate.cli import annotate_command
from .cli_fit import fit_command
from .cli_labels import labels_app
from .cli_ingest import ingest_app
from .cli_models import models_app
from .cli_pack import pack_command, verify_command
from .cli_report import report_command

app = typer.Typer(help="HumanCrafter data toolkit: render scans, ingest captures, annotate parts, fuse and score "
                       "labels, report on a dataset, pack shards.",
                  no_args_is_help=True, add_completion=False)
console = Console(stderr=True)


def parse_part(part: str | None) -> tuple[int, int] | None:
    if not part:
        return None
    try:
        i, n = (int(x) for x in part.split("/"))
    except ValueError:
        raise typer.BadParameter(f"--part {part!r}: expected i/n, e.g. 0/8") from None
    if not (n >= 1 and 0 <= i < n):
        raise typer.BadParameter(f"--part {part}: need 0 <= i < n")
    return i, n


def load_rig(path: Path | None, size: int | None):
    from .render.rig import RigConfig

    cfg = RigConfig()
    if path is not None:
        import yaml

        try:
            cfg = RigConfig.from_json(yaml.safe_load(Path(path).read_text()) or {})
            cfg.validate()
        except (OSError, TypeError, ValueError, yaml.YAMLError) as e:
            raise typer.BadParameter(f"{path}: not a valid rig config ({e})") from None
    if size:
        cfg.width = cfg.height = size
    return cfg


@app.command()
def render(
    scans: Path = typer.Argument(..., exists=True, file_okay=False,
                                 help="Folder of scans (THuman2.1, 2K2K or one folder per scan)."),
    out: Path = typer.Option(Path("renders"), "--out", "-o", help="Renders folder to write."),
    body_models: Path = typer.Option(None, "--body-models", exists=True, file_okay=False,
                                     help="Folder with SMPL/SMPL-X model files (.npz/.pkl) for parametric fits."),
    body_dir: Path = typer.Option(None, "--bodies", exists=True, file_okay=False,
                                  help="Extra folder to look for body fits in (per scan id)."),
    no_body: bool = typer.Option(False, "--no-body", help="Render without a body prior (the paper's w/o SMPL)."),
    size: int = typer.Option(None, "--size", help="Image side in pixels (default: the rig's 512)."),
    rig: Path = typer.Option(None, "--rig", exists=True, dir_okay=False,
                             help="Rig config YAML/JSON (see docs/rig.md)."),
    lit: bool = typer.Option(False, "--lit", help="Also write a shaded rgb_lit pass."),
    workers: int = typer.Option(1, "--workers", "-j", min=1, help="Worker processes, one renderer each."),
    part: str = typer.Option(None, "--part", help="Render only share i/n of the scans (0-based), for job arrays."),
    force: bool = typer.Option(False, "--force", help="Re-render scans that are already finished."),
    strict: bool = typer.Option(False, "--strict", help="Exit non-zero when any scan failed."),
):
    """Render every scan into 36 normalized views with all passes (docs/format.md)."""
    from .render import RenderOptions, render_all, select_part
    from .scans import discover_scans

    opts = RenderOptions(rig=load_rig(rig, size), lit=lit, no_body=no_body, body_models=body_models)
    sources = select_part(discover_scans(scans, body_dir), parse_part(part))
    if not sources:
        console.print(f"[yellow]no scans found under {scans}")
        raise typer.Exit(1 if strict else 0)
    counts = {"rendered": 0, "skipped": 0, "failed": 0}
    with Progress(TextColumn("[bold]render"), BarColumn(), MofNCompleteColumn(),
                  TimeRemainingColumn(), TextColumn("{task.description}"), console=console) as bar:
        task = bar.add_task("", total=len(sources))

        def on_result(r, done, total):
            counts[r.status] += 1
            if r.status == "failed":
                bar.console.print(f"[red]FAILED[/] {r.scan_id}: {r.reason}")
            for w in (r.warnings if r.status == "rendered" else []):
                bar.console.print(f"[yellow]warning[/] {r.scan_id}: {w}")
            bar.update(task, completed=done, description=r.scan_id)

        try:
            render_all(sources, out, opts, workers=workers, force=force, on_result=on_result)
        except OSError as e:  # disk full (DiskFull), read-only or missing output folder: one line
            bar.stop()
            console.print(f"[red]hcdata render: error:[/] {e}")
            raise typer.Exit(1) from None
    console.print(f"{counts['rendered']} rendered, {counts['skipped']} already done, "
                  f"{counts['failed']} failed" + (f" (see {out / 'failures.json'})" if counts["failed"] else ""))
    if strict and counts["failed"]:
        raise typer.Exit(1)


@app.command()
def preview(
    scan_dir: Path = typer.Argument(..., exists=True, file_okay=False, help="A rendered scan folder."),
    out: Path = typer.Option(None, "--out", "-o", help="PNG to write (default <scan>/preview.png)."),
    all_views: bool = typer.Option(False, "--all-views", help="Every view, not 4 per tier."),
    cell: int = typer.Option(128, "--cell", help="Pixel size of one cell."),
):
    """Write a contact sheet (views × passes) of one rendered scan."""
    from .render.preview import write_preview

    console.print(str(write_preview(scan_dir, out, all_views, cell)))


@app.command()
def synth(
    out: Path = typer.Option(Path("samples"), "--out", "-o", help="Folder of sample scans to write."),
    count: int = typer.Option(4, "--count", "-n", min=1, help="Number of synthetic humans."),
    seed: int = typer.Option(0, "--seed", help="Random seed (same seed, same scans)."),
):
    """Generate licence-free synthetic clothed humans (scan + body + ground-truth parts)."""
    from .synth import write_samples

    for p in write_samples(out, count, seed):
        console.print(str(p))


app.command("annotate")(annotate_command)
app.command("pack")(pack_command)
app.command("verify")(verify_command)
app.command("report")(report_command)
app.command("fit")(fit_command)
app.add_typer(labels_app, name="labels")
app.add_typer(ingest_app, name="ingest")
app.add_typer(models_app, name="models")


if __name__ == "__main__":  # pragma: no cover
    app()

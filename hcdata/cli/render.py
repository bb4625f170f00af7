"""`hcdata render`, `preview` and `synth`: scans -> renders (docs/render.md)."""
from __future__ import annotations

from pathlib import Path

import typer

from .common import parse_part, progress, say


def load_rig(path: Path | None, size: int | None):
    from ..render.rig import RigConfig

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


def render_command(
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
    from ..render import RenderOptions, render_all, select_part
    from ..scans import discover_scans

    opts = RenderOptions(rig=load_rig(rig, size), lit=lit, no_body=no_body, body_models=body_models)
    sources = select_part(discover_scans(scans, body_dir), parse_part(part))
    if not sources:
        say(f"no scans found under {scans}", style="yellow")
        raise typer.Exit(1 if strict else 0)
    counts = {"rendered": 0, "skipped": 0, "failed": 0}
    with progress("render") as bar:
        task = bar.add_task("", total=len(sources))

        def on_result(r, done, total):
            counts[r.status] += 1
            if r.status == "failed":
                say(("FAILED", "red"), f" {r.scan_id}: {r.reason}", console=bar.console)
            for w in (r.warnings if r.status == "rendered" else []):
                say(("warning", "yellow"), f" {r.scan_id}: {w}", console=bar.console)
            bar.update(task, completed=done, description=r.scan_id)

        try:
            render_all(sources, out, opts, workers=workers, force=force, on_result=on_result)
        except OSError as e:  # disk full (DiskFull), read-only or missing output folder: one line
            bar.stop()
            say(("hcdata render: error:", "red"), f" {e}")
            raise typer.Exit(1) from None
    say(f"{counts['rendered']} rendered, {counts['skipped']} already done, "
        f"{counts['failed']} failed" + (f" (see {out / 'failures.json'})" if counts["failed"] else ""))
    if strict and counts["failed"]:
        raise typer.Exit(1)


def preview_command(
    scan_dir: Path = typer.Argument(..., exists=True, file_okay=False, help="A rendered scan folder."),
    out: Path = typer.Option(None, "--out", "-o", help="PNG to write (default <scan>/preview.png)."),
    all_views: bool = typer.Option(False, "--all-views", help="Every view, not 4 per tier."),
    cell: int = typer.Option(128, "--cell", help="Pixel size of one cell."),
):
    """Write a contact sheet (views × passes) of one rendered scan."""
    from ..render.preview import write_preview

    say(str(write_preview(scan_dir, out, all_views, cell)))


def synth_command(
    out: Path = typer.Option(Path("samples"), "--out", "-o", help="Folder of sample scans to write."),
    count: int = typer.Option(4, "--count", "-n", min=1, help="Number of synthetic humans."),
    seed: int = typer.Option(0, "--seed", help="Random seed (same seed, same scans)."),
):
    """Generate licence-free synthetic clothed humans (scan + body + ground-truth parts)."""
    from ..synth import write_samples

    for p in write_samples(out, count, seed):
        say(str(p))


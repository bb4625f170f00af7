"""`hcdata fit`: bodies for scans that have none (docs/body.md)."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import parse_part, say


def fit_command(
    scans: Annotated[Path, typer.Argument(help="Scans folder (the one `hcdata render` reads).", show_default=False)],
    model: Annotated[str, typer.Option("--model", help=(
        "Body model: anny (free, PyPI anny, the default), smplx or smpl (your model files, --body-models)."))] = "anny",
    body_models: Annotated[Optional[Path], typer.Option("--body-models", help=(
        "Folder with the SMPL / SMPL-X model files (for --model smplx|smpl)."))] = None,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Worker processes (one scan each).")] = 1,
    part: Annotated[Optional[str], typer.Option("--part", metavar="I/N", help="Fit only share i/n of the scans (0-based), for job arrays.")] = None,
    keep_going: Annotated[bool, typer.Option("--keep-going", help=(
        "Exit 0 when scans failed (they are listed): one bad scan must not stop a job array's chain."))] = False,
    force: Annotated[bool, typer.Option("--force", help="Refit scans `hcdata fit` already fitted or refused.")] = False,
    size: Annotated[int, typer.Option("--size", help="Render size of the 20 fit views (pixels).")] = 384,
    pose_model: Annotated[Optional[Path], typer.Option("--pose-model", help=(
        "MediaPipe pose_landmark_full.tflite (default: hcdata/fit/data/, fetched by `make setup`, or $HCDATA_POSE_MODEL)."))] = None,
) -> None:
    """Fit a body to every scan without one: writes body_fit.obj + body_fit.json into each scan
    folder, where `hcdata render` finds it. Scans with a supplied fit are left alone; a scan where
    no person is found, the views disagree or the fit would look misaligned gets a report with
    the reason and no body. Resumable: finished scans are skipped (refitted when their mesh changed)."""
    from ..fit.run import MODELS, FitOptions, fit_all
    from ..render import select_part
    from ..scans import ScanError, discover_scans

    if model not in MODELS:
        raise typer.BadParameter(f"--model {model}: choose one of {', '.join(MODELS)}")
    if model != "anny" and body_models is None:
        say(f"--model {model} needs --body-models DIR (the SMPL/SMPL-X model files); the default "
            f"--model anny needs none")
        raise typer.Exit(2)
    try:
        sources = select_part(discover_scans(scans), parse_part(part))
    except ScanError as e:
        say(str(e))
        raise typer.Exit(2)
    opts = FitOptions(model=model, body_models=body_models, size=size, pose_model=pose_model)
    if model == "anny":
        import os

        cache = os.environ.get("ANNY_CACHE_DIR") or "~/.cache/anny"
        say(f"body model: Anny (its first build takes ~2 min, then anny caches it in {cache})")
    counts: dict[str, int] = {}

    def line(r, done, total):
        counts[r.status] = counts.get(r.status, 0) + 1
        extra = ""
        if r.status == "fitted":
            d = r.report.get("scan_to_body_mm_at_1_75m", {})
            extra = (f"scan-to-body median {d.get('median')} mm, p95 {d.get('p95')} mm (at 1.75 m), "
                     f"pose in {r.report.get('views_with_pose')}/{r.report.get('views')} views")
        say(f"[{done}/{total}] {r.scan_id}: {r.status}{' - ' + r.reason if r.reason else ''}"
            f"{' - ' + extra if extra else ''} ({r.seconds:.1f} s)")

    results = fit_all(sources, opts, workers=workers, force=force, on_result=line)
    say(", ".join(f"{v} {k}" for k, v in sorted(counts.items())) or "no scans")
    if any(r.status == "failed" for r in results) and not keep_going:
        raise typer.Exit(1)

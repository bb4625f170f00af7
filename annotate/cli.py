"""``hcdata annotate``: the command (registered by hcdata/cli.py; also ``python -m annotate``)."""
from __future__ import annotations

import time
from pathlib import Path

import typer


def annotate_command(
    scan: str = typer.Option(None, "--scan", help="Scan id: the folder name under --renders. Without it "
                             "the UI opens the whole renders folder (and --auto labels every scan)."),
    renders: Path = typer.Option(Path("renders"), "--renders", "-r", exists=True, file_okay=False,
                                 help="Renders folder written by `hcdata render`."),
    encoder: Path = typer.Option(None, "--encoder", exists=True, dir_okay=False,
                                 help="SAM/MobileSAM/SAM2 image encoder .onnx (see docs/annotate.md)."),
    decoder: Path = typer.Option(None, "--decoder", exists=True, dir_okay=False,
                                 help="Matching prompt decoder .onnx (official SAM export or samexporter SAM2)."),
    models: Path = typer.Option(None, "--models", exists=True, file_okay=False,
                                help="Folder holding one *encoder*.onnx and one *decoder*.onnx."),
    model: str = typer.Option(None, "--model", help="A model installed with `hcdata models` (default: "
                              "the installed mobile-sam when no --models/--encoder/--decoder is given)."),
    classical: bool = typer.Option(False, "--classical", help="The classical GrabCut engine even when a "
                                   "model is installed."),
    prompts: Path = typer.Option(None, "--prompts", exists=True, dir_okay=False,
                                 help="Prompt file to load (the JSON the UI saves); with --no-ui it is replayed."),
    no_ui: bool = typer.Option(False, "--no-ui", help="Headless: replay --prompts (or the saved prompts) and write the label maps."),
    auto: bool = typer.Option(False, "--auto", help="Headless: write the pre-labels only (no clicks): the "
                              "garment-aware prior, or --prelabel's model."),
    views: str = typer.Option(None, "--views",
                              help="Views to label: N (full tier, evenly in azimuth), 'all', or names "
                                   "a,b,c. Default: 8 full-body views every 45°."),
    port: int = typer.Option(8765, "--port", min=0, max=65535, help="Port on 127.0.0.1 (0 picks a free one)."),
    no_prior: bool = typer.Option(False, "--no-prior", help="Do not start views from the body part map."),
    prelabel: Path = typer.Option(None, "--prelabel", exists=True, dir_okay=False,
                                  help="Sapiens segmentation export (*_torchscript.pt2 or .onnx) whose "
                                       "per-view prediction is the pre-label layer (docs/prelabel.md)."),
    depth_tol: float = typer.Option(None, "--depth-tol", min=0.0,
                                    help="Visibility depth tolerance in normalized units (default 0.02)."),
    cache: Path = typer.Option(None, "--cache", file_okay=False,
                               help="Embedding cache folder (default renders/<ID>/annotation/cache)."),
    threads: int = typer.Option(None, "--threads", min=1, help="onnxruntime intra-op threads (default: all cores)."),
    fresh: bool = typer.Option(False, "--fresh", help="Ignore the saved session (prompts.json) and start over."),
    part: str = typer.Option(None, "--part", metavar="I/N", help="--auto without --scan: label only share i/n "
                             "of the scans (0-based, as `hcdata render --part`), for job arrays."),
    skip_done: bool = typer.Option(False, "--skip-done", help="--auto: skip scans --auto already labelled "
                                   "since they were rendered (resume)."),
    keep_going: bool = typer.Option(False, "--keep-going", help="--auto: a scan that cannot be labelled (no "
                                    "body prior, bad renders) is one line and skipped, exit 0 (job arrays)."),
):
    """Label 28 body-part classes on a scan's views with SAM point prompts, 3D-consistent across views.

    Opens a browser UI on 127.0.0.1 (left click positive, right click negative; docs/annotate.md),
    or runs headless with --no-ui / --auto. Writes renders/<ID>/labels/<view>.png,
    annotation/prompts.json and annotation/record.json.
    """
    from hcdata.format import FormatError
    from hcdata.renders import list_scans

    from annotate.views import consistency
    from annotate.engines import EngineError, make_engine
    from annotate.prelabel.sapiens import PrelabelError, SapiensSegmenter, prelabel_record, prelabel_views
    from annotate.state.prompts import loads_strict
    from annotate.session import Annotation, AnnotationError, resolve_scan_dir

    def fail(e) -> None:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None

    headless = auto or no_ui
    try:
        if (part or skip_done or keep_going) and not auto:
            raise AnnotationError("--part, --skip-done and --keep-going go with --auto")
        if part and scan is not None:
            raise AnnotationError("--part labels a share of all scans: leave out --scan")
        from hcdata.cli.common import parse_part, share

        scan_dirs = share(list_scans(renders), parse_part(part))
        ids = [scan] if scan is not None else [p.name for p in scan_dirs]
        if not ids and part:
            typer.echo(f"--part {part}: no scans in this share of {renders}", err=True)
            return
        if not ids:
            raise AnnotationError(f"{renders}: no finished scans (folders with meta.json)")
        dirs = [resolve_scan_dir(renders, i) for i in ids] if headless else []
        if skip_done:
            from annotate.state.done import auto_labelled

            for d in [d for d in dirs if auto_labelled(d)]:
                typer.echo(f"{d.name}: already labelled by --auto (--skip-done)", err=True)
            dirs = [d for d in dirs if not auto_labelled(d)]
        if auto and prelabel is None and keep_going:
            from hcdata.format import read_meta

            for d in [d for d in dirs if "parts" not in read_meta(d).get("passes", [])]:
                typer.echo(f"skipped {d.name}: no body prior (rendered without a body; `hcdata fit`, "
                           f"then render again, or --prelabel MODEL)", err=True)
            dirs = [d for d in dirs if "parts" in read_meta(d).get("passes", [])]
        if auto and prelabel is None:
            from hcdata.format import read_meta

            bare = [d.name for d in dirs if "parts" not in read_meta(d).get("passes", [])]
            if bare:
                raise AnnotationError(
                    f"--auto: {len(bare)} of {len(dirs)} scans have no body prior ({bare[0]}"
                    f"{', ...' if len(bare) > 1 else ''}: rendered without a body), so their label maps "
                    f"would be empty; run `hcdata fit SCANS` then `hcdata render SCANS` again, or pass "
                    f"--prelabel MODEL")
        engine = make_engine(encoder, decoder, models, threads, model=model, classical=classical)
        if prelabel is not None and no_prior:
            raise PrelabelError("--prelabel and --no-prior exclude each other")
        segmenter = SapiensSegmenter.load(prelabel, threads) if prelabel is not None else None
    except (AnnotationError, EngineError, FormatError, PrelabelError) as e:
        fail(e)

    def open_session(scan_dir: Path) -> Annotation:
        ann = Annotation(scan_dir, engine, views=views, cache_dir=cache, prior=not no_prior,
                         depth_tol=consistency.DEPTH_TOL if depth_tol is None else depth_tol,
                         autosave=not headless, resume=not (fresh or auto))
        if segmenter is not None:
            ann.prelabels = prelabel_views(segmenter, ann.scan, ann.views)
        ann.record["label_source"] = "auto" if auto else "manual"
        ann.record["prelabel"] = prelabel_record(ann.scan.passes, not no_prior, segmenter)
        return ann

    typer.echo(f"engine: {engine.name}  ({engine.source})", err=True)
    if headless:
        for scan_dir in dirs:
            t0 = time.perf_counter()
            try:
                ann = open_session(scan_dir)
                if prompts is not None:
                    try:
                        ann.load_prompts(loads_strict(Path(prompts).read_bytes(), str(prompts)))
                    except AnnotationError as e:
                        msg = str(e)
                        raise AnnotationError(msg if msg.startswith(str(prompts))
                                              else f"{prompts}: {msg}") from None
                if auto:  # pre-labels only; a saved prompts.json is left untouched
                    ann.load_prompts({}, replace=True)
                    ann.record["mode"] = f"auto ({ann.record['prelabel']['source']} pre-labels only)"
                paths = ann.flush(all_views=True, prompts=not auto)
            except (AnnotationError, EngineError, FormatError, PrelabelError) as e:
                if not keep_going:
                    fail(e)
                typer.echo(f"skipped {scan_dir.name}: {e}", err=True)
                continue
            typer.echo(f"wrote {len(paths)} label maps to {scan_dir / 'labels'} "
                       f"in {time.perf_counter() - t0:.1f} s", err=True)
            for p in paths:
                typer.echo(str(p))
        return

    from annotate.web.server import serve_background
    from annotate.web.workspace import Workspace

    try:
        first = open_session(resolve_scan_dir(renders, scan)) if scan is not None else None
    except (AnnotationError, FormatError) as e:
        fail(e)
    ws = Workspace(renders, open_session, first=first if first is not None else ids[0])
    try:
        srv, thread = serve_background(ws, port)
    except OSError as e:
        typer.echo(f"error: cannot listen on 127.0.0.1:{port} ({e}); try --port 0", err=True)
        raise typer.Exit(2) from None
    url = f"http://127.0.0.1:{srv.server_address[1]}/"
    what = f"{scan} ({len(first.views)} views)" if first is not None else f"{len(ids)} scans in {renders}"
    typer.echo(f"annotating {what} at {url}  (Ctrl+C to stop)", err=True)
    typer.echo(url)
    try:
        while thread.is_alive():
            thread.join(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        srv.shutdown()
        ws.close()
        typer.echo(f"saved the open sessions' prompts under {renders}", err=True)


def main() -> None:
    app = typer.Typer(add_completion=False)
    app.command()(annotate_command)
    app()

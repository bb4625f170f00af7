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
    strict: bool = typer.Option(False, "--strict", help="--auto: exit 1 when any scan was skipped or failed "
                                "(default: only when none was labelled)."),
    part: str = typer.Option(None, "--part", metavar="I/N", help="--auto without --scan: label only share i/n "
                             "of the scans (0-based, as `hcdata render --part`), for job arrays."),
    skip_done: bool = typer.Option(False, "--skip-done", help="--auto: skip scans --auto already labelled "
                                   "since they were rendered (resume)."),
    keep_going: bool = typer.Option(False, "--keep-going", help="--auto: exit 0 even when no scan could be "
                                    "labelled (a job array's share of bad scans must not stop the chain)."),
):
    """Label 28 body-part classes on a scan's views with SAM point prompts, 3D-consistent across views.

    Opens a browser UI on 127.0.0.1 (left click positive, right click negative; docs/annotate.md),
    or runs headless with --no-ui / --auto. Writes renders/<ID>/labels/<view>.png,
    annotation/prompts.json and annotation/record.json.
    """
    from hcdata.format import FormatError
    from hcdata.renders import scan_entries

    from annotate.views import consistency
    from annotate.engines import EngineError, make_engine
    from annotate.prelabel.sapiens import PrelabelError, SapiensSegmenter, prelabel_record, prelabel_views
    from annotate.state.prompts import loads_strict
    from annotate.session import Annotation, AnnotationError, resolve_scan_dir

    errors = (AnnotationError, EngineError, FormatError, PrelabelError, OSError)

    def fail(e) -> None:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None

    headless = auto or no_ui
    unreadable: list[tuple[str, str]] = []
    try:
        if scan is None and (no_ui or prompts is not None):
            raise AnnotationError("--no-ui and --prompts need --scan ID")
        if (part or skip_done or keep_going) and not auto:
            raise AnnotationError("--part, --skip-done and --keep-going go with --auto")
        if part and scan is not None:
            raise AnnotationError("--part labels a share of all scans: leave out --scan")
        if scan is not None:
            ids = [scan]
        else:
            good, unreadable = scan_entries(renders)
            ids = [p.name for p in good]
            if part:  # job arrays: this task's share of every entry, readable or not
                from hcdata.cli.common import parse_part, share

                mine = set(share([p.name for p in good] + [n for n, _ in unreadable], parse_part(part), key=str))
                ids, unreadable = [i for i in ids if i in mine], [u for u in unreadable if u[0] in mine]
                if not ids and not unreadable:
                    typer.echo(f"--part {part}: no scans in this share of {renders}", err=True)
                    return
        if not ids and not (auto and unreadable):
            raise AnnotationError(f"{renders}: no finished scans (folders with meta.json)")
        done = []
        if skip_done:
            from annotate.state.done import auto_labelled

            done = [i for i in ids if auto_labelled(renders / i)]
            for i in done:
                typer.echo(f"{i}: already labelled by --auto (--skip-done)", err=True)
            ids = [i for i in ids if i not in done]
        if auto:
            # --auto writes pre-labels only: no engine is ever asked for a mask, so none is
            # loaded (a broken or truncated SAM install does not stop it); the record says so
            from annotate.engines.classical import ClassicalEngine

            engine = ClassicalEngine()
            engine.source = "--auto: pre-labels only, no engine used"
        else:
            dirs = [resolve_scan_dir(renders, i) for i in ids] if no_ui else []
            engine = make_engine(encoder, decoder, models, threads, model=model, classical=classical)
        if prelabel is not None and no_prior:
            raise PrelabelError("--prelabel and --no-prior exclude each other")
        segmenter = SapiensSegmenter.load(prelabel, threads) if prelabel is not None else None
    except errors as e:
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

    if auto:
        _auto(renders, ids, unreadable, open_session, segmenter is not None, strict, errors, single=scan is not None,
              done=len(done), keep_going=keep_going)
        return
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
                paths = ann.flush(all_views=True)
            except errors as e:
                fail(e)
            typer.echo(f"wrote {len(paths)} label maps to {scan_dir / 'labels'} "
                       f"in {time.perf_counter() - t0:.1f} s", err=True)
            for p in paths:
                typer.echo(str(p))
        return

    from annotate.web.server import serve_background
    from annotate.web.workspace import Workspace

    for n, why in unreadable:
        typer.echo(f"left out {n}: {renders / n}: {why}", err=True)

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


def _auto(renders: Path, ids: list[str], unreadable: list, open_session, prelabel: bool, strict: bool,
          errors: tuple, single: bool = False, done: int = 0, keep_going: bool = False) -> None:
    """``--auto`` over scans: every scan with a pre-label source (its body prior, or --prelabel)
    is labelled; the others are listed, one line each, with what to do. Exit 1 only when none
    was labelled (or any was skipped, under --strict; scans already ``done``, --skip-done, count
    as labelled, and ``keep_going`` never exits 1 for none). ``single`` (--scan ID): the one scan
    asked for fails the run (one error line, exit 2), as --no-ui does."""
    from hcdata.format import LABELS_DIR, folder_problem, read_meta
    from hcdata.scans.fitstate import REFUSED_FIX, meta_fit_refusal

    from annotate.session import AnnotationError, resolve_scan_dir

    skipped = [(n, f"{renders / n}: {why}") for n, why in unreadable]
    labelled = 0
    typer.echo("engine: none (--auto writes the pre-labels only)", err=True)
    for sid in ids:
        t0 = time.perf_counter()
        try:
            scan_dir = resolve_scan_dir(renders, sid)
            meta = read_meta(scan_dir)
            for sub in (LABELS_DIR, "annotation"):  # where the maps and the record go
                why = folder_problem(scan_dir / sub)
                if why:
                    raise AnnotationError(why)
            if not prelabel and "parts" not in meta.get("passes", []):
                refused = meta_fit_refusal(meta)
                raise AnnotationError(
                    f"no body prior: `hcdata fit` refused it ({refused}); {REFUSED_FIX}" if refused else
                    "no body prior (rendered without a body): run `hcdata fit` then `hcdata render` "
                    "again, or pass --prelabel MODEL")
            ann = open_session(scan_dir)
            ann.load_prompts({}, replace=True)  # pre-labels only; a saved prompts.json is left untouched
            ann.record["mode"] = f"auto ({ann.record['prelabel']['source']} pre-labels only)"
            paths = ann.flush(all_views=True, prompts=False)
        except errors as e:
            msg = " ".join(str(e).split())
            if single:
                typer.echo(f"error: {msg}" if sid in msg else f"error: {sid}: {msg}", err=True)
                raise typer.Exit(2) from None
            skipped.append((sid, msg))
            typer.echo(f"skipped {sid}: {msg}", err=True)
            continue
        labelled += 1
        typer.echo(f"wrote {len(paths)} label maps to {scan_dir / 'labels'} "
                   f"in {time.perf_counter() - t0:.1f} s", err=True)
        for p in paths:
            typer.echo(str(p))
    for n, why in unreadable:
        typer.echo(f"skipped {n}: {renders / n}: {why}", err=True)
    total = len(ids) + len(unreadable)
    names = ", ".join(n for n, _ in skipped[:5]) + (", ..." if len(skipped) > 5 else "")
    typer.echo(f"--auto: labelled {labelled} of {total} scans" +
               (f"; skipped {len(skipped)}: {names}" if skipped else ""), err=True)
    if (labelled + done == 0 and not keep_going) or (strict and skipped):
        raise typer.Exit(1)


def main() -> None:
    app = typer.Typer(add_completion=False)
    app.command()(annotate_command)
    app()
